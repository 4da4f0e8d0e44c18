"""scikit-learn's own estimator checks on every estimator of the package (no expected failures).

TaskMP, ProductTaskMP and ProductOfMixtures are fitted on (X, y = W). A gate is fitted for an
expert source: in scikit-learn's form ``fit(X, y)`` the source is the gate's ``source``
parameter, here an unfitted small TaskMP that the gate clones and fits on (X, y) (the checks
pass data of many widths, so no fitted source could serve them all). The oracle and the verified
gate need a test-cycle error; ``_weight_norm_error`` stands in for forward kinematics.
Small K and max_iter keep the whole run fast; tol > 0 so that tiny data converge.
"""

import numpy as np
from sklearn.base import clone
from sklearn.utils.estimator_checks import parametrize_with_checks

from taskmp_drake.expert_learning import ProductOfMixtures
from taskmp_drake.gates import (
    DiscriminativeGate,
    GaussianGate,
    KNNGate,
    OracleGate,
    ProductOfGatingsGate,
    VerifiedGate,
)
from taskmp_drake.product import ProductTaskMP
from taskmp_drake.taskmp import TaskMP


def _weight_norm_error(W_pred, X):
    """A stand-in test-cycle error: |w|^2 of every candidate mean, (n, m)."""
    return np.sum(np.asarray(W_pred) ** 2, axis=-1)


def _source():
    return TaskMP(n_components=2, max_iter=5, tol=1e-3, reg_covar=1e-3, random_state=0)


ESTIMATORS = [
    TaskMP(n_components=2, max_iter=20, tol=1e-3, reg_covar=1e-3, random_state=0),
    ProductTaskMP(n_components=2, taskmp_params=dict(max_iter=5, tol=1e-3, reg_covar=1e-3),
                  random_state=0),
    ProductOfMixtures(n_components=(2, 2), max_iter=2, reg=1e-3, reg_covar=1e-3,
                      init_kwargs=dict(max_iter=5, tol=1e-3), random_state=0),
    ProductOfGatingsGate(source=_source()),
    GaussianGate(max_iter=5, tol=1e-3, reg_covar=1e-3, source=_source()),
    KNNGate(n_neighbors=1, source=_source()),
    DiscriminativeGate(n_neighbors=1, source=_source()),
    DiscriminativeGate(method="classifier", degree=1, source=_source()),
    OracleGate(error_fn=_weight_norm_error, source=_source()),
    VerifiedGate(ProductOfGatingsGate(), n_candidates=1, error_fn=_weight_norm_error, source=_source()),
]


@parametrize_with_checks(ESTIMATORS)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def test_every_estimator_clones_and_takes_verbose():
    for est in ESTIMATORS:
        params = est.get_params(deep=False)
        assert "verbose" in params, type(est).__name__
        again = clone(est).set_params(verbose=1)
        assert again.get_params(deep=False)["verbose"] == 1
    clone(ProductTaskMP())  # raised AttributeError 'n_components_' before


def test_sklearn_form_of_a_gate_matches_the_source_form():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(60, 2))
    W = np.column_stack([np.sin(3 * X[:, 0]), X[:, 1] ** 2, X.sum(axis=1)])
    source = _source().fit(X, W)
    E = np.sum((source.expert_means(X) - W[:, None, :]) ** 2, axis=2)
    # a fitted source is used as it is; fit(X, y) labels by the nearest pair mean when no errors
    a = KNNGate(source=source).fit(X, W)
    b = KNNGate().fit(source, X, errors=E)
    np.testing.assert_array_equal(a.choose(X), b.choose(X))
    np.testing.assert_array_equal(a.choose(X), np.argmin(E, axis=1))
    # an unfitted source is cloned and fitted on (X, y): same model as fitting it directly
    c = GaussianGate(max_iter=5, source=_source()).fit(X, W)
    d = GaussianGate(max_iter=5).fit(source, X, W)
    np.testing.assert_allclose(c.log_pair_proba(X), d.log_pair_proba(X))
    assert c.source.__dict__.get("betas_") is None  # the parameter was not fitted in place


def test_library_functions_are_quiet_by_default():
    import inspect

    from taskmp_drake import demos, sweep
    from taskmp_drake.study import data, prepare_datasets, runner

    for fn in (demos.generate_demos, sweep.run_sweep, data.prepare, prepare_datasets, runner.run):
        assert inspect.signature(fn).parameters["progress"].default is False, fn.__qualname__
