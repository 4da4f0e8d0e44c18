"""Run logs: one Rerun recording (``run.rrd``) and one MCAP file (``run.mcap``) per run.

Science-agnostic sinks for the studies. A :class:`RunLog` owns

* a ``rr.RecordingStream(application_id="taskmp_drake")`` that saves to ``<dir>/run.rrd``.
  It never spawns a viewer; :meth:`RunLog.close` disconnects the stream, which is what writes the
  file's footer. Open it with ``rerun <dir>/run.rrd``. If the process is killed, the file has
  no footer (``rerun rrd verify`` fails) but ``rerun.chunk.RrdReader(...).stream()`` and the
  viewer still read every chunk the SDK's batcher had written (measured: 765 of ~1000 one-row
  logs survived a SIGKILL after 3 s); call ``RunLog.recording.flush()`` to force a write.
* an MCAP writer on ``<dir>/run.mcap`` with JSON schemas and ``"json"``-encoded channels, one
  channel per topic, registered on first use. It is written **unchunked**
  (``use_chunking=False``) and the file is flushed after every message, so a run that is killed
  (even with SIGKILL) leaves every message logged so far readable with :func:`read_mcap_messages`
  (the flush hands the bytes to the operating system; it does not ``fsync``, so a power cut may
  still lose the tail). Open it with Foxglove Studio; ``taskmp logs <dir>`` summarises it (and
  ``run.rrd``) from the installed environment, ``--topic T`` prints a topic as JSON lines.

Timelines: curves use a ``sequence`` timeline (default ``"iteration"``); arm motions use a
``duration`` timeline ``"time"`` in seconds. Bulk data goes through ``send_columns``, which does
not touch the stream's sticky ``set_time`` state; :meth:`RunLog.log_image` and friends that use
``log`` reset the time afterwards, so sections never inherit each other's time stamps.

Analytics: the Rerun *SDK* writing a file sends and stores nothing (checked with a scratch
``HOME``); the ``rerun`` *command line* tool does, unless the ``CI`` environment variable is set
or ``rerun analytics disable`` was run once. :func:`rerun_cli_env` returns an environment for
calling the CLI with analytics off, and :func:`verify_rrd` uses it.
"""

import contextlib
import errno
import json
import math
import numbers
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from taskmp_drake._checks import as_float_array
# the readers (and ``taskmp logs``) live in logread, which loads neither numpy nor Rerun
from taskmp_drake.logread import (  # noqa: F401  (re-exported: the run log's file API)
    MCAP_MAGIC,
    MCAP_NAME,
    RRD_NAME,
    RRD_ROWS_TOPIC,
    iter_mcap_records,
    mcap_topic_counts,
    read_mcap_messages,
    rerun_cli_env,
    rrd_cli_row_total,
    rrd_entity_row_counts,
    verify_rrd,
)

APPLICATION_ID = "taskmp_drake"
#: Name endings of row fields that :meth:`RunLog.cell` does not plot by default.
_NOT_METRICS = ("_seconds", "_per_query", "_seed", "seed")
#: Recording streams whose file sink failed: kept alive (never dropped, flushed or shut down).
_ABANDONED = []
#: Free bytes the run folder needs before the logs are opened (see ``RunLog._check_free_space``).
_MIN_FREE_BYTES = 1 << 20
#: log-time gap between consecutive trajectories of one topic (0.1 s)
TRAJECTORY_GAP_NS = 100_000_000

#: Fixed categorical palette (RGB, uint8) for integer label images; label k gets
#: ``PALETTE[k % len(PALETTE)]``. Colour-blind-friendly ("tab10"-like) order.
PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


# --------------------------------------------------------------------------------------------
# JSON helpers


def to_jsonable(value, stringify_keys=False):
    """Convert numpy arrays/scalars (nested in dicts, lists, tuples) to plain JSON values.

    Non-finite floats become ``None`` (JSON has no NaN or infinity). The one converter of the
    package: the sweep store uses it for result rows (with ``stringify_keys=True``).

    Parameters
    ----------
    value : object
    stringify_keys : bool, default False
        Write non-string mapping keys as ``str(key)`` instead of raising.

    Raises
    ------
    TypeError
        If a value has no JSON representation (e.g. an arbitrary object), or a key is not a str
        (unless ``stringify_keys``).
    """
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                if not stringify_keys:
                    raise TypeError(f"JSON object keys must be str, got {type(k).__name__} {k!r}")
                k = str(k)
            out[k] = to_jsonable(v, stringify_keys)
        return out
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, stringify_keys) for v in value]
    if isinstance(value, (np.ndarray, np.generic)):
        return to_jsonable(value.tolist(), stringify_keys)
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        value = float(value)
        return value if math.isfinite(value) else None
    raise TypeError(f"value of type {type(value).__name__} is not JSON-serialisable: {value!r}")


def _value_schema(value):
    """Typed JSON schema of one (already :func:`to_jsonable`) value, recursing into containers.

    Integers are ``"integer"``, other numbers ``"number"`` (nullable: NaN and infinity are written
    as null), arrays carry ``items`` (the schema of their elements; mixed integer and real elements
    are numbers), objects their ``properties``. Only a value that is itself null is typed null.
    """
    if value is None:
        return {"type": "null"}
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": ["number", "null"]}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        items = [_value_schema(v) for v in value if v is not None]
        if not items:
            return {"type": "array"}
        first = items[0]
        if all(it == first for it in items):
            item = first
        elif all(it.get("type") in ("integer", ["number", "null"]) for it in items):
            item = {"type": ["number", "null"]}
        else:
            item = {}
        if len(items) < len(value) and item.get("type") not in (None, ["number", "null"]):
            kind = item["type"]
            item = {**item, "type": [kind, "null"]}
        return {"type": "array", "items": item} if item else {"type": "array"}
    if isinstance(value, dict):
        return {"type": "object", "properties": {k: _value_schema(v) for k, v in value.items()}}
    raise TypeError(f"no JSON schema for a value of type {type(value).__name__}")


def infer_json_schema(message, title):
    """An explicit JSON schema (draft 2020-12) of a message dict, derived from an example.

    Every field is typed (integer, number, string, boolean, nested object, array with ``items``)
    rather than left open, so tools such as Foxglove can plot its numbers; see
    :func:`_value_schema` for the rules. Fields are not marked required (rows of one topic may
    carry different optional columns).
    """
    schema = _value_schema(to_jsonable(message))
    if schema.get("type") != "object":
        raise TypeError(f"a message must be a dict, got {type(message).__name__}")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, **schema}


def _number_array(depth=1):
    item = {"type": ["number", "null"]}
    for _ in range(depth):
        item = {"type": "array", "items": item}
    return item


#: Explicit schemas of the channels :class:`RunLog` itself defines (one message per time step
#: where a plot over time is natural).
SCHEMAS = {
    "joint_step": {
        "type": "object",
        "properties": {
            "trajectory": {"type": "integer", "description": "index of the trajectory"},
            "step": {"type": "integer", "description": "sample index along the trajectory"},
            "time": {"type": "number", "description": "seconds from the start of the motion"},
            "n_joints": {"type": "integer"},
            "positions": {**_number_array(1), "description": "joint angles (rad) at this time"},
        },
        "required": ["trajectory", "step", "time", "positions"],
    },
    "curve_step": {
        "type": "object",
        "properties": {
            "entity": {"type": "string"},
            "timeline": {"type": "string", "description": "name of the x axis"},
            "step": {"type": "integer", "description": "x value (e.g. number of components)"},
            "values": {"type": "object", "description": "one number per series name",
                       "additionalProperties": {"type": ["number", "null"]}},
        },
        "required": ["entity", "timeline", "step", "values"],
    },
    "task_errors": {
        "type": "object",
        "properties": {
            "entity": {"type": "string"},
            "X_desired": _number_array(2),
            "X_achieved": _number_array(2),
            "squared_error": _number_array(1),
            "mse": {"type": ["number", "null"]},
        },
        "required": ["entity", "X_desired", "X_achieved", "squared_error", "mse"],
    },
}


def _titled(name, title):
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            **SCHEMAS[name]}


# --------------------------------------------------------------------------------------------
# Rerun helpers


def labels_to_rgb(labels):
    """Map an integer label image to RGB with the fixed :data:`PALETTE`.

    Parameters
    ----------
    labels : array_like of int, shape (H, W)
        Non-negative class labels.

    Returns
    -------
    rgb : ndarray of uint8, shape (H, W, 3)
    """
    arr = np.asarray(labels)
    if arr.ndim != 2:
        raise ValueError(f"labels must be a 2-D integer image (H, W), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr))
                and np.all(arr == np.round(arr))):
            raise TypeError(f"labels must hold integers, got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
    if arr.size and arr.min() < 0:
        raise ValueError(f"labels must be >= 0, got minimum {arr.min()}")
    return PALETTE[arr % len(PALETTE)]


def _free_bytes(folder):
    """Bytes available to this user in ``folder``'s file system (a large number if unknown)."""
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):
        return 1 << 62
    return st.f_bavail * st.f_frsize


def default_blueprint():
    """The layout ``run.rrd`` opens in: the arm motion, the error plots and the curves.

    Left: the arm moving (desired grey, model blue) on the ``time`` timeline. Right, stacked: the
    per-point task errors, the study curves (MSE against the number of components or training
    size) and the per-cell results as they finished; a second tab holds training curves and
    decision surfaces. Views are rooted at the entity trees the studies write (``/arm``,
    ``/errors``, ``/curves``, ``/results``, ``/training``, ``/decision_surfaces``); an empty tree
    just shows an empty view.
    """
    import rerun.blueprint as rrb

    main = rrb.Horizontal(
        rrb.Spatial2DView(name="Arm motion", origin="/arm"),
        rrb.Vertical(
            rrb.TimeSeriesView(name="Task errors (per test point)", origin="/errors"),
            rrb.TimeSeriesView(name="Curves", origin="/curves"),
            rrb.TimeSeriesView(name="Results of finished cells", origin="/results"),
        ),
        column_shares=[3, 2],
        name="Run",
    )
    extra = rrb.Horizontal(
        rrb.TimeSeriesView(name="Training log-likelihood", origin="/training"),
        rrb.Spatial2DView(name="Decision surfaces", origin="/decision_surfaces"),
        name="Training and gates",
    )
    return rrb.Blueprint(rrb.Tabs(main, extra), rrb.TimePanel(timeline="time"),
                         collapse_panels=False)


def _segment_path(path):
    """``run.rrd`` if the name is free, else the first free ``run.<k>.rrd`` (k = 1, 2, ...).

    A name is taken by anything, a dangling symlink included (``os.path.lexists``): a segment is
    always a new file, never written through a link.
    """
    if not os.path.lexists(path):
        return path
    k = 1
    while True:
        candidate = path.with_name(f"{path.stem}.{k}{path.suffix}")
        if not os.path.lexists(candidate):
            return candidate
        k += 1


def _create_exclusive(path):
    """Create ``path`` as a new empty file (``O_EXCL | O_NOFOLLOW``); return its binary handle."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    return os.fdopen(os.open(path, flags, 0o666), "wb")


def _other_segments(path, keep):
    """Segments ``run.<k>.rrd`` of ``path`` other than ``keep`` (left by killed reruns)."""
    pattern = re.compile(rf"{re.escape(path.stem)}\.\d+{re.escape(path.suffix)}")
    try:
        names = os.listdir(path.parent)
    except OSError:
        return []
    return [path.parent / n for n in sorted(names)
            if pattern.fullmatch(n) and path.parent / n != keep]


# --------------------------------------------------------------------------------------------
# The run log


class RunLog:
    """Context manager that writes one run to ``<directory>/run.rrd`` and ``<directory>/run.mcap``.

    Parameters
    ----------
    directory : str or Path
        Output folder; created (with parents) if missing. Must be writable.
    run_name : str
        Name of the run; used as the Rerun recording id and recording name.
    rerun : bool
        Write the Rerun recording.
    mcap : bool
        Write the MCAP file.

    Examples
    --------
    >>> with RunLog("logs/single/run-1", "run-1") as log:          # doctest: +SKIP
    ...     log.log_scalars("curves/loglik", np.arange(50), loglik)
    ...     log.log_json("/results", {"task": "task2", "mse": 2.1e-4})

    Every method is a no-op for a disabled sink. Methods raise ``RuntimeError`` after
    :meth:`close`.

    Reruns never truncate: when ``run.rrd`` / ``run.mcap`` already exist (a finished or killed
    earlier run of the same folder), this log writes new segments ``run.<k>.rrd`` /
    ``run.<k>.mcap`` beside them and, on a clean :meth:`close`, atomically replaces the old files
    with them (a study re-logs its finished cells first, so the new files hold everything). A
    rerun that is killed leaves the earlier files untouched and its own segment readable. The
    caller holds the run folder's lock (:class:`taskmp_drake.fileio.FolderLock`), so no two logs
    write one folder.

    Write errors never hang: Rerun flushes wait at most ``flush_timeout`` seconds, and a failed
    write (e.g. a full disk) raises ``OSError`` naming the file.
    """

    def __init__(self, directory, run_name, rerun=True, mcap=True, flush_timeout=30.0):
        if not isinstance(run_name, str) or not run_name.strip():
            raise ValueError(f"run_name must be a non-empty string, got {run_name!r}")
        if not isinstance(directory, (str, os.PathLike)):
            raise TypeError(f"directory must be a str or path, got {type(directory).__name__}")
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(
                f"cannot create run-log folder {str(self.directory)!r}: {exc}"
            ) from None
        if not self.directory.is_dir() or not os.access(self.directory, os.W_OK | os.X_OK):
            raise ValueError(f"run-log folder {str(self.directory)!r} is not a writable directory")
        if isinstance(flush_timeout, bool) or not isinstance(flush_timeout, numbers.Real) \
                or not flush_timeout > 0:
            raise ValueError(f"flush_timeout must be a positive number of seconds, got {flush_timeout!r}")
        self.flush_timeout = float(flush_timeout)
        self.run_name = run_name
        # final names, and the files written now (a new segment when the final one exists)
        self.rrd_path = self.directory / RRD_NAME if rerun else None
        self.mcap_path = self.directory / MCAP_NAME if mcap else None
        self._rrd_file = _segment_path(self.rrd_path) if rerun else None
        self._mcap_target = _segment_path(self.mcap_path) if mcap else None
        self._n_cells = 0
        self._rerun_failed = None
        self._closed = False
        self._rec = None
        self._mcap_file = None
        self._writer = None
        self._channels = {}  # topic -> channel id
        self._sequence = {}  # channel id -> next sequence number
        self._topic_end = {}  # topic -> log time of its last trajectory's end (ns)
        self._check_free_space(_MIN_FREE_BYTES)
        if rerun:
            import rerun as rr

            self._rr = rr
            self._rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=run_name)
            # the file is created here, exclusively and not through a symlink (as the MCAP side);
            # Rerun then opens that new regular file
            _create_exclusive(self._rrd_file).close()
            # the sink must exist before anything is logged; the blueprint is the file's default
            self._rec.save(self._rrd_file, default_blueprint=default_blueprint())
            self._rec.send_recording_name(run_name)
        if mcap:
            from mcap.writer import Writer

            # exclusive creation, never through a symlink: the segment name was free above
            self._mcap_file = _create_exclusive(self._mcap_target)
            # Unchunked: every record goes straight to the file, so a killed writer loses nothing
            # that was flushed (with the default 1 MB chunks a killed writer leaves no messages).
            self._writer = Writer(self._mcap_file, use_chunking=False)
            self._writer.start(profile="", library="taskmp_drake")
            self._mcap_file.flush()

    # -- lifecycle -----------------------------------------------------------------------------

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        # an exception (or interrupt) leaves a rerun's segments beside the earlier files
        self.close(promote=exc_type is None)
        return False

    def close(self, promote=True):
        """Finish both files: MCAP summary/footer, and Rerun ``disconnect`` (writes the footer).

        With ``promote`` (the default, and a clean exit of the ``with`` block) a rerun's segments
        then replace the earlier ``run.rrd`` / ``run.mcap``; otherwise (an exception ended the
        block) they stay beside them. If finishing fails (e.g. a full disk) the error is raised
        after both files were closed and the earlier files are left as they were.
        """
        if self._closed:
            return
        self._closed = True
        mcap_ok = rrd_ok = False
        try:
            if self._rec is not None:
                try:
                    self._flush_rerun()
                    rrd_ok = True
                finally:
                    if rrd_ok:
                        self._rec.disconnect()  # writes the footer; only after a good flush
                if rrd_ok and self._writer is not None:
                    self._record_rrd_rows()
        finally:  # a failing Rerun finish must not leave the MCAP file without its summary
            if self._writer is not None:
                try:
                    self._writer.finish()
                    self._mcap_file.flush()
                    os.fsync(self._mcap_file.fileno())
                    mcap_ok = True
                finally:
                    try:
                        self._mcap_file.close()
                    except OSError:
                        if mcap_ok:
                            raise
        for ok, written, final in ((mcap_ok, self._mcap_target, self.mcap_path),
                                   (rrd_ok, self._rrd_file, self.rrd_path)):
            if promote and ok and written is not None:
                if written != final:
                    os.replace(written, final)
                # segments of earlier killed reruns: superseded (a study re-logs its finished
                # cells first, so the promoted file holds everything); the caller holds the lock
                for leftover in _other_segments(final, written):
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(leftover)

    def _record_rrd_rows(self):
        """Write the finished recording's rows per entity to MCAP topic :data:`RRD_ROWS_TOPIC`.

        ``taskmp logs --verify`` compares the recording with it: a file damaged later (a flipped
        byte can leave Rerun's reader with 0 rows and ``rerun rrd verify`` content) is caught.
        """
        counts = rrd_entity_row_counts(self._rrd_file)
        try:  # what 'rerun rrd stats' counts (the fast check of --verify); None without the CLI
            cli_rows = rrd_cli_row_total(self._rrd_file)
        except (ValueError, OSError):
            cli_rows = None
        self._write_json(RRD_ROWS_TOPIC, {"file": self.rrd_path.name, "rows": counts,
                                          "total": int(sum(counts.values())),
                                          "cli_rows": cli_rows},
                         time.time_ns(), None)

    def _flush_rerun(self):
        """Flush the Rerun stream, waiting at most ``flush_timeout``; OSError if it cannot write.

        The Rerun SDK writes from a background thread; a failed write (a full disk) surfaces as a
        ``RuntimeError`` of the next flush ("file-writer thread shut down", "flush timed out"),
        which is turned into an ``OSError`` naming the file.
        """
        if self._rerun_failed is not None:
            raise self._rerun_failed
        try:
            self._rec.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:
            self._rerun_failed = self._rrd_error(str(exc))
            self._abandon_rerun()
            raise self._rerun_failed from None
        self._check_free_space(_MIN_FREE_BYTES // 64)

    def _abandon_rerun(self):
        """After a failed write: never wait on this stream again (nor let Rerun's exit hook).

        A file sink that failed mid-write can block every later flush, ``disconnect`` and the
        SDK's own ``atexit`` shutdown forever; the stream is parked (kept referenced, never
        flushed) and that hook removed, so the process still ends. Other recordings of the
        process lose only their final flush at exit.
        """
        import atexit
        import ctypes

        atexit.unregister(self._rr.rerun_shutdown)
        rec = self._rec
        # no __del__ (it would flush and disconnect orphaned recordings at interpreter exit), and
        # one reference on the native stream that is never released (its drop joins the writer)
        rec.__class__ = type("_ParkedRecordingStream", (type(rec),), {"__del__": lambda self: None})
        native = getattr(rec, "inner", None)
        if native is not None:
            ctypes.pythonapi.Py_IncRef(ctypes.py_object(native))
        _ABANDONED.append(rec)

    def _rrd_error(self, detail):
        if _free_bytes(self._rrd_file.parent) < _MIN_FREE_BYTES:
            return OSError(errno.ENOSPC, f"No space left on device: cannot write the Rerun "
                                         f"recording ({detail})", str(self._rrd_file))
        return OSError(errno.EIO, f"cannot write the Rerun recording ({detail})",
                       str(self._rrd_file))

    def _check_free_space(self, need):
        """Raise ``OSError`` (ENOSPC) when the run folder has fewer than ``need`` bytes free.

        Checked before the Rerun file is opened: with a nearly full disk ``RecordingStream.save``
        blocks forever instead of failing, so the run refuses up front with one clear error.
        """
        free = _free_bytes(self.directory)
        if free < need:
            raise OSError(errno.ENOSPC, f"No space left on device: {free} bytes free in the run "
                                        f"folder, the run logs need at least {need}",
                          str(self.directory))

    @property
    def closed(self):
        return self._closed

    @property
    def recording(self):
        """The underlying ``rr.RecordingStream`` (None if Rerun is disabled) for custom logging."""
        return self._rec

    def _check_open(self):
        if self._closed:
            raise RuntimeError("this RunLog is closed")

    @staticmethod
    def _entity(entity):
        if not isinstance(entity, str) or not entity.strip("/"):
            raise ValueError(
                f"entity must be a non-empty path string like 'curves/loglik', got {entity!r}"
            )
        return entity

    # -- MCAP ----------------------------------------------------------------------------------

    def log_json(self, topic, message, log_time_ns=None, schema=None):
        """Write one JSON message on ``topic`` to the MCAP file (flushed before returning).

        Parameters
        ----------
        topic : str
            Topic name, e.g. ``"/results"``; its channel and schema are registered on first use.
        message : dict
            JSON-serialisable after :func:`to_jsonable` (numpy arrays and scalars are fine).
        log_time_ns : int, optional
            Log (and publish) time in nanoseconds; default ``time.time_ns()``.
        schema : dict, optional
            JSON schema for the topic, used only when the topic is first registered; default a
            shallow schema inferred from the first message (:func:`infer_json_schema`).
        """
        self._check_open()
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        if not isinstance(message, dict):
            raise TypeError(f"message must be a dict, got {type(message).__name__}")
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        elif isinstance(log_time_ns, bool) or not isinstance(log_time_ns, numbers.Integral) \
                or log_time_ns < 0:
            raise ValueError(f"log_time_ns must be a non-negative integer, got {log_time_ns!r}")
        if self._writer is None:
            return
        self._write_json(topic, message, log_time_ns, schema)

    def _write_json(self, topic, message, log_time_ns, schema):
        payload = to_jsonable(message)
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
        channel = self._channels.get(topic)
        if channel is None:
            if schema is None:
                schema = infer_json_schema(payload, topic)
            elif not isinstance(schema, dict):
                raise TypeError(
                    f"schema must be a dict (a JSON schema), got {type(schema).__name__}"
                )
            schema_id = self._writer.register_schema(
                name=topic, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channel = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel
            self._sequence[channel] = 0
        seq = self._sequence[channel]
        self._sequence[channel] = seq + 1
        try:
            self._writer.add_message(
                channel_id=channel, log_time=int(log_time_ns), data=data,
                publish_time=int(log_time_ns), sequence=seq,
            )
            self._mcap_file.flush()  # the guarantee: once this returns, a SIGKILL loses nothing
        except OSError as exc:
            raise OSError(exc.errno, f"cannot write the MCAP log: {exc.strerror or exc}",
                          str(self._mcap_target)) from None

    def log_joint_trajectories(self, topic, times, Q, extra=None, log_time_ns=None):
        """Write joint trajectories to MCAP, one message per trajectory and time step.

        Parameters
        ----------
        topic : str
        times : array_like, shape (T,)
            Time stamps of the samples, seconds (>= 0).
        Q : array_like, shape (n_traj, T, n_joints) or (T, n_joints)
            Joint positions; a single trajectory may be given without the first axis.
        extra : list of dict, optional
            Per-trajectory fields merged into each of its messages (e.g. the task x).
        log_time_ns : int, optional
            Start of the first motion. Trajectories occupy consecutive windows of log time: step
            k of trajectory i is logged at ``start_i + round(times[k] * 1e9)``, with start_0 =
            ``log_time_ns`` and each next trajectory starting :data:`TRAJECTORY_GAP_NS` after the
            previous one ended, so a plot of a topic over log time shows one motion after the
            other, never interleaved. Default: now, or just after the topic's last trajectory
            (so trajectories logged by separate calls, one per test point, do not overlap either).

        Each message is ``{"trajectory": i, "step": k, "time": times[k], "n_joints": n,
        "positions": Q[i, k], **extra[i]}`` on a channel with an explicit schema
        (:data:`SCHEMAS` ``["joint_step"]``, plus the extra fields), so a plot of
        ``<topic>.positions[j]`` is joint j over time.
        """
        self._check_open()
        times = as_float_array("times", times, ndim=1)
        Q = as_float_array("Q", Q, ndim=(2, 3))
        if Q.ndim == 2:
            Q = Q[None]
        if Q.shape[1] != times.shape[0]:
            raise ValueError(
                f"Q must have shape (n_traj, T, n_joints) with T = len(times) = {times.shape[0]}, "
                f"got {Q.shape}"
            )
        if times.size and times.min() < 0:
            raise ValueError(f"times must be >= 0 seconds, got minimum {times.min():g}")
        if extra is not None:
            if not isinstance(extra, (list, tuple)) or len(extra) != Q.shape[0] \
                    or not all(isinstance(e, dict) for e in extra):
                raise ValueError(f"extra must be a list of {Q.shape[0]} dicts, got {extra!r:.80}")
        if self._writer is None:
            return
        offsets = np.rint(times * 1e9).astype(np.int64)
        if log_time_ns is None:
            t0 = max(time.time_ns(), self._topic_end.get(topic, -TRAJECTORY_GAP_NS) + TRAJECTORY_GAP_NS)
        else:
            t0 = int(log_time_ns)
        span = int(offsets[-1]) if offsets.size else 0
        schema = None
        if topic not in self._channels:
            schema = _titled("joint_step", topic)
            if extra:
                extra_props = _value_schema(to_jsonable(extra[0]))["properties"]
                schema["properties"] = {**extra_props, **schema["properties"]}
        n_joints = Q.shape[2]
        for i in range(Q.shape[0]):
            fields = to_jsonable(extra[i]) if extra is not None else {}
            rows = Q[i].tolist()
            start = t0 + i * (span + TRAJECTORY_GAP_NS)
            for k in range(Q.shape[1]):
                msg = {**fields, "trajectory": i, "step": k, "time": float(times[k]),
                       "n_joints": n_joints, "positions": rows[k]}
                self.log_json(topic, msg, log_time_ns=int(start + offsets[k]), schema=schema)
            self._topic_end[topic] = int(start + span)

    # -- Rerun (and MCAP where useful) ---------------------------------------------------------

    def log_scalars(self, entity, times, values, timeline="iteration", names=None,
                    mcap_topic=None):
        """Log a curve (or several) over a sequence timeline with one ``send_columns`` call.

        Parameters
        ----------
        entity : str
            Rerun entity path, e.g. ``"curves/loglik"``.
        times : array_like of int, shape (T,)
            Sequence values (iteration numbers, numbers of components, ...).
        values : array_like, shape (T,) or (T, k)
            One value per time, or k series (e.g. train and test) per time.
        timeline : str
            Name of the sequence timeline.
        names : list of str, optional, length k
            Series names (Rerun ``SeriesLines`` names, logged static) and MCAP field names.
        mcap_topic : str, optional
            Also write the curve to MCAP on this topic (default: ``"/" + entity``), one message
            per x value: ``{"entity", "timeline", "step": times[k], "values": {name: value}}``
            (names default to ``"value"`` or ``"value_<j>"``), at log time ``step`` ns after the
            first message, with an explicit schema. Pass ``False`` to skip MCAP.
        """
        self._check_open()
        entity = self._entity(entity)
        t = np.asarray(times)
        if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or
                               (np.issubdtype(t.dtype, np.floating) and np.all(t == np.round(t)))):
            raise ValueError(
                f"times must be a 1-D array of integers (a sequence timeline), got {t!r:.80}"
            )
        t = t.astype(np.int64)
        v = as_float_array("values", values, ndim=(1, 2), allow_nonfinite=True)
        if v.shape[0] != t.shape[0]:
            raise ValueError(
                f"values must have {t.shape[0]} rows (one per time), got shape {v.shape}"
            )
        k = 1 if v.ndim == 1 else v.shape[1]
        if names is not None:
            names = list(names)
            if len(names) != k or not all(isinstance(n, str) for n in names):
                raise ValueError(f"names must be {k} strings, got {names!r}")
        if not isinstance(timeline, str) or not timeline:
            raise ValueError(f"timeline must be a non-empty string, got {timeline!r}")
        if self._rec is not None:
            rr = self._rr
            if names is not None:
                self._rec.log(entity, rr.SeriesLines(names=names), static=True)
            self._rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(timeline, sequence=t)],
                columns=rr.Scalars.columns(scalars=v),
            )
        if mcap_topic is not False and self._writer is not None:
            topic = "/" + entity.strip("/") if mcap_topic is None else mcap_topic
            keys = names if names is not None else (["value"] if k == 1 else
                                                    [f"value_{j}" for j in range(k)])
            schema = _titled("curve_step", topic)
            schema["properties"]["values"] = {
                "type": "object", "properties": {n: {"type": ["number", "null"]} for n in keys}}
            V = v.reshape(v.shape[0], k).tolist()
            t0 = time.time_ns()
            for step, row in zip(t.tolist(), V):
                self.log_json(topic, {"entity": entity, "timeline": timeline, "step": step,
                                      "values": dict(zip(keys, row))},
                              log_time_ns=t0 + max(step, 0), schema=schema)

    def log_arm_motion(self, entity, times, link_points_desired, link_points_achieved,
                       target=None, timeline="time"):
        """Log an arm moving over a duration timeline: desired vs achieved configurations.

        Writes, with one ``send_columns`` call each, ``<entity>/desired`` and
        ``<entity>/achieved`` (``LineStrips2D``, one strip of the joint positions per time) and
        ``<entity>/desired/ee``, ``<entity>/achieved/ee`` (``Points2D`` of the end-effector, the
        last point). Points with three coordinates (a spatial arm: the origins of its link
        frames) are logged as ``LineStrips3D`` / ``Points3D`` instead. An optional task ``target`` goes to ``<entity>/target`` (static
        ``Points2D``). Rerun only (the joint trajectories belong in
        :meth:`log_joint_trajectories`).

        Parameters
        ----------
        entity : str
        times : array_like, shape (T,)
            Seconds.
        link_points_desired, link_points_achieved : array_like, shape (T, n_links + 1, d)
            Base and joint/tip positions of the arm at each time (base first, end-effector last),
            d = 2 (planar) or 3 (spatial).
        target : array_like, shape (m, d) or (d,), optional
            Task-space target point(s), e.g. the asked via-point position.
        timeline : str
            Name of the duration timeline.
        """
        self._check_open()
        entity = self._entity(entity).rstrip("/")
        t = as_float_array("times", times, ndim=1)
        desired = as_float_array("link_points_desired", link_points_desired, ndim=3,
                                 shape=(t.shape[0], None, None))
        dim = desired.shape[-1]
        if dim not in (2, 3):
            raise ValueError(f"link points must have 2 or 3 coordinates, got shape {desired.shape}")
        achieved = as_float_array("link_points_achieved", link_points_achieved, ndim=3,
                                  shape=desired.shape)
        if desired.shape[1] < 2:
            raise ValueError(
                f"an arm needs at least 2 points per configuration, got {desired.shape}"
            )
        if target is not None:
            target = as_float_array("target", target, ndim=(1, 2)).reshape(-1, dim)
        if self._rec is None:
            return
        rr = self._rr
        strips, points = ((rr.LineStrips2D, rr.Points2D) if dim == 2
                          else (rr.LineStrips3D, rr.Points3D))
        index = [rr.TimeColumn(timeline, duration=t)]
        colours = {"desired": (110, 110, 110), "achieved": (31, 119, 180)}
        for name, pts in (("desired", desired), ("achieved", achieved)):
            self._rec.log(f"{entity}/{name}", strips.from_fields(colors=[colours[name]]),
                          static=True)
            self._rec.send_columns(f"{entity}/{name}", indexes=index,
                                   columns=strips.columns(strips=list(pts)))
            self._rec.send_columns(f"{entity}/{name}/ee", indexes=index,
                                   columns=points.columns(positions=pts[:, -1, :]))
        if target is not None:
            radius = 0.08 if dim == 2 else 0.02
            self._rec.log(f"{entity}/target", points(target, colors=[(214, 39, 40)],
                                                     radii=[radius]), static=True)
        self._rec.reset_time()

    def log_task_errors(self, entity, X_desired, X_achieved, mcap_topic=None, dims=2):
        """Log per-point task-space errors.

        Rerun: ``<entity>/desired`` and ``<entity>/achieved`` as static ``Points2D`` (the first two
        task coordinates; ``Points3D`` of the first three with ``dims=3``, e.g. the ``ee`` position
        of a spatial task) and ``<entity>/squared_error`` as ``Scalars`` over the sequence
        timeline ``"point"`` (one row per point). MCAP: one message on ``mcap_topic`` (default
        ``"/" + entity``) with the points, the squared errors and their mean. Pass
        ``mcap_topic=False`` to skip MCAP.

        Parameters
        ----------
        entity : str
        X_desired, X_achieved : array_like, shape (n_points, d)
            Asked and achieved task variables (d >= 1; d = 1 is drawn against the point index).
        dims : {2, 3}
            Task coordinates drawn as points (3 needs d >= 3).

        Returns
        -------
        squared_error : ndarray, shape (n_points,)
            ``sum((X_achieved - X_desired)**2, axis=1)``.
        """
        self._check_open()
        entity = self._entity(entity).rstrip("/")
        Xd = as_float_array("X_desired", X_desired, ndim=(1, 2))
        Xd = Xd[:, None] if Xd.ndim == 1 else Xd
        Xa = as_float_array("X_achieved", X_achieved, ndim=(1, 2))
        Xa = Xa[:, None] if Xa.ndim == 1 else Xa
        if Xa.shape != Xd.shape:
            raise ValueError(
                f"X_achieved must have the shape of X_desired {Xd.shape}, got {Xa.shape}"
            )
        if dims not in (2, 3) or (dims == 3 and Xd.shape[1] < 3):
            raise ValueError(f"dims must be 2 or 3 (3 needs >= 3 task coordinates), got {dims!r} "
                             f"for {Xd.shape[1]} coordinate(s)")
        err = np.sum((Xa - Xd) ** 2, axis=1)
        if self._rec is not None:
            rr = self._rr
            idx = np.arange(Xd.shape[0])

            def points(X, colour):
                if dims == 3:
                    return rr.Points3D(X[:, :3], colors=[colour])
                return rr.Points2D(X[:, :2] if X.shape[1] >= 2 else
                                   np.column_stack([idx, X[:, 0]]), colors=[colour])

            self._rec.log(f"{entity}/desired", points(Xd, (110, 110, 110)), static=True)
            self._rec.log(f"{entity}/achieved", points(Xa, (31, 119, 180)), static=True)
            self._rec.send_columns(f"{entity}/squared_error",
                                   indexes=[rr.TimeColumn("point", sequence=idx)],
                                   columns=rr.Scalars.columns(scalars=err))
        if mcap_topic is not False and self._writer is not None:
            topic = "/" + entity.strip("/") if mcap_topic is None else mcap_topic
            self.log_json(topic, {"entity": entity, "X_desired": Xd, "X_achieved": Xa,
                                  "squared_error": err, "mse": float(np.mean(err))},
                          schema=_titled("task_errors", topic))
        return err

    def cell(self, rows, group=("task", "method", "split"), metrics=None, entity="results",
             topic="/results", curve_keys=("loglik",)):
        """Log the result rows of one finished cell now: Rerun points (flushed) and MCAP messages.

        Called by a study runner once per finished cell, so ``run.rrd`` grows while a sweep runs
        and a killed sweep leaves the finished cells readable in both files.

        * Rerun: every numeric metric of each row is a point on the sequence timeline ``"cell"``
          (the count of cells logged so far) under ``<entity>/<group values...>/<metric>``, e.g.
          ``results/task2/gating/test/mse``; non-finite values are skipped. The stream is then
          flushed to disk.
        * MCAP: one message per row on ``topic`` with the row's plain fields (nested values and the
          ``artefacts`` entry left out), and, for each key of ``curve_keys`` found in a row's
          ``artefacts``, one message on ``/training/<key>`` with the row's identifying fields and
          the curve (e.g. the EM log-likelihood per iteration).

        Parameters
        ----------
        rows : list of dict
            The cell's result rows.
        group : sequence of str
            Row fields that name the Rerun series (those present are used, in this order).
        metrics : sequence of str, optional
            Fields to plot; default every int/float field that is not a group field, an
            identifier (``trial``, ``seed``, ``n_components``, ``n_train``, ...), a timing or a
            seed (names ending in ``_seconds``, ``_per_query``, ``_seed``) or a boolean.
        entity : str
            Root of the Rerun series.
        topic : str or False
            MCAP topic of the rows (``False``: no MCAP).
        curve_keys : sequence of str
            Artefact arrays written as training curves.

        Returns
        -------
        int
            The cell's index on the ``"cell"`` timeline.
        """
        self._check_open()
        if not isinstance(rows, (list, tuple)) or not all(isinstance(r, Mapping) for r in rows):
            raise TypeError("rows must be a list of dicts (one per result row)")
        group = (group,) if isinstance(group, str) else tuple(group)
        if metrics is not None:
            metrics = (metrics,) if isinstance(metrics, str) else tuple(metrics)
        entity = self._entity(entity).strip("/")
        index = self._n_cells
        self._n_cells += 1
        ids = ("task", "method", "split", "n_components", "trial", "seed", "n_train", "gate")
        if topic is not False and self._writer is not None:
            for r in rows:
                plain = {k: v for k, v in r.items()
                         if k != "artefacts" and not isinstance(v, (Mapping, list, tuple, np.ndarray))}
                self.log_json(topic, plain)
                art = r.get("artefacts")
                if isinstance(art, Mapping):
                    for key in curve_keys:
                        curve = art.get(key)
                        if curve is not None and len(curve):
                            self.log_json(f"/training/{key}", {
                                **{k: plain[k] for k in ids if k in plain},
                                key: np.asarray(curve, dtype=float)})
        if self._rec is None:
            return index
        rr = self._rr
        skip = set(ids) | {"n_test", "cell", "index"}
        self._rec.set_time("cell", sequence=index)
        try:
            for r in rows:
                path = "/".join([entity] + [str(r[g]).replace("/", "_") for g in group if g in r])
                names = metrics if metrics is not None else [
                    key for key, val in r.items()
                    if key not in group and key not in skip and not isinstance(val, bool)
                    and isinstance(val, numbers.Real) and not key.endswith(_NOT_METRICS)]
                for key in names:
                    val = r.get(key)
                    if val is None or isinstance(val, bool) or not isinstance(val, numbers.Real):
                        continue
                    val = float(val)
                    if math.isfinite(val):
                        self._rec.log(f"{path}/{key}", rr.Scalars(val))
        finally:
            self._rec.reset_time()
        self._flush_rerun()
        return index

    def log_image(self, entity, int_image, class_names=None):
        """Log an integer label image (e.g. a decision surface) to Rerun.

        Writes ``<entity>/rgb`` as ``rr.Image`` coloured with :data:`PALETTE` and
        ``<entity>/labels`` as ``rr.SegmentationImage`` (the raw labels) with a static
        ``rr.AnnotationContext`` on ``<entity>`` giving each class its palette colour (and name).
        All static. Rerun only.

        Parameters
        ----------
        entity : str
        int_image : array_like of int, shape (H, W)
            Row 0 is the top of the image.
        class_names : dict[int, str] or list of str, optional
            Names of the labels for the annotation context.

        Returns
        -------
        rgb : ndarray of uint8, shape (H, W, 3)
        """
        self._check_open()
        entity = self._entity(entity).rstrip("/")
        rgb = labels_to_rgb(int_image)
        labels = np.asarray(int_image).astype(np.int64)
        if labels.size and labels.max() > np.iinfo(np.uint16).max:
            raise ValueError(
                f"labels must be <= 65535 for a segmentation image, got {labels.max()}"
            )
        if class_names is None:
            names = {}
        elif isinstance(class_names, dict):
            names = {int(k): str(v) for k, v in class_names.items()}
        else:
            names = {i: str(v) for i, v in enumerate(class_names)}
        if self._rec is not None:
            rr = self._rr
            present = sorted(set(np.unique(labels).tolist()) | set(names))
            infos = [rr.AnnotationInfo(id=int(c), label=names.get(int(c), f"class {c}"),
                                       color=tuple(int(x) for x in PALETTE[c % len(PALETTE)]))
                     for c in present]
            self._rec.log(entity, rr.AnnotationContext(infos), static=True)
            self._rec.log(f"{entity}/rgb", rr.Image(rgb), static=True)
            self._rec.log(f"{entity}/labels", rr.SegmentationImage(labels.astype(np.uint16)),
                          static=True)
        return rgb
