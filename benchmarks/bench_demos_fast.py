"""Fast demonstration path against Drake's KinematicTrajectoryOptimization, batches 20 and 500.

In one process, BLAS pinned to one thread, for Task2 (7 links), Task1 (20 links) and spatial-pose
(iiwa14, joint limits):

* reference: :func:`taskmp_drake.trajopt.solve_full_trajectory` with ``formulation="kto"`` (Drake's
  ``KinematicTrajectoryOptimization``, SNOPT, IK seed included) on the first ``--n-kto`` task samples
  of the seed, one demo at a time (median per-demo wall and CPU time);
* fast: :func:`taskmp_drake.demos.generate_demos` on the same task object without cache (every
  random start, every warm-start pass, the Drake stage, trajectories and ProMP weights) at each
  batch size of ``--batches``, for every Drake stage of ``--polish``: the default ``certify``
  (the Drake-plant check of every demo, SNOPT only where the Newton-KKT certificate fails) beside
  ``snopt`` (SNOPT polish of every demo, then the check), ``verify`` (the check alone) and
  ``none``; per-demo time = batch time / N, the median of ``--repeats`` runs with the modes
  interleaved (after one warm-up run per task object, which builds the Drake plant of the check).
  Each row prints the per-stage times and how many demos SNOPT re-solved, and says when a mode's
  postures differ from the first mode's; the final table puts the modes side by side (CPU and
  wall ms per demo).

The samples of a seed are nested (``task.sample(n, seed)`` starts with ``task.sample(k, seed)``),
so the KTO demos are the first rows of every batch and their costs are compared: ``cost fast/KTO``
<= 1 + 1e-6 means the fast demo is at least as good. Prints per-stage times, the speed ratio
KTO/fast (wall and CPU) and the load average (the machine may be shared: CPU ratios are the
robust figure).

Run:  .venv/bin/python benchmarks/bench_demos_fast.py [--batches 20,500] [--tasks task2,task1,spatial-pose]
      [--n-kto 10,3,10] [--seed 0] [--polish certify,snopt,verify,none] [--repeats 3]
"""

import argparse
import os
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads


def _kto(task, X):
    from taskmp_drake.trajopt import solve_full_trajectory

    wall, cpu, cost = [], [], []
    for x in X:
        w0, c0 = time.perf_counter(), time.process_time()
        r = solve_full_trajectory(task, x, formulation="kto")
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        cost.append(r.cost if r.success else np.inf)
    return np.median(wall), np.median(cpu), np.array(cost)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="20,500")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", default="task2,task1,spatial-pose")
    parser.add_argument("--n-kto", default="10,3,10", help="KTO demos per task (comma list)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs per (batch, mode), interleaved; the median is printed")
    parser.add_argument("--polish", default="certify,snopt,verify,none",
                        help="Drake stages to time (comma list; the first is shown as the default)")
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.tasks import make_task

    names = args.tasks.split(",")
    n_kto = [int(v) for v in args.n_kto.split(",")]
    n_kto = (n_kto + n_kto[-1:] * len(names))[: len(names)]
    batches = [int(b) for b in args.batches.split(",")]
    polishes = args.polish.split(",")
    print(blas_info())
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    generate_demos("task2", 4, 99, use_cache=False, progress=False)  # warm-up (imports, SNOPT)
    rows = {}
    for name, k in zip(names, n_kto):
        task = make_task(name)
        _kto(task, task.sample(1, random_state=args.seed + 1000))  # warm-up
        X_kto = task.sample(k, random_state=args.seed)
        kto_wall, kto_cpu, kto_cost = _kto(task, X_kto)
        print(f"\n== {name} ({task.n_links} joints): KTO + SNOPT on {k} demos: "
              f"{1e3 * kto_wall:.1f} ms wall, {1e3 * kto_cpu:.1f} ms CPU per demo (median)", flush=True)
        # warm-up of this task object's fast path (the Drake plant of the check is built on first
        # use, once per task object; the named tasks of generate_demos("task2", ...) are cached)
        generate_demos(task, 4, args.seed + 1000, use_cache=False, progress=False, polish=polishes[0])
        for n in batches:
            times = {p: [] for p in polishes}
            last = {}
            for _ in range(args.repeats):  # the modes interleaved, so drifting load hits all alike
                for polish in polishes:
                    w0, c0 = time.perf_counter(), time.process_time()
                    last[polish] = generate_demos(task, n, args.seed, use_cache=False, progress=False,
                                                  polish=polish, n_jobs=1)
                    times[polish].append(((time.perf_counter() - w0) / n, (time.process_time() - c0) / n))
            for polish in polishes:
                ds = last[polish]
                wall, cpu = np.median(np.array(times[polish]), axis=0)
                if not np.array_equal(ds.X[:k], X_kto):
                    raise RuntimeError(f"{name}: the batch does not start with the KTO samples")
                ratio = ds.costs[:k] / kto_cost
                stages = ", ".join(f"{s} {1e3 * v / n:.3f}" for s, v in ds.metadata["timings"].items()
                                   if s not in ("total", "per_demo"))
                limits = getattr(task, "joint_limits", None)
                inside = ("" if limits is None else
                          f"; within joint limits {int(np.all((ds.Q >= limits[0]) & (ds.Q <= limits[1]), axis=(1, 2)).sum())}/{n}")
                print(f"  batch {n:4d}, polish {polish:7s}: {1e3 * wall:7.3f} ms wall, {1e3 * cpu:7.3f} ms "
                      f"CPU per demo (median of {args.repeats}); KTO/fast {kto_wall / wall:7.1f}x wall, "
                      f"{kto_cpu / cpu:7.1f}x CPU; cost fast/KTO max {ratio.max():.9f} "
                      f"(<= 1+1e-6: {int(np.sum(ratio <= 1 + 1e-6))}/{k}){inside}; "
                      f"load {os.getloadavg()[0]:.2f}", flush=True)
                ws = ds.metadata["warm_start"]
                print(f"    stages (ms/demo, last run): {stages}; passes {ws['passes']}; SNOPT re-solved "
                      f"{ws.get('snopt_polished', 0)}/{n}, Drake check failed {ws.get('drake_check_failed', 0)}")
                rows[name, n, polish] = (1e3 * cpu, 1e3 * wall, kto_cpu / cpu)
                if polish != polishes[0] and not np.array_equal(ds.q_v, last[polishes[0]].q_v):
                    dq = np.abs(ds.q_v - last[polishes[0]].q_v).max()
                    print(f"    postures differ from {polishes[0]}'s: max |dq| {dq:.2e}")
    print(f"\nsummary: ms per demo, CPU (wall) [KTO/fast CPU ratio]; {polishes[0]} is the default "
          f"path; load average at the end {os.getloadavg()[0]:.2f}")
    print(f"  {'task':13s} {'batch':>5s}  " + "  ".join(f"{p:>24s}" for p in polishes))
    for name in names:
        for n in batches:
            cells = ("{:7.3f} ({:7.3f}) [{:6.0f}x]".format(*rows[name, n, p][:3]) for p in polishes)
            print(f"  {name:13s} {n:5d}  " + "  ".join(f"{c:>24s}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
