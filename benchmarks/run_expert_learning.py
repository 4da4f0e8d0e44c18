"""Expert learning of the mixture product on Task1 (thesis Sec. 6.3, Fig. 17): learned vs initialisation.

Run: ``python benchmarks/run_expert_learning.py [--ks 2 3 4 5] [--solvers convex cholesky]
[--pca rank] [--max-iter 5] [--n-train 500 --n-test 100]``.

For every K (experts per set) and solver it fits ``ProductOfMixtures((K, K))`` on the Task1 training
demos (initialised, as the thesis did, from the split-mode naive product with a re-learned Gaussian
gating) and prints the test MSE of the task variable (y_11, y_ee) for the best pair (oracle,
Sec. 4.2) and for the Gaussian gating, of the learned model and of its initialisation; the EM
iterations, wall time per EM iteration, the objective before/after, and how each expert set's betas
depend on y_11 vs y_ee (``beta_dependence``: share of the x-scaled beta column norms, and the
gauge-free share of the within-set centred information matrices; the initialisation is exactly
(1, 0) / (0, 1) in both). BLAS is pinned to one thread (printed). Timings are wall times on whatever
else the machine runs: compare solvers within one run.
"""

import argparse
import json
import sys
import time
import warnings

import numpy as np

from taskmp_drake import ProductOfMixtures
from taskmp_drake._threads import blas_info, pin_blas_threads
from taskmp_drake.demos import generate_demos
from taskmp_drake.expert_mstep import solve_expert_mstep, sufficient_statistics
from taskmp_drake.gates import chosen_errors, pair_errors


def evaluate(model, Xte, task, basis):
    """(oracle MSE, own-Gaussian-gating MSE) of the task variable on the test points."""
    E = pair_errors(model, Xte, task, basis, criterion="task")  # (n, P)
    return float(E.min(axis=1).mean()), float(chosen_errors(E, model.predict_pair(Xte)).mean())


def compare_mstep(args, pca, mopts, Xtr, Wtr):
    """One M-step per solver at the same gamma (the E-step of the initialisation): time and l2."""
    print(f"{'K':>2} {'solver':>8} {'time [s]':>9} {'l2 before':>12} {'l2 after':>12}  status")
    for K in args.ks:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            init = ProductOfMixtures((K, K), max_iter=0, reg=args.reg, pca=pca,
                                     random_state=args.seed).fit(Xtr, Wtr)
        Z = init.project(Wtr)
        gamma = init.pair_responsibilities(Xtr, Wtr)
        stats = sufficient_statistics(Xtr, Z, gamma)
        for solver in args.solvers:
            t0 = time.perf_counter()
            _, info = solve_expert_mstep(Xtr, Z, gamma, init.experts_, solver=solver, reg=args.reg,
                                         stats=stats, **mopts)
            print(f"{K:>2} {solver:>8} {time.perf_counter() - t0:>9.2f} {info['l2_before']:>12.3f} "
                  f"{info['l2_after']:>12.3f}  {info['status']}", flush=True)
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[2, 3, 4, 5])
    parser.add_argument("--solvers", nargs="+", default=["convex"],
                        choices=["convex", "cholesky", "lbfgs", "lbfgs-fd"])
    parser.add_argument("--pca", default="rank", help="'rank', 'none' or an int")
    parser.add_argument("--max-iter", type=int, default=5, help="EM iterations")
    parser.add_argument("--tol", type=float, default=1e-4)
    parser.add_argument("--reg", type=float, default=1e-6)
    parser.add_argument("--n-train", type=int, default=500)
    parser.add_argument("--n-test", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="demo seed (train = first n-train)")
    parser.add_argument("--mstep-options", default="{}", help="JSON dict for solve_expert_mstep")
    parser.add_argument("--compare-mstep", action="store_true",
                        help="instead of EM: one expert M-step per solver at the initialisation's gamma")
    args = parser.parse_args(argv)
    pca = None if args.pca == "none" else (args.pca if args.pca == "rank" else int(args.pca))
    mopts = json.loads(args.mstep_options)

    print("command:", " ".join([sys.executable.rsplit("/", 1)[-1], *sys.argv]))
    pin_blas_threads(1)  # the benchmark owns its process (importing the package pins nothing)
    print(blas_info())
    ds = generate_demos("task1", args.n_train + args.n_test, seed=args.seed, progress=False)
    task, basis = ds.task, ds.basis
    Xtr, Wtr = ds.X[: args.n_train], ds.W[: args.n_train]
    Xte = ds.X[args.n_train:]
    print(f"Task1: {args.n_train} train / {args.n_test} test, dw = {Wtr.shape[1]}, pca = {pca!r}, "
          f"max_iter = {args.max_iter}, reg = {args.reg}, mstep options {mopts}")
    if args.compare_mstep:
        return compare_mstep(args, pca, mopts, Xtr, Wtr)
    head = (f"{'K':>2} {'solver':>8} {'dim':>4} {'recon':>8} {'it':>3} {'s/iter':>7} "
            f"{'L init':>9} {'L end':>9} {'orac init':>9} {'orac lrn':>9} {'gate init':>9} "
            f"{'gate lrn':>9} {'acc':>4}  beta share set1 (y11,yee) | set2, gauge-free info share")
    print(head)
    rows = []
    for K in args.ks:
        for solver in args.solvers:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = ProductOfMixtures((K, K), solver=solver, max_iter=args.max_iter, tol=args.tol,
                                          reg=args.reg, pca=pca, mstep_options=mopts,
                                          random_state=args.seed).fit(Xtr, Wtr)
            total = time.perf_counter() - t0
            init = model.initialization()
            o_i, g_i = evaluate(init, Xte, task, basis)
            o_l, g_l = evaluate(model, Xte, task, basis)
            per_iter = float(np.mean(model.iteration_times_)) if model.n_iter_ else float("nan")
            acc = sum(bool(r["accepted"]) for r in model.mstep_history_)
            dep = model.beta_dependence()
            share, ishare = dep["share"], dep["info_share"]
            print(f"{K:>2} {solver:>8} {model.n_dims_:>4} {model.pca_reconstruction_error_:>8.1e} "
                  f"{model.n_iter_:>3} {per_iter:>7.2f} {model.log_likelihood_history_[0]:>9.3f} "
                  f"{model.lower_bound_:>9.3f} {o_i:>9.4f} {o_l:>9.4f} {g_i:>9.4f} {g_l:>9.4f} "
                  f"{acc:>2}/{model.n_iter_:<1}  ({share[0][0]:.3f}, {share[0][1]:.3f}) | "
                  f"({share[1][0]:.3f}, {share[1][1]:.3f})  info ({ishare[0][0]:.2f}, {ishare[0][1]:.2f}) | "
                  f"({ishare[1][0]:.2f}, {ishare[1][1]:.2f})  [{total:.0f} s total]", flush=True)
            rows.append(dict(K=K, solver=solver, oracle_init=o_i, oracle_learned=o_l, gated_init=g_i,
                             gated_learned=g_l, s_per_iter=per_iter, n_iter=model.n_iter_,
                             history=model.log_likelihood_history_.tolist(),
                             share1=share[0].tolist(), share2=share[1].tolist(),
                             info_share1=ishare[0].tolist(), info_share2=ishare[1].tolist()))
    print("json:", json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
