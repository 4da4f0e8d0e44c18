"""Global-optimality check of the demonstration generator: do independent starts find lower costs?

For a batch of task samples, solves the postures with the generator (``solve_postures``, the
default settings unless ``--n-starts`` is given, with its default Drake stage ``--polish
certify``: the Drake-plant check of every demo and SNOPT where the Newton-KKT certificate fails;
``--polish none`` checks the numpy solver alone), then re-solves every demo from ``--extra``
independent random starts (other seed, scales 0.2, 0.5, 1, 2 rad, no warm starts) and counts the demos for which some independent start
reached a feasible local minimum (within the joint limits where the task has them) whose norm is
lower by more than ``--rtol``, with the relative gaps. The reverse (the generator lower than all
independent starts) is printed too.

Independent solvers (``--method``): ``newton`` -- the Newton-KKT solve (``solve_min_norm``) straight
from the random starts, without the generator's Gauss-Newton stage, so its basins of attraction
differ from the generator's; ``gn`` -- this script's own plain batched Gauss-Newton on the
stationarity condition ``q = J^T mu`` (every step the point nearest 0 on the linearised
constraint, ``q+ = J^T (J J^T)^-1 (J q - r)``, capped at 0.5 rad per joint, 60 iterations, no
early stop) with each end point checked (KKT, second order) by a few Newton-KKT iterations;
``both`` -- the lower of the two per demo (twice the starts).

``--nominal SCALE`` checks the nominal-posture problems instead (``min |q - q_ref|^2`` with the
nominal postures of ``subtask_demos.nominal_postures`` for the same seed; run it on a sub-task,
e.g. ``--task task1-yee --nominal 0.3``); every start is then ``q_ref + s``.

``--reference FILE.npy`` adds the postures of another generator for the same samples (e.g. the
previous version's ``q_v``, saved from a run of ``generate_demos(task, n, seed)``): its misses
against the same independent starts are counted too.

The independent solve is :func:`independent_best` (also the reference of
``benchmarks/start_count_check.py``, which compares start counts on held-out seeds).

Run:  .venv/bin/python benchmarks/global_check.py --task task1 --method both --extra 512 --n 300
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads


def _gauss_newton(task, X, Q, R, iters=60, max_step=0.5):
    """Plain batched Gauss-Newton on q - R = J^T mu (module docstring); returns the end points."""
    Q = Q.copy()
    for _ in range(iters):
        r, J = task.residual_and_jacobian(Q, X)
        A = J @ np.swapaxes(J, 1, 2)  # (k, m, m)
        b = np.einsum("kmn,kn->km", J, Q - R) - r
        A += 1e-12 * np.eye(A.shape[-1])
        mu = np.linalg.solve(A, b[..., None])[..., 0]
        d = R + np.einsum("kmn,km->kn", J, mu) - Q
        d *= np.minimum(1.0, max_step / np.maximum(np.abs(d).max(-1), 1e-300))[:, None]
        Q = np.where(np.isfinite(d), Q + d, Q)
    return Q


def independent_best(task, X, q_ref, extra, seed, method="both", chunk=25, limits=None):
    """Lowest feasible local-minimum cost ``|q - q_ref|`` per demo from ``extra`` independent
    random starts (seed ``[seed, 424242]``, scales 0.2, 0.5, 1, 2 rad, no warm starts) solved by
    ``method`` (module docstring); returns ``(best (N,), local minima found)``."""
    from taskmp_drake.demos import solve_min_norm

    n = len(X)
    rng = np.random.default_rng([seed, 424242])
    scales = np.resize([0.2, 0.5, 1.0, 2.0], extra)
    S = rng.standard_normal((extra, task.n_links)) * scales[:, None]
    best = np.full(n, np.inf)
    n_ok = 0
    for i in range(0, n, chunk):
        sub = X[i : i + chunk]
        XX, RR = np.repeat(sub, extra, 0), np.repeat(q_ref[i : i + chunk], extra, 0)
        S0 = np.tile(S, (len(sub), 1)) + RR
        for m in (("newton", "gn") if method == "both" else (method,)):
            if m == "gn":
                res = solve_min_norm(task, XX, _gauss_newton(task, XX, S0, RR), q_ref=RR, max_iter=10)
            else:
                res = solve_min_norm(task, XX, S0, q_ref=RR)
            ok = res["local_min"]
            if limits is not None:
                ok &= np.all((res["q"] >= limits[0]) & (res["q"] <= limits[1]), axis=1)
            n_ok += int(ok.sum())
            norms = np.where(ok, np.linalg.norm(res["q"] - RR, axis=1), np.inf)
            best[i : i + chunk] = np.minimum(best[i : i + chunk],
                                             norms.reshape(len(sub), extra).min(axis=1))
    return best, n_ok


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="task1")
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--extra", type=int, default=128, help="independent starts per demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-starts", type=int, default=None,
                        help="generator's random starts (default: solve_postures' default)")
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--max-passes", type=int, default=None,
                        help="generator's warm-start passes (default: solve_postures' default)")
    parser.add_argument("--chunk", type=int, default=25, help="demos per independent batch")
    parser.add_argument("--polish", default="certify", choices=["certify", "snopt", "verify", "none"],
                        help="the generator's Drake stage (default: solve_postures' default)")
    parser.add_argument("--method", choices=["newton", "gn", "both"], default="both",
                        help="solver of the independent starts")
    parser.add_argument("--reference", default=None,
                        help=".npy of another generator's postures (n, n_links) for the same samples")
    parser.add_argument("--nominal", type=float, default=None, metavar="SCALE",
                        help="minimise |q - q_ref| about the nominal postures of the nominal-posture "
                             "sub-task sets (subtask_demos.nominal_postures at this scale, e.g. 0.3)")
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    from taskmp_drake.demos import solve_postures, via_limits
    from taskmp_drake.subtask_demos import nominal_postures
    from taskmp_drake.tasks import make_task

    print(blas_info())
    task = make_task(args.task)
    X = task.sample(args.n, random_state=args.seed)
    c0 = time.process_time()
    kw = {} if args.max_passes is None else {"max_passes": args.max_passes}
    if args.n_starts is not None:
        kw["n_starts"] = args.n_starts
    limits = via_limits(task)
    q_ref = (np.zeros((args.n, task.n_links)) if args.nominal is None else
             nominal_postures(args.n, task.n_links, args.seed, args.nominal, limits=limits))
    gen = solve_postures(task, X, seed=args.seed, polish=args.polish, q_ref=q_ref, **kw)
    t_gen = time.process_time() - c0
    st = gen["start_stats"]
    print(f"{args.task} seed {args.seed}: generator (n_starts {args.n_starts or 'default'}, polish "
          f"{args.polish}) {1e3 * t_gen / args.n:.2f} ms CPU per demo, solved "
          f"{int(gen['solved'].sum())}/{args.n}, passes {gen['passes']}, SNOPT re-solved "
          f"{st['snopt_polished']}, Drake check failed {st['drake_check_failed']}")
    c0 = time.process_time()
    best, n_ok = independent_best(task, X, q_ref, args.extra, args.seed, args.method, args.chunk,
                                  limits)
    t_ind = time.process_time() - c0
    g = gen["norms"]
    lower = best < g * (1 - args.rtol)
    gap = 1 - best[lower] / g[lower]
    print(f"independent ({args.method}): {args.extra} starts per demo, {t_ind:.1f} s CPU, "
          f"{100 * n_ok / (args.n * args.extra * (2 if args.method == 'both' else 1)):.1f} % of "
          "them ended at a local minimum (within the limits)")
    print(f"independent starts found a lower cost (|q - q_ref|^2) for {int(lower.sum())}/{args.n} demos "
          f"({100 * lower.mean():.2f} %)" + (
              f"; cost gaps {100 * (1 - (1 - gap) ** 2).min():.3f}-{100 * (1 - (1 - gap) ** 2).max():.3f} %"
              if lower.any() else ""))
    higher = g < best * (1 - args.rtol)
    print(f"generator lower than every independent start for {int(higher.sum())}/{args.n} demos")
    if lower.any():
        print(f"  rows {np.flatnonzero(lower)[:20].tolist()}")
    if args.reference is not None:
        q_old = np.load(args.reference)[: args.n]  # a longer set of the same seed: its first rows
        if q_old.shape != (args.n, task.n_links):
            raise SystemExit(f"--reference must hold ({args.n}, {task.n_links}) postures, got {q_old.shape}")
        if np.abs(task.residual(q_old, X)).max() > 1e-8:
            raise SystemExit("--reference postures do not meet this task's samples (other n or seed?)")
        g_old = np.linalg.norm(q_old - q_ref, axis=1)
        miss = best < g_old * (1 - args.rtol)
        print(f"reference: independent starts found a lower cost for {int(miss.sum())}/{args.n} demos"
              + (f" (cost gaps up to {100 * (1 - (best[miss] / g_old[miss]) ** 2).max():.3f} %), rows "
                 f"{np.flatnonzero(miss)[:20].tolist()}" if miss.any() else "")
              + f"; max |q_new - q_ref| {np.abs(gen['q_v'] - q_old).max():.2e}")


if __name__ == "__main__":
    main()
