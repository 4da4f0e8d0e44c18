"""Do fewer random starts still find the global optimum? The generator at several start counts
on held-out seeds, against the same generator with many starts and independent starts.

For every seed of ``--seeds`` it samples ``--n`` task variables (``task.sample(n, seed)``, the
batch of a study's demonstration set), solves them with ``solve_postures`` (default Drake stage
``certify``, warm-start passes as in the package) once per start count of ``--n-starts`` and once
with ``--reference-starts`` starts, and solves each demo again from ``--extra`` independent
random starts (``global_check.independent_best``, ``--method``, 0 = none). The reference cost of
a demo is the lowest of all of these. Per start count it prints the CPU ms per demo, how many
demos end above the largest start count of ``--n-starts`` and above the reference (relative
``--rtol`` on the norm), and by how much in cost ``|q|^2`` (relative excess
``(c - c_ref) / c_ref``, largest and mean over the misses, and the mean over all demos).

Held-out seeds: the studies draw seeds ``1000 s + 3 t + k`` (k = 1, 2, 3), the composition study
``100000 + 1000 s + 20 t + k`` (k = 1..8) and blending above ``10**6``, so multiples of 1000
below 10**5 (the default 7000, 8000, 9000) are no study's data.

Run:  .venv/bin/python benchmarks/start_count_check.py --task task1 --n 500 --n-starts 8 16 \\
          --reference-starts 64 --extra 64 --method gn --seeds 7000 8000 9000
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads


def _excess(cost, ref):
    """Relative cost excess ``(cost - ref) / ref`` (0 where ref is 0)."""
    return np.where(ref > 0, (cost - ref) / np.where(ref > 0, ref, 1.0), 0.0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="task1")
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[7000, 8000, 9000])
    parser.add_argument("--n-starts", type=int, nargs="+", default=[8, 16])
    parser.add_argument("--reference-starts", type=int, default=64)
    parser.add_argument("--extra", type=int, default=64, help="independent starts per demo")
    parser.add_argument("--method", choices=["newton", "gn", "both"], default="gn")
    parser.add_argument("--polish", default="certify", choices=["certify", "snopt", "verify", "none"])
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--chunk", type=int, default=25)
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    from global_check import independent_best

    from taskmp_drake.demos import solve_postures, via_limits
    from taskmp_drake.tasks import make_task

    print(blas_info())
    task = make_task(args.task)
    limits = via_limits(task)
    counts = list(dict.fromkeys(args.n_starts + [args.reference_starts]))
    top = max(args.n_starts)
    solve_postures(task, task.sample(4, random_state=1), seed=1, polish=args.polish)  # warm-up
    total = {k: {"miss_top": 0, "miss_ref": 0, "worst": 0.0, "excess_sum": 0.0, "cpu": 0.0,
                 "unsolved": 0} for k in counts}
    for seed in args.seeds:
        X = task.sample(args.n, random_state=seed)
        cost, solved = {}, {}
        for k in counts:
            c0 = time.process_time()
            gen = solve_postures(task, X, seed=seed, n_starts=k, polish=args.polish)
            total[k]["cpu"] += time.process_time() - c0
            cost[k], solved[k] = gen["norms"] ** 2, gen["solved"]
            total[k]["unsolved"] += int((~gen["solved"]).sum())
        ref = np.min([np.where(solved[k], cost[k], np.inf) for k in counts], axis=0)
        if args.extra:
            c0 = time.process_time()
            best, _ = independent_best(task, X, np.zeros((args.n, task.n_links)), args.extra,
                                       seed, args.method, args.chunk, limits)
            t_ind = time.process_time() - c0
            n_ind = int(np.sum(best ** 2 < ref * (1 - args.rtol) ** 2))
            ref = np.minimum(ref, best ** 2)
            print(f"seed {seed}: independent {args.extra} starts ({args.method}) {t_ind:.1f} s CPU, "
                  f"lower than every generator run for {n_ind}/{args.n} demos")
        tol = (1 + args.rtol) ** 2
        for k in counts:
            miss_top = solved[k] & (cost[k] > cost[top] * tol)
            miss_ref = solved[k] & (cost[k] > ref * tol)
            ex = _excess(cost[k], ref)
            t = total[k]
            t["miss_top"] += int(miss_top.sum())
            t["miss_ref"] += int(miss_ref.sum())
            t["worst"] = max(t["worst"], float(ex[miss_ref].max()) if miss_ref.any() else 0.0)
            t["excess_sum"] += float(ex[solved[k]].sum())
            print(f"seed {seed} n_starts {k:3d}: above {top} starts {int(miss_top.sum())}/{args.n}, "
                  f"above the reference {int(miss_ref.sum())}/{args.n}"
                  + (f" (cost excess max {100 * ex[miss_ref].max():.3f} %, mean over misses "
                     f"{100 * ex[miss_ref].mean():.3f} %; rows {np.flatnonzero(miss_ref)[:10].tolist()})"
                     if miss_ref.any() else "")
                  + f"; unsolved {int((~solved[k]).sum())}")
    n_all = args.n * len(args.seeds)
    print(f"\n{args.task}, {len(args.seeds)} seeds x {args.n} demos ({n_all}), polish {args.polish}; "
          f"reference: best of {counts} starts" + (f" and {args.extra} independent ({args.method})"
                                                   if args.extra else ""))
    for k in counts:
        t = total[k]
        print(f"  n_starts {k:3d}: {1e3 * t['cpu'] / n_all:.2f} ms CPU / demo; above {top} starts "
              f"{t['miss_top']}/{n_all} ({100 * t['miss_top'] / n_all:.2f} %); above the reference "
              f"{t['miss_ref']}/{n_all} ({100 * t['miss_ref'] / n_all:.2f} %), worst cost excess "
              f"{100 * t['worst']:.3f} %, mean excess over all demos "
              f"{100 * t['excess_sum'] / n_all:.4f} %; unsolved {t['unsolved']}")


if __name__ == "__main__":
    main()
