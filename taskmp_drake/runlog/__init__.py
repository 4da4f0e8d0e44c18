"""Run logs: one Rerun recording (``run.rrd``) and one MCAP file (``run.mcap``) per run.

Science-agnostic sinks for the studies. A :class:`RunLog` (:mod:`.log`) owns

* a ``rr.RecordingStream(application_id="taskmp_drake")`` that saves to ``<dir>/run.rrd``
  (:mod:`.rerun_sink`). It never spawns a viewer; :meth:`RunLog.close` disconnects the stream,
  which is what writes the file's footer. Open it with ``rerun <dir>/run.rrd``. If the process is
  killed, the file has no footer (``rerun rrd verify`` fails) but
  ``rerun.chunk.RrdReader(...).stream()`` and the viewer still read every chunk the SDK's batcher
  had written (measured: 765 of ~1000 one-row logs survived a SIGKILL after 3 s); call
  ``RunLog.recording.flush()`` to force a write.
* an MCAP writer on ``<dir>/run.mcap`` with JSON schemas and ``"json"``-encoded channels, one
  channel per topic, registered on first use (:mod:`.mcap_sink`). It is written **unchunked** and
  the file is flushed after every message, so a run that is killed (even with SIGKILL) leaves
  every message logged so far readable with :func:`read_mcap_messages`. Open it with Foxglove
  Studio; ``taskmp logs <dir>`` summarises it (and ``run.rrd``) from the installed environment,
  ``--topic T`` prints a topic as JSON lines.

Reruns write new segments beside the earlier files and promote them on a clean close
(:mod:`.segments`); message values and schemas are :mod:`.jsonvalues`'.

Timelines: curves use a ``sequence`` timeline (default ``"iteration"``); arm motions use a
``duration`` timeline ``"time"`` in seconds. Bulk data goes through ``send_columns``, which does
not touch the stream's sticky ``set_time`` state; :meth:`RunLog.log_image` and friends that use
``log`` reset the time afterwards, so sections never inherit each other's time stamps.

Analytics: the Rerun *SDK* writing a file sends and stores nothing (checked with a scratch
``HOME``); the ``rerun`` *command line* tool does, unless the ``CI`` environment variable is set
or ``rerun analytics disable`` was run once. :func:`rerun_cli_env` returns an environment for
calling the CLI with analytics off, and :func:`verify_rrd` uses it.
"""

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
from taskmp_drake.runlog.jsonvalues import SCHEMAS, infer_json_schema, json_scalar, to_jsonable  # noqa: F401
from taskmp_drake.runlog.log import RunLog  # noqa: F401
from taskmp_drake.runlog.mcap_sink import TRAJECTORY_GAP_NS  # noqa: F401
from taskmp_drake.runlog.rerun_sink import (  # noqa: F401
    APPLICATION_ID,
    PALETTE,
    default_blueprint,
    labels_to_rgb,
)

__all__ = [
    "RunLog", "to_jsonable", "json_scalar", "infer_json_schema", "SCHEMAS", "labels_to_rgb",
    "default_blueprint", "PALETTE", "APPLICATION_ID", "TRAJECTORY_GAP_NS",
    "read_mcap_messages", "iter_mcap_records", "mcap_topic_counts", "rrd_entity_row_counts",
    "rrd_cli_row_total", "verify_rrd", "rerun_cli_env", "MCAP_MAGIC", "MCAP_NAME", "RRD_NAME",
    "RRD_ROWS_TOPIC",
]
