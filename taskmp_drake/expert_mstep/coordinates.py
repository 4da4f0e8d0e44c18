"""Coordinates of the convex M-step: the whitening, the default precision bound, the gauge.

The convex problem is solved in whitened coordinates (:class:`_Whitening`, an exact affine
change of variables); its optimum is unique up to the factor split, which :func:`_regauge` picks
closest to a reference.
"""

from __future__ import annotations

import numpy as np

from .problem import ExpertStats, _reg_matrix, _sym

#: Default lower bound on factor precisions in whitened coordinates: no factor variance exceeds
#: 1 / MIN_PRECISION times the global residual variance (every factor covariance exists).
MIN_PRECISION = 1e-3
_TINY = 1e-300  # keeps a divisor or a scale positive where the data make it zero
#: relative size below which a task variance, a ridge or a jitter counts as round-off
_ROUNDOFF = 1e-12
_FIT_RIDGE = 1e-10  # relative ridge of the global least-squares fit of the whitening
_BOUND_SLACK = 0.999  # the regauged precisions may undershoot eps by this factor (round-off)
_REGAUGE_BISECTIONS = 30


def _default_eps(stats, reg, min_precision):
    """Lower bound eps on every factor precision: min_precision / (average data variance + reg)."""
    n_tot = float(stats.n.sum())
    s_ww = stats.s_ww.sum(axis=(0, 1))
    s_w = stats.s_wx[..., -1].sum(axis=(0, 1))
    mean = s_w / n_tot
    var = (np.trace(s_ww) / n_tot - mean @ mean) / stats.shape[2]
    return min_precision / (max(var, 0.0) + reg + _TINY)



class _Whitening:
    """Affine change of coordinates that preconditions the convex M-step.

    w' = M (w - B x_b) and x_b = T x_b', with B the global weighted least-squares fit,
    M = L^-1 for L L^T = (global residual covariance + reg I) and T centring/scaling x. The
    objective changes by the constant N log|det M| only; factor natural parameters map as
    P' = M^-T P M^-1, H' = M^-T (H - P B) T, and back as P = M^T P' M, H = M^T H' T^-1 + P B.
    The regulariser reg I becomes reg M M^T. Interior-point solvers then see residual
    variances of order one instead of a spread of many decades (needed on near-deterministic data).
    """

    def __init__(self, stats, reg):
        n_i, n_j, p, d = stats.shape
        n_tot = float(stats.n.sum())
        s_xx = stats.s_xx.sum(axis=(0, 1))
        s_wx = stats.s_wx.sum(axis=(0, 1))
        s_ww = stats.s_ww.sum(axis=(0, 1))
        mean_x = s_xx[:-1, -1] / n_tot
        var_x = np.diag(s_xx)[:-1] / n_tot - mean_x**2
        scale_x = np.sqrt(np.where(var_x > _ROUNDOFF * max(1.0, float(np.max(var_x, initial=0.0))), var_x, 1.0))
        self.t = np.eye(d)
        self.t[:-1, :-1] = np.diag(scale_x)
        self.t[:-1, -1] = mean_x
        t_inv = np.linalg.solve(self.t, np.eye(d))
        # global fit in the scaled x coordinates (well conditioned), mapped back: B = B' T^-1
        sxx_s = t_inv @ s_xx @ t_inv.T
        swx_s = s_wx @ t_inv.T
        ridge = _FIT_RIDGE * np.trace(sxx_s) / d
        b_s = np.linalg.solve(sxx_s + ridge * np.eye(d), swx_s.T).T
        self.b = b_s @ t_inv
        resid = s_ww - self.b @ s_wx.T - s_wx @ self.b.T + self.b @ s_xx @ self.b.T
        cov = _sym(resid) / n_tot + _reg_matrix(reg, p)
        jitter = _ROUNDOFF * max(float(np.trace(s_ww)) / (n_tot * p), _TINY)
        low = np.linalg.cholesky(cov + jitter * np.eye(p))
        self.m = np.linalg.solve(low, np.eye(p))  # M = L^-1 (p x p, lower triangular)
        self.m_inv = low
        self.t_inv = t_inv
        self.reg = reg * self.m @ self.m.T

    def stats(self, stats):
        """Statistics of the whitened data, computed from the raw ones (exact algebra)."""
        m, b, t_inv = self.m, self.b, self.t_inv
        # (I, J, p, p): [I, -B] S_zz [I, -B]^T with z = [w; x_b]
        sw_b = np.einsum("ijad,bd->ijab", stats.s_wx, b)
        bsb = np.einsum("ad,ijde,be->ijab", b, stats.s_xx, b)
        r_ww = stats.s_ww - sw_b - np.swapaxes(sw_b, -1, -2) + bsb
        # (I, J, p, d) <- S_wx - B S_xx
        r_wx = stats.s_wx - np.einsum("ad,ijde->ijae", b, stats.s_xx)
        return ExpertStats(
            n=stats.n,
            s_ww=_sym(m @ r_ww @ m.T),
            s_wx=m @ r_wx @ t_inv.T,
            s_xx=_sym(t_inv @ stats.s_xx @ t_inv.T),
        )

    def forward(self, nat):
        """Raw factor natural parameters -> whitened."""
        out = []
        for k in (0, 2):
            prec, info = nat[k], nat[k + 1]
            # P' = M^-T P M^-1 = L^T P L ; H' = L^T (H - P B) T
            out += [_sym(self.m_inv.T @ prec @ self.m_inv), self.m_inv.T @ (info - prec @ self.b) @ self.t]
        return tuple(out)

    def backward(self, nat):
        """Whitened factor natural parameters -> raw."""
        out = []
        for k in (0, 2):
            prec_w, info_w = nat[k], nat[k + 1]
            prec = _sym(self.m.T @ prec_w @ self.m)
            out += [prec, self.m.T @ info_w @ self.t_inv + prec @ self.b]
        return tuple(out)



def _regauge(nat_new, nat_ref, eps):
    """Pick the factor split of ``nat_new`` closest to ``nat_ref`` (pairs unchanged).

    Shift C (symmetric), D: P_1i + tC, P_2j - tC, H_1i + D, H_2j - D, with the least-squares C, D
    towards the reference and the largest t in [0, 1] that keeps every precision >= eps I.
    """
    p1, h1, p2, h2 = nat_new
    r1, g1, r2, g2 = nat_ref
    n_i, n_j = len(p1), len(p2)
    c = ((r1 - p1).sum(0) - (r2 - p2).sum(0)) / (n_i + n_j)
    dm = ((g1 - h1).sum(0) - (g2 - h2).sum(0)) / (n_i + n_j)

    def ok(t):
        mins = np.concatenate([np.linalg.eigvalsh(p1 + t * c)[:, 0], np.linalg.eigvalsh(p2 - t * c)[:, 0]])
        return np.all(mins >= _BOUND_SLACK * eps)

    t = 1.0
    if not ok(1.0):
        lo, hi = 0.0, 1.0
        for _ in range(_REGAUGE_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        t = lo
    return p1 + t * c, h1 + dm, p2 - t * c, h2 - dm

