"""What a study cell is given besides its parameters: the run context and its typed gate options.

A cell's parameters (a dict) are what its key hashes; everything else a cell needs travels
explicitly: the :class:`RunContext` (where the demonstration cache is, how many processes the
parent may use) is passed to every cell function as ``cell(p, run)``, and the typed options of its
gates (:class:`~taskmp_drake.gate_registry.GateConfig`) are built from its parameters inside the
cell (:func:`gate_config`), never serialised into them.
"""

from dataclasses import dataclass

from taskmp_drake.gate_registry import GateConfig

__all__ = ["RunContext", "cache_dir_of", "gate_config"]


@dataclass(frozen=True)
class RunContext:
    """Where and how a run's cells compute (not part of any cell key or the run's identity).

    Attributes
    ----------
    cache_dir : str or None
        Demonstration cache folder (None: the demos default,
        :func:`taskmp_drake.demos.default_cache_dir`).
    n_jobs : int or None
        Processes the parent may use to generate datasets before a sweep (None or -1: all cores).
    """

    cache_dir: str | None = None
    n_jobs: int | None = None

    def __post_init__(self):
        if self.cache_dir is not None and not isinstance(self.cache_dir, str):
            object.__setattr__(self, "cache_dir", str(self.cache_dir))


def cache_dir_of(run):
    """The demonstration cache folder of run context ``run`` (None: no run context, the demos
    default folder)."""
    return None if run is None else run.cache_dir


def gate_config(p, **given):
    """The typed gate options of a cell from its parameters ``p``: criterion and model seed, the
    TaskMPs' covariance prior in their meaning (``p["model"]``: the chosen ``reg_covar``,
    standardised as the models are) and, where the cell has them, the KNN neighbours and the
    verified gate's candidates; ``given`` overrides (e.g. ``knn_neighbors`` of a selection grid)."""
    options = {"criterion": p["criterion"], "random_state": p["model_seed"]}
    if "model" in p:
        options.update(reg_covar=p["model"]["reg_covar"], standardize=p["model"]["standardize"])
    for name in ("knn_neighbors", "n_candidates"):
        if name in p:
            options[name] = p[name]
    options.update(given)
    return GateConfig(**options)
