"""Benchmark: reference full-trajectory optimisation vs the fast min-norm-posture demo generator.

In one process, BLAS pinned to one thread for both sides, on the same sampled tasks of both arms
(Task2, 7 links; Task1, 20 links; spatial-pose on the 7-DoF iiwa14 with joint limits):

* reference: :func:`taskmp_drake.trajopt.solve_full_trajectory` per task (IK seed included), in the
  formulations given by ``--reference`` (default ``whitened,kto``: whitened B-spline control points,
  and Drake's ``KinematicTrajectoryOptimization`` with the same cost and constraint; ``plain`` is
  the plain control-point program), all with SNOPT;
* fast: the whole fast path on the same X -- :func:`taskmp_drake.demos.generate_demos` without cache
  (every random start, every warm-start pass, the Drake polish, trajectories and ProMP weights), and
  :func:`taskmp_drake.demos.solve_postures` alone. The fast path is batched, so its per-demo time is
  the batch's wall time / N (median over ``--repeats`` runs).

Both sides get one untimed warm-up on other tasks. Wall and CPU (``time.process_time``) times are
printed because the machine may be shared. Prints per-demo median times, the speed ratio
reference/fast, and the per-demo cost ratio fast/ref against the lowest reference cost per demo
(<= 1 + 1e-6 means the fast demo is at least as good).

Run:  .venv/bin/python benchmarks/bench_demos.py [--n-task2 20] [--n-task1 5] [--n-spatial 10]
      [--seed 0]
"""

import argparse
import time

import numpy as np

from taskmp_drake import _threads  # noqa: F401  (pins BLAS on package import)
from taskmp_drake._threads import blas_info, pin_blas_threads


def _reference(task, X, **kwargs):
    from taskmp_drake.trajopt import solve_full_trajectory

    times, cpu, costs, res, ok = [], [], [], [], []
    for x in X:
        w0, c0 = time.perf_counter(), time.process_time()
        r = solve_full_trajectory(task, x, **kwargs)
        times.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        costs.append(r.cost)
        res.append(r.residual_norm)
        ok.append(r.success)
    return np.array(times), np.array(cpu), np.array(costs), np.array(res), np.array(ok)


def _fast(task, X, seed, repeats):
    from taskmp_drake import demos

    gen, gen_cpu, post, post_cpu = [], [], [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        ds = demos.generate_demos(task, len(X), seed, use_cache=False, progress=False, n_jobs=1)
        gen.append(time.perf_counter() - w0)
        gen_cpu.append(time.process_time() - c0)
        w0, c0 = time.perf_counter(), time.process_time()
        sol = demos.solve_postures(task, X, seed=seed)
        post.append(time.perf_counter() - w0)
        post_cpu.append(time.process_time() - c0)
    return ds, sol, *(np.array(a) for a in (gen, gen_cpu, post, post_cpu))


def _bench(name, n, seed, repeats, formulations):
    from taskmp_drake.demos import profile_cost
    from taskmp_drake.tasks import make_task

    task = make_task(name)
    X = task.sample(n, random_state=seed)
    print(f"\n== {name}: {task.n_links}-link arm, {n} tasks (seed {seed}) ==", flush=True)
    # warm-up of both sides (imports, solver loading) on other tasks, not timed
    X_warm = task.sample(2, random_state=seed + 1000)
    _reference(task, X_warm[:1])
    _fast(task, X_warm, seed, 1)

    refs = {}
    for form in formulations:
        t_r, cpu_r, c_r, r_r, ok_r = _reference(task, X, formulation=form)
        refs[form] = (t_r, cpu_r, c_r)
        print(
            f"reference ({form:8s}, SNOPT): per demo median {np.median(t_r) * 1e3:9.1f} ms wall, "
            f"{np.median(cpu_r) * 1e3:9.1f} ms CPU [wall min {t_r.min() * 1e3:.1f}, "
            f"max {t_r.max() * 1e3:.1f}]; success {ok_r.sum()}/{n}, max residual {r_r.max():.1e}",
            flush=True,
        )
    t_ref, cpu_ref, c_ref = refs[formulations[0]]
    for form in formulations[1:]:
        print(f"  cost {form} vs {formulations[0]}: max rel diff "
              f"{np.max(np.abs(refs[form][2] / c_ref - 1)):.1e}")
    ds, sol, t_gen, cpu_gen, t_post, cpu_post = _fast(task, X, seed, repeats)
    same_x = ds.X.shape == X.shape and np.array_equal(ds.X, X)
    fast_gen, fast_gen_cpu = np.median(t_gen) / n, np.median(cpu_gen) / n
    fast_post, fast_post_cpu = np.median(t_post) / n, np.median(cpu_post) / n
    print(
        f"fast generate_demos (whole path): {fast_gen * 1e3:9.3f} ms wall, "
        f"{fast_gen_cpu * 1e3:9.3f} ms CPU per demo (batch wall {np.round(t_gen, 3).tolist()} s); "
        f"same X: {same_x}"
    )
    print(
        f"fast solve_postures only:         {fast_post * 1e3:9.3f} ms wall, "
        f"{fast_post_cpu * 1e3:9.3f} ms CPU per demo; solved {int(sol['solved'].sum())}/{n}; "
        f"stages (s) {({k: round(v, 3) for k, v in sol['timings'].items()})}"
    )
    c_fast = profile_cost(task.via_time) * np.sum(sol["q_v"] ** 2, axis=1)
    if same_x:
        np.testing.assert_allclose(ds.costs, c_fast, rtol=1e-12)
    # every reference formulation is compared; the best reference cost per demo is the yardstick
    c_best = np.min([c for _, _, c in refs.values()], axis=0)
    ratio_cost = c_fast / c_best
    for form, (t_r, cpu_r, _) in refs.items():
        print(
            f"speed ratio reference ({form})/fast: whole path {np.median(t_r) / fast_gen:8.1f}x "
            f"wall, {np.median(cpu_r) / fast_gen_cpu:8.1f}x CPU; solve_postures only "
            f"{np.median(t_r) / fast_post:8.1f}x wall, {np.median(cpu_r) / fast_post_cpu:8.1f}x CPU"
        )
    print(
        f"cost ratio fast/ref: min {ratio_cost.min():.9f}, median {np.median(ratio_cost):.9f}, "
        f"max {ratio_cost.max():.9f}; fast <= ref*(1+1e-6) for "
        f"{int(np.sum(ratio_cost <= 1 + 1e-6))}/{n}; fast residual max {sol['residual'].max():.1e}"
    )
    limits = getattr(task, "joint_limits", None)
    if limits is not None:
        inside = np.all((ds.Q >= limits[0]) & (ds.Q <= limits[1]), axis=(1, 2))
        print(f"fast demonstrations within the joint limits along the whole motion: "
              f"{int(inside.sum())}/{len(inside)}")
    worse = np.flatnonzero(ratio_cost > 1 + 1e-6)
    if worse.size:
        print(f"  fast worse than reference on rows {worse.tolist()}: X = {X[worse].tolist()}")
    better = np.flatnonzero(ratio_cost < 1 - 1e-6)
    if better.size:
        print(
            f"  reference (IK seed) in a worse local minimum on {better.size} rows "
            f"{better.tolist()}, fast/ref {np.round(ratio_cost[better], 4).tolist()}"
        )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-task2", type=int, default=20, help="Task2 (7-link) tasks")
    parser.add_argument("--n-task1", type=int, default=5, help="Task1 (20-link) tasks")
    parser.add_argument("--n-spatial", type=int, default=10,
                        help="spatial-pose tasks (7-DoF iiwa14, joint limits)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the task samples and starts")
    parser.add_argument("--repeats", type=int, default=3, help="repeats of the fast path")
    parser.add_argument(
        "--reference",
        default="whitened,kto",
        help="comma-separated reference formulations: whitened, kto, plain (first = main)",
    )
    args = parser.parse_args(argv)
    formulations = [f.strip() for f in args.reference.split(",") if f.strip()]
    bad = [f for f in formulations if f not in ("whitened", "kto", "plain")]
    if bad or not formulations:
        parser.error(f"--reference takes whitened, kto, plain; got {args.reference!r}")
    pin_blas_threads(1)
    print(blas_info())
    from importlib.metadata import version

    print(f"drake {version('drake')}, one process, wall and CPU (process_time) per demo")
    for name, n in (("task2", args.n_task2), ("task1", args.n_task1),
                    ("spatial-pose", args.n_spatial)):
        if n > 0:
            _bench(name, n, args.seed, args.repeats, formulations)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
