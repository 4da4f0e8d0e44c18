"""Composition of separately trained TaskMPs: independent vs split vs single (issue 11).

Rows ``mode`` in {single, split, independent} x ``variability`` (the sub-task demonstrator models
of ``taskmp_drake.subtask_demos``, independent mode only; ``none`` otherwise) x ``n_factors`` in
{2 (Task1), 3 (Task3)} x demonstrations per primitive x components per factor x method x split,
at equal *total* demonstrations (see ``taskmp_drake.composition``). The cells, statistics and the
summary text are :mod:`taskmp_drake.composition_study`; this module plugs them into the study
package.

Protocol. Every trial has its own seeds for the combined training set, each sub-task set, the
sampled combined tasks that label the gates, the validation tasks and the test tasks
(``composition.trial_seeds``; the package's train / validation / test seed lists of
``config.json`` are not used by this study's cells). The gate and the number of components are
chosen per (mode, variability, n_factors, n) on the validation tasks only, in the report, and the
test error is reported at that choice; the covariance prior is fixed (``reg_covar``, the studies'
3e-2), so there are no selection cells. Intervals are bootstrap intervals over test points pooled
over trials (paired between modes: the same test tasks), failure rate = share of test points with
squared task error above 0.01 m^2.
"""

from dataclasses import dataclass

from taskmp_drake.composition import COMBINED, MODES
from taskmp_drake.study.config import ConfigError, StudyConfig, option
from taskmp_drake.subtask_demos import VARIABILITY

NAME = "composition"


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    n_factors: list = option([2, 3], "numbers of sub-tasks: 2 (task1) and/or 3 (task3)", "ints",
                             minimum=2)
    n_per_primitive: list = option([50, 100, 200, 500], "demonstrations per primitive (per "
                                   "factor; the single TaskMP gets n_factors times as many)",
                                   "ints", minimum=2, metavar="N")
    variability: list = option(list(VARIABILITY), "sub-task demonstrator models of the "
                               "independent mode", "strs", choices=VARIABILITY)
    modes: list = option(list(MODES), "training modes", "strs", choices=MODES)
    n_gate: int = option(500, "sampled combined tasks whose test-cycle errors label the gates",
                         "int", minimum=1)

    def check(self):
        bad = [m for m in self.n_factors if m not in COMBINED]
        if bad:
            raise ConfigError("n_factors", f"expected some of {sorted(COMBINED)}, got {bad}")
        if max(self.components) > min(self.n_per_primitive):
            raise ConfigError("components", f"up to {max(self.components)} exceed the smallest "
                                            f"training set ({min(self.n_per_primitive)} per "
                                            "primitive)")
        if self.reg_covar is None:
            raise ConfigError("reg_covar", "the composition study needs a fixed covariance prior "
                                           "(it has no selection cells)")

    def seeds(self, trial):
        """The trial's seeds as the package reports them: ``train_seed`` is the combined
        training set's (the sub-task sets and the gate tasks have their own, see
        ``composition.trial_seeds``)."""
        from taskmp_drake.composition import trial_seeds

        s = trial_seeds(self.seed, trial)
        return {"train_seed": s["combined"], "validation_seed": s["validation"],
                "test_seed": s["test"], "model_seed": s["model"]}

    def dataset_specs(self):
        # the sets are sub-task and combined sets of composition_study.dataset_requests,
        # generated in the parent by cells() before the sweep
        return []

    def study_dict(self):
        """The plain configuration dict of ``composition_study`` (its cells and summary)."""
        return {"n_factors": self.n_factors, "sizes": self.n_per_primitive,
                "components": self.components,
                "variability": self.variability, "modes": self.modes, "trials": self.trials,
                "n_gate": self.n_gate, "n_validation": self.n_validation, "n_test": self.n_test,
                "seed": self.seed, "criterion": self.criterion,
                "model": self.model_options(self.reg_covar), "demos": self.demo_options()}


CHOICES = ()


def selection_cells(cfg):
    return []


def selection_cell(p, cache_dir=None):  # pragma: no cover - no selection cells
    raise AssertionError("the composition study has no selection cells")


def cells(cfg, chosen):
    """The final cells; the demonstration sets they read are generated here, in the parent."""
    from taskmp_drake import composition_study as CS
    from taskmp_drake.study import data

    d = cfg.study_dict()
    CS.prepare_datasets(d, cache_dir=data._CACHE["dir"], progress=False)
    return CS.make_cells(d)


def cell(p, cache_dir=None):
    """One composition cell (``composition_study.cell``) reading the study's cache folder."""
    from taskmp_drake import composition_study as CS
    from taskmp_drake.study import data

    return CS.cell(p, cache_dir=data._CACHE["dir"] if cache_dir is None else cache_dir)


def report(cfg, run_dir, rows, log):
    """The error-vs-demonstrations figure, curves in the logs, and the summary section."""
    from taskmp_drake import composition_study as CS

    d = cfg.study_dict()
    table = CS.summarise(d, rows)
    figures = [CS.figure(d, table, run_dir, log)]
    log.log_json("/summary", {"markdown": CS.summary_markdown(d, table)})
    text = [CS.summary_markdown(d, table)]
    return figures, [{"title": "Composition of separately trained TaskMPs", "text": text,
                      "tables": []}]
