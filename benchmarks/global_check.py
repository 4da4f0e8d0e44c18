"""Global-optimality check of the demonstration generator: do independent starts find lower costs?

For a batch of task samples, solves the postures with the generator (``solve_postures``, the
default settings unless ``--n-starts`` is given; no Drake polish so both sides are the same
Newton solver), then re-solves every demo from ``--extra`` independent random starts (other seed,
scales 0.2, 0.5, 1, 2 rad, no warm starts) and counts the demos for which some independent start
reached a feasible local minimum (within the joint limits where the task has them) whose norm is
lower by more than ``--rtol``, with the relative gaps. The reverse (the generator lower than all
independent starts) is printed too.

``--method gn`` uses a different solver for the independent starts, so it does not share the
generator's basins of attraction: plain batched Gauss-Newton on the stationarity condition
``q = J^T mu`` -- every step is the point nearest 0 on the linearised constraint,
``q+ = J^T (J J^T)^-1 (J q - r)``, capped at 0.5 rad per joint -- and each end point is then
checked (KKT, second order) by a few iterations of the generator's Newton-KKT solve from it.

Run:  .venv/bin/python benchmarks/global_check.py --task task1 [--n 500] [--extra 128] [--seed 0]
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads


def _gauss_newton(task, X, Q, iters=60, max_step=0.5):
    """Plain batched Gauss-Newton on q = J^T mu (module docstring); returns the end points."""
    Q = Q.copy()
    for _ in range(iters):
        r, J = task.residual_and_jacobian(Q, X)
        A = J @ np.swapaxes(J, 1, 2)  # (k, m, m)
        b = np.einsum("kmn,kn->km", J, Q) - r
        A += 1e-12 * np.eye(A.shape[-1])
        mu = np.linalg.solve(A, b[..., None])[..., 0]
        d = np.einsum("kmn,km->kn", J, mu) - Q
        d *= np.minimum(1.0, max_step / np.maximum(np.abs(d).max(-1), 1e-300))[:, None]
        Q = np.where(np.isfinite(d), Q + d, Q)
    return Q


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="task1")
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--extra", type=int, default=128, help="independent starts per demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-starts", type=int, default=8, help="generator's random starts")
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--max-passes", type=int, default=None,
                        help="generator's warm-start passes (default: solve_postures' default)")
    parser.add_argument("--chunk", type=int, default=25, help="demos per independent batch")
    parser.add_argument("--method", choices=["newton", "gn"], default="newton",
                        help="solver of the independent starts")
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    from taskmp_drake.demos import solve_min_norm, solve_postures, via_limits
    from taskmp_drake.tasks import make_task

    print(blas_info())
    task = make_task(args.task)
    X = task.sample(args.n, random_state=args.seed)
    c0 = time.process_time()
    kw = {} if args.max_passes is None else {"max_passes": args.max_passes}
    gen = solve_postures(task, X, seed=args.seed, n_starts=args.n_starts, polish="none", **kw)
    t_gen = time.process_time() - c0
    print(f"{args.task}: generator (n_starts {args.n_starts}) {1e3 * t_gen / args.n:.2f} ms CPU per "
          f"demo, solved {int(gen['solved'].sum())}/{args.n}, passes {gen['passes']}")
    rng = np.random.default_rng([args.seed, 424242])
    scales = np.resize([0.2, 0.5, 1.0, 2.0], args.extra)
    S = rng.standard_normal((args.extra, task.n_links)) * scales[:, None]
    limits = via_limits(task)
    best = np.full(args.n, np.inf)
    n_ok = 0
    c0 = time.process_time()
    for i in range(0, args.n, args.chunk):
        sub = X[i : i + args.chunk]
        XX, Q0 = np.repeat(sub, args.extra, 0), np.tile(S, (len(sub), 1))
        if args.method == "gn":
            Q0 = _gauss_newton(task, XX, Q0)
            res = solve_min_norm(task, XX, Q0, max_iter=10)
        else:
            res = solve_min_norm(task, XX, Q0)
        ok = res["local_min"]
        if limits is not None:
            ok &= np.all((res["q"] >= limits[0]) & (res["q"] <= limits[1]), axis=1)
        n_ok += int(ok.sum())
        norms = np.where(ok, np.linalg.norm(res["q"], axis=1), np.inf)
        best[i : i + args.chunk] = norms.reshape(len(sub), args.extra).min(axis=1)
    t_ind = time.process_time() - c0
    g = gen["norms"]
    lower = best < g * (1 - args.rtol)
    gap = 1 - best[lower] / g[lower]
    print(f"independent ({args.method}): {args.extra} starts per demo, {t_ind:.1f} s CPU, "
          f"{100 * n_ok / (args.n * args.extra):.1f} % of them ended at a local minimum")
    print(f"independent starts found a lower cost (|q|^2) for {int(lower.sum())}/{args.n} demos "
          f"({100 * lower.mean():.2f} %)" + (
              f"; cost gaps {100 * (1 - (1 - gap) ** 2).min():.3f}-{100 * (1 - (1 - gap) ** 2).max():.3f} %"
              if lower.any() else ""))
    higher = g < best * (1 - args.rtol)
    print(f"generator lower than every independent start for {int(higher.sum())}/{args.n} demos")
    if lower.any():
        print(f"  rows {np.flatnonzero(lower)[:20].tolist()}")


if __name__ == "__main__":
    main()
