"""Building and fitting registered gates from their typed options (the one path every study uses).

The builders of the registry's entries (:data:`taskmp_drake.gate_registry.GATES`) take a
:class:`~taskmp_drake.gate_registry.GateConfig`, the task and basis of the demonstrations and the
number of training points; :func:`fit_gate` builds a registered gate by name and fits it.
"""

from taskmp_drake.gate_registry import GATES
from taskmp_drake.gates.learned import DiscriminativeGate, GaussianGate, KNNGate, ProductOfGatingsGate
from taskmp_drake.gates.test_cycle import pair_errors
from taskmp_drake.gates.verified import OracleGate, VerifiedGate


def make_knn(config, task, basis, n_train):
    (k,) = config.need("knn", "knn_neighbors")
    return KNNGate(n_neighbors=min(int(k), int(n_train)), weights="distance")


def make_gaussian(config, task, basis, n_train):
    # the study's covariance prior, in the meaning the TaskMPs of the study give it
    reg_covar, standardize = config.need("gaussian", "reg_covar", "standardize")
    return GaussianGate(reg_covar=float(reg_covar), standardize=bool(standardize),
                        random_state=config.random_state)


def make_verified(config, task, basis, n_train):
    inner = make_gaussian(config, task, basis, n_train)
    (m,) = config.need("verified", "n_candidates")
    return VerifiedGate(inner, n_candidates=int(m), task=task, basis=basis,
                        criterion=config.criterion)


def make_product_of_gatings(config, task, basis, n_train):
    return ProductOfGatingsGate()


def make_discriminative(config, task, basis, n_train):
    return DiscriminativeGate(random_state=config.random_state)


def make_best_pair(config, task, basis, n_train):
    return OracleGate(task, basis, criterion=config.criterion)


def fit_gate(name, source, X, W, config, task, basis, errors_cache=None):
    """Build registered gate ``name`` from ``config`` and fit it on the training points (X, W).

    ``errors_cache``: a dict holding the (n, P) training error table once computed, so several
    gates of one cell share one computation.

    Returns
    -------
    gate, entry
        The fitted gate and its :class:`~taskmp_drake.gate_registry.GateEntry`.
    """
    entry = GATES.get(name)
    errors = None
    if entry.needs_errors:
        cache = {} if errors_cache is None else errors_cache
        if "errors" not in cache:
            cache["errors"] = pair_errors(source, X, task, basis, criterion=config.criterion)
        errors = cache["errors"]
    gate = entry.build(config, task, basis, len(X)).fit(source, X, W, errors)
    return gate, entry
