"""Generation of a demonstration set: sample, solve, replace the unsolved, fit weights, cache."""

import functools
import hashlib
import os
import time

import numpy as np

from taskmp_drake._checks import check_int
from taskmp_drake._paths import git_commit
from taskmp_drake.demos.dataset import FORMAT_VERSION, DemoSet, cached_demo_set, replace_unsolved
from taskmp_drake.demos.postures import MAX_PASSES, solve_postures
from taskmp_drake.demos.profile import COST_TEXT, profile_cost, rest_posture, time_profile
from taskmp_drake.demos.solver import START_SCALES, _check_q_ref, default_n_starts
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import Task, make_task
import taskmp_drake

#: Version of the posture solver; part of every cache key, so a change of the generator's output
#: rebuilds stale caches. 2: joint limits, step cap and nominal postures (planar output unchanged);
#: 3: warm-start passes until no demo improves (at most 3 before); 4: Gauss-Newton before every
#: Newton-KKT solve, default starts max(8, n - m) (16 on Task1; max(8, 6 (n - m)) with joint
#: limits: 24 on the iiwa's sub-tasks), Cholesky-tested Newton steps, passes skip neighbour
#: postures in the demo's own basin; 5: the Drake stage checks every demo by its constraint
#: rebuilt from the plant's kinematics (:func:`drake_residual_error`) and the default
#: ``polish="certify"`` runs SNOPT only where the Newton-KKT certificate fails ("verify" no longer
#: evaluates the numpy constraint inside a Drake program; postures unchanged).
SOLVER_VERSION = 5


def _version():
    return taskmp_drake.__version__


@functools.lru_cache(maxsize=1)
def _git_commit():
    """The checkout's commit, asked once per process (a ``git`` subprocess costs ~10 ms per set)."""

    return git_commit()


@functools.lru_cache(maxsize=32)
def _named_task(name):
    """``make_task(name)``, built once per process: building checks the range box against the
    workspace (a grid of 5^6 points for the spatial pose), which would dominate small sets."""
    return make_task(name)


#: Weight fits of :func:`generate_demos` (the first is the default).
WEIGHT_FITS = ("via-exact", "ridge")


def check_set_arguments(n, seed, n_times, n_basis, weight_fit):
    """``(n, seed, n_times, n_basis)`` of a demonstration set, checked (``TypeError`` /
    ``ValueError`` naming the argument); ``weight_fit`` must be one of :data:`WEIGHT_FITS`."""
    n = check_int("n", n, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    n_times = check_int("n_times", n_times, minimum=2)
    n_basis = check_int("n_basis", n_basis, minimum=1)
    if weight_fit not in WEIGHT_FITS:
        raise ValueError(f"weight_fit must be one of {WEIGHT_FITS}, got {weight_fit!r}")
    return n, seed, n_times, n_basis


def fit_weights(basis, times, Q, q_v, via_time, ridge, weight_fit="via-exact"):
    """ProMP weights of trajectories ``Q`` (n, T, D) whose via postures are ``q_v`` (n, D) at
    ``via_time``: the thesis's ridge fit, or (``"via-exact"``) that fit constrained to reproduce
    ``q_v`` exactly at ``via_time``."""
    return fit_weights_at(basis, times, Q, [via_time], q_v[:, None, :], ridge, weight_fit)


def fit_weights_at(basis, times, Q, via_times, via_values, ridge, weight_fit="via-exact"):
    """:func:`fit_weights` with any number of via points: ``via_values`` (n, k, D) at the k
    ``via_times`` (the sequential tasks' two)."""
    if weight_fit == "ridge":
        return basis.weights(times, Q, ridge=ridge)
    return basis.weights(times, Q, ridge=ridge, via_times=list(via_times), via_values=via_values)


def demo_config(task, n, seed, n_basis=10, n_times=100, n_starts=None, basis_kind="gaussian",
                ridge=1e-10, n_neighbours=10, max_passes=MAX_PASSES, polish="certify",
                max_iter=100, weight_fit="via-exact"):
    """The full configuration of a dataset (a JSON-able dict); its SHA-256 is the cache key."""
    return {
        "format_version": FORMAT_VERSION,
        "package_version": _version(),
        "task": task.config(),
        "n": n,
        "seed": seed,
        "basis": {"n_basis": n_basis, "kind": basis_kind, "ridge": ridge, "fit": weight_fit},
        "n_times": n_times,
        "solver": {
            "method": "batched Gauss-Newton + Newton-KKT min-norm posture + neighbour warm starts "
                      "+ Drake",
            "version": SOLVER_VERSION,
            "n_starts": default_n_starts(task) if n_starts is None else n_starts,
            "start_scales": list(START_SCALES),
            "n_neighbours": n_neighbours,
            "max_passes": max_passes,
            "polish": polish,
            "max_iter": max_iter,
        },
    }


def generate_demos(
    task: Task | str,
    n: int,
    seed: int,
    n_basis: int = 10,
    n_times: int = 100,
    n_starts: int | None = None,
    n_jobs: int = 1,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
    basis_kind: str = "gaussian",
    ridge: float = 1e-10,
    n_neighbours=10,
    max_passes=MAX_PASSES,
    polish="certify",
    max_iter=100,
    use_cache=True,
    q_ref=None,
    weight_fit="via-exact",
):
    """Sample n task variables and compute their optimal demonstrations (cached).

    Parameters
    ----------
    task : Task or str
        A task or a name for :func:`~taskmp_drake.tasks.make_task`.
    n : int
        Number of demonstrations (>= 1); exactly n solved ones are returned.
    seed : int
        Seed of the task samples (``task.sample(n, seed)``) and of the solver's random starts.
    n_basis : int
        Basis functions per joint.
    n_times : int
        Sample times ``linspace(0, 1, n_times)`` of the trajectories (>= 2).
    n_starts : int, optional
        Random starts per demo (default :func:`default_n_starts`).
    n_jobs : int
        Worker processes (results identical for every value). Workers are started with the
        ``spawn`` method, so a script that calls this with n_jobs > 1 needs the usual
        ``if __name__ == "__main__":`` guard.
    cache_dir : str or Path, optional
        Default :func:`default_cache_dir`. The file is ``demos_<task>_<sha256[:20]>.npz``. A
        cache file that does not pass :meth:`DemoSet.load` is rebuilt (with a warning); a cache
        that cannot be written (read-only, full) only warns and the demonstrations are returned.
    progress : bool, default False
        tqdm progress bars (the ``taskmp demos`` command shows them; a library stays quiet).
    basis_kind : {"gaussian", "vonmises"}
    ridge : float
        Ridge of the weight regression.
    weight_fit : {"via-exact", "ridge"}
        ``"via-exact"`` (default): the ridge fit constrained to pass exactly through the via
        posture at ``t_v`` (``Basis.weights(..., via_times=...)``), so the demonstrations' own
        weights have no representation floor; ``"ridge"``: the thesis's plain fit (Eq. 6), whose
        10-function basis stores the via posture as 0.998957 q_v. Part of the cache key.
    n_neighbours, max_passes, polish, max_iter
        See :func:`solve_postures`.
    use_cache : bool
        False: always compute (and do not write).
    q_ref : array_like, shape (n_links,) or (n, n_links), optional
        Nominal via posture of every demonstration: the posture minimises ``|q_v - q_ref|^2``
        subject to the task (default 0, the minimum-norm posture); the trajectory stays
        ``s(t) q_v`` and ``costs`` stay ``int |q''|^2``. A replaced sample keeps its row's
        ``q_ref``. Its SHA-256 enters the cache key.

    Returns
    -------
    demos : DemoSet

    Raises
    ------
    RuntimeError
        If some samples stay unsolved after three replacement rounds; the message names them.
    """

    if isinstance(task, str):
        task = _named_task(task)
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task or a task name, got {type(task).__name__}")
    n, seed, n_times, n_basis = check_set_arguments(n, seed, n_times, n_basis, weight_fit)
    basis = Basis(n_basis, kind=basis_kind)
    config = demo_config(task, n, seed, n_basis, n_times, n_starts, basis_kind, ridge, n_neighbours,
                         max_passes, polish, max_iter, weight_fit)
    q_ref = _add_nominal_postures(config, q_ref, n, task.n_links)
    key, path, cached = cached_demo_set(DemoSet, task, config, cache_dir, use_cache)
    if cached is not None:
        return cached

    t_start = time.perf_counter()
    solver_kw = dict(seed=seed, n_starts=n_starts, n_neighbours=n_neighbours, max_passes=max_passes,
                     polish=polish, max_iter=max_iter, n_jobs=n_jobs, progress=progress)
    X, q_v, sol, replacements = _solve_samples(task, n, seed, q_ref, solver_kw)
    times, Q, d_v = _trajectories(task, q_v, n_times)
    W = fit_weights(basis, times, Q, q_v, task.via_time, ridge, weight_fit)
    costs = profile_cost(task.via_time) * np.sum(d_v**2, axis=1)
    elapsed = time.perf_counter() - t_start
    meta = _metadata(task, config, key, basis, costs, seed, replacements, sol, elapsed, n)
    demos = DemoSet(X=X, q_v=q_v, times=times, Q=Q, W=W, costs=costs, metadata=meta)
    if use_cache:
        demos.save_to_cache(path)
    return demos


def _add_nominal_postures(config, q_ref, n, n_links):
    """Nominal postures as an (n, n_links) array (None stays None), their SHA-256 added to the
    configuration's solver part (so they enter the cache key)."""
    if q_ref is not None:
        q_ref = _check_q_ref(q_ref, n, n_links)
        config["solver"]["q_ref_sha256"] = hashlib.sha256(
            np.ascontiguousarray(q_ref).tobytes()).hexdigest()
    return q_ref


def _solve_samples(task, n, seed, q_ref, solver_kw):
    """``(X, q_v, sol, replacements)``: n samples of the task and their via postures, the
    unsolved ones replaced (:func:`replace_unsolved`); ``sol`` the first solve's result."""
    X = task.sample(n, random_state=seed)
    sol = solve_postures(task, X, q_ref=q_ref, **solver_kw)
    q_v, solved = sol["q_v"], sol["solved"].copy()

    def resolve(bad, new_X):
        sub = solve_postures(task, new_X, reference=(X[solved], q_v[solved]),
                             q_ref=None if q_ref is None else q_ref[bad], **solver_kw)
        q_v[bad] = sub["q_v"]
        return sub["solved"]

    replacements = replace_unsolved(task, X, seed, solved, resolve)
    return X, q_v, sol, replacements


def _trajectories(task, q_v, n_times):
    """``(times, Q, d_v)``: the sample times, the motions ``q_rest + s(t) (q_v - q_rest)``
    (n, T, n_links) and the via displacements ``d_v = q_v - q_rest``."""
    times = np.linspace(0.0, 1.0, n_times)
    s = time_profile(times, task.via_time)
    q_rest = rest_posture(task)  # None: rest at q = 0 (the arithmetic of every earlier arm)
    d_v = q_v if q_rest is None else q_v - q_rest
    # (T,) x (n, n_links) -> (n, T, n_links)
    Q = np.einsum("t,nd->ntd", s, d_v)
    if q_rest is not None:
        Q += q_rest
    return times, Q, d_v


def _metadata(task, config, key, basis, costs, seed, replacements, sol, elapsed, n):
    """The JSON-able metadata of a generated :class:`DemoSet`."""
    b = config["basis"]
    return {
        "config": config,
        "cache_key": key,
        "task": task.config(),
        "ranges": {k: list(v) for k, v in task.ranges.items()},
        "arm": {"n_links": task.n_links, "link_length": task.link_length},
        "basis": {"n_basis": b["n_basis"], "kind": b["kind"], "width": basis.width,
                  "ridge": b["ridge"], "fit": b["fit"]},
        "solver": config["solver"],
        "cost": {
            "definition": COST_TEXT,
            "profile_cost": profile_cost(task.via_time),
            "min": float(costs.min()), "median": float(np.median(costs)),
            "max": float(costs.max()), "mean": float(costs.mean()),
        },
        "seed": seed,
        "failures": {"n_replaced": len(replacements), "replacements": replacements},
        "warm_start": {
            "passes": sol["passes"],
            "improved_fraction": float(sol["improved"].mean()),
            "polish_changed_fraction": float(sol["polish_changed"].mean()),
            **sol["start_stats"],
        },
        "timings": {**sol["timings"], "total": elapsed, "per_demo": elapsed / n},
        "version": {"package": _version(), "git_commit": _git_commit(), "drake": _drake_version()},
    }


@functools.lru_cache(maxsize=1)
def _drake_version():
    """The installed Drake's version, asked once per process (reading the package metadata for every
    set was a visible part of a small set's time)."""
    try:
        from importlib.metadata import version

        return version("drake")
    except Exception:
        return None
