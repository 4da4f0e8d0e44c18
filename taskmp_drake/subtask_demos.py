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
    nominal posture. Solved by :func:`solve_nominal` (batched Gauss-Newton steps of the
    linearised problem, several starts, second-order check) and cached through ``DemoSet``'s
    ``save``/``load`` with the configuration check (file ``demos_<sub-task>_<sha256[:20]>.npz``
    in the demonstration cache folder).

All three return a :class:`~taskmp_drake.demos.DemoSet` whose task is the sub-task and whose
``X`` holds only the sub-task's variable(s); ``metadata["variability"]`` says which model and
seed made it.
"""

import time
import warnings
from pathlib import Path

import numpy as np

from taskmp_drake._checks import as_float_array, check_int, check_positive
from taskmp_drake.tasks import SUB_TASKS, Task, make_task

__all__ = ["VARIABILITY", "subtask_demos", "solve_nominal", "nominal_config"]

VARIABILITY = ("deterministic", "secondary-goal", "nominal-posture")

#: Standard deviation (rad) of every joint of the random nominal posture.
NOMINAL_SCALE = 0.3
#: Perturbations (rad) of the nominal posture used as starts (0: the nominal posture itself).
NOMINAL_STARTS = (0.0, 0.1, 0.3, 0.5)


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
        ``n_basis``, ``n_times``, ``basis_kind``, ``ridge`` (all models) and the min-norm solver
        options of ``generate_demos`` (the first two models).

    Returns
    -------
    DemoSet
        ``X`` (n, dx_m) the sub-task's variable(s); ``task`` the sub-task.
    """
    from taskmp_drake.demos import DemoSet, generate_demos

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
        col = list(full.task.variable_names).index(sub_task.variable_names[0])
        X = full.X[:, [col]]
        # the combined demo meets the sub-task: its constraint rows are among the combined ones
        if np.abs(sub_task.residual(full.q_v, X)).max() > 1e-8:
            raise RuntimeError(f"{combined} demonstrations do not meet {sub}")
        # the set's configuration is the combined one with the recorded task in its place, so
        # DemoSet.task (derived from the configuration) is the sub-task
        config = dict(full.metadata["config"], task=sub_task.config())
        meta = dict(full.metadata, config=config, task=sub_task.config(),
                    ranges={k: list(v) for k, v in sub_task.ranges.items()},
                    variability={"model": variability, "seed": seed,
                                 "source": {"task": combined, "cache_key": full.metadata.get("cache_key"),
                                            "recorded_column": col}})
        return DemoSet(X=X, q_v=full.q_v, times=full.times, Q=full.Q, W=full.W, costs=full.costs,
                       metadata=meta)
    return _nominal_demos(make_task(sub), n, seed, check_positive("scale", scale), cache_dir,
                          progress, use_cache, **demo_options)


# ---------------------------------------------------------------------- nominal-posture solver
def solve_nominal(task, X, Q_ref, starts=NOMINAL_STARTS, seed=0, max_iter=200, tol=1e-11,
                  stat_tol=1e-8):
    """``min |q - q_ref|^2 s.t. task.residual(q, x) = 0`` for every row (batched, several starts).

    Iteration (the linearised problem solved exactly at every step): with ``r, J`` at q_k,
    ``q_{k+1} = q_ref - J^+ (r - J (q_k - q_ref))``, the point nearest q_ref on the constraint's
    tangent plane, damped by backtracking on ``|r|`` until it does not grow. A fixed point meets
    the KKT conditions (``r = 0`` and ``q - q_ref`` in the row space of J). Every converged point
    is then checked for second order (reduced Hessian ``Z^T (I + sum lam_i d^2 r_i) Z`` positive
    semi-definite, ``task.lagrangian_hessian``), and the nearest local minimum over the starts is
    kept.

    Parameters
    ----------
    task : Task
    X : array_like, shape (N, dim)
    Q_ref : array_like, shape (N, n_links)
        Nominal posture of every row.
    starts : sequence of float
        Start k is ``q_ref + starts[k] * e_k`` with ``e_k ~ N(0, I)`` from ``seed`` (0: q_ref).
    seed : int
    max_iter : int
    tol, stat_tol : float
        Converged when ``max |r| <= tol`` and the null-space part of ``q - q_ref`` is below
        ``stat_tol``.

    Returns
    -------
    result : dict
        ``q`` (N, n), ``solved`` (N,) bool (some start converged to a local minimum),
        ``distance`` (N,) ``|q - q_ref|``, ``residual`` (N,) max |r|, ``iterations`` (N,) of the
        kept start.
    """
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task, got {type(task).__name__}")
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    Q_ref = as_float_array("Q_ref", Q_ref, ndim=2, shape=(len(X), task.n_links))
    max_iter = check_int("max_iter", max_iter, minimum=1)
    starts = as_float_array("starts", starts, ndim=1)
    if starts.size == 0 or np.any(starts < 0):
        raise ValueError(f"starts must be a non-empty list of scales >= 0, got {starts.tolist()}")
    N, n = Q_ref.shape
    S = starts.size
    rng = np.random.default_rng([check_int("seed", seed, minimum=0), 11])
    E = rng.standard_normal((S, n)) * starts[:, None]  # shared perturbations, (S, n)
    XX = np.repeat(X, S, axis=0)
    RR = np.repeat(Q_ref, S, axis=0)
    q = RR + np.tile(E, (N, 1))
    it = np.zeros(N * S, dtype=int)
    active = np.ones(N * S, dtype=bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        qa, xa, ra = q[idx], XX[idx], RR[idx]
        r, J = task._evaluate(qa, xa, True)
        d = qa - ra
        JJt = J @ np.swapaxes(J, 1, 2)
        Jd = np.einsum("kmn,kn->km", J, d)
        # null-space part of d: d - J^T (J J^T)^-1 J d
        stat = np.abs(d - np.einsum("kmn,km->kn", J, _solve_spd(JJt, Jd))).max(-1)
        done = (np.abs(r).max(-1) <= tol) & (stat <= stat_tol)
        active[idx[done]] = False
        keep = ~done
        idx, qa, xa, ra, r, J, JJt, Jd = (a[keep] for a in (idx, qa, xa, ra, r, J, JJt, Jd))
        if idx.size == 0:
            break
        target = ra - np.einsum("kmn,km->kn", J, _solve_spd(JJt, r - Jd))
        step = target - qa
        r0 = np.abs(r).sum(-1)
        alpha = np.ones(idx.size)
        new = qa + step
        for _ in range(10):  # backtrack rows whose residual grew a lot (far from the manifold)
            rn = np.abs(task._evaluate(new, xa, False)[0]).sum(-1)
            bad = ~np.isfinite(rn) | (rn > np.maximum(r0, 1e-6) * 2.0)
            if not bad.any():
                break
            alpha[bad] *= 0.5
            new[bad] = qa[bad] + alpha[bad, None] * step[bad]
        q[idx] = new
        it[idx] += 1
    r, J = task._evaluate(q, XX, True)
    d = q - RR
    JJt = J @ np.swapaxes(J, 1, 2)
    lam = -_solve_spd(JJt, np.einsum("kmn,kn->km", J, d))  # d + J^T lam = 0 at a KKT point
    stat = np.abs(d + np.einsum("kmn,km->kn", J, lam)).max(-1)
    res = np.abs(r).max(-1)
    H = np.eye(n) + task.lagrangian_hessian(q, lam)
    # null-space basis of J per row, from the complete QR of J^T
    Qf, _ = np.linalg.qr(np.swapaxes(J, 1, 2), mode="complete")
    Z = Qf[..., task.n_constraints:]
    min_eig = np.linalg.eigvalsh(np.swapaxes(Z, 1, 2) @ H @ Z)[:, 0]
    ok = (res <= tol * 10) & (stat <= stat_tol * 10) & (min_eig >= -1e-8) & np.all(np.isfinite(q), -1)
    dist = np.where(ok, np.linalg.norm(d, axis=1), np.inf).reshape(N, S)
    best = np.argmin(dist, axis=1)  # ties: the lowest start index
    rows = np.arange(N) * S + best
    return {"q": q[rows], "solved": np.isfinite(dist[np.arange(N), best]),
            "distance": dist[np.arange(N), best], "residual": res[rows], "iterations": it[rows]}


def _solve_spd(A, b):
    """Batched solve of (k, m, m) systems ``J J^T y = b`` for (k, m) right-hand sides.

    A tiny ridge (1e-12) keeps a singular posture (e.g. the straight arm, whose x rows vanish)
    from raising: its step is huge, the backtracking shrinks it or the start fails the final
    checks, and the other starts decide.
    """
    return np.linalg.solve(A + 1e-12 * np.eye(A.shape[-1]), b[..., None])[..., 0]


def nominal_config(task, n, seed, scale=NOMINAL_SCALE, n_basis=10, n_times=100, basis_kind="gaussian",
                   ridge=1e-10, max_iter=200):
    """Full configuration of a nominal-posture set (JSON-able); its SHA-256 is the cache key."""
    from taskmp_drake.demos import FORMAT_VERSION, _version

    return {
        "format_version": FORMAT_VERSION,
        "package_version": _version(),
        "task": task.config(),
        "n": n,
        "seed": seed,
        "basis": {"n_basis": n_basis, "kind": basis_kind, "ridge": ridge},
        "n_times": n_times,
        "variability": {"model": "nominal-posture", "scale": scale},
        "solver": {"method": "batched Gauss-Newton min |q - q_ref|^2 + second-order check",
                   "starts": list(NOMINAL_STARTS), "max_iter": max_iter},
    }


def _nominal_demos(task, n, seed, scale, cache_dir, progress, use_cache, n_basis=10, n_times=100,
                   basis_kind="gaussian", ridge=1e-10, max_iter=200, **ignored):
    from taskmp_drake.demos import DemoSet, config_key, default_cache_dir, profile_cost, time_profile
    from taskmp_drake.promp import Basis

    config = nominal_config(task, n, seed, scale, n_basis, n_times, basis_kind, ridge, max_iter)
    key = config_key(config)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir())
    path = path / f"demos_{task.name}_{key[:20]}.npz"
    if use_cache and path.exists():
        try:
            return DemoSet.load(path, expected_config=config)
        except ValueError as exc:
            warnings.warn(f"rebuilding the demo cache: {exc}", RuntimeWarning, stacklevel=3)
    t0 = time.perf_counter()
    X = task.sample(n, random_state=seed)
    Q_ref = np.random.default_rng([seed, 5]).standard_normal((n, task.n_links)) * scale
    sol = solve_nominal(task, X, Q_ref, seed=seed, max_iter=max_iter)
    q_v, solved = sol["q"], sol["solved"].copy()
    replacements = []
    for round_ in range(1, 4):  # unsolved rows get fresh (x, q_ref) from a separate stream
        bad = np.flatnonzero(~solved)
        if bad.size == 0:
            break
        rs = np.random.RandomState([seed, round_])
        X[bad] = task.sample(bad.size, random_state=rs)
        Q_ref[bad] = rs.standard_normal((bad.size, task.n_links)) * scale
        replacements += [{"index": int(i), "round": round_} for i in bad]
        sub = solve_nominal(task, X[bad], Q_ref[bad], seed=seed, max_iter=max_iter)
        q_v[bad], solved[bad] = sub["q"], sub["solved"]
    if not solved.all():
        raise RuntimeError(f"{int((~solved).sum())} of {n} {task.name} nominal-posture "
                           "demonstrations stayed unsolved after 3 replacement rounds")
    basis = Basis(n_basis, kind=basis_kind)
    times = np.linspace(0.0, 1.0, n_times)
    Q = np.einsum("t,nd->ntd", time_profile(times, task.via_time), q_v)  # (n, T, n_links)
    W = basis.weights(times, Q, ridge=ridge)
    costs = profile_cost(task.via_time) * np.sum(q_v**2, axis=1)
    meta = {
        "config": config, "cache_key": key, "task": task.config(),
        "ranges": {k: list(v) for k, v in task.ranges.items()},
        "arm": {"n_links": task.n_links, "link_length": task.link_length},
        "basis": {"n_basis": n_basis, "kind": basis_kind, "width": basis.width, "ridge": ridge},
        "solver": config["solver"], "seed": seed,
        "cost": {"definition": "int_0^1 |q''|^2 of q(t) = s(t) q_v, q_v = argmin |q - q_ref|^2",
                 "min": float(costs.min()), "median": float(np.median(costs)),
                 "max": float(costs.max())},
        "failures": {"n_replaced": len(replacements), "replacements": replacements},
        "variability": {"model": "nominal-posture", "seed": seed, "scale": scale,
                        "q_ref": Q_ref.tolist(),
                        "median_distance": float(np.median(np.linalg.norm(q_v - Q_ref, axis=1)))},
        "timings": {"total": time.perf_counter() - t0},
    }
    demos = DemoSet(X=X, q_v=q_v, times=times, Q=Q, W=W, costs=costs, metadata=meta)
    if use_cache:
        demos.save(path)
    return demos
