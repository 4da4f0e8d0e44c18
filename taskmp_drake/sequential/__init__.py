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

Modules: :mod:`.profiles` (the optimal time profiles, their cost and motion range),
:mod:`.reference` (the full trajectory optimisation); the tasks, the coupled posture problem and
the demonstration sets are here.
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake._checks import as_float_array, check_int, check_random_state
from taskmp_drake.tasks import TASKS, Task, make_task

from .profiles import (
    COST_TEXT,
    SEQUENTIAL_TIMES,
    check_via_times,
    motion_range,
    profile_gram,
    sequential_cost,
    sequential_profiles,
    within_limits,
)
from .reference import SequentialTrajectory, sequential_knots, solve_sequential_trajectory

__all__ = [
    "SEQUENTIAL_TIMES", "SEQUENTIAL_VERSION", "COST_TEXT", "check_via_times", "sequential_profiles",
    "profile_gram", "sequential_cost", "motion_range", "within_limits", "SequentialTask",
    "SequentialTask2", "SequentialTask1", "SequentialSpatial", "SEQUENTIAL_TASKS", "whitening",
    "CoupledPostures", "solve_sequential_postures", "SequentialDemoSet", "sequential_demo_config",
    "generate_sequential_demos", "sequential_knots", "SequentialTrajectory",
    "solve_sequential_trajectory", "via_postures", "trajectory_cost",
]

#: Version of the sequential demonstration generator (part of the cache key)
SEQUENTIAL_VERSION = 1
_RESIDUAL_TOL = 1e-9  # largest via-constraint residual of a solved demonstration
_WEIGHT_RIDGE = 1e-10  # ridge of the demonstrations' weight fit (recorded in the cache key)
_FD_STEP = 1e-6  # central-difference step of trajectory_cost's accelerations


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
    solved &= (residual <= _RESIDUAL_TOL) & inside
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
            "basis": {"n_basis": n_basis, "kind": "gaussian", "ridge": _WEIGHT_RIDGE, "fit": weight_fit},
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
    n, seed, n_times, checked_n_basis = D.check_set_arguments(n, seed, n_times, n_basis, weight_fit)
    basis = Basis(checked_n_basis)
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
    W = D.fit_weights_at(basis, times, Q, task.via_times, np.stack([A, B], axis=1), _WEIGHT_RIDGE,
                         weight_fit)
    costs = sequential_cost(A, B, task.via_times)
    elapsed = time.perf_counter() - t_start
    meta = {"config": config, "cache_key": key, "task": task.config(),
            "ranges": {k: list(v) for k, v in task.ranges.items()},
            "arm": {"n_links": task.n_links},
            "basis": {"n_basis": basis.n_basis, "kind": "gaussian", "width": basis.width,
                      "ridge": _WEIGHT_RIDGE, "fit": weight_fit},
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
    h = _FD_STEP
    acc = (basis.trajectories(t + h, W, n_dofs, derivative=1)
           - basis.trajectories(t - h, W, n_dofs, derivative=1)) / (2 * h)  # (N, T, D)
    return np.einsum("t,nt->n", w, np.sum(acc**2, axis=-1))
