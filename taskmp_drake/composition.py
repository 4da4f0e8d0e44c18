"""Composition of separately trained TaskMPs (Sec. 4, 6): the gates over a product's tuples and
its conditioned predictions.

The thesis's central claim is reuse: primitives that solve sub-tasks separately solve every
combination of them as a product (``product.ProductTaskMP``). This module holds what a user of
such a product needs at query time, independent of any study protocol:

* :func:`gate_labels` -- tuple errors at *sampled* combined tasks x, from forward kinematics only
  (no demonstration of the combined task): the training labels of the learned gates;
* :func:`product_gates` -- fitted gates by name over the K^M tuples (the product is an expert
  source for ``taskmp_drake.gates``): ``product-of-gatings`` (Eq. 42), ``knn`` and
  ``discriminative`` (trained on the tuple errors at the sampled x), ``verified`` (the
  discriminative gate's top 5 tuples checked by the test cycle at the query x), ``best-pair``
  (every tuple checked by the test cycle at the query x: deployable with FK at query time, P FK
  evaluations per query) and, given combined demonstrations, ``gaussian``;
* :func:`conditioned_predict` -- a gate's chosen Gaussian (or its m best, :data:`CONDITIONING`)
  conditioned on the combined task (``taskmp_drake.conditioning``), with FK evaluations per
  query; :class:`GatingGate` makes a TaskMP's own gating such a gate.

The composition study's cells (seeds, data loading, modes, method lists, rows) are
``taskmp_drake.study.composition_cell``.
"""

import numpy as np

from taskmp_drake import conditioning as CD
from taskmp_drake._lazy import LazyModule
from taskmp_drake.gate_registry import GATES, GateConfig

# estimators load when a cell runs, so the study configuration (--help) stays import-light
G = LazyModule("taskmp_drake.gates")

__all__ = ["CONDITIONING", "FACTOR_ALONE", "CONVERGED_STEPS", "gate_labels", "product_gates",
           "base_method", "is_conditioned", "candidates_of", "factor_alone_suffixes", "factor_alone_methods",
           "factor_method", "gate_fk", "conditioned_predict", "GatingGate"]

#: Conditioned variants of a gate's prediction: method suffix -> (Gauss-Newton steps, candidates).
#: Steps None: to the tolerance, at most :data:`CONVERGED_STEPS`; candidates m > 1: the gate's m
#: best tuples are conditioned and the cheapest that meets the task is kept
#: (``conditioning.condition_candidates``); e.g. ``"discriminative+cond2"``.
CONDITIONING = {"+cond1": (1, 1), "+cond2": (2, 1), "+cond": (None, 1), "+cond-top3": (None, 3)}
#: "One factor alone, conditioned on the whole combined task": ``factor<m>+cond`` (the factor's
#: own gating picks its expert for its columns of x; the thesis's modulation of one primitive).
#: At equal budget beside a many-candidate variant, e.g. ``factor<m>+cond-top3``
#: (:func:`factor_alone_methods`).
FACTOR_ALONE = "factor{m}+cond"
#: Most Gauss-Newton steps of a ``+cond`` (to tolerance) variant in the study's cells.
CONVERGED_STEPS = 20
KNN_OPTIONS = {"n_neighbors": 5, "weights": "distance"}
VERIFIED_CANDIDATES = 5



def gate_labels(product, task, basis, X, criterion="constraint"):
    """Tuple errors at combined tasks X: the gates' training labels, from FK only (no demos).

    Parameters
    ----------
    product : ProductTaskMP
    task : Task
        The combined task.
    basis : promp.Basis
    X : ndarray, shape (n, dx)
        Sampled combined task variables.

    Returns
    -------
    errors : ndarray, shape (n, P)
    """

    return G.pair_errors(product, X, task, basis, criterion=criterion)


def product_gates(product, names, task, basis, X_gate, errors, seed, criterion="constraint",
                  W_gaussian=None, X_gaussian=None):
    """Fitted gates by name (see the module docstring); ``gaussian`` needs (X_gaussian, W_gaussian)."""

    out = {}
    for name in names:
        if name == "product-of-gatings":
            out[name] = G.ProductOfGatingsGate().fit(product)
        elif name in ("gaussian", "gaussian+combined"):
            if W_gaussian is None:
                raise ValueError(f"gate {name!r} needs demonstrations (X, W) of the combined task")
            out[name] = G.GaussianGate(random_state=seed).fit(product, X_gaussian, W_gaussian)
        elif name == "knn":
            opts = {**KNN_OPTIONS, "n_neighbors": min(KNN_OPTIONS["n_neighbors"], len(X_gate))}
            out[name] = G.KNNGate(**opts).fit(product, X_gate, errors=errors)
        elif name == "discriminative":
            out[name] = G.DiscriminativeGate(random_state=seed).fit(product, X_gate, errors=errors)
        elif name == "verified":
            inner = G.DiscriminativeGate(random_state=seed)
            out[name] = G.VerifiedGate(inner, VERIFIED_CANDIDATES, task, basis, criterion).fit(
                product, X_gate, errors=errors)
        elif name == "best-pair":
            out[name] = G.OracleGate(task, basis, criterion=criterion).fit(product)
        else:
            raise ValueError(f"unknown gate {name!r}")
    return out


def base_method(method):
    """The gate (or method) a conditioned variant is of: ``"knn+cond2"`` -> ``"knn"``."""
    for suffix in CONDITIONING:
        if method.endswith(suffix):
            return method[: -len(suffix)]
    return method


def is_conditioned(method):
    """Whether ``method``'s prediction is conditioned on the task: a conditioned gate variant, or
    one factor alone (always conditioned on the whole combined task)."""
    return base_method(method) != method or method.startswith("factor")


def candidates_of(method):
    """Candidates m a (conditioned) method's prediction is chosen from: 1 unless its suffix is a
    many-candidate variant of :data:`CONDITIONING` (``"knn+cond-top3"`` -> 3)."""
    suffix = method[len(base_method(method)):]
    return CONDITIONING[suffix][1] if suffix else 1


def factor_alone_suffixes(conditioning):
    """Conditioned variants of one factor alone: ``+cond`` (its own gating's single choice,
    always) and every many-candidate variant of ``conditioning`` -- the same m, the same ranking
    (``conditioning.ranked_candidates`` on the factor's gating) and the same FK accounting as the
    composition's, so the two are compared at equal budget. A factor with K < m experts has K
    candidates."""
    return ["+cond"] + [v for v in conditioning if v != "+cond" and CONDITIONING[v][1] > 1]


def factor_alone_methods(n_factors, conditioning):
    """``factor<m><suffix>`` for every factor and :func:`factor_alone_suffixes`, in order."""
    return [factor_method(m, v) for m in range(n_factors) for v in factor_alone_suffixes(conditioning)]


def factor_method(m, suffix="+cond"):
    """The method name of factor ``m`` alone under a conditioned variant: ``factor1+cond-top3``."""
    return f"factor{m}{suffix}"


def gate_fk(name, n_tuples):
    """Test-cycle evaluations per query of a gate: its registry entry's ``fk_per_query`` with
    this module's verified candidates (``single/best-expert`` is the best pair of one TaskMP's
    experts; a gate without FK at query time counts 0)."""
    entry = GATES.get("best-pair" if name == "single/best-expert" else name, None)
    if entry is None:
        return 0
    return entry.fk_per_query(n_tuples, GateConfig(criterion="task",
                                                   n_candidates=VERIFIED_CANDIDATES))


def conditioned_predict(task, basis, gate, means_of, covs, variant, limits, gate_fk):
    """``predict`` of a gate's Gaussian conditioned on the task (``variant`` = (steps,
    candidates) of :data:`CONDITIONING`); ``means_of(X, choice)`` -> means of the chosen
    experts / tuples ((n,) or (n, m) indices); ``gate_fk`` FK evaluations of the gate per query."""
    steps, m = variant
    opts = dict(limits=limits, steps=CONVERGED_STEPS if steps is None else steps)

    def predict(X):
        if m == 1:
            c = np.asarray(gate.choose(X))
            W, info = CD.condition(task, basis, means_of(X, c), covs, X, cov_index=c, **opts)
        else:
            c = CD.ranked_candidates(gate, X, m)
            W, info = CD.condition_candidates(task, basis, means_of(X, c), covs, X, c, **opts)
        return W, gate_fk + info["fk_evaluations"]

    return predict


class GatingGate:
    """A TaskMP's own gating as a gate (``choose``, ``log_pair_proba``), optionally on columns
    ``cols`` of x (a product's factor)."""

    def __init__(self, model, cols=None):
        self.model, self.cols = model, cols

    def log_pair_proba(self, X):
        return self.model.log_gating_proba(X if self.cols is None else X[:, self.cols])

    def choose(self, X):
        return np.argmax(self.log_pair_proba(X), axis=1)
