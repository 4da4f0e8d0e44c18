"""The starting point of expert learning and the weight space it works in.

The jointly learned product (:class:`~taskmp_drake.expert_learning.ProductOfMixtures`) starts, as
the thesis did, from the naive product of two TaskMPs fitted in *split* mode, embedded exactly into
the main-task parametrisation (:func:`embed_product`), with a re-learned Gaussian gating over its
pairs; it works in the coordinates of :class:`WeightProjection` (PCA, the exact span, or the full
weight space).
"""

import numbers

import numpy as np

from taskmp_drake._checks import as_float_array, check_int
from taskmp_drake.expert_mstep import ExpertParams
from taskmp_drake.gates import GaussianGate
from taskmp_drake.product import ProductTaskMP

__all__ = ["WeightProjection", "check_n_components", "embed_initial_product", "embed_product",
           "fit_initial_gate", "gate_parameters", "initial_product"]


def embed_product(product):
    """Expert parameters of a two-factor naive product in the main-task parametrisation.

    Factor m of a :class:`~taskmp_drake.product.ProductTaskMP` has betas (K_m, dw, dx_m + 1) acting
    on [x_m, 1] (x_m = its columns of x). Embedded: beta acting on the full x_b = [x, 1], with the
    factor's slopes in its own columns, zeros elsewhere, and the bias last. Exact:
    ``beta_full @ [x, 1] == beta_m @ [x_m, 1]`` for every x.

    Parameters
    ----------
    product : ProductTaskMP
        With exactly two factors.

    Returns
    -------
    ExpertParams
        betas1 (I, dw, dx + 1), covs1 (I, dw, dw), betas2 (J, dw, dx + 1), covs2 (J, dw, dw).
    """
    if getattr(product, "n_factors", None) != 2:
        raise ValueError(
            f"the initial product must have exactly two factors, got {getattr(product, 'n_factors', None)!r}"
        )
    dx = int(product.n_features_in_)
    out = []
    for m, factor in enumerate(product.factors_):
        betas = np.asarray(factor.betas_, dtype=float)  # (K, dw, dx_m + 1)
        cols = product.columns_[m]
        full = np.zeros((betas.shape[0], betas.shape[1], dx + 1))
        full[:, :, cols] = betas[:, :, :-1]
        full[:, :, -1] = betas[:, :, -1]
        out += [full, np.asarray(factor.expert_covariances_, dtype=float)]
    return ExpertParams(betas1=out[0], covs1=out[1], betas2=out[2], covs2=out[3])



def embed_initial_product(product, n_dims, dx, ks, pca):
    """:func:`embed_product`, checked against the model's dimension ``n_dims``, dx and (I, J)."""
    experts = embed_product(product)
    if experts.n_weights != n_dims or experts.n_task_b != dx + 1:
        raise ValueError(
            f"init works in dimension {experts.n_weights} with dx = {experts.n_task_b - 1}, "
            f"the model needs dimension {n_dims} (pca={pca!r}) and dx = {dx}"
        )
    if (experts.n_experts1, experts.n_experts2) != tuple(ks):
        raise ValueError(
            f"init has {(experts.n_experts1, experts.n_experts2)} experts per set, "
            f"n_components is {tuple(ks)}"
        )
    return experts

class WeightProjection:
    """W -> coordinates Z = (W - mean) V and back; identity when ``components`` is None.

    Attributes
    ----------
    mean : ndarray, shape (dw,)
    components : ndarray, shape (dw, r) or None
        Orthonormal columns (principal directions).
    singular_values : ndarray, shape (min(n, dw),)
    """

    def __init__(self, W, pca, rtol=None):
        n, dw = W.shape
        self.n_full = dw
        self.mean = np.zeros(dw)
        self.components = None
        self.singular_values = None
        #: True for the exact span projection of ``pca=None`` with ``low_rank`` (full-space model)
        self.span = False
        if pca is None and rtol is None:
            return
        self.mean = W.mean(axis=0)
        _, s, vt = np.linalg.svd(W - self.mean, full_matrices=False)
        # deterministic signs: the largest-magnitude entry of every direction is positive
        big = np.argmax(np.abs(vt), axis=1)
        vt = vt * np.sign(vt[np.arange(len(vt)), big])[:, None]
        self.singular_values = s
        if pca is None or isinstance(pca, str):
            if pca is not None and pca != "rank":
                raise ValueError(f"pca must be None, 'rank' or a positive int, got {pca!r}")
            # numerical rank: numpy.linalg.matrix_rank's rule (rtol "auto") or rtol * s_max
            rel = max(n, dw) * np.finfo(float).eps if rtol in (None, "auto") else float(rtol)
            r = max(1, int(np.sum(s > (s[0] if s.size else 0.0) * rel)))
            if pca is None and r >= dw:  # nothing to gain: work in the full space
                self.mean = np.zeros(dw)
                self.singular_values = None
                return
            self.span = pca is None
        else:
            r = check_int("pca", pca, minimum=1, maximum=min(n, dw))
        self.components = vt[:r].T.copy()

    @property
    def dim(self):
        return self.n_full if self.components is None else self.components.shape[1]

    def forward(self, W):
        """(n, dw) -> (n, r)."""
        return W if self.components is None else (W - self.mean) @ self.components

    def backward(self, Z):
        """(..., r) -> (..., dw)."""
        return Z if self.components is None else Z @ self.components.T + self.mean


def check_n_components(value):
    """(I, J) from an int or a pair of ints, checked."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        value = (value, value)
    try:
        value = tuple(value)
    except TypeError:
        raise TypeError(f"n_components must be an int or a pair (I, J) of ints, got {value!r}") from None
    if len(value) != 2:
        raise ValueError(f"n_components must be a pair (I, J), got {value!r}")
    return tuple(check_int(f"n_components[{m}]", v, minimum=1) for m, v in enumerate(value))


def initial_product(model, X, Z, init, split, ks, rng):
    """The naive product expert learning starts from (fitted by split training, or ``init``) and its gate."""
    gate = None
    if init is None:
        product = ProductTaskMP.fit_split(
            X, Z, n_components=list(ks), split=split,
            random_state=int(rng.randint(np.iinfo(np.int32).max)),
            **({"reg_covar": model.reg_covar} | (model.init_kwargs or {})),
        )
    else:
        if isinstance(init, (tuple, list)):
            if len(init) != 2:
                raise ValueError("init must be a ProductTaskMP or a pair (ProductTaskMP, gate)")
            product, gate = init
        else:
            product = init
        if not isinstance(product, ProductTaskMP):
            raise TypeError(f"init must be a fitted ProductTaskMP, got {type(product).__name__}")
        if product.n_features_in_ != X.shape[1]:
            raise ValueError(f"init reads dx = {product.n_features_in_}, X has {X.shape[1]} columns")
    if gate is None:
        gate = fit_initial_gate(product, X, Z, int(rng.randint(np.iinfo(np.int32).max)),
                                model.reg_covar, model.gate_kwargs or {})
    return product, gate


def fit_initial_gate(product, X, Z, seed, reg_covar, gate_kwargs):
    """Re-learned Gaussian gating over the product's pairs (Sec. 4.3) from ``taskmp_drake.gates``."""
    kwargs = {"reg_covar": reg_covar, "random_state": seed} | dict(gate_kwargs)
    return GaussianGate(**kwargs).fit(product, X, Z)


def gate_parameters(gate, P, dx):
    """(weights (P,), means (P, dx), covariances (P, dx, dx)) of a fitted Gaussian gate."""
    names = [("weights_", "means_", "covariances_"), ("weights_", "gate_means_", "gate_covariances_")]
    for trio in names:
        if all(hasattr(gate, a) for a in trio):
            w, m, c = (np.asarray(getattr(gate, a), dtype=float) for a in trio)
            break
    else:
        raise TypeError(
            f"the initial gate ({type(gate).__name__}) must expose weights_ (P,), means_ (P, dx) and "
            "covariances_ (P, dx, dx) of a Gaussian gating over the pairs"
        )
    w = as_float_array("gate weights_", w, shape=(P,))
    m = as_float_array("gate means_", m, shape=(P, dx))
    c = as_float_array("gate covariances_", c, shape=(P, dx, dx))
    if np.any(w < 0) or w.sum() <= 0:
        raise ValueError("gate weights_ must be non-negative with a positive sum")
    return w / w.sum(), m, 0.5 * (c + np.swapaxes(c, 1, 2))
