"""The run log: :class:`RunLog` writes one run to ``run.rrd`` (Rerun) and ``run.mcap`` (MCAP).

The facade over the two sinks (:mod:`.rerun_sink`, :mod:`.mcap_sink`): it validates every
argument once, hands the arrays to the sinks, and on a clean close records the recording's rows
and promotes a rerun's segments (:mod:`.segments`).
"""

import numbers
import os
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from taskmp_drake._checks import as_float_array
from taskmp_drake.logread import MCAP_NAME, RRD_NAME, RRD_ROWS_TOPIC, rrd_row_record
from taskmp_drake.runlog.mcap_sink import McapSink
from taskmp_drake.runlog.rerun_sink import RerunSink, cell_series, labels_to_rgb
from taskmp_drake.runlog.jsonvalues import _titled
from taskmp_drake.runlog.segments import MIN_FREE_BYTES, check_free_space, segment_path
from taskmp_drake.runlog.segments import promote as promote_segment

#: Name endings of row fields that :meth:`RunLog.cell` does not plot by default.
_NOT_METRICS = ("_seconds", "_per_query", "_seed", "seed")
#: Row fields that identify a row (never plotted; copied onto its training curves)
_IDS = ("task", "method", "split", "n_components", "trial", "seed", "n_train", "gate")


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
        # final names; the sinks write new segments when the final files exist
        self.rrd_path = self.directory / RRD_NAME if rerun else None
        self.mcap_path = self.directory / MCAP_NAME if mcap else None
        self._n_cells = 0
        self._closed = False
        self._rerun = None
        self._mcap = None
        check_free_space(self.directory, MIN_FREE_BYTES)
        if rerun:
            self._rerun = RerunSink(segment_path(self.rrd_path), run_name, self.flush_timeout)
        if mcap:
            # exclusive creation, never through a symlink: the segment name is free
            self._mcap = McapSink(segment_path(self.mcap_path))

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
            if self._rerun is not None:
                try:
                    self._rerun.flush()
                    rrd_ok = True
                finally:
                    if rrd_ok:
                        self._rerun.disconnect()  # writes the footer; only after a good flush
                if rrd_ok and self._mcap is not None:
                    self._record_rrd_rows()
        finally:  # a failing Rerun finish must not leave the MCAP file without its summary
            if self._mcap is not None:
                self._mcap.finish()
                mcap_ok = True
        for ok, sink, final in ((mcap_ok, self._mcap, self.mcap_path),
                                (rrd_ok, self._rerun, self.rrd_path)):
            if promote and ok and sink is not None:
                promote_segment(sink.path, final)

    def _record_rrd_rows(self):
        """Write the finished recording's rows per entity to MCAP topic :data:`RRD_ROWS_TOPIC`.

        ``taskmp logs --verify`` compares the recording with it: a file damaged later (a flipped
        byte can leave Rerun's reader with 0 rows and ``rerun rrd verify`` content) is caught.
        ``cli_rows`` is the total ``rerun rrd stats`` prints (every store), counted by the same
        reading of the file, so closing runs no command line tool.
        """
        counts, cli_rows = rrd_row_record(self._rerun.path)
        self._mcap.write(RRD_ROWS_TOPIC, {"file": self.rrd_path.name, "rows": counts,
                                          "total": int(sum(counts.values())),
                                          "cli_rows": cli_rows},
                         time.time_ns(), None)

    @property
    def closed(self):
        return self._closed

    @property
    def recording(self):
        """The underlying ``rr.RecordingStream`` (None if Rerun is disabled) for custom logging."""
        return None if self._rerun is None else self._rerun.recording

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
        if self._mcap is None:
            return
        self._mcap.write(topic, message, log_time_ns, schema)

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
        if self._mcap is None:
            return
        self._mcap.joint_trajectories(topic, times, Q, extra, log_time_ns)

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
        if self._rerun is not None:
            self._rerun.scalars(entity, t, v, timeline, names)
        if mcap_topic is not False and self._mcap is not None:
            topic = "/" + entity.strip("/") if mcap_topic is None else mcap_topic
            self._mcap.curve(topic, entity, timeline, t, v, names)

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
        if self._rerun is not None:
            self._rerun.arm_motion(entity, t, desired, achieved, target, timeline)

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
        if self._rerun is not None:
            self._rerun.task_errors(entity, Xd, Xa, err, dims)
        if mcap_topic is not False and self._mcap is not None:
            topic = "/" + entity.strip("/") if mcap_topic is None else mcap_topic
            self._mcap.write(topic, {"entity": entity, "X_desired": Xd, "X_achieved": Xa,
                                     "squared_error": err, "mse": float(np.mean(err))},
                             time.time_ns(), _titled("task_errors", topic))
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
        if topic is not False and self._mcap is not None:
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
                                **{k: plain[k] for k in _IDS if k in plain},
                                key: np.asarray(curve, dtype=float)})
        if self._rerun is not None:
            skip = set(_IDS) | {"n_test", "cell", "index"}
            self._rerun.cell_scalars(index, cell_series(rows, group, metrics, entity, skip,
                                                        _NOT_METRICS))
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
        if self._rerun is not None:
            self._rerun.image(entity, rgb, labels, names)
        return rgb
