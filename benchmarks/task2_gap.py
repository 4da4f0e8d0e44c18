"""Why the single TaskMP misses the thesis's Task2 number, in one table (a few minutes, 1 process).

The thesis (Sec. 6.1, Fig. 14) reports a Task2 test-cycle MSE of 2.78e-4 at K = 50 (train 3.21e-5)
without stating the task range. This script measures, for three Task2 boxes:

* the branch jump of the min-norm posture map x -> q_v: a scan along phi over the box (200 points)
  at a few (x, y); the map switches between two postures of equal norm exactly at phi = 0, for
  every x and y tested (|dq| = 3-6 rad), so a box whose phi range contains 0 has the jump inside;
* the single TaskMP's test-cycle MSE (Eq. 30-33, summed over x, y, phi, mean over points) with its
  own Gaussian gate, the best expert per point (oracle), a KNN gate over the training points'
  best-expert labels (k = 5, distance weights, standardised x), and the model's own top-3 experts
  checked by forward kinematics at the asked x (``VerifiedGate``), plus the share of the gated test
  MSE carried by the worst 3 of 100 test points and the basis floor (the demonstrations' own W);

mean over ``--seeds`` (each seed: its own 500 train / 100 test demonstrations and k-means seed).

Boxes: ``default`` x in [2, 5], y in [-2, 2], phi in [-pi/3, pi/3] (straddles the jump);
``half`` the same with phi in [0, pi/3]; ``reach`` x in [5, 6], y in [-1, 1], phi in [0, pi/3]
(nearer full reach, one side of the jump).

``--scale`` (default on) fits the TaskMP on standardised data: every column of x to unit variance
and w divided by one scalar sqrt(tr Cov(w) / dw), so ``reg_covar`` and ``ridge`` are relative to
the data's spread (the library's TaskMP adds reg_covar in the data's own units); predictions are
mapped back before the test cycle. ``--no-scale --reg-covar 3e-2`` is the absolute setting.

    python benchmarks/task2_gap.py                       # scaled, reg_covar 1e-2, K 10 50, seeds 0 1
    python benchmarks/task2_gap.py --no-scale --reg-covar 3e-2 --boxes default
"""

import argparse
import time
import warnings

import numpy as np

import taskmp_drake  # noqa: F401  (pins BLAS to one thread on import)
from taskmp_drake._threads import blas_info, pin_blas_threads
from taskmp_drake.demos import generate_demos, solve_postures
from taskmp_drake.evaluation import task_errors
from taskmp_drake.gates import (KNNGate, ProductOfGatingsGate, VerifiedGate, chosen_errors,
                                pair_errors)
from taskmp_drake.taskmp import TaskMP
from taskmp_drake.tasks import Task2

BOXES = {
    "default": None,
    "half": {"x": (2.0, 5.0), "y": (-2.0, 2.0), "phi": (0.0, np.pi / 3)},
    "reach": {"x": (5.0, 6.0), "y": (-1.0, 1.0), "phi": (0.0, np.pi / 3)},
}
THESIS = {"train": 3.21e-5, "test": 2.78e-4}


def jump_scan(task, n_lines=3, seed=0, n=200):
    """Largest posture step along phi over the box's phi range (n points) at random (x, y).

    The points are the midpoints of n equal cells, so phi = 0 itself (where the two branches tie
    and the solver may take either) is never one of them.

    Returns
    -------
    rows : list of (x, y, step size, phi before, phi after)
    """
    lo, hi = task.bounds()
    rng = np.random.RandomState(seed)
    rows = []
    for x, y in rng.uniform(lo[:2], hi[:2], size=(n_lines, 2)):
        phi = lo[2] + (hi[2] - lo[2]) * (np.arange(n) + 0.5) / n  # (n,) cell midpoints
        Xl = np.stack([np.full_like(phi, x), np.full_like(phi, y), phi], axis=1)  # (n, 3)
        q = solve_postures(task, Xl, seed=0)["q_v"]  # (n, 7)
        step = np.linalg.norm(np.diff(q, axis=0), axis=1)  # (n - 1,)
        j = int(np.argmax(step))
        rows.append((x, y, step[j], phi[j], phi[j + 1]))
    return rows


def run_cell(demos, K, reg_covar, ridge, scale, seed):
    """Fit one TaskMP on the first 500 demos, evaluate on the last 100; dict of mean errors."""
    task, basis = demos.task, demos.basis
    X, W, Xt, Wt = demos.X[:500], demos.W[:500], demos.X[500:], demos.W[500:]
    if scale:
        mx, sx = X.mean(axis=0), X.std(axis=0)  # (3,), (3,)
        mw, sw = W.mean(axis=0), np.sqrt(np.trace(np.cov(W.T)) / W.shape[1])  # (dw,), scalar
    else:
        mx, sx, mw, sw = 0.0, 1.0, 0.0, 1.0
    Xs, Ws, Xts = (X - mx) / sx, (W - mw) / sw, (Xt - mx) / sx

    def error_fn(Wp, Xc):  # (n, P, dw) scaled weights, (n, 3) scaled x -> (n, P, 3)
        return task_errors(task, basis, Wp * sw + mw, Xc * sx + mx)

    t0 = time.perf_counter()
    model = TaskMP(K, reg_covar=reg_covar, ridge=ridge, random_state=seed).fit(Xs, Ws)
    fit_s = time.perf_counter() - t0
    E_tr = pair_errors(model, Xs, error_fn=error_fn)  # (500, K)
    E_te = pair_errors(model, Xts, error_fn=error_fn)  # (100, K)
    gated = chosen_errors(E_te, model.predict_expert(Xts))  # (100,)
    knn = KNNGate(n_neighbors=5, weights="distance", standardize=True).fit(model, Xs, errors=E_tr)
    ver = VerifiedGate(ProductOfGatingsGate(), n_candidates=3, error_fn=error_fn).fit(model, Xs)
    worst = np.sort(gated)[::-1]
    return {
        "train_gate": chosen_errors(E_tr, model.predict_expert(Xs)).mean(),
        "test_gate": gated.mean(),
        "test_oracle": E_te.min(axis=1).mean(),
        "test_knn5": chosen_errors(E_te, knn.choose(Xts)).mean(),
        "test_verified3": chosen_errors(E_te, ver.choose(Xts)).mean(),
        "worst3_share": worst[:3].sum() / worst.sum(),
        "floor": task_errors(task, basis, Wt, Xt).sum(axis=1).mean(),
        "fit_s": fit_s,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--boxes", nargs="+", default=list(BOXES), choices=list(BOXES))
    parser.add_argument("--components", nargs="+", type=int, default=[10, 50])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--reg-covar", type=float, default=1e-2)
    parser.add_argument("--ridge", type=float, default=1e-6)
    parser.add_argument("--scale", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--n-basis", type=int, default=10)
    parser.add_argument("--cache-dir", default=None, help="demo cache (default: the library's)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    pin_blas_threads(1)  # the benchmark owns its process (importing the package pins nothing)
    print(blas_info())
    print(f"reg_covar {args.reg_covar:g} ({'relative: standardised data' if args.scale else 'absolute'}), "
          f"ridge {args.ridge:g}, n_basis {args.n_basis}, seeds {args.seeds}")
    print(f"thesis (Fig. 14): train {THESIS['train']:.2e}, test {THESIS['test']:.2e} at K = 50\n")
    t_start = time.perf_counter()
    for name in args.boxes:
        task = Task2(ranges=BOXES[name])
        print(f"== {name}: {task.ranges}")
        for x, y, step, p0, p1 in jump_scan(task):
            print(f"   posture jump |dq| = {step:.2f} rad between phi = {p0:+.5f} and {p1:+.5f} at "
                  f"(x, y) = ({x:.2f}, {y:+.2f})" if step > 0.3 else
                  f"   no jump along phi over the box at (x, y) = ({x:.2f}, {y:+.2f}) "
                  f"(largest step {step:.3f} rad between neighbouring phi)")
        demos = {s: generate_demos(task, 600, seed=s, n_basis=args.n_basis, progress=False,
                                   cache_dir=args.cache_dir) for s in args.seeds}
        cols = ["train_gate", "test_gate", "test_oracle", "test_knn5", "test_verified3",
                "worst3_share", "floor", "fit_s"]
        print("   | K | " + " | ".join(cols) + " |")
        for K in args.components:
            cells = [run_cell(demos[s], K, args.reg_covar, args.ridge, args.scale, s) for s in args.seeds]
            vals = [np.mean([c[k] for c in cells]) for k in cols]
            print(f"   | {K} | " + " | ".join(f"{v:.3g}" for v in vals) + " |", flush=True)
    print(f"\nwall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
