"""Optimal via-point demonstrations and their datasets (Sec. 3.4, 6).

Cost and structure
------------------
A demonstration minimises ``J[q] = int_0^1 |q''(t)|^2 dt`` subject to ``q(0) = q(1) = 0``,
``q'(0) = q'(1) = 0`` (rest at both ends) and the task's via constraint on ``q(t_v)`` only. The
problem separates per joint: with the via posture ``q_v`` fixed, every joint follows the same scalar
profile, ``q(t) = s(t) q_v``, where ``s`` minimises ``int s''^2`` subject to
``s(0) = s'(0) = s(1) = s'(1) = 0`` and ``s(t_v) = 1`` (:func:`time_profile`). So
``J = c(t_v) |q_v|^2`` with ``c(t_v) = 3 / (t_v (1 - t_v))^3`` (:func:`profile_cost`, 192 at 0.5),
and the optimal demonstration is the *minimum-norm posture* meeting the via constraint. An arm whose
rest posture ``q_rest`` is not 0 (a task attribute, :func:`rest_posture`) rests there at both ends:
with ``q = q_rest + d`` the same holds for d, so ``q(t) = q_rest + s(t) (q_v - q_rest)``,
``J = c(t_v) |q_v - q_rest|^2``, and the solver's nominal posture defaults to ``q_rest``.

Derivation of s: each side of t_v is a cubic (Euler-Lagrange ``s'''' = 0``) with the end values
and slopes fixed, i.e. a Hermite cubic with the unknown via slope v. The energy of a Hermite cubic
on an interval of length h rising by D with end slopes m0, m1 is
``12 D^2/h^3 - 12 D (m0 + m1)/h^2 + 4 (m0^2 + m0 m1 + m1^2)/h``. With a = t_v, b = 1 - t_v and
p = 1/a, q = 1/b the total is ``12 (p^3 + q^3) - 12 v (p^2 - q^2) + 4 v^2 (p + q)``; its minimiser is
``v = 3/2 (p - q)`` and its minimum ``3 (p + q)^3 = 3 / (a b)^3`` (since a + b = 1).

Fast solver (all demos x starts at once in numpy, then Drake)
-------------------------------------------------------------
1. Every (demo, start) pair is solved in two stages, all pairs at once. :func:`gauss_newton`: plain
   Gauss-Newton on the stationarity condition ``q = J^T mu`` (each step the point nearest the
   origin on the linearised constraint; one m x m solve per row and iteration) until its step
   falls below 1e-6 rad; then :func:`solve_min_norm`, a batched Newton-KKT iteration for
   ``min |q|^2 s.t. r(q) = 0`` from its end point: a range-space step ``-J^+ r`` plus a
   null-space Newton step on the exact Lagrangian Hessian ``I + sum_i lam_i d^2 r_i``
   (analytic, :meth:`Task.lagrangian_hessian`) with its reduced eigenvalues floored (modified
   Newton; where every eigenvalue is above the floor -- tested by a batched Cholesky factorisation
   -- that is a plain solve, and only the other rows pay for an eigendecomposition), and a
   backtracking line search on the l1 merit ``|q|^2/2 + mu |r|_1`` whose trial points get a
   second-order correction ``-J^+ r(trial)`` back towards the constraint manifold. Gauss-Newton
   iterations are cheap and are attracted only by local minima (a fixed point attracts iff the
   reduced Hessian's eigenvalues lie in (0, 2), so never a maximum or saddle); Newton converges
   quadratically from their end points, so the pair costs a fraction of Newton from a random
   start (per-stage times: ``benchmarks/bench_demos_fast.py``).
   Converged points are KKT points (``r = 0``, q in the row space of J); second-order sufficiency
   (reduced Hessian positive) is checked.
2. Starts: ``n_starts`` random postures shared by all demos (drawn from the seed, in mirrored pairs
   ``(s, -s)`` so mirror-image targets see mirror-image starts), so this stage's result depends on
   x and the seed only; by default ``max(8, n - m)`` of them, ``max(8, 6 (n - m))`` with joint
   limits (:func:`default_n_starts`: 16 on Task1, 8 on Task2 and the iiwa's pose, 24 on its
   position and orientation sub-tasks). The best candidate is the smallest norm; ties within 1e-9 relative go to
   the lowest start index.
3. Warm-start passes: every demo is re-solved from the postures of its ``n_neighbours`` nearest
   solved demos (task space scaled by the range widths) and keeps the result when its norm drops
   by more than 1e-9 relative; repeated until no demo changes (``max_passes`` is only a cap; a
   pass after the first re-solves only demos with a new or changed neighbour; a neighbour's
   posture within :data:`PASS_SKIP` of the demo's own lies in the basin of the minimum the demo
   already has and is not solved from). Fewer neighbours left Task1 demos above the best of many
   independent starts (RESULTS.md); mirror-image demos ``(mirror(x), -q)`` in the pool did not
   help at equal k. The
   passes only lower norms towards the best minimum found, so the same x gives the same demo in
   another set or order once they reach it (tested); the run itself is deterministic.
4. Drake stage, an independent check of every demonstration. The *plant check*
   (:func:`drake_residual_error`): each posture is set in a context of the task's
   ``MultibodyPlant`` and every row of the via constraint is rebuilt from Drake's forward
   kinematics and the task's row names (``constraint_names``), using neither the solver's numpy
   kinematics nor its residual code; a demo whose residual there exceeds :data:`DRAKE_TOL`
   counts as unsolved. The *SNOPT polish*: small ``MathematicalProgram`` s
   (``min |q|^2 s.t. r(q) = 0``, the analytic Jacobian in a custom constraint; 8 independent
   demos per program, see :func:`_polish`) solved by SNOPT from the Newton point, each result
   kept only when it is feasible to 1e-10 and not worse. With the default ``polish="certify"``
   SNOPT re-solves only the demos whose Newton-KKT point lacks the certificate (converged: ``|r| <= 1e-11``,
   ``|Z^T (q - q_ref)| <= 1e-9``; every reduced-Hessian eigenvalue above :data:`CERT_MIN_EIG`)
   or lies within :data:`LIMIT_MARGIN` of a joint limit: from a certified strict local minimum
   SNOPT returns the same point (the comparison is in RESULTS.md), so the re-solve adds cost and
   no check; the independent check is the plant's. ``"snopt"`` polishes every demo (then the
   plant check), ``"verify"`` runs the plant check only, ``"none"`` no Drake stage.
5. Joint limits (tasks with a ``joint_limits`` attribute, the spatial arm): only candidates within
   :func:`via_limits` (the limits scaled so that the whole motion ``s(t) q_v`` stays within
   them, :func:`profile_range`) are kept; the polish carries them as bounds; where the lowest
   local minimum found lies outside them, SNOPT with the bounds from that minimum clipped to them
   looks for a lower posture on the limits (``"certify"`` and ``"snopt"``; its results pass the
   plant check too). Tasks may cap the Newton step
   (``task.newton_max_step``; the iiwa's upright rest posture is singular).

Nominal postures: every stage takes ``q_ref`` (one per demo) and minimises ``|q_v - q_ref|^2``
instead; the trajectory stays ``s(t) q_v`` and the cost ``int |q''|^2``.

Failures are never dropped silently: an unreachable target raises ``ValueError`` naming it; an
unsolved one is reported by :func:`solve_postures` (``solved`` mask); :func:`generate_demos`
replaces unsolved samples by fresh draws from a separate seeded stream (``RandomState([seed, k])``
in round k = 1, 2, 3), records them in ``metadata["failures"]``, and raises ``RuntimeError`` if any
remain unsolved.

Datasets are cached as ``.npz`` (``allow_pickle=False``) with the metadata as an embedded JSON
string that carries the full configuration and SHA-256 hashes of every array and of the metadata
itself; a file whose hashes, shapes or configuration do not match is rebuilt, never used, and the
task and basis of a loaded set are rebuilt from the hashed configuration. Cache files are written
atomically (temporary file in the same folder, fsync, rename); an unwritable cache only warns.
"""

import functools
import hashlib
import json
import os
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_int, check_via_time
from taskmp_drake.arms import PlanarArm
from taskmp_drake.fileio import atomic_open, available_memory, check_writable_dir
from taskmp_drake.tasks import SPATIAL_KINDS, TASKS, Task, make_task, task_from_config
from taskmp_drake._paths import cache_dir, git_commit
from taskmp_drake._threads import pin_blas_threads
from taskmp_drake.promp import Basis
from taskmp_drake.sweep import exit_with_parent
import taskmp_drake

FORMAT_VERSION = 1
#: Version of the posture solver; part of every cache key, so a change of the generator's output
#: rebuilds stale caches. 2: joint limits, step cap and nominal postures (planar output unchanged);
#: 3: warm-start passes until no demo improves (at most 3 before); 4: Gauss-Newton before every
#: Newton-KKT solve, default starts max(8, n - m) (16 on Task1; max(8, 6 (n - m)) with joint
#: limits: 24 on the iiwa's sub-tasks), Cholesky-tested Newton steps, passes skip neighbour
#: postures in the demo's own basin; 5: the Drake stage checks every demo by its constraint
#: rebuilt from the plant's kinematics (:func:`drake_residual_error`) and the default
#: ``polish="certify"`` runs SNOPT only where the Newton-KKT certificate fails ("verify" no longer
#: evaluates the numpy constraint inside a Drake program; postures unchanged).
SOLVER_VERSION = 5
#: Warm-start passes at most; they stop as soon as a pass improves no demo, and every pass after
#: the first re-solves only demos with a new or changed neighbour, so a high cap costs little.
MAX_PASSES = 50
COST_TEXT = (
    "int_0^1 |q''(t)|^2 dt, q(0)=q(1)=0, q'(0)=q'(1)=0, via constraint at t_v; "
    "optimum q(t) = s(t) q_v, cost = 3/(t_v(1-t_v))^3 |q_v|^2"
)
#: Warm-start passes skip a neighbour's posture this close (max joint difference, rad) to the demo's
#: own: it lies in the basin of the minimum the demo already has (0 solves from every neighbour)
PASS_SKIP = 0.1
#: Gauss-Newton iterations before the Newton-KKT solve (:func:`gauss_newton`) and their step cap
GN_ITERATIONS = 30
GN_MAX_STEP = 0.5
GN_TOL = 1e-6  # a row leaves Gauss-Newton (linear convergence) once its step is this small
START_SCALES = (0.3, 0.6, 1.0)  # standard deviations (rad) of the random starts, cycled per pair
#: Second-order certificate of a Newton-KKT point (:func:`solve_min_norm`, ``certified``): every
#: eigenvalue of the reduced Hessian ``Z^T (I + sum lam_i d^2 r_i) Z`` above this (the objective's
#: own Hessian is the identity, so this is relative to it). Certified points skip SNOPT in the
#: default ``polish="certify"``; the others are re-solved by it.
CERT_MIN_EIG = 1e-6
#: Drake check: a demo is verified when the via-constraint residual rebuilt from Drake's
#: ``MultibodyPlant`` (:func:`drake_residual_error`) is at most this
DRAKE_TOL = 1e-9
#: A certified posture with a joint this close (rad) to its via limit is re-solved by SNOPT with
#: the bounds, like an uncertified one
LIMIT_MARGIN = 1e-6
POLISH_MODES = ("certify", "snopt", "verify", "none")


# ---------------------------------------------------------------------- time profile
def profile_range(via_time: float):
    """Smallest and largest value of the profile s(t) on [0, 1]: ``(s_min, s_max)``.

    Each piece is a cubic, so its extrema are at the ends of the piece or where its derivative (a
    quadratic in tau) vanishes; all of them are evaluated here exactly. At t_v = 0.5 the via slope
    v is 0 and both pieces rise monotonically to 1, so s(t) lies in [0, 1] and joint limits that
    hold at q_v and at 0 hold along the whole motion ``s(t) q_v``. For t_v != 0.5, v != 0 and s
    overshoots 1 on one side of t_v (s_max > 1), so the limits must hold at ``s_max q_v``
    (and at ``s_min q_v``): :func:`via_limits` scales them.
    """
    a = check_via_time(via_time)
    b = 1.0 - a
    v = 1.5 * (1.0 / a - 1.0 / b)
    cand = [0.0, a, 1.0]
    # left derivative * a: 6 tau - 6 tau^2 + (3 tau^2 - 2 tau) a v = tau (6 - 2 a v + (3 a v - 6) tau)
    # right derivative * b: 6 tau^2 - 6 tau + (3 tau^2 - 4 tau + 1) b v
    for coeffs, h, t0 in (((3 * a * v - 6, 6 - 2 * a * v, 0.0), a, 0.0),
                          ((6 + 3 * b * v, -6 - 4 * b * v, b * v), b, a)):
        for root in np.roots(coeffs):
            if abs(root.imag) < 1e-12 and 0.0 <= root.real <= 1.0:
                cand.append(t0 + h * root.real)
    s = time_profile(np.clip(np.array(cand), 0.0, 1.0), a)
    return float(s.min()), float(s.max())


def via_limits(task):
    """Bounds on the via posture that keep the whole motion within the task's joint limits.

    Returns ``(lo, hi)`` arrays of shape (n_links,) or None when the task has no finite limits
    (the planar arms). The motion is ``q(t) = q_rest + s(t) (q_v - q_rest)`` (``q_rest``: the
    task's rest posture, 0 unless it has one). With ``s(t)`` in ``[s_min, s_max]``
    (:func:`profile_range`, s_min <= 0 <= 1 <= s_max) and ``d = q_v - q_rest`` between the
    limits relative to the rest, ``lower - q_rest <= 0 <= upper - q_rest``, joint j stays within
    them iff ``s_max d_j <= upper_j - q_rest_j`` and ``s_min d_j >= lower_j - q_rest_j`` for
    d_j >= 0 (mirrored for d_j < 0).
    """
    limits = getattr(task, "joint_limits", None)
    if limits is None:
        return None
    lower, upper = (np.asarray(a, dtype=float) for a in limits)
    if not (np.all(np.isfinite(lower)) or np.all(np.isfinite(upper))):
        return None
    q_rest = rest_posture(task)
    if q_rest is not None:
        lower, upper = lower - q_rest, upper - q_rest
    if np.any(lower > 0) or np.any(upper < 0) or np.any(lower == upper):
        raise ValueError("joint limits must contain the rest posture "
                         f"({'q = 0' if q_rest is None else 'q_rest'}) with room to move")
    if np.any(lower == 0) or np.any(upper == 0):
        raise ValueError("the rest posture lies on a joint limit; choose a rest posture inside "
                         "the limits (Arm q_rest=)")
    s_min, s_max = profile_range(task.via_time)
    hi = upper / s_max
    lo = lower / s_max
    if s_min < 0:
        hi = np.minimum(hi, lower / s_min)
        lo = np.maximum(lo, upper / s_min)
    if q_rest is not None:
        lo, hi = lo + q_rest, hi + q_rest
    return lo, hi


def rest_posture(task):
    """The task's rest posture ``q_rest`` (n_links,), or None when it is q = 0 (every planar task,
    the iiwa14): demonstrations start and end there, ``q(t) = q_rest + s(t) (q_v - q_rest)``."""
    q_rest = getattr(task, "q_rest", None)
    if q_rest is None or not np.any(q_rest):
        return None
    return np.asarray(q_rest, dtype=float)


def profile_cost(via_time):
    """Minimum of ``int_0^1 s''^2`` with rest at both ends and ``s(t_v) = 1``: ``3/(t_v(1-t_v))^3``."""
    a = check_via_time(via_time)
    return 3.0 / (a * (1.0 - a)) ** 3


def time_profile(t: ArrayLike, via_time: float, derivative: int | Sequence[int] = 0) -> np.ndarray:
    """Optimal scalar profile s(t) (or its first/second derivative) of the via-point demos.

    Parameters
    ----------
    t : array_like, shape (T,)
        Times in [0, 1].
    via_time : float
        t_v in (0, 1).
    derivative : {0, 1, 2}

    Returns
    -------
    s : ndarray, shape (T,)
        Piecewise cubic, C^2, with ``s(0) = s(1) = 0``, zero slope at both ends and
        ``s(t_v) = 1``; slope at t_v ``v = 3/2 (1/t_v - 1/(1 - t_v))``.
    """
    a = check_via_time(via_time)
    t = as_float_array("t", t, ndim=1)
    if np.any(t < 0) or np.any(t > 1):
        raise ValueError("t must lie in [0, 1]")
    if isinstance(derivative, bool) or derivative not in (0, 1, 2):
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative!r}")
    b = 1.0 - a
    v = 1.5 * (1.0 / a - 1.0 / b)
    left = t <= a
    # left piece: Hermite from (0, 0, slope 0) to (a, 1, slope v), tau = t / a
    # right piece: Hermite from (a, 1, slope v) to (1, 0, slope 0), tau = (t - a) / b
    tau = np.where(left, t / a, (t - a) / b)
    h = np.where(left, a, b)
    if derivative == 0:
        sl = (3 * tau**2 - 2 * tau**3) + (tau**3 - tau**2) * a * v
        sr = (2 * tau**3 - 3 * tau**2 + 1) + (tau**3 - 2 * tau**2 + tau) * b * v
        return np.where(left, sl, sr)
    if derivative == 1:
        sl = (6 * tau - 6 * tau**2) + (3 * tau**2 - 2 * tau) * a * v
        sr = (6 * tau**2 - 6 * tau) + (3 * tau**2 - 4 * tau + 1) * b * v
        return np.where(left, sl, sr) / h
    sl = (6 - 12 * tau) + (6 * tau - 2) * a * v
    sr = (12 * tau - 6) + (6 * tau - 4) * b * v
    return np.where(left, sl, sr) / h**2


# ---------------------------------------------------------------------- batched Newton-KKT
def solve_min_norm(task: Task, X: ArrayLike, Q0: ArrayLike, max_iter: int = 100, tol: float = 1e-11,
                   stat_tol=1e-9, eig_floor=1e-2, correction=True, q_ref: ArrayLike | None = None,
                   max_step=None) -> tuple:
    """Batched Newton-KKT solve of ``min |q - q_ref|^2 s.t. task.residual(q, x) = 0`` per row.

    Parameters
    ----------
    task : Task
    X : array_like, shape (N, dim)
        Task variable of every problem.
    Q0 : array_like, shape (N, n_links)
        Start posture of every problem.
    max_iter : int
        Newton iterations per problem.
    tol : float
        Converged when ``max |r| <= tol`` and ``max |Z^T q| <= stat_tol`` (Z: null space of J).
    stat_tol : float
    eig_floor : float
        Reduced-Hessian eigenvalues are replaced by ``max(|e|, eig_floor)`` (modified Newton).
    correction : bool
        Apply a second-order correction ``-J^+ r(trial)`` to every line-search trial point (keeps
        full steps along the curved constraint manifold; cuts the slow tail of iterations).
    q_ref : array_like, shape (n_links,) or (N, n_links), optional
        Nominal posture of every problem (default 0: the minimum-norm posture). The objective's
        gradient is ``q - q_ref``; its Hessian (the identity) and hence the Lagrangian Hessian do
        not depend on ``q_ref``.
    max_step : float, optional
        Largest change of any joint per Newton step (radians); the step is scaled down to it.
        Default ``task.newton_max_step`` when the task defines one (the spatial arm, whose upright
        rest posture is singular: uncapped range steps there jump to far-away minima), else none.

    Returns
    -------
    result : dict
        ``q`` (N, n) final postures; ``residual`` (N,) max |r|; ``stationarity`` (N,)
        max |Z^T (q - q_ref)|;
        ``converged`` (N,) bool; ``local_min`` (N,) bool (converged and reduced Hessian positive
        semi-definite to -1e-8); ``certified`` (N,) bool (converged and every reduced-Hessian
        eigenvalue above :data:`CERT_MIN_EIG`: a strict local minimum, the certificate that lets
        the default Drake stage skip the SNOPT re-solve); ``iterations`` (N,) int.

    Notes
    -----
    Every problem's iterates depend on that problem alone (converged rows are frozen), so the
    result of a row does not depend on the other rows of the batch.
    """
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    q = as_float_array("Q0", Q0, ndim=2, shape=(len(X), task.n_links)).copy()
    N, n = q.shape
    q_ref = _check_q_ref(q_ref, N, n)
    if max_step is None:
        max_step = getattr(task, "newton_max_step", None)
    m = task.n_constraints
    mu = np.ones(N)
    active = np.ones(N, dtype=bool)
    iterations = np.zeros(N, dtype=int)
    alphas = 0.5 ** np.arange(12)
    # the KKT pieces of every row at its final iterate: each pass computes them at the current
    # point of every active row before any step, and a row leaves the loop (converged, or at
    # max_iter) right after such a pass, so the final test needs no second evaluation
    res, stat = np.empty(N), np.empty(N)
    lam_f, Z_f = np.empty((N, m)), np.empty((N, n, n - m))
    for _ in range(max_iter + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        qa, Xa, qra = q[idx], X[idx], q_ref[idx]
        r, J, Y, Z, R, lam = _kkt_pieces(task, qa, Xa, qra)
        ga = qa - qra  # gradient of the objective |q - q_ref|^2 / 2
        # (k, n - m, n) x (k, n) -> (k, n - m): null-space component of the gradient
        zq = np.einsum("kjn,kn->kj", np.swapaxes(Z, 1, 2), ga)
        res[idx], stat[idx] = np.abs(r).max(-1), np.abs(zq).max(-1, initial=0.0)
        lam_f[idx], Z_f[idx] = lam, Z
        done = (res[idx] <= tol) & (stat[idx] <= stat_tol)
        active[idx[done]] = False
        if np.all(done) or iterations[idx[0]] >= max_iter:
            break
        keep = ~done
        if not keep.all():  # (no copies while every row is still running)
            idx, qa, Xa, qra, ga, r, Y, Z, R, lam = (
                a[keep] for a in (idx, qa, Xa, qra, ga, r, Y, Z, R, lam)
            )
        H = np.eye(n) + task.lagrangian_hessian(qa, lam, check=False)  # (k, n, n)
        # range step: J dy = -r with dy in range(J^T) = span(Y): dy = -Y R^-T r
        dy = -np.einsum("knm,km->kn", Y, _solve(np.swapaxes(R, 1, 2), r))
        Zt = np.swapaxes(Z, 1, 2)
        Hr = Zt @ H @ Z  # (k, n-m, n-m) reduced Hessian
        # (k, n-m, n) x (k, n) -> (k, n-m): reduced gradient Z^T (q - q_ref + H dy)
        g = np.einsum("kjn,kn->kj", Zt, ga + np.einsum("kab,kb->ka", H, dy))
        dz = -_modified_newton_solve(Hr, g, eig_floor)
        d = dy + np.einsum("knj,kj->kn", Z, dz)
        if max_step is not None:  # cap the step's largest joint change (trust-region-like)
            d = d * np.minimum(1.0, max_step / np.maximum(np.abs(d).max(-1), 1e-300))[:, None]
        mu[idx] = np.maximum(mu[idx], 2.0 * np.abs(lam).max(-1) + 1e-3)
        mk = mu[idx]
        r1 = np.abs(r).sum(-1)
        merit0 = 0.5 * np.sum(ga**2, -1) + mk * r1
        slope = np.minimum(np.sum(ga * d, -1) - mk * r1, 0.0)
        # backtracking: try alpha = 1, 1/2, ... on the rows not yet accepted; near a solution
        # (|r| and |d| small) the full Newton step is taken without a line search (local
        # quadratic convergence); the final test still checks the KKT conditions.
        new_q = qa + d
        near = (np.abs(r).max(-1) < 1e-6) & (np.abs(d).max(-1) < 1e-3)
        todo = np.flatnonzero(~near)
        for j, alpha in enumerate(alphas):
            trial = qa[todo] + alpha * d[todo]
            finite = np.all(np.isfinite(trial), -1)
            # second-order correction back towards the constraint manifold: -J^+ r(trial),
            # with J from the current point (range basis Y, factor R)
            rt = np.zeros((todo.size, m))
            if correction:
                rt[finite] = task.residual(trial[finite], Xa[todo[finite]], check=False)
                corr = np.einsum("knm,km->kn", Y[todo], _solve(np.swapaxes(R[todo], 1, 2), rt))
                if max_step is not None:
                    corr = corr * np.minimum(
                        1.0, max_step / np.maximum(np.abs(corr).max(-1), 1e-300))[:, None]
                trial = trial - corr
            finite &= np.all(np.isfinite(trial), -1)
            accept = np.zeros(todo.size, dtype=bool)
            if finite.any():
                f = todo[finite]
                accept[finite] = _merit_ok(task, trial[finite], Xa[f], qra[f], mk[f], merit0[f],
                                           slope[f], alpha)
            if j == len(alphas) - 1:
                accept = finite  # no sufficient decrease: take the shortest finite step
            new_q[todo[accept]] = trial[accept]
            todo = todo[~accept]
            if todo.size == 0:
                break
        new_q[todo] = qa[todo]  # no finite step at all: stay (the row will not converge)
        q[idx] = new_q
        iterations[idx] += 1
    converged = (res <= tol) & (stat <= stat_tol) & np.all(np.isfinite(q), -1)
    # second-order tests of the converged rows: Z^T H Z + 1e-8 I positive definite <=> smallest
    # eigenvalue > -1e-8 (local_min); Z^T H Z - CERT_MIN_EIG I positive definite <=> smallest
    # eigenvalue above CERT_MIN_EIG (strict local minimum: the certificate)
    psd, strict = converged.copy(), converged.copy()
    c = np.flatnonzero(converged)
    if n > m and c.size:
        H = np.eye(n) + task.lagrangian_hessian(q[c], lam_f[c])
        Z = Z_f[c]
        Hr = np.swapaxes(Z, 1, 2) @ H @ Z
        eye = np.eye(n - m)
        strict[c] = _positive_definite(Hr - CERT_MIN_EIG * eye)
        # strictly above CERT_MIN_EIG implies above -1e-8: only the other rows need the PSD test
        weak = ~strict[c]
        psd[c[weak]] = _positive_definite(Hr[weak] + 1e-8 * eye)
    return {
        "q": q,
        "residual": res,
        "stationarity": stat,
        "converged": converged,
        "local_min": psd,
        "certified": strict,
        "iterations": iterations,
    }


def gauss_newton(task: Task, X: ArrayLike, Q0: ArrayLike, q_ref: ArrayLike | None = None,
                 max_iter: int = GN_ITERATIONS, max_step=GN_MAX_STEP, tol: float = GN_TOL) -> np.ndarray:
    """Batched Gauss-Newton on the stationarity condition ``q - q_ref = J^T mu`` (no curvature).

    Every step goes to the point nearest ``q_ref`` on the constraint linearised at q:
    ``q+ = q_ref + J^T (J J^T)^-1 (J (q - q_ref) - r)`` (one small m x m solve per row), capped at
    ``max_step`` radians per joint. It is Newton's method with the Lagrangian Hessian replaced by
    the identity, so an iteration costs one kinematics pass and no factorisation of the
    (n - m)-dimensional reduced Hessian; it converges (linearly) to KKT points whose reduced
    Hessian has its eigenvalues in (0, 2) -- local minima, not maxima or saddles -- and its
    end points are finished and certified by :func:`solve_min_norm`.

    Parameters
    ----------
    task : Task
    X : array_like, shape (N, dim)
    Q0 : array_like, shape (N, n_links)
    q_ref : array_like, shape (n_links,) or (N, n_links), optional
        Nominal postures (default 0).
    max_iter : int
        Iterations at most; a row stops when its step falls below ``tol`` (radians).
    max_step : float
    tol : float

    Returns
    -------
    Q : ndarray, shape (N, n_links)
        End points (a row whose step is not finite stays where it was).
    """
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    Q = as_float_array("Q0", Q0, ndim=2, shape=(len(X), task.n_links)).copy()
    q_ref = _check_q_ref(q_ref, len(X), task.n_links)
    active = np.arange(len(Q))
    eye = np.eye(task.n_constraints)
    for _ in range(max_iter):
        if active.size == len(Q):  # every row still running: views instead of copies
            qa, qra, Xa = Q, q_ref, X  # (read only: Q is written after the step is computed)
        else:
            qa, qra, Xa = Q[active], q_ref[active], X[active]
        r, J = task.residual_and_jacobian(qa, Xa, check=False)
        A = J @ np.swapaxes(J, 1, 2)  # (k, m, m)
        # a relative 1e-13 ridge keeps exactly singular postures (the iiwa upright) solvable
        A += (1e-13 * np.einsum("kii->k", A) + 1e-300)[:, None, None] * eye
        b = np.einsum("kmn,kn->km", J, qa - qra) - r
        d = qra + np.einsum("kmn,km->kn", J, _solve(A, b)) - qa
        size = np.abs(d).max(-1)
        d *= np.minimum(1.0, max_step / np.maximum(size, 1e-300))[:, None]
        finite = np.isfinite(size)
        Q[active[finite]] = qa[finite] + d[finite]
        active = active[finite & (size > tol)]
        if active.size == 0:
            break
    return Q


def _check_q_ref(q_ref, N, n):
    """Nominal postures as an (N, n) array (zeros when None); ``ValueError`` on a bad shape."""
    if q_ref is None:
        return np.zeros((N, n))
    q_ref = as_float_array("q_ref", q_ref)
    if q_ref.shape not in ((n,), (N, n)):
        raise ValueError(f"q_ref must have shape ({n},) or ({N}, {n}), got {q_ref.shape}")
    if not np.all(np.isfinite(q_ref)):
        raise ValueError("q_ref must be finite")
    return np.broadcast_to(q_ref, (N, n)).copy()


def _batched_cholesky(A):
    """Lower Cholesky factors of a stack of symmetric matrices and which of them are positive definite.

    Parameters
    ----------
    A : ndarray, shape (k, p, p)

    Returns
    -------
    L : ndarray, shape (k, p, p)
        ``L L^T = A`` where ``ok``; meaningless elsewhere (failed pivots are replaced by 1).
    ok : ndarray, shape (k,) bool
        Every pivot was positive (A positive definite up to round-off).

    Why not ``numpy.linalg.cholesky``: on a stack it raises when any one matrix is not positive
    definite; this column loop (p steps of batched vector operations) reports it per matrix and is
    several times cheaper than the batched ``eigh`` it replaces for the small p of the posture solve.
    """
    k, p, _ = A.shape
    L = np.zeros_like(A)
    ok = np.ones(k, dtype=bool)
    for j in range(p):
        row = L[:, j, :j]
        d = A[:, j, j] - np.einsum("ki,ki->k", row, row)
        pos = d > 0
        ok &= pos
        s = np.sqrt(np.where(pos, d, 1.0))
        L[:, j, j] = s
        if j + 1 < p:
            # (k, p-j-1, j) x (k, j) -> (k, p-j-1)
            L[:, j + 1 :, j] = (A[:, j + 1 :, j] - np.einsum("kai,ki->ka", L[:, j + 1 :, :j], row)) / s[:, None]
    return L, ok


def _positive_definite(A):
    """Which matrices of a stack ``A`` (k, p, p) are positive definite (Cholesky succeeds), (k,) bool.

    LAPACK's Cholesky over the whole stack (numpy's gufunc, which writes NaN for a matrix whose
    factorisation fails instead of raising for the stack) -- the same pivot test ``d > 0`` as
    :func:`_batched_cholesky`, several times cheaper than its column loop; that loop is the
    fallback when numpy's gufunc is not available.
    """
    if A.shape[0] == 0 or A.shape[-1] == 0:
        return np.ones(A.shape[0], dtype=bool)
    try:
        from numpy.linalg._umath_linalg import cholesky_lo
    except ImportError:  # pragma: no cover - numpy without the gufunc
        return _batched_cholesky(A)[1]
    with np.errstate(all="ignore"):
        L = cholesky_lo(A, signature="d->d")
    return np.isfinite(np.einsum("kii->k", L))


def _modified_newton_solve(Hr, g, eig_floor):
    """``V diag(1 / max(|w|, eig_floor)) V^T g`` for each reduced Hessian ``Hr = V diag(w) V^T``.

    Where every eigenvalue exceeds ``eig_floor`` (``Hr - eig_floor I`` has a Cholesky factor) the
    modification does nothing and this is ``Hr^-1 g``, solved by LU; only the other rows pay for an
    eigendecomposition. Same step as the eigendecomposition everywhere (up to round-off).
    """
    p = Hr.shape[-1]
    out = np.zeros_like(g)
    if p == 0:
        return out
    ok = _positive_definite(Hr - eig_floor * np.eye(p))
    if ok.any():
        out[ok] = _solve(Hr[ok], g[ok])
    bad = ~ok
    if bad.any():
        w, V = np.linalg.eigh(Hr[bad])
        w = np.maximum(np.abs(w), eig_floor)
        # V diag(1/w) V^T g
        out[bad] = np.einsum("kij,kj->ki", V, np.einsum("kji,kj->ki", V, g[bad]) / w)
    return out


def _merit_ok(task, trial, X, q_ref, mu, merit0, slope, alpha):
    """Armijo test on the l1 merit for finite trial points (k, n)."""
    merit = (0.5 * np.sum((trial - q_ref) ** 2, -1)
             + mu * np.abs(task.residual(trial, X, check=False)).sum(-1))
    return merit <= merit0 + 1e-4 * alpha * slope


def _solve(A, b):
    """Batched solve ``A x = b`` for A (k, m, m) and b (k, m) -> (k, m)."""
    return np.linalg.solve(A, b[..., None])[..., 0]


def _kkt_pieces(task, q, X, q_ref):
    """Residual, Jacobian, range/null bases of J^T, R factor and least-squares multipliers.

    Returns r (k, m), J (k, m, n), Y (k, n, m), Z (k, n, n - m), R (k, m, m) with J^T = Y R, and
    lam (k, m) minimising |q - q_ref + J^T lam|. Near-singular R diagonals are floored at 1e-10 so a
    singular posture gives a large but finite step (the line search and the convergence test
    handle it).
    """
    r, J = task.residual_and_jacobian(q, X, check=False)  # inputs checked by the caller
    m = J.shape[-2]
    Qf, R = np.linalg.qr(np.swapaxes(J, 1, 2), mode="complete")  # (k, n, n), (k, n, m)
    R = R[:, :m, :].copy()
    diag = np.einsum("kii->ki", R)
    small = np.abs(diag) < 1e-10
    if np.any(small):
        R[:, np.arange(m), np.arange(m)] = np.where(small, np.where(diag < 0, -1e-10, 1e-10), diag)
    Y, Z = Qf[..., :m], Qf[..., m:]
    # lam = -R^-1 Y^T (q - q_ref)
    lam = -_solve(R, np.einsum("knm,kn->km", Y, q - q_ref))
    return r, J, Y, Z, R, lam


def default_n_starts(task) -> int:
    """Random starts per demo when none are given: ``max(8, n - m)`` without joint limits,
    ``max(8, 6 (n - m))`` with them, rounded up to even.

    Local minima multiply with the redundancy (the null-space dimension n - m): 8 starts missed
    lowest minima on the 20-link Task1 (n - m = 16) that 16 found. Joint limits make part of the
    minima infeasible, so fewer starts end at usable ones: on the iiwa's position sub-task about a
    nominal posture (n - m = 4) 16 starts still missed a lowest minimum that 24 found, while on
    the full pose (n - m = 1, the elbow's self-motion) 8 missed none
    (``benchmarks/global_check.py``; figures in RESULTS.md). Even, for the mirrored pairs.
    """
    k = task.n_links - task.n_constraints
    k = max(8, 6 * k if via_limits(task) is not None else k)
    return k + (k % 2)


def start_postures(n_links: int, n_starts: int | None, seed: int) -> np.ndarray:
    """Random start postures shared by every demo, in mirrored pairs.

    Parameters
    ----------
    n_links, n_starts : int
    seed : int

    Returns
    -------
    S : ndarray, shape (n_starts, n_links)
        Rows ``2k`` and ``2k + 1`` are ``s_k`` and ``-s_k`` with ``s_k ~ N(0, sigma_k^2 I)`` and
        ``sigma_k`` cycling through ``START_SCALES``.
    """
    n_links = check_int("n_links", n_links, minimum=1)
    n_starts = check_int("n_starts", n_starts, minimum=1)
    half = (n_starts + 1) // 2
    rng = np.random.default_rng([check_int("seed", seed, minimum=0), 7])
    scales = np.array([START_SCALES[k % len(START_SCALES)] for k in range(half)])
    S = rng.standard_normal((half, n_links)) * scales[:, None]
    return np.stack([S, -S], axis=1).reshape(2 * half, n_links)[:n_starts]


def _best_candidate(norms, ok):
    """Per row the smallest norm among ``ok`` candidates, ties (1e-9 rel.) to the lowest index.

    Parameters
    ----------
    norms : ndarray, shape (N, K)
    ok : ndarray, shape (N, K) bool

    Returns
    -------
    best : ndarray, shape (N,) int
        Column index; meaningless where ``found`` is False.
    found : ndarray, shape (N,) bool
    """
    big = np.where(ok, norms, np.inf)
    low = big.min(axis=1, keepdims=True)
    near = ok & (big <= low * (1 + 1e-9) + 1e-12)
    return near.argmax(axis=1), ok.any(axis=1)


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


# ---------------------------------------------------------------------- Drake check and polish
POLISH_GROUP = 8  # demos per MathematicalProgram in the Drake polish (measured fastest, 7-link)
DRAKE_CHUNK = 256  # postures per Drake-check job (the unit of work on a process pool)


def _constraint_rows(task):
    """Each residual row as ``(quantity, point, target)`` read from ``task.constraint_names``.

    The row names are the tasks' own declaration of their constraints, ``"<quantity>_<point> -
    <target>"``: quantity ``x``, ``y``, ``z``, ``phi`` (planar angle) or ``rx``, ``ry``, ``rz``
    (rotation vector); point ``ee`` (the end-effector) or ``k`` (the tip of link k, 1-based);
    target ``x_c`` (the task's line) or a task variable (a trailing ``*`` marks a prescribed
    value). ``target`` is a column of X or the string ``"x_c"``. ``TypeError`` for other names.
    """
    names = list(task.variable_names)
    rows = []
    for row in task.constraint_names:
        lhs, sep, rhs = row.partition(" - ")
        quantity, _, point = lhs.partition("_")
        rhs = rhs.rstrip("*")
        known = quantity in ("x", "y", "z", "phi", "rx", "ry", "rz") and (
            point == "ee" or point.isdigit())
        if not sep or not known or not (rhs == "x_c" or rhs in names):
            raise TypeError(f"no Drake residual for the row {row!r} of {task.name}")
        rows.append((quantity, point, rhs if rhs == "x_c" else names.index(rhs)))
    return rows


def drake_residual_error(task: Task, Q: ArrayLike, X: ArrayLike) -> np.ndarray:
    """Largest via-constraint residual of every posture, rebuilt from Drake's plant.

    The independent check of the demonstrations. The solver's residual is numpy code (each
    task's residual on :func:`~taskmp_drake.arms.planar_tip_kinematics` or the spatial arm's
    ``KinematicChain``); here neither is used: every posture is set in a context of the task's
    ``MultibodyPlant``, the points and frames its rows name (:func:`_constraint_rows`, from
    ``task.constraint_names``) come from Drake's forward kinematics, and each row is rebuilt as
    plant value minus target (the line ``task.x_c`` or a column of X). A link tip is the body
    pose applied to ``(L, 0, 0)``; a planar angle is the body x axis' angle, unwrapped by the
    whole turns of the summed joint angles (a pose cannot show them); rotation-vector rows are
    Drake's ``RotationMatrix.ToAngleAxis`` of ``R_nom^T R_ee`` (angle times axis).

    Parameters
    ----------
    task : Task
    Q : array_like, shape (N, n_links)
    X : array_like, shape (N, dim)

    Returns
    -------
    err : ndarray, shape (N,)
        ``max |r|`` per posture; ``inf`` where a posture is not finite.
    """
    Q = as_float_array("Q", Q, ndim=2, shape=(None, task.n_links), allow_nonfinite=True)
    X = as_float_array("X", X, ndim=2, shape=(len(Q), task.dim))
    rows = _constraint_rows(task)
    finite = np.all(np.isfinite(Q), axis=1)
    Q = np.where(finite[:, None], Q, 0.0)  # evaluated at 0, reported as inf below
    arm = task.arm
    plant = arm.plant
    context = plant.CreateDefaultContext()
    N, n = Q.shape
    planar = isinstance(arm, PlanarArm)
    points = sorted({n if p == "ee" else int(p) for _, p, _ in rows}) if planar else ["ee"]
    if planar:
        bodies = [plant.GetBodyByName(f"link_{k}") for k in points]
        M = np.empty((N, len(bodies), 4, 4))  # world poses of the named link bodies
        for i, q in enumerate(Q):
            plant.SetPositions(context, q)
            for j, body in enumerate(bodies):
                M[i, j] = plant.EvalBodyPoseInWorld(context, body).GetAsMatrix4()
        tip = M[..., :3, 3] + arm.link_length * M[..., :3, 0]  # (N, points, 3)
        angle = np.arctan2(M[..., 1, 0], M[..., 0, 0])
        turns = np.round((np.cumsum(Q, axis=1)[:, np.array(points) - 1] - angle) / (2 * np.pi))
        values = {"x": tip[..., 0], "y": tip[..., 1], "phi": angle + 2 * np.pi * turns}
    else:
        from pydrake.math import RotationMatrix

        frame = plant.GetFrameByName(arm.ee_frame_name)
        R_nom_T = RotationMatrix(np.asarray(task.nominal_rotation).T)
        pose = np.empty((N, 1, 6))
        for i, q in enumerate(Q):
            plant.SetPositions(context, q)
            X_WE = frame.CalcPoseInWorld(context)
            aa = R_nom_T.multiply(X_WE.rotation()).ToAngleAxis()
            pose[i, 0, :3] = X_WE.translation()
            pose[i, 0, 3:] = aa.angle() * aa.axis()
        values = dict(zip(("x", "y", "z", "rx", "ry", "rz"), np.moveaxis(pose, -1, 0)))
    r = np.empty((N, len(rows)))
    for c, (quantity, point, target) in enumerate(rows):
        if quantity not in values or (not planar and point != "ee"):
            raise TypeError(f"no Drake residual for the row {task.constraint_names[c]!r} of "
                            f"{task.name}")
        at = points.index(n if point == "ee" else int(point)) if planar else 0
        r[:, c] = values[quantity][:, at] - (task.x_c if target == "x_c" else X[:, target])
    err = np.abs(r).max(axis=1)
    return np.where(np.isfinite(err) & finite, err, np.inf)


def _polish(task, X, Q, group=POLISH_GROUP, q_ref=None, limits=None, from_outside=False):
    """Drake ``MathematicalProgram`` polish (SNOPT) of every posture.

    Demos are polished in fixed groups of ``group``: one program per group with the separable cost
    ``sum_k |q_k - q_ref_k|^2`` and one vectorised constraint ``[r(q_1, x_1); ...; r(q_k, x_k)] = 0`` whose
    block-diagonal Jacobian comes from the analytic task Jacobians (one Python callback per
    evaluation for the whole group, several times cheaper than one program per demo). Each demo's
    result is kept only when it is feasible to 1e-10 and its norm did not grow.

    Parameters
    ----------
    X : ndarray, shape (k, dim)
    Q : ndarray, shape (k, n)
    group : int
    q_ref : ndarray, shape (k, n) or (n,), optional
        Nominal postures (default 0).
    limits : tuple (lo (n,), hi (n,)), optional
        Bounds on every posture (:func:`via_limits`), added to the program as a bounding box.
    from_outside : bool
        The starts are infeasible points (postures clipped to the limits): keep every feasible
        result instead of only those whose distance to q_ref did not grow.

    Returns
    -------
    out : dict
        ``q`` (k, n) polished postures; ``feasible`` (k,) bool, the Drake program's constraint
        (``EvalBinding``) within 1e-9 at ``q``; ``changed`` (k,) bool.
    """
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    from pydrake.solvers import MathematicalProgram, SnoptSolver

    solver = SnoptSolver()
    if not solver.available():
        raise RuntimeError("SNOPT is not available in this Drake build; use polish='verify'")
    n, m = task.n_links, task.n_constraints
    q_ref = _check_q_ref(q_ref, len(X), n)
    Q_out = Q.copy()
    feasible = np.zeros(len(X), dtype=bool)
    changed = np.zeros(len(X), dtype=bool)
    for start in range(0, len(X), group):
        Xg, Qg = X[start : start + group], Q[start : start + group]
        Rg = q_ref[start : start + group]
        k = len(Xg)

        def constraint(z, Xg=Xg, k=k):
            if z.dtype == object:  # AutoDiffXd: chain the analytic block-diagonal Jacobian
                r, J = task.residual_and_jacobian(ExtractValue(z).reshape(k, n), Xg)
                G = ExtractGradient(z).reshape(k, n, -1)
                # (k, m, n) x (k, n, g) -> (k, m, g)
                return InitializeAutoDiff(r.reshape(-1), np.einsum("kmn,kng->kmg", J, G).reshape(k * m, -1))
            return task.residual(np.asarray(z, dtype=float).reshape(k, n), Xg).reshape(-1)

        prog = MathematicalProgram()
        qv = prog.NewContinuousVariables(k * n, "q")
        prog.AddQuadraticCost(2.0 * np.eye(k * n), -2.0 * Rg.reshape(-1), qv, is_convex=True)
        binding = prog.AddConstraint(constraint, np.zeros(k * m), np.zeros(k * m), qv)
        if limits is not None:
            prog.AddBoundingBoxConstraint(np.tile(limits[0], k), np.tile(limits[1], k), qv)
        sl = slice(start, start + k)
        result = solver.Solve(prog, Qg.reshape(-1), None)
        Q1 = result.GetSolution(qv).reshape(k, n)
        keep = (
            np.all(np.isfinite(Q1), axis=1)
            & (np.abs(task.residual(np.nan_to_num(Q1), Xg)).max(axis=1) <= 1e-10)
        )
        if not from_outside:
            keep &= np.sum((Q1 - Rg) ** 2, 1) <= np.sum((Qg - Rg) ** 2, 1) * (1 + 1e-12)
        if limits is not None:
            keep &= np.all((Q1 >= limits[0]) & (Q1 <= limits[1]), axis=1)
        Q_out[sl][keep] = Q1[keep]
        changed[sl] = keep & np.any(Q1 != Qg, axis=1)
        viol = np.abs(prog.EvalBinding(binding, Q_out[sl].reshape(-1))).reshape(k, m)
        feasible[sl] = viol.max(axis=1) <= 1e-9
        if limits is not None:
            feasible[sl] &= np.all((Q_out[sl] >= limits[0]) & (Q_out[sl] <= limits[1]), axis=1)
    return {"q": Q_out, "feasible": feasible, "changed": changed}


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


def _solve_postures(task, X, seed, n_starts, n_neighbours, max_passes, polish, opts, pool,
                    progress, chunk_rows, reference, q_ref):
    N = len(X)
    n = task.n_links
    timings = {}

    # 1. random starts, all demos x starts in one batch
    t0 = time.perf_counter()
    S = start_postures(n, n_starts, seed)  # (K, n)
    XX = np.repeat(X, n_starts, axis=0)
    RR = np.repeat(q_ref, n_starts, axis=0)
    QQ = np.tile(S, (N, 1)) + RR
    out = _newton_batch(task, XX, QQ, RR, opts, pool, progress, "random starts", chunk_rows,
                        GN_ITERATIONS)
    norms = np.linalg.norm(out["q"] - RR, axis=1).reshape(N, n_starts)
    ok = out["local_min"].reshape(N, n_starts)
    limits = via_limits(task)
    if limits is not None:
        inside = np.all((out["q"] >= limits[0]) & (out["q"] <= limits[1]), axis=1).reshape(N, n_starts)
        # the lowest local minimum ignoring the limits: when it lies outside them, the constrained
        # optimum may sit on the limits (handled by the bounded SNOPT polish below)
        any_best, any_found = _best_candidate(norms, ok)
        q_any = out["q"].reshape(N, n_starts, n)[np.arange(N), any_best]
        norm_any = np.where(any_found, norms[np.arange(N), any_best], np.inf)
        ok = ok & inside
    best, solved = _best_candidate(norms, ok)
    q_v = out["q"].reshape(N, n_starts, n)[np.arange(N), best]
    cert = solved & out["certified"].reshape(N, n_starts)[np.arange(N), best]
    norm = np.where(solved, norms[np.arange(N), best], np.inf)
    timings["random_starts"] = time.perf_counter() - t0
    start_stats = {
        "local_min_fraction": float(ok.mean()),
        "median_iterations": float(np.median(out["iterations"])),
    }
    if limits is not None:
        start_stats["outside_limits_fraction"] = float(
            (out["local_min"].reshape(N, n_starts) & ~inside).mean())

    # 2. warm-start passes from the nearest solved neighbours
    t0 = time.perf_counter()
    passes, improved = [], np.zeros(N, dtype=bool)
    n_ref = 0 if reference is None else len(reference[0])
    prev_gid, changed = None, np.zeros(N + n_ref, dtype=bool)
    for _ in range(max_passes if n_neighbours > 0 else 0):
        X_ref, Q_ref, ref_ids = X[solved], q_v[solved], np.flatnonzero(solved)
        if reference is not None:  # extra solved demos (never the query itself)
            X_ref = np.concatenate([X_ref, reference[0]])
            Q_ref = np.concatenate([Q_ref, reference[1]])
            ref_ids = np.concatenate([ref_ids, np.full(n_ref, -1)])
        ref_gid = np.concatenate([np.flatnonzero(solved), N + np.arange(n_ref)])
        k = min(n_neighbours, len(X_ref) - 1)
        if k < 1:
            break
        ind = _neighbour_indices(task, X, X_ref, k + 1)  # (N, k + 1)
        own = ref_ids[ind] == np.arange(N)[:, None]
        # drop the demo itself (at most once per row), keep the k nearest others in order
        order = np.argsort(own, axis=1, kind="stable")
        ind = np.take_along_axis(ind, order, axis=1)[:, :k]  # (N, k)
        gid = ref_gid[ind]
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
        Nr = rows.size
        starts = Q_ref[ind[rows]]  # (Nr, k, n)
        # a neighbour's posture within PASS_SKIP (max joint difference) of the demo's own posture
        # lies in the basin of the demo's own minimum: solving from it is skipped
        run = ~(solved[rows, None]
                & (np.abs(starts - q_v[rows, None, :]).max(-1) < PASS_SKIP)).reshape(-1)
        XX = np.repeat(X[rows], k, axis=0)[run]
        RR = np.repeat(q_ref[rows], k, axis=0)
        q_all = np.zeros((Nr * k, n))
        ok_all = np.zeros(Nr * k, dtype=bool)
        cert_all = np.zeros(Nr * k, dtype=bool)
        if run.any():
            out = _newton_batch(task, XX, starts.reshape(Nr * k, n)[run], RR[run], opts, pool,
                                progress, "warm starts", chunk_rows, GN_ITERATIONS)
            q_all[run], ok_all[run], cert_all[run] = out["q"], out["local_min"], out["certified"]
        out = {"q": q_all}
        cand_norms = np.linalg.norm(q_all - RR, axis=1).reshape(Nr, k)
        cand_ok = ok_all.reshape(Nr, k)
        if limits is not None:
            cand_ok &= np.all((q_all >= limits[0]) & (q_all <= limits[1]), axis=1).reshape(Nr, k)
        cbest, cfound = _best_candidate(cand_norms, cand_ok)
        cnorm = np.where(cfound, cand_norms[np.arange(Nr), cbest], np.inf)
        better_r = cfound & (~solved[rows] | (cnorm < norm[rows] * (1 - 1e-9)))
        better = np.zeros(N, dtype=bool)
        better[rows[better_r]] = True
        q_v[better] = out["q"].reshape(Nr, k, n)[np.flatnonzero(better_r), cbest[better_r]]
        cert[better] = cert_all.reshape(Nr, k)[np.flatnonzero(better_r), cbest[better_r]]
        norm[better] = cnorm[better_r]
        solved |= better
        improved |= better
        changed[:N] = better
        passes.append(int(better.sum()))
        if not better.any():
            break
    timings["warm_start_passes"] = time.perf_counter() - t0

    # 3. Drake: the SNOPT polish (every demo with "snopt"; with "certify" only the demos without
    # the second-order certificate or near a joint limit), then the plant check of every demo
    t0 = time.perf_counter()
    polish_changed = np.zeros(N, dtype=bool)
    start_stats["snopt_polished"] = 0
    if polish in ("certify", "snopt") and solved.any():
        todo = solved.copy()
        if polish == "certify":
            todo &= ~cert
            if limits is not None:
                todo |= solved & np.any((q_v - limits[0] < LIMIT_MARGIN)
                                        | (limits[1] - q_v < LIMIT_MARGIN), axis=1)
        ids = np.flatnonzero(todo)
        start_stats["snopt_polished"] = int(ids.size)
        if ids.size:
            jobs = [(task, X[ids[i : i + 64]], q_v[ids[i : i + 64]], q_ref[ids[i : i + 64]], limits,
                     False) for i in range(0, ids.size, 64)]
            parts = _map_chunks(_polish_chunk, jobs, pool, progress, "drake snopt")
            q_v[ids] = np.concatenate([p["q"] for p in parts])
            polish_changed[ids] = np.concatenate([p["changed"] for p in parts])
            solved[ids[~np.concatenate([p["feasible"] for p in parts])]] = False
    timings["drake_snopt"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    start_stats["drake_check_failed"] = 0
    if polish != "none" and solved.any():
        ids = np.flatnonzero(solved)
        verified = _drake_check(task, X[ids], q_v[ids], pool, progress)
        solved[ids[~verified]] = False
        start_stats["drake_check_failed"] = int((~verified).sum())
    timings["drake_check"] = time.perf_counter() - t0

    # 4. joint limits: where a lower local minimum lies outside them, the constrained optimum may
    # sit on a limit; SNOPT with the bounds from that minimum clipped to them looks for it
    if limits is not None:
        t0 = time.perf_counter()
        norm = np.where(solved, np.linalg.norm(q_v - q_ref, axis=1), np.inf)
        ids = np.flatnonzero(norm_any < norm * (1 - 1e-9))
        start_stats["limit_candidates"] = int(ids.size)
        start_stats["limit_improved"] = 0
        if polish in ("certify", "snopt") and ids.size:
            Q0 = np.clip(q_any[ids], limits[0], limits[1])
            jobs = [(task, X[ids[i : i + 64]], Q0[i : i + 64], q_ref[ids[i : i + 64]], limits, True)
                    for i in range(0, ids.size, 64)]
            parts = _map_chunks(_polish_chunk, jobs, pool, progress, "limits")
            q_b = np.concatenate([p["q"] for p in parts])
            ok_b = np.concatenate([p["feasible"] & p["changed"] for p in parts])
            better = ok_b & (np.linalg.norm(q_b - q_ref[ids], axis=1) < norm[ids] * (1 - 1e-9))
            if better.any():  # the plant check of the postures found on the limits
                better[better] = _drake_check(task, X[ids[better]], q_b[better], pool, progress)
            q_v[ids[better]] = q_b[better]
            solved[ids[better]] = True
            start_stats["limit_improved"] = int(better.sum())
        timings["limits"] = time.perf_counter() - t0

    residual = np.abs(task.residual(q_v, X)).max(axis=1)
    solved &= residual <= 1e-9
    if limits is not None:
        solved &= np.all((q_v >= limits[0]) & (q_v <= limits[1]), axis=1)
    return {
        "q_v": q_v,
        "solved": solved,
        "norms": np.linalg.norm(q_v - q_ref, axis=1),
        "residual": residual,
        "passes": passes,
        "improved": improved,
        "polish_changed": polish_changed,
        "start_stats": start_stats,
        "timings": timings,
    }


def _drake_check(task, X, Q, pool, progress):
    """:func:`drake_residual_error` <= :data:`DRAKE_TOL` per posture, in chunks (on the pool)."""
    jobs = [(task, X[i : i + DRAKE_CHUNK], Q[i : i + DRAKE_CHUNK])
            for i in range(0, len(X), DRAKE_CHUNK)]
    err = np.concatenate(_map_chunks(_drake_chunk, jobs, pool, progress, "drake check"))
    ok = err <= DRAKE_TOL
    if getattr(task, "joint_limits", None) is not None:
        ok &= motion_within_plant_limits(task, Q)
    return ok


def motion_within_plant_limits(task, Q, tol=1e-10):
    """Whether each whole motion ``q_rest + s(t) (q_v - q_rest)`` stays within the limits the
    plant itself reports (``GetPositionLowerLimits`` / ``Upper``), to ``tol``; shape (N,).

    The motion is affine in s, so its extremes are at ``s_min`` and ``s_max``
    (:func:`profile_range`) and the rest posture (s = 0).
    """
    plant = task.arm.plant
    lower = np.asarray(plant.GetPositionLowerLimits()) - tol
    upper = np.asarray(plant.GetPositionUpperLimits()) + tol
    q0 = rest_posture(task)
    q0 = np.zeros(task.n_links) if q0 is None else q0
    ok = np.all((q0 >= lower) & (q0 <= upper)) & np.ones(len(Q), dtype=bool)
    for s in profile_range(task.via_time):
        q = q0 + s * (Q - q0)
        ok &= np.all((q >= lower) & (q <= upper), axis=1)
    return ok


# ---------------------------------------------------------------------- datasets
@dataclass
class DemoSet:
    """A set of optimal demonstrations of one task.

    Attributes
    ----------
    X : ndarray, shape (n, dim)
        Task variables.
    q_v : ndarray, shape (n, n_links)
        Minimum-norm via postures.
    times : ndarray, shape (T,)
    Q : ndarray, shape (n, T, n_links)
        Joint trajectories ``s(t) q_v``.
    W : ndarray, shape (n, n_links * n_basis)
        ProMP weights (``Basis.weights``, stacked per joint).
    costs : ndarray, shape (n,)
        ``int |q''|^2 = profile_cost(t_v) |q_v|^2``.
    metadata : dict
        JSON-able: ``config`` (the full configuration, whose SHA-256 is the cache key), ``task``,
        ``ranges``, ``arm``, ``basis``, ``solver``, ``cost``, ``seed``, ``failures``,
        ``warm_start``, ``timings``, ``version``.
    """

    X: np.ndarray
    q_v: np.ndarray
    times: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    costs: np.ndarray
    metadata: dict = field(default_factory=dict)

    ARRAYS = ("X", "q_v", "times", "Q", "W", "costs")

    def __len__(self):
        return len(self.X)

    @property
    def task(self):
        """The :class:`Task`, rebuilt from the hashed configuration (``metadata["config"]``)."""
        meta = self.metadata
        return task_from_config(meta["config"]["task"] if "config" in meta else meta["task"])

    @property
    def basis(self):
        """The :class:`~taskmp_drake.promp.Basis` the weights were fitted with.

        Built from the hashed configuration (number and kind of basis functions; the width is
        the :class:`~taskmp_drake.promp.Basis` default, as in :func:`generate_demos`), so no
        unchecked field of the file can change it.
        """

        b = self.metadata["config"]["basis"] if "config" in self.metadata else self.metadata["basis"]
        return Basis(b["n_basis"], kind=b["kind"], width=b.get("width"))

    def arrays_sha256(self):
        """SHA-256 over every array's name, dtype, shape and bytes."""
        h = hashlib.sha256()
        for name in self.ARRAYS:
            a = np.ascontiguousarray(getattr(self, name))
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    @staticmethod
    def metadata_sha256(metadata):
        """SHA-256 of the metadata's canonical JSON (sorted keys), hash fields excluded."""
        meta = {k: v for k, v in metadata.items() if k not in _HASH_FIELDS}
        return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()

    def save(self, path: str | os.PathLike):
        """Write an ``.npz`` (no pickles) with the metadata and two hashes as a JSON string.

        The hashes cover every array and the whole metadata, so :meth:`load` refuses a file in
        which anything was changed. The file is written to an exclusively created temporary
        file in the target folder (never following a symlink), fsynced and renamed over
        ``path``, so a kill at any moment leaves the old file or the new one.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.metadata, arrays_sha256=self.arrays_sha256(),
                    metadata_sha256=self.metadata_sha256(self.metadata))
        with atomic_open(path, "wb") as fh:
            np.savez(
                fh, metadata_json=np.array(json.dumps(meta, sort_keys=True)),
                **{k: getattr(self, k) for k in self.ARRAYS},
            )
        return path

    def save_to_cache(self, path: str | os.PathLike):
        """:meth:`save` for a cache: a write error (read-only or full cache) only warns.

        Returns True when the file was written. The demonstrations just computed stay usable
        either way, so a cache that cannot be written never discards work.
        """
        path = Path(path)
        _remove_stale_temporaries(path)
        try:
            self.save(path)
        except OSError as exc:
            warnings.warn(f"demo cache not written ({path}: {exc.strerror or exc}); returning "
                          "the demonstrations without caching them", RuntimeWarning, stacklevel=3)
            return False
        return True

    @classmethod
    def load(cls, path: str | os.PathLike, expected_config=None):
        """Read a file written by :meth:`save`; ``ValueError`` naming the file and the problem.

        Refused: unreadable or truncated files, missing members, another format version,
        arrays or metadata that do not match their stored hashes (an edited file), arrays of
        inconsistent shapes or with non-finite values, and a stored configuration other than
        ``expected_config``.

        Parameters
        ----------
        path : str or Path
        expected_config : dict, optional
            When given, the stored ``metadata["config"]`` must equal it.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if not hasattr(data, "files"):
                    raise ValueError("not an .npz archive")
                meta = json.loads(str(data["metadata_json"][()]))
                arrays = {k: data[k] for k in cls.ARRAYS}
            if not isinstance(meta, dict):
                raise ValueError("metadata is not a JSON object")
        except Exception as exc:  # truncated zip, missing member, bad JSON, ...
            raise ValueError(f"{path} is not a readable demo set: {type(exc).__name__}: {exc}") from None
        config = meta.get("config")
        if not isinstance(config, dict) or config.get("format_version") != FORMAT_VERSION:
            got = config.get("format_version") if isinstance(config, dict) else None
            raise ValueError(f"{path}: demo set format version {got!r}, expected {FORMAT_VERSION}")
        if expected_config is not None and config != expected_config:
            keys = sorted(k for k in set(config) | set(expected_config)
                          if config.get(k) != expected_config.get(k))
            raise ValueError(f"{path}: stored configuration differs from the requested one "
                             f"(in {', '.join(keys)})")
        stored_hash = meta.pop("arrays_sha256", None)
        stored_meta_hash = meta.pop("metadata_sha256", None)
        demo = cls(metadata=meta, **arrays)
        if stored_hash != demo.arrays_sha256():
            raise ValueError(f"{path}: array hash does not match its metadata (corrupt file)")
        if stored_meta_hash != cls.metadata_sha256(meta):
            raise ValueError(f"{path}: metadata hash does not match (edited or corrupt file, or "
                             "written by a version without a metadata hash)")
        demo._check_consistent(path)
        return demo

    def _check_consistent(self, path):
        """Shapes agree with each other and with the configuration; values are finite."""
        cfg = self.metadata["config"]
        try:
            n, n_times, n_basis = cfg["n"], cfg["n_times"], cfg["basis"]["n_basis"]
            dim, n_links = len(cfg["task"]["ranges"]), self.metadata["arm"]["n_links"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: metadata lacks {exc}") from None
        want = {"X": (n, dim), "q_v": (n, n_links), "times": (n_times,),
                "Q": (n, n_times, n_links), "W": (n, n_links * n_basis), "costs": (n,)}
        for name, shape in want.items():
            a = getattr(self, name)
            if a.shape != shape:
                raise ValueError(f"{path}: {name} has shape {a.shape}, expected {shape}")
            if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise ValueError(f"{path}: {name} must hold finite floats")


_HASH_FIELDS = ("arrays_sha256", "metadata_sha256")
STALE_SECONDS = 3600.0  # a temporary this old belongs to a killed write, not a running one


def _remove_stale_temporaries(path):
    """Delete ``.<name>.*.tmp`` files beside ``path`` left by writes killed over an hour ago."""
    now = time.time()
    try:
        candidates = list(path.parent.glob(f".{path.name}.*.tmp"))
    except OSError:
        return
    for tmp in candidates:
        try:
            if now - tmp.lstat().st_mtime > STALE_SECONDS:
                tmp.unlink()  # a symlink is removed itself, never followed
        except OSError:
            pass


def default_cache_dir():
    """``$TASKMP_CACHE_DIR`` if set, else the user cache directory (see :mod:`taskmp_drake._paths`)."""

    return cache_dir()


def _version():
    return taskmp_drake.__version__


@functools.lru_cache(maxsize=1)
def _git_commit():
    """The checkout's commit, asked once per process (a ``git`` subprocess costs ~10 ms per set)."""

    return git_commit()


@functools.lru_cache(maxsize=32)
def _named_task(name):
    """``make_task(name)``, built once per process: building checks the range box against the
    workspace (a grid of 5^6 points for the spatial pose), which would dominate small sets."""
    return make_task(name)


#: Weight fits of :func:`generate_demos` (the first is the default).
WEIGHT_FITS = ("via-exact", "ridge")


def fit_weights(basis, times, Q, q_v, via_time, ridge, weight_fit="via-exact"):
    """ProMP weights of trajectories ``Q`` (n, T, D) whose via postures are ``q_v`` (n, D) at
    ``via_time``: the thesis's ridge fit, or (``"via-exact"``) that fit constrained to reproduce
    ``q_v`` exactly at ``via_time``."""
    if weight_fit == "ridge":
        return basis.weights(times, Q, ridge=ridge)
    return basis.weights(times, Q, ridge=ridge, via_times=[via_time], via_values=q_v[:, None, :])


def demo_config(task, n, seed, n_basis=10, n_times=100, n_starts=None, basis_kind="gaussian",
                ridge=1e-10, n_neighbours=10, max_passes=MAX_PASSES, polish="certify",
                max_iter=100, weight_fit="via-exact"):
    """The full configuration of a dataset (a JSON-able dict); its SHA-256 is the cache key."""
    return {
        "format_version": FORMAT_VERSION,
        "package_version": _version(),
        "task": task.config(),
        "n": n,
        "seed": seed,
        "basis": {"n_basis": n_basis, "kind": basis_kind, "ridge": ridge, "fit": weight_fit},
        "n_times": n_times,
        "solver": {
            "method": "batched Gauss-Newton + Newton-KKT min-norm posture + neighbour warm starts "
                      "+ Drake",
            "version": SOLVER_VERSION,
            "n_starts": default_n_starts(task) if n_starts is None else n_starts,
            "start_scales": list(START_SCALES),
            "n_neighbours": n_neighbours,
            "max_passes": max_passes,
            "polish": polish,
            "max_iter": max_iter,
        },
    }


def config_key(config):
    """SHA-256 hex digest of a configuration dict (sorted-key JSON)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def replace_unsolved(task, X, seed, solved, resolve, note=None, rounds=3):
    """Redraw the unsolved samples of ``X`` and solve them again, in place; the replacement records.

    Round k = 1 .. ``rounds`` draws the still-unsolved rows anew from ``RandomState([seed, k])``
    (deterministic), writes them into ``X`` and calls ``resolve(bad, new_X)``, which stores the new
    solutions in the caller's arrays and returns their solved flags (``solved`` is updated here;
    while ``resolve`` runs, ``solved[bad]`` is still False, so ``X[solved]`` are the solved rows).
    ``note(i)`` adds fields to row i's record. ``RuntimeError`` if rows stay unsolved.
    """
    replacements = []
    for round_ in range(1, rounds + 1):
        bad = np.flatnonzero(~solved)
        if bad.size == 0:
            break
        new_X = task.sample(bad.size, random_state=np.random.RandomState([seed, round_]))
        for i, x in zip(bad, new_X):
            replacements.append({"index": int(i), "round": round_, "old_x": X[i].tolist(),
                                 "new_x": x.tolist(), **(note(i) if note else {})})
        X[bad] = new_X
        solved[bad] = resolve(bad, new_X)
    if not np.all(solved):
        bad = np.flatnonzero(~solved)
        raise RuntimeError(
            f"{bad.size} of {len(X)} {task.name} demonstrations stayed unsolved after {rounds} "
            "replacement rounds: " + "; ".join(f"#{i}: {X[i].tolist()}" for i in bad[:5])
        )
    return replacements


def cached_demo_set(cls, task, config, cache_dir=None, use_cache=True):
    """``(key, path, demos)``: the cache key of ``config``, its file in the cache folder, and the
    set of class ``cls`` stored there (None when absent, not asked for, or stale -- a stale or
    damaged file warns and is rebuilt by the caller)."""
    key = config_key(config)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir())
    path = path / f"demos_{task.name}_{key[:20]}.npz"
    if use_cache and path.exists():
        try:
            return key, path, cls.load(path, expected_config=config)
        except ValueError as exc:
            warnings.warn(f"rebuilding the demo cache: {exc}", RuntimeWarning, stacklevel=3)
    return key, path, None


def generate_demos(
    task: Task | str,
    n: int,
    seed: int,
    n_basis: int = 10,
    n_times: int = 100,
    n_starts: int | None = None,
    n_jobs: int = 1,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
    basis_kind: str = "gaussian",
    ridge: float = 1e-10,
    n_neighbours=10,
    max_passes=MAX_PASSES,
    polish="certify",
    max_iter=100,
    use_cache=True,
    q_ref=None,
    weight_fit="via-exact",
):
    """Sample n task variables and compute their optimal demonstrations (cached).

    Parameters
    ----------
    task : Task or str
        A task or a name for :func:`~taskmp_drake.tasks.make_task`.
    n : int
        Number of demonstrations (>= 1); exactly n solved ones are returned.
    seed : int
        Seed of the task samples (``task.sample(n, seed)``) and of the solver's random starts.
    n_basis : int
        Basis functions per joint.
    n_times : int
        Sample times ``linspace(0, 1, n_times)`` of the trajectories (>= 2).
    n_starts : int, optional
        Random starts per demo (default :func:`default_n_starts`).
    n_jobs : int
        Worker processes (results identical for every value). Workers are started with the
        ``spawn`` method, so a script that calls this with n_jobs > 1 needs the usual
        ``if __name__ == "__main__":`` guard.
    cache_dir : str or Path, optional
        Default :func:`default_cache_dir`. The file is ``demos_<task>_<sha256[:20]>.npz``. A
        cache file that does not pass :meth:`DemoSet.load` is rebuilt (with a warning); a cache
        that cannot be written (read-only, full) only warns and the demonstrations are returned.
    progress : bool, default False
        tqdm progress bars (the ``taskmp demos`` command shows them; a library stays quiet).
    basis_kind : {"gaussian", "vonmises"}
    ridge : float
        Ridge of the weight regression.
    weight_fit : {"via-exact", "ridge"}
        ``"via-exact"`` (default): the ridge fit constrained to pass exactly through the via
        posture at ``t_v`` (``Basis.weights(..., via_times=...)``), so the demonstrations' own
        weights have no representation floor; ``"ridge"``: the thesis's plain fit (Eq. 6), whose
        10-function basis stores the via posture as 0.998957 q_v. Part of the cache key.
    n_neighbours, max_passes, polish, max_iter
        See :func:`solve_postures`.
    use_cache : bool
        False: always compute (and do not write).
    q_ref : array_like, shape (n_links,) or (n, n_links), optional
        Nominal via posture of every demonstration: the posture minimises ``|q_v - q_ref|^2``
        subject to the task (default 0, the minimum-norm posture); the trajectory stays
        ``s(t) q_v`` and ``costs`` stay ``int |q''|^2``. A replaced sample keeps its row's
        ``q_ref``. Its SHA-256 enters the cache key.

    Returns
    -------
    demos : DemoSet

    Raises
    ------
    RuntimeError
        If some samples stay unsolved after three replacement rounds; the message names them.
    """

    if isinstance(task, str):
        task = _named_task(task)
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task or a task name, got {type(task).__name__}")
    n = check_int("n", n, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    n_times = check_int("n_times", n_times, minimum=2)
    n_basis = check_int("n_basis", n_basis, minimum=1)
    if weight_fit not in WEIGHT_FITS:
        raise ValueError(f"weight_fit must be one of {WEIGHT_FITS}, got {weight_fit!r}")
    basis = Basis(n_basis, kind=basis_kind)
    config = demo_config(task, n, seed, n_basis, n_times, n_starts, basis_kind, ridge, n_neighbours,
                         max_passes, polish, max_iter, weight_fit)
    if q_ref is not None:
        q_ref = _check_q_ref(q_ref, n, task.n_links)
        config["solver"]["q_ref_sha256"] = hashlib.sha256(
            np.ascontiguousarray(q_ref).tobytes()).hexdigest()
    key, path, cached = cached_demo_set(DemoSet, task, config, cache_dir, use_cache)
    if cached is not None:
        return cached

    t_start = time.perf_counter()
    solver_kw = dict(seed=seed, n_starts=n_starts, n_neighbours=n_neighbours, max_passes=max_passes,
                     polish=polish, max_iter=max_iter, n_jobs=n_jobs, progress=progress)
    X = task.sample(n, random_state=seed)
    sol = solve_postures(task, X, q_ref=q_ref, **solver_kw)
    q_v, solved = sol["q_v"], sol["solved"].copy()

    def resolve(bad, new_X):
        sub = solve_postures(task, new_X, reference=(X[solved], q_v[solved]),
                             q_ref=None if q_ref is None else q_ref[bad], **solver_kw)
        q_v[bad] = sub["q_v"]
        return sub["solved"]

    replacements = replace_unsolved(task, X, seed, solved, resolve)

    times = np.linspace(0.0, 1.0, n_times)
    s = time_profile(times, task.via_time)
    q_rest = rest_posture(task)  # None: rest at q = 0 (the arithmetic of every earlier arm)
    d_v = q_v if q_rest is None else q_v - q_rest
    # (T,) x (n, n_links) -> (n, T, n_links)
    Q = np.einsum("t,nd->ntd", s, d_v)
    if q_rest is not None:
        Q += q_rest
    W = fit_weights(basis, times, Q, q_v, task.via_time, ridge, weight_fit)
    costs = profile_cost(task.via_time) * np.sum(d_v**2, axis=1)
    elapsed = time.perf_counter() - t_start
    meta = {
        "config": config,
        "cache_key": key,
        "task": task.config(),
        "ranges": {k: list(v) for k, v in task.ranges.items()},
        "arm": {"n_links": task.n_links, "link_length": task.link_length},
        "basis": {"n_basis": n_basis, "kind": basis_kind, "width": basis.width, "ridge": ridge,
                  "fit": weight_fit},
        "solver": config["solver"],
        "cost": {
            "definition": COST_TEXT,
            "profile_cost": profile_cost(task.via_time),
            "min": float(costs.min()), "median": float(np.median(costs)),
            "max": float(costs.max()), "mean": float(costs.mean()),
        },
        "seed": seed,
        "failures": {"n_replaced": len(replacements), "replacements": replacements},
        "warm_start": {
            "passes": sol["passes"],
            "improved_fraction": float(sol["improved"].mean()),
            "polish_changed_fraction": float(sol["polish_changed"].mean()),
            **sol["start_stats"],
        },
        "timings": {**sol["timings"], "total": elapsed, "per_demo": elapsed / n},
        "version": {"package": _version(), "git_commit": _git_commit(), "drake": _drake_version()},
    }
    demos = DemoSet(X=X, q_v=q_v, times=times, Q=Q, W=W, costs=costs, metadata=meta)
    if use_cache:
        demos.save_to_cache(path)
    return demos


@functools.lru_cache(maxsize=1)
def _drake_version():
    """The installed Drake's version, asked once per process (reading the package metadata for every
    set was a visible part of a small set's time)."""
    try:
        from importlib.metadata import version

        return version("drake")
    except Exception:
        return None


# ---------------------------------------------------------------------- CLI
def _int_at_least(minimum):
    """argparse type: an integer >= minimum (argparse names the option in its one-line error)."""
    import argparse

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _folder(text):
    """argparse type: a folder path that is not an existing non-folder (created when needed)."""
    import argparse

    if not text:
        raise argparse.ArgumentTypeError("expected a folder path, got an empty string")
    path = Path(text).expanduser()
    for parent in (path, *path.parents):  # the first existing ancestor must be a folder
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(
                    f"expected a folder, but {str(parent)!r} exists and is not a folder")
            break
    return path


def add_arguments(parser):
    """Arguments of ``taskmp demos``; every value is checked here, before any work starts."""
    parser.add_argument("--task", required=True, choices=sorted(TASKS) + sorted(SPATIAL_KINDS),
                        help="task to demonstrate (a name of the task registry tasks.TASKS; "
                             "pose, position, orientation: the spatial tasks, e.g. with --model)")
    parser.add_argument("--model", default=None, metavar="FILE",
                        help="the arm: a .urdf or .sdf file (a serial chain of revolute joints "
                             "with limits) or a shipped model (iiwa14, ur5e); spatial tasks only; "
                             "default the task's own arm")
    parser.add_argument("--ee-frame", default=None, metavar="F",
                        help="end-effector frame of --model (default: the shipped model's, else "
                             "'ee')")
    parser.add_argument("--n", type=_int_at_least(1), required=True,
                        help="number of demonstrations (>= 1)")
    parser.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (>= 0)")
    parser.add_argument("--out", type=_folder, default=None, help="directory to write the .npz into")
    parser.add_argument("--n-starts", type=_int_at_least(1), default=None,
                        help="random starts per demonstration (>= 1; default max(8, n - m) rounded "
                             "up to even, n joints, m constraint rows)")
    parser.add_argument("--n-basis", type=_int_at_least(1), default=10,
                        help="basis functions per joint (>= 1)")
    parser.add_argument("--n-jobs", type=_int_at_least(1), default=os.cpu_count() or 1,
                        help="worker processes (>= 1)")
    parser.add_argument("--polish", choices=POLISH_MODES, default="certify",
                        help="Drake step after the numpy solve: certify (Drake-plant check of every "
                             "demo, SNOPT where the Newton-KKT certificate fails), snopt (SNOPT "
                             "polish of every demo and the check), verify (the check only), none")
    parser.add_argument("--cache-dir", type=_folder, default=None,
                        help="cache folder (default $TASKMP_CACHE_DIR, else the user cache "
                             "directory)")
    parser.add_argument("--no-cache", action="store_true", help="always recompute")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args):
    """Generate (or load) a demo set, print a summary, optionally write it to ``--out``."""
    check_demo_count(args.n)
    if args.out:
        check_writable_dir(args.out)  # before the work, not after it
    t0 = time.perf_counter()
    task = args.task
    if args.model is not None or args.ee_frame is not None or task in SPATIAL_KINDS:
        from taskmp_drake.tasks import task_on_model

        task = task_on_model(args.task, args.model, args.ee_frame)
    demos = generate_demos(
        task, args.n, args.seed, n_basis=args.n_basis, n_starts=args.n_starts,
        n_jobs=args.n_jobs, cache_dir=args.cache_dir, progress=not args.quiet, polish=args.polish,
        use_cache=not args.no_cache,
    )
    wall = time.perf_counter() - t0
    print(summary(demos))
    print(f"wall time {wall:.2f} s (includes cache load/save)")
    if args.out:
        out = Path(args.out) / f"demos_{args.task}_n{args.n}_seed{args.seed}.npz"
        try:
            demos.save(out)
        except OSError as exc:
            raise SystemExit(f"taskmp demos: error: cannot write {out}: "
                             f"{exc.strerror or exc}") from None
        print(f"wrote {out}")
    return 0


#: a lower bound on the bytes one demonstration holds (2 joints, 100 times: Q and its weights)
_MIN_DEMO_BYTES = 8 * (100 * 2 + 2 * 2 + 8)


def check_demo_count(n, available=None):
    """ValueError when ``n`` demonstrations cannot fit in the available memory (lower bound)."""
    available = available_memory() if available is None else available
    need = int(n) * _MIN_DEMO_BYTES
    if need > available:
        raise ValueError(f"--n {n} needs at least {need / 2**30:.3g} GiB for the demonstrations; "
                         f"{available / 2**30:.3g} GiB of memory are available")


def summary(demos):
    """A few lines describing a :class:`DemoSet`."""
    meta = demos.metadata
    c = demos.costs
    lines = [
        f"task {meta['task']['name']} ({meta['arm']['n_links']} links), n = {len(demos)}, "
        f"seed {meta['seed']}",
        f"failures replaced: {meta['failures']['n_replaced']}",
        f"cost int|q''|^2: min {c.min():.4g}  median {np.median(c):.4g}  max {c.max():.4g}",
        f"warm-start passes improved {100 * meta['warm_start']['improved_fraction']:.1f} % of demos "
        f"(per pass: {meta['warm_start']['passes']})",
        f"generation time {meta['timings']['total']:.2f} s "
        f"({1e3 * meta['timings']['per_demo']:.2f} ms per demo)",
    ]
    if meta["task"].get("model") not in (None, "iiwa14"):
        lines.insert(1, f"arm {meta['task']['model']} (end-effector frame "
                        f"{meta['task'].get('ee_frame', 'tool0' if meta['task']['model'] == 'ur5e' else 'ee')}"
                        f"), rest posture {np.round(meta['task'].get('q_rest', [0.0] * demos.q_v.shape[1]), 4).tolist()}")
    if meta["task"]["name"] == "task1":
        rho = np.corrcoef(demos.X.T)[0, 1]
        lines.append(f"correlation of y_11 and y_ee: {rho:+.3f}; std {demos.X.std(axis=0).round(3).tolist()}")
    return "\n".join(lines)
