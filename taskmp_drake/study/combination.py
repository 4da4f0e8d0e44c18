"""Combination of two TaskMPs on Task1 (thesis Fig. 15, 16) and "fewer components, less data".

A product of two split-trained TaskMPs (y_11 and y_ee factors) with K components each, evaluated
with every registered gate of ``gates.GATES`` -- including the exhaustive FK-verified selection
``best-pair`` (P = K^2 test-cycle evaluations per query, reads only x and the forward kinematics of
each pair's predicted posture: a deployable method, not a peek at the test w) and the verified
top-m gate -- against a single TaskMP of the same number of *trained* components (2 K) and gmr's
Gaussian mixture regression. Decision surfaces (Fig. 16) at ``surface_components``; test error vs
training-set size in two range settings at ``size_components``.

Best pairs are labelled by the ``criterion`` error (default: the whole via constraint, which also
penalises a posture whose tips leave the line x = x_c). That is why the exhaustive selection can
lose to a learned gate on the *task* MSE in some rows: it minimises the constraint error, and a
pair with a slightly larger constraint error can have a smaller task error. ``--criterion task``
labels by the task error (the thesis's choice).
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake.study import evaluate as E
from taskmp_drake.study.config import ConfigError, StudyConfig, option, thesis
from taskmp_drake.study.selection import Choice

NAME = "combination"

#: Range settings of the size sweep -> task key (``study.data``).
RANGE_SETTINGS = {"wide": "task1", "narrow": "task1-narrow"}


def _gate_choices():
    from taskmp_drake.gates import GATES

    return tuple(GATES)


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["task1"], "tasks to run (Task1 only: two factors y_11, y_ee)", "strs",
                         choices=("task1",), cli=False)
    components: list = option([2, 3, 4, 5, 6, 7, 8, 9], "components per factor (Fig. 15)",
                              "ints", minimum=1, metavar="K")
    gates: list = option(["product-of-gatings", "gaussian", "knn", "discriminative", "verified",
                          "best-pair"], "gates of the product", "strs", choices=_gate_choices,
                         metavar="GATE")
    baselines: list = option(["single", "gmr"], "baselines with 2 K components", "strs",
                             choices=("single", "gmr"))
    surface_components: int = option(5, "components per factor of the decision surfaces (Fig. 16)",
                                     "int", minimum=1)
    surface_grid: int = option(61, "decision-surface grid points per axis", "int", minimum=2)
    sizes: list = option([50, 100, 200, 300, 500], "training-set sizes of the size sweep (at most "
                         "--n-train)", "ints", minimum=2, metavar="N")
    size_components: int = option(5, "components per factor in the size sweep", "int", minimum=1)
    range_settings: list = option(["wide", "narrow"], "range settings of the size sweep", "strs",
                                  choices=tuple(RANGE_SETTINGS))
    knn_neighbors: int = option(None, "KNN gate neighbours; none = chosen on validation from "
                                "--knn-grid", "int", minimum=1, nullable=True)
    knn_grid: list = option([1, 3, 5, 10], "candidate KNN neighbours", "ints", minimum=1)
    n_candidates: int = option(3, "pairs the verified gate checks by the test cycle", "int",
                               minimum=1)
    selection_components: list = option([5], "components per factor at which hyper-parameters "
                                         "are selected", "ints", minimum=1, metavar="K")

    def check(self):
        n = self.n_train
        need = 2 * max(self.components) if self.baselines else max(self.components)
        if need > n:
            raise ConfigError("components", f"up to {max(self.components)} per factor need "
                                            f"{need} <= n_train = {n} training points (the single "
                                            "baseline has 2 K)")
        if max(self.sizes) > n:
            raise ConfigError("sizes", f"{self.sizes} exceed n_train = {n} (smaller sets are "
                                       "prefixes of the n_train set)")
        if 2 * self.size_components > min(self.sizes):
            raise ConfigError("size_components", f"{self.size_components} needs 2 K = "
                                                 f"{2 * self.size_components} <= the smallest "
                                                 f"training-set size {min(self.sizes)}")
        if 2 * max(self.selection_components) > n:
            raise ConfigError("selection_components", f"{self.selection_components} exceed "
                                                      f"n_train / 2 = {n // 2}")

    def task_keys(self):
        return list(dict.fromkeys(["task1"] + [RANGE_SETTINGS[r] for r in self.range_settings]))


CHOICES = (Choice("reg_covar", "reg_covar_grid", "product/gaussian"),
           Choice("knn_neighbors", "knn_grid", "product/knn", after=("reg_covar",)))


def _common(cfg, trial, K, splits, task="task1"):
    s = cfg.seeds(trial)
    p = {"study": NAME, "task": task, "trial": trial, "n_components": K,
         "model_seed": s["model_seed"], "demos": cfg.demo_options(), "criterion": cfg.criterion}
    for split in splits:
        p[f"{split}_seed"] = s[f"{split}_seed"]
        p[f"n_{split}"] = getattr(cfg, f"n_{split}")
    return p


def _fit_product(p, Xtr, Wtr):
    from taskmp_drake.product import ProductTaskMP

    t0 = time.perf_counter()
    K = p["n_components"]
    product = ProductTaskMP.fit_split(Xtr, Wtr, n_components=[K, K], random_state=p["model_seed"],
                                      **p["model"])
    return product, {"fit_seconds": time.perf_counter() - t0, "n_pairs": product.n_experts}


# ---------------------------------------------------------------------------- selection


def selection_cells(cfg):
    from taskmp_drake.study.selection import candidates

    out = []
    for v in candidates(cfg, CHOICES[0]):
        for K in cfg.selection_components:
            for t in range(cfg.trials):
                out.append({**_common(cfg, t, K, ("train", "validation")),
                            "model": cfg.model_options(v), "reg_covar": v,
                            "knn_grid": candidates(cfg, CHOICES[1])})
    return out


def selection_cell(p):
    """Fit the product on train; its Gaussian gate and KNN (every grid value) on validation."""
    from taskmp_drake.study.data import cell_data

    sets, Xtr, Wtr = cell_data(p, ("train", "validation"))
    task, basis = sets["train"].task, sets["train"].basis
    product, info = _fit_product(p, Xtr, Wtr)
    data = {"validation": sets["validation"].X}
    rows, cache = [], {}
    ctx = E.gate_context(task, basis, p["criterion"], p["model_seed"], len(Xtr), **_gate_prior(p))
    gate, _ = E.fitted_gate("gaussian", product, Xtr, Wtr, ctx, cache)
    rows += E.rows_for("product/gaussian", task, basis, E.gate_predict(product, gate), data,
                       p["trial"], info)
    for k in p["knn_grid"]:
        gate, _ = E.fitted_gate("knn", product, Xtr, Wtr, {**ctx, "knn_neighbors": k}, cache)
        for r in E.rows_for("product/knn", task, basis, E.gate_predict(product, gate), data,
                            p["trial"], info):
            rows.append({**r, "knn_neighbors": k})
    for r in rows:
        r.setdefault("knn_neighbors", None)
    return rows


# ---------------------------------------------------------------------------- cells


def cells(cfg, chosen):
    splits = ("train", "validation", "test")
    rc, kn = chosen["reg_covar"]["task1"], chosen["knn_neighbors"]["task1"]
    extra = {"model": cfg.model_options(rc), "reg_covar": rc, "knn_neighbors": kn, "n_candidates": cfg.n_candidates}
    out = []
    surf_K = nearest(cfg.components, cfg.surface_components)
    for K in cfg.components:
        for kind in ["product"] + list(cfg.baselines):
            for t in range(cfg.trials):
                c = {**_common(cfg, t, K, splits), **extra, "part": "components",
                     "model_kind": kind, "range_setting": "wide", "n_used": cfg.n_train}
                if kind == "product":
                    c.update(gates=cfg.gates, surface=bool(t == 0 and K == surf_K),
                             surface_grid=cfg.surface_grid)
                out.append(c)
    for rs in cfg.range_settings:
        for n in cfg.sizes:
            for kind in ("product", "single"):
                for t in range(cfg.trials):
                    c = {**_common(cfg, t, cfg.size_components, splits, RANGE_SETTINGS[rs]),
                         **extra, "part": "sizes", "model_kind": kind, "range_setting": rs,
                         "n_used": n}
                    if kind == "product":
                        c.update(gates=[g for g in cfg.gates if g != "product-of-gatings"],
                                 surface=False)
                    out.append(c)
    return out


def nearest(ks, want):
    """``want`` if swept, else the largest swept K below it (else the smallest)."""
    below = [k for k in ks if k <= want]
    return max(below) if below else min(ks)


def _gate_prior(p):
    """The re-learned Gaussian gates get the TaskMPs' covariance prior in the TaskMPs' meaning."""
    return {"reg_covar": p["model"]["reg_covar"], "standardize": p["model"]["standardize"]}


def _gmr_predict(Xtr, Wtr, n_components, seed, reg_covar):
    """gmr's Gaussian mixture regression: a GMM on [x, w] conditioned on x (its mean).

    The joint mixture is fitted with scikit-learn's ``GaussianMixture`` on [x, w] standardised as
    ``TaskMP(standardize=True)`` standardises them (x per column, w by one scalar), so that
    ``reg_covar`` -- added to the diagonal of every standardised covariance, keeping the
    rank-deficient weight covariances positive definite -- means what it means for the study's
    TaskMPs. The mixture is mapped back to original units exactly (means m + D mu', covariances
    D C' D) and handed to ``gmr.GMM``, whose ``predict`` conditions on x. (gmr's own
    ``from_samples`` has no regulariser.)
    """
    from gmr import GMM
    from sklearn.mixture import GaussianMixture

    Z = np.hstack([Xtr, Wtr])
    x_scale = Xtr.std(axis=0)
    w_scale = float(np.sqrt(np.mean(Wtr.var(axis=0))))
    scale = np.concatenate([np.where(x_scale > 0, x_scale, 1.0),
                            np.full(Wtr.shape[1], w_scale if w_scale > 0 else 1.0)])
    shift = Z.mean(axis=0)
    gm = GaussianMixture(n_components=n_components, covariance_type="full", reg_covar=reg_covar,
                         random_state=seed, max_iter=200).fit((Z - shift) / scale)
    model = GMM(n_components=n_components, priors=gm.weights_, means=gm.means_ * scale + shift,
                covariances=gm.covariances_ * scale[None, :, None] * scale[None, None, :],
                random_state=seed)
    idx = np.arange(Xtr.shape[1])
    return lambda X: model.predict(idx, X)


def surface_grid(task, n):
    lo = np.array([task.ranges[v][0] for v in task.variable_names])
    hi = np.array([task.ranges[v][1] for v in task.variable_names])
    return np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)


def cell(p):
    """One cell: ``model_kind`` product (every gate), single (2 K, own gating; for reference also
    KNN and the exhaustive selection over its experts) or gmr (2 K)."""
    from taskmp_drake import gates as G
    from taskmp_drake.study.data import cell_data

    sets, Xtr, Wtr = cell_data(p, ("train", "validation", "test"))
    task, basis = sets["train"].task, sets["train"].basis
    data = {"train": Xtr, "validation": sets["validation"].X, "test": sets["test"].X}
    K = p["n_components"]
    extras = {"trained_components": 2 * K}
    ctx = E.gate_context(task, basis, p["criterion"], p["model_seed"], len(Xtr), **_gate_prior(p),
                         knn_neighbors=p["knn_neighbors"], n_candidates=p["n_candidates"])
    rows, cache = [], {}
    if p["model_kind"] == "product":
        product, info = _fit_product(p, Xtr, Wtr)
        extras.update(info)
        surfaces = {}
        for name in p["gates"]:
            gate, entry = E.fitted_gate(name, product, Xtr, Wtr, ctx, cache)
            rows += E.rows_for(f"product/{name}", task, basis, E.gate_predict(product, gate), data,
                               p["trial"], {**extras, "fk_per_query":
                                            entry.fk_per_query(product.n_experts, ctx)})
            if p.get("surface"):
                gx, gy = surface_grid(task, p["surface_grid"])
                surfaces[name] = np.flipud(G.decision_surface(gate, gx, gy))  # row 0 = top
        if surfaces:
            rows[-1].setdefault("artefacts", {})["surfaces"] = surfaces
            rows[-1]["artefacts"]["pair_index"] = [[i // K, i % K] for i in range(K * K)]
    elif p["model_kind"] == "single":
        model, info = E.fit_taskmp(p["model"], 2 * K, p["model_seed"], Xtr, Wtr)
        extras.update(info)
        rows += E.rows_for("single", task, basis, model.predict, data, p["trial"],
                           {**extras, "fk_per_query": 0})
        if p["part"] == "components":
            for name, label in (("knn", "single/knn"), ("best-pair", "single/best-pair")):
                gate, entry = E.fitted_gate(name, model, Xtr, Wtr, ctx, cache)
                rows += E.rows_for(label, task, basis, E.gate_predict(model, gate), data,
                                   p["trial"], {**extras, "fk_per_query":
                                                entry.fk_per_query(2 * K, ctx)})
    elif p["model_kind"] == "gmr":
        t0 = time.perf_counter()
        predict = _gmr_predict(Xtr, Wtr, 2 * K, p["model_seed"], p["model"]["reg_covar"])
        extras["fit_seconds"] = time.perf_counter() - t0
        rows += E.rows_for("gmr", task, basis, predict, data, p["trial"],
                           {**extras, "fk_per_query": 0})
    else:
        raise ValueError(f"unknown model kind {p['model_kind']!r}")
    return rows


# ---------------------------------------------------------------------------- report


def _methods(cfg):
    m = [f"product/{g}" for g in cfg.gates]
    if "single" in cfg.baselines:
        m += ["single", "single/knn", "single/best-pair"]
    if "gmr" in cfg.baselines:
        m.append("gmr")
    return m


def _style(method):
    from taskmp_drake import plotting

    fam = method.split("/")[-1] if method.startswith("product/") else method.split("/")[0]
    return {"color": plotting.colour(fam),
            "linestyle": "-" if method.startswith("product/") else
            (":" if "/" in method else "--"),
            "marker": "o" if method.startswith("product/") else "s"}


def report(cfg, run_dir, rows, log):
    from taskmp_drake import plotting
    from taskmp_drake.study import logs
    from taskmp_drake.study.data import make_task
    from taskmp_drake.study.tables import claims_table, curve, stats_columns, table

    figures = []
    comp = [r for r in rows if r.get("part") == "components"]
    methods = _methods(cfg)
    left = [curve(comp, "n_components", m, method=m, split="test", style=_style(m)) for m in methods]
    right = []
    for m in ("product/gaussian", "product/best-pair"):
        if m.split("/")[1] in cfg.gates:
            for split in ("train", "test"):
                right.append(curve(comp, "n_components", f"{m} {split}", method=m, split=split,
                                   style={"color": plotting.colour(m.split("/")[1]),
                                          "linestyle": "-" if split == "test" else "--"}))
    figures.append(plotting.figure_curves(
        run_dir / "fig15_combination_error_vs_components.png",
        [{"curves": left, "title": "test MSE per gate (single/gmr: 2 K components)"},
         {"curves": right, "title": "train vs test"}],
        title=f"Task1: product of two TaskMPs ({cfg.n_train} train / {cfg.n_test} test, "
              f"{cfg.trials} trial(s))", xlabel="components per TaskMP (K)"))
    logs.curves(log, "curves/task1/test", left)
    logs.curves(log, "curves/task1/train_vs_test", right)
    surf = [r for r in comp if (r.get("artefacts") or {}).get("surfaces")]
    if surf:
        s = surf[0]["artefacts"]["surfaces"]
        gx, gy = surface_grid(make_task("task1"), cfg.surface_grid)
        imgs = {g: np.asarray(s[g], dtype=np.int64) for g in cfg.gates if g in s}
        K = surf[0]["n_components"]
        names = {i: f"({i // K + 1}, {i % K + 1})" for i in range(K * K)}
        figures.append(plotting.figure_decision_surfaces(
            run_dir / "fig16_decision_surfaces.png", imgs, (gx[0], gx[-1], gy[0], gy[-1]),
            title=f"Task1: chosen pair (y_11 expert, y_ee expert) over (y_11, y_ee), K = {K} per "
                  "factor", pair_names=names))
        for g, img in imgs.items():
            log.log_image(f"decision_surfaces/{g}", img)
    sizes = [r for r in rows if r.get("part") == "sizes"]
    panels = []
    size_methods = [f"product/{g}" for g in cfg.gates if g != "product-of-gatings"] + ["single"]
    for rs in cfg.range_settings:
        cs = [curve(sizes, "n_used", m, method=m, split="test", range_setting=rs, style=_style(m))
              for m in size_methods]
        panels.append({"curves": cs, "title": f"{rs} ranges", "xlabel": "training points"})
        logs.curves(log, f"curves/task1/sizes/{rs}", cs, timeline="n_train")
    if panels:
        figures.append(plotting.figure_curves(
            run_dir / "combination_error_vs_training_size.png", panels,
            title=f"Task1 test MSE vs training-set size: product {cfg.size_components} + "
                  f"{cfg.size_components} vs single TaskMP of {2 * cfg.size_components}"))
    figures += logs.examples(log, run_dir, cfg, comp, "product/knn" if "knn" in cfg.gates
                             else f"product/{cfg.gates[0]}")
    # ---- tables
    th = thesis(NAME)
    Ks = [(str(K), {"n_components": K}) for K in cfg.components]
    base = {"part": "components", "split": "test"}
    Kmax = max(cfg.components)
    tables = [
        table("Test MSE per factor K, mean over trials [95 % bootstrap CI] (single/gmr: 2 K "
              "components)", base, Ks, [(m, {"method": m}, "mean_ci") for m in methods]),
        table("Test MSE, median over trials", base, Ks, [(m, {"method": m}, "median")
                                                         for m in methods]),
        table("Test MSE, share of failed trials (> 10x the cell median)", base, Ks,
              [(m, {"method": m}, "failure_rate") for m in methods]),
        table("Train MSE, mean over trials", {**base, "split": "train"}, Ks,
              [(m, {"method": m}, "mean") for m in methods]),
        table(f"Test MSE at K = {Kmax} per factor, every statistic", {**base, "n_components": Kmax},
              [(m, {"method": m}) for m in methods], stats_columns(), row_label="method"),
        table(f"Test constraint MSE (whole via constraint; best pairs labelled by the "
              f"`{cfg.criterion}` error), mean", base, Ks,
              [(m, {"method": m}, "mean") for m in methods], value="constraint_mse"),
        table(f"Cost per query at K = {Kmax}: test-cycle (FK) evaluations", {**base,
              "n_components": Kmax}, [(m, {"method": m}) for m in methods],
              [("evaluations", {}, "mean")], value="fk_per_query", row_label="method"),
        table(f"Cost per query at K = {Kmax}: microseconds to choose and predict (shared "
              "machine)", {**base, "n_components": Kmax}, [(m, {"method": m}) for m in methods],
              [("mean", {}, "mean"), ("median", {}, "median")], value="choose_us_per_query",
              row_label="method"),
    ]
    claims = []
    g = {**base, "n_components": Kmax}
    if "best-pair" in cfg.gates:
        for gate in ("gaussian", "knn"):
            if gate in cfg.gates:
                claims.append((f"Thesis: exhaustive selection below the {gate} gate at K = {Kmax}",
                               {**g, "method": "product/best-pair"}, {**g, "method": f"product/{gate}"}))
    if "knn" in cfg.gates and "gaussian" in cfg.gates:
        claims.append((f"Thesis: KNN below the re-learned Gaussian gating at K = {Kmax}",
                       {**g, "method": "product/knn"}, {**g, "method": "product/gaussian"}))
    if "product-of-gatings" in cfg.gates and "gaussian" in cfg.gates:
        claims.append((f"Thesis: the re-learned gating below the product of gatings (Eq. 42) at "
                       f"K = {Kmax}", {**g, "method": "product/gaussian"},
                       {**g, "method": "product/product-of-gatings"}))
    if "single" in cfg.baselines and "knn" in cfg.gates:
        claims.append((f"Thesis: the product (KNN) below a single TaskMP of 2 K = {2 * Kmax}",
                       {**g, "method": "product/knn"}, {**g, "method": "single"}))
    if "gmr" in cfg.baselines and "knn" in cfg.gates:
        claims.append((f"ours: the product (KNN) below gmr with 2 K = {2 * Kmax}",
                       {**g, "method": "product/knn"}, {**g, "method": "gmr"}))
    if "verified" in cfg.gates and "gaussian" in cfg.gates:
        claims.append((f"ours: verified top-{cfg.n_candidates} below the Gaussian gate it wraps",
                       {**g, "method": "product/verified"}, {**g, "method": "product/gaussian"}))
    tables.append(claims_table("Claims at the largest K (paired trials)", claims))
    sections = [{"title": "Combination of two TaskMPs, Task1 (Fig. 15, 16)",
                 "text": [f"Thesis: {th.get('text', '')}",
                          "Best pairs are found by exhaustive FK-verified selection: every pair's "
                          "predicted posture is put through the forward kinematics at the query x "
                          "(P = K^2 evaluations per query, no test w is read), and the lowest "
                          f"`{cfg.criterion}` error wins; it can lose to a learned gate on the task "
                          "MSE because it minimises the constraint error, not the task error."],
                 "tables": tables}]
    if sizes:
        sz = [(str(n), {"n_used": n}) for n in cfg.sizes]
        st = []
        size_claims = []
        for rs in cfg.range_settings:
            st.append(table(f"{rs} ranges: test MSE vs training points, mean [95 % CI] (product "
                            f"{cfg.size_components} + {cfg.size_components} vs single "
                            f"{2 * cfg.size_components})", {"part": "sizes", "split": "test",
                                                           "range_setting": rs}, sz,
                            [(m, {"method": m}, "mean_ci") for m in size_methods],
                            row_label="n_train"))
            st.append(table(f"{rs} ranges: test MSE vs training points, median",
                            {"part": "sizes", "split": "test", "range_setting": rs}, sz,
                            [(m, {"method": m}, "median") for m in size_methods],
                            row_label="n_train"))
            gate = "knn" if "knn" in cfg.gates else size_methods[0].split("/")[-1]
            for n in cfg.sizes:
                w = {"part": "sizes", "split": "test", "range_setting": rs, "n_used": n}
                size_claims.append((f"Thesis: fewer components, less data — product ({gate}) "
                                    f"below single, {rs}, n = {n}",
                                    {**w, "method": f"product/{gate}"}, {**w, "method": "single"}))
        st.append(claims_table("Claims of the size sweep (paired trials)", size_claims))
        sections.append({"title": "Fewer components, less data (test split only)", "text": [],
                         "tables": st})
    return figures, sections
