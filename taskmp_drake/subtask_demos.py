"""Sub-task demonstrations with variability: what makes separately trained TaskMPs composable.

A factor of a product (Sec. 4) is a TaskMP p(w | x_m) trained on demonstrations of one sub-task
m. The product can meet every combination of sub-tasks only if each factor keeps freedom in what
its own sub-task leaves free. That freedom comes from the demonstrator: a demonstrator who always
picks the same posture for the same x_m leaves none, and the product of two such factors is a
compromise that meets neither sub-task.

Two families of sub-tasks (``Demonstrator.family``):

``"line"`` -- the thesis's setting (``tasks.SUB_TASKS``)
    Task1's ``task1-y11`` keeps *both* points on the line x = x_c and prescribes one height (the
    mirror for ``task1-yee``; Task3 likewise). Every demonstration of such a sub-task already
    meets the whole combined task at its own heights, so composing them is not reuse of
    primitives demonstrated separately.
``"point"`` -- sub-tasks that constrain only their own point (``point_tasks.POINT_SUB_TASKS``)
    ``task1-y11-point``: tip 11 at (x_c, y_11), the end-effector free; the spatial sub-tasks as
    they are. Composing their primitives is reuse.

Demonstrator models (:data:`DEMONSTRATORS`, one registry entry each; every set has its own seed
and is a cached, validated :class:`~taskmp_drake.demos.DemoSet`):

``"deterministic"`` / ``"point-deterministic"``
    The failing baseline: the minimum-effort demonstration of the sub-task itself, i.e. the
    minimum-norm posture meeting it (``demos.generate_demos`` on the sub-task). For one x_m the
    posture is fixed: no freedom that correlates with the free variables.
``"nominal-posture"`` / ``"point-nominal-posture"``
    Minimum-norm about a random nominal posture: ``min |q_v - q_ref|^2`` subject to the
    sub-task, with ``q_ref ~ N(0, scale^2 I)`` drawn per demonstration (the demonstrator's
    comfortable posture differs between demonstrations), then the minimum-effort motion
    ``q(t) = s(t) q_v`` from rest to that posture and back. The free variables follow the
    nominal posture. Solved and cached by ``generate_demos(..., q_ref=...)``.
``"free-secondary-goal"`` (point sub-tasks)
    The demonstrator also aims at a random goal for every point the sub-task leaves free, drawn
    uniformly from a box fixed by the arm's reach alone (``point_tasks.GOAL_BOX``; spatial: a
    random orientation from a wide range for ``spatial-position``, a random position from a wide
    box for ``spatial-orientation``), without reference to any other sub-task, and makes the
    minimum-effort motion meeting the sub-task and the goal (``generate_demos`` on the goal task
    ``point_tasks.GOAL_TASKS[sub]``, cached as any other); only the sub-task's variable is
    recorded.
``"hidden-label"`` (line sub-tasks; a *reference row, never evidence of reuse*)
    The combined task's demonstration set (``generate_demos`` on the combined task, the
    sub-task's own seed) with the other sub-tasks' labels dropped: split-mode data on another
    seed. (Called ``secondary-goal`` in earlier versions.)

Every model returns a DemoSet whose task is the sub-task and whose ``X`` holds only the sub-task's
variable(s); ``metadata["variability"]`` says which model and seed made it.
"""

import dataclasses

import numpy as np

from taskmp_drake._checks import check_int, check_positive
from taskmp_drake.demos import DemoSet, generate_demos, via_limits
from taskmp_drake.point_tasks import GOAL_TASKS, POINT_SUB_TASKS
from taskmp_drake.registry import Registry
from taskmp_drake.tasks import SUB_TASKS, make_task

__all__ = ["DEMONSTRATORS", "VARIABILITY", "Demonstrator", "register_demonstrator",
           "sub_task_names", "subtask_demos", "nominal_postures", "combined_share"]

#: Standard deviation (rad) of every joint of the random nominal posture.
NOMINAL_SCALE = 0.3
#: Largest residual (absolute, per row) of a recorded sub-task set on its sub-task.
RECORDED_TOL = 1e-8
#: Largest residual (absolute, per row) that counts as meeting the combined task.
COMBINED_TOL = 1e-6


def _meta(d, **variability):
    return dict(d.metadata, variability=variability)


def _with(d, X, meta):
    return DemoSet(X=X, q_v=d.q_v, times=d.times, Q=d.Q, W=d.W, costs=d.costs, metadata=meta)


def _deterministic(sub, combined, n, seed, kw, scale):
    d = generate_demos(make_task(sub), n, seed, **kw)
    return _with(d, d.X, _meta(d, seed=seed))


def _nominal(sub, combined, n, seed, kw, scale):
    task = make_task(sub)
    q_ref = nominal_postures(n, task.n_links, seed, scale, limits=via_limits(task))
    d = generate_demos(task, n, seed, q_ref=q_ref, **kw)
    return _with(d, d.X, _meta(d, seed=seed, scale=scale, median_distance=float(
        np.median(np.linalg.norm(d.q_v - q_ref, axis=1)))))


def _recorded(full, sub_task, source_name, seed, extra):
    """``full`` (a DemoSet of a task containing the sub-task's rows) with only the sub-task's
    columns of X kept; the derived set's configuration names what was kept (it is derived from a
    cached set, not cached itself)."""
    cols = [list(full.task.variable_names).index(v) for v in sub_task.variable_names]
    col = cols[0] if len(cols) == 1 else cols  # spatial sub-tasks record three columns
    X = full.X[:, cols]
    if np.abs(sub_task.residual(full.q_v, X)).max() > RECORDED_TOL:
        raise RuntimeError(f"{source_name} demonstrations do not meet {sub_task.name}")
    config = dict(full.metadata["config"], task=sub_task.config(),
                  recorded={"from": source_name, "column": col})
    return _with(full, X, dict(
        full.metadata, config=config, task=sub_task.config(),
        ranges={k: list(v) for k, v in sub_task.ranges.items()},
        variability={"seed": seed, **extra, "source": {
            "task": source_name, "cache_key": full.metadata.get("cache_key"),
            "recorded_column": col}}))


def _free_goal(sub, combined, n, seed, kw, scale):
    goal, sub_task = make_task(GOAL_TASKS[sub]), make_task(sub)
    full = generate_demos(goal, n, seed, **kw)
    return _recorded(full, sub_task, goal.name, seed, {"goal_ranges": {
        k: list(v) for k, v in goal.ranges.items() if k not in sub_task.variable_names}})


def _hidden_label(sub, combined, n, seed, kw, scale):
    full = generate_demos(make_task(combined), n, seed, **kw)
    return _recorded(full, make_task(sub), combined, seed, {})


@dataclasses.dataclass(frozen=True)
class Demonstrator:
    """One demonstrator model: its sub-task family and how it generates a set.

    ``generate(sub, combined, n, seed, demo_kwargs, scale)`` -> DemoSet of sub-task ``sub``;
    ``independent``: whether its sets are demonstrations of separate sub-tasks (False for the
    line family, whose every demonstration meets the combined task, and for hidden-label);
    ``reference``: a reference row (combined-task motions), never evidence of reuse.
    """

    name: str
    family: str
    generate: object
    independent: bool
    reference: bool = False
    summary: str = ""

    @property
    def sub_tasks(self):
        return SUB_TASKS if self.family == "line" else POINT_SUB_TASKS


#: The demonstrator models by name (module docstring), in the order the studies list them.
DEMONSTRATORS = Registry("demonstrator model")


def register_demonstrator(name, family, generate, independent, reference=False, summary=""):
    """Add demonstrator model ``name`` to :data:`DEMONSTRATORS`: one entry (a
    :class:`Demonstrator`) of its sub-task family, its generator and its documentation line."""
    return DEMONSTRATORS.register(name, Demonstrator(name, family, generate, independent,
                                                     reference, summary))


register_demonstrator("deterministic", "line", _deterministic, False,
                      summary="min-norm posture of the thesis's line sub-task")
register_demonstrator("hidden-label", "line", _hidden_label, False, reference=True,
                      summary="combined-task motions with the other labels dropped (reference)")
register_demonstrator("nominal-posture", "line", _nominal, False,
                      summary="min-distance to a random nominal posture, line sub-task")
register_demonstrator("free-secondary-goal", "point", _free_goal, True,
                      summary="min-effort motion to the point sub-task and a random goal for "
                      "the rest")
register_demonstrator("point-nominal-posture", "point", _nominal, True,
                      summary="min-distance to a random nominal posture, point sub-task")
register_demonstrator("point-deterministic", "point", _deterministic, True,
                      summary="min-norm posture of the point sub-task (failing baseline)")
#: The names of the shipped demonstrator models (the registry's state on import).
VARIABILITY = tuple(DEMONSTRATORS)


def sub_task_names(combined, variability):
    """The sub-task names of ``combined`` that demonstrator model ``variability`` demonstrates."""
    subs = DEMONSTRATORS.get(variability).sub_tasks
    if combined not in subs:
        raise ValueError(f"combined must be one of {sorted(subs)}, got {combined!r}")
    return subs[combined]


def subtask_demos(combined, factor, variability, n, seed, *, scale=NOMINAL_SCALE, cache_dir=None,
                  n_jobs=1, progress=False, use_cache=True, **demo_options):
    """Demonstrations of sub-task ``factor`` of ``combined`` under a demonstrator model.

    Parameters
    ----------
    combined : {"task1", "task3", "spatial-pose"}
        The combined task; its sub-tasks are ``sub_task_names(combined, variability)`` in column
        order.
    factor : int
        Which sub-task (Task1: 0 = y_11, 1 = y_ee; Task3: 0 = y_7, 1 = y_14, 2 = y_ee).
    variability : str
        The demonstrator model, a name of :data:`DEMONSTRATORS` (module docstring); an unknown
        one raises ValueError naming the registered ones.
    n : int
        Number of demonstrations.
    seed : int
        Seed of this set (task samples, goals, nominal postures, solver starts).
    scale : float
        Standard deviation (rad) of the nominal posture (nominal-posture models only).
    cache_dir, n_jobs, progress, use_cache
        As in :func:`~taskmp_drake.demos.generate_demos`.
    **demo_options
        Passed to ``generate_demos`` (``n_basis``, ``n_times``, solver options).

    Returns
    -------
    DemoSet
        ``X`` (n, dx_m) the sub-task's variable(s); ``task`` the sub-task.
    """
    model = DEMONSTRATORS.get(variability)
    subs = sub_task_names(combined, variability)
    factor = check_int("factor", factor, minimum=0, maximum=len(subs) - 1)
    n = check_int("n", n, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    scale = check_positive("scale", scale)
    kw = dict(cache_dir=cache_dir, n_jobs=n_jobs, progress=progress, use_cache=use_cache,
              **demo_options)
    d = model.generate(subs[factor], combined, n, seed, kw, scale)
    d.metadata["variability"] = {"model": variability, "family": model.family,
                                 "independent": model.independent, **d.metadata["variability"]}
    return d


def combined_share(demos, combined, tol=COMBINED_TOL):
    """Share of a sub-task set whose postures already meet the whole combined task at their own
    achieved values (1 for every line-family set; about 0 for an independent demonstrator).

    Parameters
    ----------
    demos : DemoSet
    combined : str
        The combined task's name.
    tol : float
        Largest absolute residual row that counts as met.
    """
    task = make_task(combined)
    r = task.residual(demos.q_v, task.achieved(demos.q_v))
    return float(np.mean(np.abs(r).max(axis=1) <= tol))


# ---------------------------------------------------------------------- nominal postures
def nominal_postures(n, n_links, seed, scale=NOMINAL_SCALE, limits=None):
    """The per-demonstration nominal postures ``q_ref ~ N(0, scale^2 I)``, shape (n, n_links).

    Drawn from their own stream (``default_rng([seed, 5])``), so the task samples of the same
    seed are unchanged. With ``limits`` (``(lo, hi)``, each (n_links,): the via-posture bounds of
    :func:`~taskmp_drake.demos.via_limits`, which keep the whole motion ``s(t) q_v`` within the
    joint limits) every posture is clipped into them: a demonstrator's comfortable posture is one
    the arm can take. The demonstrations themselves are kept within the limits by the solver
    either way; the clip only matters for draws beyond them (none at the default scale on the
    iiwa, whose tightest bound is 120 degrees).
    """
    n = check_int("n", n, minimum=1)
    n_links = check_int("n_links", n_links, minimum=1)
    scale = check_positive("scale", scale)
    rng = np.random.default_rng([check_int("seed", seed, minimum=0), 5])
    q_ref = rng.standard_normal((n, n_links)) * scale
    if limits is not None:
        lo, hi = (np.asarray(a, dtype=float) for a in limits)
        if lo.shape != (n_links,) or hi.shape != (n_links,) or np.any(lo > hi):
            raise ValueError(f"limits must be two ({n_links},) arrays with lo <= hi")
        q_ref = np.clip(q_ref, lo, hi)
    return q_ref
