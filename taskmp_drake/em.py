"""One EM driver for the package's mixture models: one loop, one stopping rule, one dead-component rule.

A model inherits :class:`EMMixture` and supplies only its E- and M-step (the split of
scikit-learn's ``BaseMixture.fit_predict`` into ``_e_step`` / ``_m_step`` hooks). The driver owns
everything else, identically for every model:

* **restarts** -- ``n_init`` runs, each from ``_em_initial_resp(data, seed)`` with its own seed
  drawn from ``random_state``; the run with the highest final objective is kept;
* **the loop** -- M-step, E-step, record the objective, until it changes by less than ``tol``
  (per sample, absolute) or ``max_iter`` iterations are done. ``max_iter = 0`` keeps the
  initial M-step (and its E-step) only;
* **convergence** -- ``converged`` is True when the stopping rule fired (or ``max_iter == 0``); a
  run that used up ``max_iter`` gives one :class:`sklearn.exceptions.ConvergenceWarning`;
* **the dead-component rule** -- before every M-step a component whose total responsibility
  N_k falls below :data:`MIN_COUNT` (effective data points) is switched off for the rest of the
  run: its column of the responsibilities is set to zero and the rows are renormalised. The
  ``alive`` mask is passed to both steps; a model gives a dead component weight 0 (so the E-step
  gives it responsibility 0 again). Switching off changes the objective by O(N_k), far below any
  useful ``tol`` at this threshold, and never re-seeds (re-seeding would break monotonicity);
* **one objective history** -- the objective after the initial M-step and after every
  iteration, plus any extra per-iteration scalars the E-step reports (e.g. the thesis's Q);
* **non-finite objectives** raise ``ValueError`` at the iteration where they appear.

Hook API (what a model implements)
----------------------------------
``_em_initial_resp(self, data, seed) -> resp``
    Initial responsibilities, ndarray (n, K), rows summing to one (hard k-means labels, a
    posterior under a previous fit for ``warm_start``, ...). ``seed`` is an int.
``_m_step(self, data, resp, alive, previous) -> params``
    Parameters maximising the expected complete-data objective for ``resp`` (n, K). ``alive``
    is a bool mask (K,); columns of dead components are zero. ``previous`` is the previous
    iteration's ``params`` (None at the first M-step of a run), e.g. to keep finite
    placeholders for dead components or to warm-start an iterative M-step.
``_e_step(self, data, params, alive) -> (objective, resp, extras)``
    ``objective`` (float): the per-sample objective at ``params``, the quantity EM must not
    decrease; ``resp`` (n, K): the posterior responsibilities; ``extras``: a dict of further
    floats recorded per iteration (may be empty).

``data`` is whatever the model passes to :meth:`EMMixture._run_em` (a tuple of arrays). The model
also provides the parameters ``tol`` and ``max_iter`` and optionally ``n_init`` (default 1) and
``verbose`` (default 0: quiet, 1: one line per run, 2: one line per iteration).

:meth:`EMMixture._run_em` returns an :class:`EMResult`; :meth:`EMMixture._store_em_result` sets the
fitted attributes every model shares (``converged_``, ``n_iter_``, ``lower_bound_``,
``log_likelihood_history_`` and one ``<name>_history_`` per extra).
"""

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from sklearn.exceptions import ConvergenceWarning

from taskmp_drake._checks import check_random_state

__all__ = ["EMMixture", "EMResult", "MIN_COUNT", "apply_dead_rule", "ConvergenceWarning"]

#: A component whose total responsibility N_k is below this many effective data points is dead.
MIN_COUNT = 1e-6


@dataclass
class EMResult:
    """Outcome of one EM run (the kept one of ``n_init``).

    Attributes
    ----------
    params : object
        The model's parameters after the last M-step.
    history : list of float
        Objective after the initial M-step and after every iteration (n_iter + 1 entries).
    extras : dict of str -> list of float
        Every extra scalar of the E-step, aligned with ``history``.
    converged : bool
    n_iter : int
    alive : ndarray of bool, shape (K,)
    last_change : float
        |objective change| of the last iteration (inf if none).
    times : list of float
        Wall time of every iteration (M-step + E-step), seconds.
    init : int
        Index of the kept restart.
    """

    params: object
    history: list
    extras: dict = field(default_factory=dict)
    converged: bool = False
    n_iter: int = 0
    alive: np.ndarray = None
    last_change: float = np.inf
    times: list = field(default_factory=list)
    init: int = 0

    @property
    def n_dead(self):
        """Components switched off during the run."""
        return int(np.sum(~self.alive))


def apply_dead_rule(resp, alive):
    """Switch off components with N_k < :data:`MIN_COUNT`; renormalise the rows.

    Parameters
    ----------
    resp : ndarray, shape (n, K)
    alive : ndarray of bool, shape (K,)
        Components alive so far (dead ones stay dead).

    Returns
    -------
    resp : ndarray, shape (n, K)
        Dead columns zero, rows summing to one (a new array only if something changed).
    alive : ndarray of bool, shape (K,)
    """
    alive = alive & (resp.sum(axis=0) >= MIN_COUNT)
    if not np.any(alive):
        raise ValueError("every component lost its responsibility; check the data and the model")
    if np.all(alive):
        return resp, alive
    resp = resp * alive[None, :]
    rows = resp.sum(axis=1, keepdims=True)
    if np.any(rows <= 0):
        raise ValueError(
            f"{int(np.sum(rows <= 0))} point(s) have all their responsibility on dead components"
        )
    return resp / rows, alive


class EMMixture:
    """Mixin holding the EM driver; see the module docstring for the hooks a model supplies."""

    #: warn (UserWarning) when components are switched off; models with many optional components
    #: (a gate over P pairs) turn it off
    _em_warn_dead = True

    def _run_em(self, data, random_state, n_init=None):
        """Run EM ``n_init`` times (default ``self.n_init`` or 1) and return the best run.

        Parameters
        ----------
        data : tuple
            Passed unchanged to the hooks.
        random_state : None, int or RandomState
            Draws one int seed per restart for ``_em_initial_resp``.
        n_init : int, optional
            Overrides ``self.n_init`` (e.g. 1 for a warm start).

        Returns
        -------
        EMResult
        """
        n_init = int(getattr(self, "n_init", 1) if n_init is None else n_init)
        rng = check_random_state(random_state)
        seeds = rng.randint(np.iinfo(np.int32).max, size=n_init)
        best = None
        for init, seed in enumerate(seeds):
            result = self._em_single_run(data, int(seed), init)
            if best is None or result.history[-1] > best.history[-1]:
                best = result
        K = best.alive.size
        if best.n_dead and self._em_warn_dead:
            warnings.warn(
                f"{best.n_dead} of {K} components lost all responsibility and were "
                f"dropped (switched off); {K - best.n_dead} remain",
                UserWarning,
                stacklevel=3,
            )
        if not best.converged:
            warnings.warn(
                f"{type(self).__name__}: EM did not converge in max_iter={self.max_iter} iterations "
                f"(last change {best.last_change:.3e} >= tol={self.tol}); increase max_iter or tol",
                ConvergenceWarning,
                stacklevel=3,
            )
        return best

    def _em_single_run(self, data, seed, init):
        tol = float(self.tol)
        max_iter = int(self.max_iter)
        verbose = int(getattr(self, "verbose", 0))
        resp = np.asarray(self._em_initial_resp(data, seed), dtype=float)
        alive = np.ones(resp.shape[1], dtype=bool)
        resp, alive = apply_dead_rule(resp, alive)
        params = self._m_step(data, resp, alive, None)
        obj, resp, extras = self._e_step(data, params, alive)
        _check_finite(obj, 0)
        history = [float(obj)]
        extra_hist = {k: [float(v)] for k, v in extras.items()}
        times = []
        converged = max_iter == 0
        change = np.inf
        n_iter = 0
        for n_iter in range(1, max_iter + 1):
            t0 = time.perf_counter()
            resp, alive = apply_dead_rule(resp, alive)
            params = self._m_step(data, resp, alive, params)
            obj, resp, extras = self._e_step(data, params, alive)
            times.append(time.perf_counter() - t0)
            _check_finite(obj, n_iter)
            change = float(obj) - history[-1]
            history.append(float(obj))
            for k, v in extras.items():
                extra_hist.setdefault(k, []).append(float(v))
            if verbose >= 2:
                print(f"  init {init} iter {n_iter:4d}  objective {obj:.8g}  change {change:.3e}")
            if abs(change) < tol:
                converged = True
                break
        if max_iter == 0:
            n_iter = 0
        if verbose >= 1:
            print(
                f"{type(self).__name__} init {init}: objective {history[-1]:.8g} after {n_iter} "
                f"iterations, converged={converged}, alive={int(alive.sum())}/{alive.size}"
            )
        return EMResult(params, history, extra_hist, converged, n_iter, alive, abs(change), times, init)

    def _store_em_result(self, result, shift=0.0, extra_shifts=None):
        """Set ``converged_``, ``n_iter_``, ``lower_bound_``, ``log_likelihood_history_``, extras.

        Parameters
        ----------
        result : EMResult
        shift : float
            Constant added to the objective history (e.g. a change-of-variables log-Jacobian).
        extra_shifts : dict of str -> float, optional
            Constant added to each extra's history (default: ``shift``).
        """
        extra_shifts = extra_shifts or {}
        self.converged_ = bool(result.converged)
        self.n_iter_ = int(result.n_iter)
        self.log_likelihood_history_ = np.asarray(result.history, dtype=float) + shift
        for k, v in result.extras.items():
            setattr(self, f"{k}_history_", np.asarray(v, dtype=float) + extra_shifts.get(k, shift))
        self.lower_bound_ = float(self.log_likelihood_history_[-1])


def _check_finite(obj, it):
    if not np.isfinite(obj):
        raise ValueError(
            f"EM produced a non-finite objective ({obj}) at iteration {it}; check the data "
            "(scale, duplicates) and the regularisers"
        )
