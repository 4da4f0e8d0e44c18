"""Blending TaskMPs over time (Eq. 19-21) for sequential tasks, with learned activations.

A sequential task x = (x_1, x_2) asks sub-task 1 at t1 and sub-task 2 at t2 of one motion
(:mod:`taskmp_drake.sequential`). Primitive i is a :class:`~taskmp_drake.taskmp.TaskMP` trained on
single-via demonstrations of sub-task i at its own via time (:func:`subtask_demos`). For a task x
each primitive gives the weight distribution of its chosen expert, ``N(mu_i(x_i), Sigma_i)``
(``TaskMP.to_promp(x_i)``, mode "expert"), hence per time step the marginal
``N(y_t | mu_t^i, S_t^i)``, ``S_t^i = Psi_t Sigma_i Psi_t^T (+ obs_cov)``. Blending (Eq. 19-21, the
thesis's slip fixed as in :func:`taskmp_drake.promp.blend`) gives per time

    Lambda_t = sum_i alpha_i(t) (S_t^i)^-1,    mu_t = Lambda_t^-1 sum_i alpha_i(t) (S_t^i)^-1 mu_t^i.

Activations (:class:`SigmoidActivations`): primitive 1 fades out, primitive 2 fades in,
``alpha_1 = sigma((c_1 - t) / w_1)``, ``alpha_2 = sigma((t - c_2) / w_2)`` -- two parameters per
primitive. The *fixed cross-fade* has ``c_1 = c_2 = (t1 + t2) / 2`` and ``w = 0.05`` (set before any
data); the *product* is ``alpha = 1`` (:data:`PRODUCT`, Eq. 18); *learned* activations minimise the
test-cycle error at both via times over a small set of sequential tasks (:func:`learn_activations`,
deterministic Nelder-Mead from fixed starts, in log space of the error).

The blended result as a :class:`~taskmp_drake.promp.ProMP` (:func:`blend_promps`,
:meth:`BlendedTaskMP.to_promp`). Eq. 19-21 define per-time Gaussians only, no joint distribution
over times, while a ProMP is a Gaussian over weights. We take the blended trajectory as the linear
combination ``y_t = sum_i K_t^i Psi_t w_i`` of the primitives' trajectories with the per-time gains
``K_t^i = Lambda_t^-1 alpha_i(t) (S_t^i)^-1`` (``sum_i K_t^i = I``; w_i ~ N(mu_i, Sigma_i)
independent) and project it onto the basis by the ridge fit ``w = A y`` (``A = (Phi^T Phi + r I)^-1
Phi^T`` per joint on the blending grid): ``w_new = sum_i Gamma_i w_i``, ``Gamma_i = A K^i Psi``. Its
mean is the projection of Eq. 21's mean exactly; its covariance ``sum_i Gamma_i Sigma_i Gamma_i^T``
is that of the blended trajectory (Eq. 21's per-time covariance is not a marginal of any single
blended trajectory and is not reproduced; where one primitive is fully active, alpha one-hot, the
blend is that primitive). The ProMP conditions and samples like any other::

    from taskmp_drake.blending import BlendedTaskMP, SigmoidActivations
    blended = BlendedTaskMP([model_1, model_2], seq_task, basis)      # TaskMPs of the sub-tasks
    blended.activations = SigmoidActivations.cross_fade(seq_task.via_times)
    promp = blended.to_promp(x)                                       # x = (x_1, x_2)
    q = basis.trajectories(times, promp.mean, seq_task.n_links)       # the blended mean motion
    moved = promp.condition([1.0], np.zeros(seq_task.n_links))        # e.g. end at rest exactly
    samples = moved.sample(times, 5, random_state=0)

Task-space conditioning of the blend (issue 20's composition work) is not included here.
"""

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit

from taskmp_drake._checks import as_float_array
from taskmp_drake.promp import ProMP
from taskmp_drake.sequential import SequentialTask

#: Width of the fixed cross-fade (fixed before any data: a switch over about 0.2 of the motion)
CROSS_FADE_WIDTH = 0.05
#: Bounds of the learned activations: centres in [0, 1], widths in [1e-3, 0.5]
WIDTH_BOUNDS = (1e-3, 0.5)
#: Ridge of the projection of blended trajectories onto the basis
PROJECTION_RIDGE = 1e-10
_TINY = 1e-300  # keeps the log of a zero error finite
_NM_XATOL, _NM_FATOL = 1e-3, 1e-4  # Nelder-Mead's tolerances on the parameters and the log error


# ---------------------------------------------------------------------- primitives
def subtask_demos(task, k, n, seed, **kwargs):
    """Single-via demonstrations of sub-task k (0 or 1) of a sequential task at its via time.

    The sub-task objects carry their via time (``task.subtasks[k].via_time = t_{k+1}``), which
    is part of the demonstration set's configuration and cache key, so these sets never mix with
    the default sets at t_v = 0.5. ``kwargs`` go to :func:`taskmp_drake.demos.generate_demos`.
    """
    from taskmp_drake.demos import generate_demos

    if not isinstance(task, SequentialTask):
        raise TypeError(f"task must be a SequentialTask, got {type(task).__name__}")
    if k not in (0, 1):
        raise ValueError(f"k must be 0 or 1, got {k!r}")
    return generate_demos(task.subtasks[k], n, seed, **{"progress": False, **kwargs})


# ---------------------------------------------------------------------- activations
@dataclass(frozen=True)
class SigmoidActivations:
    """``alpha_1(t) = sigma((c_1 - t) / w_1)`` (fading out), ``alpha_2(t) = sigma((t - c_2) / w_2)``.

    Both are positive at every time, so every time has an active primitive.
    """

    centres: tuple
    widths: tuple

    def __post_init__(self):
        c = as_float_array("centres", self.centres, ndim=1, shape=(2,))
        w = as_float_array("widths", self.widths, ndim=1, shape=(2,))
        if np.any(w <= 0):
            raise ValueError(f"widths must be > 0, got {w.tolist()}")
        object.__setattr__(self, "centres", tuple(float(v) for v in c))
        object.__setattr__(self, "widths", tuple(float(v) for v in w))

    def __call__(self, t):
        """Activations (T, 2) at times t (T,)."""
        t = as_float_array("t", t, ndim=1)
        (c1, c2), (w1, w2) = self.centres, self.widths
        return np.stack([expit((c1 - t) / w1), expit((t - c2) / w2)], axis=-1)

    @classmethod
    def cross_fade(cls, via_times, width=CROSS_FADE_WIDTH):
        """The fixed cross-fade: both switch at the midpoint of the via times (sum to one)."""
        mid = 0.5 * (via_times[0] + via_times[1])
        return cls((mid, mid), (width, width))

    def params(self):
        """Unconstrained-ish parameters ``(c_1, log w_1, c_2, log w_2)``."""
        return np.array([self.centres[0], np.log(self.widths[0]), self.centres[1],
                         np.log(self.widths[1])])

    @classmethod
    def from_params(cls, p):
        return cls((p[0], p[2]), (float(np.exp(p[1])), float(np.exp(p[3]))))

    def to_json(self):
        return {"kind": "sigmoid", "centres": list(self.centres), "widths": list(self.widths)}


@dataclass(frozen=True)
class ConstantActivations:
    """The same activations at every time (``(1, 1)``: the product of Eq. 18)."""

    values: tuple = (1.0, 1.0)

    def __call__(self, t):
        t = as_float_array("t", t, ndim=1)
        return np.broadcast_to(np.asarray(self.values, dtype=float), (t.size, len(self.values)))

    def to_json(self):
        return {"kind": "constant", "values": list(self.values)}


#: alpha = 1 for both primitives at every time (co-activation, Eq. 18)
PRODUCT = ConstantActivations((1.0, 1.0))


# ---------------------------------------------------------------------- the blend itself
def projection_matrix(basis, t, ridge=PROJECTION_RIDGE):
    """``A = (Phi^T Phi + ridge I)^-1 Phi^T`` (B, T): a trajectory's basis weights per joint."""
    phi = basis.features(t)
    return np.linalg.solve(phi.T @ phi + ridge * np.eye(phi.shape[1]), phi.T)


def _marginal_covs(basis, t, covs, obs_cov):
    """Per-time position covariances ``Psi_t Sigma Psi_t^T + obs_cov I`` of (K, D B, D B): (K, T, D, D)."""
    phi = basis.features(t)
    B = basis.n_basis
    K, dw, _ = covs.shape
    D = dw // B
    C = covs.reshape(K, D, B, D, B)
    S = np.einsum("tb,kdbec,tc->ktde", phi, C, phi)
    S = 0.5 * (S + np.swapaxes(S, -1, -2)) + obs_cov * np.eye(D)
    return S


def _precisions(S, what="marginal covariance"):
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError(f"a primitive's {what} is not positive definite; give obs_cov > 0 or "
                         "fit the TaskMPs with reg_covar > 0") from None
    eye = np.broadcast_to(np.eye(S.shape[-1]), S.shape)
    Linv = np.linalg.solve(L, eye)
    return np.swapaxes(Linv, -1, -2) @ Linv


def _gains(P, alpha):
    """``K_t^i = Lambda_t^-1 alpha_i(t) P_t^i`` (I, T, D, D) for precisions P (I, T, D, D)."""
    a = alpha.T[:, :, None, None]  # (I, T, 1, 1)
    info = a * P
    Lam = info.sum(axis=0)
    return np.linalg.solve(Lam[None], info)


def blend_promps(promps, t, activations, ridge=PROJECTION_RIDGE):
    """Blend ProMPs with time-varying activations (Eq. 19-21) into one :class:`ProMP`.

    Parameters
    ----------
    promps : list of ProMP
        Same basis and DoFs.
    t : array_like, shape (T,)
        The blending grid (T >= the number of basis functions).
    activations : callable t -> (T, I) or array_like (T, I)
        ``alpha_i(t) >= 0``, some positive at every time.
    ridge : float
        Ridge of the projection onto the basis.

    Returns
    -------
    ProMP
        Mean = the basis projection of the per-time blended mean of Eq. 21 (the slip fixed);
        covariance of the linearly blended trajectory (module docstring). Marginal covariances
        use each primitive's ``obs_cov`` position block.
    """
    if not isinstance(promps, (list, tuple)) or not promps or \
            not all(isinstance(p, ProMP) for p in promps):
        raise TypeError("promps must be a non-empty list of ProMP")
    basis, D = promps[0].basis, promps[0].n_dofs
    if any(p.basis != basis or p.n_dofs != D for p in promps):
        raise ValueError("every primitive must have the same basis and number of DoFs")
    t = as_float_array("t", t, ndim=1)
    alpha = _check_alpha(activations(t) if callable(activations) else activations, t.size,
                         len(promps))
    phi = basis.features(t)
    S = np.concatenate([_marginal_covs(basis, t, p.cov[None], 0.0) + p.obs_cov[None, None, :D, :D]
                        for p in promps])  # (I, T, D, D)
    Kt = _gains(_precisions(S), alpha)  # (I, T, D, D)
    A = projection_matrix(basis, t, ridge)  # (B, T)
    B = basis.n_basis
    # Gamma_i[(d, b'), (e, b)] = sum_t A[b', t] K_t^i[d, e] phi_t[b]
    Gam = np.einsum("pt,itde,tb->idpeb", A, Kt, phi).reshape(len(promps), D * B, D * B)
    mean = np.einsum("ixy,iy->x", Gam, np.stack([p.mean for p in promps]))
    cov = np.einsum("ixy,iyz,iwz->xw", Gam, np.stack([p.cov for p in promps]), Gam)
    cov = 0.5 * (cov + cov.T)
    return ProMP(basis, D, mean, cov, obs_cov=promps[0].obs_cov)


def _check_alpha(alpha, T, I):
    alpha = as_float_array("activations", alpha, ndim=2, shape=(T, I))
    if np.any(alpha < 0):
        raise ValueError("activations must be >= 0")
    if not np.all(np.any(alpha > 0, axis=1)):
        raise ValueError("at some time every activation is zero")
    return alpha


class BlendFrame:
    """Everything of a batch of sequential tasks that does not depend on the activations.

    For tasks X (N, dim) and the primitives: the chosen expert's mean trajectory ``mu_t^i`` and
    marginal precision ``P_t^i`` on the grid t, so that the blended mean weights for any
    activations cost one batched D x D solve per task and time (:meth:`weights`).
    """

    def __init__(self, blended, X, t):
        self.blended = blended
        task, basis = blended.task, blended.basis
        self.t = as_float_array("t", t, ndim=1)
        X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
        parts = task.split(X)
        phi = basis.features(self.t)
        D, B, N = task.n_links, basis.n_basis, len(X)
        self.P, self.h = [], []
        for model, Xi in zip(blended.models, parts):
            k = model.predict_expert(Xi)
            mu = model.expert_means(Xi)[np.arange(N), k]  # (N, dw)
            P_k = _precisions(_marginal_covs(basis, self.t, model.expert_covariances_,
                                             blended.obs_cov))  # (K, T, D, D)
            m = np.einsum("tb,ndb->ntd", phi, mu.reshape(N, D, B))
            self.P.append(P_k[k])  # (N, T, D, D)
            self.h.append(np.einsum("ntde,nte->ntd", P_k[k], m))
        self.A = projection_matrix(basis, self.t)
        self.N, self.D = N, D

    def mean_trajectories(self, alpha):
        """Per-time blended means (N, T, D) of Eq. 21 for activations (T, I)."""
        alpha = _check_alpha(alpha, self.t.size, len(self.P))
        Lam = sum(a[None, :, None, None] * P for a, P in zip(alpha.T, self.P))
        h = sum(a[None, :, None] * hh for a, hh in zip(alpha.T, self.h))
        return np.linalg.solve(Lam, h[..., None])[..., 0]

    def weights(self, alpha):
        """Blended mean weights (N, D B), stacked per joint (the mean of :func:`blend_promps`)."""
        Y = self.mean_trajectories(alpha)
        W = np.einsum("bt,ntd->ndb", self.A, Y)
        return W.reshape(self.N, -1)


class BlendedTaskMP:
    """TaskMPs of a sequential task's sub-tasks, blended over time.

    Parameters
    ----------
    models : (TaskMP, TaskMP)
        Fitted on the sub-tasks' single-via demonstrations (sub-task k at t_k).
    task : SequentialTask
    basis : Basis
        The basis of the demonstrations' weights.
    activations : callable, optional
        Default the fixed cross-fade.
    n_times : int
        The blending grid ``linspace(0, 1, n_times)``.
    obs_cov : float
        Position noise added to every marginal (0: the expert covariances alone).
    """

    def __init__(self, models, task, basis, activations=None, n_times=100, obs_cov=0.0):
        if not isinstance(task, SequentialTask):
            raise TypeError(f"task must be a SequentialTask, got {type(task).__name__}")
        if len(models) != 2:
            raise ValueError(f"a sequential task blends 2 primitives, got {len(models)}")
        self.models, self.task, self.basis = tuple(models), task, basis
        self.times = np.linspace(0.0, 1.0, n_times)
        self.obs_cov = float(obs_cov)
        self.activations = (SigmoidActivations.cross_fade(task.via_times) if activations is None
                            else activations)

    def frame(self, X):
        return BlendFrame(self, X, self.times)

    def predict(self, X, activations=None):
        """Blended mean weights (N, dw) for sequential tasks X (N, dim)."""
        act = self.activations if activations is None else activations
        return self.frame(X).weights(act(self.times))

    def to_promp(self, x, activations=None, obs_cov=None):
        """The blended weight distribution of one task x as a :class:`ProMP` (module docstring)."""
        x = as_float_array("x", x, ndim=1, shape=(self.task.dim,))
        oc = self.obs_cov if obs_cov is None else obs_cov
        parts = self.task.split(x[None])
        promps = [m.to_promp(p[0], self.basis, self.task.n_links, obs_cov=oc)
                  for m, p in zip(self.models, parts)]
        act = self.activations if activations is None else activations
        return blend_promps(promps, self.times, act)


# ---------------------------------------------------------------------- learning
def sequential_task_errors(task, basis, W, X):
    """The test cycle at both via times: squared task errors (N, dim) of weights W (N, dw)."""
    from taskmp_drake.sequential import via_postures

    A, B = via_postures(task, basis, W)
    return (np.asarray(X, dtype=float) - task.achieved(A, B)) ** 2


def _starts(via_times):
    t1, t2 = via_times
    mid = 0.5 * (t1 + t2)
    return [SigmoidActivations.cross_fade(via_times),
            SigmoidActivations((mid, mid), (0.02, 0.02)),
            SigmoidActivations((t1 + 0.25 * (t2 - t1), t2 - 0.25 * (t2 - t1)), (0.05, 0.05))]


def learn_activations(blended, X, max_iter=200):
    """Activations minimising the mean test-cycle error at both via times over tasks X.

    Deterministic: Nelder-Mead (bounded: centres in [0, 1], widths in :data:`WIDTH_BOUNDS`) on
    ``log(mean_n sum_d e_nd)`` from three fixed starts (the fixed cross-fade, a sharper one at the
    midpoint, and a wider gap between the centres); the best end point wins.

    Returns
    -------
    activations : SigmoidActivations
    info : dict
        ``objective`` (mean error at the optimum), ``start_objective`` (at the cross-fade),
        ``evaluations``, ``starts`` (objective per start).
    """
    frame = blended.frame(X)
    task, basis = blended.task, blended.basis
    times = blended.times

    def objective(p):
        act = SigmoidActivations.from_params(p)
        W = frame.weights(act(times))
        return float(np.log(np.mean(np.sum(sequential_task_errors(task, basis, W, X), axis=1))
                            + _TINY))

    lw = np.log(WIDTH_BOUNDS)
    bounds = [(0.0, 1.0), tuple(lw), (0.0, 1.0), tuple(lw)]
    best, evals, per_start = None, 0, []
    for start in _starts(task.via_times):
        res = minimize(objective, start.params(), method="Nelder-Mead", bounds=bounds,
                       options={"maxiter": max_iter, "xatol": _NM_XATOL, "fatol": _NM_FATOL})
        evals += int(res.nfev)
        per_start.append(float(np.exp(res.fun)))
        if best is None or res.fun < best.fun:
            best = res
    act = SigmoidActivations.from_params(best.x)
    return act, {"objective": float(np.exp(best.fun)),
                 "start_objective": float(np.exp(objective(_starts(task.via_times)[0].params()))),
                 "evaluations": evals, "starts": per_start}
