"""The reachable workspace of a spatial arm, sampled: task ranges and reach bounds for any arm.

A spatial task on an arm read from a file (:meth:`taskmp_drake.arms.Arm.from_file`) has no
hand-written target box. It gets one here, from forward kinematics sampled within the joint
limits, so no model-specific constant enters the task code:

1. :func:`sample_postures`: postures drawn uniformly within the limits shrunk by a margin
   (:data:`LIMIT_MARGIN` of each joint's range on both sides), seeded.
2. :func:`central_posture`: the box's centre is the end-effector pose of a well-conditioned
   sampled posture: among the :data:`TOP_FRACTION` of samples with the largest smallest singular
   value of the task Jacobian (position rows divided by the arm's reach, so metres and radians
   weigh alike), the one nearest to the rest posture. Its orientation is the nominal orientation
   of the rotation-vector task variables, so the orientation box is centred on r = 0.
3. :func:`verified_box`: a box of half-widths :data:`POSITION_HALF_WIDTH` x reach (position) and
   :data:`ORIENTATION_HALF_WIDTH` rad (orientation) about the centre; every corner and
   :data:`CHECK_POINTS` seeded random points of it must be met by a posture within the shrunk
   limits, found by damped Gauss-Newton from the central posture (:func:`solve_from`). If one is
   not, the box is shrunk by :data:`SHRINK` and checked again.
4. :func:`reach_bounds`: the distances the end-effector can have from the arm's base point (the
   point of the first joint's axis nearest to the second joint), for the ranges check of every
   spatial task: the upper bound is exact (the sum of the fixed distances between consecutive
   joint origins, the triangle inequality), the lower bound the sampled minimum less a tolerance
   of :data:`REACH_TOL` x reach (a necessary condition, not a sufficient one).

Everything is deterministic: the samples come from a fixed seed.
"""

import numpy as np

#: fraction of each joint's range kept free at both limits when sampling
LIMIT_MARGIN = 0.1
#: postures sampled for the workspace
N_SAMPLES = 4000
#: best-conditioned fraction of the samples among which the centre nearest the rest is chosen
TOP_FRACTION = 0.1
#: half-width of the position box as a fraction of the arm's reach
POSITION_HALF_WIDTH = 0.08
#: half-width of the orientation box (rad), as the iiwa14's default box
ORIENTATION_HALF_WIDTH = 0.4
#: random points of the box checked besides its corners
CHECK_POINTS = 200
#: factor by which a box with an unmet point is shrunk, and how often at most
SHRINK, MAX_SHRINKS = 0.7, 8
#: tolerance of the sampled lower reach bound, as a fraction of the reach
REACH_TOL = 0.05
SEED = 20231
#: a joint limit beyond this magnitude (rad) counts as no limit (SDFormat's "unlimited" +-1e16)
UNLIMITED = 1e15
#: floor of the reach when position rows are scaled by it (m), for a degenerate arm
MIN_REACH = 1e-12
#: residual tolerance of the check solves, and the damping of their Gauss-Newton steps
SOLVE_TOL, SOLVE_DAMPING = 1e-10, 1e-10
#: floor of the largest step component when capping a step (keeps a zero step finite)
TINY_STEP = 1e-300


def finite_limits(arm):
    """Joint limits with infinite ones replaced by +-pi about 0 (lower (n,), upper (n,))."""
    lower = np.where(np.isfinite(arm.lower) & (arm.lower > -UNLIMITED), arm.lower, -np.pi)
    upper = np.where(np.isfinite(arm.upper) & (arm.upper < UNLIMITED), arm.upper, np.pi)
    return lower, upper


def shrunk_limits(arm, margin=LIMIT_MARGIN):
    """The limits with ``margin`` of each range removed at both ends."""
    lower, upper = finite_limits(arm)
    w = upper - lower
    return lower + margin * w, upper - margin * w


def sample_postures(arm, n=N_SAMPLES, seed=SEED, margin=LIMIT_MARGIN):
    """``n`` postures uniform within the shrunk limits, shape (n, n_joints)."""
    lo, hi = shrunk_limits(arm, margin)
    rng = np.random.default_rng(seed)
    return lo + (hi - lo) * rng.uniform(size=(n, arm.n_joints))


def reach_bounds(arm, Q=None):
    """Base point and the end-effector's distance bounds from it: ``(base (3,), d_min, d_max)``.

    ``d_max`` is exact for every posture (triangle inequality over the joint origins, whose
    consecutive distances no joint changes); ``d_min`` is the smallest distance over the sampled
    postures ``Q`` (default :func:`sample_postures` within the full limits) less ``REACH_TOL * d_max``, at least 0.
    """
    chain = arm.chain
    origins, axes, _ = chain.frames(np.zeros((1, arm.n_joints)))
    origins, axes = origins[0], axes[0]
    if arm.n_joints >= 2:
        a = axes[0] / np.linalg.norm(axes[0])
        base = origins[0] + a * np.dot(origins[1] - origins[0], a)
    else:
        base = origins[0]
    d_max = float(np.linalg.norm(origins[1] - base)
                  + np.linalg.norm(np.diff(origins[1:], axis=0), axis=1).sum())
    if Q is None:
        Q = sample_postures(arm, margin=0.0)
    p = chain.frames(Q)[0][:, -1]
    d_min = max(0.0, float(np.linalg.norm(p - base, axis=1).min()) - REACH_TOL * d_max)
    return base, d_min, d_max


def central_posture(arm, q_rest, position=True, orientation=True, Q=None):
    """A well-conditioned sampled posture near the rest posture (the box's centre), (n,)."""
    if Q is None:
        Q = sample_postures(arm)
    _, _, reach = reach_bounds(arm, Q)
    _, _, Jv, Jw = arm.chain.pose_and_jacobian(Q, True)
    rows = ([Jv / max(reach, MIN_REACH)] if position else []) + ([Jw] if orientation else [])
    J = np.concatenate(rows, axis=-2)
    sigma = np.linalg.svd(J, compute_uv=False)[:, -1]
    k = max(1, int(np.ceil(TOP_FRACTION * len(Q))))
    top = np.argsort(-sigma, kind="stable")[:k]
    near = np.argmin(np.linalg.norm(Q[top] - q_rest, axis=1))
    return Q[top[near]].copy()


def solve_from(task, X, q0, lo, hi, max_iter=200, max_step=0.3, tol=SOLVE_TOL):
    """Damped Gauss-Newton from ``q0`` towards ``task.residual(q, x) = 0`` for every row of X.

    Returns
    -------
    Q : ndarray, shape (N, n)
    ok : ndarray, shape (N,) bool
        The residual is below ``tol`` and the posture within ``[lo, hi]``.
    """
    N, n = len(X), task.n_links
    Q = np.tile(q0, (N, 1))
    m = task.n_constraints
    for _ in range(max_iter):
        r, J = task.residual_and_jacobian(Q, X, check=False)
        if np.abs(r).max() < tol:
            break
        A = J @ np.swapaxes(J, 1, 2) + SOLVE_DAMPING * np.eye(m)
        d = -np.einsum("kmn,km->kn", J, np.linalg.solve(A, r[..., None])[..., 0])
        d *= np.minimum(1.0, max_step / np.maximum(np.abs(d).max(-1), TINY_STEP))[:, None]
        Q = Q + d
    r = task.residual(Q, X, check=False)
    ok = (np.abs(r).max(-1) < tol) & np.all((Q >= lo) & (Q <= hi), axis=1)
    return Q, ok


def box_points(lo, hi, n_random, seed=SEED):
    """Every corner of the box [lo, hi] and ``n_random`` seeded uniform points of it."""
    grids = np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")
    corners = np.stack([g.ravel() for g in grids], axis=-1)
    rng = np.random.default_rng(seed + 1)
    return np.concatenate([corners, lo + (hi - lo) * rng.uniform(size=(n_random, len(lo)))])


def verified_box(task, q_c, centre, half):
    """Ranges ``{name: (lo, hi)}`` of a box about ``centre`` whose checked points are all met.

    Parameters
    ----------
    task : a spatial task (its residual and variable names are used; its ranges are not)
    q_c : ndarray, shape (n,)
        The central posture (start of every check solve).
    centre, half : ndarray, shape (dim,)
        Centre and initial half-widths.

    Raises
    ------
    ValueError
        No box down to ``SHRINK ** MAX_SHRINKS`` of the initial size passes.
    """
    lo_q, hi_q = shrunk_limits(task.arm, LIMIT_MARGIN / 2)
    for _ in range(MAX_SHRINKS + 1):
        lo, hi = centre - half, centre + half
        X = box_points(lo, hi, CHECK_POINTS)
        _, ok = solve_from(task, X, q_c, lo_q, hi_q)
        if ok.all():
            return {k: (float(a), float(b)) for k, a, b in zip(task.variable_names, lo, hi)}
        half = half * SHRINK
    raise ValueError(f"{task.name}: no target box about the sampled central posture "
                     f"{np.round(q_c, 3).tolist()} is reachable within the joint limits; "
                     "pass ranges= explicitly")
