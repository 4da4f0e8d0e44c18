"""A quick run's cheaper defaults: one process unless --jobs is given, draft figures."""

import argparse

import numpy as np
import pytest

from taskmp_drake import plotting
from taskmp_drake.cli import study as cli_study


def _args(argv):
    return cli_study.add_arguments(argparse.ArgumentParser()).parse_args(argv)


@pytest.mark.parametrize("argv, jobs", [
    (["all", "--quick"], 1),
    (["all", "--quick", "--jobs", "2"], 2),
    (["all", "--quick", "--jobs", "-1"], -1),
    (["all"], None),
    (["single", "--jobs", "3"], 3),
    (["all", "--quick", "--scheduler", "local"], None),
])
def test_quick_runs_in_this_process_unless_jobs_given(argv, jobs):
    assert cli_study.quick_jobs(_args(argv)) == jobs


def test_quick_help_says_it_runs_in_one_process(capsys):
    with pytest.raises(SystemExit):
        cli_study.main(["--help"])
    assert "(--jobs 1) unless --jobs is given" in " ".join(capsys.readouterr().out.split())


def _png_size(path):
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def test_draft_figures_are_the_same_files_smaller(tmp_path):
    x = np.array([1.0, 3.0, 6.0, 10.0])
    curves = [{"label": "test", "x": x, "mean": np.exp(-x), "std": 0.1 * np.exp(-x)}]
    full = plotting.figure_error_vs_components(tmp_path / "full.png", curves, "t", zoom_from=3)
    with plotting.draft():
        drafted = plotting.figure_error_vs_components(tmp_path / "draft.png", curves, "t",
                                                      zoom_from=3)
        surf = plotting.figure_decision_surfaces(tmp_path / "surf.png",
                                                 {"a": np.arange(6).reshape(2, 3)}, (0, 1, 0, 1))
    after = plotting.figure_error_vs_components(tmp_path / "after.png", curves, "t", zoom_from=3)
    assert drafted.is_file() and surf.is_file()
    w_full, h_full = _png_size(full)
    w_draft, h_draft = _png_size(drafted)
    ratio = plotting.DRAFT_DPI / plotting.FULL_DPI
    assert abs(w_draft - w_full * ratio) <= 1 and abs(h_draft - h_full * ratio) <= 1
    assert after.read_bytes() == full.read_bytes()  # the draft state ends with the block


def test_cached_sets_are_read_once_per_file_version(tmp_path, monkeypatch):
    from taskmp_drake import demos as D
    from taskmp_drake.demos import dataset

    first = D.generate_demos("task2", 4, seed=3, cache_dir=tmp_path, progress=False)
    reads = []
    real_load = D.DemoSet.load.__func__
    monkeypatch.setattr(D.DemoSet, "load",
                        classmethod(lambda cls, *a, **k: reads.append(a) or real_load(cls, *a, **k)))
    a = D.generate_demos("task2", 4, seed=3, cache_dir=tmp_path, progress=False)
    b = D.generate_demos("task2", 4, seed=3, cache_dir=tmp_path, progress=False)
    assert len(reads) <= 1  # read at most once (the first call may have filled the memo)
    for name in D.DemoSet.ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(first, name))
        assert getattr(a, name) is not getattr(b, name)  # every caller gets its own copy
    a.W[:] = 0.0
    assert not np.array_equal(b.W, a.W)
    # a damaged file (another size) is read and refused, not served from memory
    path = next(tmp_path.glob("demos_task2_*.npz"))
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.warns(RuntimeWarning, match="rebuilding the demo cache"):
        again = D.generate_demos("task2", 4, seed=3, cache_dir=tmp_path, progress=False)
    assert np.array_equal(again.W, first.W)
    assert len(dataset._LOADED) <= dataset.LOADED_MAX
