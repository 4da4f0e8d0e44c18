"""Reading a run's logs (the ``taskmp logs`` command is :mod:`taskmp_drake.cli.logs`).

The readers of ``run.mcap`` / ``run.rrd`` that every path shares (``taskmp logs``, ``--verify``,
``--topic``, a study's re-logging): each stops cleanly at the first truncated or damaged record and
reports where, so a killed run's files give what is readable and the command ends with one line
(exit status 2). Nothing here imports numpy, and Rerun's SDK only where rows are counted by it, so
``taskmp logs --verify`` costs little more than the ``rerun`` command line tool it runs.

Analytics: the ``rerun`` *command line* tool sends usage data unless the ``CI`` environment
variable is set or ``rerun analytics disable`` was run once; :func:`rerun_cli_env` returns an
environment for calling it with analytics off, and every call here uses it.
"""

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

RRD_NAME = "run.rrd"
MCAP_NAME = "run.mcap"
#: MCAP topic where a finished run records its Rerun recording's rows per entity
RRD_ROWS_TOPIC = "/log/rrd_rows"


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
    """The ``rerun`` command line tool of this environment (ValueError if it is not installed)."""
    import importlib.util
    import shutil

    candidate = Path(sys.executable).with_name("rerun")
    if candidate.exists():
        return str(candidate)
    found = shutil.which("rerun")
    if found:
        return found
    spec = importlib.util.find_spec("rerun_cli")  # the binary rerun-sdk ships
    if spec is not None and spec.origin:
        candidate = Path(spec.origin).with_name("rerun")
        if candidate.exists():
            return str(candidate)
    raise ValueError("the 'rerun' command line tool is not installed (pip install rerun-sdk); "
                     "it is needed for --verify")


def start_rerun_cli(*args):
    """Start ``rerun ARGS`` (analytics off) with its output captured; return the Popen."""
    return subprocess.Popen([_rerun_executable(), *map(str, args)], env=rerun_cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish_rerun_cli(proc, timeout=120):
    """Wait for a :func:`start_rerun_cli` process; return ``(ok, output_text)``."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        return False, f"timed out after {timeout} s"
    return proc.returncode == 0, (out + err).strip()


def verify_rrd(path):
    """Run ``rerun rrd verify PATH`` (analytics off); return ``(ok, output_text)``."""
    return finish_rerun_cli(start_rerun_cli("rrd", "verify", path))


def stats_row_total(ok, text, path):
    """Total rows from the result ``(ok, text)`` of ``rerun rrd stats`` (every store: recording
    and blueprint); ValueError if it failed."""
    import re as _re

    # digits grouped by a (narrow no-break) space: "3 782"
    found = _re.search(r"^num_rows = (\d[\d \u202f\u00a0]*)$", text, _re.MULTILINE)
    if not ok or found is None:
        raise ValueError(f"'rerun rrd stats' could not read {path}: {' '.join(text.split())[:200]}")
    return int(_re.sub(r"\D", "", found.group(1)))


def rrd_cli_row_total(path):
    """Total rows of an ``.rrd`` file as ``rerun rrd stats`` counts them (all stores)."""
    return stats_row_total(*finish_rerun_cli(start_rerun_cli("rrd", "stats", path)), path)


# --------------------------------------------------------------------------------------------
# Readers

MCAP_MAGIC = b"\x89MCAP0\r\n"


def iter_mcap_records(path, report=None):
    """Yield ``(schema, channel, message)`` of every complete message of an MCAP file, in file order.

    Reads the file as a stream (``NonSeekingReader``) and stops cleanly at the first truncated or
    damaged record, so a file whose writer was killed yields every message before the cut.

    Parameters
    ----------
    path : str or Path
    report : dict, optional
        Receives ``"damage"``: None for a complete file, else one sentence saying where reading
        stopped (a truncated tail, a damaged record).

    Raises
    ------
    ValueError
        The file is missing or not an MCAP file (no MCAP magic at its start; an empty file or
        a cut magic is a killed writer's: no messages, and the damage is reported).
    """
    from mcap.exceptions import EndOfFile, McapError
    from mcap.reader import NonSeekingReader

    report = {} if report is None else report
    report["damage"] = None
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ValueError(f"cannot read the MCAP file {str(path)!r}: {exc.strerror or exc}") from None
    with f:
        head = f.read(len(MCAP_MAGIC))
        if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
            report["damage"] = (f"it is empty ({len(head)} bytes; a writer killed as it started?)")
            return
        if head != MCAP_MAGIC:
            raise ValueError(f"{path} is not an MCAP file (it does not start with the MCAP magic)")
        f.seek(0)
        it = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except (EndOfFile, struct.error):
                report["damage"] = "it ends inside a record (a killed writer or a cut file)"
                return
            except (McapError, ValueError, KeyError, UnicodeError, MemoryError) as exc:
                report["damage"] = f"a damaged record ({type(exc).__name__}: {' '.join(str(exc).split())[:120]})"
                return
            yield record


def read_mcap_messages(path, topics=None, report=None):
    """Read every complete message of an MCAP file, even one whose writer was killed.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Keep only these topics.
    report : dict, optional
        As for :func:`iter_mcap_records` (also set when a message's JSON does not decode:
        reading stops there).

    Returns
    -------
    messages : list of dict
        In file order, each ``{"topic", "log_time", "sequence", "schema", "data"}`` where
        ``data`` is the decoded JSON (or raw bytes for a non-JSON channel).
    """
    wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    report = {} if report is None else report
    out = []
    for schema, channel, message in iter_mcap_records(path, report):
        if wanted is not None and channel.topic not in wanted:
            continue
        data = message.data
        if channel.message_encoding == "json":
            try:
                data = json.loads(data)
            except ValueError:
                report["damage"] = f"a message on {channel.topic} whose JSON does not decode"
                break
        out.append({
            "topic": channel.topic,
            "log_time": message.log_time,
            "sequence": message.sequence,
            "schema": None if schema is None else schema.name,
            "data": data,
        })
    return out


def mcap_topic_counts(path, report=None):
    """Readable messages per topic, ``{topic: count}`` (see :func:`iter_mcap_records`)."""
    counts = {}
    for _schema, channel, _message in iter_mcap_records(path, report):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def rrd_entity_row_counts(path, include_internal=False, kind="all", report=None):
    """Rows per entity in a Rerun ``.rrd`` file, read back with ``rerun.chunk.RrdReader``.

    Parameters
    ----------
    path : str or Path
    include_internal : bool
        Keep Rerun's own entities (``/__properties``, ...).
    kind : {"all", "temporal", "static"}
        Count all rows, only rows on a timeline, or only static rows.
    report : dict, optional
        Receives ``"damage"``: None, or where reading stopped in a damaged file (the counts are
        then those of the chunks before it).

    Returns
    -------
    counts : dict[str, int]
        Entity path as Rerun spells it (leading slash, e.g. ``"/curves/loglik"``) -> total number
        of rows over all its chunks (static and temporal) in the first recording of the file.
    """
    import warnings

    from rerun.chunk import RrdReader

    if kind not in ("all", "temporal", "static"):
        raise ValueError(f"kind must be 'all', 'temporal' or 'static', got {kind!r}")
    if not Path(path).is_file():
        raise ValueError(f"no such .rrd file: {str(path)!r}")
    report = {} if report is None else report
    report["damage"] = None
    counts = {}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")  # "no footer": reported below as damage instead
            reader = RrdReader(str(path))
            for chunk in reader.stream():
                entity = chunk.entity_path
                if not include_internal and entity.startswith("/__"):
                    continue
                if (kind == "temporal" and chunk.is_static) or (kind == "static" and not chunk.is_static):
                    continue
                counts[entity] = counts.get(entity, 0) + chunk.num_rows
    except (RuntimeError, ValueError, OSError) as exc:
        text = " ".join(str(exc).split())[:200]
        if not counts:
            raise ValueError(f"{path} is not a readable Rerun recording ({text})") from None
        report["damage"] = f"reading stopped at a damaged chunk ({text})"
        return counts
    if any("footer" in str(w.message) for w in caught):
        report["damage"] = ("it has no footer (a killed writer or a cut file); the rows above are "
                            "the readable ones")
    return counts


def rrd_row_record(path):
    """Rows of a finished ``.rrd`` file from one reading with ``rerun.chunk.RrdReader``.

    Returns
    -------
    counts : dict[str, int]
        As :func:`rrd_entity_row_counts` (the first recording, Rerun's own entities left out).
    total : int
        Rows of every store of the file, Rerun's own entities and the blueprint included: the
        ``num_rows`` that ``rerun rrd stats`` prints, counted without running the tool.
    """
    from rerun.chunk import RrdReader

    if not Path(path).is_file():
        raise ValueError(f"no such .rrd file: {str(path)!r}")
    try:
        reader = RrdReader(str(path))
        counts = {}
        total = 0
        for chunk in reader.stream():  # the first recording
            total += chunk.num_rows
            if not chunk.entity_path.startswith("/__"):
                counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
        # the other stores through the file's manifest (a stream per store reads the whole file)
        for store in reader.recordings()[1:] + reader.blueprints():
            total += sum(chunk.num_rows for chunk in reader.store(store=store).stream())
    except (RuntimeError, ValueError, OSError) as exc:
        text = " ".join(str(exc).split())[:200]
        raise ValueError(f"{path} is not a readable Rerun recording ({text})") from None
    return counts, total
