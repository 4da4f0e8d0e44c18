"""Demonstrations at the limit: the product path against a plain batched Gauss-Newton solve and KTO.

In one process, BLAS pinned to one thread, interleaved over ``--repeats`` runs (medians printed),
CPU seconds (``time.process_time``) beside wall seconds and the load average:

* **Task1** (20 links), batch ``--n`` (500): the product path
  ``generate_demos(task1, n, seed, use_cache=False)`` -- every random start, Gauss-Newton, the
  Newton-KKT solve with its second-order certificates, the warm-start passes, the Drake-plant check
  of every demo (SNOPT where a certificate fails), trajectories and ProMP weights -- against a
  plain batched Gauss-Newton min-norm solve of the same samples: ``--plain-starts`` (8) random
  starts per demo (the generator's ``start_postures``, no warm start), vectorised numpy over the
  whole batch x starts, no certificate, no Drake, the lowest-norm end point with
  ``max |r| <= 1e-9`` per demo. Two plain variants: ``gn60`` is ``global_check._gauss_newton``
  (60 iterations, no early stop: the definition the issue's ratios were measured with) and
  ``gn-stop`` the generator's own ``gauss_newton`` (rows leave once their step is below 1e-10 rad,
  ``--plain-iters`` iterations at most). A diagnostic row times the product path with the plain
  solve's start count (not the default; it shows what the certificates cost per start). The postures are compared per demo: the share where the
  plain solve found a worse minimum (cost ``|q|^2`` higher by more than 1e-6 relative), a lower
  one, none, and the largest ``|dq|`` where both agree.
* **spatial-pose** (iiwa14, joint limits): Drake's ``KinematicTrajectoryOptimization``
  (:func:`taskmp_drake.trajopt.solve_full_trajectory`, ``formulation="kto"``, SNOPT, IK seed
  included) on the first ``--n-kto`` samples, one at a time (median per demo), against
  ``generate_demos`` at every batch of ``--batches``, the two interleaved in every repeat (so
  both see the same load); KTO's time for a batch of N is N x its measured per-demo median
  (extrapolated from the ``--n-kto`` demos, never run on all N).

Run:  .venv/bin/python benchmarks/bench_demos_limit.py [--n 500] [--repeats 3] [--seed 0]
      [--batches 20,500] [--n-kto 10] [--tasks task1,spatial-pose]
"""

import argparse
import os
import sys
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def plain_min_norm(task, X, n_starts, seed, variant, iters):
    """The plain batched Gauss-Newton min-norm solve (module docstring): postures (N, n), NaN
    where no start reached ``max |r| <= 1e-9``."""
    from global_check import _gauss_newton
    from taskmp_drake.demos import gauss_newton, start_postures

    N, n = len(X), task.n_links
    S = start_postures(n, n_starts, seed)
    XX, Q0 = np.repeat(X, n_starts, axis=0), np.tile(S, (N, 1))
    R = np.zeros_like(Q0)
    if variant == "gn60":
        Q = _gauss_newton(task, XX, Q0, R, iters=60)
    else:
        Q = gauss_newton(task, XX, Q0, max_iter=iters, tol=1e-10)
    ok = np.abs(task.residual(Q, XX)).max(-1) <= 1e-9
    cost = np.where(ok, np.sum(Q**2, -1), np.inf).reshape(N, n_starts)
    best = cost.argmin(1)
    q = Q.reshape(N, n_starts, n)[np.arange(N), best]
    q[~np.isfinite(cost[np.arange(N), best])] = np.nan
    return q


def _task1(args):
    from taskmp_drake.demos import default_n_starts, generate_demos
    from taskmp_drake.tasks import make_task

    task = make_task("task1")
    X = task.sample(args.n, random_state=args.seed)
    generate_demos(task, 8, args.seed + 1000, use_cache=False, progress=False)  # warm-up
    variants = ("gn60", "gn-stop")
    for v in variants:
        plain_min_norm(task, X[:8], args.plain_starts, args.seed, v, args.plain_iters)
    times = {k: [] for k in ("product", "product-equal-starts") + variants}
    out = {}
    for _ in range(args.repeats):  # interleaved: drifting load hits every side alike
        out["product"], w, c = _timed(lambda: generate_demos(task, args.n, args.seed, use_cache=False,
                                                             progress=False, n_jobs=1))
        times["product"].append((w, c))
        # diagnostic only (not the default): the product path with the plain solve's start count
        out["product-equal-starts"], w, c = _timed(lambda: generate_demos(
            task, args.n, args.seed, use_cache=False, progress=False, n_jobs=1,
            n_starts=args.plain_starts))
        times["product-equal-starts"].append((w, c))
        for v in variants:
            out[v], w, c = _timed(lambda v=v: plain_min_norm(task, X, args.plain_starts, args.seed, v,
                                                             args.plain_iters))
            times[v].append((w, c))
    ds = out["product"]
    if not np.array_equal(ds.X, X):
        raise RuntimeError("the product path sampled other tasks than the plain solve")
    wp, cp = np.median(times["product"], axis=0)
    ws = ds.metadata["warm_start"]
    print(f"\n== task1, batch {args.n}, seed {args.seed}: product generate_demos {1e3 * cp / args.n:.3f} ms "
          f"CPU ({1e3 * wp / args.n:.3f} wall) per demo, median of {args.repeats}; solved "
          f"{int(ds.metadata.get('n_solved', len(ds)))}/{args.n}, SNOPT re-solved "
          f"{ws.get('snopt_polished', 0)}, Drake check failed {ws.get('drake_check_failed', 0)}")
    stages = ", ".join(f"{s} {1e3 * v / args.n:.3f}" for s, v in ds.metadata["timings"].items()
                       if s not in ("total", "per_demo"))
    print(f"   stages (ms/demo wall, last run): {stages}")
    c_prod = np.sum(ds.q_v**2, -1)
    we, ce = np.median(times["product-equal-starts"], axis=0)
    de = out["product-equal-starts"]
    c_eq = np.sum(de.q_v**2, -1)
    print(f"   diagnostic, product path with {args.plain_starts} starts (the default is "
          f"{default_n_starts(task)}): "
          f"{1e3 * ce / args.n:.3f} ms CPU ({1e3 * we / args.n:.3f} wall) per demo; higher cost than "
          f"the default's for {int(np.sum(c_eq > c_prod * (1 + 1e-6)))}/{args.n} demos")
    for v in variants:
        w, c = np.median(times[v], axis=0)
        q = out[v]
        found = np.all(np.isfinite(q), -1)
        c_pl = np.where(found, np.sum(np.nan_to_num(q)**2, -1), np.inf)
        worse = found & (c_pl > c_prod * (1 + 1e-6))
        lower = found & (c_pl < c_prod * (1 - 1e-6))
        same = found & ~worse & ~lower
        dq = np.abs(q[same] - ds.q_v[same]).max() if same.any() else np.nan
        print(f"   plain {v:7s} ({args.plain_starts} starts): {1e3 * c / args.n:.3f} ms CPU "
              f"({1e3 * w / args.n:.3f} wall) per demo; product/plain {cp / c:.2f}x CPU, "
              f"{wp / w:.2f}x wall (target <= 1.3x); plain minimum worse than the product's for "
              f"{100 * worse.mean():.1f} % of demos, lower for {100 * lower.mean():.1f} %, none for "
              f"{100 * (~found).mean():.1f} %; same minimum {int(same.sum())}/{args.n} "
              f"(max |dq| {dq:.1e})")
    print(f"   load average {os.getloadavg()[0]:.2f}")


def _spatial(args):
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.tasks import make_task
    from taskmp_drake.trajopt import solve_full_trajectory

    task = make_task("spatial-pose")
    solve_full_trajectory(task, task.sample(1, random_state=args.seed + 1000)[0], formulation="kto")
    generate_demos(task, 4, args.seed + 1000, use_cache=False, progress=False)  # warm-up
    X_kto = task.sample(args.n_kto, random_state=args.seed)
    batches = [int(b) for b in args.batches.split(",")]
    kto, fast, last = [], {n: [] for n in batches}, {}
    cost = np.full(args.n_kto, np.inf)
    for _ in range(args.repeats):  # KTO and the fast path interleaved: both see the same load
        for i, x in enumerate(X_kto):
            r, w, c = _timed(lambda x=x: solve_full_trajectory(task, x, formulation="kto"))
            kto.append((w, c))
            cost[i] = r.cost if r.success else np.inf
        for n in batches:
            last[n], w, c = _timed(lambda n=n: generate_demos(task, n, args.seed, use_cache=False,
                                                             progress=False, n_jobs=1))
            fast[n].append((w / n, c / n))
    kto_w, kto_c = np.median(kto, axis=0)
    print(f"\n== spatial-pose: KTO + SNOPT {1e3 * kto_c:.1f} ms CPU ({1e3 * kto_w:.1f} wall) per demo, "
          f"median over {args.n_kto} demos x {args.repeats} repeats (a batch of N costs N x this: "
          f"measured on {args.n_kto} demos, extrapolated to larger N)")
    for n in batches:
        w, c = np.median(fast[n], axis=0)
        k = min(n, args.n_kto)
        ratio = last[n].costs[:k] / cost[:k]
        ws = last[n].metadata["warm_start"]
        print(f"   batch {n:4d}: {1e3 * c:.3f} ms CPU ({1e3 * w:.3f} wall) per demo, median of "
              f"{args.repeats}; KTO/fast {kto_c / c:.1f}x CPU, {kto_w / w:.1f}x wall (target >= 100x); "
              f"cost fast/KTO max {ratio.max():.9f} on the first {k}; SNOPT re-solved "
              f"{ws.get('snopt_polished', 0)}/{n}, Drake check failed "
              f"{ws.get('drake_check_failed', 0)}; load {os.getloadavg()[0]:.2f}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500, help="Task1 batch")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--plain-starts", type=int, default=8)
    parser.add_argument("--plain-iters", type=int, default=60, help="gn-stop's iteration cap")
    parser.add_argument("--batches", default="20,500", help="spatial-pose batches")
    parser.add_argument("--n-kto", type=int, default=10)
    parser.add_argument("--tasks", default="task1,spatial-pose")
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    print(blas_info())
    print(f"load average at start: {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores")
    for name in args.tasks.split(","):
        {"task1": _task1, "spatial-pose": _spatial}[name](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
