"""Fast demonstration path alone: per-demo time of every stage, both arms (BLAS pinned to 1 thread).

Runs :func:`taskmp_drake.demos.generate_demos` (no cache, n_jobs=1) for Task2 (7-link) and Task1
(20-link) and prints the per-demo wall time of the whole path and of its stages (random starts,
warm-start passes, Drake polish), the fraction of demos the warm-start passes improved, and the
correlation of y_11 and y_ee for Task1. The reference solver is timed against this path in
``benchmarks/bench_demos.py``; this script only breaks the fast path down.

Run:  .venv/bin/python benchmarks/bench_demos_fast.py [--n 500] [--seed 0] [--polish snopt]
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--polish", default="snopt", choices=["snopt", "verify", "none"])
    parser.add_argument("--tasks", default="task2,task1")
    args = parser.parse_args()
    pin_blas_threads(1)
    from taskmp_drake.demos import generate_demos

    print(blas_info())
    generate_demos("task2", 4, 99, use_cache=False, progress=False, polish=args.polish)  # warm-up
    for name in args.tasks.split(","):
        t0, c0 = time.perf_counter(), time.process_time()
        ds = generate_demos(name, args.n, args.seed, use_cache=False, progress=False,
                            polish=args.polish, n_jobs=1)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        t = ds.metadata["timings"]
        ws = ds.metadata["warm_start"]
        stages = ", ".join(f"{k} {1e3 * v / args.n:.3f}" for k, v in t.items()
                           if k not in ("total", "per_demo"))
        print(f"{name} ({ds.metadata['arm']['n_links']} links), n = {args.n}, polish = {args.polish}: "
              f"{1e3 * wall / args.n:.3f} ms/demo wall, {1e3 * cpu / args.n:.3f} ms/demo CPU")
        print(f"  stages (ms/demo): {stages}")
        print(f"  warm-start passes improved {100 * ws['improved_fraction']:.1f} % of demos "
              f"(per pass {ws['passes']}); polish changed {100 * ws['polish_changed_fraction']:.1f} %; "
              f"replaced failures {ds.metadata['failures']['n_replaced']}")
        if name == "task1":
            rho = np.corrcoef(ds.X.T)[0, 1]
            print(f"  correlation(y_11, y_ee) = {rho:+.4f}; std = {ds.X.std(axis=0).round(3).tolist()}")


if __name__ == "__main__":
    main()
