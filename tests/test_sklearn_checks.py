"""scikit-learn's own estimator checks on TaskMP (no expected failures)."""

from sklearn.utils.estimator_checks import parametrize_with_checks

from taskmp_drake.taskmp import TaskMP


# small K and max_iter keep the whole check run fast; tol > 0 so that tiny data converge
@parametrize_with_checks([TaskMP(n_components=2, max_iter=20, tol=1e-3, reg_covar=1e-3, random_state=0)])
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)
