"""Single TaskMP and products on the spatial iiwa14 task: does position x orientation combine?

Demonstrations of ``spatial-pose`` (the ``ee`` position and orientation at t_v) and of its two
sub-tasks ``spatial-position`` and ``spatial-orientation`` (each leaves the other free), from the
demonstration cache. Models: every TaskMP is ``TaskMP(standardize=True, reg_covar=3e-2,
ridge=1e-6)`` as in the studies.

* single: one TaskMP on n ``spatial-pose`` demos, its own Gaussian gating;
* split: the product of a position and an orientation TaskMP, both fitted on the same n pose
  demos, each on its own three columns (``ProductTaskMP.fit_split``);
* independent: the same product, the position factor fitted on n ``spatial-position`` demos and
  the orientation factor on n ``spatial-orientation`` demos (no pose demo is read to train);
* gates of the products: the product of the factors' gatings (Eq. 42) and the best-pair oracle.

Errors on test ``spatial-pose`` points through the test cycle (posture at t_v from the predicted
weights, forward kinematics): position MSE (m^2, summed over x, y, z) and orientation MSE
(rad^2, summed over the rotation vector), mean over points, median over trials printed beside
the mean.

The registry path of the split product is the combination study (``taskmp study combination
--tasks spatial-pose``: every registered gate, selection on validation data, per-sub-task errors,
tables rebuilt from results.csv); this script stays for the independent product, which the
composition study does not run on ``spatial-pose`` yet.

Run:  .venv/bin/python benchmarks/spatial_study.py [--n 500] [--n-test 100] [--trials 3]
      [--k-single 5,10,20] [--k-product 3,5] [--quick]
"""

import argparse
import time

import numpy as np

from taskmp_drake._threads import blas_info, pin_blas_threads

MODEL = {"standardize": True, "reg_covar": 3e-2, "ridge": 1e-6}


def _errors(task, basis, W, X):
    from taskmp_drake.evaluation import evaluate

    _, te, _ = evaluate(task, basis, W, X)
    return te[..., :3].sum(-1), te[..., 3:].sum(-1)  # position, orientation per point (or pair)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--n-test", type=int, default=100)
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--k-single", default="5,10,20")
    parser.add_argument("--k-product", default="3,5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="n 200, 1 trial, K 5 / 3")
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.trials, args.k_single, args.k_product = 200, 1, "5", "3"
    pin_blas_threads(1)
    from taskmp_drake import gates as G
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.taskmp import TaskMP
    from taskmp_drake.tasks import make_task

    print(blas_info())
    t_start = time.perf_counter()
    task = make_task("spatial-pose")
    test = generate_demos(task, args.n_test, 9000 + args.seed, progress=False)
    basis = test.basis
    rows = []
    for trial in range(args.trials):
        s = 1000 * args.seed + 10 * trial
        pose = generate_demos(task, args.n, s + 1, progress=False)
        pos = generate_demos("spatial-position", args.n, s + 2, progress=False)
        ori = generate_demos("spatial-orientation", args.n, s + 3, progress=False)
        for K in [int(k) for k in args.k_single.split(",")]:
            m = TaskMP(n_components=K, random_state=s, **MODEL).fit(pose.X, pose.W)
            ep, eo = _errors(task, basis, m.predict(test.X), test.X)
            rows.append(("single", "gating", K, trial, ep.mean(), eo.mean()))
        for K in [int(k) for k in args.k_product.split(",")]:
            split = ProductTaskMP.fit_split(pose.X, pose.W, n_components=[K, K],
                                            split=[[0, 1, 2], [3, 4, 5]], random_state=s, **MODEL)
            indep = ProductTaskMP.fit_independent((pos.X, pos.W), (ori.X, ori.W),
                                                  n_components=[K, K], random_state=s, **MODEL)
            for mode, prod in (("split", split), ("independent", indep)):
                pg = G.ProductOfGatingsGate().fit(prod)
                ep, eo = _errors(task, basis, prod.predict(test.X, pg), test.X)
                rows.append((mode, "product-of-gatings", K, trial, ep.mean(), eo.mean()))
                oracle = G.OracleGate(task, basis, criterion="constraint").fit(prod)
                ep, eo = _errors(task, basis, prod.predict(test.X, oracle), test.X)
                rows.append((mode, "best-pair", K, trial, ep.mean(), eo.mean()))
    print(f"spatial-pose on the iiwa14: n = {args.n} demos per primitive, {args.n_test} test "
          f"points, {args.trials} trial(s); test MSE, mean [median] over trials")
    print(f"{'mode':12s} {'gate':20s} {'K':>3s} {'position (m^2)':>24s} {'orientation (rad^2)':>24s}")
    keys = sorted({r[:3] for r in rows}, key=lambda k: (["single", "split", "independent"].index(k[0]), k[1], k[2]))
    for key in keys:
        sel = np.array([r[4:] for r in rows if r[:3] == key])
        mean, med = sel.mean(0), np.median(sel, 0)
        print(f"{key[0]:12s} {key[1]:20s} {key[2]:>3d} {mean[0]:>12.3e} [{med[0]:.2e}] "
              f"{mean[1]:>12.3e} [{med[1]:.2e}]")
    print(f"wall time {time.perf_counter() - t_start:.1f} s (includes demonstrations not cached yet)")


if __name__ == "__main__":
    main()
