"""Baselines from outside the thesis: regressors and local IK a roboticist would try first.

Every baseline maps task variables ``x`` to ProMP weights ``w`` like a TaskMP, so the studies
evaluate it with the same test cycle (weights -> posture at t_v -> forward kinematics -> task
error). One registry, :data:`BASELINES` (name -> :class:`Baseline`); a study lists the names it
runs, nothing else names them.

* ``gp`` -- scikit-learn ``GaussianProcessRegressor``, Matern-5/2 ARD kernel times a constant
  plus a ``WhiteKernel``, x standardised, targets the principal coordinates of the training
  weights (:class:`_WeightCoordinates`), hyper-parameters by the marginal likelihood.
* ``mlp`` -- a small ``MLPRegressor`` (lbfgs), its size and L2 penalty chosen on the validation
  set's test-cycle task MSE.
* ``knn-regression`` -- distance-weighted k-nearest-neighbour regression of the weights, k chosen
  on the validation set.
* ``nearest+ik1``, ``nearest+ik2`` -- the nearest training demonstration's weights, then k
  Gauss-Newton steps (:func:`gauss_newton_steps`) on the via constraint through the arm's
  kinematics (k FK + Jacobian evaluations per query).
* ``online`` -- the demonstration solver itself on the query x (what the demonstrations are; its
  error is the representation floor plus the solver's residual).

Methods that read no forward kinematics at query time (``gp``, ``mlp``, ``knn-regression``) compare
with TaskMP's own gating; those that do (``nearest+ik*``, ``online``) with the FK-verified gates at
an equal FK budget (:attr:`Baseline.fk_per_query`).
"""

from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from taskmp_drake.conditioning import local_ik
from taskmp_drake.evaluation import task_errors
from taskmp_drake.registry import Registry

#: The demonstration settings the ``online`` baseline reproduces unless told otherwise: those of
#: :func:`taskmp_drake.demos.generate_demos` (a test checks they agree).
DEMO_N_TIMES, DEMO_RIDGE, DEMO_WEIGHT_FIT = 100, 1e-10, "via-exact"


@dataclass(frozen=True)
class BaselineContext:
    """What a baseline needs besides its data (typed; no option has a hidden default).

    ``task`` and ``basis`` define the test cycle, ``random_state`` seeds the model's own draws.
    The ``online`` baseline reruns the demonstration solver: ``solver_seed`` (None: the
    ``random_state``), ``n_times``, ``ridge`` and ``weight_fit`` are the demonstration set's
    settings, defaulting to :func:`~taskmp_drake.demos.generate_demos`'s.
    """

    task: Any
    basis: Any
    random_state: int
    solver_seed: Optional[int] = None
    n_times: int = DEMO_N_TIMES
    ridge: float = DEMO_RIDGE
    weight_fit: str = DEMO_WEIGHT_FIT

    @classmethod
    def of(cls, ctx):
        """``ctx`` as a :class:`BaselineContext` (a mapping of its fields is accepted)."""
        if isinstance(ctx, cls):
            return ctx
        if not isinstance(ctx, dict):
            raise TypeError(f"a baseline context must be a BaselineContext or a dict of its "
                            f"fields, got {type(ctx).__name__}")
        return cls(**ctx)


# ---------------------------------------------------------------------------- Gauss-Newton


def gauss_newton_steps(task, q, X, n_steps=1, limits=None):
    """``n_steps`` minimum-norm Gauss-Newton steps ``q <- q - J(q)^+ r(q)`` on the via constraint
    from postures q (N, n_links) at X (N, dim), clipped to ``limits`` (default: the task's
    ``joint_limits`` if it has them) after every step; one FK + Jacobian evaluation per step.
    The package's one Gauss-Newton stepper, :func:`taskmp_drake.conditioning.local_ik` with
    ``globalised=False``; returns q (N, n_links)."""
    return local_ik(task, X, q, steps=n_steps, limits=limits, globalised=False)[0]


def posture_shift_weights(basis, via_time):
    """Weights ``e`` (B,) of the optimal time profile with ``phi(t_v) . e = 1`` exactly: adding
    ``kron(dq, e)`` to a demonstration's weights moves its via posture by ``dq`` and keeps the
    profile's shape (the via-exact fit of ``s(t)``, :func:`taskmp_drake.demos.time_profile`)."""
    from taskmp_drake.demos import time_profile

    t = np.linspace(0.0, 1.0, 200)
    s = time_profile(t, via_time)[:, None]
    return basis.weights(t, s, via_times=[via_time], via_values=[[1.0]])


def with_ik(predict, task, basis, n_steps):
    """``predict`` (X -> W) followed by ``n_steps`` Gauss-Newton steps on the via constraint from
    its via posture; the posture change enters the weights as ``kron(dq, e)``
    (:func:`posture_shift_weights`), so the profile's shape is kept."""
    e = posture_shift_weights(basis, task.via_time)

    def corrected(X):
        W0 = np.asarray(predict(X), float)
        q0 = via_postures(task, basis, W0)
        q = gauss_newton_steps(task, q0, X, n_steps)
        return W0 + np.einsum("nd,b->ndb", q - q0, e).reshape(W0.shape)

    return corrected


def via_postures(task, basis, W):
    """Postures at t_v of weights W (N, n_links * B)."""
    B = basis.n_basis
    phi = basis.features(np.array([task.via_time]))[0]
    return np.asarray(W, float).reshape(len(W), task.n_links, B) @ phi


# ---------------------------------------------------------------------------- helpers


class _Standardiser:
    def fit(self, X):
        self.mean = X.mean(axis=0)
        self.scale = X.std(axis=0)
        self.scale[self.scale == 0] = 1.0
        return self

    def __call__(self, X):
        return (np.asarray(X, float) - self.mean) / self.scale


class _WeightCoordinates:
    """Centred weights in the principal directions of the training weights (rank ``r``: singular
    values above ``rtol`` times the largest). The optimal demonstrations' weights are
    ``kron(q_v, e)``, so r <= n_links and the map back is exact; regressing r coordinates instead
    of n_links * B weights keeps the multi-output GP's memory at O(n^2 r)."""

    def __init__(self, rtol=1e-10):
        self.rtol = rtol

    def fit(self, W):
        self.mean = W.mean(axis=0)
        _, s, Vt = np.linalg.svd(W - self.mean, full_matrices=False)
        r = max(1, int(np.sum(s > self.rtol * s[0]))) if s.size and s[0] > 0 else 1
        self.basis = Vt[:r]  # (r, dw)
        return self

    def forward(self, W):
        return (np.asarray(W, float) - self.mean) @ self.basis.T

    def back(self, Z):
        return self.mean + np.asarray(Z, float).reshape(len(Z), -1) @ self.basis


def _validation_mse(ctx, W, X):
    return float(np.mean(np.sum(task_errors(ctx.task, ctx.basis, W, X), axis=1)))


# ---------------------------------------------------------------------------- estimators


class GPBaseline:
    """GP regression of the weights' principal coordinates on standardised x."""

    def __init__(self, ctx):
        self.ctx = BaselineContext.of(ctx)

    def fit(self, X, W, X_val=None, W_val=None):
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        self.sx = _Standardiser().fit(X)
        self.coords = _WeightCoordinates().fit(W)
        d = X.shape[1]
        kernel = (ConstantKernel(1.0, (1e-3, 1e9))
                  * Matern(length_scale=np.ones(d), length_scale_bounds=(1e-2, 1e5), nu=2.5)
                  + WhiteKernel(1e-6, (1e-15, 1e-1)))
        self.gp = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=0,
                                           random_state=self.ctx.random_state)
        with warnings.catch_warnings(record=True) as caught:  # quiet library; bounds recorded
            warnings.simplefilter("always", ConvergenceWarning)
            self.gp.fit(self.sx(X), self.coords.forward(W))
        self.info = {"kernel": str(self.gp.kernel_),
                     "at_bound": [str(w.message).split(" is close")[0] for w in caught
                                  if issubclass(w.category, ConvergenceWarning)]}
        return self

    def predict(self, X):
        return self.coords.back(self.gp.predict(self.sx(X)))


class MLPBaseline:
    """A small MLP (lbfgs) on standardised x and standardised weight coordinates; size and L2
    penalty chosen on the validation set's test-cycle task MSE."""

    GRID = (((128,), 1e-5), ((64, 64), 1e-5), ((128,), 1e-3))

    def __init__(self, ctx):
        self.ctx = BaselineContext.of(ctx)

    def fit(self, X, W, X_val, W_val):
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPRegressor

        self.sx = _Standardiser().fit(X)
        self.coords = _WeightCoordinates().fit(W)
        Z = self.coords.forward(W)
        self.sz = _Standardiser().fit(Z)
        best = None
        for hidden, alpha in self.GRID:
            net = MLPRegressor(hidden_layer_sizes=hidden, alpha=alpha, solver="lbfgs", max_iter=1500,
                               random_state=self.ctx.random_state)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                net.fit(self.sx(X), self.sz(Z))
            self.net = net
            score = _validation_mse(self.ctx, self.predict(X_val), X_val)
            if best is None or score < best[0]:
                best = (score, net, hidden, alpha)
        self.net = best[1]
        self.info = {"hidden": list(best[2]), "alpha": best[3], "validation_mse": best[0]}
        return self

    def predict(self, X):
        Z = self.net.predict(self.sx(X)).reshape(len(X), -1)
        return self.coords.back(Z * self.sz.scale + self.sz.mean)


class KNNRegressionBaseline:
    """Distance-weighted KNN regression of the weights on standardised x, k chosen on validation."""

    GRID = (1, 2, 3, 5, 10, 20)

    def __init__(self, ctx):
        self.ctx = BaselineContext.of(ctx)

    def fit(self, X, W, X_val, W_val):
        from sklearn.neighbors import KNeighborsRegressor

        self.sx = _Standardiser().fit(X)
        best = None
        for k in self.GRID:
            if k > len(X):
                break
            self.model = KNeighborsRegressor(k, weights="distance").fit(self.sx(X), W)
            score = _validation_mse(self.ctx, self.predict(X_val), X_val)
            if best is None or score < best[0]:
                best = (score, self.model, k)
        self.model = best[1]
        self.info = {"n_neighbors": best[2], "validation_mse": best[0]}
        return self

    def predict(self, X):
        return self.model.predict(self.sx(X))


class NearestIKBaseline:
    """The nearest training demonstration (standardised x), then ``n_steps`` Gauss-Newton steps
    on the via constraint; the posture change enters the weights as ``kron(dq, e)``."""

    def __init__(self, ctx, n_steps):
        self.ctx, self.n_steps = BaselineContext.of(ctx), n_steps

    def fit(self, X, W, X_val=None, W_val=None):
        from sklearn.neighbors import NearestNeighbors

        self.sx = _Standardiser().fit(X)
        self.nn = NearestNeighbors(n_neighbors=1).fit(self.sx(X))
        self.W = np.asarray(W, float)
        self.predict = with_ik(self.nearest, self.ctx.task, self.ctx.basis, self.n_steps)
        self.info = {"n_steps": self.n_steps}
        return self

    def nearest(self, X):
        return self.W[self.nn.kneighbors(self.sx(X), return_distance=False)[:, 0]]


class OnlineBaseline:
    """The demonstration solver on the query x (no training data used)."""

    def __init__(self, ctx):
        self.ctx = BaselineContext.of(ctx)

    def fit(self, X=None, W=None, X_val=None, W_val=None):
        self.info = {}
        return self

    def predict(self, X):
        from taskmp_drake.demos import fit_weights, solve_postures, time_profile

        ctx = self.ctx
        task, basis = ctx.task, ctx.basis
        seed = ctx.random_state if ctx.solver_seed is None else ctx.solver_seed
        q = solve_postures(task, X, seed=seed)["q_v"]
        times = np.linspace(0.0, 1.0, ctx.n_times)
        Q = np.einsum("t,nd->ntd", time_profile(times, task.via_time), q)
        return fit_weights(basis, times, Q, q, task.via_time, ctx.ridge, ctx.weight_fit)


# ---------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class Baseline:
    """A registered baseline.

    Attributes
    ----------
    make : callable
        ``ctx -> estimator`` with ``fit(X, W, X_val, W_val)`` and ``predict(X) -> W``; ``ctx`` is
        a :class:`BaselineContext`.
    fk_per_query : int or None
        Forward-kinematics (+ Jacobian) evaluations per query at prediction time (None: not
        counted, e.g. the solver's).
    uses_fk : bool
        Reads the forward kinematics at query time (compare at equal FK budget).
    description : str
    """

    make: Callable
    fk_per_query: Optional[int]
    uses_fk: bool
    description: str


BASELINES = Registry("baseline", {
    "gp": Baseline(GPBaseline, 0, False, "GP regression, Matern-5/2 ARD + white noise"),
    "mlp": Baseline(MLPBaseline, 0, False, "small MLP, size and L2 chosen on validation"),
    "knn-regression": Baseline(KNNRegressionBaseline, 0, False,
                               "distance-weighted KNN regression, k chosen on validation"),
    "nearest+ik1": Baseline(lambda ctx: NearestIKBaseline(ctx, 1), 1, True,
                            "nearest training demo + 1 Gauss-Newton step"),
    "nearest+ik2": Baseline(lambda ctx: NearestIKBaseline(ctx, 2), 2, True,
                            "nearest training demo + 2 Gauss-Newton steps"),
    "online": Baseline(OnlineBaseline, None, True, "the demonstration solver on the query x"),
})


def fit_baseline(name, ctx, X, W, X_val, W_val):
    """Fit registered baseline ``name``; returns ``(estimator, fit_seconds)``."""
    import time

    entry = BASELINES.get(name)
    ctx = BaselineContext.of(ctx)
    t0 = time.perf_counter()
    est = entry.make(ctx).fit(np.asarray(X, float), np.asarray(W, float),
                                        None if X_val is None else np.asarray(X_val, float),
                                        None if W_val is None else np.asarray(W_val, float))
    return est, time.perf_counter() - t0
