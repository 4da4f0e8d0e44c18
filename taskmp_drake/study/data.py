"""Which demonstration sets a study reads, and preparing them before the sweep.

A *task key* names a task of :data:`taskmp_drake.tasks.TASKS` or a study variant of one with
other ranges (:data:`VARIANTS`: e.g. ``task2-wide`` is Task2 in ``tasks.TASK2_WIDE_RANGES``,
``task1-narrow`` Task1 in a box of a quarter of the side, ``spatial-pose-narrow`` likewise). The
same (task key, n, seed) is the same cached demonstration set in every study (``taskmp_drake.demos``
cache); smaller training sets of a training-size sweep are the first n points of the largest one.
Datasets are generated in the parent process before the sweep, so workers only read the cache.
"""

import os
import time
from taskmp_drake.demos import generate_demos
from taskmp_drake.study.context import cache_dir_of
from taskmp_drake.tasks import TASK2_WIDE_RANGES, TASKS, make_task as _make


def _variants():
    return {
        "task1-narrow": ("task1", {"y_11": (-1.0, 1.0), "y_ee": (-1.0, 1.0)}),
        "task2-wide": ("task2", dict(TASK2_WIDE_RANGES)),
        # spatial-pose's default box shrunk to a quarter of its side about its centre, as
        # task1-narrow (written out: building the task here would parse the plant; tested)
        "spatial-pose-narrow": ("spatial-pose", {
            "x": (0.60625, 0.64375), "y": (-0.0375, 0.0375), "z": (0.39375, 0.45625),
            "rx": (-0.1, 0.1), "ry": (-0.1, 0.1), "rz": (-0.1, 0.1)}),
    }


#: Study variants: key -> (task name, ranges). Filled lazily (reads ``tasks``).
VARIANTS = None


def variants():
    global VARIANTS
    if VARIANTS is None:
        VARIANTS = _variants()
    return VARIANTS


def task_names():
    """Every task key a study accepts: the task registry plus the range variants."""

    return tuple(sorted(set(TASKS) | set(variants())))


def base_task(key):
    """The registry task of a task key (a variant's task, else the key itself)."""
    return variants()[key][0] if key in variants() else key


def make_task(key, arm=None):
    """The task object of a task key; ``arm`` a study's model spec
    (:meth:`~taskmp_drake.study.config.StudyConfig.model_spec`) or None (the task's own arm)."""

    if arm is not None:
        from taskmp_drake.tasks import task_on_model

        return task_on_model(base_task(key), arm["model"], arm.get("ee_frame"),
                             model_sha256=arm.get("model_sha256"))
    if key in variants():
        name, ranges = variants()[key]
        return _make(name, ranges={k: tuple(v) for k, v in ranges.items()})
    return _make(key)


def load_demos(task_key, n, seed, demos, cache_dir=None, progress=False, n_jobs=1):
    """The cached demonstration set of (task key, n, seed); generated if missing.

    ``cache_dir`` None: the demos default (:func:`taskmp_drake.demos.default_cache_dir`); a cell
    passes its run's (:attr:`~taskmp_drake.study.context.RunContext.cache_dir`).

    Returns
    -------
    DemoSet
        ``X`` (n, dim), ``W`` (n, dw), ``basis``, ``task``.
    """

    demos = dict(demos)
    task = make_task(task_key, demos.pop("arm", None))
    return generate_demos(task, n, seed, cache_dir=cache_dir, progress=progress,
                          n_jobs=n_jobs, **demos)


def prepare(cfg, cache_dir=None, progress=False, n_jobs=None, splits=("train", "validation", "test")):
    """Generate (or load) every dataset of the study in this process, before the sweep.

    Returns
    -------
    seconds : float
        Wall time spent (mostly demonstration solves on an empty cache).
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    n_jobs = (os.cpu_count() or 1) if n_jobs in (None, -1) else n_jobs
    specs = [s for s in cfg.dataset_specs() if s[3] in splits]
    for task, n, seed, _split in tqdm(specs, desc="datasets", unit="set", disable=not progress,
                                      dynamic_ncols=True):
        load_demos(task, n, seed, cfg.demo_options(), cache_dir, progress=False, n_jobs=n_jobs)
    return time.perf_counter() - start


def cell_data(p, splits=("train", "test"), run=None):
    """The demonstration sets of a cell: ``{split: DemoSet}`` plus the training arrays cut to
    ``n_used``, read from ``run.cache_dir`` (``run`` a
    :class:`~taskmp_drake.study.context.RunContext`; None: the demos default folder). A cell receives the seeds of exactly the splits it may read:
    selection cells get no test seed (and so cannot load test data)."""
    out = {}
    cache_dir = cache_dir_of(run)
    for split in splits:
        seed = p[f"{split}_seed"]
        out[split] = load_demos(p["task"], p[f"n_{split}"], seed, p["demos"], cache_dir)
    n_used = p.get("n_used", p["n_train"])
    Xtr, Wtr = out["train"].X[:n_used], out["train"].W[:n_used]
    return out, Xtr, Wtr
