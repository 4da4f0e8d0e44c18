"""Task-space conditioning of a predicted Gaussian over ProMP weights, and plain local IK.

The modulation operator p(w | x) ∝ p(x | w) p(w) with the nonlinear task map: a model predicts
N(mu, Sigma) over the weights w for a task x (an expert, a pair, a composed tuple); the via
posture is ``q_v = Psi_v w`` and the task residual ``r(q_v, x)`` (``task.residual``) is zero when
the task is met. Conditioning on ``r = 0`` by iterated linearisation (an iterated Kalman /
Gauss-Newton step in the metric of Sigma): at the current w_k, ``A = J_r(q_v(w_k)) Psi_v`` and

    w_{k+1} = mu + Sigma A^T (A Sigma A^T + R)^+ (A (w_k - mu) - r_k),

the point nearest to mu in the metric Sigma^-1 on the constraint linearised at w_k (R -> 0 for a
hard constraint). Everything happens in joint space: with ``S = Psi_v Sigma Psi_v^T``
(n_links x n_links) and ``C = Sigma Psi_v^T`` the iterate's posture is
``q_{k+1} = q_mu + S J^T (J S J^T + R)^+ (J (q_k - q_mu) - r_k)`` and the weights are
``mu + C J^T (...)`` of the last step, so a step costs one FK + Jacobian evaluation and an m x m
solve per query, batched over queries.

* Rank-deficient Sigma (a product's weights often span fewer than n_links directions of q): the
  update lies in the span of Sigma by construction; ``(J S J^T + R)^+`` is the pseudo-inverse by
  a batched eigendecomposition (eigenvalues below ``rcond`` times the largest dropped), so a
  constraint that cannot be met within the span is met in least squares there.
* Joint limits (``lo <= q_v <= hi``, e.g. :func:`taskmp_drake.demos.via_limits`): a joint that
  a step would take out of them joins that step's constraint as the extra row
  ``q_j - bound = 0`` (weighted :data:`HOLD_WEIGHT`; the set is rebuilt at every linearisation),
  so every iterate stays within them when the mean posture does.
* :func:`local_ik` is the same iteration with the identity metric in joint space about a start
  posture (``S = I``, anchor = start): what a user without primitives would run from the rest
  posture, or from a nearest demonstration's posture.

Globalisation: a step is shortened to at most ``max_step`` rad per joint (trust region) and halved
while the l1 merit ``1/2 |q - anchor|^2_{S^-1} + nu |r|_1`` does not drop (up to
``MAX_BACKTRACKS``; nu above the step's multipliers, so the step is a descent direction); a
rejected full step first gets one second-order correction (a restoration step from the trial
point with the same Jacobian; against the Maratos effect near the constraint). The
anchored Gauss-Newton iteration alone cycles from far starts (e.g. the straight rest posture).

Both count FK evaluations per query: one at the start, one per accepted or rejected trial point
(the accepted one is the next linearisation); the last step allowed is taken unevaluated, so
``steps=1`` costs exactly one FK evaluation.
"""

import numpy as np

from taskmp_drake._checks import as_float_array, check_int, check_positive

__all__ = ["condition", "condition_candidates", "ranked_candidates", "local_ik", "gauss_newton",
           "ConditionedPredictor", "via_map"]

#: Default tolerance on the largest absolute residual row (metres / radians).
TOL = 1e-7
#: Anchored solves also need the last step's largest joint change below this (rad) to stop.
STEP_TOL = 1e-9
#: Default most steps of a "converged" solve.
MAX_STEPS = 50
#: Largest joint change (rad) of one step; a longer Gauss-Newton step is shortened to it.
MAX_STEP = 0.5
#: Halvings of a step whose merit does not drop (each costs one FK evaluation).
MAX_BACKTRACKS = 6
#: Weight of a held joint's row against the task rows in the least-squares step.
HOLD_WEIGHT = 1e4
#: Violation of a joint bound (rad) below which a joint is not held (the held rows are met in
#: least squares, to about 1e-8).
LIMIT_SLACK = 1e-7
#: Largest absolute residual row of a conditioned candidate that counts as meeting the task
#: (:func:`condition_candidates`; a task squared error of about 1e-12 per row).
FEASIBLE_TOL = 1e-6


def via_map(task, basis):
    """``Psi_v`` (n_links, n_links * n_basis): the via posture ``q_v = Psi_v w``."""
    return basis.block_features(np.array([task.via_time]), task.n_links)[0]


def _pinv_solve(S, b, rcond):
    """``S^+ b`` for symmetric PSD S (n, m, m), b (n, m), by a batched eigendecomposition."""
    lam, V = np.linalg.eigh(S)
    keep = lam > rcond * np.maximum(lam[:, -1:], np.finfo(float).tiny)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    return np.einsum("nij,nj->ni", V, inv * np.einsum("nji,nj->ni", V, b))


def _step(J, r, S, dq, R, rcond, held=None):
    """``J^T y`` of one full Gauss-Newton step, ``y = (J S J^T + R)^+ (J dq - r)`` (batched); ``held``
    = (mask, q - bound): extra rows ``q_j - bound_j`` for the held joints (zero rows elsewhere)."""
    if held is not None:
        act, off = held
        nl = act.shape[1]
        # held rows weighted HOLD_WEIGHT: when the task and the held joints cannot all be met
        # (more rows than the metric's rank) the least-squares step meets the bounds first
        J = np.concatenate([J, HOLD_WEIGHT * np.where(act[:, :, None], np.eye(nl)[None], 0.0)],
                           axis=1)
        r = np.concatenate([r, HOLD_WEIGHT * np.where(act, off, 0.0)], axis=1)
    M = J @ S @ np.swapaxes(J, 1, 2)  # (t, m', m')
    if R > 0:
        M = M + R * np.eye(M.shape[1])
    b = np.einsum("tij,tj->ti", J, dq) - r
    y = _pinv_solve(M, b, rcond)
    return np.einsum("tji,tj->ti", J, y), y


def _merit(G, S, r, nu, dist=1.0):
    """l1 merit ``dist/2 G^T S G + nu |r|_1`` per query."""
    return dist * 0.5 * np.einsum("ti,tij,tj->t", G, S, G) + nu * np.abs(r).sum(axis=1)


def gauss_newton(task, X, q_anchor, S, steps=MAX_STEPS, tol=TOL, R=0.0,
                 limits=None, rcond=1e-12, max_step=MAX_STEP, anchored=True, step_tol=STEP_TOL):
    """Batched Gauss-Newton in joint space: the point nearest ``q_anchor`` in the metric ``S^-1``
    on the task constraint, by iterated linearisation starting at the anchor.

    Parameters
    ----------
    task : Task
    X : ndarray, shape (n, dim)
    q_anchor : ndarray, shape (n, n_links)
        The metric's centre (the predicted mean posture; the start for local IK).
    S : ndarray, shape (n, n_links, n_links) or (n_links, n_links)
        Metric (the predicted posture covariance ``Psi_v Sigma Psi_v^T``; identity for IK), PSD.
    steps : int
        Most linearisations (>= 1); a query stops earlier once its largest residual row is <= tol
        (anchored: and its last step changed no joint by more than ``step_tol``).
    tol, step_tol : float
    R : float
        Constraint noise (>= 0) added to the diagonal of ``J S J^T`` (0: hard constraint).
    limits : (lo, hi) arrays of shape (n_links,), optional
        Joint bounds kept by an active set (module docstring): every iterate stays within them
        when the anchor does (a shortened step is a convex combination of two such postures).
    rcond : float
        Relative eigenvalue floor of the pseudo-inverse.
    max_step : float
        Largest joint change (rad) of one step; a longer step is shortened (a plain trust
        region: far from the constraint a full Gauss-Newton step overshoots).
    anchored : bool
        True: the nearest point to the anchor (the conditioning update). False: classic
        Gauss-Newton IK, every step the smallest change (metric S^-1) that zeroes the linearised
        residual from the current posture (``q_{k+1} = q_k - S J^T (J S J^T)^+ r_k``); the merit
        is then ``|r|_1`` alone.

    Returns
    -------
    q : ndarray, shape (n, n_links)
        The last iterate, ``q_anchor + S g`` with ``g = info["Jty"]``.
    info : dict
        ``Jty`` (n, n_links): g, the running combination of the steps' ``J^T y``, ``y = (J S J^T
        + R)^+ (J (q_k - q_anchor) - r_k)`` (zero for a query that met the task at its start);
        ``fk_evaluations`` (n,) int: one at the start, one per step except the last allowed
        one, one per halving of a step whose residual norm did not drop (``MAX_BACKTRACKS``);
        ``steps`` (n,) int; ``converged`` (n,) bool: a check found
        the largest residual row <= tol (the iterate after the last allowed step is not
        checked); ``residual`` (n,): that row at the last check; ``active`` (n, n_links) bool:
        joints held at a bound.
    """
    X, q_anchor, S, lim = _checked(task, X, q_anchor, S, steps, tol, R, limits)
    steps = check_int("steps", steps, minimum=1)
    n, nl = q_anchor.shape
    st = {"q": q_anchor.copy(), "active": np.zeros((n, nl), dtype=bool),
          "bound": np.zeros((n, nl)), "fk": np.ones(n, dtype=int),
          "steps": np.zeros(n, dtype=int), "converged": np.zeros(n, dtype=bool),
          "resid": np.full(n, np.inf),
          "G": np.zeros((n, nl)),  # q = q_anchor + S G
          "nu": np.zeros(n),  # penalty of the merit function
          "last_change": np.zeros(n)}  # largest joint change of the last accepted step
    q = st["q"]
    r_all, J_all = task.residual_and_jacobian(q, X)
    st["r"], st["J"] = r_all.copy(), np.array(J_all)
    todo = np.arange(n)
    for it in range(steps):
        todo = _unconverged(st, todo, lim, tol, step_tol, anchored)
        if todo.size == 0:
            break
        St = S[todo]
        g, y, alpha = _held_step(st, todo, q_anchor, St, lim, R, rcond, max_step, anchored)
        st["steps"][todo] += 1
        if it == steps - 1:  # the last step allowed: taken, not evaluated
            G = st["G"]
            G[todo] = (1.0 - alpha[:, None]) * G[todo] + alpha[:, None] * g
            q[todo] = q_anchor[todo] + np.einsum("tij,tj->ti", St, G[todo])
            break
        _backtrack(task, X, st, todo, q_anchor, St, g, y, alpha, lim, rcond, anchored)
    return q, {"Jty": st["G"], "fk_evaluations": st["fk"], "steps": st["steps"],
               "converged": st["converged"], "residual": st["resid"], "active": st["active"]}


def _checked(task, X, q_anchor, S, steps, tol, R, limits):
    """Checked inputs of :func:`gauss_newton`: X, q_anchor, S (n, nl, nl) and the limits."""
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    n, nl = X.shape[0], task.n_links
    q_anchor = as_float_array("q_anchor", q_anchor, shape=(n, nl))
    S = as_float_array("S", S)
    if S.shape == (nl, nl):
        S = np.broadcast_to(S, (n, nl, nl))
    if S.shape != (n, nl, nl):
        raise ValueError(f"S must have shape ({nl}, {nl}) or ({n}, {nl}, {nl}), got {S.shape}")
    check_int("steps", steps, minimum=1)
    check_positive("tol", tol, allow_zero=True)
    check_positive("R", R, allow_zero=True)
    lim = None
    if limits is not None:
        lim = tuple(as_float_array("limits", a, shape=(nl,)) for a in limits)
        if np.any(lim[0] > lim[1]):
            raise ValueError("limits must have lo <= hi")
    return X, q_anchor, S, lim


def _unconverged(st, todo, lim, tol, step_tol, anchored):
    """Check the queries still iterating at their current linearisation; the rest of them."""
    q, active, bound = st["q"], st["active"], st["bound"]
    worst = np.abs(st["r"][todo]).max(axis=1)
    if lim is not None:
        held = np.where(active[todo], q[todo] - bound[todo], 0.0)
        worst = np.maximum(worst, np.abs(held).max(axis=1))
    st["resid"][todo] = worst
    # anchored: feasible and the last step short (the tangential part of the anchored
    # iteration converges linearly, after feasibility)
    done = (worst <= tol) & ((st["last_change"][todo] <= step_tol) if anchored else True)
    st["converged"][todo[done]] = True
    return todo[~done]


def _held_step(st, todo, q_anchor, St, lim, R, rcond, max_step, anchored):
    """One full step of the queries ``todo`` at their linearisation, shortened to ``max_step``,
    with the joints it would take out of their bounds held (re-solved without FK until none
    leaves); returns (g, y, alpha): the step as a new G, its multipliers and its length."""
    q, active, bound, G = st["q"], st["active"], st["bound"], st["G"]
    r, J = st["r"][todo], st["J"][todo]
    nl = q.shape[1]
    if lim is not None:  # the held set is rebuilt at every linearisation
        active[todo] = False
    for _ in range(nl + 1 if lim is not None else 1):
        dq = q[todo] - q_anchor[todo] if anchored else np.zeros((todo.size, nl))
        g, y = _step(J, r, St, dq, R, rcond,
                     None if lim is None else (active[todo], q[todo] - bound[todo]))
        y = y[:, : r.shape[1]]
        if not anchored:  # the step from the current point, as a change of G
            g = G[todo] + g
        q_new = q_anchor[todo] + np.einsum("tij,tj->ti", St, g)
        # trust region: a step longer than max_step (largest joint change) is shortened
        change = np.abs(q_new - q[todo]).max(axis=1)
        alpha = np.minimum(1.0, max_step / np.maximum(change, 1e-300))
        if lim is None:
            break
        # a joint the (shortened) step takes out of its bounds is held at the bound for this
        # step; the step is re-solved at the same linearisation (no FK) until none leaves
        q_try = q[todo] + alpha[:, None] * (q_new - q[todo])
        newly = ((q_try < lim[0] - LIMIT_SLACK) | (q_try > lim[1] + LIMIT_SLACK)) & ~active[todo]
        if not newly.any():
            break
        bound[todo] = np.where(newly, np.clip(q_try, lim[0], lim[1]), bound[todo])
        active[todo] |= newly
    return g, y, alpha


def _backtrack(task, X, st, todo, q_anchor, St, g, y, alpha, lim, rcond, anchored):
    """Backtracking on the l1 merit of the constrained problem, phi = 1/2 G^T S G + nu |r|_1
    (G^T S G is the squared distance to the anchor in the metric S^-1, also for a rank-
    deficient S); nu above the step's multipliers |y| makes the Gauss-Newton (SQP) step a
    descent direction. The accepted point's FK is the next linearisation."""
    q, G, nu, fk = st["q"], st["G"], st["nu"], st["fk"]
    r, J = st["r"][todo], st["J"][todo]
    if anchored:
        nu[todo] = np.maximum(nu[todo], 2.0 * np.abs(y).max(axis=1) + 1e-8)
    else:
        nu[todo] = 1.0
    dist = 1.0 if anchored else 0.0
    phi0 = _merit(G[todo], St, r, nu[todo], dist)
    pending = np.arange(todo.size)
    for bt in range(MAX_BACKTRACKS + 1):
        rows = todo[pending]
        a = alpha[pending, None]
        Gc = (1.0 - a) * G[rows] + a * g[pending]
        qc = q_anchor[rows] + np.einsum("tij,tj->ti", St[pending], Gc)
        rc, Jc = task.residual_and_jacobian(qc, X[rows], check=False)
        rc, Jc = np.array(rc), np.array(Jc)
        fk[rows] += 1
        ok = ((_merit(Gc, St[pending], rc, nu[rows], dist) < phi0[pending])
              | (bt == MAX_BACKTRACKS))
        if bt == 0 and not ok.all():
            _second_order_correction(task, X, st, rows, pending, ok, J, St, q_anchor, Gc, qc,
                                     rc, Jc, phi0, dist, lim, rcond)
        acc = rows[ok]
        st["last_change"][acc] = np.abs(qc[ok] - q[acc]).max(axis=1)
        G[acc], q[acc], st["r"][acc], st["J"][acc] = Gc[ok], qc[ok], rc[ok], Jc[ok]
        pending = pending[~ok]
        alpha[pending] *= 0.5
        if pending.size == 0:
            break


def _second_order_correction(task, X, st, rows, pending, ok, J, St, q_anchor, Gc, qc, rc, Jc,
                             phi0, dist, lim, rcond):
    """Second-order correction of a rejected full step (the Maratos effect near the
    constraint): a restoration step from the trial point with the same Jacobian; an accepted
    correction replaces the trial point in place (``Gc``, ``qc``, ``rc``, ``Jc``, ``ok``)."""
    bad = ~ok
    Jb, Sb = J[pending[bad]], St[pending[bad]]
    Mb = Jb @ Sb @ np.swapaxes(Jb, 1, 2)
    corr = np.einsum("tji,tj->ti", Jb, _pinv_solve(Mb, -rc[bad], rcond))
    Gs = Gc[bad] + corr
    qs = q_anchor[rows[bad]] + np.einsum("tij,tj->ti", Sb, Gs)
    rs, Js = task.residual_and_jacobian(qs, X[rows[bad]], check=False)
    st["fk"][rows[bad]] += 1
    good = _merit(Gs, Sb, rs, st["nu"][rows[bad]], dist) < phi0[pending[bad]]
    if lim is not None:  # a correction may not leave the bounds
        good &= np.all((qs >= lim[0] - LIMIT_SLACK) & (qs <= lim[1] + LIMIT_SLACK), axis=1)
    idx = np.flatnonzero(bad)[good]
    Gc[idx], qc[idx], rc[idx], Jc[idx] = Gs[good], qs[good], rs[good], Js[good]
    ok[idx] = True


def condition(task, basis, mean, cov, X, steps=MAX_STEPS, tol=TOL, R=0.0, limits=None,
              cov_index=None, rcond=1e-12, max_step=MAX_STEP):
    """Condition predicted Gaussians N(mean, cov) over ProMP weights on the task constraint.

    Parameters
    ----------
    task : Task
    basis : promp.Basis
    mean : ndarray, shape (n, dw)
        Predicted means (dw = n_links * n_basis).
    cov : ndarray, shape (dw, dw), (n, dw, dw) or (P, dw, dw) with ``cov_index``
        Predicted covariances (PSD; rank-deficient allowed).
    X : ndarray, shape (n, dim)
    steps, tol, R, limits, rcond, max_step
        As in :func:`gauss_newton` (``steps=1``: one linearisation at the mean).
    cov_index : ndarray of int, shape (n,), optional
        Row of ``cov`` of every query (e.g. the chosen tuple of a product), so the P covariances
        are mapped to joint space once each instead of once per query.

    Returns
    -------
    W : ndarray, shape (n, dw)
        Conditioned weights; ``via_postures(task, basis, W)`` is the last Gauss-Newton iterate.
    info : dict
        As :func:`gauss_newton` (``fk_evaluations``, ``steps``, ``converged``, ``residual``,
        ``active``).
    """
    mean = as_float_array("mean", mean, ndim=2)
    X = as_float_array("X", X, ndim=2, shape=(mean.shape[0], task.dim))
    n, dw = mean.shape
    if dw != task.n_links * basis.n_basis:
        raise ValueError(f"mean must have n_links * n_basis = {task.n_links * basis.n_basis} "
                         f"columns, got {dw}")
    cov = as_float_array("cov", cov, ndim=(2, 3))
    if cov.ndim == 2:
        cov, cov_index = cov[None], np.zeros(n, dtype=int)
    if cov.shape[1:] != (dw, dw):
        raise ValueError(f"cov must be ({dw}, {dw}) per Gaussian, got {cov.shape}")
    if cov_index is None:
        if cov.shape[0] != n:
            raise ValueError(f"cov has {cov.shape[0]} Gaussians for {n} queries; pass cov_index")
        cov_index = np.arange(n)
    cov_index = np.asarray(cov_index)
    if cov_index.shape != (n,) or cov_index.min(initial=0) < 0 or cov_index.max(initial=0) >= len(cov):
        raise ValueError(f"cov_index must be ({n},) ints in [0, {len(cov)})")
    Psi = via_map(task, basis)  # (nl, dw)
    used, inverse = np.unique(cov_index, return_inverse=True)
    C = cov[used] @ Psi.T  # (u, dw, nl)
    S = Psi[None] @ C  # (u, nl, nl)
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    q_mu = mean @ Psi.T
    q, info = gauss_newton(task, X, q_mu, S[inverse], steps=steps, tol=tol, R=R, limits=limits,
                           rcond=rcond, max_step=max_step)
    # the weight step is C J^T y of the last linearisation (q = q_mu + S J^T y, S = Psi C)
    W = mean + np.einsum("ndk,nk->nd", C[inverse], info.pop("Jty"))
    return W, info


def ranked_candidates(gate, X, m):
    """A gate's ``m`` best candidates per query, (n, m) ints, best first (query-time only).

    Gates with test-cycle ``errors(X)`` (the oracle) rank by them; a gate with ``candidates(X)``
    (the verified gate) puts its choice first and then its inner gate's order; every other gate
    ranks by ``log_pair_proba`` (ties: the lower index first).
    """
    X = np.asarray(X, dtype=float)
    if hasattr(gate, "errors"):
        return np.argsort(np.asarray(gate.errors(X)), axis=1, kind="stable")[:, :m]
    if hasattr(gate, "candidates"):
        cand = np.asarray(gate.candidates(X))
        first = np.asarray(gate.choose(X))[:, None]
        rest = np.where(cand == first, np.iinfo(int).max, cand)  # drop the choice from the rest
        order = np.argsort(rest == np.iinfo(int).max, axis=1, kind="stable")
        rest = np.take_along_axis(cand, order, axis=1)[:, : cand.shape[1] - 1]
        return np.concatenate([first, rest], axis=1)[:, :m]
    lp = np.asarray(gate.log_pair_proba(X))
    return np.argsort(-lp, axis=1, kind="stable")[:, :m]


def condition_candidates(task, basis, means, cov, X, cov_index, feasible_tol=FEASIBLE_TOL,
                         **options):
    """Condition m candidate Gaussians per query and keep the cheapest that meets the task.

    Every candidate (e.g. a gate's m most probable tuples, :func:`ranked_candidates`) is
    conditioned by :func:`condition` (one batch of n m queries); a candidate *meets the task*
    when the largest absolute residual row of its conditioned via posture is <= ``feasible_tol``
    (one FK evaluation per candidate, counted). Among those, the one with the lowest trajectory
    cost ``int |q''|^2 dt`` (:func:`taskmp_drake.optimality.trajectory_cost`: the prediction's
    own cost, no reference needed) is kept; a query none of whose candidates meets the task keeps
    the one with the smallest residual. Ties: the earlier candidate.

    Parameters
    ----------
    task, basis
    means : ndarray, shape (n, m, dw)
    cov : ndarray, shape (P, dw, dw)
    X : ndarray, shape (n, dim)
    cov_index : ndarray of int, shape (n, m)
        Row of ``cov`` of every candidate.
    feasible_tol : float
    **options
        Passed to :func:`condition` (``steps``, ``tol``, ``R``, ``limits``, ``rcond``,
        ``max_step``).

    Returns
    -------
    W : ndarray, shape (n, dw)
    info : dict
        ``fk_evaluations`` (n,): the candidates' conditioning plus one check each;
        ``candidate`` (n,): the position of the kept candidate; ``choice`` (n,): its row of
        ``cov``; ``feasible`` (n,) bool: it meets the task; ``cost`` (n, m): every candidate's
        trajectory cost.
    """
    from taskmp_drake.optimality import trajectory_cost

    means = as_float_array("means", means, ndim=3)
    n, m, dw = means.shape
    X = as_float_array("X", X, ndim=2, shape=(n, task.dim))
    cov_index = np.asarray(cov_index)
    if cov_index.shape != (n, m):
        raise ValueError(f"cov_index must have shape ({n}, {m}), got {cov_index.shape}")
    feasible_tol = check_positive("feasible_tol", feasible_tol)
    Xr = np.repeat(X, m, axis=0)
    W, info = condition(task, basis, means.reshape(n * m, dw), cov, Xr,
                        cov_index=cov_index.reshape(-1), **options)
    q = W @ via_map(task, basis).T
    resid = np.abs(task.residual(q, Xr)).max(axis=1).reshape(n, m)
    cost = trajectory_cost(basis, W, task.n_links).reshape(n, m)
    ok = resid <= feasible_tol
    key = np.where(ok, cost, np.inf)
    pick = np.where(ok.any(axis=1), np.argmin(key, axis=1), np.argmin(resid, axis=1))
    rows = np.arange(n)
    fk = info["fk_evaluations"].reshape(n, m).sum(axis=1) + m
    return W.reshape(n, m, dw)[rows, pick], {
        "fk_evaluations": fk, "candidate": pick, "choice": cov_index[rows, pick],
        "feasible": ok[rows, pick], "cost": cost}


def local_ik(task, X, q_start, steps=MAX_STEPS, tol=TOL, limits=None, rcond=1e-12,
             max_step=MAX_STEP, anchored=False, globalised=True):
    """Local IK: Gauss-Newton from ``q_start`` to the task in the identity metric, batched.

    ``anchored=False`` (default): classic IK, each step the smallest joint change zeroing the
    linearised residual (``q <- q - J^+ r``, trust region and backtracking on ``|r|_1``) -- what a
    user without primitives runs from the rest posture. ``anchored=True``: the posture nearest
    the start on the constraint (the conditioning update with ``Sigma = I`` in joint space; e.g.
    a nearest demonstration's posture as the start). Returns ``(q_v, info)`` as
    :func:`gauss_newton`.

    ``globalised=False``: exactly ``steps`` (>= 0) plain minimum-norm steps
    ``q <- q - J(q)^+ r(q)`` (SVD pseudo-inverse, so a rank-deficient Jacobian gives the
    minimum-norm step), each clipped to ``limits`` (default: the task's ``joint_limits`` if it
    has them), no trust region, no backtracking, no stopping test: one FK + Jacobian evaluation
    per step (the ``nearest+ik`` baselines' k steps; ``tol``, ``rcond``, ``max_step`` and
    ``anchored`` unused). ``info`` then holds ``fk_evaluations`` and ``steps``.
    """
    q_start = as_float_array("q_start", q_start, ndim=2)
    if not globalised:
        return _plain_steps(task, q_start, X, steps, limits)
    q, info = gauss_newton(task, X, q_start, np.eye(task.n_links), steps=steps, tol=tol,
                           limits=limits, rcond=rcond, max_step=max_step, anchored=anchored)
    info.pop("Jty")
    return q, info


def _plain_steps(task, q, X, n_steps, limits):
    """``n_steps`` minimum-norm Gauss-Newton steps (:func:`local_ik` with ``globalised=False``)."""
    q = np.array(q, dtype=float, copy=True)
    X = np.asarray(X, dtype=float)
    if q.ndim != 2 or X.ndim != 2 or q.shape[0] != X.shape[0]:
        raise ValueError(f"q (N, n_links) and X (N, dim) must have the same N, got {q.shape} "
                         f"and {X.shape}")
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if limits is None:
        limits = getattr(task, "joint_limits", None)
    for _ in range(int(n_steps)):
        r, J = task.residual_and_jacobian(q, X)
        J = np.broadcast_to(J, r.shape + (q.shape[1],))
        step = np.einsum("nij,nj->ni", np.linalg.pinv(J), r)
        q = q - step
        if limits is not None:
            q = np.clip(q, limits[0], limits[1])
    n = q.shape[0]
    return q, {"fk_evaluations": np.full(n, int(n_steps)), "steps": np.full(n, int(n_steps))}


class ConditionedPredictor:
    """Any model + gate as a conditioned predictor: the gate's chosen Gaussian, conditioned.

    Parameters
    ----------
    source : expert source (``ProductTaskMP``, or a ``TaskMP`` through ``gates.as_expert_source``)
        With ``pair_means(X, choice)`` and ``covariances_`` (P, dw, dw).
    gate : fitted gate with ``choose(X)`` -> (n,) indices
    task, basis
    steps, tol, R, limits
        As in :func:`condition`.
    n_candidates : int, default 1
        1: condition the gate's choice. m > 1: condition the gate's m best candidates
        (:func:`ranked_candidates`) and keep the cheapest that meets the task
        (:func:`condition_candidates`).
    """

    def __init__(self, source, gate, task, basis, steps=MAX_STEPS, tol=TOL, R=0.0, limits=None,
                 max_step=MAX_STEP, n_candidates=1):
        self.source, self.gate, self.task, self.basis = source, gate, task, basis
        self.steps, self.tol, self.R, self.limits, self.max_step = steps, tol, R, limits, max_step
        self.n_candidates = check_int("n_candidates", n_candidates, minimum=1)

    def predict(self, X, return_info=False):
        opts = dict(steps=self.steps, tol=self.tol, R=self.R, limits=self.limits,
                    max_step=self.max_step)
        if self.n_candidates == 1:
            choice = np.asarray(self.gate.choose(X))
            W, info = condition(self.task, self.basis, self.source.pair_means(X, choice),
                                self.source.covariances_, X, cov_index=choice, **opts)
        else:
            cand = ranked_candidates(self.gate, X, self.n_candidates)
            W, info = condition_candidates(self.task, self.basis, self.source.pair_means(X, cand),
                                           self.source.covariances_, X, cand, **opts)
        return (W, info) if return_info else W
