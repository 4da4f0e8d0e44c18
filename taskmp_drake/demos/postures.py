"""The full fast path of :func:`solve_postures`: random starts, warm-start passes, the Drake stage.

Stages 1-5 of the package docstring of :mod:`taskmp_drake.demos`, on a process pool or in-process
(the same chunks either way, so the result does not depend on ``n_jobs``).
"""

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_int
from taskmp_drake._threads import pin_blas_threads
from taskmp_drake.demos.plant_check import DRAKE_TOL, drake_residual_error, motion_within_plant_limits
from taskmp_drake.demos.polish import _polish
from taskmp_drake.demos.profile import rest_posture, via_limits
from taskmp_drake.demos.solver import (GN_ITERATIONS, GN_MAX_STEP, GN_TOL, _best_candidate,
                                       _check_q_ref, default_n_starts, gauss_newton,
                                       solve_min_norm, start_postures)
from taskmp_drake.sweep import exit_with_parent
from taskmp_drake.tasks import Task

#: Warm-start passes at most; they stop as soon as a pass improves no demo, and every pass after
#: the first re-solves only demos with a new or changed neighbour, so a high cap costs little.
MAX_PASSES = 50
#: Warm-start passes skip a neighbour's posture this close (max joint difference, rad) to the demo's
#: own: it lies in the basin of the minimum the demo already has (0 solves from every neighbour)
PASS_SKIP = 0.1
#: A certified posture with a joint this close (rad) to its via limit is re-solved by SNOPT with
#: the bounds, like an uncertified one
LIMIT_MARGIN = 1e-6
POLISH_MODES = ("certify", "snopt", "verify", "none")
DRAKE_CHUNK = 256  # postures per Drake-check job (the unit of work on a process pool)
POLISH_JOB = 64  # demos per SNOPT-polish job (each job runs programs of POLISH_GROUP demos)
#: A candidate replaces a demo's posture when its distance to q_ref is lower by this (relative)
IMPROVEMENT = 1e-9
#: A demo stays solved when its via-constraint residual (the numpy one) is at most this at the end
FINAL_RESIDUAL = 1e-9


# ---------------------------------------------------------------------- parallel chunks
def _newton_chunk(args):
    """Gauss-Newton from the starts, then the Newton-KKT solve from its end points."""
    task, X, Q0, q_ref, opts, gn_iter = args
    Q1 = gauss_newton(task, X, Q0, q_ref=q_ref, max_iter=gn_iter, tol=GN_TOL,
                      max_step=getattr(task, "newton_max_step", None) or GN_MAX_STEP)
    out = solve_min_norm(task, X, Q1, q_ref=q_ref, **opts)
    keys = ("q", "residual", "local_min", "certified", "converged", "iterations")
    return {k: out[k] for k in keys}


def _polish_chunk(args):
    task, X, Q, q_ref, limits, from_outside = args
    return _polish(task, X, Q, q_ref=q_ref, limits=limits, from_outside=from_outside)


def _drake_chunk(args):
    task, X, Q = args
    return drake_residual_error(task, Q, X)


def _worker_init(parent_pid=None):
    pin_blas_threads(1)
    if parent_pid is not None:  # a killed parent must not leave its workers running

        exit_with_parent(parent_pid)


def _make_pool(n_jobs):
    """A spawn-context process pool with BLAS pinned to one thread per worker (None for 1 job)."""
    if n_jobs == 1:
        return None
    import multiprocessing as mp

    return ProcessPoolExecutor(n_jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(),))


def _map_chunks(fn, jobs, pool, progress, desc):
    """Run ``fn`` over ``jobs`` in order, in-process (pool None) or on the pool."""
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=desc, leave=False)
    results = []
    try:
        mapped = map(fn, jobs) if pool is None or len(jobs) == 1 else pool.map(fn, jobs)
        for res in mapped:
            results.append(res)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()
    return results


def _newton_batch(task, X, Q0, q_ref, opts, pool, progress, desc, chunk_rows, gn_iter):
    """Gauss-Newton (``gn_iter`` iterations at most) then solve_min_norm over fixed-size row
    chunks (the same chunks whatever n_jobs)."""
    jobs = [
        (task, X[i : i + chunk_rows], Q0[i : i + chunk_rows], q_ref[i : i + chunk_rows], opts,
         gn_iter)
        for i in range(0, len(X), chunk_rows)
    ]
    parts = _map_chunks(_newton_chunk, jobs, pool, progress, desc)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

# ---------------------------------------------------------------------- the full fast path
def _scaled(task, X):
    lo, hi = task.bounds()
    width = np.where(hi > lo, hi - lo, 1.0)
    return (X - lo) / width


def _neighbour_indices(task, X_query, X_ref, k):
    """Indices (Nq, k) of the k nearest reference points in range-scaled task space.

    A KD-tree query is deterministic for given data; equal distances keep the tree's fixed order.
    """
    from sklearn.neighbors import NearestNeighbors

    nn = NearestNeighbors(n_neighbors=min(k, len(X_ref)), algorithm="kd_tree")
    nn.fit(_scaled(task, X_ref))
    return nn.kneighbors(_scaled(task, X_query), return_distance=False)


def solve_postures(
    task: Task,
    X: ArrayLike,
    seed: int = 0,
    n_starts: int | None = None,
    n_neighbours=10,
    max_passes: int = MAX_PASSES,
    polish: str = "certify",
    max_iter: int = 100,
    n_jobs: int = 1,
    progress: bool = False,
    chunk_rows=4096,
    reference=None,
    q_ref: ArrayLike | None = None,
) -> dict:
    """Minimum-norm via postures for task variables X (the fast path; see the module docstring).

    With ``q_ref`` the posture minimises ``|q_v - q_ref|^2`` instead (a nominal posture per demo);
    the trajectory stays ``s(t) q_v``.

    Parameters
    ----------
    task : Task
    X : array_like, shape (N, dim)
        Task variables; every row must be reachable (``ValueError`` naming the rows otherwise).
    seed : int
        Seed of the shared random starts.
    n_starts : int, optional
        Random starts per demo (>= 1; default :func:`default_n_starts`).
    n_neighbours : int
        Neighbours per demo in each warm-start pass (0 disables the passes).
    max_passes : int
        Maximum number of warm-start passes (default :data:`MAX_PASSES`: in practice the passes
        stop when no demo improves; three passes were not always enough, see RESULTS.md).
    polish : {"certify", "snopt", "verify", "none"}
        The Drake stage (module docstring, item 4). ``"certify"`` (default): the plant check of
        every demo, SNOPT only for demos without the Newton-KKT certificate or near a joint limit,
        and the search on the joint limits; ``"snopt"``: SNOPT from every demo, then the plant
        check, and the limit search; ``"verify"``: the plant check only; ``"none"``: no Drake.
        A demo that fails the plant check is reported unsolved.
    max_iter : int
        Newton iterations per start.
    n_jobs : int
        Processes (1 = in-process). Results do not depend on it.
    progress : bool
        tqdm bars per stage.
    chunk_rows : int
        Rows (demo x start pairs) per chunk.
    reference : tuple (X_ref (R, dim), Q_ref (R, n)), optional
        Extra solved demos whose postures also serve as warm starts (used for replacements).
    q_ref : array_like, shape (n_links,) or (N, n_links), optional
        Nominal posture(s); default 0 (the minimum-norm posture). The random starts are
        ``q_ref + S`` (S the shared starts of :func:`start_postures`).

    Returns
    -------
    result : dict
        ``q_v`` (N, n); ``solved`` (N,) bool; ``norms`` (N,) |q_v - q_ref| (the minimised
        distance; |q_v| when q_ref is 0); ``residual`` (N,) max |r|;
        ``passes`` list of per-pass improvement counts; ``improved`` (N,) bool (any pass lowered
        the norm); ``polish_changed`` (N,) bool; ``timings`` dict (seconds per stage).
    """
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task, got {type(task).__name__}")
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    N = len(X)
    if N == 0:
        raise ValueError("X must hold at least one task variable")
    n_starts = default_n_starts(task) if n_starts is None else check_int("n_starts", n_starts, minimum=1)
    n_neighbours = check_int("n_neighbours", n_neighbours, minimum=0)
    max_passes = check_int("max_passes", max_passes, minimum=0)
    n_jobs = check_int("n_jobs", n_jobs, minimum=1)
    chunk_rows = check_int("chunk_rows", chunk_rows, minimum=1)
    if polish not in POLISH_MODES:
        raise ValueError(
            f"polish must be one of {', '.join(map(repr, POLISH_MODES))}, got {polish!r}")
    reach = task.reachable(X)
    if not np.all(reach):
        bad = np.flatnonzero(~reach)
        shown = "; ".join(f"#{i}: {X[i].tolist()}" for i in bad[:5])
        raise ValueError(
            f"{bad.size} of {N} task variables are out of reach for {task.name} "
            f"({task.n_links} links): {shown}{' ...' if bad.size > 5 else ''}"
        )
    q_ref = _check_q_ref(rest_posture(task) if q_ref is None else q_ref, N, task.n_links)
    opts = {"max_iter": check_int("max_iter", max_iter, minimum=1)}
    pool = _make_pool(n_jobs)
    try:
        return _solve_postures(task, X, seed, n_starts, n_neighbours, max_passes, polish, opts,
                               pool, progress, chunk_rows, reference, q_ref)
    finally:
        if pool is not None:
            pool.shutdown()


@dataclass
class _Search:
    """The state of one :func:`solve_postures` run, passed from phase to phase.

    ``q_v``, ``solved``, ``cert`` and ``norm`` hold every demo's best posture so far, whether it
    is solved, whether it has the Newton-KKT certificate, and its distance to ``q_ref``;
    ``q_any`` and ``norm_any`` the lowest local minimum ignoring the joint limits (tasks with
    limits only).
    """

    task: Task
    X: np.ndarray
    q_ref: np.ndarray
    opts: dict
    pool: object
    progress: bool
    chunk_rows: int
    limits: tuple | None
    q_v: np.ndarray = None
    solved: np.ndarray = None
    cert: np.ndarray = None
    norm: np.ndarray = None
    q_any: np.ndarray = None
    norm_any: np.ndarray = None
    start_stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def newton(self, X, Q0, q_ref, desc):
        """:func:`_newton_batch` with this run's options, pool and chunks."""
        return _newton_batch(self.task, X, Q0, q_ref, self.opts, self.pool, self.progress, desc,
                             self.chunk_rows, GN_ITERATIONS)

    def inside(self, Q):
        """Whether each posture of Q (k, n) lies within the via limits."""
        return np.all((Q >= self.limits[0]) & (Q <= self.limits[1]), axis=1)


def _solve_postures(task, X, seed, n_starts, n_neighbours, max_passes, polish, opts, pool,
                    progress, chunk_rows, reference, q_ref):
    run = _Search(task, X, q_ref, opts, pool, progress, chunk_rows, via_limits(task))
    t0 = time.perf_counter()
    _random_starts(run, seed, n_starts)
    run.timings["random_starts"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    passes, improved = _warm_start_passes(run, n_neighbours, max_passes, reference)
    run.timings["warm_start_passes"] = time.perf_counter() - t0
    polish_changed = _drake_stage(run, polish)
    if run.limits is not None:
        t0 = time.perf_counter()
        _limit_search(run, polish)
        run.timings["limits"] = time.perf_counter() - t0
    q_v, solved = run.q_v, run.solved
    residual = np.abs(task.residual(q_v, X)).max(axis=1)
    solved &= residual <= FINAL_RESIDUAL
    if run.limits is not None:
        solved &= run.inside(q_v)
    return {
        "q_v": q_v,
        "solved": solved,
        "norms": np.linalg.norm(q_v - q_ref, axis=1),
        "residual": residual,
        "passes": passes,
        "improved": improved,
        "polish_changed": polish_changed,
        "start_stats": run.start_stats,
        "timings": run.timings,
    }


def _random_starts(run, seed, n_starts):
    """Phase 1: every demo from the shared random starts, all demos x starts in one batch."""
    X, q_ref, limits = run.X, run.q_ref, run.limits
    N, n = len(X), run.task.n_links
    S = start_postures(n, n_starts, seed)  # (K, n)
    XX = np.repeat(X, n_starts, axis=0)
    RR = np.repeat(q_ref, n_starts, axis=0)
    QQ = np.tile(S, (N, 1)) + RR
    out = run.newton(XX, QQ, RR, "random starts")
    norms = np.linalg.norm(out["q"] - RR, axis=1).reshape(N, n_starts)
    ok = out["local_min"].reshape(N, n_starts)
    if limits is not None:
        inside = run.inside(out["q"]).reshape(N, n_starts)
        # the lowest local minimum ignoring the limits: when it lies outside them, the constrained
        # optimum may sit on the limits (handled by the bounded SNOPT polish below)
        any_best, any_found = _best_candidate(norms, ok)
        run.q_any = out["q"].reshape(N, n_starts, n)[np.arange(N), any_best]
        run.norm_any = np.where(any_found, norms[np.arange(N), any_best], np.inf)
        ok = ok & inside
    best, solved = _best_candidate(norms, ok)
    run.q_v = out["q"].reshape(N, n_starts, n)[np.arange(N), best]
    run.cert = solved & out["certified"].reshape(N, n_starts)[np.arange(N), best]
    run.norm = np.where(solved, norms[np.arange(N), best], np.inf)
    run.solved = solved
    run.start_stats.update({
        "local_min_fraction": float(ok.mean()),
        "median_iterations": float(np.median(out["iterations"])),
    })
    if limits is not None:
        run.start_stats["outside_limits_fraction"] = float(
            (out["local_min"].reshape(N, n_starts) & ~inside).mean())


def _warm_start_passes(run, n_neighbours, max_passes, reference):
    """Phase 2: passes from the nearest solved neighbours until no demo improves.

    Returns the per-pass improvement counts and which demos any pass improved.
    """
    N = len(run.X)
    passes, improved = [], np.zeros(N, dtype=bool)
    n_ref = 0 if reference is None else len(reference[0])
    prev_gid, changed = None, np.zeros(N + n_ref, dtype=bool)
    for _ in range(max_passes if n_neighbours > 0 else 0):
        found = _pass_neighbours(run, n_neighbours, reference, n_ref)
        if found is None:
            break
        ind, gid, Q_ref = found
        # A row whose warm starts are the same postures as in the previous pass would get the
        # same Newton results (rows are independent) and could not improve again: only rows with
        # a new neighbour or a neighbour whose posture changed are solved (same result, less work).
        if prev_gid is None or prev_gid.shape != gid.shape:
            rows = np.arange(N)
        else:
            rows = np.flatnonzero(np.any(gid != prev_gid, axis=1) | np.any(changed[gid], axis=1))
        prev_gid = gid
        changed[:] = False
        if rows.size == 0:
            passes.append(0)
            break
        better = _warm_start_pass(run, rows, Q_ref[ind[rows]])
        improved |= better
        changed[:N] = better
        passes.append(int(better.sum()))
        if not better.any():
            break
    return passes, improved


def _pass_neighbours(run, n_neighbours, reference, n_ref):
    """The k nearest solved other demos of every demo: ``(ind (N, k), gid (N, k), Q_ref)``.

    ``ind`` indexes the pool ``Q_ref`` of solved postures (then the reference's); ``gid`` names
    each neighbour across passes (demo index, or N + reference index). None when no demo has a
    neighbour.
    """
    X, solved, N = run.X, run.solved, len(run.X)
    X_ref, Q_ref, ref_ids = X[solved], run.q_v[solved], np.flatnonzero(solved)
    if reference is not None:  # extra solved demos (never the query itself)
        X_ref = np.concatenate([X_ref, reference[0]])
        Q_ref = np.concatenate([Q_ref, reference[1]])
        ref_ids = np.concatenate([ref_ids, np.full(n_ref, -1)])
    ref_gid = np.concatenate([np.flatnonzero(solved), N + np.arange(n_ref)])
    k = min(n_neighbours, len(X_ref) - 1)
    if k < 1:
        return None
    ind = _neighbour_indices(run.task, X, X_ref, k + 1)  # (N, k + 1)
    own = ref_ids[ind] == np.arange(N)[:, None]
    # drop the demo itself (at most once per row), keep the k nearest others in order
    order = np.argsort(own, axis=1, kind="stable")
    ind = np.take_along_axis(ind, order, axis=1)[:, :k]  # (N, k)
    return ind, ref_gid[ind], Q_ref


def _warm_start_pass(run, rows, starts):
    """One pass over ``rows`` from their neighbours' postures ``starts`` (Nr, k, n); the demos
    whose norm dropped (by more than :data:`IMPROVEMENT`), (N,) bool, updated in ``run``."""
    X, q_ref, solved, q_v = run.X, run.q_ref, run.solved, run.q_v
    N, n = len(X), run.task.n_links
    Nr, k = starts.shape[:2]
    # a neighbour's posture within PASS_SKIP (max joint difference) of the demo's own posture
    # lies in the basin of the demo's own minimum: solving from it is skipped
    todo = ~(solved[rows, None]
             & (np.abs(starts - q_v[rows, None, :]).max(-1) < PASS_SKIP)).reshape(-1)
    XX = np.repeat(X[rows], k, axis=0)[todo]
    RR = np.repeat(q_ref[rows], k, axis=0)
    q_all = np.zeros((Nr * k, n))
    ok_all = np.zeros(Nr * k, dtype=bool)
    cert_all = np.zeros(Nr * k, dtype=bool)
    if todo.any():
        out = run.newton(XX, starts.reshape(Nr * k, n)[todo], RR[todo], "warm starts")
        q_all[todo], ok_all[todo], cert_all[todo] = out["q"], out["local_min"], out["certified"]
    cand_norms = np.linalg.norm(q_all - RR, axis=1).reshape(Nr, k)
    cand_ok = ok_all.reshape(Nr, k)
    if run.limits is not None:
        cand_ok &= run.inside(q_all).reshape(Nr, k)
    cbest, cfound = _best_candidate(cand_norms, cand_ok)
    cnorm = np.where(cfound, cand_norms[np.arange(Nr), cbest], np.inf)
    better_r = cfound & (~solved[rows] | (cnorm < run.norm[rows] * (1 - IMPROVEMENT)))
    better = np.zeros(N, dtype=bool)
    better[rows[better_r]] = True
    q_v[better] = q_all.reshape(Nr, k, n)[np.flatnonzero(better_r), cbest[better_r]]
    run.cert[better] = cert_all.reshape(Nr, k)[np.flatnonzero(better_r), cbest[better_r]]
    run.norm[better] = cnorm[better_r]
    solved |= better
    return better


def _drake_stage(run, polish):
    """Phase 3: the SNOPT polish (every demo with "snopt"; with "certify" only the demos without
    the second-order certificate or near a joint limit), then the plant check of every demo.

    Returns which demos the polish changed, (N,) bool.
    """
    task, X, q_ref, limits = run.task, run.X, run.q_ref, run.limits
    q_v, solved, stats = run.q_v, run.solved, run.start_stats
    t0 = time.perf_counter()
    polish_changed = np.zeros(len(X), dtype=bool)
    stats["snopt_polished"] = 0
    if polish in ("certify", "snopt") and solved.any():
        todo = solved.copy()
        if polish == "certify":
            todo &= ~run.cert
            if limits is not None:
                todo |= solved & np.any((q_v - limits[0] < LIMIT_MARGIN)
                                        | (limits[1] - q_v < LIMIT_MARGIN), axis=1)
        ids = np.flatnonzero(todo)
        stats["snopt_polished"] = int(ids.size)
        if ids.size:
            parts = _polish_jobs(run, ids, q_v[ids], False, "drake snopt")
            q_v[ids] = np.concatenate([p["q"] for p in parts])
            polish_changed[ids] = np.concatenate([p["changed"] for p in parts])
            solved[ids[~np.concatenate([p["feasible"] for p in parts])]] = False
    run.timings["drake_snopt"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    stats["drake_check_failed"] = 0
    if polish != "none" and solved.any():
        ids = np.flatnonzero(solved)
        verified = _drake_check(task, X[ids], q_v[ids], run.pool, run.progress)
        solved[ids[~verified]] = False
        stats["drake_check_failed"] = int((~verified).sum())
    run.timings["drake_check"] = time.perf_counter() - t0
    return polish_changed


def _polish_jobs(run, ids, Q0, from_outside, desc):
    """:func:`_polish` of the demos ``ids`` from ``Q0`` in jobs of :data:`POLISH_JOB` demos."""
    X, q_ref = run.X, run.q_ref
    jobs = [(run.task, X[ids[i : i + POLISH_JOB]], Q0[i : i + POLISH_JOB],
             q_ref[ids[i : i + POLISH_JOB]], run.limits, from_outside)
            for i in range(0, ids.size, POLISH_JOB)]
    return _map_chunks(_polish_chunk, jobs, run.pool, run.progress, desc)


def _limit_search(run, polish):
    """Phase 4, joint limits: where a lower local minimum lies outside them, the constrained
    optimum may sit on a limit; SNOPT with the bounds from that minimum clipped to them looks
    for it (the postures it finds pass the plant check too)."""
    X, q_ref, limits, q_v, solved = run.X, run.q_ref, run.limits, run.q_v, run.solved
    norm = np.where(solved, np.linalg.norm(q_v - q_ref, axis=1), np.inf)
    ids = np.flatnonzero(run.norm_any < norm * (1 - IMPROVEMENT))
    run.start_stats["limit_candidates"] = int(ids.size)
    run.start_stats["limit_improved"] = 0
    if polish in ("certify", "snopt") and ids.size:
        Q0 = np.clip(run.q_any[ids], limits[0], limits[1])
        parts = _polish_jobs(run, ids, Q0, True, "limits")
        q_b = np.concatenate([p["q"] for p in parts])
        ok_b = np.concatenate([p["feasible"] & p["changed"] for p in parts])
        better = ok_b & (np.linalg.norm(q_b - q_ref[ids], axis=1) < norm[ids] * (1 - IMPROVEMENT))
        if better.any():  # the plant check of the postures found on the limits
            better[better] = _drake_check(run.task, X[ids[better]], q_b[better], run.pool,
                                          run.progress)
        q_v[ids[better]] = q_b[better]
        solved[ids[better]] = True
        run.start_stats["limit_improved"] = int(better.sum())


def _drake_check(task, X, Q, pool, progress):
    """:func:`drake_residual_error` <= :data:`DRAKE_TOL` per posture, in chunks (on the pool)."""
    jobs = [(task, X[i : i + DRAKE_CHUNK], Q[i : i + DRAKE_CHUNK])
            for i in range(0, len(X), DRAKE_CHUNK)]
    err = np.concatenate(_map_chunks(_drake_chunk, jobs, pool, progress, "drake check"))
    ok = err <= DRAKE_TOL
    if getattr(task, "joint_limits", None) is not None:
        ok &= motion_within_plant_limits(task, Q)
    return ok
