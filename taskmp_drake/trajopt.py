"""Reference solver: the full via-point trajectory optimisation as one Drake MathematicalProgram.

Problem (the cost used for every demonstration in the package)::

    minimise    J[q] = integral_0^1 |q''(t)|^2 dt
    subject to  q(0) = q(1) = 0,  q'(0) = q'(1) = 0            (rest to rest, duration 1)
                task.residual(q(t_v), x) = 0                    (the via constraint)

Discretisation: q(t) is a clamped cubic B-spline (order 4) with ``K = n_control_points`` control
points P (K, n_links) on the knot vector of :func:`make_knots`. The decision variables are the
K - 4 *interior* control points: for a clamped cubic spline q(0) = P_0 and
q'(0) = 3 (P_1 - P_0) / t_4, so fixing P_0 = P_1 = P_{K-2} = P_{K-1} = 0 is exactly rest-to-rest
(``formulation="kto"`` instead keeps all K and states rest as path constraints).

Cost: exact. q'' is piecewise linear, so J = sum_j P[:, j]^T G P[:, j] with the Gram matrix
G_kl = integral B_k''(t) B_l''(t) dt, computed once per knot vector by Gauss-Legendre quadrature
that is exact for the piecewise-quadratic integrand (:func:`acceleration_gram`), and given to the
program as one convex C++ ``QuadraticCost`` per joint. (One dense cost over all variables is
evaluated on AutoDiffXd in O(N^3) per call and made the solves 3-10x slower.)

Formulations (``formulation``), all the same program with the same local minima:

* ``"whitened"`` (default): variables Y = L^T P[free] with G_ff = L L^T (Cholesky of the interior
  block of G), so the cost is |Y|^2 and SNOPT's quasi-Newton Hessian is right for the cost part
  from the start. Measured here (CPU per solve, IK seed included): 0.05-0.08 s (7-link) and
  0.25-0.3 s (20-link).
* ``"plain"``: the interior control points themselves: about 0.3 s and 4-14 s.
* ``"kto"``: ``pydrake.planning.KinematicTrajectoryOptimization`` (duration fixed to 1, its uniform
  knots) with the same cost and via constraint added to its program; the slowest of the three.

Via constraint: q(t_v) = b_v^T P with b_v the basis values at t_v; at most 4 are non-zero, so on the
plain control points the custom constraint is bound only to those (whitened: q(t_v) =
(L^{-1} b_v[free])^T Y, dense). Its Jacobian is the task's analytic Jacobian times the basis weights
(chain rule); AutoDiffXd input is handled in :class:`_ViaConstraint` (docs/design.md: AutoDiff through
Python objects is 10-20x slower). ``via_variable=True`` instead adds q_v as n variables tied to
the spline by a linear equality.

Knot at t_v: by default (``knot_at_via=True``) t_v is a knot: the interior knots are uniform on
[0, t_v] and on [t_v, 1]. The exact optimum of the continuous problem is one cubic on each side of
t_v with q, q' and q'' continuous (the third derivative jumps at t_v) -- a cubic spline with knots
{0, t_v, 1} -- so it lies in this spline space *exactly* and the reference can reach the true
optimum, cost 192 |q_v|^2 at t_v = 0.5: the fast-vs-reference comparison is then exact (equal
costs up to solver tolerance when both find the same posture). Without a knot at t_v
(``knot_at_via=False`` with K - 3 odd at t_v = 0.5, e.g. K = 20, as Drake's KTO would give) the
spline cannot represent the optimum, and the reference's cost lies strictly above 192 |q_v|^2 (by
about 4e-4 relative at K = 20): a slightly pessimistic reference, which makes "fast <= reference"
easier to pass. The default K = 21 has a knot at 0.5 in every formulation, KTO included.

Seed (``q_seed``): ``None``/``"ik"`` (default) solves a small posture program -- minimise |q_v|^2
subject to the via constraint, SNOPT, from ``n_ik_starts`` deterministic starts, keeping the
lowest-norm feasible posture -- and multiplies that posture with a *non-optimal* rest-to-rest bump
profile (sin^2 on each side of t_v) fitted into the spline, so the trajectory program still has to
shape the whole time profile itself. This seed is independent of the fast solver in ``demos``
(its own few starts, no warm-start passes), so it can land in a worse posture minimum than the fast
solver. ``"random"`` draws the interior control points from N(0, random_scale^2) with
``random_state`` (stress tests); an array of shape (n_links,) is a seed posture (with the bump
profile), an array of shape (K, n_links) the control points.

Solver: SNOPT (``pydrake.solvers.SnoptSolver``) with :data:`SNOPT_OPTIONS` (tight tolerances) and
the Hessian approximation of :data:`SNOPT_HESSIAN` for the formulation; if SNOPT does not report success (or is unavailable) and ``fallback=True``,
IPOPT is run from SNOPT's last point with :data:`IPOPT_OPTIONS` (``max_iter`` caps its heavy tail,
docs/design.md). ``solver="ipopt"`` uses IPOPT alone.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from taskmp_drake._checks import as_float_array, check_int, check_positive, check_random_state, check_via_time
from taskmp_drake.arms import PlanarArm
from taskmp_drake.bspline import (DEGREE, ORDER, acceleration_gram, basis_matrix,  # noqa: F401
                                  bump_profile, make_knots)

#: SNOPT options used by the reference solver (tight, so the reference is a trustworthy yardstick).
SNOPT_OPTIONS = {
    "Major optimality tolerance": 1e-8,
    "Major feasibility tolerance": 1e-10,
    "Minor feasibility tolerance": 1e-10,
    "Major iterations limit": 20000,
    "Iterations limit": 1000000,
    "Superbasics limit": 2000,
}

#: SNOPT Hessian approximation per formulation (measured): on the whitened variables the cost's
#: Hessian is the identity SNOPT starts from, and limited-memory BFGS was 2-3x faster than full
#: memory (20-link: 0.25-0.27 s vs 0.6-0.96 s CPU); on plain control points and KTO full memory
#: needed about 3x fewer iterations than limited memory.
SNOPT_HESSIAN = {"whitened": "limited memory", "plain": "full memory", "kto": "full memory"}

#: IPOPT options of the fallback (``max_iter`` bounds its heavy-tailed solve times).
IPOPT_OPTIONS = {
    "max_iter": 3000,
    "tol": 1e-10,
    "constr_viol_tol": 1e-10,
    "print_level": 0,
}

_FEASIBLE = 1e-8  # residual norm below which an IK posture counts as feasible
SUPPORT_TOL = 1e-14  # a control point whose basis value at t_v is above this moves q(t_v)
KNOT_TOL = 1e-12  # t_v is a knot when a knot lies this close to it
KNOTS_MATCH_TOL = 1e-14  # KinematicTrajectoryOptimization's knots must equal make_knots' to this


# ----------------------------------------------------------------------------- task adapters
class EndEffectorPoseTask:
    """Minimal via task used when an arm is passed instead of a task: end-effector pose at t_v.

    Parameters
    ----------
    arm : PlanarArm
    via_time : float

    Notes
    -----
    residual(q_v, X) = end_effector_pose(q_v) - X, shape (..., 3); X = (x, y, phi) with phi not
    wrapped (the same convention as ``PlanarArm.end_effector_pose``).
    """

    dim = 3

    def __init__(self, arm, via_time=0.5):
        self.arm = arm
        self.via_time = check_via_time(via_time)

    def residual(self, q_v, X):
        """Pose error, shape (..., 3), for q_v (..., n_links) and X (..., 3)."""
        return self.arm.end_effector_pose(q_v) - np.asarray(X, dtype=float)

    def residual_jacobian(self, q_v, X):
        """d residual / d q_v, shape (..., 3, n_links)."""
        q_v = np.asarray(q_v, dtype=float)
        J_pos = self.arm.tip_jacobians(q_v, tips=[self.arm.n_links - 1])[..., 0, :, :]  # (..., 2, n)
        ones = np.ones(q_v.shape[:-1] + (1, self.arm.n_links))
        return np.concatenate([J_pos, ones], axis=-2)


def _as_task(task_or_arm, via_time):
    if isinstance(task_or_arm, PlanarArm):
        return EndEffectorPoseTask(task_or_arm, 0.5 if via_time is None else via_time)
    required = ("arm", "via_time", "residual", "residual_jacobian")
    missing = [name for name in required if not hasattr(task_or_arm, name)]
    if missing:
        raise TypeError(
            "task_or_arm must be a PlanarArm or a task with attributes "
            f"{', '.join(required)}; {type(task_or_arm).__name__} lacks {', '.join(missing)}"
        )
    q_rest = getattr(task_or_arm, "q_rest", None)
    if q_rest is not None and np.any(q_rest):
        raise NotImplementedError(
            "the reference trajectory optimisation rests at q = 0; this task's arm rests at "
            f"q_rest = {np.asarray(q_rest).tolist()} (shift the joints by q_rest to use it)")
    if via_time is not None and float(via_time) != float(task_or_arm.via_time):
        raise ValueError(
            f"via_time={via_time} given with a task whose via_time is {task_or_arm.via_time}; "
            "pass via_time only with an arm"
        )
    check_via_time(task_or_arm.via_time)
    return task_or_arm


# ----------------------------------------------------------------------------- constraints
class _ViaConstraint:
    """Callable for ``prog.AddConstraint``: task residual at t_v as a function of the bound
    control points, with the analytic Jacobian; handles float and AutoDiffXd input.

    The bound variables are ``P[support, :]`` flattened row-major, shape (|support| * n,).
    """

    def __init__(self, task, x, b_support, n):
        self.task, self.x, self.b, self.n = task, x, b_support, n

    def _eval(self, z):
        P = z.reshape(self.b.size, self.n)  # (S, n)
        q_v = self.b @ P  # (n,)
        r = np.asarray(self.task.residual(q_v, self.x), dtype=float).reshape(-1)  # (m,)
        J = np.asarray(self.task.residual_jacobian(q_v, self.x), dtype=float)  # (m, n)
        # dr/dP[s, j] = J[:, j] * b[s]   (m, S, n)
        Jz = np.einsum("mj,s->msj", J, self.b).reshape(r.size, -1)
        return r, Jz

    def __call__(self, z):
        if z.dtype != object:
            return self._eval(np.asarray(z, dtype=float))[0]
        from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

        value = ExtractValue(z).reshape(-1)
        dz = ExtractGradient(z)  # (len(z), n_derivatives)
        r, Jz = self._eval(value)
        return InitializeAutoDiff(r, Jz @ dz).reshape(-1)


# ----------------------------------------------------------------------------- result
@dataclass
class TrajectoryResult:
    """Outcome of :func:`solve_full_trajectory`.

    Attributes
    ----------
    times : ndarray, shape (T,)
    q : ndarray, shape (T, n_links)
        Joint trajectory at ``times``.
    control_points : ndarray, shape (K, n_links)
        All control points (the four fixed zero rows included).
    knots : ndarray, shape (K + 4,)
    cost : float
        integral_0^1 |q''|^2 dt, exact from the spline (:func:`acceleration_gram`).
    q_via : ndarray, shape (n_links,)
        q(t_v).
    residual : ndarray, shape (m,)
        task.residual(q(t_v), x).
    residual_norm : float
        max |residual|.
    success : bool
        The final solver reported success.
    solver : str
        Name of the solver that produced the result (``"snopt"``, ``"ipopt"``, or
        ``"snopt+ipopt"`` when the fallback ran).
    status : str
        Drake's ``SolutionResult`` name of the final solve.
    solve_time : float
        Seconds inside ``Solve`` (all solver calls).
    total_time : float
        Seconds for the whole call (seed, program construction, solves, evaluation).
    seed_kind : str
        ``"ik"``, ``"random"``, ``"posture"`` or ``"control_points"``.
    via_time : float
    info : dict
        ``n_free_variables``, ``n_control_points``, ``formulation``, ``via_variable``,
        ``knot_at_via`` and ``ik_feasible`` (whether the IK seed's posture met the via constraint;
        None for other seeds).
    """

    times: np.ndarray
    q: np.ndarray
    control_points: np.ndarray
    knots: np.ndarray
    cost: float
    q_via: np.ndarray
    residual: np.ndarray
    residual_norm: float
    success: bool
    solver: str
    status: str
    solve_time: float
    total_time: float
    seed_kind: str
    via_time: float
    info: dict = field(default_factory=dict)

    def evaluate(self, t, derivative=0):
        """q(t) or a time derivative, shape (T, n_links), for t (T,)."""
        return basis_matrix(self.knots, t, derivative) @ self.control_points

    def trajectory(self):
        """The solution as a ``pydrake.trajectories.BsplineTrajectory``, values (n_links, 1)."""
        from pydrake.math import BsplineBasis
        from pydrake.trajectories import BsplineTrajectory

        basis = BsplineBasis(ORDER, list(self.knots))
        return BsplineTrajectory(basis, [p.reshape(-1, 1) for p in self.control_points])


# ----------------------------------------------------------------------------- solver
def _solve(prog, solver_name, guess, options_override, formulation="whitened"):
    from pydrake.solvers import IpoptSolver, SnoptSolver, SolverOptions

    solver = SnoptSolver() if solver_name == "snopt" else IpoptSolver()
    if solver_name == "snopt":
        defaults = {**SNOPT_OPTIONS, "Hessian": SNOPT_HESSIAN[formulation]}
    else:
        defaults = IPOPT_OPTIONS
    options = SolverOptions()
    for key, value in {**defaults, **(options_override or {})}.items():
        options.SetOption(solver.solver_id(), key, value)
    start = time.perf_counter()
    result = solver.Solve(prog, guess, options)
    return result, time.perf_counter() - start


def solve_posture(task, x, q_starts, solver_options=None):
    """Minimum-norm posture from given starts (the IK seed of the reference solver).

    Parameters
    ----------
    task : task object
    x : ndarray, shape (dim,)
    q_starts : ndarray, shape (S, n_links)
    solver_options : dict, optional
        Extra SNOPT options.

    Returns
    -------
    q_v : ndarray, shape (n_links,)
        The lowest-norm posture whose residual is below 1e-8, or, when none is feasible, the start
        result with the smallest residual.
    feasible : bool
    """
    from pydrake.solvers import MathematicalProgram

    n = task.arm.n_links
    prog = MathematicalProgram()
    q = prog.NewContinuousVariables(n, "q")
    prog.AddQuadraticCost(2.0 * np.eye(n), np.zeros(n), q, is_convex=True)
    m = np.asarray(task.residual(np.zeros(n), x)).size
    prog.AddConstraint(_ViaConstraint(task, x, np.ones(1), n), np.zeros(m), np.zeros(m), q)
    limits = _joint_limits(task)
    if limits is not None:
        prog.AddBoundingBoxConstraint(limits[0], limits[1], q)
    best, best_key = None, None
    for q0 in q_starts:
        result, _ = _solve(prog, "snopt", q0, solver_options)
        q_v = result.GetSolution(q)
        res = float(np.max(np.abs(task.residual(q_v, x))))
        key = (res >= _FEASIBLE, float(q_v @ q_v) if res < _FEASIBLE else res)
        if best_key is None or key < best_key:
            best, best_key = q_v, key
    return best, not best_key[0]


def _joint_limits(task):
    """The task's joint limits (lower, upper) when it has finite ones (the spatial arm), else None.

    On the spline they bound every control point: a clamped B-spline lies in the convex hull of
    its control points, so the whole trajectory is then within the limits (conservative: the
    control polygon may overshoot the curve where a limit is active).
    """
    limits = getattr(task, "joint_limits", None)
    if limits is None:
        return None
    lower, upper = (np.asarray(a, dtype=float) for a in limits)
    return (lower, upper) if np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) else None


def _ik_starts(n, n_starts):
    rng = np.random.RandomState(0)
    fixed = [np.full(n, 0.2), np.full(n, -0.2)]
    extra = [rng.normal(0.0, 0.5, n) for _ in range(max(0, n_starts - 2))]
    return np.array((fixed + extra)[:n_starts])


def solve_full_trajectory(
    task_or_arm,
    x,
    q_seed=None,
    n_control_points=21,
    solver="snopt",
    *,
    via_time=None,
    knot_at_via=True,
    times=None,
    n_ik_starts=4,
    random_state=None,
    random_scale=1.0,
    fallback=True,
    solver_options=None,
    formulation="whitened",
    via_variable=False,
):
    """Solve the rest-to-rest via-point trajectory optimisation (min integral |q''|^2) for one task.

    Parameters
    ----------
    task_or_arm : task object or PlanarArm
        A task (attributes ``arm``, ``via_time``, ``residual(q_v, X)`` (..., m) and
        ``residual_jacobian(q_v, X)`` (..., m, n_links)), or a ``PlanarArm``, in which case the via
        constraint is the end-effector pose (x, y, phi) at ``via_time`` (default 0.5).
    x : array_like, shape (dim,)
        The task variable.
    q_seed : None, "ik", "random", or ndarray of shape (n_links,) or (K, n_links)
        Initial guess; see the module docstring. None means "ik".
    n_control_points : int
        K >= 5 control points of the cubic B-spline (K - 4 free per joint).
    solver : {"snopt", "ipopt"}
    via_time : float, optional
        Only with an arm.
    knot_at_via : bool
        Put a knot at t_v (see :func:`make_knots` and the module docstring).
    times : array_like, shape (T,), optional
        Output times in [0, 1]; default 101 uniform times.
    n_ik_starts : int
        Starts of the IK seed's posture program.
    random_state : int, RandomState or None
        For ``q_seed="random"``.
    random_scale : float
        Standard deviation of random control points (rad).
    fallback : bool
        Run IPOPT from SNOPT's last point when SNOPT does not succeed.
    solver_options : dict, optional
        Options that override :data:`SNOPT_OPTIONS` / :data:`IPOPT_OPTIONS` for the main solver.
    formulation : {"whitened", "plain", "kto"}
        ``"whitened"``: whitened interior control points (module docstring); ``"plain"``: the
        interior control points themselves (same program and minima, 10-20x slower with SNOPT);
        ``"kto"``: Drake's ``KinematicTrajectoryOptimization`` (all K control points plus its
        duration variable, fixed to 1; rest-to-rest as path position/velocity constraints at
        s = 0, 1; its own uniform knots, so ``knot_at_via`` is ignored and t_v is a knot only
        when t_v (K - 3) is an integer, e.g. K = 21 at t_v = 0.5), with the same exact cost and
        via constraint added to its program.
    via_variable : bool
        Add q_v as n extra variables tied to the spline by a linear equality and put the task
        constraint on them, instead of the chain rule through the basis inside the callback
        (not with ``"kto"``).

    Returns
    -------
    result : TrajectoryResult
    """
    t_start = time.perf_counter()
    task = _as_task(task_or_arm, via_time)
    t_v = float(task.via_time)
    n = task.arm.n_links
    x, K, solver, n_ik_starts, times = _checked_inputs(task, x, n_control_points, solver,
                                                       n_ik_starts, times, formulation,
                                                       via_variable)
    knots = make_knots(K, t_v, knot_at_via and formulation != "kto")
    G = acceleration_gram(knots)  # (K, K)
    b_v = basis_matrix(knots, np.array([t_v]))[0]  # (K,)
    P0, seed_kind, ik_feasible = _seed(task, x, q_seed, knots, K, n_ik_starts, random_state,
                                       random_scale)
    m = np.asarray(task.residual(np.zeros(n), x)).reshape(-1).size
    if formulation == "kto":
        res = _solve_kto(task, x, K, knots, G, b_v, P0, m, solver, solver_options, fallback,
                         times, t_start, seed_kind)
        res.info["ik_feasible"] = ik_feasible
        return res
    prog, Y, to_P = _spline_program(task, x, formulation, via_variable, G, b_v, P0, m)
    result, solve_time, used = _solve_with_fallback(prog, solver, solver_options, formulation,
                                                    fallback)
    P = np.zeros((K, n))
    P[_interior(K)] = to_P @ result.GetSolution(Y)
    info = {
        "n_free_variables": int(prog.num_vars()),
        "n_control_points": K,
        "formulation": formulation,
        "via_variable": via_variable,
        "knot_at_via": bool(np.min(np.abs(knots - t_v)) < KNOT_TOL),
        "ik_feasible": ik_feasible,
    }
    return _make_result(task, x, P, knots, G, times, result, used, solve_time, t_start, seed_kind,
                        info)


def _checked_inputs(task, x, n_control_points, solver, n_ik_starts, times, formulation,
                    via_variable):
    """The arguments of :func:`solve_full_trajectory`, checked: ``(x, K, solver, n_ik_starts,
    times)`` (``solver`` falls back to IPOPT where SNOPT is not available)."""
    from pydrake.solvers import SnoptSolver

    dim = getattr(task, "dim", None)
    x = as_float_array("x", x, ndim=1, shape=None if dim is None else (dim,))
    K = check_int("n_control_points", n_control_points, minimum=5)
    if solver not in ("snopt", "ipopt"):
        raise ValueError(f"solver must be 'snopt' or 'ipopt', got {solver!r}")
    if solver == "snopt" and not SnoptSolver().available():
        solver = "ipopt"
    n_ik_starts = check_int("n_ik_starts", n_ik_starts, minimum=1)
    times = np.linspace(0.0, 1.0, 101) if times is None else as_float_array("times", times, ndim=1)
    if times.size and (times.min() < 0.0 or times.max() > 1.0):
        raise ValueError("times must lie in [0, 1]")
    if formulation not in ("whitened", "plain", "kto"):
        raise ValueError(
            f"formulation must be 'whitened', 'plain' or 'kto', got {formulation!r}"
        )
    if formulation == "kto" and via_variable:
        raise ValueError("via_variable=True is not available with formulation='kto'")
    return x, K, solver, n_ik_starts, times


def _interior(K):
    """Indices of the free (interior) control points: rest at both ends fixes two at each end."""
    return np.arange(2, K - 2)


def _seed(task, x, q_seed, knots, K, n_ik_starts, random_state, random_scale):
    """The initial control points ``P0`` (K, n) of ``q_seed``, its kind, and (IK seed only)
    whether the IK posture met the via constraint (None otherwise)."""
    n, t_v = task.arm.n_links, float(task.via_time)
    free = _interior(K)
    ik_feasible = None  # only the IK seed knows whether its posture met the via constraint
    if q_seed is None or (isinstance(q_seed, str) and q_seed == "ik"):
        q_post, ik_feasible = solve_posture(task, x, _ik_starts(n, n_ik_starts))
        seed_kind, P0 = "ik", None
    elif isinstance(q_seed, str) and q_seed == "random":
        rng = check_random_state(random_state)
        scale = check_positive("random_scale", random_scale)
        P0 = np.zeros((K, n))
        P0[free] = rng.normal(0.0, scale, (free.size, n))
        seed_kind, q_post = "random", None
    elif isinstance(q_seed, str):
        raise ValueError(f"q_seed must be None, 'ik', 'random' or an array, got {q_seed!r}")
    else:
        arr = as_float_array("q_seed", q_seed, ndim=(1, 2))
        if arr.shape == (n,):
            seed_kind, q_post, P0 = "posture", arr, None
        elif arr.shape == (K, n):
            seed_kind, q_post, P0 = "control_points", None, arr
        else:
            raise ValueError(
                f"q_seed array must have shape ({n},) (a posture) or ({K}, {n}) (control points), "
                f"got {arr.shape}"
            )
    if P0 is None:
        t_fit = np.linspace(0.0, 1.0, 4 * K + 1)
        B_fit = basis_matrix(knots, t_fit)[:, free]  # (T_fit, F)
        c = np.linalg.lstsq(B_fit, bump_profile(t_fit, t_v), rcond=None)[0]  # (F,)
        P0 = np.zeros((K, n))
        P0[free] = c[:, None] * q_post[None, :]
    return P0, seed_kind, ik_feasible


def _spline_program(task, x, formulation, via_variable, G, b_v, P0, m):
    """The ``MathematicalProgram`` over the interior control points (whitened or plain), with
    the exact cost, the joint limits and the via constraint; ``(prog, Y, to_P)`` with the
    decision variables Y (F, n) and the map ``P[free] = to_P @ Y``."""
    from pydrake.solvers import MathematicalProgram

    K, n = len(b_v), task.arm.n_links
    free = _interior(K)
    G_ff = G[np.ix_(free, free)]  # (F, F)
    support = free[np.abs(b_v[free]) > SUPPORT_TOL]  # control points that move q(t_v)
    prog = MathematicalProgram()
    if formulation == "whitened":
        # Whitened control points: P[free] = L^{-T} Y with G_ff = L L^T, so the cost is |Y|^2 and
        # q(t_v) = w^T Y with w = L^{-1} b_v[free] (dense: every row of Y moves q(t_v)).
        L = np.linalg.cholesky(G_ff)  # (F, F) lower
        to_P = solve_triangular(L.T, np.eye(free.size), lower=False)  # L^{-T}  (F, F)
        Y = prog.NewContinuousVariables(free.size, n, "Y")
        weights, Y_via = solve_triangular(L, b_v[free], lower=True), Y  # (F,), (F, n)
        cost_matrix = np.eye(free.size)
        guess_Y = L.T @ P0[free]
    else:
        # Plain interior control points Y = P[free] (F, n); only P[support] moves q(t_v).
        to_P = np.eye(free.size)
        Y = prog.NewContinuousVariables(free.size, n, "P")
        weights, Y_via = b_v[support], Y[support - 2]
        cost_matrix = G_ff
        guess_Y = P0[free]
    # cost = sum_j Y[:, j]^T cost_matrix Y[:, j]: one C++ QuadraticCost per joint (Drake's form is
    # 0.5 y^T Q y), so no Python runs for the cost and its AutoDiff work is O(F^3) per joint.
    for j in range(n):
        prog.AddQuadraticCost(2.0 * cost_matrix, np.zeros(free.size), Y[:, j], is_convex=True)
    limits = _joint_limits(task)
    if limits is not None:  # P[free, j] = to_P @ Y[:, j] within [lower_j, upper_j]
        for j in range(n):
            prog.AddLinearConstraint(to_P, np.full(free.size, limits[0][j]),
                                     np.full(free.size, limits[1][j]), Y[:, j])
    _add_via_constraint(prog, task, x, via_variable, weights, Y_via, b_v, P0, m)
    prog.SetInitialGuess(Y, guess_Y)
    return prog, Y, to_P


def _add_via_constraint(prog, task, x, via_variable, weights, Y_via, b_v, P0, m):
    """The task's via constraint on ``q(t_v) = sum_s weights[s] Y_via[s]``: through extra
    variables q_v tied to the spline (``via_variable``) or by the chain rule in the callback."""
    n = task.arm.n_links
    if via_variable:
        # q_v as n extra variables tied to the spline by a linear equality, and the nonlinear task
        # constraint on q_v alone (the Python callback then sees n AutoDiff inputs, not S*n).
        q_v_var = prog.NewContinuousVariables(n, "q_v")
        # q_v - sum_s weights[s] Y_via[s, :] = 0:  A = [I_n, -weights^T kron I_n]   (n, n + S*n)
        A = np.hstack([np.eye(n), -np.kron(weights[None, :], np.eye(n))])
        prog.AddLinearEqualityConstraint(
            A, np.zeros(n), np.concatenate([q_v_var, Y_via.reshape(-1)])
        )
        prog.AddConstraint(
            _ViaConstraint(task, x, np.ones(1), n), np.zeros(m), np.zeros(m), q_v_var,
            description="via",
        )
        prog.SetInitialGuess(q_v_var, b_v @ P0)
    else:
        # chain rule inside the callback: d r / d Y_via[s, j] = J[:, j] * weights[s]
        prog.AddConstraint(
            _ViaConstraint(task, x, weights, n), np.zeros(m), np.zeros(m), Y_via.reshape(-1),
            description="via",
        )


def _solve_with_fallback(prog, solver, solver_options, formulation, fallback):
    """``(result, solve_time, used)``: ``solver`` on ``prog``, then IPOPT from SNOPT's last point
    when SNOPT did not succeed and ``fallback`` (``used`` is then ``"snopt+ipopt"``)."""
    result, solve_time = _solve(prog, solver, None, solver_options, formulation)
    used = solver
    if fallback and solver == "snopt" and not result.is_success():
        result, extra = _solve(prog, "ipopt", result.get_x_val(), None)
        solve_time += extra
        used = "snopt+ipopt"
    return result, solve_time, used


def _make_result(task, x, P, knots, G, times, result, used, solve_time, t_start, seed_kind, info):
    b_v = basis_matrix(knots, np.array([task.via_time]))[0]  # (K,)
    q_via = b_v @ P
    residual = np.asarray(task.residual(q_via, x), dtype=float).reshape(-1)
    # cost = sum_j P[:, j]^T G P[:, j]   scalar
    cost = float(np.einsum("kj,kl,lj->", P, G, P))
    return TrajectoryResult(
        times=times,
        q=basis_matrix(knots, times) @ P,
        control_points=P,
        knots=knots,
        cost=cost,
        q_via=q_via,
        residual=residual,
        residual_norm=float(np.max(np.abs(residual))),
        success=bool(result.is_success()),
        solver=used,
        status=result.get_solution_result().name,
        solve_time=solve_time,
        total_time=time.perf_counter() - t_start,
        seed_kind=seed_kind,
        via_time=float(task.via_time),
        info=info,
    )


def _solve_kto(task, x, K, knots, G, b_v, P0, m, solver, solver_options, fallback, times,
               t_start, seed_kind):
    """The same problem stated with ``pydrake.planning.KinematicTrajectoryOptimization``."""
    from pydrake.planning import KinematicTrajectoryOptimization

    n = task.arm.n_links
    kto = KinematicTrajectoryOptimization(n, K, ORDER, 1.0)
    if not np.allclose(np.asarray(kto.basis().knots()), knots, atol=KNOTS_MATCH_TOL):
        raise RuntimeError("KinematicTrajectoryOptimization's knots differ from make_knots")
    prog = kto.get_mutable_prog()
    zero = np.zeros(n)
    kto.AddDurationConstraint(1.0, 1.0)
    for s in (0.0, 1.0):
        kto.AddPathPositionConstraint(zero, zero, s)
        kto.AddPathVelocityConstraint(zero, zero, s)
    limits = _joint_limits(task)
    if limits is not None:
        kto.AddPositionBounds(limits[0], limits[1])
    CP = kto.control_points()  # (n, K) decision variables
    # cost = sum_j CP[j]^T G CP[j], one QuadraticCost per joint (Drake: 0.5 y^T Q y)
    for j in range(n):
        prog.AddQuadraticCost(2.0 * G, np.zeros(K), CP[j], is_convex=True)
    support = np.flatnonzero(np.abs(b_v) > SUPPORT_TOL)
    prog.AddConstraint(
        _ViaConstraint(task, x, b_v[support], n), np.zeros(m), np.zeros(m),
        CP[:, support].T.reshape(-1), description="via",
    )
    prog.SetInitialGuess(CP, P0.T)
    prog.SetInitialGuess(kto.duration(), 1.0)
    result, solve_time, used = _solve_with_fallback(prog, solver, solver_options, "kto", fallback)
    P = result.GetSolution(CP).T  # (K, n)
    info = {"n_free_variables": int(prog.num_vars()), "n_control_points": K,
            "formulation": "kto", "via_variable": False,
            "knot_at_via": bool(np.min(np.abs(knots - task.via_time)) < KNOT_TOL)}
    return _make_result(task, x, P, knots, G, times, result, used, solve_time, t_start, seed_kind,
                        info)


def solve_full_trajectories(task, X, **kwargs):
    """:func:`solve_full_trajectory` for every row of X (a plain loop; the reference is slow).

    Parameters
    ----------
    task : task object or PlanarArm
    X : array_like, shape (N, dim)
    **kwargs
        Passed on.

    Returns
    -------
    results : list of TrajectoryResult, length N
    """
    X = as_float_array("X", X, ndim=2)
    if X.shape[0] == 0:
        raise ValueError("X must have at least one row")
    return [solve_full_trajectory(task, x, **kwargs) for x in X]
