"""The registry of gates: name -> how to build the gate from its typed options, its cost, colour
and label.

It lives apart from :mod:`taskmp_drake.gates` (which needs scikit-learn) so that what only reads
the names, colours and labels -- the study configurations' choices, the ``taskmp study --help``
page, the figures' legends -- loads no estimator. An entry's builder is imported when a gate is
built. :data:`taskmp_drake.gates.GATES` is this same registry.

Adding a gate is one file: the gate class plus one call ::

    from taskmp_drake.gate_registry import GATES, GateEntry

    GATES.register("my-gate", GateEntry(lambda config, task, basis, n_train: MyGate(),
                                        colour="tab:brown", label="my gate"))

Studies build every gate the same way (:func:`taskmp_drake.gates.fit_gate`): from a
:class:`GateConfig` (built from the cell's parameters), the task and basis of the demonstrations
and the number of training points, then ``gate.fit(source, X, W, errors)``.
"""

from dataclasses import dataclass

from taskmp_drake.registry import Registry, resolve

__all__ = ["GATES", "GateConfig", "GateEntry"]


@dataclass(frozen=True)
class GateConfig:
    """The options a registered gate is built from (a study builds one per cell).

    ``None`` means *not given*: a gate that needs an option not given refuses to build
    (:meth:`need`) instead of taking a silent default.

    Attributes
    ----------
    criterion : {"constraint", "task"}
        The test-cycle error that labels best pairs and that verifying gates minimise.
    random_state : int or None
        Seed of gates that draw random numbers (the cell's model seed).
    reg_covar, standardize : float, bool
        Covariance prior of a re-learned Gaussian gate, in the meaning the study's TaskMPs give it
        (the chosen prior and the models' standardisation).
    knn_neighbors : int
        Neighbours of the KNN gate (capped at the training points).
    n_candidates : int
        Pairs the verified gate checks by the test cycle.
    """

    criterion: str
    random_state: int | None = None
    reg_covar: float | None = None
    standardize: bool | None = None
    knn_neighbors: int | None = None
    n_candidates: int | None = None

    def need(self, gate, *names):
        """The values of options ``names`` (a tuple), ValueError naming the first not given."""
        values = tuple(getattr(self, n) for n in names)
        for n, v in zip(names, values):
            if v is None:
                raise ValueError(f"the {gate!r} gate needs GateConfig.{n}; it was not given")
        return values


def _no_fk(P, config):
    return 0


class GateEntry:
    """One registered gate: how to build it and what it costs.

    Parameters
    ----------
    build : callable or str
        ``build(config: GateConfig, task, basis, n_train) -> unfitted gate``, or a lazy
        ``"module:attribute"`` naming one (imported when a gate is built). The gate is then fitted
        as every gate is: ``gate.fit(source, X, W, errors)``.
    needs_errors : bool
        The fit needs the training points' (n, P) error table (:func:`taskmp_drake.gates.pair_errors`).
    fk_per_query : callable, optional
        ``fk_per_query(P, config) -> int``: test-cycle (forward-kinematics) evaluations per query
        point (P for the exhaustive oracle, m for the verified top-m gate; default 0, a learned gate).
    colour : str
        One matplotlib colour per gate in every figure.
    label : str
        One line for tables and legends.
    """

    __slots__ = ("_build", "needs_errors", "_fk", "colour", "label")

    def __init__(self, build, needs_errors=False, fk_per_query=None, colour="tab:gray",
                 label="") -> None:
        self._build, self.needs_errors = build, bool(needs_errors)
        self._fk = _no_fk if fk_per_query is None else fk_per_query
        self.colour, self.label = colour, label

    def build(self, config, task, basis, n_train):
        """The unfitted gate of ``config`` (a :class:`GateConfig`)."""
        if not isinstance(config, GateConfig):
            raise TypeError(f"expected a GateConfig, got {type(config).__name__}")
        return resolve(self._build)(config, task, basis, n_train)

    def fk_per_query(self, P, config):
        """Test-cycle evaluations per query point with P pairs (``config`` a :class:`GateConfig`)."""
        if not isinstance(config, GateConfig):
            raise TypeError(f"expected a GateConfig, got {type(config).__name__}")
        return int(self._fk(P, config))


def _builder(name):
    return f"taskmp_drake.gates.building:{name}"


#: Gate name -> :class:`GateEntry` (a :class:`~taskmp_drake.registry.Registry`). Studies, their
#: configuration's choices and the figures read this.
GATES = Registry("gate", {
    "product-of-gatings": GateEntry(_builder("make_product_of_gatings"), False, None,
                                    "tab:purple", "product of the factors' gatings (Eq. 42)"),
    "gaussian": GateEntry(_builder("make_gaussian"), False, None, "tab:red",
                          "re-learned Gaussian gating (Eq. 43-46)"),
    "knn": GateEntry(_builder("make_knn"), True, None, "tab:blue", "KNN over best-pair labels"),
    "discriminative": GateEntry(_builder("make_discriminative"), True, None, "tab:orange",
                                "discriminative (regression of log pair errors)"),
    "verified": GateEntry(_builder("make_verified"), False,
                          lambda P, config: min(int(config.need("verified", "n_candidates")[0]), P),
                          "tab:cyan", "Gaussian gate's top-m pairs verified by the test cycle"),
    "best-pair": GateEntry(_builder("make_best_pair"), False, lambda P, config: P, "tab:green",
                           "exhaustive FK-verified selection (every pair, the 'oracle')"),
})
