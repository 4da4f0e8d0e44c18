"""Expert learning of the product of mixtures (thesis Sec. 5, Fig. 17, 18).

The learned product (cholesky and/or convex M-steps) against its naive initialisation -- two
TaskMPs fitted in split mode with a re-learned Gaussian gating over their pairs
(``ProductOfMixtures`` with ``max_iter = 0``) -- evaluated with the exhaustive FK-verified
selection over pairs (``best-pair``) and the model's own Gaussian gating (``gaussian``); and the
log-likelihood per EM iteration. The weights are projected on their first ``pca`` principal
directions as the thesis did (10). The covariance prior is chosen on validation data with the
naive product's gating unless given.
"""

import time
import warnings
from dataclasses import dataclass

import numpy as np

from taskmp_drake.study import evaluate as E, logs
from taskmp_drake.study.config import ConfigError, StudyConfig, option, thesis
from taskmp_drake.study.context import cache_dir_of
from taskmp_drake.study.selection import Choice, candidates
from taskmp_drake import plotting
from taskmp_drake._lazy import LazyModule
from taskmp_drake.study.combination import nearest
from taskmp_drake.study.data import cell_data
from taskmp_drake.study.tables import claims_table, curve, table

# estimators load when a cell runs, so the study configuration (--help) stays import-light
G = LazyModule("taskmp_drake.gates")

NAME = "expert-learning"
GATES = ("best-pair", "gaussian")


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["task1"], "tasks to run (Task1 only)", "strs", choices=("task1",),
                         cli=False)
    components: list = option([2, 3, 4, 5], "components per expert set (Fig. 17)", "ints",
                              minimum=1, metavar="K")
    solvers: list = option(["cholesky"], "M-step solvers (convex: the global natural-parameter M-step)",
                           "strs", choices=("convex", "cholesky"))
    gates: list = option(list(GATES), "evaluations of each product", "strs", choices=GATES)
    loglik_components: int = option(3, "components per set of the log-likelihood figure (Fig. 18)",
                                    "int", minimum=1)
    em_iter: int = option(10, "EM iterations of the learned product", "int", minimum=1)
    pca: int = option(10, "weight dimension after PCA: an integer, 'rank' (lossless) or none "
                      "(full weights)", "pca", nullable=True, metavar="P")
    mstep_options: dict = option({"cholesky": {"max_iter": 5}}, "per-solver M-step options (the "
                                 "thesis's five optimiser iterations for cholesky)", "dict",
                                 cli=False)
    wishart_scale: float = option(None, "Wishart scale of the learned product's gate prior "
                                  "(ProductOfMixtures: relative to the average per-point "
                                  "scatter; not TaskMP's reg_covar); none = the number chosen "
                                  "for reg_covar", "float", nullable=True, minimum=0)
    selection_components: list = option([3], "components per set at which the prior is selected",
                                        "ints", minimum=1, metavar="K")

    def check(self):
        n = self.n_train
        if max(self.components) ** 2 > n:
            raise ConfigError("components", f"{max(self.components)}^2 pairs exceed the {n} "
                                            "training points")
        if max(self.selection_components) ** 2 > n:
            raise ConfigError("selection_components", f"{max(self.selection_components)}^2 pairs "
                                                      f"exceed the {n} training points")


CHOICES = (Choice("reg_covar", "reg_covar_grid", "naive/gaussian"),)


def _common(cfg, trial, K, splits):
    return {**cfg.cell_params("task1", trial, K, splits), "em_iter": cfg.em_iter, "pca": cfg.pca,
            "mstep_options": cfg.mstep_options, "wishart_scale": cfg.wishart_scale}


def _fit(p, kind, Xtr, Wtr):
    """The product of mixtures of a cell (``kind``: "naive" or a solver), fitted."""
    from sklearn.exceptions import ConvergenceWarning

    from taskmp_drake.expert_learning import ProductOfMixtures

    opts, K = p["model"], p["n_components"]
    t0 = time.perf_counter()
    pom = ProductOfMixtures(
        n_components=(K, K), solver="convex" if kind == "naive" else kind,
        max_iter=0 if kind == "naive" else p["em_iter"], reg_covar=opts["reg_covar"], pca=p["pca"],
        wishart_scale=opts["reg_covar"] if p.get("wishart_scale") is None else p["wishart_scale"],
        init_kwargs={k: opts[k] for k in ("ridge", "standardize", "tol", "max_iter", "n_init")
                     if k in opts},
        mstep_options=dict(p.get("mstep_options") or {}).get(kind), random_state=p["model_seed"])
    with warnings.catch_warnings():  # a fixed EM budget is the study's choice; see "converged"
        warnings.simplefilter("ignore", ConvergenceWarning)
        pom.fit(Xtr, Wtr)
    hist = np.asarray(pom.log_likelihood_history_, dtype=float)
    extras = {"fit_seconds": time.perf_counter() - t0, "n_iter": int(pom.n_iter_),
              "converged": bool(pom.converged_), "n_dims": int(pom.n_dims_),
              "pca_reconstruction_error": float(pom.pca_reconstruction_error_),
              "loglik_final": float(hist[-1])}
    if kind != "naive":  # the M-step's own status per EM iteration (convex: "newton: optimal")
        statuses = [str(m.get("status", "")) for m in getattr(pom, "mstep_history_", [])]
        extras.update(mstep_status="; ".join(statuses), mstep_steps=len(statuses),
                      mstep_optimal=sum(s.endswith("optimal") for s in statuses))
    try:
        share = pom.beta_dependence()["info_share"]
        extras.update(set1_share_y11=float(share[0][0]), set2_share_y11=float(share[1][0]))
    except Exception:  # analysis only; never fail a cell for it
        pass
    return pom, hist, extras


def _evaluate(pom, kind, gates, p, task, basis, data, extras):
    rows = []
    for name in gates:
        if name == "best-pair":
            gate, fk = G.OracleGate(task, basis, criterion=p["criterion"]).fit(pom), pom.n_experts
        else:
            gate, fk = G.ProductOfGatingsGate().fit(pom), 0  # the model's own gating over pairs
        rows += E.rows_for(f"{kind}/{name}", task, basis, E.gate_predict(pom, gate), data,
                           p["trial"], {**extras, "fk_per_query": fk})
    return rows


def selection_cells(cfg, run=None):
    return [{**_common(cfg, t, K, ("train", "validation")), "model": cfg.model_options(v),
             "reg_covar": v} for v in candidates(cfg, CHOICES[0])
            for K in cfg.selection_components for t in range(cfg.trials)]


def selection_cell(p, run=None):
    sets, Xtr, Wtr = cell_data(p, ("train", "validation"), run)
    pom, _hist, extras = _fit(p, "naive", Xtr, Wtr)
    return _evaluate(pom, "naive", ("gaussian",), p, sets["train"].task, sets["train"].basis,
                     {"validation": sets["validation"].X}, extras)


def cells(cfg, chosen, run=None):
    rc = chosen["reg_covar"]["task1"]
    return [{**_common(cfg, t, K, ("train", "validation", "test")), "model": cfg.model_options(rc), "reg_covar": rc,
             "model_kind": kind, "gates": cfg.gates}
            for K in cfg.components for kind in ["naive"] + list(cfg.solvers)
            for t in range(cfg.trials)]


def cell(p, run=None):
    sets, Xtr, Wtr = cell_data(p, ("train", "validation", "test"), run)
    kind = p["model_kind"]
    pom, hist, extras = _fit(p, kind, Xtr, Wtr)
    data = {"train": Xtr, "validation": sets["validation"].X, "test": sets["test"].X}
    rows = _evaluate(pom, kind, p["gates"], p, sets["train"].task, sets["train"].basis, data,
                     extras)
    rows[0].setdefault("artefacts", {})["loglik"] = hist
    return rows


def mstep_notes(cfg, rows):
    """Summary lines on the convex M-step: global optimum only where every M-step said "optimal"."""
    if "convex" not in cfg.solvers:
        return []
    cells = {}
    for r in rows:
        if r["method"].startswith("convex/") and r.get("split") == "train" and "mstep_steps" in r:
            cells[(r["n_components"], r["trial"])] = r
    bad = sorted(k for k, r in cells.items() if r["mstep_optimal"] < r["mstep_steps"])
    steps = sum(r["mstep_steps"] for r in cells.values())
    optimal = sum(r["mstep_optimal"] for r in cells.values())
    line = (f"Convex M-step: {optimal} of {steps} M-steps ended optimal (columns mstep_status, "
            "mstep_optimal of results.csv); ")
    if not bad:
        return [line + "every convex cell's M-steps reached the global optimum of their step."]
    return [line + "NOT the global optimum in the cells (K, trial) "
            + ", ".join(f"({k}, {t})" for k, t in bad)
            + ": their M-steps stopped short (status in results.csv); those cells are not global."]


def report(cfg, run_dir, rows, log, run=None):
    figures = []
    kinds = ["naive"] + list(cfg.solvers)
    colours = {"naive": "tab:green", "convex": "tab:red", "cholesky": "tab:blue"}
    panels = []
    for g in cfg.gates:
        cs = [curve(rows, "n_components", f"{kind} {split}", method=f"{kind}/{g}", split=split,
                    style={"color": colours[kind], "linestyle": "-" if split == "test" else ":"})
              for kind in kinds for split in ("test", "train")]
        panels.append({"curves": cs, "title": g, "xlabel": "components per expert set"})
        logs.curves(log, f"curves/task1/expert_learning/{g}", cs)
    figures.append(plotting.figure_curves(
        run_dir / "fig17_expert_learning.png", panels,
        title=f"Task1: learned product vs naive initialisation ({cfg.n_train} train / "
              f"{cfg.n_test} test, {cfg.trials} trial(s))"))
    K = nearest(cfg.components, cfg.loglik_components)
    hists = {}
    for r in rows:
        h = (r.get("artefacts") or {}).get("loglik")
        if h is None or not len(h) or r["split"] != "train":
            continue
        kind = r["method"].split("/")[0]
        log.log_scalars(f"training/task1/{kind}/K{r['n_components']}/trial{r['trial']}/loglik",
                        np.arange(len(h)), np.asarray(h, dtype=float), names=["log-likelihood"])
        if r["n_components"] == K and r["trial"] == 0 and kind != "naive":
            hists[f"{kind} M-step"] = np.asarray(h, dtype=float)
    if hists:
        figures.append(plotting.figure_loglik(
            run_dir / "fig18_expert_learning_loglik.png", hists,
            f"Task1: expert learning, {K} components per set (trial 0)"))
    figures += logs.examples(log, run_dir, cfg, rows, f"{cfg.solvers[0]}/best-pair"
                             if "best-pair" in cfg.gates else f"{cfg.solvers[0]}/{cfg.gates[0]}",
                             cache_dir=cache_dir_of(run))
    Ks = [(str(k), {"n_components": k}) for k in cfg.components]
    methods = [f"{k}/{g}" for g in cfg.gates for k in kinds]
    tables = [
        table("Test MSE, learned vs naive, mean over trials [95 % bootstrap CI]",
              {"split": "test"}, Ks, [(m, {"method": m}, "mean_ci") for m in methods]),
        table("Test MSE, median over trials", {"split": "test"}, Ks,
              [(m, {"method": m}, "median") for m in methods]),
        table("Test MSE, share of failed trials (> 10x the cell median)", {"split": "test"}, Ks,
              [(m, {"method": m}, "failure_rate") for m in methods]),
        table("Set 1's information share on y_11 (1 = the split it starts from; train rows)",
              {"split": "train"}, Ks, [(m, {"method": m}, "mean_ci") for m in methods
                                       if m.split("/")[0] != "naive" and m.endswith(cfg.gates[0])],
              value="set1_share_y11"),
        table("Set 2's information share on y_11 (0 = the split it starts from; train rows)",
              {"split": "train"}, Ks, [(m, {"method": m}, "mean_ci") for m in methods
                                       if m.split("/")[0] != "naive" and m.endswith(cfg.gates[0])],
              value="set2_share_y11"),
    ]
    claims = []
    for s in cfg.solvers:
        for k in cfg.components:
            w = {"split": "test", "n_components": k}
            if "best-pair" in cfg.gates:
                claims.append((f"Thesis: learned ({s}) below naive, best pair, K = {k}",
                               {**w, "method": f"{s}/best-pair"}, {**w, "method": "naive/best-pair"}))
            if "gaussian" in cfg.gates:
                claims.append((f"Thesis says no: learned ({s}) below naive, own gating, K = {k}",
                               {**w, "method": f"{s}/gaussian"}, {**w, "method": "naive/gaussian"}))
    tables.append(claims_table("Claims (paired trials)", claims))
    text = [f"Thesis: {thesis(NAME).get('text', '')}",
            f"Ours: {cfg.n_train} training points, PCA {cfg.pca}, {cfg.em_iter} EM iterations; "
            "Wishart scale of the learned product's gate "
            + (f"{cfg.wishart_scale} (given)." if cfg.wishart_scale is not None else
               "= the number chosen for reg_covar (a scale relative to the average per-point "
               "scatter, not TaskMP's prior on standardised covariances).")]
    text += mstep_notes(cfg, rows)
    if hists:
        for name, h in hists.items():
            monotone = bool(np.all(np.diff(h) >= -1e-8 * np.abs(h).max()))
            text.append(f"Fig. 18, {name} at K = {K}: {' -> '.join(f'{v:.4g}' for v in h[:12])}"
                        f"{' ...' if len(h) > 12 else ''} (monotone: {monotone})")
    return figures, [{"title": "Expert learning, Task1 (Fig. 17, 18)", "text": text,
                      "tables": tables}]
