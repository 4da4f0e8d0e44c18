"""Reading a run's logs, and the ``taskmp logs`` command.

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


def _start_rerun_cli(*args):
    """Start ``rerun ARGS`` (analytics off) with its output captured; return the Popen."""
    return subprocess.Popen([_rerun_executable(), *map(str, args)], env=rerun_cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout=120):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        return False, f"timed out after {timeout} s"
    return proc.returncode == 0, (out + err).strip()


def verify_rrd(path):
    """Run ``rerun rrd verify PATH`` (analytics off); return ``(ok, output_text)``."""
    return _finish(_start_rerun_cli("rrd", "verify", path))


def _stats_rows(ok, text, path):
    """Total rows from the output of ``rerun rrd stats`` (every store: recording and blueprint)."""
    import re as _re

    # digits grouped by a (narrow no-break) space: "3 782"
    found = _re.search(r"^num_rows = (\d[\d \u202f\u00a0]*)$", text, _re.MULTILINE)
    if not ok or found is None:
        raise ValueError(f"'rerun rrd stats' could not read {path}: {' '.join(text.split())[:200]}")
    return int(_re.sub(r"\D", "", found.group(1)))


def rrd_cli_row_total(path):
    """Total rows of an ``.rrd`` file as ``rerun rrd stats`` counts them (all stores)."""
    return _stats_rows(*_finish(_start_rerun_cli("rrd", "stats", path)), path)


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


# --------------------------------------------------------------------------------------------
# ``taskmp logs``: inspect a run's logs from the installed environment

CLI_DESCRIPTION = """Summarise the logs of a run folder (or one .mcap / .rrd file).

Prints the MCAP topics with their message counts and schemas' field names, and the Rerun
entities with their row counts (the largest few; --verbose lists all); --topic prints that
topic's messages as JSON lines; --verify checks run.rrd with 'rerun rrd verify' and compares its
rows per entity with those the run recorded when it finished. Works wherever the package is
installed: no separate mcap command line tool is needed. A damaged, truncated or empty file
(e.g. of a killed run) gives what is readable, then one line and exit status 2.

Example: taskmp logs logs/single/<run-id> --topic /results
"""

#: entries listed per file without --verbose
SHOWN = 6


def add_arguments(parser):
    """Arguments of ``taskmp logs``."""
    parser.add_argument("path", help="run folder (holding run.mcap / run.rrd) or one log file")
    parser.add_argument("--topic", default=None,
                        help="print the messages of this MCAP topic as JSON lines")
    parser.add_argument("--limit", type=int, default=None,
                        help="with --topic: print at most this many messages")
    parser.add_argument("--verify", action="store_true",
                        help="also check run.rrd: 'rerun rrd verify' and the rows the run recorded")
    parser.add_argument("--verbose", action="store_true",
                        help=f"list every topic and entity (default: the {SHOWN} largest)")


def _log_files(path):
    path = Path(path)
    if path.is_dir():
        mcap, rrd = path / MCAP_NAME, path / RRD_NAME
        if not mcap.is_file() and not rrd.is_file():
            raise ValueError(f"{str(path)!r} holds neither {MCAP_NAME} nor {RRD_NAME}")
        return (mcap if mcap.is_file() else None), (rrd if rrd.is_file() else None)
    if path.suffix == ".mcap" and path.is_file():
        return path, None
    if path.suffix == ".rrd" and path.is_file():
        return None, path
    raise ValueError(f"{str(path)!r} is not a run folder, an .mcap file or an .rrd file")


def _print_table(counts, extra, verbose):
    order = sorted(counts, key=lambda k: (-counts[k], k))
    shown = order if verbose else order[:SHOWN]
    for key in sorted(shown):
        note = extra.get(key, "")
        if len(note) > 60 and not verbose:
            note = note[:57] + "..."
        print(f"  {key:<48} {counts[key]:>7}  {note}".rstrip())
    if len(order) > len(shown):
        print(f"  ... and {len(order) - len(shown)} more (--verbose lists all)")


def _compare_rows(rrd, found, recorded):
    """Problems of a recording against the rows its run recorded (empty list: it matches)."""
    wrong = [f"{e}: {found.get(e, 0)} of {n}" for e, n in sorted(recorded.items())
             if found.get(e, 0) != n]
    extra = sorted(set(found) - set(recorded))
    out = []
    if wrong:
        out.append(f"{len(wrong)} entities lack rows the run wrote ({'; '.join(wrong[:3])}"
                   f"{'; ...' if len(wrong) > 3 else ''})")
    if extra:
        out.append(f"{len(extra)} entities the run did not record ({', '.join(extra[:3])})")
    return out


def run(args):
    """Print the summary (or one topic's messages) of a run's logs."""
    # this command owns its process: Rerun's native reader must not add its own log lines to the
    # one-line errors (damage is reported by the reader's result instead)
    os.environ.setdefault("RUST_LOG", "off")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    verbose = bool(getattr(args, "verbose", False))
    mcap, rrd = _log_files(args.path)
    problems = []
    if args.topic is not None:
        if mcap is None:
            raise ValueError(f"no MCAP file at {str(args.path)!r} to read --topic from")
        report = {}
        n = 0
        for msg in read_mcap_messages(mcap, topics=[args.topic], report=report):
            print(json.dumps({"topic": msg["topic"], "log_time": msg["log_time"],
                              "data": msg["data"]}, allow_nan=False))
            n += 1
            if args.limit is not None and n >= args.limit:
                break
        if report["damage"] and (args.limit is None or n < args.limit):
            raise ValueError(f"{mcap}: reading stopped after {n} messages of {args.topic}: "
                             f"{report['damage']}")
        if n == 0:
            raise ValueError(f"topic {args.topic!r} has no messages in {mcap}")
        return 0
    recorded = None
    checks = None
    if rrd is not None and args.verify and not verbose:
        # rerun's own verify and row count, started first: they run while MCAP is read
        checks = _start_rerun_cli("rrd", "verify", rrd), _start_rerun_cli("rrd", "stats", rrd)
    if mcap is not None:
        report = {}
        counts, fields = {}, {}
        for schema, channel, message in iter_mcap_records(mcap, report):
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            if topic not in fields:
                fields[topic] = ""
                if schema is not None:
                    try:
                        fields[topic] = ", ".join(sorted(json.loads(schema.data).get("properties", {})))
                    except (ValueError, AttributeError):
                        pass
            if topic == RRD_ROWS_TOPIC:
                try:
                    recorded = json.loads(message.data)
                    recorded = recorded if isinstance(recorded.get("rows"), dict) else None
                except (ValueError, AttributeError):
                    recorded = None
        print(f"{mcap}: {sum(counts.values())} messages on {len(counts)} topics")
        _print_table(counts, fields, verbose)
        if report["damage"]:
            problems.append(f"{mcap}: reading stopped after {sum(counts.values())} messages: "
                            f"{report['damage']}")
    if checks is not None and (recorded is None or not isinstance(recorded.get("cli_rows"), int)):
        for proc in checks:  # no total to compare with: the rows are compared by the SDK below
            proc.kill()
            proc.communicate()
        checks = None
    if checks is not None:
        # the fast check (no SDK import): rerun's verify, and its row count against the record
        (ok, text), stats = _finish(checks[0]), _finish(checks[1])
        if not ok:
            problems.append(f"{rrd}: 'rerun rrd verify' failed: {' '.join(text.split())[:200]}")
        try:
            rows = _stats_rows(*stats, rrd)
        except ValueError as exc:
            rows = None
            problems.append(str(exc))
        print(f"{rrd}: rerun rrd verify {'ok' if ok else 'FAILED'}; {rows} rows "
              f"(rerun rrd stats; the entities: --verbose)")
        if rows is not None and rows != recorded["cli_rows"]:
            problems.append(f"{rrd}: {rows} rows, the run wrote {recorded['cli_rows']} (damaged "
                            "after the run finished?)")
        elif rows is not None:
            print(f"rows: all {rows} rows the run wrote are there")
        print(f"verify: {'FAILED' if problems else 'ok'}")
    elif rrd is not None:
        report = {}
        try:
            counts = rrd_entity_row_counts(rrd, report=report)
        except ValueError as exc:
            if not args.verify:
                raise
            counts = {}
            problems.append(str(exc))
        print(f"{rrd}: {sum(counts.values())} rows on {len(counts)} entities")
        _print_table(counts, {}, verbose)
        if report["damage"]:
            problems.append(f"{rrd}: {report['damage']}")
        if args.verify:
            ok, text = verify_rrd(rrd)
            if not ok:
                problems.append(f"{rrd}: 'rerun rrd verify' failed: {' '.join(text.split())[:200]}")
            if recorded is None:
                print("rows: not compared (no row record in run.mcap: the run did not finish, "
                      "or ran without MCAP)")
            else:
                wrong = _compare_rows(rrd, counts, recorded["rows"])
                problems.extend(f"{rrd}: {w}" for w in wrong)
                if not wrong:
                    print(f"rows: all {sum(recorded['rows'].values())} rows the run wrote are there")
            print(f"verify: {'FAILED' if problems else 'ok'}")
    elif args.verify:
        raise ValueError(f"no {RRD_NAME} at {str(args.path)!r} to verify")
    if problems:
        raise ValueError(problems[0] + (f" (and {len(problems) - 1} more problem(s))"
                                        if len(problems) > 1 else ""))
    return 0
