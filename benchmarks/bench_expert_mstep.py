"""Benchmark of one expert M-step (thesis Sec. 5) on Task1 demonstrations: convex vs Cholesky form.

Cases: exactly the start of the expert-learning study's first M-step: its trial-0 training set (500
Task1 demonstrations, the study's seeds), its naive product (``study.expert_learning._fit``: split-
mode TaskMPs with the re-learned Gaussian gate, ``max_iter=0``, the study's model options) at the
prior the study chooses (``study_prior``: the study's own validation selection, run here, or read
from a run's ``selection.json`` with ``--selection``; ``--reg-covar`` fixes it), the pair
responsibilities as gamma, weights projected by PCA to 10 directions and to the data's numerical
rank (lossless), 3 x 3 and 5 x 5 pairs; then the same cases at the older prior 3e-2 (skip with
``--no-old-cases``). On each case, in one process with BLAS pinned to one thread:

* ``convex newton``   -- the default convex M-step: structured Newton barrier method in numpy;
* ``convex drake``    -- the same problem as a Drake MathematicalProgram (log-det cost, Schur LMIs),
  Clarabel (only up to p = ``--drake-max-p``; at the rank it takes tens of seconds);
* ``cvxpy``           -- the independent cvxpy formulation, Clarabel (``--cvxpy-max-p`` likewise);
* ``cholesky best/S`` -- the thesis's Eq. 56 form with SNOPT from S starts (the naive product and
  S - 1 random perturbations of it), ``--snopt-iter`` major iterations each; best l2 and mean time.

The run ends with one summary line per case (the issue's table): Newton status, convex l2, CPU s
per M-step, the Cholesky best of S starts, Drake vs cvxpy.

"s/M-step" is wall time, "cpu s" the process CPU time of the same call (less sensitive to other
load on a shared machine). Every l2 is the regularised objective evaluated by ``expert_objective``
on the returned parameters (not the solver's own number), so rows are comparable; "rel to newton"
is |l2 - l2_newton| / |l2|, and the last lines of each case give Drake vs cvxpy and the gain over
the Cholesky form. Compare rows of one run.

``--gate-diagnosis`` instead runs expert learning (K x K pairs, PCA 10, 10 EM iterations, the
study's model options; 500 training / 100 test demonstrations) with both solvers and prints why the
model's own gating chooses worse pairs than the best one: test-cycle MSE of the best pair, of the
own gate, of the pair the posterior p(k | x, w) prefers on the training data (the labels the gate
is fitted to), and of the own gate with the broadest pair (largest covariance eigenvalue) removed.

Run:  python benchmarks/bench_expert_mstep.py [--cases 10:3 10:5 rank:3 rank:5] [--starts 3]
                                             [--selection RUN/selection.json | --reg-covar 1e-4]
      python benchmarks/bench_expert_mstep.py --gate-diagnosis [--gate-k 3]
"""

import argparse
import sys
import time
import warnings

import numpy as np

from taskmp_drake import ProductOfMixtures
from taskmp_drake._threads import blas_info, pin_blas_threads
from taskmp_drake.demos import generate_demos
from taskmp_drake.expert_mstep import (
    ExpertParams,
    convex_mstep_cvxpy,
    expert_objective,
    solve_expert_mstep,
    sufficient_statistics,
)
from taskmp_drake.tasks import make_task

#: the expert-learning study's model options (standardised initial TaskMPs); used by --gate-diagnosis
STUDY_INIT = {"ridge": 1e-6, "standardize": True, "tol": 1e-5}
#: the relative prior of the older benchmark cases (kept: ``--reg-covar 3e-2``)
OLD_REG_COVAR = 3e-2
STUDY_REG_COVAR = OLD_REG_COVAR  # --gate-diagnosis


def study_prior(pca, selection=None, _memo={}):
    """(reg_covar, source): Task1's prior as the expert-learning study chooses it at ``pca``.

    ``selection``: a run's ``selection.json`` (the study's own choice, read back); None: the
    study's selection is run here (its full-preset cells at this ``pca`` on validation data, its
    rule), once per ``pca``.
    """
    import json
    from pathlib import Path

    from taskmp_drake.study import expert_learning as EL, selection as S
    from taskmp_drake.study.config import build

    if selection is not None:
        chosen = json.loads(Path(selection).read_text())["chosen"]["reg_covar"]["task1"]
        return float(chosen), f"read from {selection}"
    if pca in _memo:
        return _memo[pca]
    cfg = build(EL.Config, pca=pca)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = [{**c, **r} for c in EL.selection_cells(cfg) for r in EL.selection_cell(c)]
    chosen, _ = S.choose(cfg, EL.CHOICES, [r for r in rows if r["split"] == "validation"])
    _memo[pca] = float(chosen["reg_covar"]["task1"]), (
        f"the study's selection (full preset at pca={pca!r}: {cfg.trials} trials, K = "
        f"{cfg.selection_components}, grid {cfg.reg_covar_grid})")
    return _memo[pca]


def build_case(pca, K, reg_covar, reg):
    """The study's naive product of trial 0 (its data, seeds and model options), model-coordinate
    weights, gamma and statistics: the start of the study's first expert M-step."""
    from taskmp_drake.study import expert_learning as EL
    from taskmp_drake.study.config import build
    from taskmp_drake.study.data import cell_data

    cfg = build(EL.Config, components=[K], trials=1, pca=pca, solvers=["convex"],
                reg_covar=reg_covar)
    p = next(c for c in EL.cells(cfg, {"reg_covar": {"task1": reg_covar}})
             if c["model_kind"] == "naive")
    _, X, W = cell_data(p, ("train",))
    init = EL._fit(p, "naive", X, W)[0]
    if init.reg != reg:
        raise ValueError(f"the study's expert regulariser is {init.reg:g}, not --reg {reg:g}")
    Z = init.project(W)
    gamma = init.pair_responsibilities(X, W)
    return init, Z, gamma, sufficient_statistics(X, Z, gamma)


def perturbed(params, rng, scale=0.1):
    """A random start near ``params``: betas and covariances perturbed by ~``scale`` relative."""
    out = []
    for beta, cov in ((params.betas1, params.covs1), (params.betas2, params.covs2)):
        b = beta + scale * rng.normal(size=beta.shape) * np.abs(beta).mean()
        a = rng.normal(size=cov.shape) * np.sqrt(scale / cov.shape[-1])
        factor = np.eye(cov.shape[-1]) + a
        out += [b, factor @ cov @ np.swapaxes(factor, -1, -2)]
    return ExpertParams(*out)


def timed(fn):
    """(result, wall seconds); the process CPU seconds of the call are kept in ``timed.cpu``."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    timed.cpu = time.process_time() - c0
    return out, time.perf_counter() - t0


def run_case(pca, K, reg_covar, args):
    init, Z, gamma, stats = build_case(pca, K, reg_covar, args.reg)
    p = Z.shape[1]
    start = init.experts_
    print(f"\n== Task1, {len(Z)} demos (study trial 0), reg_covar {reg_covar:g}, pca={pca!r} (p = {p}), "
          f"{K} x {K} pairs, reg = {args.reg:g}; "
          f"start l2 = {expert_objective(start, stats, args.reg):.4f}", flush=True)
    print(f"{'solver':28s} {'status':44s} {'l2':>14s} {'s/M-step':>9s} {'cpu s':>8s} {'rel to newton':>14s}")
    rows = {}

    def show(key, name, status, l2, sec, cpu=None):
        cpu = timed.cpu if cpu is None else cpu
        ref = rows.get("newton", (None, l2))[1]
        rel = abs(l2 - ref) / abs(l2) if np.isfinite(l2) else np.inf
        print(f"{name:28s} {status[:44]:44s} {l2:14.6f} {sec:9.2f} {cpu:8.2f} {rel:14.2e}", flush=True)
        rows[key] = (status, l2)

    (_, info), sec = timed(lambda: solve_expert_mstep(None, None, None, start, solver="convex",
                                                      reg=args.reg, stats=stats))
    show("newton", "convex newton", info["status"], info["l2_after"], sec)
    rows["newton_cpu"] = ("", timed.cpu)
    if p <= args.drake_max_p:
        (_, info), sec = timed(lambda: solve_expert_mstep(None, None, None, start, solver="convex",
                                                          reg=args.reg, stats=stats, backend="clarabel"))
        l2 = info["l2_after"] if info["accepted"] else info.get("l2_candidate", -np.inf)
        show("drake", "convex drake (Clarabel)", info["status"], l2, sec)
    else:
        print(f"{'convex drake (Clarabel)':28s} skipped (p > --drake-max-p {args.drake_max_p})")
    if p <= args.cvxpy_max_p:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate"
                (params, l2, status), sec = timed(lambda: convex_mstep_cvxpy(stats, reg=args.reg))
        except RuntimeError as exc:  # cvxpy reports a failed solve
            status, l2, sec, timed.cpu = str(exc), -np.inf, np.nan, np.nan
        show("cvxpy", "cvxpy (Clarabel)", status, l2, sec)
    else:
        print(f"{'cvxpy (Clarabel)':28s} skipped (p > --cvxpy-max-p {args.cvxpy_max_p})")
    rng = np.random.default_rng(0)
    if args.convex_only:
        return rows
    best, times, cpus, statuses = -np.inf, [], [], []
    for s in range(args.starts):
        s0 = start if s == 0 else perturbed(start, rng)
        (_, info), sec = timed(lambda: solve_expert_mstep(None, None, None, s0, solver="cholesky",
                                                          reg=args.reg, stats=stats,
                                                          max_iter=args.snopt_iter))
        times.append(sec)
        cpus.append(timed.cpu)
        statuses.append(info["status"].split(":")[-1].strip())
        best = max(best, info["l2_after"])
    show("cholesky", f"cholesky best/{args.starts}", ", ".join(sorted(set(statuses))), best,
         float(np.mean(times)), float(np.mean(cpus)))
    if "drake" in rows and "cvxpy" in rows:
        a, b = rows["drake"][1], rows["cvxpy"][1]
        print(f"Drake vs cvxpy: |l2 difference| / |l2| = {abs(a - b) / abs(b):.2e}")
    print(f"convex newton - cholesky best = {rows['newton'][1] - best:.4f}")
    return rows


def gate_diagnosis(K, pca=10, em_iter=10):
    """Own gating vs best pair after expert learning (see module docstring)."""
    from taskmp_drake.evaluation import evaluate

    task = make_task("task1")
    train = generate_demos(task, 500, seed=0, progress=False)
    test = generate_demos(task, 100, seed=1, progress=False)
    print(f"\n== gate diagnosis: Task1, {K} x {K} pairs, pca={pca}, {em_iter} EM iterations "
          "(test-cycle MSE, sum over task dimensions)")
    print(f"{'solver':9s} {'objective':>9s} {'split':6s} {'best pair':>10s} {'own gate':>9s} "
          f"{'posterior':>10s} {'broad pair':>10s} {'gated to it':>11s} {'gate w/o it':>11s}")
    for solver in ("convex", "cholesky"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = ProductOfMixtures((K, K), solver=solver, max_iter=em_iter, reg=1e-6,
                                  reg_covar=STUDY_REG_COVAR, wishart_scale=STUDY_REG_COVAR, pca=pca,
                                  init_kwargs=STUDY_INIT, random_state=0,
                                  mstep_options={"max_iter": 5} if solver == "cholesky" else None
                                  ).fit(train.X, train.W)
        broad = int(np.argmax(np.linalg.eigvalsh(m.pair_covariances_)[:, -1] * (m.weights_ > 0)))
        for split, ds in (("train", train), ("test", test)):
            means = m.expert_means(ds.X)  # (n, P, dw)
            # (n, P): task error of every pair's mean at every point
            errs = np.stack([evaluate(task, train.basis, means[:, k], ds.X)[1].sum(axis=1)
                             for k in range(m.n_experts)], axis=1)
            idx = np.arange(len(ds.X))
            log_gate = m.log_gating_proba(ds.X)
            own = log_gate.argmax(axis=1)
            log_gate[:, broad] = -np.inf
            without = log_gate.argmax(axis=1)
            post = (m.pair_responsibilities(ds.X, ds.W).reshape(len(ds.X), -1).argmax(axis=1)
                    if split == "train" else None)
            post_mse = f"{errs[idx, post].mean():10.4f}" if post is not None else f"{'':10s}"
            print(f"{solver:9s} {m.log_likelihood_history_[-1]:9.3f} {split:6s} {errs.min(axis=1).mean():10.4f} "
                  f"{errs[idx, own].mean():9.4f} {post_mse} {broad:10d} {np.mean(own == broad):11.2f} "
                  f"{errs[idx, without].mean():11.4f}")
        var = np.linalg.eigvalsh(m.pair_covariances_)
        print(f"{'':9s} pair weights {np.round(m.weights_, 3).tolist()}; broad pair {broad}: weight "
              f"{m.weights_[broad]:.3f}, variances {var[broad, 0]:.1e} .. {var[broad, -1]:.1e} "
              f"(other live pairs at most {np.max(np.delete(var[:, -1], broad)[np.delete(m.weights_ > 0, broad)]):.1e})")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["10:3", "10:5", "rank:3", "rank:5"],
                        help="pca:K pairs, pca = an int or 'rank'")
    parser.add_argument("--reg", type=float, default=1e-6, help="expert regulariser (study default)")
    parser.add_argument("--reg-covar", type=float, default=None,
                        help="the naive product's prior; default: Task1's as the study chooses it")
    parser.add_argument("--selection", default=None,
                        help="a study run's selection.json to read the chosen prior from (default: "
                             "run the study's selection here)")
    parser.add_argument("--no-old-cases", dest="old_cases", action="store_false",
                        help=f"skip the cases at the older prior {OLD_REG_COVAR:g}")
    parser.add_argument("--starts", type=int, default=3, help="Cholesky starts")
    parser.add_argument("--snopt-iter", type=int, default=500, help="SNOPT major iterations per start")
    parser.add_argument("--drake-max-p", type=int, default=30)
    parser.add_argument("--cvxpy-max-p", type=int, default=30)
    parser.add_argument("--convex-only", action="store_true", help="only the convex solvers")
    parser.add_argument("--gate-diagnosis", action="store_true",
                        help="expert learning with both solvers: why the own gate picks worse pairs")
    parser.add_argument("--gate-k", type=int, default=3, help="pairs per set of --gate-diagnosis")
    args = parser.parse_args(argv)
    pin_blas_threads(1)
    print("command:", " ".join(["python", *sys.argv]))
    print(blas_info())
    if args.gate_diagnosis:
        gate_diagnosis(args.gate_k)
        return 0
    summary = []
    for case in args.cases:
        pca, K = case.split(":")
        pca = pca if pca == "rank" else int(pca)
        if args.reg_covar is not None:
            prior, source = args.reg_covar, "given (--reg-covar)"
        else:
            prior, source = study_prior(pca, args.selection)
        print(f"\ncase {case}: reg_covar {prior:g}: {source}", flush=True)
        for rc in [prior] + ([OLD_REG_COVAR] if args.old_cases and prior != OLD_REG_COVAR else []):
            summary.append((f"{rc:g} {case}", run_case(pca, int(K), rc, args)))
    print("\nsummary (Task1, the study's trial-0 training set; cpu s of the Newton M-step; "
          "rel = |l2_drake - l2_cvxpy| / |l2|)")
    print(f"{'prior case':15s} {'newton status':32s} {'convex l2':>12s} {'cpu s':>7s} {'cholesky best':>14s} "
          f"{'drake vs cvxpy':>14s} {'cvxpy vs newton':>15s} {'drake vs newton':>15s}")

    def rel(rows, a, b):
        return f"{abs(rows[a][1] - rows[b][1]) / abs(rows[b][1]):.1e}" if a in rows and b in rows else "not run"

    for case, rows in summary:
        chol = f"{rows['cholesky'][1]:.1f}" if "cholesky" in rows else "not run"
        print(f"{case:15s} {rows['newton'][0]:32s} {rows['newton'][1]:12.1f} {rows['newton_cpu'][1]:7.2f} "
              f"{chol:>14s} {rel(rows, 'drake', 'cvxpy'):>14s} {rel(rows, 'cvxpy', 'newton'):>15s} "
              f"{rel(rows, 'drake', 'newton'):>15s}")
    print(f"load average at the end: {open('/proc/loadavg').read().split()[:3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
