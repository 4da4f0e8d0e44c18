"""Working memory of one expert M-step, estimated from the problem's shape (refused up front)."""

from __future__ import annotations

from taskmp_drake._checks import check_positive

#: Default cap on the working memory one M-step may need (bytes); larger problems are refused up
#: front with the estimate (option ``max_memory`` of :func:`solve_expert_mstep`).
MAX_MEMORY = 4 << 30


def mstep_memory(solver, n_experts1, n_experts2, n_weights, n_task_b, backend="auto", full_triangle=False):
    """Estimated peak working memory (bytes) of one expert M-step, from the problem's shape alone.

    ``"cholesky"``: Drake hands the cost an AutoDiff vector whose gradient is the identity over
    all (I + J) * (p * (dx + 1) + p(p+1)/2 + 1) variables, i.e. a dense n_var x n_var matrix,
    the cost's AutoDiff temporaries hold at least two more of that size, and SNOPT keeps a dense
    quasi-Newton matrix of the same size: 4 * 8 * n_var^2 (two copies underestimated it: a 2 x 2
    M-step at p = 80 estimated at 2.9 GiB ran out of a 6 GiB address space).
    ``"convex"`` (Newton): per pair an m x m curvature block (m = p(p+1)/2 + p(dx+1)) in a few
    copies and its Kronecker pieces (p^2 x p d), the I m x J m eliminated coupling and the
    J m x J m Schur complement of the block solve.
    ``"convex"`` with a Drake conic backend: one dense (2p)(2p+1)/2 block per pair (log-det
    cone) in the KKT factor. ``"lbfgs"``/``"lbfgs-fd"``: O(I * J * p^2) (analytic gradient).
    """
    n_i, n_j, p, d = (int(v) for v in (n_experts1, n_experts2, n_weights, n_task_b))
    n_f, n_pairs = n_i + n_j, n_i * n_j
    if solver == "cholesky":
        n_a = p * p if full_triangle else p * (p + 1) // 2
        n_var = n_f * (p * d + n_a + 1)
        return 4 * 8 * n_var**2
    if solver == "convex":
        if backend in ("auto", "newton"):
            m = p * (p + 1) // 2 + p * d
            return 8 * (4 * n_pairs * m * m + 2 * n_pairs * p**3 * d + 3 * (n_i * m) * (n_j * m)
                        + 2 * (n_j * m) ** 2)
        cone = (2 * p) * (2 * p + 1) // 2
        return 8 * 2 * n_pairs * cone**2
    return 8 * 20 * (n_pairs + n_f) * (p * p + p * d)


def check_mstep_memory(solver, shape, limit=None, **kwargs):
    """Raise ValueError naming the estimated memory if one M-step would need more than ``limit``.

    Parameters
    ----------
    solver : str
    shape : tuple (I, J, p, dx + 1)
    limit : int, optional
        Bytes (default :data:`MAX_MEMORY`).
    **kwargs
        ``backend``, ``full_triangle`` as for :func:`mstep_memory`.
    """
    limit = MAX_MEMORY if limit is None else int(check_positive("max_memory", limit))
    need = mstep_memory(solver, *shape, **kwargs)
    if need > limit:
        n_i, n_j, p, _ = shape
        raise ValueError(
            f"the {solver!r} expert M-step at weight dimension p = {p} with {n_i} x {n_j} experts would "
            f"need about {need / 2**30:.1f} GiB of memory (limit {limit / 2**30:.1f} GiB, option "
            "max_memory); project the weights losslessly to their numerical rank (pca='rank') or use "
            "solver='lbfgs' (analytic gradient, O(p^2) memory per pair)"
        )
    return need
