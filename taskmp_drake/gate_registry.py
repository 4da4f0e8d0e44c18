"""The registry of gates: name -> how to build the gate, its cost, colour and label.

It lives apart from :mod:`taskmp_drake.gates` (which needs scikit-learn) so that what only reads
the names, colours and labels -- the study configurations' choices, the ``taskmp study --help``
page, the figures' legends -- loads no estimator. An entry's ``make`` imports
:mod:`taskmp_drake.gates` when a gate is built. :data:`taskmp_drake.gates.GATES` is this same
dictionary; adding a gate is its class in ``gates`` plus one entry here.
"""


class GateEntry:
    """One registered gate: how to build it and what it costs.

    Attributes
    ----------
    make : callable
        ``make(ctx) -> unfitted gate``; ``ctx`` is a dict with ``task``, ``basis``, ``criterion``,
        ``random_state``, ``n_train`` and gate options (``knn_neighbors``, ``n_candidates``, and
        for the Gaussian gates ``reg_covar`` and ``standardize``, as the source TaskMPs use them).
        The gate is then fitted as every gate is: ``gate.fit(source, X, W, errors)``.
    needs_errors : bool
        The fit needs the training points' (n, P) error table (:func:`taskmp_drake.gates.pair_errors`).
    fk_per_query : callable
        ``fk_per_query(P, ctx) -> int``: test-cycle (forward-kinematics) evaluations per query
        point (P for the exhaustive oracle, m for the verified top-m gate, 0 for learned gates).
    colour : str
        One matplotlib colour per gate in every figure.
    label : str
        One line for tables and legends.
    """

    __slots__ = ("make", "needs_errors", "fk_per_query", "colour", "label")

    def __init__(self, make, needs_errors, fk_per_query, colour, label) -> None:
        self.make, self.needs_errors, self.fk_per_query = make, needs_errors, fk_per_query
        self.colour, self.label = colour, label


def _maker(name):
    """``make(ctx)`` calling ``taskmp_drake.gates.<name>(ctx)``, importing the module then."""

    def make(ctx):
        from taskmp_drake import gates

        return getattr(gates, name)(ctx)

    make.__name__ = make.__qualname__ = name
    return make


def _no_fk(P, ctx):
    return 0


#: Gate name -> :class:`GateEntry`. Studies, their configuration's choices and the figures read
#: this; adding a gate is one entry here.
GATES = {
    "product-of-gatings": GateEntry(_maker("_make_product_of_gatings"), False, _no_fk,
                                    "tab:purple", "product of the factors' gatings (Eq. 42)"),
    "gaussian": GateEntry(_maker("_make_gaussian"), False, _no_fk, "tab:red",
                          "re-learned Gaussian gating (Eq. 43-46)"),
    "knn": GateEntry(_maker("_make_knn"), True, _no_fk, "tab:blue", "KNN over best-pair labels"),
    "discriminative": GateEntry(_maker("_make_discriminative"), True, _no_fk, "tab:orange",
                                "discriminative (regression of log pair errors)"),
    "verified": GateEntry(_maker("_make_verified"), False,
                          lambda P, ctx: min(int(ctx.get("n_candidates", 3)), P), "tab:cyan",
                          "Gaussian gate's top-m pairs verified by the test cycle"),
    "best-pair": GateEntry(_maker("_make_best_pair"), False, lambda P, ctx: P, "tab:green",
                           "exhaustive FK-verified selection (every pair, the 'oracle')"),
}
