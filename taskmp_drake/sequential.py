"""Sequential tasks: two via constraints at times t1 < t2 on one rest-to-rest motion.

A sequential task asks one sub-task at ``t1`` and another at ``t2`` of the same motion, e.g.
Task2's pose at t1 = 0.35 and another pose at t2 = 0.7 (``seq-task2``), Task1's y_11 at t1 and
y_ee at t2 (``seq-task1``), the iiwa's ``ee`` position at t1 and its orientation at t2
(``seq-spatial``). The task variable is ``x = (x_1, x_2)``, the two sub-task variables side by
side (columns ``<name>@1`` then ``<name>@2``).

Structure of the optimal demonstrations (docs/design.md, "Sequential tasks")
------------------------------------------------------------------------------
Cost ``J[q] = int_0^1 |q''|^2 dt``, rest at both ends, ``r_1(q(t1), x_1) = 0`` and
``r_2(q(t2), x_2) = 0``. With the two via postures a = q(t1), b = q(t2) fixed, the problem
separates per joint, and each joint's minimiser of ``int q_j''^2`` among curves through
(0, 0), (t1, a_j), (t2, b_j), (1, 0) with zero end slopes is the clamped cubic spline on the knots
{0, t1, t2, 1} (Holladay's theorem). The spline is linear in its values, so

    q(t) = s_1(t) a + s_2(t) b,      J = sum_j [a_j b_j] C [a_j b_j]^T,

with two fixed profiles (:func:`sequential_profiles`: the clamped splines through (1, 0) and
(0, 1) at (t1, t2)) and the 2 x 2 Gram matrix ``C_kl = int s_k'' s_l''`` (:func:`profile_gram`,
exact). Per joint the cost couples a_j and b_j; with ``C = L L^T`` and the whitened postures
``U = [a b] L / sqrt(c0)`` (``c0 = tr(C) / 2`` keeps U in radians' scale) the cost is
``c0 |U|^2``, so a demonstration is again a minimum-norm posture problem, now in 2 n variables
with the constraints of both sub-tasks: :class:`CoupledPostures` states it as a
:class:`~taskmp_drake.tasks.Task`, and :func:`solve_sequential_postures` solves it with the
package's batched machinery (:func:`taskmp_drake.demos.solve_postures`: Gauss-Newton, Newton-KKT,
seeded starts, neighbour warm starts), SNOPT (``demos._polish``) where the Newton-KKT certificate
fails, and Drake's plant check of each via posture against its sub-task
(:func:`taskmp_drake.demos.drake_residual_error`). Joint limits (the iiwa) are checked along the
whole motion exactly (:func:`motion_range`: the extrema of each cubic piece); a demo whose best
posture pair leaves them is reported unsolved and replaced by a fresh draw (recorded).

The reference (:func:`solve_sequential_trajectory`) is the full trajectory optimisation as one
Drake ``MathematicalProgram``: a clamped cubic B-spline with knots at t1 and t2 (so the optimum
lies exactly in its space), the exact acceleration Gram matrix of :mod:`taskmp_drake.trajopt`,
both via constraints, SNOPT.
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake._checks import as_float_array, check_int, check_random_state
from taskmp_drake.tasks import TASKS, Task, make_task

#: Default via times of the registered sequential tasks
SEQUENTIAL_TIMES = (0.35, 0.7)
#: Version of the sequential demonstration generator (part of the cache key)
SEQUENTIAL_VERSION = 1
COST_TEXT = ("int_0^1 |q''(t)|^2 dt, q(0)=q(1)=0, q'(0)=q'(1)=0, sub-task 1 at t1, sub-task 2 at "
             "t2; optimum q(t) = s1(t) a + s2(t) b (clamped cubic splines), cost sum_j "
             "[a_j b_j] C [a_j b_j]^T")


# ---------------------------------------------------------------------- profiles and cost
def check_via_times(via_times):
    """``(t1, t2)`` as floats with 0 < t1 < t2 < 1 (``ValueError`` otherwise)."""
    t = as_float_array("via_times", via_times, ndim=1, shape=(2,))
    t1, t2 = float(t[0]), float(t[1])
    if not (0.0 < t1 < t2 < 1.0):
        raise ValueError(f"via_times must satisfy 0 < t1 < t2 < 1, got ({t1:g}, {t2:g})")
    return t1, t2


def _spline(via_times):
    t1, t2 = check_via_times(via_times)
    values = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    from scipy.interpolate import CubicSpline  # lazy: the CLI help loads the task registry

    return CubicSpline([0.0, t1, t2, 1.0], values, bc_type="clamped")


def sequential_profiles(t, via_times=SEQUENTIAL_TIMES, derivative=0):
    """The two optimal time profiles ``s_1, s_2`` (or a derivative), shape (T, 2).

    ``s_k`` is the clamped cubic spline on the knots {0, t1, t2, 1} with value 1 at the k-th via
    time and 0 at the other knots, zero slope at both ends: ``q(t) = s_1(t) a + s_2(t) b``.
    """
    t = as_float_array("t", t, ndim=1)
    if np.any(t < 0) or np.any(t > 1):
        raise ValueError("t must lie in [0, 1]")
    derivative = check_int("derivative", derivative, minimum=0, maximum=3)
    return _spline(via_times)(t, derivative)


def profile_gram(via_times=SEQUENTIAL_TIMES):
    """``C_kl = int_0^1 s_k''(t) s_l''(t) dt`` (2, 2), exact.

    ``s''`` is linear on each knot interval, so two Gauss-Legendre points per interval integrate
    the quadratic products exactly.
    """
    t1, t2 = check_via_times(via_times)
    breaks = np.array([0.0, t1, t2, 1.0])
    nodes, weights = np.polynomial.legendre.leggauss(2)
    half, mid = 0.5 * np.diff(breaks), 0.5 * (breaks[1:] + breaks[:-1])
    t = (mid[:, None] + half[:, None] * nodes).ravel()
    w = (half[:, None] * weights).ravel()
    S2 = _spline((t1, t2))(t, 2)  # (6, 2)
    C = np.einsum("i,ik,il->kl", w, S2, S2)
    return 0.5 * (C + C.T)


def sequential_cost(A, B, via_times=SEQUENTIAL_TIMES):
    """``int |q''|^2`` of ``q(t) = s_1(t) a + s_2(t) b`` per demo: (N,) for A, B (N, n)."""
    C = profile_gram(via_times)
    return (C[0, 0] * np.sum(A * A, -1) + 2 * C[0, 1] * np.sum(A * B, -1)
            + C[1, 1] * np.sum(B * B, -1))


def motion_range(A, B, via_times=SEQUENTIAL_TIMES):
    """Smallest and largest value of every joint along the whole motion ``s_1 a + s_2 b``.

    Each joint is a cubic on each of the three knot intervals; its extrema there are at the
    interval's ends or at a root of its derivative (a quadratic), all evaluated exactly.

    Parameters
    ----------
    A, B : array_like, shape (N, n)
        Via postures at t1 and t2.

    Returns
    -------
    lo, hi : ndarray, shape (N, n)
    """
    A = as_float_array("A", A, ndim=2)
    B = as_float_array("B", B, ndim=2, shape=A.shape)
    sp = _spline(via_times)
    c = sp.c  # (4, 3, 2): c[k, i, p] coefficient of (t - x_i)^(3-k) of profile p
    coef = c[..., 0][None, None] * A[:, :, None, None] + c[..., 1][None, None] * B[:, :, None, None]
    # coef: (N, n, 4, 3) -- over (power, interval)
    h = np.diff(sp.x)  # (3,)
    c3, c2, c1, c0 = (coef[:, :, k, :] for k in range(4))  # (N, n, 3)

    def value(tau):
        return ((c3 * tau + c2) * tau + c1) * tau + c0

    cands = [value(np.zeros(3)), value(h)]
    # derivative 3 c3 tau^2 + 2 c2 tau + c1 = 0
    qa, qb, qc = 3 * c3, 2 * c2, c1
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.clip(disc, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = np.where(qb != 0, -qc / qb, 0.0)
        roots = [np.where(np.abs(qa) > 1e-300, (-qb + sq) / (2 * qa), lin),
                 np.where(np.abs(qa) > 1e-300, (-qb - sq) / (2 * qa), lin)]
    for r in roots:
        ok = (disc >= 0) & np.isfinite(r) & (r >= 0) & (r <= h)
        v = value(np.where(ok, r, 0.0))
        cands.append(np.where(ok, v, cands[0]))
    allc = np.stack(cands, axis=-1)  # (N, n, 3, k)
    return allc.min(axis=(-1, -2)), allc.max(axis=(-1, -2))


def within_limits(task, A, B):
    """Whether each demo's whole motion stays within the task's joint limits, (N,) bool."""
    limits = getattr(task, "joint_limits", None)
    if limits is None:
        return np.ones(len(A), dtype=bool)
    lo, hi = motion_range(A, B, task.via_times)
    lower, upper = (np.asarray(a, dtype=float) for a in limits)
    return np.all((lo >= lower) & (hi <= upper), axis=1)


# ---------------------------------------------------------------------- the tasks
class SequentialTask:
    """Two sub-tasks of one arm at via times t1 < t2 of one rest-to-rest motion.

    Subclasses set ``name`` and ``sub_names`` (two registry names of
    :data:`taskmp_drake.tasks.TASKS` on the same arm).

    Parameters
    ----------
    via_times : (float, float), default :data:`SEQUENTIAL_TIMES`
        ``0 < t1 < t2 < 1``.
    ranges : dict, optional
        ``{"<variable>@k": (lo, hi)}`` for every column; default the sub-tasks' default boxes.

    Attributes
    ----------
    subtasks : (Task, Task)
        Sub-task k with ``via_time = t_k``.
    variable_names : tuple of str
        ``<sub-task 1 variable>@1 ...`` then ``<sub-task 2 variable>@2 ...``.
    """

    name = "sequential"
    sub_names = ()

    def __init__(self, via_times=SEQUENTIAL_TIMES, ranges=None):
        self.via_times = check_via_times(via_times)
        subs = []
        for k, (name, t) in enumerate(zip(self.sub_names, self.via_times), start=1):
            kw = {"via_time": t}
            if ranges is not None:
                kw["ranges"] = self._sub_ranges(ranges, name, k)
            subs.append(make_task(name, **kw))
        if subs[0].n_links != subs[1].n_links:
            raise ValueError(f"{self.name}: sub-tasks on arms of {subs[0].n_links} and "
                             f"{subs[1].n_links} joints")
        self.subtasks = tuple(subs)
        self.n_links = subs[0].n_links
        self.variable_names = tuple(f"{v}@{k}" for k, s in enumerate(subs, start=1)
                                    for v in s.variable_names)
        self.units = tuple(u for s in subs for u in s.units)
        self.ranges = {f"{v}@{k}": s.ranges[v] for k, s in enumerate(subs, start=1)
                       for v in s.variable_names}
        self.dims = tuple(s.dim for s in subs)

    def _sub_ranges(self, ranges, name, k):
        if not isinstance(ranges, dict):
            raise TypeError(f"ranges must be a dict name -> (lo, hi), got {type(ranges).__name__}")
        own = {key[: -len(f"@{k}")]: v for key, v in ranges.items() if key.endswith(f"@{k}")}
        return own

    # ---- bookkeeping
    @property
    def dim(self):
        return sum(self.dims)

    @property
    def arm(self):
        return self.subtasks[0].arm

    @property
    def joint_limits(self):
        """Joint limits of the arm (lower, upper), or None (the planar arms)."""
        return getattr(self.subtasks[0], "joint_limits", None)

    def split(self, X):
        """The sub-task columns ``(X_1, X_2)`` of X (..., dim)."""
        X = np.asarray(X, dtype=float)
        if X.shape[-1] != self.dim:
            raise ValueError(f"X must have {self.dim} columns {list(self.variable_names)}, got "
                             f"shape {X.shape}")
        return X[..., : self.dims[0]], X[..., self.dims[0]:]

    def bounds(self):
        lo = np.array([self.ranges[k][0] for k in self.variable_names])
        hi = np.array([self.ranges[k][1] for k in self.variable_names])
        return lo, hi

    def sample(self, n, random_state=None):
        """Task variables drawn uniformly from the range box, shape (n, dim)."""
        n = check_int("n", n, minimum=1)
        rng = check_random_state(random_state)
        lo, hi = self.bounds()
        return lo + (hi - lo) * rng.uniform(size=(n, self.dim))

    def reachable(self, X):
        X1, X2 = self.split(X)
        return self.subtasks[0].reachable(X1) & self.subtasks[1].reachable(X2)

    def achieved(self, A, B):
        """Achieved sub-task variables of via postures A (at t1) and B (at t2), (..., dim)."""
        return np.concatenate([self.subtasks[0].achieved(A), self.subtasks[1].achieved(B)], -1)

    def residual(self, A, B, X):
        """Both via constraints, ``[r_1(a, x_1), r_2(b, x_2)]`` (..., m1 + m2)."""
        X1, X2 = self.split(X)
        return np.concatenate([self.subtasks[0].residual(A, X1),
                               self.subtasks[1].residual(B, X2)], -1)

    def config(self):
        return {"name": self.name, "via_times": list(self.via_times),
                "ranges": {k: list(v) for k, v in self.ranges.items()}}

    def link_points(self, Q):
        return self.subtasks[0].link_points(Q)

    def target_points(self, x):
        x1, x2 = self.split(np.asarray(x, dtype=float))
        return np.concatenate([self.subtasks[0].target_points(x1),
                               self.subtasks[1].target_points(x2)])

    def __repr__(self):
        return f"{type(self).__name__}(via_times={self.via_times}, ranges={self.ranges})"


class SequentialTask2(SequentialTask):
    """Task2's pose (x, y, phi) at t1 and another pose at t2 (7-link arm)."""

    name = "seq-task2"
    sub_names = ("task2", "task2")


class SequentialTask1(SequentialTask):
    """Task1's y_11 at t1 and y_ee at t2 (20-link arm; both points on x = 8 at both times)."""

    name = "seq-task1"
    sub_names = ("task1-y11", "task1-yee")


class SequentialSpatial(SequentialTask):
    """The iiwa14's ``ee`` position at t1 and its orientation at t2 (joint limits all along)."""

    name = "seq-spatial"
    sub_names = ("spatial-position", "spatial-orientation")


#: The sequential tasks (entries of :data:`taskmp_drake.tasks.TASKS`).
SEQUENTIAL_TASKS = {cls.name: cls for cls in (SequentialTask2, SequentialTask1, SequentialSpatial)}
TASKS.update(SEQUENTIAL_TASKS)


# ---------------------------------------------------------------------- coupled posture problem
def whitening(via_times):
    """``(M, c0)`` with ``[a b] = U M`` and cost ``c0 |U|^2``: ``M = sqrt(c0) L^-1``, C = L L^T."""
    from scipy.linalg import solve_triangular

    C = profile_gram(via_times)
    L = np.linalg.cholesky(C)
    c0 = 0.5 * float(np.trace(C))
    return np.sqrt(c0) * solve_triangular(L, np.eye(2), lower=True), c0


class CoupledPostures(Task):
    """The demonstration of a :class:`SequentialTask` as one minimum-norm posture problem.

    Variables ``u = [u_1; u_2]`` (2 n), the whitened via postures: ``[a_j b_j] = [u_1j u_2j] M``
    (:func:`whitening`), so ``int |q''|^2 = c0 |u|^2``. Residual rows: sub-task 1's at a, then
    sub-task 2's at b; Jacobian and Lagrangian Hessian by the chain rule through the constant M.
    Only what :func:`taskmp_drake.demos.solve_postures` reads is offered (no arm: the Drake check
    runs on the sub-tasks, :func:`solve_sequential_postures`).
    """

    def __init__(self, seq):
        if not isinstance(seq, SequentialTask):
            raise TypeError(f"seq must be a SequentialTask, got {type(seq).__name__}")
        self.seq = seq
        self.name = f"{seq.name}/coupled"
        self.variable_names = seq.variable_names
        self.units = seq.units
        self.constraint_names = tuple(f"{r} @{k}" for k, s in enumerate(seq.subtasks, start=1)
                                      for r in s.constraint_names)
        n = seq.n_links
        self.n_links = 2 * n
        self._n = n
        self.link_length = None
        self.via_time = None
        self._arm = None
        self.ranges = dict(seq.ranges)
        self.M, self.c0 = whitening(seq.via_times)
        caps = [getattr(s, "newton_max_step", None) for s in seq.subtasks]
        caps = [c for c in caps if c]
        if caps:  # a step of at most this in u moves a and b by at most the sub-tasks' cap
            self.newton_max_step = min(caps) / np.abs(self.M).sum(axis=0).max()

    def postures(self, U):
        """Via postures ``(A, B)`` (..., n) of whitened variables U (..., 2 n)."""
        n, M = self._n, self.M
        u1, u2 = U[..., :n], U[..., n:]
        return M[0, 0] * u1 + M[1, 0] * u2, M[0, 1] * u1 + M[1, 1] * u2

    def whiten(self, A, B):
        """Inverse of :meth:`postures`: U (..., 2 n) of via postures A, B (..., n)."""
        Minv = np.linalg.inv(self.M)  # 2 x 2, constant
        u1 = Minv[0, 0] * A + Minv[1, 0] * B
        u2 = Minv[0, 1] * A + Minv[1, 1] * B
        return np.concatenate([u1, u2], axis=-1)

    def _evaluate(self, q, X, jacobian):
        s1, s2 = self.seq.subtasks
        A, B = self.postures(q)
        X1, X2 = X[..., : self.seq.dims[0]], X[..., self.seq.dims[0]:]
        r1, J1 = s1._evaluate(A, X1, jacobian)
        r2, J2 = s2._evaluate(B, X2, jacobian)
        shape = np.broadcast_shapes(r1.shape[:-1], r2.shape[:-1])
        r = np.concatenate([np.broadcast_to(r1, shape + r1.shape[-1:]),
                            np.broadcast_to(r2, shape + r2.shape[-1:])], axis=-1)
        if not jacobian:
            return r, None
        M = self.M
        J1 = np.broadcast_to(J1, shape + J1.shape[-2:])
        J2 = np.broadcast_to(J2, shape + J2.shape[-2:])
        top = np.concatenate([M[0, 0] * J1, M[1, 0] * J1], axis=-1)
        bottom = np.concatenate([M[0, 1] * J2, M[1, 1] * J2], axis=-1)
        return r, np.concatenate([top, bottom], axis=-2)

    def _lagrangian_hessian(self, q_v, lam):
        s1, s2 = self.seq.subtasks
        A, B = self.postures(q_v)
        m1 = s1.n_constraints
        H1 = s1._lagrangian_hessian(A, lam[..., :m1])
        H2 = s2._lagrangian_hessian(B, lam[..., m1:])
        shape = np.broadcast_shapes(H1.shape, H2.shape)
        H1, H2 = np.broadcast_to(H1, shape), np.broadcast_to(H2, shape)
        M = self.M
        g1, g2 = M[:, 0], M[:, 1]  # d a / d (u1, u2), d b / d (u1, u2)
        blocks = [[g1[p] * g1[r] * H1 + g2[p] * g2[r] * H2 for r in range(2)] for p in range(2)]
        return np.concatenate([np.concatenate(row, axis=-1) for row in blocks], axis=-2)

    def _reachable(self, X):
        return self.seq.reachable(X)

    def _check_ranges(self):
        pass

    def _achieved(self, q):
        A, B = self.postures(q)
        return self.seq.achieved(A, B)

    def config(self):
        return {"coupled": self.seq.config()}

    def __repr__(self):
        return f"CoupledPostures({self.seq!r})"


def solve_sequential_postures(task, X, seed=0, n_starts=None, n_neighbours=10, polish="certify",
                              max_passes=None, reference=None):
    """Optimal via postures (a, b) of sequential tasks X, batched (the fast path).

    :func:`taskmp_drake.demos.solve_postures` on :class:`CoupledPostures` (random starts,
    Gauss-Newton + Newton-KKT, neighbour warm starts), then the Drake stage: SNOPT from the
    demos whose Newton-KKT point lacks the second-order certificate (``polish`` "certify"; every
    demo with "snopt"), and the plant check of each via posture against its own sub-task
    (:func:`taskmp_drake.demos.drake_residual_error` <= ``DRAKE_TOL``; skipped with "none").
    Joint limits along the whole motion (:func:`within_limits`) decide ``solved`` too.

    Parameters
    ----------
    task : SequentialTask
    X : array_like, shape (N, dim)
    seed, n_starts, n_neighbours, max_passes
        As :func:`taskmp_drake.demos.solve_postures` (``n_starts`` default: its rule on the
        coupled problem, ``max(8, 2 n - m)``).
    polish : {"certify", "snopt", "verify", "none"}
    reference : tuple (X_ref, U_ref), optional
        Solved demos (whitened variables) that also serve as warm starts.

    Returns
    -------
    dict
        ``A``, ``B`` (N, n) via postures at t1 and t2; ``U`` (N, 2 n); ``solved`` (N,) bool;
        ``costs`` (N,); ``residual`` (N,) max |r| (numpy); ``drake_residual`` (N,);
        ``within_limits`` (N,) bool; ``certified`` (N,) bool; ``snopt_polished`` int;
        ``timings`` dict.
    """
    from taskmp_drake import demos as D

    if not isinstance(task, SequentialTask):
        raise TypeError(f"task must be a SequentialTask, got {type(task).__name__}")
    if polish not in D.POLISH_MODES:
        raise ValueError(f"polish must be one of {D.POLISH_MODES}, got {polish!r}")
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    coupled = CoupledPostures(task)
    kw = {} if max_passes is None else {"max_passes": max_passes}
    t0 = time.perf_counter()
    sol = D.solve_postures(coupled, X, seed=seed, n_starts=n_starts, n_neighbours=n_neighbours,
                           polish="none", reference=reference, **kw)
    timings = dict(sol["timings"])
    U, solved = sol["q_v"].copy(), sol["solved"].copy()
    N = len(X)
    # the second-order certificate of every point (one Newton-KKT pass from it; rows frozen
    # once converged, so the points do not move)
    t1 = time.perf_counter()
    cert = np.zeros(N, dtype=bool)
    if solved.any():
        ids = np.flatnonzero(solved)
        out = D.solve_min_norm(coupled, X[ids], U[ids], max_iter=3)
        cert[ids] = out["certified"]
        U[ids] = np.where(out["converged"][:, None], out["q"], U[ids])
    n_polished = 0
    if polish in ("certify", "snopt") and solved.any():
        todo = solved & (~cert if polish == "certify" else True)
        ids = np.flatnonzero(todo)
        n_polished = int(ids.size)
        if ids.size:
            res = D._polish(coupled, X[ids], U[ids])
            U[ids] = res["q"]
            solved[ids[~res["feasible"]]] = False
    timings["drake_snopt"] = time.perf_counter() - t1
    A, B = coupled.postures(U)
    X1, X2 = task.split(X)
    t2 = time.perf_counter()
    drake_res = np.full(N, np.nan)
    if polish != "none":
        drake_res = np.maximum(D.drake_residual_error(task.subtasks[0], A, X1),
                               D.drake_residual_error(task.subtasks[1], B, X2))
        solved &= drake_res <= D.DRAKE_TOL
    timings["drake_check"] = time.perf_counter() - t2
    residual = np.abs(task.residual(A, B, X)).max(axis=1)
    inside = within_limits(task, A, B)
    solved &= (residual <= 1e-9) & inside
    timings["total"] = time.perf_counter() - t0
    return {"A": A, "B": B, "U": U, "solved": solved, "costs": sequential_cost(A, B, task.via_times),
            "residual": residual, "drake_residual": drake_res, "within_limits": inside,
            "certified": cert, "snopt_polished": n_polished, "passes": sol["passes"],
            "timings": timings}


# ---------------------------------------------------------------------- datasets
def _demo_set_class():
    from taskmp_drake.demos import DemoSet

    @dataclass
    class SequentialDemoSet(DemoSet):
        """A :class:`~taskmp_drake.demos.DemoSet` of a sequential task: ``q_v`` holds the via
        postures at t1, ``q_v2`` those at t2; ``Q = s_1(t) q_v + s_2(t) q_v2``."""

        q_v2: np.ndarray = None
        ARRAYS = ("X", "q_v", "q_v2", "times", "Q", "W", "costs")

        def _check_consistent(self, path):
            super()._check_consistent(path)
            if self.q_v2 is None or self.q_v2.shape != self.q_v.shape \
                    or not np.all(np.isfinite(self.q_v2)):
                raise ValueError(f"{path}: q_v2 must hold finite floats of q_v's shape")

    return SequentialDemoSet


_SEQ_SET = {}


def SequentialDemoSet():  # noqa: N802 (a class, built on first use: demos imports Drake lazily)
    """The class of sequential demonstration sets (a :class:`~taskmp_drake.demos.DemoSet`)."""
    if "cls" not in _SEQ_SET:
        _SEQ_SET["cls"] = _demo_set_class()
    return _SEQ_SET["cls"]


def sequential_demo_config(task, n, seed, n_basis=10, n_times=100, n_starts=None,
                           n_neighbours=10, polish="certify", weight_fit="via-exact"):
    from taskmp_drake import demos as D

    coupled = CoupledPostures(task)
    return {"format_version": D.FORMAT_VERSION, "package_version": D._version(),
            "task": task.config(), "n": n, "seed": seed,
            "basis": {"n_basis": n_basis, "kind": "gaussian", "ridge": 1e-10, "fit": weight_fit},
            "n_times": n_times,
            "solver": {"method": "coupled min-norm posture pair (demos.solve_postures) + Drake",
                       "version": D.SOLVER_VERSION, "sequential_version": SEQUENTIAL_VERSION,
                       "n_starts": D.default_n_starts(coupled) if n_starts is None else n_starts,
                       "n_neighbours": n_neighbours, "polish": polish}}


def generate_sequential_demos(task, n, seed, n_basis=10, n_times=100, n_starts=None,
                              n_neighbours=10, polish="certify", cache_dir=None, use_cache=True,
                              weight_fit="via-exact"):
    """Sample n sequential tasks and compute their optimal demonstrations (cached).

    Like :func:`taskmp_drake.demos.generate_demos`: ``task.sample(n, seed)``, the fast path
    :func:`solve_sequential_postures`, unsolved samples replaced by fresh draws from
    ``RandomState([seed, k])`` (rounds k = 1, 2, 3; recorded in ``metadata["failures"]``),
    ``RuntimeError`` if any stay unsolved; the trajectories ``s_1(t) a + s_2(t) b`` on
    ``linspace(0, 1, n_times)`` and their weights: ``weight_fit="via-exact"`` (default) the ridge
    fit constrained to reproduce both via postures exactly, ``"ridge"`` the thesis's plain fit.
    Cached like the single-via sets (same folder, hashed configuration, atomic writes).

    Returns
    -------
    SequentialDemoSet
        ``X`` (n, dim), ``q_v`` / ``q_v2`` (n, n_links), ``Q`` (n, T, n_links), ``W``, ``costs``.
    """
    from taskmp_drake import demos as D
    from taskmp_drake.promp import Basis

    if isinstance(task, str):
        task = make_task(task)
    if not isinstance(task, SequentialTask):
        raise TypeError(f"task must be a SequentialTask or its name, got {type(task).__name__}")
    n = check_int("n", n, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    n_times = check_int("n_times", n_times, minimum=2)
    basis = Basis(check_int("n_basis", n_basis, minimum=1))
    if weight_fit not in D.WEIGHT_FITS:
        raise ValueError(f"weight_fit must be one of {D.WEIGHT_FITS}, got {weight_fit!r}")
    config = sequential_demo_config(task, n, seed, n_basis, n_times, n_starts, n_neighbours, polish,
                                    weight_fit)
    cls = SequentialDemoSet()
    key, path, cached = D.cached_demo_set(cls, task, config, cache_dir, use_cache)
    if cached is not None:
        return cached
    t_start = time.perf_counter()
    kw = dict(seed=seed, n_starts=n_starts, n_neighbours=n_neighbours, polish=polish)
    X = task.sample(n, random_state=seed)
    sol = solve_sequential_postures(task, X, **kw)
    A, B, U, solved = sol["A"], sol["B"], sol["U"], sol["solved"].copy()

    def resolve(bad, new_X):
        sub = solve_sequential_postures(task, new_X, reference=(X[solved], U[solved]), **kw)
        A[bad], B[bad], U[bad] = sub["A"], sub["B"], sub["U"]
        return sub["solved"]

    replacements = D.replace_unsolved(
        task, X, seed, solved, resolve,
        note=lambda i: {"within_limits": bool(sol["within_limits"][i])})
    times = np.linspace(0.0, 1.0, n_times)
    S = sequential_profiles(times, task.via_times)  # (T, 2)
    Q = S[None, :, 0, None] * A[:, None, :] + S[None, :, 1, None] * B[:, None, :]
    if weight_fit == "ridge":
        W = basis.weights(times, Q, ridge=1e-10)
    else:
        W = basis.weights(times, Q, ridge=1e-10, via_times=list(task.via_times),
                          via_values=np.stack([A, B], axis=1))
    costs = sequential_cost(A, B, task.via_times)
    elapsed = time.perf_counter() - t_start
    meta = {"config": config, "cache_key": key, "task": task.config(),
            "ranges": {k: list(v) for k, v in task.ranges.items()},
            "arm": {"n_links": task.n_links},
            "basis": {"n_basis": basis.n_basis, "kind": "gaussian", "width": basis.width,
                      "ridge": 1e-10, "fit": weight_fit},
            "solver": config["solver"],
            "cost": {"definition": COST_TEXT, "gram": profile_gram(task.via_times).tolist(),
                     "min": float(costs.min()), "median": float(np.median(costs)),
                     "max": float(costs.max())},
            "seed": seed, "failures": {"n_replaced": len(replacements),
                                       "replacements": replacements},
            "timings": {**{k: float(v) for k, v in sol["timings"].items()}, "wall": elapsed},
            "version": {"package": D._version(), "git_commit": D._git_commit(),
                        "drake": D._drake_version()}}
    demos = cls(X=X, q_v=A, q_v2=B, times=times, Q=Q, W=W, costs=costs, metadata=meta)
    if use_cache:
        demos.save_to_cache(path)
    return demos


# ---------------------------------------------------------------------- the reference
def sequential_knots(n_control_points, via_times=SEQUENTIAL_TIMES):
    """Clamped cubic knots on [0, 1] with t1 and t2 among them (intervals split by length)."""
    K = check_int("n_control_points", n_control_points, minimum=7)
    t1, t2 = check_via_times(via_times)
    n_int = K - 3
    ends = np.array([0.0, t1, t2, 1.0])
    counts = np.maximum(1, np.round(n_int * np.diff(ends)).astype(int))
    counts[-1] = n_int - counts[:-1].sum()
    if counts[-1] < 1:
        raise ValueError(f"{K} control points are too few for via times {via_times}")
    pieces = [np.linspace(a, b, c + 1)[1:] for a, b, c in zip(ends[:-1], ends[1:], counts)]
    interior = np.concatenate(pieces)[:-1]
    return np.concatenate([np.zeros(4), interior, np.ones(4)])


def _hat_profiles(t, via_times):
    """A non-optimal seed time profile: piecewise linear through the knots (T, 2)."""
    t1, t2 = via_times
    return np.stack([np.interp(t, [0, t1, t2, 1], [0, 1, 0, 0]),
                     np.interp(t, [0, t1, t2, 1], [0, 0, 1, 0])], axis=-1)


@dataclass
class SequentialTrajectory:
    """Outcome of :func:`solve_sequential_trajectory`."""

    control_points: np.ndarray
    knots: np.ndarray
    cost: float
    q_via: np.ndarray  # (2, n): q(t1), q(t2)
    residual_norm: float
    success: bool
    status: str
    motion_min: np.ndarray
    motion_max: np.ndarray

    def evaluate(self, t, derivative=0):
        from taskmp_drake.trajopt import basis_matrix

        return basis_matrix(self.knots, t, derivative) @ self.control_points


def solve_sequential_trajectory(task, x, q_seed=None, n_control_points=24, n_ik_starts=4,
                                solver_options=None):
    """The full trajectory optimisation of a sequential task as one ``MathematicalProgram``.

    Variables: the whitened interior control points of a clamped cubic B-spline whose knots
    include t1 and t2 (:func:`sequential_knots`; rest to rest by the four fixed end control
    points), so the clamped cubic spline through the via postures -- the optimum -- lies in the
    spline space exactly. Cost: the exact ``int |q''|^2`` (``trajopt.acceleration_gram``); both
    via constraints with analytic Jacobians (``trajopt._ViaConstraint``); joint limits on every
    control point (the curve lies in their convex hull). SNOPT with ``trajopt.SNOPT_OPTIONS``.

    Parameters
    ----------
    task : SequentialTask
    x : array_like, shape (dim,)
    q_seed : None or (a, b)
        Seed via postures (default: each sub-task's minimum-norm posture from
        ``trajopt.solve_posture``, independent of the fast path), put on the piecewise-linear
        profiles (not the optimal ones), so the program shapes the time profile itself.
    n_control_points : int

    Returns
    -------
    SequentialTrajectory
    """
    from pydrake.solvers import MathematicalProgram
    from scipy.linalg import solve_triangular

    from taskmp_drake import trajopt as T

    x = as_float_array("x", x, ndim=1, shape=(task.dim,))
    x1, x2 = task.split(x)
    n = task.n_links
    knots = sequential_knots(n_control_points, task.via_times)
    K = knots.size - 4
    G = T.acceleration_gram(knots)
    free = np.arange(2, K - 2)
    L = np.linalg.cholesky(G[np.ix_(free, free)])
    to_P = solve_triangular(L.T, np.eye(free.size), lower=False)
    if q_seed is None:
        starts = T._ik_starts(n, n_ik_starts)
        a = T.solve_posture(task.subtasks[0], x1, starts)[0]
        b = T.solve_posture(task.subtasks[1], x2, starts)[0]
    else:
        a, b = (as_float_array("q_seed", q, ndim=1, shape=(n,)) for q in q_seed)
    t_fit = np.linspace(0.0, 1.0, 8 * K + 1)
    B_fit = T.basis_matrix(knots, t_fit)[:, free]
    H = _hat_profiles(t_fit, task.via_times)
    c = np.linalg.lstsq(B_fit, H, rcond=None)[0]  # (F, 2)
    P0 = np.zeros((K, n))
    P0[free] = c[:, :1] * a[None] + c[:, 1:] * b[None]
    prog = MathematicalProgram()
    Y = prog.NewContinuousVariables(free.size, n, "Y")
    for j in range(n):
        prog.AddQuadraticCost(2.0 * np.eye(free.size), np.zeros(free.size), Y[:, j],
                              is_convex=True)
    for sub, xs, tv in zip(task.subtasks, (x1, x2), task.via_times):
        b_v = T.basis_matrix(knots, np.array([tv]))[0]
        w = solve_triangular(L, b_v[free], lower=True)
        m = sub.n_constraints
        prog.AddConstraint(T._ViaConstraint(sub, xs, w, n), np.zeros(m), np.zeros(m),
                           Y.reshape(-1), description=f"via at {tv:g}")
    limits = T._joint_limits(task.subtasks[0])
    if limits is not None:
        for j in range(n):
            prog.AddLinearConstraint(to_P, np.full(free.size, limits[0][j]),
                                     np.full(free.size, limits[1][j]), Y[:, j])
    prog.SetInitialGuess(Y, L.T @ P0[free])
    result, _ = T._solve(prog, "snopt", None, solver_options, "whitened")
    P = np.zeros((K, n))
    P[free] = to_P @ result.GetSolution(Y)
    q_via = T.basis_matrix(knots, np.array(task.via_times)) @ P
    res = task.residual(q_via[0], q_via[1], x)
    fine = T.basis_matrix(knots, np.linspace(0, 1, 2001)) @ P
    return SequentialTrajectory(
        control_points=P, knots=knots, cost=float(np.einsum("kj,kl,lj->", P, G, P)),
        q_via=q_via, residual_norm=float(np.max(np.abs(res))),
        success=bool(result.is_success()), status=result.get_solution_result().name,
        motion_min=fine.min(axis=0), motion_max=fine.max(axis=0))


# ---------------------------------------------------------------------- the test cycle
def via_postures(task, basis, W):
    """Postures ``(q(t1), q(t2))`` (N, n) of weights W (N, n * n_basis)."""
    W = as_float_array("W", W, ndim=2, shape=(None, task.n_links * basis.n_basis))
    Y = basis.trajectories(np.array(task.via_times), W, task.n_links)  # (N, 2, n)
    return Y[:, 0], Y[:, 1]


def trajectory_cost(basis, W, n_dofs, n_intervals=200):
    """``int_0^1 |q''|^2 dt`` of the basis trajectories of W (N, dw), (N,).

    ``q''`` as the central difference (step 1e-6) of the analytic basis velocities, integrated by
    5-point Gauss-Legendre on ``n_intervals`` equal intervals (relative error below 1e-8 for
    smooth bases such as the normalised Gaussians).
    """
    W = as_float_array("W", W, ndim=2)
    nodes, weights = np.polynomial.legendre.leggauss(5)
    edges = np.linspace(0.0, 1.0, check_int("n_intervals", n_intervals, minimum=1) + 1)
    half, mid = 0.5 * np.diff(edges), 0.5 * (edges[1:] + edges[:-1])
    t = (mid[:, None] + half[:, None] * nodes).ravel()
    w = (half[:, None] * weights).ravel()
    h = 1e-6
    acc = (basis.trajectories(t + h, W, n_dofs, derivative=1)
           - basis.trajectories(t - h, W, n_dofs, derivative=1)) / (2 * h)  # (N, T, D)
    return np.einsum("t,nt->n", w, np.sum(acc**2, axis=-1))
