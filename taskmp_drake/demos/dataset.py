"""Demonstration sets on disk: :class:`DemoSet` (hashed ``.npz``), the cache and its keys.

Also :func:`replace_unsolved`, the one loop that redraws unsolved samples for every generator.
"""

import copy
import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from taskmp_drake._paths import cache_dir
from taskmp_drake.fileio import atomic_open
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import task_from_config

FORMAT_VERSION = 1


@dataclass
class DemoSet:
    """A set of optimal demonstrations of one task.

    Attributes
    ----------
    X : ndarray, shape (n, dim)
        Task variables.
    q_v : ndarray, shape (n, n_links)
        Minimum-norm via postures.
    times : ndarray, shape (T,)
    Q : ndarray, shape (n, T, n_links)
        Joint trajectories ``s(t) q_v``.
    W : ndarray, shape (n, n_links * n_basis)
        ProMP weights (``Basis.weights``, stacked per joint).
    costs : ndarray, shape (n,)
        ``int |q''|^2 = profile_cost(t_v) |q_v|^2``.
    metadata : dict
        JSON-able: ``config`` (the full configuration, whose SHA-256 is the cache key), ``task``,
        ``ranges``, ``arm``, ``basis``, ``solver``, ``cost``, ``seed``, ``failures``,
        ``warm_start``, ``timings``, ``version``.
    """

    X: np.ndarray
    q_v: np.ndarray
    times: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    costs: np.ndarray
    metadata: dict = field(default_factory=dict)

    ARRAYS = ("X", "q_v", "times", "Q", "W", "costs")

    def __len__(self):
        return len(self.X)

    @property
    def task(self):
        """The :class:`Task`, rebuilt from the hashed configuration (``metadata["config"]``)."""
        meta = self.metadata
        return task_from_config(meta["config"]["task"] if "config" in meta else meta["task"])

    @property
    def basis(self):
        """The :class:`~taskmp_drake.promp.Basis` the weights were fitted with.

        Built from the hashed configuration (number and kind of basis functions; the width is
        the :class:`~taskmp_drake.promp.Basis` default, as in :func:`generate_demos`), so no
        unchecked field of the file can change it.
        """

        b = self.metadata["config"]["basis"] if "config" in self.metadata else self.metadata["basis"]
        return Basis(b["n_basis"], kind=b["kind"], width=b.get("width"))

    def arrays_sha256(self):
        """SHA-256 over every array's name, dtype, shape and bytes."""
        h = hashlib.sha256()
        for name in self.ARRAYS:
            a = np.ascontiguousarray(getattr(self, name))
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    @staticmethod
    def metadata_sha256(metadata):
        """SHA-256 of the metadata's canonical JSON (sorted keys), hash fields excluded."""
        meta = {k: v for k, v in metadata.items() if k not in _HASH_FIELDS}
        return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()

    def save(self, path: str | os.PathLike):
        """Write an ``.npz`` (no pickles) with the metadata and two hashes as a JSON string.

        The hashes cover every array and the whole metadata, so :meth:`load` refuses a file in
        which anything was changed. The file is written to an exclusively created temporary
        file in the target folder (never following a symlink), fsynced and renamed over
        ``path``, so a kill at any moment leaves the old file or the new one.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.metadata, arrays_sha256=self.arrays_sha256(),
                    metadata_sha256=self.metadata_sha256(self.metadata))
        with atomic_open(path, "wb") as fh:
            np.savez(
                fh, metadata_json=np.array(json.dumps(meta, sort_keys=True)),
                **{k: getattr(self, k) for k in self.ARRAYS},
            )
        return path

    def save_to_cache(self, path: str | os.PathLike):
        """:meth:`save` for a cache: a write error (read-only or full cache) only warns.

        Returns True when the file was written. The demonstrations just computed stay usable
        either way, so a cache that cannot be written never discards work.
        """
        path = Path(path)
        _remove_stale_temporaries(path)
        try:
            self.save(path)
        except OSError as exc:
            warnings.warn(f"demo cache not written ({path}: {exc.strerror or exc}); returning "
                          "the demonstrations without caching them", RuntimeWarning, stacklevel=3)
            return False
        return True

    @classmethod
    def load(cls, path: str | os.PathLike, expected_config=None):
        """Read a file written by :meth:`save`; ``ValueError`` naming the file and the problem.

        Refused: unreadable or truncated files, missing members, another format version,
        arrays or metadata that do not match their stored hashes (an edited file), arrays of
        inconsistent shapes or with non-finite values, and a stored configuration other than
        ``expected_config``.

        Parameters
        ----------
        path : str or Path
        expected_config : dict, optional
            When given, the stored ``metadata["config"]`` must equal it.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if not hasattr(data, "files"):
                    raise ValueError("not an .npz archive")
                meta = json.loads(str(data["metadata_json"][()]))
                arrays = {k: data[k] for k in cls.ARRAYS}
            if not isinstance(meta, dict):
                raise ValueError("metadata is not a JSON object")
        except Exception as exc:  # truncated zip, missing member, bad JSON, ...
            raise ValueError(f"{path} is not a readable demo set: {type(exc).__name__}: {exc}") from None
        config = meta.get("config")
        if not isinstance(config, dict) or config.get("format_version") != FORMAT_VERSION:
            got = config.get("format_version") if isinstance(config, dict) else None
            raise ValueError(f"{path}: demo set format version {got!r}, expected {FORMAT_VERSION}")
        if expected_config is not None and config != expected_config:
            keys = sorted(k for k in set(config) | set(expected_config)
                          if config.get(k) != expected_config.get(k))
            raise ValueError(f"{path}: stored configuration differs from the requested one "
                             f"(in {', '.join(keys)})")
        stored_hash = meta.pop("arrays_sha256", None)
        stored_meta_hash = meta.pop("metadata_sha256", None)
        demo = cls(metadata=meta, **arrays)
        if stored_hash != demo.arrays_sha256():
            raise ValueError(f"{path}: array hash does not match its metadata (corrupt file)")
        if stored_meta_hash != cls.metadata_sha256(meta):
            raise ValueError(f"{path}: metadata hash does not match (edited or corrupt file, or "
                             "written by a version without a metadata hash)")
        demo._check_consistent(path)
        return demo

    def _check_consistent(self, path):
        """Shapes agree with each other and with the configuration; values are finite."""
        cfg = self.metadata["config"]
        try:
            n, n_times, n_basis = cfg["n"], cfg["n_times"], cfg["basis"]["n_basis"]
            dim, n_links = len(cfg["task"]["ranges"]), self.metadata["arm"]["n_links"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: metadata lacks {exc}") from None
        want = {"X": (n, dim), "q_v": (n, n_links), "times": (n_times,),
                "Q": (n, n_times, n_links), "W": (n, n_links * n_basis), "costs": (n,)}
        for name, shape in want.items():
            a = getattr(self, name)
            if a.shape != shape:
                raise ValueError(f"{path}: {name} has shape {a.shape}, expected {shape}")
            if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise ValueError(f"{path}: {name} must hold finite floats")


_HASH_FIELDS = ("arrays_sha256", "metadata_sha256")
STALE_SECONDS = 3600.0  # a temporary this old belongs to a killed write, not a running one


def _remove_stale_temporaries(path):
    """Delete ``.<name>.*.tmp`` files beside ``path`` left by writes killed over an hour ago."""
    now = time.time()
    try:
        candidates = list(path.parent.glob(f".{path.name}.*.tmp"))
    except OSError:
        return
    for tmp in candidates:
        try:
            if now - tmp.lstat().st_mtime > STALE_SECONDS:
                tmp.unlink()  # a symlink is removed itself, never followed
        except OSError:
            pass


def default_cache_dir():
    """``$TASKMP_CACHE_DIR`` if set, else the user cache directory (see :mod:`taskmp_drake._paths`)."""

    return cache_dir()


def config_key(config):
    """SHA-256 hex digest of a configuration dict (sorted-key JSON)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def replace_unsolved(task, X, seed, solved, resolve, note=None, rounds=3):
    """Redraw the unsolved samples of ``X`` and solve them again, in place; the replacement records.

    Round k = 1 .. ``rounds`` draws the still-unsolved rows anew from ``RandomState([seed, k])``
    (deterministic), writes them into ``X`` and calls ``resolve(bad, new_X)``, which stores the new
    solutions in the caller's arrays and returns their solved flags (``solved`` is updated here;
    while ``resolve`` runs, ``solved[bad]`` is still False, so ``X[solved]`` are the solved rows).
    ``note(i)`` adds fields to row i's record. ``RuntimeError`` if rows stay unsolved.
    """
    replacements = []
    for round_ in range(1, rounds + 1):
        bad = np.flatnonzero(~solved)
        if bad.size == 0:
            break
        new_X = task.sample(bad.size, random_state=np.random.RandomState([seed, round_]))
        for i, x in zip(bad, new_X):
            replacements.append({"index": int(i), "round": round_, "old_x": X[i].tolist(),
                                 "new_x": x.tolist(), **(note(i) if note else {})})
        X[bad] = new_X
        solved[bad] = resolve(bad, new_X)
    if not np.all(solved):
        bad = np.flatnonzero(~solved)
        raise RuntimeError(
            f"{bad.size} of {len(X)} {task.name} demonstrations stayed unsolved after {rounds} "
            "replacement rounds: " + "; ".join(f"#{i}: {X[i].tolist()}" for i in bad[:5])
        )
    return replacements


def cached_demo_set(cls, task, config, cache_dir=None, use_cache=True):
    """``(key, path, demos)``: the cache key of ``config``, its file in the cache folder, and the
    set of class ``cls`` stored there (None when absent, not asked for, or stale -- a stale or
    damaged file warns and is rebuilt by the caller)."""
    key = config_key(config)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir())
    path = path / f"demos_{task.name}_{key[:20]}.npz"
    if use_cache and path.exists():
        try:
            return key, path, _load_memoised(cls, path, key, config)
        except ValueError as exc:
            warnings.warn(f"rebuilding the demo cache: {exc}", RuntimeWarning, stacklevel=3)
    return key, path, None


_LOADED = {}  # (class, path, mtime_ns, size, key) -> a validated DemoSet, newest last
LOADED_MAX = 32  # sets kept in memory (a study reads each of its sets many times)


def _load_memoised(cls, path, key, config):
    """``cls.load(path, expected_config=config)``, read and validated once per file version.

    A study reads the same cached set once per cell (a quick run: ~15 times each), and the
    decompression and hashing dominated a cache hit. The memo is keyed by the file's
    modification time and size, so a rewritten or edited file is read (and checked) again;
    every call returns its own copy of the arrays and metadata."""
    st = path.stat()
    memo_key = (cls, str(path.resolve()), st.st_mtime_ns, st.st_size, key)
    demo = _LOADED.pop(memo_key, None)
    if demo is None:
        demo = cls.load(path, expected_config=config)
    _LOADED[memo_key] = demo
    while len(_LOADED) > LOADED_MAX:
        _LOADED.pop(next(iter(_LOADED)))
    return cls(metadata=copy.deepcopy(demo.metadata),
               **{name: getattr(demo, name).copy() for name in cls.ARRAYS})
