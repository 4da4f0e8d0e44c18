"""Expert sources: the Gaussian gating and the pair experts that the gates choose among.

An *expert source* (what ``taskmp_drake.gates`` reads) has P experts, each a Gaussian
N(w | mu_k(x), Sigma_k), and a gating over them. Two bases serve the package's mixture models:

- :class:`GaussianGatedMixture`: the Gaussian gating p(k|x) ∝ pi_k N(x | mu_k, G_k) of
  :class:`~taskmp_drake.taskmp.TaskMP` (Eq. 24) and of the jointly learned product (Eq. 50);
- :class:`PairExperts`: experts whose means are linear in a design vector of x -- the products of
  TaskMPs (:class:`~taskmp_drake.product.ProductTaskMP`) and the jointly learned product
  (:class:`~taskmp_drake.expert_learning.ProductOfMixtures`): means of every pair or of chosen
  pairs, the prediction of a gated pair and the gated mixture's log-likelihood, written once.
"""

import numpy as np
from numpy.typing import ArrayLike
from sklearn.utils.validation import check_is_fitted

from taskmp_drake.gaussian import gate_log_relative, gate_log_terms, logsumexp

__all__ = ["GaussianGatedMixture", "PairExperts", "check_pairs", "gate_log_proba", "pair_tuples",
           "weights_as_target"]


def weights_as_target(tags):
    """scikit-learn tags of an estimator fitted on (X, y = W): y required, one or many outputs."""
    tags.target_tags.required = True
    tags.target_tags.single_output = True
    tags.target_tags.multi_output = True
    return tags


def check_pairs(pairs: ArrayLike, n: int, n_experts: int) -> np.ndarray:
    """Validate flattened pair (expert) indices, one or m per point.

    Parameters
    ----------
    pairs : array_like of int, shape (n,) or (n, m)
    n : int
        Number of points.
    n_experts : int
        P; every index must lie in [0, P).

    Returns
    -------
    pairs : ndarray of intp, shape (n,) or (n, m)
    """
    pairs = np.asarray(pairs)
    if pairs.ndim not in (1, 2) or pairs.shape[0] != n or not np.issubdtype(pairs.dtype, np.integer):
        raise ValueError(
            f"pairs must be an integer array of shape ({n},) or ({n}, m), got {pairs.dtype} {pairs.shape}"
        )
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n_experts):
        raise ValueError(f"pairs must lie in [0, {n_experts}), got range [{pairs.min()}, {pairs.max()}]")
    return pairs.astype(np.intp)


def gate_log_proba(gate, X, P):
    """log p(pair | x) (n, P) of a fitted gate with ``log_pair_proba(X)`` or ``pair_proba(X)``, checked."""
    if hasattr(gate, "log_pair_proba"):
        log_g = np.asarray(gate.log_pair_proba(X), dtype=float)
    elif hasattr(gate, "pair_proba"):
        with np.errstate(divide="ignore"):
            log_g = np.log(np.asarray(gate.pair_proba(X), dtype=float))
    else:
        raise TypeError(f"gate {type(gate).__name__} has neither log_pair_proba(X) nor pair_proba(X)")
    if log_g.shape != (X.shape[0], P):
        raise ValueError(f"gate probabilities must have shape ({X.shape[0]}, {P}), got {log_g.shape}")
    if np.any(np.isnan(log_g)) or np.any(log_g == np.inf):
        raise ValueError("gate probabilities contain NaN or +inf (log); the gate returned invalid values")
    return log_g


def pair_tuples(n_components):
    """(P, M) int: the tuple (i_1, ..., i_M) of every flattened index (C order, k = i * K2 + j for M = 2)."""
    P = int(np.prod(n_components))
    return np.stack(np.unravel_index(np.arange(P), n_components), axis=1).astype(np.intp)


class GaussianGatedMixture:
    """Gaussian gating p(k|x) ∝ pi_k N(x | mu_k, G_k) shared by the mixture models (Eq. 24, 50).

    A subclass sets ``weights_`` (K,), ``gate_means_`` (K, dx), ``_gate_prec`` (K, dx, dx) (the
    lower inverse Cholesky factors of :func:`factorize`), implements ``_check_X`` and
    ``log_likelihood(X, W)``; a component with weight 0 is absent (log-gate -inf).
    """

    def _log_gate_joint(self, X):
        # (n, K): log pi_k + log N(x_n | mu_k, G_k); zero-weight components -inf
        return gate_log_terms(X, self.weights_, self.gate_means_, self._gate_prec)[0]

    def _log_gate_relative(self, X):
        # (n, K): _log_gate_joint up to a constant per row, finite far from the data (posteriors)
        return gate_log_relative(X, self.weights_, self.gate_means_, self._gate_prec)

    def log_gating_proba(self, X):
        """log p(k|x) (n, K) for X (n, dx), normalised in log space (finite far from the data)."""
        X = self._check_X(X)
        lj = self._log_gate_relative(X)
        return lj - logsumexp(lj, axis=1, keepdims=True)

    def gating_proba(self, X: ArrayLike) -> np.ndarray:
        """p(k|x) (n, K) for X (n, dx); rows sum to one."""
        return np.exp(self.log_gating_proba(X))

    def score(self, X: ArrayLike, y: ArrayLike) -> float:
        """Mean per-sample log p(y|x), y the weights (as ``GaussianMixture.score`` is for its density)."""
        return float(np.mean(self.log_likelihood(X, y)))


class PairExperts:
    """Base of the models whose P experts have means linear in a design vector z(x).

    A subclass sets ``n_components_`` (the experts per set; P is their product) and implements
    ``_check_X(X)``, ``_mean_maps(X) -> (maps (P, d, dz), Z (n, dz), back)`` (``back`` maps the
    d-dimensional means to the full weight space), ``expert_log_prob(X, W)`` and
    ``log_gating_proba(X)``.
    """

    @property
    def n_experts(self):
        """P, the number of pairs (tuples) (expert-source interface)."""
        check_is_fitted(self, "n_components_")
        return int(np.prod(self.n_components_))

    def expert_means(self, X: ArrayLike) -> np.ndarray:
        """Mean of every pair at every point: X (n, dx) -> (n, P, dw)."""
        maps, Z, back = self._mean_maps(X)
        # einsum: (P, d, dz) x (n, dz) -> (n, P, d)
        return back(np.einsum("pdz,nz->npd", maps, Z))

    def pair_means(self, X: ArrayLike, pairs: ArrayLike) -> np.ndarray:
        """Means of chosen pairs only, without forming all P.

        ``pairs`` holds flattened pair indices, (n,) or (n, m) for X (n, dx); the means are
        (n, dw) or (n, m, dw).
        """
        maps, Z, back = self._mean_maps(X)
        pairs = check_pairs(pairs, Z.shape[0], self.n_experts)
        if pairs.ndim == 1:
            # einsum: (n, d, dz) x (n, dz) -> (n, d)
            return back(np.einsum("ndz,nz->nd", maps[pairs], Z))
        # einsum: (n, m, d, dz) x (n, dz) -> (n, m, d)
        return back(np.einsum("nmdz,nz->nmd", maps[pairs], Z))

    def predict_pair(self, X: ArrayLike, gate=None) -> np.ndarray:
        """Pair index (n,) per point: the own gating's most probable pair, or ``gate.choose(X)``."""
        X = self._check_X(X)
        if gate is None:
            return np.argmax(self.log_gating_proba(X), axis=1)
        if not hasattr(gate, "choose"):
            raise TypeError(f"gate must have a choose(X) method, got {type(gate).__name__}")
        return np.asarray(gate.choose(X))

    def predict(self, X: ArrayLike, gate=None) -> np.ndarray:
        """Mean (n, dw) of the pair :meth:`predict_pair` chooses (the test cycle, Eq. 30-32)."""
        X = self._check_X(X)
        return self.pair_means(X, self.predict_pair(X, gate))

    def log_likelihood(self, X: ArrayLike, W: ArrayLike, gate=None) -> np.ndarray:
        """Per-point log p(w|x) (n,) of the gated mixture sum_k g_k(x) N(w | mu_k(x), Sigma_k).

        ``gate``: a fitted gate with ``log_pair_proba(X)`` or ``pair_proba(X)``; default the
        model's own gating (:meth:`log_gating_proba`).
        """
        X = self._check_X(X)
        log_g = self.log_gating_proba(X) if gate is None else gate_log_proba(gate, X, self.n_experts)
        return logsumexp(log_g + self.expert_log_prob(X, W), axis=1)

    def score(self, X: ArrayLike, y: ArrayLike, gate=None) -> float:
        """Mean per-point log-likelihood of the gated mixture (y: the weights W)."""
        return float(np.mean(self.log_likelihood(X, y, gate)))
