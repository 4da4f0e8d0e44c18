"""Tests of taskmp_drake.subtask_demos: the demonstrator models of both sub-task families, the
independence of the point family's generators from the combined task (patched to raise), the
nominal-posture solver (KKT and local optimality checked independently), caching and bad input."""

import numpy as np
import pytest

from taskmp_drake import subtask_demos as sd
from taskmp_drake.demos import generate_demos, solve_postures, time_profile
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import make_task

N = 16


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("subtask_cache")


@pytest.mark.parametrize("combined,factor,variability", [
    ("task1", 0, "deterministic"), ("task1", 0, "hidden-label"), ("task1", 0, "nominal-posture"),
    ("task3", 1, "nominal-posture"), ("task1", 0, "free-secondary-goal"),
    ("task1", 1, "point-nominal-posture"), ("task3", 2, "free-secondary-goal"),
    pytest.param("task1", 1, "point-deterministic", marks=pytest.mark.slow),
    pytest.param("task3", 1, "deterministic", marks=pytest.mark.slow),
    pytest.param("task3", 1, "hidden-label", marks=pytest.mark.slow),
])
def test_sets_meet_their_sub_task_and_weights_reproduce_trajectories(cache, variability, combined, factor):
    d = sd.subtask_demos(combined, factor, variability, N, 7, cache_dir=cache)
    sub = make_task(sd.sub_task_names(combined, variability)[factor])
    assert d.task.name == sub.name and d.X.shape == (N, 1) and len(d) == N
    assert d.metadata["variability"]["model"] == variability
    np.testing.assert_allclose(sub.residual(d.q_v, d.X), 0, atol=1e-9)
    assert np.all(sub.reachable(d.X))
    # trajectories are s(t) q_v and the weights their via-exact fit in the stored basis
    np.testing.assert_allclose(d.Q, time_profile(d.times, 0.5)[None, :, None] * d.q_v[:, None, :])
    np.testing.assert_allclose(d.W, Basis(10).weights(d.times, d.Q, ridge=1e-10, via_times=[0.5],
                                                      via_values=d.q_v[:, None, :]), atol=1e-10)
    assert d.basis == Basis(10)


def test_hidden_label_is_the_combined_set_with_a_column_dropped(cache):
    d = sd.subtask_demos("task1", 1, "hidden-label", N, 9, cache_dir=cache)
    full = generate_demos("task1", N, 9, cache_dir=cache, progress=False)
    np.testing.assert_array_equal(d.X[:, 0], full.X[:, 1])
    np.testing.assert_array_equal(d.W, full.W)
    # the dropped label: the free height (y_11) is the combined set's own
    free = make_task("task1").achieved(d.q_v)[:, 0]
    np.testing.assert_allclose(free, full.X[:, 0], atol=1e-8)
    assert sd.combined_share(d, "task1") == 1.0


INDEPENDENT = [("task1", 0), ("task1", 1), pytest.param("task3", 0, marks=pytest.mark.slow),
               ("task3", 1), pytest.param("task3", 2, marks=pytest.mark.slow)]


def _raise(*args, **kwargs):
    raise AssertionError("the generator of an independent factor evaluated a forbidden task")


@pytest.mark.parametrize("combined,factor", INDEPENDENT)
@pytest.mark.parametrize("variability", ["free-secondary-goal", "point-nominal-posture",
                                         pytest.param("point-deterministic", marks=pytest.mark.slow)])
def test_independent_generators_never_touch_the_combined_task_or_another_sub_task(
        monkeypatch, combined, factor, variability):
    """With the combined task, the thesis's line sub-tasks and every *other* point sub-task
    unbuildable and their constraints raising, the generator still runs (uncached); its set meets
    its own sub-task, and (checked afterwards, with the real classes) almost none of its
    demonstrations already meets the combined task at its own achieved values."""
    from taskmp_drake import tasks as T

    own = sd.sub_task_names(combined, variability)[factor]
    forbidden = [combined, *T.SUB_TASKS[combined],
                 *(s for s in sd.sub_task_names(combined, variability) if s != own)]
    for name in forbidden:
        monkeypatch.setattr(T.TASKS[name], "_evaluate", _raise)
        monkeypatch.setattr(T.TASKS[name], "__init__", _raise)
    d = sd.subtask_demos(combined, factor, variability, N, 11, use_cache=False)
    monkeypatch.undo()
    assert d.task.name == own and d.metadata["variability"]["independent"]
    assert np.abs(d.task.residual(d.q_v, d.X)).max() < 1e-8
    share = sd.combined_share(d, combined)
    print(f"{combined} factor {factor} {variability}: share meeting {combined} = {share:.2f}")
    assert share <= 0.1


def test_line_family_always_meets_the_combined_task(cache):
    """The thesis's setting: every demonstration of a line sub-task meets Task1 at its heights."""
    for v in ("deterministic", "nominal-posture"):
        assert sd.combined_share(sd.subtask_demos("task1", 0, v, N, 7, cache_dir=cache), "task1") == 1.0


def test_free_goals_spread_over_their_box_and_are_recorded_nowhere(cache):
    d = sd.subtask_demos("task1", 0, "free-secondary-goal", N, 3, cache_dir=cache)
    goal = make_task("task1-y11-point+goal")
    achieved = goal.achieved(d.q_v)  # (y_11, x_ee, y_ee)
    np.testing.assert_allclose(achieved[:, 0], d.X[:, 0], atol=1e-8)
    lo, hi = goal.bounds()
    assert np.all((achieved[:, 1:] >= lo[1:] - 1e-8) & (achieved[:, 1:] <= hi[1:] + 1e-8))
    assert achieved[:, 1].std() > 0.5 and achieved[:, 2].std() > 1.0
    assert d.X.shape == (N, 1) and d.metadata["config"]["recorded"]["from"] == goal.name


def test_seeds_make_different_sets(cache):
    a = sd.subtask_demos("task1", 0, "nominal-posture", N, 1, cache_dir=cache)
    b = sd.subtask_demos("task1", 0, "nominal-posture", N, 2, cache_dir=cache)
    assert not np.allclose(a.X, b.X)


def test_nominal_postures_vary_at_equal_x_deterministic_do_not():
    task = make_task("task1-y11")
    X = np.full((8, 1), 1.5)
    R = sd.nominal_postures(8, task.n_links, 0)
    sol = solve_postures(task, X, q_ref=R, polish="none")
    assert sol["solved"].all()
    free = make_task("task1").achieved(sol["q_v"])[:, 1]
    assert free.std() > 0.5  # the end-effector height follows the nominal posture
    same = solve_postures(task, X, polish="none")["q_v"]
    np.testing.assert_allclose(same, same[:1].repeat(8, 0), atol=1e-9)


def test_nominal_demos_are_kkt_points_and_local_minima(cache):
    d = sd.subtask_demos("task3", 1, "nominal-posture", N, 5, cache_dir=cache)
    task = d.task
    R = sd.nominal_postures(N, task.n_links, 5)
    q, X = d.q_v, d.X
    # independent KKT check: q - q_ref = J^T mu for some mu (least squares from the arm's Jacobians)
    tips = task.arm.tip_jacobians(q)  # (N, n, 2, n)
    for k in range(4):
        J = np.concatenate([tips[k, 6, :1], tips[k, 13], tips[k, 19, :1]])  # rows x7, x14, y14, xee
        mu, *_ = np.linalg.lstsq(J.T, q[k] - R[k], rcond=None)
        np.testing.assert_allclose(J.T @ mu, q[k] - R[k], atol=1e-7)
    # local optimality: feasible points nearby (small perturbations projected back) are not nearer
    rng = np.random.default_rng(4)
    for k in range(3):
        dist = np.linalg.norm(q[k] - R[k])
        for _ in range(5):
            p = q[k] + rng.normal(scale=0.02, size=task.n_links)
            for _ in range(30):  # Newton projection back onto the constraint: p -= J^+ r
                r, J = task.residual_and_jacobian(p, X[k])
                p = p - np.linalg.pinv(J) @ r
            assert np.abs(task.residual(p, X[k])).max() < 1e-12
            assert np.linalg.norm(p - R[k]) >= dist - 1e-9


def test_nominal_sets_are_cached_per_scale(tmp_path):
    a = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("demos_task1-yee_*.npz"))) == 1
    b = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, cache_dir=tmp_path)
    np.testing.assert_array_equal(a.W, b.W)
    assert len(list(tmp_path.glob("demos_task1-yee_*.npz"))) == 1
    # another scale is another set of nominal postures, another cache file
    c = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, scale=0.2, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("demos_task1-yee_*.npz"))) == 2
    assert not np.allclose(a.q_v, c.q_v)


def test_bad_input():
    with pytest.raises(ValueError, match="unknown demonstrator model 'noisy'; expected one of "
                                         "deterministic, free-secondary-goal, hidden-label"):
        sd.subtask_demos("task1", 0, "noisy", 5, 0)
    with pytest.raises(ValueError, match="combined"):
        sd.subtask_demos("task2", 0, "deterministic", 5, 0)
    with pytest.raises(ValueError, match="combined"):
        sd.subtask_demos("task2", 0, "free-secondary-goal", 5, 0)
    with pytest.raises(ValueError, match="factor"):
        sd.subtask_demos("task1", 2, "deterministic", 5, 0)
    with pytest.raises(ValueError, match="scale"):
        sd.subtask_demos("task1", 0, "nominal-posture", 5, 0, scale=0.0)
    with pytest.raises(ValueError, match="scale"):
        sd.nominal_postures(3, 20, 0, scale=-1.0)


def test_nominal_postures_clipped_into_limits_and_spatial_demos_within_them(tmp_path):
    """The q_ref path honours the iiwa's joint limits: nominal postures are drawn within the via
    bounds, and every demonstration's whole motion s(t) q_v stays within the plant's limits
    (checked on the trajectories, independently of the solver's own bound test), even at a scale
    whose draws go far beyond them."""
    task = make_task("spatial-position")
    lo, hi = task.joint_limits
    raw = sd.nominal_postures(12, 7, 1, scale=3.0)
    clipped = sd.nominal_postures(12, 7, 1, scale=3.0, limits=(lo, hi))
    assert np.any((raw < lo) | (raw > hi))  # the draw leaves the limits ...
    assert np.all((clipped >= lo) & (clipped <= hi))  # ... its clip does not
    inside = (raw >= lo) & (raw <= hi)
    np.testing.assert_array_equal(clipped[inside], raw[inside])
    d = sd.subtask_demos("spatial-pose", 0, "nominal-posture", 8, 1, scale=3.0, cache_dir=tmp_path,
                         polish="none")
    assert np.all((d.Q >= lo - 1e-12) & (d.Q <= hi + 1e-12))
    assert np.abs(d.task.residual(d.q_v, d.X)).max() < 1e-9
    with pytest.raises(ValueError, match="limits"):
        sd.nominal_postures(3, 7, 0, limits=(hi, lo))


def test_a_registered_demonstrator_model_is_usable_by_name(cache):
    """One registration makes a demonstrator model usable by name (here a copy of the
    deterministic one under another name: the same set, recorded as made by the new model); a
    name registered twice is refused, an unknown one raises naming the registered models."""
    sd.register_demonstrator("toy-copy", "line", sd.DEMONSTRATORS["deterministic"].generate,
                             False, summary="the deterministic model under another name")
    try:
        d = sd.subtask_demos("task1", 0, "toy-copy", N, 7, cache_dir=cache)
        ref = sd.subtask_demos("task1", 0, "deterministic", N, 7, cache_dir=cache)
        np.testing.assert_array_equal(d.W, ref.W)
        assert d.metadata["variability"]["model"] == "toy-copy"
        assert sd.sub_task_names("task1", "toy-copy") == sd.sub_task_names("task1", "deterministic")
        with pytest.raises(ValueError, match="demonstrator model 'toy-copy' is registered already"):
            sd.register_demonstrator("toy-copy", "line", sd.DEMONSTRATORS["deterministic"].generate,
                                     False)
        with pytest.raises(ValueError, match="unknown demonstrator model 'toy'; .*toy-copy"):
            sd.subtask_demos("task1", 0, "toy", N, 7, cache_dir=cache)
    finally:
        dict.pop(sd.DEMONSTRATORS, "toy-copy")
    assert "toy-copy" not in sd.DEMONSTRATORS and "toy-copy" not in sd.VARIABILITY
