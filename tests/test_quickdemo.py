"""Tests of the quick demo: the demonstrations are the stated optimum, and the fit recovers it."""

import numpy as np
import pytest

from taskmp_drake import quickdemo
from taskmp_drake.demos import time_profile
from taskmp_drake.cli import main


def test_demonstrations_are_rest_to_rest_through_the_via_posture():
    t, Y, q_v = quickdemo.demonstrations(6, random_state=0)
    assert Y.shape == (6, len(t), 7)
    np.testing.assert_allclose(Y[:, 0], 0.0)
    np.testing.assert_allclose(Y[:, -1], 0.0)
    k = int(np.argmin(np.abs(t - 0.5)))
    np.testing.assert_allclose(Y[:, k], q_v)
    # zero velocity at 0, 0.5 and 1 (one-sided finite differences of the profile)
    h = 1e-6
    def s(t):  # the profile the demo uses
        return time_profile(t, quickdemo.T_VIA)

    for t0, sign in [(0.0, 1), (0.5, -1), (0.5, 1), (1.0, -1)]:
        assert abs(s(np.array([t0 + sign * h]))[0] - s(np.array([t0]))[0]) / h < 1e-4  # O(h): a nonzero velocity gives O(1)


def test_summary_recovers_sampling_distribution_and_conditioned_optimum():
    r = quickdemo.summarise(n_demos=200, seed=1)
    k = int(np.argmin(np.abs(r["t_probe"] - 0.5)))
    np.testing.assert_allclose(r["mean"][k], r["qv_sample_mean"], atol=5e-3)
    np.testing.assert_allclose(r["std"][k], r["qv_sample_std"], atol=5e-3)
    np.testing.assert_allclose(r["cond_mean"][k], r["q_new"], atol=1e-8)
    assert r["fit_rms"] < 2e-3
    # conditioning on q(0.5) predicts the whole optimal trajectory s(t) q_new
    assert r["cond_err_max"] < 1e-2


def test_cli_demo_runs_and_reports(capsys):
    assert main(["demo", "--n-demos", "10", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "ProMP on 10 demonstrations" in out and "conditioned mean" in out


def test_demo_rejects_too_few_demos():
    with pytest.raises(ValueError, match="n_demos"):
        quickdemo.demonstrations(1)
