"""The convex M-step's default solver: a structured primal log-barrier Newton method in numpy.

See :func:`_solve_convex_newton`; the pair structure of the Hessian is exploited by
:func:`_pair_curvature` (Gram-form curvature blocks) and :func:`_block_psd_solve` (block
elimination and a sparse Schur complement).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse.csgraph

from .problem import ExpertStats, _active_mask, natural_objective_and_grad

#: duality-gap target of the Newton solver per unit of total weight (nats per data point): far below
#: anything EM resolves, and above the round-off of l2 on near-deterministic data (1e-10 stalled)
NEWTON_TOL = 1e-8
#: duality-gap bound of the first centring of a cold Newton solve, nats per unit of total weight:
#: the first barrier weight is mu0 = NEWTON_GAP0 * total weight / (number of barrier terms)
NEWTON_GAP0 = 0.1
_MAX_EXPAND = 10  # a full Newton step may be stretched up to 2**_MAX_EXPAND times (forward tracking)
_TINY = 1e-300
_RIDGES = (1e-14, 1e-12, 1e-10, 1e-8)  # ridges tried in turn when round-off breaks a pivot
_ARMIJO = 0.25  # a step must gain this fraction of the decrement the Newton model predicts
_MIN_STEP = 1e-10  # backtracking gives up below this step length (round-off)
_FINAL_DECREMENT = 2e-3  # the last centring ends at a decrement of this fraction of the gap target
_F_RESOLUTION = 1e-14  # relative resolution of F_mu in round-off (a smaller decrement is noise)
_GAP_RESOLUTION = 1e-10  # relative resolution of l2 a stalled last centring is allowed


class _NewtonLayout:
    """Flat vector of the Newton solver: per factor [upper triangle of P (p(p+1)/2), H (p*d)].

    Factors k = 0..I-1 are set 1, I..I+J-1 set 2. Only ``free`` factors (those with at least one
    active pair) are optimised, the others keep their start. The information matrix of the last
    free factor is held at its start value: that removes the gauge (H_1i + D, H_2j - D), which
    leaves every pair unchanged, so the optimum value is the same.
    """

    def __init__(self, n_i, n_j, p, d, free):
        self.n_i, self.n_j, self.p, self.d = n_i, n_j, p, d
        self.iu = np.triu_indices(p)
        self.n_p = len(self.iu[0])
        self.m = self.n_p + p * d
        # row-major flat indices of (a, b) and (b, a) for every upper-triangle entry (a <= b)
        self.idx_ab = self.iu[0] * p + self.iu[1]
        self.idx_ba = self.iu[1] * p + self.iu[0]
        self.half_diag = np.where(self.iu[0] == self.iu[1], 0.5, 1.0)
        local = np.zeros((n_i + n_j, self.m), dtype=bool)
        local[free] = True
        local[int(np.flatnonzero(free)[-1]), self.n_p:] = False
        self.mask = local.ravel()  # variables among the (I + J) * m entries
        self.size = int(self.mask.sum())

    def reduce(self, x, axis):
        """U^T along ``axis`` (length p*p, row-major symmetric-matrix variations) -> upper triangle.

        U maps upper-triangle coordinates y to vec(P) (P_ab = P_ba = y_ab); for a symmetric
        matrix gradient G, U^T vec(G) is G_aa on the diagonal and G_ab + G_ba off it.
        """
        x = np.moveaxis(x, axis, -1)
        out = (x[..., self.idx_ab] + x[..., self.idx_ba]) * self.half_diag
        return np.moveaxis(out, -1, axis)

    def unpack(self, vec, start):
        """Flat variables + start (n_f, m) -> precisions (n_f, p, p), information (n_f, p, d)."""
        full = start.copy().ravel()
        full[self.mask] = vec
        full = full.reshape(-1, self.m)
        prec = np.zeros((len(full), self.p, self.p))
        prec[:, self.iu[0], self.iu[1]] = full[:, : self.n_p]
        prec = prec + np.swapaxes(np.triu(prec, 1), -1, -2)
        return prec, full[:, self.n_p:].reshape(-1, self.p, self.d)

    def pack(self, prec, info):
        """(n_f, p, p), (n_f, p, d) -> the full (n_f, m) block array."""
        return np.concatenate([prec[:, self.iu[0], self.iu[1]], info.reshape(len(info), -1)], axis=1)


def _pair_curvature(prec, info, stats, layout):
    """Negated Hessian of every pair's l2 in [upper(P), vec(H)] coordinates, (I, J, m, m).

    With P = L L^T, A = L^-T (so Sigma = P^-1 = A A^T), B = Sigma H and S_xx = F F^T, the
    second differential of a pair's l2 along (dP, dH) is minus

        N/2 ||A^T dP A||_F^2 + ||A^T (dH - dP B) F||_F^2,

    (log det part, matrix-fractional part). Both are squared norms of linear maps of (dP, dH), so
    the curvature is assembled as a Gram matrix G^T G -- positive semidefinite by construction,
    however ill-conditioned P is (the expanded Kronecker form cancels large terms and loses
    definiteness in round-off). Row-major vec: (X Y Z).ravel() = kron(X, Z^T) Y.ravel().
    """
    p, d = layout.p, layout.d
    low = np.linalg.cholesky(prec)  # (I, J, p, p)
    eye = np.broadcast_to(np.eye(p), prec.shape)
    a_t = np.linalg.solve(low, eye)  # A^T = L^-1, lower triangular
    beta = np.linalg.solve(np.swapaxes(low, -1, -2), a_t @ info)  # Sigma H
    # F: per pair square-root factor of S_xx (d x d, eigen-based: S_xx may be singular)
    eig, vec = np.linalg.eigh(stats.s_xx)
    fac = vec * np.sqrt(np.clip(eig, 0.0, None))[..., None, :]  # (I, J, d, d)

    def kron(x, y):
        # (..., rx*ry, cx*cy) <- (..., rx, cx), (..., ry, cy), batched Kronecker product
        out = x[..., :, None, :, None] * y[..., None, :, None, :]
        sh = out.shape
        return out.reshape(*sh[:-4], sh[-4] * sh[-3], sh[-2] * sh[-1])

    bf_t = np.swapaxes(beta @ fac, -1, -2)  # (I, J, d, p): (B F)^T
    g_fp = -layout.reduce(kron(a_t, bf_t), -1)  # (I, J, p*d, n_p): dP part of A^T dP B F
    g_fh = kron(a_t, np.swapaxes(fac, -1, -2))  # (I, J, p*d, p*d)
    g_fp_t = np.swapaxes(g_fp, -1, -2)
    k_pp = g_fp_t @ g_fp + 0.5 * stats.n[..., None, None] * _sym_kron_reduced(a_t, layout)
    k_hp = np.swapaxes(g_fh, -1, -2) @ g_fp  # (I, J, p*d, n_p)
    k_hh = np.swapaxes(g_fh, -1, -2) @ g_fh
    top = np.concatenate([k_pp, np.swapaxes(k_hp, -1, -2)], axis=-1)
    return np.concatenate([top, np.concatenate([k_hp, k_hh], axis=-1)], axis=-2)


def _sym_kron_reduced(a_t, layout):
    """U^T kron(Sigma, Sigma) U for Sigma = A A^T, in upper-triangle coordinates, (..., n_p, n_p).

    Entry (ab, cd) is h_ab h_cd (2 Sigma_ac Sigma_bd + 2 Sigma_ad Sigma_bc), h = 1/2 on the
    diagonal (a = b) and 1 off it: the quadratic form tr(Sigma dP Sigma dP) in those coordinates.
    """
    cov = np.swapaxes(a_t, -1, -2) @ a_t  # Sigma = A A^T, PSD by construction
    ia, ib = layout.iu
    s_ac = cov[..., ia[:, None], ia[None, :]]
    s_bd = cov[..., ib[:, None], ib[None, :]]
    s_ad = cov[..., ia[:, None], ib[None, :]]
    s_bc = cov[..., ib[:, None], ia[None, :]]
    h = layout.half_diag
    return 2.0 * (h[:, None] * h[None, :]) * (s_ac * s_bd + s_ad * s_bc)


def _block_psd_solve(a_blocks, cross, d_blocks, g1, g2, active=None):
    """Solve [[A, C], [C^T, D]] [x1; x2] = [g1; g2] for the PSD Newton matrix of the pair structure.

    A = blockdiag(a_blocks) (I, m, m), D = blockdiag(d_blocks) (J, m, m), C = cross (I, m, J, m).
    Symmetric Jacobi scaling first (the factor blocks differ by many decades), then block
    elimination of A: with A_i = L_i L_i^T and F_i = L_i^-1 C_i, the Schur complement
    S = D - sum_i F_i^T F_i is factorised. A growing ridge is added if round-off makes a
    pivot non-positive (the matrix is PSD in exact arithmetic); None if that does not help.
    ``active`` (I, J) bool (default all): the blocks C_ij that may be non-zero (the active pairs;
    the others must be zero): F_i and F_i^T F_i are formed on factor i's active columns only (a
    few of the J on the sparse pair graphs of expert learning), and S is factorised per group of
    coupled set-2 factors (:func:`_sparse_schur_solve`).

    Returns
    -------
    ndarray, shape (I + J, m), or None
    """
    n_i, m = a_blocks.shape[:2]
    n_j = d_blocks.shape[0]
    active = np.ones((n_i, n_j), dtype=bool) if active is None else active
    da = np.sqrt(np.maximum(np.einsum("kii->ki", a_blocks), _TINY))  # (I, m)
    dd = np.sqrt(np.maximum(np.einsum("kii->ki", d_blocks), _TINY))  # (J, m)
    a_s = a_blocks / (da[:, :, None] * da[:, None, :])
    d_s = d_blocks / (dd[:, :, None] * dd[:, None, :])
    c_s = cross / (da[:, :, None, None] * dd[None, None, :, :])
    g1s, g2s = g1 / da, g2 / dd
    for ridge in _RIDGES:
        try:
            low = np.linalg.cholesky(a_s + ridge * np.eye(m))  # (I, m, m)
        except np.linalg.LinAlgError:
            continue
        out = _sparse_schur_solve(low, c_s, d_s, g1s, g2s, active, ridge)
        if out is not None:
            return np.concatenate([out[0] / da, out[1] / dd])
    return None


def _central_start(shape, white, whitened):
    """Well-centred start of the cold Newton solve: every pair at the global least-squares fit.

    In whitened coordinates every factor gets P = I / 2 and H = 0 (each pair: precision I, the
    global residual covariance, and mean the global fit); ``whitened`` False maps that back to
    raw coordinates. The solve does not start at the caller's parameters: the naive product's
    factors have precisions at the bound eps in the directions the other set models and 1e4 above
    it in others, and from such a point on the boundary the primal barrier method jams (steps
    halved against the boundary, 0.04 nats per step, iteration limit on Task1 at reg_covar 1e-4).
    The objective is concave, so the optimum does not depend on the start; the caller's
    parameters only pick the factor split (:func:`_regauge`).
    """
    n_i, n_j, p, d = shape
    half = 0.5 * np.eye(p)
    nat = (np.broadcast_to(half, (n_i, p, p)).copy(), np.zeros((n_i, p, d)),
           np.broadcast_to(half, (n_j, p, p)).copy(), np.zeros((n_j, p, d)))
    return nat if whitened else white.backward(nat)


def _sparse_schur_solve(low, c_s, d_s, g1s, g2s, active, ridge):
    """The elimination of :func:`_block_psd_solve` on the non-zero blocks of C only.

    ``low`` (I, m, m): Cholesky factors of the scaled A blocks; returns (x1 (I, m), x2 (J, m)) or
    None if the Schur complement is not positive definite.
    """
    n_i, m = g1s.shape
    n_j = g2s.shape[0]
    schur = np.zeros((n_j, m, n_j, m))
    rhs2 = g2s.copy()
    pieces = []
    for k in range(n_i):
        cols = np.flatnonzero(active[k])
        rhs = np.concatenate([c_s[k][:, cols, :].reshape(m, len(cols) * m), g1s[k][:, None]], axis=1)
        sol = scipy.linalg.solve_triangular(low[k], rhs, lower=True, check_finite=False)
        f_k, y_k = sol[:, :-1], sol[:, -1]
        if len(cols):
            a = len(cols)
            schur[cols[:, None], :, cols[None, :], :] -= (f_k.T @ f_k).reshape(a, m, a, m).transpose(0, 2, 1, 3)
            rhs2[cols] -= (f_k.T @ y_k).reshape(a, m)
        pieces.append((cols, f_k, y_k))
    ii = np.arange(m)
    for k in range(n_j):
        schur[k, :, k, :] += d_s[k]
        schur[k, ii, k, ii] += ridge
    # set-2 factors that share no set-1 factor do not couple in S: factorise each group's block
    linked = (active.T.astype(int) @ active.astype(int)) > 0
    _, label = scipy.sparse.csgraph.connected_components(linked, directed=False)
    x2 = np.empty((n_j, m))
    for g in np.unique(label):
        idx = np.flatnonzero(label == g)
        block = schur[idx[:, None], :, idx[None, :], :].transpose(0, 2, 1, 3).reshape(len(idx) * m, -1)
        try:
            cf = scipy.linalg.cho_factor(block, lower=False, overwrite_a=True, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        x2[idx] = scipy.linalg.cho_solve(cf, rhs2[idx].ravel(), check_finite=False).reshape(len(idx), m)
    x1 = np.empty((n_i, m))
    for k, (cols, f_k, y_k) in enumerate(pieces):
        r1 = y_k - f_k @ x2[cols].ravel() if len(cols) else y_k
        x1[k] = scipy.linalg.solve_triangular(low[k], r1, lower=True, trans="T", check_finite=False)
    return x1, x2


def _solve_convex_newton(stats, reg, eps, start, tol=NEWTON_TOL, max_newton=300, mu_factor=0.01, mu0=None,
                         loose=0.1):
    """Maximise the regularised l2 over factor natural parameters with P_k >= eps I: barrier Newton.

    A primal log-barrier method on F_mu = l2 + mu sum_k log det(P_k - eps I): Newton steps with
    the exact Hessian (assembled pair by pair: pair (i, j) couples only factors 1i and 2j, so
    the system is sum over pairs of 2 x 2 factor blocks), backtracking to stay strictly feasible
    and to increase F_mu, mu reduced by ``mu_factor`` after every centring until the duality gap
    bound mu * (I + J) * p is below ``tol`` times the total weight. The objective is concave, so
    the result is the global optimum to that gap.

    Two choices set the number of Newton steps. The first barrier weight (``mu0`` None) gives a
    gap bound of ``NEWTON_GAP0`` nats per unit of weight: a large mu0 only adds centrings, since the
    start (the central point of :func:`_central_start`, under-confident) is far from every centre anyway. And a full Newton
    step that increases F_mu is stretched (t = 2, 4, ...) while F_mu keeps increasing: from
    precisions too small by a factor s, Newton on N/2 log det P - 1/2 tr(P S) only doubles them
    per step (about log2 s damped steps of N p/2 log 2 each); forward tracking covers that
    distance in a few. Any step that increases F_mu keeps the method's convergence guarantee.

    Parameters
    ----------
    stats : ExpertStats
    reg : float or ndarray (p, p)
    eps : float
    start : tuple (P1, H1, P2, H2)
        Start (need not be strictly feasible: precisions are lifted to >= 2 eps).
    tol, max_newton, mu_factor : float, int, float
    mu0 : float, optional
        First barrier weight; None: from ``NEWTON_GAP0`` (a warm start passes a small one).

    Returns
    -------
    nat : tuple (P1, H1, P2, H2) or None
    status : str
    details : dict
        ``iterations`` (Newton steps), ``centrings``, ``gap_bound``.
    """
    n_i, n_j, p, d = stats.shape
    active = _active_mask(stats)
    free = np.concatenate([active.any(axis=1), active.any(axis=0)])
    if not free.any():
        return tuple(start), "newton: no data", {"iterations": 0}
    prob = _BarrierProblem(stats, reg, eps, start, active, free)
    x = prob.start_vector()
    n_tot = float(prob.st.n.sum())
    n_barrier = int(free.sum()) * p
    gap_target = tol * max(n_tot, 1.0)
    if mu0 is None:
        mu0 = NEWTON_GAP0 * max(n_tot, 1.0) / n_barrier
    mu = mu0
    n_newton = 0
    per_centring = []
    status = "newton: iteration limit"
    f_cur = prob.value(x, mu)
    while n_newton < max_newton:
        final = mu * n_barrier <= gap_target
        enough = _FINAL_DECREMENT * gap_target if final else loose * mu * n_barrier
        x, f_cur, n_newton, decrement, centred = _centre(prob, x, f_cur, mu, n_newton, max_newton, enough)
        if x is None:
            return None, "newton: curvature not positive definite", {"iterations": n_newton}
        per_centring.append(n_newton - sum(per_centring))
        if mu * n_barrier <= gap_target:
            # stalled by round-off, but the Newton decrement bounds the distance to the centre
            # (lambda^2 / 2) below the gap target or the resolution of F: also optimal
            ok = centred or 0.5 * decrement <= max(gap_target, _GAP_RESOLUTION * abs(f_cur))
            status = "newton: optimal" if ok else "newton: stalled in the last centring (round-off)"
            break
        mu *= mu_factor
        f_cur = prob.value(x, mu)
    prec, info = prob.layout.unpack(x, prob.base)
    return prob.split(prec, info), status, {"iterations": n_newton, "centrings": per_centring,
                                            "gap_bound": mu * n_barrier}


def _centre(prob, x, f_cur, mu, n_newton, max_newton, enough):
    """One centring: Newton steps on F_mu from ``x`` to a small decrement (within the step budget).

    Stops when the Newton decrement is below ``enough`` (or below what round-off in F lets us
    resolve), when no step increases F_mu (round-off), or at ``max_newton`` steps in all.

    Returns
    -------
    x, f_cur, n_newton, decrement, centred
        ``x`` None if the curvature is not positive definite.
    """
    centred = False
    decrement = None
    while n_newton < max_newton:
        step, g = prob.newton_step(*prob.grad_curv(x, mu))
        if step is None:
            return None, f_cur, n_newton, decrement, False
        decrement = float(g @ step)
        n_newton += 1
        # centred enough (Newton decrement), or below what round-off in F lets us resolve
        if decrement <= max(enough, _F_RESOLUTION * abs(f_cur)):
            centred = True
            break
        found = _line_search(prob, x, step, f_cur, decrement, mu)
        if found is None:
            break  # no progress possible at this mu (round-off): move on
        t, f_cur = found
        x = x + t * step
    return x, f_cur, n_newton, decrement, centred


def _line_search(prob, x, step, f_cur, decrement, mu):
    """Step length t and F_mu there: backtracking (Armijo), then forward tracking from t = 1.

    None if no step down to ``_MIN_STEP`` increases F_mu. A full step that increases F_mu is
    stretched (t = 2, 4, ...) while F_mu keeps increasing (see :func:`_solve_convex_newton`).
    """
    t = 1.0
    while t > _MIN_STEP:
        f_new = prob.value(x + t * step, mu)
        if f_new > f_cur and f_new >= f_cur + _ARMIJO * t * decrement:
            break
        t *= 0.5
    else:
        return None
    for _ in range(_MAX_EXPAND if t == 1.0 else 0):  # forward tracking
        f_try = prob.value(x + 2.0 * t * step, mu)
        if not f_try > f_new:
            break
        t, f_new = 2.0 * t, f_try
    return t, f_new


class _BarrierProblem:
    """The barrier objective F_mu = l2 + mu sum_k log det(P_k - eps I) of one Newton solve.

    Holds the statistics of the active pairs (dead pairs zeroed: they drop out of sums and
    curvature), the variable layout and the start (lifted into the strict interior); evaluates
    F_mu, its gradient and the pair-structured curvature blocks, and solves for the Newton step.
    """

    def __init__(self, stats, reg, eps, start, active, free):
        n_i, n_j, p, d = stats.shape
        self.n_i, self.n_j, self.p, self.d, self.n_f = n_i, n_j, p, d, n_i + n_j
        self.reg, self.eps, self.active, self.free = reg, eps, active, free
        # dead pairs contribute nothing: zero their statistics so they drop out of sums and curvature
        st = ExpertStats(n=np.where(active, stats.n, 0.0),
                         s_ww=np.where(active[..., None, None], stats.s_ww, 0.0),
                         s_wx=np.where(active[..., None, None], stats.s_wx, 0.0),
                         s_xx=np.where(active[..., None, None], stats.s_xx, 0.0))
        self.st = st
        self.layout = layout = _NewtonLayout(n_i, n_j, p, d, free)
        self.act_i, self.act_j = act_i, act_j = np.nonzero(active)
        self.act_stats = ExpertStats(
            n=st.n[act_i, act_j][:, None], s_ww=st.s_ww[act_i, act_j][:, None],
            s_wx=st.s_wx[act_i, act_j][:, None], s_xx=st.s_xx[act_i, act_j][:, None])
        self.eye = eye = np.eye(p)
        prec0 = np.concatenate([start[0], start[2]])
        info0 = np.concatenate([start[1], start[3]])
        # lift the start into the strict interior (P_k - eps I >= eps I)
        low = np.linalg.eigvalsh(prec0)[:, 0]
        prec0 = prec0 + np.maximum(2.0 * eps - low, 0.0)[:, None, None] * eye
        self.base = layout.pack(prec0, info0)

    def start_vector(self):
        return self.base.ravel()[self.layout.mask].copy()

    def split(self, prec, info):
        n_i = self.n_i
        return prec[:n_i], info[:n_i], prec[n_i:], info[n_i:]

    def value(self, vec, mu):
        """F_mu at the flat variables ``vec``; -inf outside the strict interior."""
        prec, info = self.layout.unpack(vec, self.base)
        try:
            low_b = np.linalg.cholesky(prec[self.free] - self.eps * self.eye)
        except np.linalg.LinAlgError:
            return -np.inf
        try:
            val, _ = natural_objective_and_grad(*self.split(prec, info), self.st, reg=self.reg, grad=False)
        except ValueError:
            return -np.inf
        return val + mu * 2.0 * float(np.sum(np.log(np.diagonal(low_b, axis1=-2, axis2=-1))))

    def grad_curv(self, vec, mu):
        """Gradient (n_f, m) and curvature blocks (diagonal (n_f, m, m), cross (I, m, J, m)) of F_mu."""
        layout, free, eye, p, d, n_f = self.layout, self.free, self.eye, self.p, self.d, self.n_f
        prec, info = layout.unpack(vec, self.base)
        p1, h1, p2, h2 = self.split(prec, info)
        val, (gp1, gh1, gp2, gh2) = natural_objective_and_grad(p1, h1, p2, h2, self.st, reg=self.reg)
        # barrier: gradient mu (P_k - eps I)^-1 and curvature mu ||C^-1 dP C^-T||^2 (Gram form,
        # PSD by construction) with P_k - eps I = C C^T
        c_inv = np.linalg.solve(np.linalg.cholesky(prec[free] - self.eps * eye),
                                np.broadcast_to(eye, prec[free].shape))
        slack_inv = np.swapaxes(c_inv, -1, -2) @ c_inv  # (F, p, p)
        g_prec = np.concatenate([gp1, gp2])
        g_prec[free] += mu * slack_inv
        g_info = np.concatenate([gh1, gh2])
        g_full = np.concatenate([layout.reduce(g_prec.reshape(n_f, p * p), -1),
                                 g_info.reshape(n_f, p * d)], axis=1)  # (n_f, m)
        diag_blocks, cross = self._curvature_blocks(p1, h1, p2, h2, c_inv, mu)
        # fixed entries (frozen factors, the gauge-fixing H): zero rows/columns, unit diagonal
        fixed = ~layout.mask.reshape(n_f, layout.m)
        diag_blocks[np.broadcast_to(fixed[:, :, None], diag_blocks.shape)] = 0.0
        diag_blocks[np.broadcast_to(fixed[:, None, :], diag_blocks.shape)] = 0.0
        ii = np.arange(layout.m)
        diag_blocks[:, ii, ii] += fixed
        cross[fixed[:self.n_i]] = 0.0
        cross[:, :, fixed[self.n_i:]] = 0.0
        g_full[fixed] = 0.0
        return g_full, diag_blocks, cross

    def _curvature_blocks(self, p1, h1, p2, h2, c_inv, mu):
        """Negated Hessian of F_mu as factor blocks: diagonal (n_f, m, m) and cross (I, m, J, m)."""
        layout, act_i, act_j, n_i = self.layout, self.act_i, self.act_j, self.n_i
        # curvature blocks: set-1 factors couple only to set-2 factors (through their pair), so
        # the matrix is [[A, C], [C^T, D]] with A (I blocks) and D (J blocks) block-diagonal
        # only active pairs have curvature (a dead pair's statistics are zero): assembled for
        # those alone, scattered into the factor blocks
        curv = _pair_curvature((p1[act_i] + p2[act_j])[:, None], (h1[act_i] + h2[act_j])[:, None],
                               self.act_stats, layout)[:, 0]  # (n_active, m, m)
        mm = layout.m
        diag_blocks = np.zeros((self.n_f, mm, mm))
        for k, (i, j) in enumerate(zip(act_i, n_i + act_j)):  # the active pairs: a handful
            diag_blocks[i] += curv[k]
            diag_blocks[j] += curv[k]
        n_p = layout.n_p
        # barrier curvature mu U^T kron(S^-1, S^-1) U on the P block of every free factor
        diag_blocks[self.free, :n_p, :n_p] += mu * _sym_kron_reduced(c_inv, layout)
        cross = np.zeros((n_i, mm, self.n_j, mm))
        cross[act_i, :, act_j, :] = curv  # (I, m, J, m), zero outside the active pairs
        return diag_blocks, cross

    def newton_step(self, g_full, diag_blocks, cross):
        """The Newton step and the gradient, both as flat variable vectors (step None: not PD)."""
        n_i, mask = self.n_i, self.layout.mask
        step = _block_psd_solve(diag_blocks[:n_i], cross, diag_blocks[n_i:], g_full[:n_i], g_full[n_i:],
                                active=self.active)
        return None if step is None else step.ravel()[mask], g_full.ravel()[mask]
