"""Benchmark of one expert M-step (Sec. 5): convex SDP vs the thesis's Cholesky form.

Solvers on the same data, the same responsibilities and the same start, in one process with BLAS
pinned to one thread:

* ``convex``   -- natural-parameter SDP, Drake MathematicalProgram + Clarabel (global optimum); on
  the large case SCS (eps 1e-6) by default, Clarabel with ``--clarabel-large``;
* ``cholesky`` -- Eq. 56 as a Drake MathematicalProgram with our analytic gradient, SNOPT
  (upper-triangle variables; also the thesis's full A with the lower half bounded to zero);
* ``lbfgs``    -- scipy L-BFGS-B on the Cholesky objective with the analytic gradient (raw data, and
  in whitened coordinates); also re-run for exactly the iterations the finite-difference run made,
  which gives the like-for-like time ratio analytic vs finite differences;
* ``lbfgs-fd`` -- the same with finite-difference gradients (evaluations capped on the large case).

Cases: "small" (p = 5, 2 x 2 pairs, 300 points, random start, as in docs/design.md) and "large"
(Task1-like: 500 points, x in [-4, 4]^2, 3 x 3 pairs, W = a deterministic 20-dimensional
function of x with a branch jump, reduced by PCA to its numerical rank). The large case uses the
demonstrations of ``taskmp_drake.demos`` when that module offers ``generate_demos`` (flag
``--demos``), else the synthetic stand-in described above.

Run:  .venv/bin/python benchmarks/bench_expert_mstep.py [--case small|large|both] [--fd-maxfun N]
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads
from taskmp_drake.expert_mstep import (
    ExpertParams,
    params_to_cholesky,
    solve_expert_mstep,
    sufficient_statistics,
)


def soft_gamma(X, n_i, n_j, rng, sharpness=2.0):
    """Responsibilities of I*J pairs from a soft nearest-centre assignment in x, shape (n, I, J)."""
    centres = X[rng.choice(len(X), n_i * n_j, replace=False)]
    d2 = ((X[:, None, :] - centres[None]) ** 2).sum(-1)
    logits = -sharpness * d2 / d2.mean()
    logits -= logits.max(1, keepdims=True)
    g = np.exp(logits)
    g /= g.sum(1, keepdims=True)
    return g.reshape(len(X), n_i, n_j)


def pca_to_rank(W, rtol=1e-9):
    """Project centred W onto its numerically non-zero principal directions (lossless)."""
    mean = W.mean(0)
    _, s, vt = np.linalg.svd(W - mean, full_matrices=False)
    rank = int(np.sum(s > rtol * s[0]))
    return (W - mean) @ vt[:rank].T, rank


def small_case(seed=0):
    rng = np.random.default_rng(seed)
    n, dx, p, n_i, n_j = 300, 2, 5, 2, 2
    X = rng.uniform(-1, 1, (n, dx))
    W = np.tanh(2.0 * X @ rng.normal(size=(dx, p))) + 0.05 * rng.normal(size=(n, p))
    gamma = soft_gamma(X, n_i, n_j, rng)
    a = rng.normal(size=(n_i + n_j, p, p))
    covs = a @ np.swapaxes(a, -1, -2) / p + 0.5 * np.eye(p)
    start = ExpertParams(rng.normal(size=(n_i, p, dx + 1)), covs[:n_i],
                         rng.normal(size=(n_j, p, dx + 1)), covs[n_i:])
    return "small: p=5, 2x2 pairs, 300 points, random start", X, W, gamma, start


def task1_like(n, rng, p_raw=20):
    """Deterministic Task1 stand-in: x = (y_11, y_ee) in [-4, 4]^2, w = f(x) with a branch jump."""
    X = rng.uniform(-4, 4, (n, 2))
    hidden = np.tanh(X @ rng.normal(size=(2, p_raw)) / 3.0 + rng.normal(size=p_raw))
    branch = np.sign(X[:, 1] - X[:, 0] - 1.0)[:, None]  # posture switches along y_ee - y_11 = 1
    W = hidden @ rng.normal(size=(p_raw, p_raw)) + branch * rng.normal(size=p_raw)
    return X, W


def large_case(seed=0, use_demos=False):
    rng = np.random.default_rng(seed)
    n, n_i, n_j = 500, 3, 3
    source = "synthetic Task1-like"
    X = W = None
    if use_demos:
        try:
            from taskmp_drake.demos import generate_demos
            from taskmp_drake.tasks import Task1

            data = generate_demos(Task1(), n, seed)
            X, W = np.asarray(data["X"] if isinstance(data, dict) else data.X), None
            W = np.asarray(data["W"] if isinstance(data, dict) else data.W)
            source = "Task1 demos"
        except Exception as exc:  # the demos module is another helper's; fall back, say so
            print(f"demos unavailable ({type(exc).__name__}: {exc}); using the synthetic stand-in")
            X = None
    if X is None:
        X, W = task1_like(n, rng)
    W, rank = pca_to_rank(W)
    gamma = soft_gamma(X, n_i, n_j, rng)
    # start: every factor at the global linear fit, covariances twice the residual one, so that
    # each pair starts at the global fit (the naive-product-like start), slightly perturbed
    xb = np.column_stack([X, np.ones(n)])
    beta = np.linalg.lstsq(xb, W, rcond=None)[0].T
    resid = W - xb @ beta.T
    cov = 2.0 * (resid.T @ resid / n + 1e-3 * np.eye(rank))
    p, d = beta.shape
    start = ExpertParams(
        beta + 0.1 * rng.normal(size=(n_i, p, d)), np.repeat(cov[None], n_i, 0),
        beta + 0.1 * rng.normal(size=(n_j, p, d)), np.repeat(cov[None], n_j, 0),
    )
    return f"large: {source}, 500 points, 3x3 pairs, PCA to rank p={rank}", X, W, gamma, start


def run_case(title, X, W, gamma, start, fd_maxfun, convex_opts, snopt_iter, lbfgs_maxfun, reg_rel=1e-4):
    stats = sufficient_statistics(X, W, gamma)
    reg = reg_rel * float(np.mean(np.var(W, axis=0)))
    theta, _ = params_to_cholesky(start)
    print(f"\n== {title}; reg = {reg:.3g} ({reg_rel:g} x mean variance); "
          f"{theta.size} Cholesky variables")
    runs = [
        (f"convex (Drake + {convex_opts.get('backend', 'clarabel')})", "convex", convex_opts),
        (f"cholesky SNOPT, upper-triangle vars ({snopt_iter} it)", "cholesky", {"max_iter": snopt_iter}),
        (f"cholesky SNOPT, full A + zero bounds ({snopt_iter} it)", "cholesky",
         {"max_iter": snopt_iter, "full_triangle": True}),
        (f"L-BFGS-B analytic (maxfun {lbfgs_maxfun})", "lbfgs", {"max_iter": 10**6, "maxfun": lbfgs_maxfun}),
        (f"L-BFGS-B analytic, whitened (maxfun {lbfgs_maxfun})", "lbfgs",
         {"max_iter": 10**6, "maxfun": lbfgs_maxfun, "whiten": True}),
        (f"L-BFGS-B finite differences (maxfun {fd_maxfun})", "lbfgs-fd", {"max_iter": 10**6, "maxfun": fd_maxfun}),
    ]
    res = {}
    print(f"{'solver':52s} {'time [s]':>9s} {'l2 reached':>14s} {'convex - l2':>12s}  status")

    def one(label, solver, opts):
        t0 = time.perf_counter()
        _, info = solve_expert_mstep(X, W, gamma, start, solver=solver, reg=reg, stats=stats, **opts)
        wall = time.perf_counter() - t0
        gap = res["convex"][1] - info["l2_after"] if "convex" in res else 0.0
        print(f"{label:52s} {wall:9.3f} {info['l2_after']:14.6f} {gap:12.3e}  {info['status'][:58]}", flush=True)
        return wall, info["l2_after"], info

    for label, solver, opts in runs:
        key = label.split(" (")[0]
        res["convex" if solver == "convex" else key] = one(label, solver, opts)
    fd_iters = res["L-BFGS-B finite differences"][2]["details"]["iterations"]
    same = one(f"L-BFGS-B analytic, same {fd_iters} iterations as fd", "lbfgs", {"max_iter": max(fd_iters, 1)})
    t_cvx, l_cvx, info0 = res["convex"]
    t_lb, l_lb, _ = res["L-BFGS-B analytic"]
    t_fd, l_fd, _ = res["L-BFGS-B finite differences"]
    print(f"start l2 = {info0['l2_before']:.6f}")
    print(f"L-BFGS-B analytic / convex time: {t_lb / t_cvx:.2f} (convex faster if > 1); "
          f"l2 convex - lbfgs = {l_cvx - l_lb:.3e}")
    print(f"finite differences / convex time: {t_fd / t_cvx:.1f}x (fd l2 gap {l_cvx - l_fd:.3e}, capped at "
          f"maxfun {fd_maxfun})")
    print(f"finite differences / analytic at the same {fd_iters} iterations: {t_fd / same[0]:.1f}x "
          f"(l2 fd {l_fd:.6f} vs analytic {same[1]:.6f})")
    return res


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", choices=("small", "large", "both"), default="both")
    parser.add_argument("--fd-maxfun", type=int, default=None,
                        help="cap on L-BFGS-B finite-difference evaluations (default 40000 small, 20000 large)")
    parser.add_argument("--demos", action="store_true", help="use taskmp_drake.demos for the large case")
    parser.add_argument("--clarabel-large", action="store_true",
                        help="solve the large case with Clarabel instead of SCS (slow: ~380 s measured)")
    args = parser.parse_args()
    pin_blas_threads(1)
    print(blas_info())
    if args.case in ("small", "both"):
        run_case(*small_case(), fd_maxfun=args.fd_maxfun or 40000, convex_opts={},
                 snopt_iter=5000, lbfgs_maxfun=20000)
    if args.case in ("large", "both"):
        backend = {"backend": "clarabel"} if args.clarabel_large else {"backend": "scs", "scs_tol": 1e-6}
        run_case(*large_case(use_demos=args.demos), fd_maxfun=args.fd_maxfun or 20000,
                 convex_opts=backend, snopt_iter=500, lbfgs_maxfun=20000)

if __name__ == "__main__":
    main()
