"""Composition of separately trained TaskMPs: independent vs split vs single (issues 11, 20).

Rows ``mode`` in {single, split, independent} x ``variability`` (the sub-task demonstrator models
of ``taskmp_drake.subtask_demos``, independent mode only; ``none`` otherwise) x ``n_factors`` in
{2 (Task1), 3 (Task3)} x demonstrations per primitive ``n_per_primitive`` x components per factor
``n_components`` x ``method`` (gate) x ``split`` x trial, at equal *total* demonstrations: the
single TaskMP gets ``M n`` combined demonstrations (and ``M K`` components), each independent
factor ``n`` of its own sub-task, the split product ``n`` combined ones shared by its factors
(cells: :func:`taskmp_drake.study.composition_cell.composition_cell`).

Protocol (the studies' shared one, :mod:`taskmp_drake.study`):

* Seeds. Every trial has its own seeds for the combined training set, each sub-task set, the
  sampled combined tasks that label the gates, the model, the validation tasks and the test tasks
  (``composition_cell.trial_seeds``); ``config.json`` records the combined-training, validation and
  test seeds as the package's train / validation / test lists. Validation and test data are
  sampled combined tasks x, scored by the test cycle (forward kinematics of the predicted
  posture): no demonstration of them exists.
* Selection of the covariance prior (:data:`CHOICES`, rule :data:`selection.RULE`). A *unit*
  is one (n_factors, mode, variability, n_per_primitive) -- its key stands in the package's
  ``tasks`` list (:func:`unit_key`), so the prior is chosen per unit from ``--reg-covar-grid``.
  The selection cells fit the unit's model at ``selection_components`` on its training
  demonstrations and score it on the trial's validation tasks by the exhaustive FK-verified
  selection over its experts / expert tuples (method ``best-pair``; for the single TaskMP its
  M K experts): that measures the expert set the prior shapes, whatever gate later picks from
  it, and needs no gate labels. The selection cells are given no test seed (they sample no test
  task).
* Gate and K. At the chosen prior, the final cells run every gate at every K; for each
  (unit, method) the K, and for "best non-oracle" the (method, K) jointly, are chosen by the
  lowest median over trials of the validation MSE (ties: the earlier method, the smaller K,
  :func:`select`). Oracle gates (``best-pair``, ``single/best-expert``), the verified gate (it
  checks candidates by the test cycle at the query) and ``gaussian+combined`` (it reads combined
  demonstrations) are reported beside, each at its own validation-chosen K.
* Size. The full preset is what issue 20's Done-when measures (``docs/design.md``): task1,
  task3 and spatial-pose x the demonstrators free-secondary-goal, point-nominal-posture,
  point-deterministic and hidden-label x 500 per primitive x K 2-5 x 5 trials: 630 selection and
  375 final cells, estimated at ~17-18 CPU minutes; ``--n-per-primitive``, ``--variability`` and
  ``--conditioning`` widen or narrow it.
* Conditioning (issue 20). Every gate's prediction is also conditioned on the combined task
  (``--conditioning``: ``+cond1``, ``+cond2`` Gauss-Newton steps, ``+cond`` to tolerance,
  ``+cond-top3``: the gate's 3 best tuples conditioned to tolerance and the cheapest that meets
  the task kept -- a query-time choice by the prediction's own trajectory cost;
  ``taskmp_drake.conditioning``), one factor alone conditioned on the whole task
  (``factor<m>+cond``: its gating's single choice; ``factor<m>+cond-top3``: its gating's 3 best
  experts, the same ranking, check and FK count as the composition's, so the claims compare the
  two at equal budget, each number of candidates m on its own), and the model-free mode ``reference`` adds a local IK solve from the rest
  posture and the full demonstration solver online. The validation and test points are the
  reference sets' (the combined task's optimal demonstrations there, evaluation only), so every
  row has ``cost_ratio_*`` and ``branch_ok`` (``taskmp_drake.optimality``), ``solved``,
  ``us_per_query`` (wall), ``cpu_us_per_query`` and ``fk_per_query``. A conditioned method's K
  is chosen by the lowest median over trials of its validation ``cost_ratio_mean`` (its MSE is
  at the solver's tolerance; the mean sees the tail of the per-point ratios, the median does
  not); "best conditioned" is the to-tolerance variant (``+cond`` or ``+cond-top3``) of a
  non-oracle gate chosen that way.
* Statistics (:mod:`.stats`): mean, median, 95 % bootstrap interval over trials, failure rate
  (share of trials above 10x the cell's median). Claims compare *paired trials* -- the same
  trial's test tasks for every mode -- by the interval of the geometric-mean error ratio; the
  target "within 2x of split" is the claim A < 2 B. Every table is a spec of :mod:`.tables`
  rebuilt from ``results.csv``.
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake import composition as C, plotting
from taskmp_drake.study import composition_cell as CC
from taskmp_drake.study.context import cache_dir_of
from taskmp_drake.study.config import ConfigError, StudyConfig, option
from taskmp_drake.study.selection import Choice, candidates
from taskmp_drake.study.tables import claims_table, match, table
from taskmp_drake.subtask_demos import DEMONSTRATORS, VARIABILITY
from taskmp_drake.study.stats import describe
from taskmp_drake.tasks import SUB_TASKS

NAME = "composition"
#: Method of the selection rows (exhaustive FK-verified selection over the model's experts).
SELECTION_METHOD = "best-pair"
#: Gates reported beside the best non-oracle one (never chosen as it).
BESIDE = ("verified", "gaussian+combined") + CC.ORACLE_METHODS
#: Most trials: ``composition_cell.trial_seeds`` keeps the seeds of 50 trials per base seed disjoint.
MAX_TRIALS = 50


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["derived"], "selection units n_factors/mode/variability/n (derived from "
                         "the other options, see unit_key)", "strs", cli=False)
    components: list = option([2, 3, 4, 5], "components per factor (the single TaskMP has "
                              "n_factors times as many)", "ints", minimum=1, metavar="K")
    n_factors: list = option([2, 3], "numbers of sub-tasks: 2 (task1) and/or 3 (task3)", "ints",
                             minimum=2)
    n_per_primitive: list = option([50, 100, 200, 500], "demonstrations per primitive (per "
                                   "factor; the single TaskMP gets n_factors times as many)",
                                   "ints", minimum=2, metavar="N")
    variability: list = option(list(VARIABILITY), "sub-task demonstrator models of the "
                               "independent mode", "strs", choices=VARIABILITY)
    modes: list = option(list(CC.MODES), "training modes (reference: local IK and the full "
                         "solver, no model)", "strs", choices=CC.MODES)
    spatial_pose: bool = option(False, "also compose spatial-pose (iiwa14: position x "
                                "orientation) beside n_factors' task1 / task3", "bool")
    conditioning: list = option(list(C.CONDITIONING), "conditioned variants of every gate "
                                "(Gauss-Newton steps: +cond1, +cond2, +cond to tolerance; "
                                "+cond-top3: the gate's 3 best tuples, the cheapest kept)",
                                "strs", choices=tuple(C.CONDITIONING))
    factor_alone: bool = option(True, "add one factor alone conditioned on the whole combined "
                                "task (factor<m>+cond)", "bool")
    n_gate: int = option(500, "sampled combined tasks whose test-cycle errors label the gates",
                         "int", minimum=1)
    selection_components: list = option([3], "components per factor at which the covariance "
                                         "prior is selected", "ints", minimum=1, metavar="K")

    def check(self):
        bad = [m for m in self.n_factors if m not in CC.COMBINED]
        if bad:
            raise ConfigError("n_factors", f"expected some of {sorted(CC.COMBINED)}, got {bad}")
        if self.trials > MAX_TRIALS:
            raise ConfigError("trials", f"expected at most {MAX_TRIALS} (seed blocks of "
                                        f"composition_cell.trial_seeds), got {self.trials}")
        if max(self.components) > min(self.n_per_primitive):
            raise ConfigError("components", f"up to {max(self.components)} exceed the smallest "
                                            f"training set ({min(self.n_per_primitive)} per "
                                            "primitive)")
        if max(self.selection_components) > min(self.n_per_primitive):
            raise ConfigError("selection_components", f"{self.selection_components} exceed the "
                                                      f"smallest training set "
                                                      f"({min(self.n_per_primitive)})")
        derived = [u["key"] for u in units(self)]
        if self.tasks not in (["derived"], derived):
            raise ConfigError("tasks", "the composition study takes no task list: its selection "
                                       "units follow from n_factors, modes, variability and "
                                       "n_per_primitive")
        self.tasks = derived

    def seeds(self, trial):
        """The trial's seeds as the package reports them: ``train_seed`` is the combined
        training set's (the sub-task sets and the gate tasks have their own, see
        ``composition_cell.trial_seeds``)."""
        s = CC.trial_seeds(self.seed, trial)
        return {"train_seed": s["combined"], "validation_seed": s["validation"],
                "test_seed": s["test"], "model_seed": s["model"]}

    def dataset_specs(self):
        """The combined-task sets as the runner prepares every study's, ``(task, n, seed,
        split)``: the combined training sets (``train``) and the reference sets of the
        validation and test points (the runner generates the test ones only after the
        selection). The sub-task sets are no task's ``load_demos`` sets: the first cell that
        reads one generates it (:func:`prepare_datasets` warms the cache with all of them)."""
        n_max = max(self.n_per_primitive)
        combined = {m for m, _ in variants(self)} & {"single", "split"}
        out = []
        for t in range(self.trials):
            s = CC.trial_seeds(self.seed, t)
            for name in combined_tasks(self):
                if combined:
                    out.append((name, len(SUB_TASKS[name]) * n_max, s["combined"], "train"))
                out += [(name, self.n_validation, s["validation"], "validation"),
                        (name, self.n_test, s["test"], "test")]
        return list(dict.fromkeys(out))


CHOICES = (Choice("reg_covar", "reg_covar_grid", SELECTION_METHOD),)


def variants(cfg):
    """(mode, variability) pairs of the trained modes: ``none`` for the modes that read combined
    demonstrations, every demonstrator model for the independent mode."""
    out = [(m, "none") for m in cfg.modes if m not in ("independent", "reference")]
    if "independent" in cfg.modes:
        out += [("independent", v) for v in cfg.variability]
    return out


def combined_tasks(cfg):
    """The combined tasks of a configuration: task1 / task3 by ``n_factors``, then the extras."""
    return [CC.COMBINED[M] for M in cfg.n_factors] + (["spatial-pose"] if cfg.spatial_pose else [])


def unit_key(combined, mode, variability, n):
    """The selection unit's key, e.g. ``task3/independent/free-secondary-goal/200`` (``combined``
    a task name, or a number of factors for task1 / task3)."""
    name = CC.COMBINED[combined] if isinstance(combined, int) else combined
    return f"{name}/{mode}/{variability}/{n}"


def units(cfg):
    """Every (combined, mode, variability, n_per_primitive) with a trained model, with its key
    (the selection units; the reference mode has none, see :func:`reference_units`)."""
    return [{"combined": comb, "n_factors": len(SUB_TASKS[comb]), "mode": mode, "variability": var,
             "n": n, "key": unit_key(comb, mode, var, n)}
            for comb in combined_tasks(cfg) for mode, var in variants(cfg)
            for n in cfg.n_per_primitive]


def reference_units(cfg):
    """One model-free unit per combined task (mode ``reference``), if that mode is asked for."""
    if "reference" not in cfg.modes:
        return []
    return [{"combined": comb, "n_factors": len(SUB_TASKS[comb]), "mode": "reference",
             "variability": "none", "n": 0, "key": f"{comb}/reference"}
            for comb in combined_tasks(cfg)]


def dataset_requests(cfg, references=True):
    """Every (kind, ...) the cells load, de-duplicated. ``references=False``: without the
    reference sets of the validation and test points (the selection cells read none)."""
    n_max = max(cfg.n_per_primitive)
    out = []
    trained = {m for m, _ in variants(cfg)}
    for t in range(cfg.trials):
        s = CC.trial_seeds(cfg.seed, t)
        for name in combined_tasks(cfg):
            M = len(SUB_TASKS[name])
            if trained & {"single", "split"}:
                out.append(("combined", name, M * n_max, s["combined"]))
            if "independent" in cfg.modes:
                for v in cfg.variability:
                    out += [("sub", name, m, v, n_max, s["sub"][m]) for m in range(M)]
            if references:
                out += [("reference", name, cfg.n_validation, s["validation"]),
                        ("reference", name, cfg.n_test, s["test"])]
    return list(dict.fromkeys(out))


def prepare_datasets(cfg, cache_dir=None, progress=False, n_jobs=1, references=True):
    """Generate (or load) every demonstration set the cells read, in this process; seconds."""
    from tqdm.auto import tqdm

    start = time.perf_counter()
    load = CC.make_loader(cache_dir, cfg.demo_options(), n_jobs=n_jobs)
    for req in tqdm(dataset_requests(cfg, references), desc="datasets", unit="set",
                    disable=not progress):
        load(*req)
    return time.perf_counter() - start


def _cell(cfg, unit, trial, K, reg_covar, methods, splits):
    s = CC.trial_seeds(cfg.seed, trial)
    seeds = {k: v for k, v in s.items() if k not in ("validation", "test") or k in splits}
    p = {"study": NAME, "task": unit["key"], "mode": unit["mode"], "combined": unit["combined"],
         "n_factors": unit["n_factors"], "variability": unit["variability"], "n": unit["n"],
         "n_max": max(cfg.n_per_primitive), "n_components": K, "methods": list(methods),
         "model": cfg.model_options(reg_covar) if reg_covar is not None else {},
         "reg_covar": reg_covar,
         "criterion": cfg.criterion, "n_gate": cfg.n_gate, "seeds": seeds, "trial": trial,
         "demos": cfg.demo_options(), "splits": list(splits)}
    if "test" in splits:  # final cells: conditioned variants and optimality columns
        p.update(conditioning=list(cfg.conditioning), factor_alone=cfg.factor_alone,
                 optimality=True)
    for split in ("validation", "test"):
        if split in splits:
            p[f"n_{split}"] = getattr(cfg, f"n_{split}")
    return p


def _selection_methods(mode):
    return ["single/best-expert"] if mode == "single" else [SELECTION_METHOD]


# ---------------------------------------------------------------------------- selection


def selection_cells(cfg, run=None):
    """Per unit x prior x selection K x trial: fit on the training demonstrations, score
    ``best-pair`` on the validation tasks (no test seed, no gate labels). Building the list
    reads no data (the runner prepares :meth:`Config.dataset_specs`)."""
    return [_cell(cfg, u, t, K, v, _selection_methods(u["mode"]), ("validation",))
            for u in units(cfg) for v in candidates(cfg, CHOICES[0])
            for K in cfg.selection_components for t in range(cfg.trials)]


def selection_cell(p, run=None):
    """One selection cell: validation rows of the exhaustive selection (method ``best-pair``;
    the single TaskMP's ``single/best-expert`` is the same selection over its experts)."""
    rows = _run(p, run)
    for r in rows:
        r["method"] = SELECTION_METHOD
    return rows


# ---------------------------------------------------------------------------- cells


def cells(cfg, chosen, run=None):
    """The final cells (every split) at the chosen priors (building the list reads no data)."""
    out = [_cell(cfg, u, t, K, chosen["reg_covar"][u["key"]], CC.METHODS[u["mode"]], CC.SPLITS)
           for u in units(cfg) for K in cfg.components for t in range(cfg.trials)]
    # the model-free methods: one cell per combined task and trial (no K, no prior)
    out += [_cell(cfg, u, t, 0, None, CC.METHODS["reference"], ("validation", "test"))
            for u in reference_units(cfg) for t in range(cfg.trials)]
    return out


def _run(p, run):
    t0 = time.process_time()
    rows = CC.composition_cell(p, CC.make_loader(cache_dir_of(run), p["demos"]))
    cpu = time.process_time() - t0
    return [{**r, "task": p["task"], "reg_covar": p["reg_covar"], "cell_cpu_seconds": cpu}
            for r in rows]


def cell(p, run=None):
    """One final cell: a model of the unit, every gate of its mode, every split."""
    return _run(p, run)


# ---------------------------------------------------------------------------- report


def score_column(method):
    """The validation column a method's K is chosen by: ``cost_ratio_mean`` for a conditioned
    or model-free method (its task error sits at the solver's tolerance; the mean sees the
    tail of the per-point cost ratios, which the median does not), else ``mse``."""
    conditioned = C.is_conditioned(method)
    return "cost_ratio_mean" if conditioned or method in CC.METHODS["reference"] else "mse"


def converged_variants(cfg):
    """The conditioning suffixes run to tolerance (``+cond``, ``+cond-top3``) of a config."""
    return [v for v in cfg.conditioning if C.CONDITIONING[v][0] is None]


def _validation_score(rows, where, trials):
    """Median over trials of the validation score (:func:`score_column`), None unless every
    trial has a finite one."""
    col = score_column(where["method"])
    v = [r.get(col) for r in match(rows, {**where, "split": "validation"})]
    v = [x for x in v if x is not None]
    if len(v) != trials or not all(np.isfinite(v)):
        return None
    return float(np.median(v))


def select(rows, unit, methods, components, trials):
    """The (method, K) of ``methods`` x ``components`` with the lowest median validation score
    over trials (:func:`score_column`; ties: the earlier method, the smaller K); None if no
    candidate has every trial.

    Returns
    -------
    dict or None
        ``{"method", "n_components", "validation_median"}``.
    """
    best = None
    base = {"combined": unit["combined"], "mode": unit["mode"],
            "variability": unit["variability"], "n_per_primitive": unit["n"]}
    for m in methods:
        for K in sorted(components):
            score = _validation_score(rows, {**base, "method": m, "n_components": K}, trials)
            if score is not None and (best is None or score < best["validation_median"]):
                best = {"method": m, "n_components": K, "validation_median": score}
    return best


def non_oracle(mode):
    """The gates of a mode that "best non-oracle" chooses among."""
    return [m for m in CC.METHODS[mode] if m not in BESIDE]


def unit_methods(cfg, unit):
    """Every method a unit's final cells report (gates, their conditioned variants, factors)."""
    out = CC._methods_of(CC.METHODS[unit["mode"]], cfg.conditioning)
    if cfg.factor_alone and unit["mode"] in ("split", "independent"):
        out += C.factor_alone_methods(unit["n_factors"], cfg.conditioning)
    return out


def _where(unit, choice):
    return {"combined": unit["combined"], "mode": unit["mode"],
            "variability": unit["variability"], "n_per_primitive": unit["n"],
            "method": choice["method"], "n_components": choice["n_components"]}


def _label(unit):
    mode = unit["mode"] if unit["mode"] != "independent" else f"independent ({unit['variability']})"
    total = unit["n"] * (unit["n_factors"] if unit["mode"] != "split" else 1)
    return f"{mode}, n = {unit['n']} (total {total})"


def selections(cfg, rows):
    """Per unit: ``best`` (best non-oracle (method, K)), ``best_conditioned`` (the to-tolerance
    variant, ``+cond`` or ``+cond-top3``, of a non-oracle gate with the lowest validation mean
    cost ratio), ``best_conditioned_by`` ({to-tolerance suffix: that choice among the gates
    conditioned with that suffix alone}, the composition at each number of candidates m) and
    ``per_method`` ({method: choice}); per reference unit ``per_method`` at K = 0."""
    by_unit = {}
    for r in rows:
        by_unit.setdefault(r.get("task"), []).append(r)
    out = {}
    for u in units(cfg):
        mine = by_unit.get(u["key"], [])
        per = {m: select(mine, u, [m], cfg.components, cfg.trials) for m in unit_methods(cfg, u)}
        cond = [m + v for m in non_oracle(u["mode"]) for v in converged_variants(cfg)]
        out[u["key"]] = {"unit": u, "best": select(mine, u, non_oracle(u["mode"]), cfg.components,
                                                   cfg.trials),
                         "best_conditioned": select(mine, u, cond, cfg.components, cfg.trials)
                         if cond else None,
                         "best_conditioned_by": {
                             v: select(mine, u, [m + v for m in non_oracle(u["mode"])],
                                       cfg.components, cfg.trials)
                             for v in converged_variants(cfg)},
                         "per_method": {m: c for m, c in per.items() if c is not None}}
    for u in reference_units(cfg):
        mine = by_unit.get(u["key"], [])
        per = {m: select(mine, u, [m], [0], cfg.trials) for m in CC.METHODS["reference"]}
        out[u["key"]] = {"unit": u, "best": None, "best_conditioned": None,
                         "best_conditioned_by": {}, "per_method": {m: c for m, c in per.items() if c is not None}}
    return out


STAT_COLUMNS = [("trials", {}, "n"), ("mean [95 % CI]", {}, "mean_ci"), ("median", {}, "median"),
                ("failed (> 10x median)", {}, "failure_rate")]
#: Columns of the conditioning tables (label, per-trial column): medians over trials.
OPTIMALITY_VALUES = (("solved (task MSE <= 1e-10)", "solved"),
                     ("cost ratio: median", "cost_ratio_median"),
                     ("cost ratio: 95th pct.", "cost_ratio_p95"),
                     ("cost ratio: mean", "cost_ratio_mean"), ("branch ok", "branch_ok"),
                     ("us / query (wall)", "us_per_query"), ("CPU us / query", "cpu_us_per_query"),
                     ("FK / query", "fk_per_query"), ("test MSE", "mse"))
OPTIMALITY_COLUMNS = [("trials", {}, "n", "solved")] + [
    (label, {}, "median", col) for label, col in OPTIMALITY_VALUES]


def _tables(cfg, sel):
    out = []
    test = {"split": "test"}
    n_top = max(cfg.n_per_primitive)
    for comb in combined_tasks(cfg):
        M = len(SUB_TASKS[comb])
        mine = [e for e in sel.values() if e["unit"]["combined"] == comb
                and e["unit"]["mode"] != "reference"]
        rows = [(f"{_label(e['unit'])}: {e['best']['method']} (K = {e['best']['n_components']})",
                 _where(e["unit"], e["best"])) for e in mine if e["best"]]
        out.append(table(f"{comb} ({M} sub-tasks): test MSE of the best non-oracle gate "
                         "and K (chosen on validation), statistics over trials", test, rows,
                         STAT_COLUMNS, row_label="mode, demonstrations per primitive: gate (K)"))
        rows = [(f"{_label(e['unit'])}: {m} (K = {c['n_components']})", _where(e["unit"], c))
                for e in mine if e["unit"]["n"] == n_top for m, c in e["per_method"].items()
                if not C.is_conditioned(m)]
        out.append(table(f"{comb} ({M} sub-tasks), n = {n_top} per primitive: test MSE "
                         "of every gate at its validation-chosen K (oracle, verified and "
                         "gaussian+combined included)", test, rows, STAT_COLUMNS,
                         row_label="mode: gate (K)"))
        rows = []
        for e in sel.values():
            u = e["unit"]
            if u["combined"] != comb or (u["mode"] != "reference" and u["n"] != n_top):
                continue
            label = "reference" if u["mode"] == "reference" else _label(u)
            bc = e["best_conditioned"]
            if bc:  # the conditioned composition of the claims, chosen on validation
                rows.append((f"{label}: best conditioned = {bc['method']} "
                             f"(K = {bc['n_components']})", _where(u, bc)))
            for m, c in e["per_method"].items():
                if u["mode"] == "reference" or C.is_conditioned(m) \
                        or (e["best"] and m == e["best"]["method"]):
                    rows.append((f"{label}: {m} (K = {c['n_components']})", _where(u, c)))
        if rows:
            out.append(table(f"{comb} ({M} sub-tasks), n = {n_top} per primitive: conditioned "
                             "and model-free methods (K chosen by the validation mean cost ratio), "
                             "medians over trials of per-trial values", test, rows,
                             OPTIMALITY_COLUMNS, value="cost_ratio_median",
                             row_label="mode: method (K)",
                             note="cost ratio = int |q''|^2 of the prediction / that of the "
                                  "combined task's optimal demonstration at the same x, per "
                                  "test point (per-trial median and 95th percentile); branch ok "
                                  "= share of test points whose via posture is within 0.5 rad "
                                  "(every joint) of the optimum's; us / query is wall time "
                                  "(shared machine), the full solver's at its generation"))
    return out


def _kind(var):
    """How a demonstrator model's rows count: evidence of reuse only for independent sub-tasks."""
    d = DEMONSTRATORS[var]
    return ("reference (combined-task motions)" if d.reference else
            "reuse" if d.independent else "thesis's setting (line sub-tasks)")


def _claims(cfg, sel):
    """Paired claims of issue 11's targets (MSE) and issue 20's (cost ratio, conditioned)."""
    n_top = max(cfg.n_per_primitive)
    test = {"split": "test"}
    claims, cost_claims = [], []

    def side(comb, mode, var, n, key="best"):
        e = sel.get(unit_key(comb, mode, var, n))
        return None if e is None or e[key] is None else {**test, **_where(e["unit"], e[key])}

    def method_side(comb, mode, var, n, method):
        e = sel.get(unit_key(comb, mode, var, n) if mode != "reference" else f"{comb}/reference")
        c = None if e is None else e["per_method"].get(method)
        return None if c is None else {**test, **_where(e["unit"], c)}

    variabilities = cfg.variability if "independent" in cfg.modes else []
    for comb in combined_tasks(cfg):
        M = len(SUB_TASKS[comb])
        name = f"{comb} ({M} sub-tasks)"
        for var in variabilities:
            a, b = side(comb, "independent", var, n_top), side(comb, "split", "none", n_top)
            if a and b:
                claims.append((f"target: {name}, independent ({var}; {_kind(var)}) within 2x of "
                               f"split, n = {n_top} per primitive (A < 2 B)", a, b, 2.0))
        for var in variabilities:
            for n in cfg.n_per_primitive:
                a, b = side(comb, "independent", var, n), side(comb, "single", "none", n)
                if a and b:
                    claims.append((f"{'target' if M == 3 and n <= 200 else 'ours'}: {name}, "
                                   f"independent ({var}; {_kind(var)}) below a single TaskMP at "
                                   f"equal total demonstrations, n = {n} per primitive", a, b))
        for n in cfg.n_per_primitive:
            a, b = side(comb, "split", "none", n), side(comb, "single", "none", n)
            if a and b:
                claims.append((f"ours: {name}, split below a single TaskMP with {M}x its "
                               f"demonstrations, n = {n}", a, b))
        for var in variabilities:
            cost_claims += _cost_claims(cfg, sel, comb, var, method_side)
    out = [claims_table("Claims of the composition study (paired trials: the same test tasks "
                        "in every mode)", claims)]
    if cost_claims:
        out.append(claims_table("Claims on the conditioned composition: median cost ratio per "
                                "trial (paired trials)", cost_claims, value="cost_ratio_median"))
    return out


def _cost_claims(cfg, sel, comb, var, method_side):
    """Issue 20's cost-ratio claims of one (combined task, demonstrator model), at equal budget:
    per to-tolerance variant (m candidates), the composition's best gate with that variant
    against each factor alone with the same variant (same m, ranking and FK accounting) and
    against the single-start local IK solve (m = 1 by definition, labelled)."""
    n_top = max(cfg.n_per_primitive)
    M = len(SUB_TASKS[comb])
    e = sel.get(unit_key(comb, "independent", var, n_top))
    out = []
    for v in converged_variants(cfg):
        c = None if e is None else e["best_conditioned_by"].get(v)
        if c is None:
            continue
        a = {"split": "test", **_where(e["unit"], c)}
        m = C.CONDITIONING[v][1]
        budget = f"m = {m} candidate{'s' if m > 1 else ''}"
        others = [(f"factor {f} alone, conditioned ({v}, {budget})",
                   method_side(comb, "independent", var, n_top, C.factor_method(f, v)))
                  for f in range(M)]
        others.append(("local IK from the rest posture (one start)",
                       method_side(comb, "reference", "none", 0, "local-ik")))
        for what, b in others:
            if b:
                out.append((f"target: {comb} ({M} sub-tasks), independent ({var}; {_kind(var)}), "
                            f"conditioned composition ({v}, {budget}) below {what} in median "
                            f"cost ratio, n = {n_top} per primitive", a, b))
    return out


def _curves(cfg, sel, rows, comb):
    var_colours = {"deterministic": "tab:red", "hidden-label": "tab:gray",
                   "nominal-posture": "tab:orange", "free-secondary-goal": "tab:green",
                   "point-nominal-posture": "tab:olive", "point-deterministic": "tab:brown"}
    styles = {"single": {"color": plotting.COLOURS["single"], "linestyle": "--", "marker": "s"},
              "split": {"color": "tab:blue", "linestyle": "-", "marker": "o"}}
    curves = []
    for mode, var in variants(cfg):
        pts = []
        for n in cfg.n_per_primitive:
            e = sel[unit_key(comb, mode, var, n)]
            if e["best"]:
                d = describe([r["mse"] for r in match(rows, {"split": "test",
                                                             **_where(e["unit"], e["best"])})])
                if d:
                    pts.append((n, d["mean"]))
        if not pts:
            continue
        xs, ys = zip(*pts)
        label = mode if mode != "independent" else f"independent ({var})"
        style = styles.get(mode) or {"color": var_colours.get(var, "tab:gray"), "linestyle": "-",
                                     "marker": "^"}
        curves.append({"label": label, "x": np.array(xs, float), "mean": np.array(ys, float),
                       "std": None, "style": style})
    return curves


def report(cfg, run_dir, rows, log, run=None):
    """The error-vs-demonstrations figure (curves also in the logs) and the summary section."""

    sel = selections(cfg, rows)
    panels = []
    for comb in combined_tasks(cfg):
        curves = _curves(cfg, sel, rows, comb)
        panels.append({"curves": curves, "title": f"{comb}: {len(SUB_TASKS[comb])} sub-tasks",
                       "error_bars": False, "xlabel": "demonstrations per primitive"})
        for c in curves:
            log.log_scalars(f"curves/{comb}/{c['label'].replace(' ', '_')}",
                            c["x"].astype(int), c["mean"], timeline="n_per_primitive",
                            names=[c["label"]])
    log.log_json("/composition/selected", {k: {"best": e["best"], "best_conditioned":
                                               e["best_conditioned"], "per_method": e["per_method"],
                                               "best_conditioned_by": e["best_conditioned_by"]}
                                           for k, e in sel.items()})
    figures = [plotting.figure_curves(
        run_dir / "composition_error_vs_demos.png", panels,
        title="test MSE (validation-selected gate and K) vs demonstrations per primitive",
        xlabel="demonstrations per primitive")]
    text = ["Thesis: \"if the primitives A and B are able to solve two separate tasks, it is "
            "possible to solve all combinations of these single tasks by the combination of the "
            "two primitives\".",
            "Modes at equal total demonstrations: *single* = one TaskMP on n_factors x n combined "
            "demonstrations with n_factors x K components; *split* = the product of TaskMPs all "
            "trained on the same n combined demonstrations; *independent* = each factor trained "
            "only on its own n sub-task demonstrations (demonstrator model in brackets), gates "
            "labelled by forward kinematics at sampled combined tasks, no combined demonstration "
            "read (except `gaussian+combined`, reported beside). The covariance prior is chosen "
            "per row unit on validation (see the selection), the gate and K on the validation "
            "rows of the final cells (lowest median over trials); `best-pair` / "
            "`single/best-expert` (exhaustive FK-verified selection, K^n_factors test-cycle "
            "evaluations per query) and `verified` are never chosen as the best non-oracle gate.",
            "Demonstrator models: only those on sub-tasks that constrain their own point "
            "(`free-secondary-goal`, `point-nominal-posture`, `point-deterministic`) test reuse; "
            "the line sub-tasks (`deterministic`, `nominal-posture`) are the thesis's setting, "
            "in which every sub-task demonstration already meets the combined task, and "
            "`hidden-label` (combined-task motions with the other labels dropped) is a "
            "reference row, never evidence of reuse.",
            "Conditioned methods (`+cond1`, `+cond2`: Gauss-Newton steps; `+cond`: to "
            "tolerance; `+cond-top3`: the gate's three best tuples conditioned to tolerance, "
            "the one with the lowest trajectory cost that meets the task kept) condition the gate's chosen Gaussian on the combined task through the "
            "arm's kinematics in the metric of its covariance; `factor<m>+cond` conditions one "
            "factor's own prediction (its gating's single choice) and `factor<m>+cond-top3` its "
            "gating's three best experts, ranked, checked and counted like the composition's "
            "(equal budget: the claims compare the two at the same number of candidates); "
            "`local-ik` runs Gauss-Newton from the rest posture; "
            "`full-solver` is the demonstration solver (cost ratio 1 by definition)."]
    return figures, [{"title": "Composition of separately trained TaskMPs", "text": text,
                      "tables": _tables(cfg, sel) + _claims(cfg, sel)}]
