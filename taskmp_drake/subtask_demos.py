"""Sub-task demonstrations with variability: what makes separately trained TaskMPs composable.

A factor of a product (Sec. 4) is a TaskMP p(w | x_m) trained on demonstrations of one sub-task
m. The product can meet every combination of sub-tasks only if each factor keeps freedom in what
its own sub-task leaves free (Task1's y_11 sub-task leaves the end-effector height free). That
freedom comes from the demonstrator: a demonstrator who always picks the same posture for the same
x_m leaves none, and the product of two such factors is a compromise that meets neither sub-task.

Three demonstrator models (``VARIABILITY``), each with its own seeds:

``"deterministic"``
    The failing baseline (the package's behaviour before): the minimum-effort demonstration of
    the sub-task itself, i.e. the minimum-norm posture meeting the sub-task
    (``demos.generate_demos`` on the sub-task). For one x_m the posture is fixed, so the
    factor's p(w | x_m) has (regularised) prior covariance in every direction and no freedom that
    correlates with the free variable.
``"secondary-goal"``
    An unrecorded secondary goal: the demonstrator also aims at a random value of the free
    variables (for the y_11 sub-task: a random end-effector height on the line x = x_c), drawn
    uniformly from the combined task's box, and makes the minimum-effort motion to the posture
    meeting both; only the sub-task's variable is recorded. Physically: a person shown only "put
    the elbow here" still puts the hand somewhere, and where varies between demonstrations. The
    set is the combined task's demonstration set (``generate_demos`` on the combined task, cached
    as any other) with the other columns of x dropped -- from the sub-task's own seed, so two
    factors never see the same demonstrations.
``"nominal-posture"``
    Minimum-norm about a random nominal posture: ``min |q_v - q_ref|^2`` subject to the
    sub-task, with ``q_ref ~ N(0, scale^2 I)`` drawn per demonstration (the demonstrator's
    comfortable posture differs between demonstrations), then the minimum-effort motion
    ``q(t) = s(t) q_v`` from rest to that posture and back. The free variables follow the
    nominal posture. Solved and cached by ``generate_demos(..., q_ref=...)`` (the min-norm
    solver with the nominal posture as its origin; the postures' SHA-256 is in the cache key).

All three return a :class:`~taskmp_drake.demos.DemoSet` whose task is the sub-task and whose
``X`` holds only the sub-task's variable(s); ``metadata["variability"]`` says which model and
seed made it.
"""

import numpy as np

from taskmp_drake._checks import check_int, check_positive
from taskmp_drake.demos import DemoSet, generate_demos, via_limits
from taskmp_drake.tasks import SUB_TASKS, make_task

__all__ = ["VARIABILITY", "subtask_demos", "nominal_postures"]

VARIABILITY = ("deterministic", "secondary-goal", "nominal-posture")

#: Standard deviation (rad) of every joint of the random nominal posture.
NOMINAL_SCALE = 0.3


def _combined_and_sub(combined, factor):
    if combined not in SUB_TASKS:
        raise ValueError(f"combined must be one of {sorted(SUB_TASKS)}, got {combined!r}")
    subs = SUB_TASKS[combined]
    factor = check_int("factor", factor, minimum=0, maximum=len(subs) - 1)
    return combined, subs[factor], factor


def subtask_demos(combined, factor, variability, n, seed, *, scale=NOMINAL_SCALE, cache_dir=None,
                  n_jobs=1, progress=False, use_cache=True, **demo_options):
    """Demonstrations of sub-task ``factor`` of ``combined`` under a variability model.

    Parameters
    ----------
    combined : {"task1", "task3"}
        The combined task; its sub-tasks are ``tasks.SUB_TASKS[combined]`` in column order.
    factor : int
        Which sub-task (Task1: 0 = y_11, 1 = y_ee; Task3: 0 = y_7, 1 = y_14, 2 = y_ee).
    variability : {"deterministic", "secondary-goal", "nominal-posture"}
        The demonstrator model (module docstring).
    n : int
        Number of demonstrations.
    seed : int
        Seed of this set (task samples, secondary goals, nominal postures, solver starts).
    scale : float
        Standard deviation (rad) of the nominal posture (``"nominal-posture"`` only).
    cache_dir, n_jobs, progress, use_cache
        As in :func:`~taskmp_drake.demos.generate_demos`.
    **demo_options
        Passed to ``generate_demos`` (``n_basis``, ``n_times``, solver options).

    Returns
    -------
    DemoSet
        ``X`` (n, dx_m) the sub-task's variable(s); ``task`` the sub-task.
    """
    combined, sub, factor = _combined_and_sub(combined, factor)
    if variability not in VARIABILITY:
        raise ValueError(f"variability must be one of {VARIABILITY}, got {variability!r}")
    n = check_int("n", n, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    kw = dict(cache_dir=cache_dir, n_jobs=n_jobs, progress=progress, use_cache=use_cache)
    if variability == "deterministic":
        d = generate_demos(make_task(sub), n, seed, **kw, **demo_options)
        meta = dict(d.metadata, variability={"model": variability, "seed": seed})
        return DemoSet(X=d.X, q_v=d.q_v, times=d.times, Q=d.Q, W=d.W, costs=d.costs, metadata=meta)
    if variability == "secondary-goal":
        full = generate_demos(make_task(combined), n, seed, **kw, **demo_options)
        sub_task = make_task(sub)
        cols = [list(full.task.variable_names).index(v) for v in sub_task.variable_names]
        col = cols[0] if len(cols) == 1 else cols  # spatial sub-tasks record three columns
        X = full.X[:, cols]
        # the combined demo meets the sub-task: its constraint rows are among the combined ones
        if np.abs(sub_task.residual(full.q_v, X)).max() > 1e-8:
            raise RuntimeError(f"{combined} demonstrations do not meet {sub}")
        # the derived set's configuration: the combined one with the sub-task and what was kept
        # (DemoSet.task reads the configuration); it is derived, not cached
        config = dict(full.metadata["config"], task=sub_task.config(),
                      recorded={"from": combined, "column": col})
        meta = dict(full.metadata, config=config, task=sub_task.config(),
                    ranges={k: list(v) for k, v in sub_task.ranges.items()},
                    variability={"model": variability, "seed": seed,
                                 "source": {"task": combined, "cache_key": full.metadata.get("cache_key"),
                                            "recorded_column": col}})
        return DemoSet(X=X, q_v=full.q_v, times=full.times, Q=full.Q, W=full.W, costs=full.costs,
                       metadata=meta)
    task = make_task(sub)
    q_ref = nominal_postures(n, task.n_links, seed, scale, limits=via_limits(task))
    d = generate_demos(task, n, seed, q_ref=q_ref, **kw, **demo_options)
    meta = dict(d.metadata, variability={
        "model": variability, "seed": seed, "scale": scale,
        "median_distance": float(np.median(np.linalg.norm(d.q_v - q_ref, axis=1)))})
    return DemoSet(X=d.X, q_v=d.q_v, times=d.times, Q=d.Q, W=d.W, costs=d.costs, metadata=meta)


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
