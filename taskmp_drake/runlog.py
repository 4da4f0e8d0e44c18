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
  still lose the tail). Open it with Foxglove Studio, or ``mcap info`` / ``mcap cat --json``.

Timelines: curves use a ``sequence`` timeline (default ``"iteration"``); arm motions use a
``duration`` timeline ``"time"`` in seconds. Bulk data goes through ``send_columns``, which does
not touch the stream's sticky ``set_time`` state; :meth:`RunLog.log_image` and friends that use
``log`` reset the time afterwards, so sections never inherit each other's time stamps.

Analytics: the Rerun *SDK* writing a file sends and stores nothing (checked with a scratch
``HOME``); the ``rerun`` *command line* tool does, unless the ``CI`` environment variable is set
or ``rerun analytics disable`` was run once. :func:`rerun_cli_env` returns an environment for
calling the CLI with analytics off, and :func:`verify_rrd` uses it.
"""

import json
import math
import numbers
import os
import struct
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from taskmp_drake._checks import as_float_array

APPLICATION_ID = "taskmp_drake"
RRD_NAME = "run.rrd"
MCAP_NAME = "run.mcap"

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


def _json_type(value):
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return "null"


def infer_json_schema(message, title):
    """A shallow JSON schema (draft 2020-12) of a message dict: property names and top-level types.

    Numbers are declared ``"number"`` (integers are numbers too) and every property also allows
    ``null`` so that later messages with missing or non-finite values stay valid.
    """
    props = {}
    for key, val in message.items():
        kind = _json_type(val)
        kind = "number" if kind == "integer" else kind
        props[key] = {"type": [kind, "null"] if kind != "null" else "null"}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
    }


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


def rerun_cli_env(base=None):
    """Environment for running the ``rerun`` command line tool with analytics off.

    rerun-sdk 0.41's CLI honours no dedicated opt-out variable; it skips analytics when ``CI`` is
    set (or when ``rerun analytics disable`` wrote ``analytics_enabled: false`` to its config).
    Setting ``CI`` only for the child keeps this process's environment untouched.
    """
    env = dict(os.environ if base is None else base)
    env["CI"] = env.get("CI") or "1"
    return env


def _rerun_executable():
    candidate = Path(sys.executable).with_name("rerun")
    return str(candidate) if candidate.exists() else "rerun"


def verify_rrd(path):
    """Run ``rerun rrd verify PATH`` (analytics off); return ``(ok, output_text)``."""
    proc = subprocess.run(
        [_rerun_executable(), "rrd", "verify", str(path)],
        env=rerun_cli_env(), capture_output=True, text=True, timeout=120,
    )
    return proc.returncode == 0, (proc.stdout + proc.stderr).strip()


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
    """

    def __init__(self, directory, run_name, rerun=True, mcap=True):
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
        self.run_name = run_name
        self.rrd_path = self.directory / RRD_NAME if rerun else None
        self.mcap_path = self.directory / MCAP_NAME if mcap else None
        self._closed = False
        self._rec = None
        self._mcap_file = None
        self._writer = None
        self._channels = {}  # topic -> channel id
        self._sequence = {}  # channel id -> next sequence number
        if rerun:
            import rerun as rr

            self._rr = rr
            self._rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=run_name)
            self._rec.save(self.rrd_path)  # the sink must exist before anything is logged
            self._rec.send_recording_name(run_name)
        if mcap:
            from mcap.writer import Writer

            self._mcap_file = open(self.mcap_path, "wb")
            # Unchunked: every record goes straight to the file, so a killed writer loses nothing
            # that was flushed (with the default 1 MB chunks a killed writer leaves no messages).
            self._writer = Writer(self._mcap_file, use_chunking=False)
            self._writer.start(profile="", library="taskmp_drake")
            self._mcap_file.flush()

    # -- lifecycle -----------------------------------------------------------------------------

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False

    def close(self):
        """Finish both files: MCAP summary/footer, and Rerun ``disconnect`` (writes the footer)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._writer is not None:
                try:
                    self._writer.finish()
                finally:
                    self._mcap_file.close()
        finally:  # a failing MCAP finish must not leave the .rrd without its footer
            if self._rec is not None:
                self._rec.flush()
                self._rec.disconnect()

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
        self._writer.add_message(
            channel_id=channel, log_time=int(log_time_ns), data=data,
            publish_time=int(log_time_ns), sequence=seq,
        )
        self._mcap_file.flush()  # the guarantee: once this returns, a SIGKILL loses nothing

    def log_joint_trajectories(self, topic, times, Q, extra=None, log_time_ns=None):
        """Write joint trajectories to MCAP, one message per trajectory.

        Parameters
        ----------
        topic : str
        times : array_like, shape (T,)
            Time stamps of the samples, seconds.
        Q : array_like, shape (n_traj, T, n_joints) or (T, n_joints)
            Joint positions; a single trajectory may be given without the first axis.
        extra : list of dict, optional, length n_traj
            Fields merged into each message (e.g. the task sample ``x``, a test index).
        log_time_ns : int, optional
            Log time of the first message; message i gets ``log_time_ns + i``.

        Each message is ``{"index": i, "times": [T], "positions": [T][n_joints],
        "n_joints": n_joints, **extra[i]}``.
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
        if extra is not None:
            if not isinstance(extra, (list, tuple)) or len(extra) != Q.shape[0] \
                    or not all(isinstance(e, dict) for e in extra):
                raise ValueError(f"extra must be a list of {Q.shape[0]} dicts, got {extra!r:.80}")
        t0 = time.time_ns() if log_time_ns is None else log_time_ns
        for i in range(Q.shape[0]):
            msg = {"index": i, "times": times, "positions": Q[i], "n_joints": Q.shape[2]}
            if extra is not None:
                msg.update(extra[i])
            self.log_json(topic, msg, log_time_ns=t0 + i)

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
            Also write one MCAP message ``{"entity", "timeline", "times", "values", "names"}``
            on this topic (default: ``"/" + entity``). Pass ``False`` to skip MCAP.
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
            self.log_json(topic, {"entity": entity, "timeline": timeline, "times": t,
                                  "values": v, "names": names})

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

    def log_task_errors(self, entity, X_desired, X_achieved, mcap_topic=None):
        """Log per-point task-space errors.

        Rerun: ``<entity>/desired`` and ``<entity>/achieved`` as static ``Points2D`` (the first two
        task coordinates) and ``<entity>/squared_error`` as ``Scalars`` over the sequence
        timeline ``"point"`` (one row per point). MCAP: one message on ``mcap_topic`` (default
        ``"/" + entity``) with the points, the squared errors and their mean. Pass
        ``mcap_topic=False`` to skip MCAP.

        Parameters
        ----------
        entity : str
        X_desired, X_achieved : array_like, shape (n_points, d)
            Asked and achieved task variables (d >= 1; d = 1 is drawn against the point index).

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
        err = np.sum((Xa - Xd) ** 2, axis=1)
        if self._rec is not None:
            rr = self._rr
            idx = np.arange(Xd.shape[0])

            def planar(X):
                return X[:, :2] if X.shape[1] >= 2 else np.column_stack([idx, X[:, 0]])

            self._rec.log(f"{entity}/desired", rr.Points2D(planar(Xd), colors=[(110, 110, 110)]),
                          static=True)
            self._rec.log(f"{entity}/achieved", rr.Points2D(planar(Xa), colors=[(31, 119, 180)]),
                          static=True)
            self._rec.send_columns(f"{entity}/squared_error",
                                   indexes=[rr.TimeColumn("point", sequence=idx)],
                                   columns=rr.Scalars.columns(scalars=err))
        if mcap_topic is not False and self._writer is not None:
            topic = "/" + entity.strip("/") if mcap_topic is None else mcap_topic
            self.log_json(topic, {"entity": entity, "X_desired": Xd, "X_achieved": Xa,
                                  "squared_error": err, "mse": float(np.mean(err))})
        return err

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


# --------------------------------------------------------------------------------------------
# Readers


def read_mcap_messages(path, topics=None):
    """Read every complete message of an MCAP file, even one whose writer was killed.

    Reads the file as a stream (``NonSeekingReader``, file order) and stops cleanly at the
    first truncated record, so a file without summary/footer yields all messages before the cut.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Keep only these topics.

    Returns
    -------
    messages : list of dict
        In file order, each ``{"topic", "log_time", "sequence", "schema", "data"}`` where
        ``data`` is the decoded JSON (or raw bytes for a non-JSON channel).
    """
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader

    wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    out = []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        it = reader.iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                break
            except (EndOfFile, struct.error):
                break  # truncated tail: every earlier record was complete
            if wanted is not None and channel.topic not in wanted:
                continue
            data = message.data
            if channel.message_encoding == "json":
                data = json.loads(data)
            out.append({
                "topic": channel.topic,
                "log_time": message.log_time,
                "sequence": message.sequence,
                "schema": None if schema is None else schema.name,
                "data": data,
            })
    return out


def mcap_topic_counts(path):
    """Readable messages per topic, ``{topic: count}`` (see :func:`read_mcap_messages`)."""
    counts = {}
    for msg in read_mcap_messages(path):
        counts[msg["topic"]] = counts.get(msg["topic"], 0) + 1
    return counts


def rrd_entity_row_counts(path, include_internal=False, kind="all"):
    """Rows per entity in a Rerun ``.rrd`` file, read back with ``rerun.chunk.RrdReader``.

    Parameters
    ----------
    path : str or Path
    include_internal : bool
        Keep Rerun's own entities (``/__properties``, ...).
    kind : {"all", "temporal", "static"}
        Count all rows, only rows on a timeline, or only static rows.

    Returns
    -------
    counts : dict[str, int]
        Entity path as Rerun spells it (leading slash, e.g. ``"/curves/loglik"``) -> total number
        of rows over all its chunks (static and temporal) in the first recording of the file.
    """
    from rerun.chunk import RrdReader

    if kind not in ("all", "temporal", "static"):
        raise ValueError(f"kind must be 'all', 'temporal' or 'static', got {kind!r}")
    if not Path(path).is_file():
        raise ValueError(f"no such .rrd file: {str(path)!r}")
    reader = RrdReader(str(path))
    counts = {}
    for chunk in reader.stream():
        entity = chunk.entity_path
        if not include_internal and entity.startswith("/__"):
            continue
        if (kind == "temporal" and chunk.is_static) or (kind == "static" and not chunk.is_static):
            continue
        counts[entity] = counts.get(entity, 0) + chunk.num_rows
    return counts
