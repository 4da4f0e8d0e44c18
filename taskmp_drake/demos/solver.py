"""The batched posture solver: Gauss-Newton, then Newton-KKT for ``min |q - q_ref|^2 s.t. r(q, x) = 0``.

Every (demo, start) row is solved on its own inside one numpy batch (stages 1 and 2 of the package
docstring of :mod:`taskmp_drake.demos`); the random starts and the choice of the best candidate
per demo are here too.
"""

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_int
from taskmp_drake.demos.profile import via_limits
from taskmp_drake.tasks import Task

GN_ITERATIONS = 30
GN_MAX_STEP = 0.5
GN_TOL = 1e-6  # a row leaves Gauss-Newton (linear convergence) once its step is this small
START_SCALES = (0.3, 0.6, 1.0)  # standard deviations (rad) of the random starts, cycled per pair
#: Second-order certificate of a Newton-KKT point (:func:`solve_min_norm`, ``certified``): every
#: eigenvalue of the reduced Hessian ``Z^T (I + sum lam_i d^2 r_i) Z`` above this (the objective's
#: own Hessian is the identity, so this is relative to it). Certified points skip SNOPT in the
#: default ``polish="certify"``; the others are re-solved by it.
CERT_MIN_EIG = 1e-6
#: A converged row is a local minimum when its reduced Hessian's eigenvalues are above -this
PSD_FLOOR = 1e-8
#: Newton-KKT near a solution (max |r| below NEAR_RESIDUAL, largest step below NEAR_STEP, rad):
#: the full step is taken without a line search
NEAR_RESIDUAL = 1e-6
NEAR_STEP = 1e-3
#: Step lengths of the backtracking line search, and its Armijo sufficient-decrease factor
LINE_SEARCH_ALPHAS = 0.5 ** np.arange(12)
ARMIJO = 1e-4
#: Newton-KKT convergence: max |r| at most KKT_TOL and max |Z^T (q - q_ref)| at most STATIONARITY_TOL
KKT_TOL = 1e-11
STATIONARITY_TOL = 1e-9
#: Gauss-Newton's relative ridge on J J^T (exactly singular postures stay solvable)
GN_RIDGE = 1e-13
#: Floor of |diag R| in the QR factor of J^T (a singular posture gives a large but finite step)
R_FLOOR = 1e-10
#: Candidates within TIE_REL (relative) + TIE_ABS of the smallest norm tie; the lowest index wins
TIE_REL = 1e-9
TIE_ABS = 1e-12
#: The l1 merit's penalty exceeds twice the largest multiplier by this
MERIT_MARGIN = 1e-3


def solve_min_norm(task: Task, X: ArrayLike, Q0: ArrayLike, max_iter: int = 100, tol: float = KKT_TOL,
                   stat_tol=STATIONARITY_TOL, eig_floor=1e-2, correction=True, q_ref: ArrayLike | None = None,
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
        semi-definite to -:data:`PSD_FLOOR`); ``certified`` (N,) bool (converged and every reduced-Hessian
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
        d = _newton_step(task, qa, ga, r, Y, Z, R, lam, eig_floor, max_step)
        mu[idx] = np.maximum(mu[idx], 2.0 * np.abs(lam).max(-1) + MERIT_MARGIN)
        new_q = _line_search(task, qa, Xa, qra, ga, r, d, Y, R, mu[idx], correction, max_step)
        q[idx] = new_q
        iterations[idx] += 1
    converged = (res <= tol) & (stat <= stat_tol) & np.all(np.isfinite(q), -1)
    psd, strict = _second_order_flags(task, q, lam_f, Z_f, converged)
    return {
        "q": q,
        "residual": res,
        "stationarity": stat,
        "converged": converged,
        "local_min": psd,
        "certified": strict,
        "iterations": iterations,
    }


def _newton_step(task, qa, ga, r, Y, Z, R, lam, eig_floor, max_step):
    """The Newton-KKT step of every active row: range step ``-J^+ r`` plus the modified-Newton
    null-space step on the Lagrangian Hessian, capped at ``max_step`` per joint."""
    n = qa.shape[-1]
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
        d = _cap_step(d, max_step)
    return d


def _cap_step(d, max_step):
    """Steps ``d`` (k, n) scaled down so that no joint changes by more than ``max_step``."""
    return d * np.minimum(1.0, max_step / np.maximum(np.abs(d).max(-1), 1e-300))[:, None]


def _line_search(task, qa, Xa, qra, ga, r, d, Y, R, mk, correction, max_step):
    """Backtracking on the l1 merit from every active row along its step ``d``; the new postures.

    Tries alpha = 1, 1/2, ... on the rows not yet accepted; near a solution (|r| and |d| small)
    the full Newton step is taken without a line search (local quadratic convergence); the final
    test still checks the KKT conditions.
    """
    m = r.shape[-1]
    r1 = np.abs(r).sum(-1)
    merit0 = 0.5 * np.sum(ga**2, -1) + mk * r1
    slope = np.minimum(np.sum(ga * d, -1) - mk * r1, 0.0)
    new_q = qa + d
    near = (np.abs(r).max(-1) < NEAR_RESIDUAL) & (np.abs(d).max(-1) < NEAR_STEP)
    todo = np.flatnonzero(~near)
    for j, alpha in enumerate(LINE_SEARCH_ALPHAS):
        trial = qa[todo] + alpha * d[todo]
        finite = np.all(np.isfinite(trial), -1)
        # second-order correction back towards the constraint manifold: -J^+ r(trial),
        # with J from the current point (range basis Y, factor R)
        rt = np.zeros((todo.size, m))
        if correction:
            rt[finite] = task.residual(trial[finite], Xa[todo[finite]], check=False)
            corr = np.einsum("knm,km->kn", Y[todo], _solve(np.swapaxes(R[todo], 1, 2), rt))
            if max_step is not None:
                corr = _cap_step(corr, max_step)
            trial = trial - corr
        finite &= np.all(np.isfinite(trial), -1)
        accept = np.zeros(todo.size, dtype=bool)
        if finite.any():
            f = todo[finite]
            accept[finite] = _merit_ok(task, trial[finite], Xa[f], qra[f], mk[f], merit0[f],
                                       slope[f], alpha)
        if j == len(LINE_SEARCH_ALPHAS) - 1:
            accept = finite  # no sufficient decrease: take the shortest finite step
        new_q[todo[accept]] = trial[accept]
        todo = todo[~accept]
        if todo.size == 0:
            break
    new_q[todo] = qa[todo]  # no finite step at all: stay (the row will not converge)
    return new_q


def _second_order_flags(task, q, lam_f, Z_f, converged):
    """``(local_min, certified)`` of the converged rows from their reduced Hessians.

    ``Z^T H Z + PSD_FLOOR I`` positive definite <=> smallest eigenvalue > -PSD_FLOOR (local_min);
    ``Z^T H Z - CERT_MIN_EIG I`` positive definite <=> smallest eigenvalue above CERT_MIN_EIG
    (strict local minimum: the certificate).
    """
    n, m = q.shape[-1], lam_f.shape[-1]
    psd, strict = converged.copy(), converged.copy()
    c = np.flatnonzero(converged)
    if n > m and c.size:
        H = np.eye(n) + task.lagrangian_hessian(q[c], lam_f[c])
        Z = Z_f[c]
        Hr = np.swapaxes(Z, 1, 2) @ H @ Z
        eye = np.eye(n - m)
        strict[c] = _positive_definite(Hr - CERT_MIN_EIG * eye)
        # strictly above CERT_MIN_EIG implies above -PSD_FLOOR: only the others need the PSD test
        weak = ~strict[c]
        psd[c[weak]] = _positive_definite(Hr[weak] + PSD_FLOOR * eye)
    return psd, strict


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
        # a relative GN_RIDGE keeps exactly singular postures (the iiwa upright) solvable
        A += (GN_RIDGE * np.einsum("kii->k", A) + 1e-300)[:, None, None] * eye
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
    return merit <= merit0 + ARMIJO * alpha * slope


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
    small = np.abs(diag) < R_FLOOR
    if np.any(small):
        R[:, np.arange(m), np.arange(m)] = np.where(small, np.where(diag < 0, -R_FLOOR, R_FLOOR), diag)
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
    near = ok & (big <= low * (1 + TIE_REL) + TIE_ABS)
    return near.argmax(axis=1), ok.any(axis=1)
