"""``taskmp logs``: inspect a run's logs from the installed environment.

The readers it uses are :mod:`taskmp_drake.logread`'s (no numpy, Rerun's SDK only where rows are
counted by it), so ``taskmp logs --verify`` costs little more than the ``rerun`` command line
tool it runs.
"""

import json
import os
from pathlib import Path

from taskmp_drake.logread import (
    MCAP_NAME,
    RRD_NAME,
    RRD_ROWS_TOPIC,
    finish_rerun_cli,
    iter_mcap_records,
    read_mcap_messages,
    rrd_entity_row_counts,
    start_rerun_cli,
    stats_row_total,
    verify_rrd,
)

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


def _print_topic(mcap, topic, limit, where):
    """``--topic``: print the topic's messages as JSON lines (at most ``limit``)."""
    if mcap is None:
        raise ValueError(f"no MCAP file at {str(where)!r} to read --topic from")
    report = {}
    n = 0
    for msg in read_mcap_messages(mcap, topics=[topic], report=report):
        print(json.dumps({"topic": msg["topic"], "log_time": msg["log_time"],
                          "data": msg["data"]}, allow_nan=False))
        n += 1
        if limit is not None and n >= limit:
            break
    if report["damage"] and (limit is None or n < limit):
        raise ValueError(f"{mcap}: reading stopped after {n} messages of {topic}: "
                         f"{report['damage']}")
    if n == 0:
        raise ValueError(f"topic {topic!r} has no messages in {mcap}")
    return 0


def _summarise_mcap(mcap, verbose, problems):
    """Print the MCAP topics; return the run's row record (:data:`RRD_ROWS_TOPIC`) or None."""
    report = {}
    counts, fields = {}, {}
    recorded = None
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
    return recorded


def _verify_by_cli(rrd, checks, cli_rows, problems):
    """The fast check (no SDK import): rerun's verify, and its row count against the record."""
    (ok, text), stats = finish_rerun_cli(checks[0]), finish_rerun_cli(checks[1])
    if not ok:
        problems.append(f"{rrd}: 'rerun rrd verify' failed: {' '.join(text.split())[:200]}")
    try:
        rows = stats_row_total(*stats, rrd)
    except ValueError as exc:
        rows = None
        problems.append(str(exc))
    print(f"{rrd}: rerun rrd verify {'ok' if ok else 'FAILED'}; {rows} rows "
          f"(rerun rrd stats; the entities: --verbose)")
    if rows is not None and rows != cli_rows:
        problems.append(f"{rrd}: {rows} rows, the run wrote {cli_rows} (damaged "
                        "after the run finished?)")
    elif rows is not None:
        print(f"rows: all {rows} rows the run wrote are there")
    print(f"verify: {'FAILED' if problems else 'ok'}")


def _summarise_rrd(rrd, verify, recorded, verbose, problems):
    """Print the Rerun entities read by the SDK; with ``verify`` also verify and compare rows."""
    report = {}
    try:
        counts = rrd_entity_row_counts(rrd, report=report)
    except ValueError as exc:
        if not verify:
            raise
        counts = {}
        problems.append(str(exc))
    print(f"{rrd}: {sum(counts.values())} rows on {len(counts)} entities")
    _print_table(counts, {}, verbose)
    if report["damage"]:
        problems.append(f"{rrd}: {report['damage']}")
    if not verify:
        return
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


def run(args):
    """Print the summary (or one topic's messages) of a run's logs."""
    # this command owns its process: Rerun's native reader must not add its own log lines to the
    # one-line errors (damage is reported by the reader's result instead)
    os.environ.setdefault("RUST_LOG", "off")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    verbose = bool(getattr(args, "verbose", False))
    mcap, rrd = _log_files(args.path)
    if args.topic is not None:
        return _print_topic(mcap, args.topic, args.limit, args.path)
    problems = []
    recorded = None
    checks = None
    if rrd is not None and args.verify and not verbose:
        # rerun's own verify and row count, started first: they run while MCAP is read
        checks = start_rerun_cli("rrd", "verify", rrd), start_rerun_cli("rrd", "stats", rrd)
    if mcap is not None:
        recorded = _summarise_mcap(mcap, verbose, problems)
    if checks is not None and (recorded is None or not isinstance(recorded.get("cli_rows"), int)):
        for proc in checks:  # no total to compare with: the rows are compared by the SDK below
            proc.kill()
            proc.communicate()
        checks = None
    if checks is not None:
        _verify_by_cli(rrd, checks, recorded["cli_rows"], problems)
    elif rrd is not None:
        _summarise_rrd(rrd, args.verify, recorded, verbose, problems)
    elif args.verify:
        raise ValueError(f"no {RRD_NAME} at {str(args.path)!r} to verify")
    if problems:
        raise ValueError(problems[0] + (f" (and {len(problems) - 1} more problem(s))"
                                        if len(problems) > 1 else ""))
    return 0
