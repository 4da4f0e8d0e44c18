"""The Rerun side of a run log: one ``rr.RecordingStream`` saving to ``run.rrd``.

It never spawns a viewer; :meth:`RerunSink.disconnect` writes the file's footer. If the process
is killed, the file has no footer (``rerun rrd verify`` fails) but ``rerun.chunk.RrdReader`` and
the viewer still read every chunk the SDK's batcher had written.

Bulk data goes through ``send_columns`` (or whole chunks), which do not touch the stream's sticky
``set_time`` state; writes that use ``log`` reset the time afterwards, so sections never inherit
each other's time stamps.
"""

import math
import numbers
import time

import numpy as np

from taskmp_drake.runlog.segments import MIN_FREE_BYTES, check_free_space, create_exclusive, disk_is_full

APPLICATION_ID = "taskmp_drake"
#: Recording streams whose file sink failed: kept alive (never dropped, flushed or shut down).
_ABANDONED = []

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

#: Arrow field metadata of a ``Scalars`` column (as ``rr.Scalars.columns`` describes it)
_SCALARS_META = {b"rerun:archetype": b"rerun.archetypes.Scalars",
                 b"rerun:component_type": b"rerun.components.Scalar",
                 b"rerun:component": b"Scalars:scalars", b"rerun:kind": b"data"}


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


class RerunSink:
    """A recording stream saving to the new file ``path`` (created exclusively, as the MCAP side).

    Write errors never hang: flushes wait at most ``flush_timeout`` seconds, and a failed write
    (e.g. a full disk) raises ``OSError`` naming the file, then again on every later flush.
    """

    def __init__(self, path, run_name, flush_timeout):
        import rerun as rr

        self._rr = rr
        self.path = path
        self.flush_timeout = flush_timeout
        self._failed = None
        self._rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=run_name)
        # the file is created here, exclusively and not through a symlink; Rerun then opens that
        # new regular file
        create_exclusive(path).close()
        # the sink must exist before anything is logged; the blueprint is the file's default
        self._rec.save(path, default_blueprint=default_blueprint())
        self._rec.send_recording_name(run_name)

    @property
    def recording(self):
        return self._rec

    # -- flushing and failure --------------------------------------------------------------------

    def flush(self):
        """Flush the stream, waiting at most ``flush_timeout``; OSError if it cannot write.

        The Rerun SDK writes from a background thread; a failed write (a full disk) surfaces as a
        ``RuntimeError`` of the next flush ("file-writer thread shut down", "flush timed out"),
        which is turned into an ``OSError`` naming the file.
        """
        if self._failed is not None:
            raise self._failed
        try:
            self._rec.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:
            self._failed = self._error(str(exc))
            self._abandon()
            raise self._failed from None
        check_free_space(self.path.parent, MIN_FREE_BYTES // 64)

    def disconnect(self):
        """Finish the file (writes its footer); only after a good :meth:`flush`."""
        self._rec.disconnect()

    def _abandon(self):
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

    def _error(self, detail):
        import errno

        if disk_is_full(self.path.parent):
            return OSError(errno.ENOSPC, f"No space left on device: cannot write the Rerun "
                                         f"recording ({detail})", str(self.path))
        return OSError(errno.EIO, f"cannot write the Rerun recording ({detail})", str(self.path))

    # -- writes (arguments validated by RunLog) --------------------------------------------------

    def scalars(self, entity, t, v, timeline, names):
        """A curve (or k series) over a sequence timeline: one ``send_columns`` call."""
        rr = self._rr
        if names is not None:
            self._rec.log(entity, rr.SeriesLines(names=names), static=True)
        self._rec.send_columns(entity, indexes=[rr.TimeColumn(timeline, sequence=t)],
                               columns=rr.Scalars.columns(scalars=v))

    def arm_motion(self, entity, t, desired, achieved, target, timeline):
        """Desired and achieved arm skeletons over a duration timeline, and the target."""
        rr = self._rr
        dim = desired.shape[-1]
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

    def task_errors(self, entity, Xd, Xa, err, dims):
        """Static desired / achieved points and the squared errors over the ``point`` timeline."""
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

    def cell_scalars(self, index, series):
        """One point per ``(entity path, value)`` of ``series`` at ``cell = index``, then flush.

        Sent as whole chunks: one Arrow record batch holds every entity the cell names once (one
        column each), and an entity named k times gets one chunk of k rows, as the batcher made of
        k ``log`` calls; the per-value ``log`` calls cost most of a quick run's logging. Each row
        carries the ``cell`` sequence and the ``log_time`` timestamp, as ``log`` would.
        """
        import pyarrow as pa
        from rerun.chunk import Chunk

        rr = self._rr
        values = {}
        for path, value in series:
            values.setdefault("/" + path.lstrip("/"), []).append(value)
        now = time.time_ns()
        once = {e: v[0] for e, v in values.items() if len(v) == 1}
        chunks = [Chunk.from_columns(e, indexes=[
            rr.TimeColumn("cell", sequence=[index] * len(v)),
            rr.TimeColumn("log_time", timestamp=np.full(len(v), now, dtype="datetime64[ns]"))],
            columns=rr.Scalars.columns(scalars=v)) for e, v in values.items() if len(v) > 1]
        if once:
            column = pa.array(list(once.values()), type=pa.float64())
            fields = [
                pa.field("cell", pa.int64(), metadata={b"rerun:kind": b"index",
                                                       b"rerun:index_name": b"cell"}),
                pa.field("log_time", pa.timestamp("ns"), metadata={
                    b"rerun:kind": b"index", b"rerun:index_name": b"log_time"}),
            ] + [pa.field(f"{e}:Scalars:scalars", pa.float64(),
                          metadata={**_SCALARS_META, b"rerun:entity_path": e.encode()})
                 for e in once]
            arrays = [pa.array([index], pa.int64()), pa.array([now], pa.timestamp("ns"))] + [
                column.slice(j, 1) for j in range(len(once))]
            batch = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))
            chunks.extend(Chunk.from_record_batch(batch, index=["cell", "log_time"]))
        if chunks:
            self._rec.send_chunks(chunks)
        self.flush()

    def image(self, entity, rgb, labels, names):
        """An annotation context, the RGB image and the segmentation labels, all static."""
        rr = self._rr
        present = sorted(set(np.unique(labels).tolist()) | set(names))
        infos = [rr.AnnotationInfo(id=int(c), label=names.get(int(c), f"class {c}"),
                                   color=tuple(int(x) for x in PALETTE[c % len(PALETTE)]))
                 for c in present]
        self._rec.log(entity, rr.AnnotationContext(infos), static=True)
        self._rec.log(f"{entity}/rgb", rr.Image(rgb), static=True)
        self._rec.log(f"{entity}/labels", rr.SegmentationImage(labels.astype(np.uint16)),
                      static=True)


def cell_series(rows, group, metrics, entity, skip, not_metrics):
    """The ``(entity path, value)`` pairs :meth:`RunLog.cell` plots for a cell's rows, in order.

    Every finite numeric metric of each row under ``<entity>/<group values...>/<metric>``.
    """
    out = []
    for r in rows:
        path = "/".join([entity] + [str(r[g]).replace("/", "_") for g in group if g in r])
        names = metrics if metrics is not None else [
            key for key, val in r.items()
            if key not in group and key not in skip and not isinstance(val, bool)
            and isinstance(val, numbers.Real) and not key.endswith(not_metrics)]
        for key in names:
            val = r.get(key)
            if val is None or isinstance(val, bool) or not isinstance(val, numbers.Real):
                continue
            val = float(val)
            if math.isfinite(val):
                out.append((f"{path}/{key}", val))
    return out
