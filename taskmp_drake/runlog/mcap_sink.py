"""The MCAP side of a run log: JSON messages on ``run.mcap``, flushed after every message.

Written **unchunked** (``use_chunking=False``) and flushed after every message, so a run that is
killed (even with SIGKILL) leaves every message logged so far readable (the flush hands the
bytes to the operating system; it does not ``fsync``, so a power cut may still lose the tail).
One channel per topic, ``"json"``-encoded with a JSON schema, registered on first use.
"""

import json
import os
import time

import numpy as np

from taskmp_drake.runlog.jsonvalues import _titled, _value_schema, infer_json_schema, to_jsonable
from taskmp_drake.runlog.segments import create_exclusive

#: log-time gap between consecutive trajectories of one topic (0.1 s)
TRAJECTORY_GAP_NS = 100_000_000


class McapSink:
    """An MCAP writer on a new file ``path`` (created exclusively, never through a symlink)."""

    def __init__(self, path):
        from mcap.writer import Writer

        self.path = path
        self._file = create_exclusive(path)
        # Unchunked: every record goes straight to the file, so a killed writer loses nothing
        # that was flushed (with the default 1 MB chunks a killed writer leaves no messages).
        self._writer = Writer(self._file, use_chunking=False)
        self._writer.start(profile="", library="taskmp_drake")
        self._file.flush()
        self._channels = {}  # topic -> channel id
        self._sequence = {}  # channel id -> next sequence number
        self._topic_end = {}  # topic -> log time of its last trajectory's end (ns)

    def has_topic(self, topic):
        return topic in self._channels

    def write(self, topic, message, log_time_ns, schema=None):
        """Write one message (a dict, converted by :func:`to_jsonable`) and flush the file."""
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
            self._file.flush()  # the guarantee: once this returns, a SIGKILL loses nothing
        except OSError as exc:
            raise OSError(exc.errno, f"cannot write the MCAP log: {exc.strerror or exc}",
                          str(self.path)) from None

    def joint_trajectories(self, topic, times, Q, extra, log_time_ns):
        """One message per trajectory and time step (see ``RunLog.log_joint_trajectories``)."""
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
                self.write(topic, msg, int(start + offsets[k]), schema)
            self._topic_end[topic] = int(start + span)

    def curve(self, topic, entity, timeline, t, v, names):
        """One ``curve_step`` message per x value of a curve (see ``RunLog.log_scalars``)."""
        k = 1 if v.ndim == 1 else v.shape[1]
        keys = names if names is not None else (["value"] if k == 1 else
                                                [f"value_{j}" for j in range(k)])
        schema = _titled("curve_step", topic)
        schema["properties"]["values"] = {
            "type": "object", "properties": {n: {"type": ["number", "null"]} for n in keys}}
        V = v.reshape(v.shape[0], k).tolist()
        t0 = time.time_ns()
        for step, row in zip(t.tolist(), V):
            self.write(topic, {"entity": entity, "timeline": timeline, "step": step,
                               "values": dict(zip(keys, row))},
                       t0 + max(step, 0), schema)

    def finish(self):
        """Write the summary and footer, flush, ``fsync`` and close the file.

        The file is closed even when finishing fails; that error is raised (a failing close only
        when finishing succeeded).
        """
        ok = False
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            ok = True
        finally:
            try:
                self._file.close()
            except OSError:
                if ok:
                    raise
