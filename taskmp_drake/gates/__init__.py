"""Gates: which expert (of a TaskMP) or which pair/tuple (of a ProductTaskMP) to use for a task x.

Every gate has the same interface, so a study can loop over gates::

    gate.fit(source, X, W=None, errors=None)   -> gate   (uses what it needs, says what is missing)
    Gate(..., source=model).fit(X, W)           -> gate   (the same in scikit-learn's form)
    gate.log_pair_proba(X)                      -> (n, P) log probabilities (where available)
    gate.pair_proba(X)                          -> (n, P)
    gate.choose(X)                              -> (n,) int, the chosen expert/pair per point

``source`` is an *expert source*: anything with ``n_experts`` (P), ``n_features_in_`` (dx),
``expert_means(X)`` (n, P, dw), ``pair_means(X, pairs)`` ((n,) -> (n, dw), (n, m) -> (n, m, dw)),
``expert_log_prob(X, W)`` (n, P) and ``log_gating_proba(X)`` (n, P, its own gating). A :class:`~taskmp_drake.product.ProductTaskMP` is one (P = prod K_m pairs);
a single fitted ``TaskMP`` becomes one through :func:`as_expert_source` (P = K experts), so every
gate, the oracle and the error functions work on either. Gates call :func:`as_expert_source`
themselves, so a TaskMP can be passed directly.

Every gate is a scikit-learn estimator: its ``__init__`` only stores parameters (``get_params``,
``set_params`` and ``clone`` work), everything fitted ends in ``_``, it takes ``verbose``, and
scikit-learn's estimator checks pass (``tests/test_sklearn_checks.py``). In scikit-learn's form
``fit(X, y)`` the source is the gate's ``source`` parameter: a fitted model is used as it is, an
unfitted estimator (e.g. ``TaskMP(n_components=3)``) is cloned and fitted on (X, y) first; y is
the demonstrations' weights W, and the gates that learn from best-pair labels (KNN,
discriminative) take ``errors=`` or else label every point by the pair whose mean lies nearest
to its w.

``errors`` is the (n, P) matrix of per-point, per-expert test-cycle errors from
:func:`pair_errors` (the best-pair oracle's raw material); gates that learn from best-pair labels
(KNN, discriminative) need it on their training points.

Gates
-----
* :class:`ProductOfGatingsGate` -- Eq. 42, the normalised product of the factors' own gatings (for
  a single TaskMP: its own Gaussian gating). The thesis's failing baseline.
* :class:`GaussianGate` -- a Gaussian gating re-learned over the P pairs by EM with the experts
  fixed (Eq. 43-46).
* :class:`KNNGate` -- scikit-learn ``KNeighborsClassifier`` over the best pair of every training
  point (Sec. 6.2).
* :class:`OracleGate` / :func:`best_pairs` -- evaluates every pair through the test cycle at the
  query points and keeps the lowest error: an upper bound (Sec. 4.2).
* :class:`DiscriminativeGate` -- beyond the thesis: a classifier on features of x trained on the
  best-pair labels, optionally cost-sensitive, or a regressor of every pair's log error that picks
  the predicted minimum (see its docstring for what was tried and what measured best).
* :class:`VerifiedGate` -- any learned gate's top-m pairs checked by the test cycle at the query x
  (m of the oracle's P evaluations; m = P is the oracle).

:func:`decision_surface` gives the chosen pair over a grid of (y_11, y_ee) as an integer image
(Fig. 16).

The package: :mod:`.sources` (expert sources), :mod:`.test_cycle` (pair errors, best pairs),
:mod:`.base` (the shared interface, decision surfaces), :mod:`.learned` (gates that choose from x
alone), :mod:`.verified` (gates that check by the test cycle), :mod:`.building` (building a
registered gate from its typed :class:`~taskmp_drake.gate_registry.GateConfig` and fitting it,
:func:`fit_gate`). Adding a gate: see :mod:`taskmp_drake.gate_registry`.
"""

from taskmp_drake.gate_registry import GATES, GateConfig, GateEntry
from taskmp_drake.gates.base import _Gate, decision_surface

#: The base class a new gate subclasses (implement ``_fit(X, W, errors)`` and
#: ``log_pair_proba(X)``; see :mod:`taskmp_drake.gate_registry` to register it).
Gate = _Gate
from taskmp_drake.gates.building import fit_gate
from taskmp_drake.gates.learned import DiscriminativeGate, GaussianGate, KNNGate, ProductOfGatingsGate
from taskmp_drake.gates.sources import TaskMPExperts, as_expert_source
from taskmp_drake.gates.test_cycle import CRITERIA, best_pairs, chosen_errors, pair_errors
from taskmp_drake.gates.verified import OracleGate, VerifiedGate

__all__ = [
    "TaskMPExperts",
    "as_expert_source",
    "pair_errors",
    "best_pairs",
    "chosen_errors",
    "ProductOfGatingsGate",
    "GaussianGate",
    "KNNGate",
    "OracleGate",
    "DiscriminativeGate",
    "VerifiedGate",
    "decision_surface",
    "Gate",
    "fit_gate",
    "GATES",
    "GateConfig",
    "GateEntry",
]
