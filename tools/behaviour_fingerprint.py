"""Behaviour fingerprint of the studies: every preset's cell keys and the quick runs' results.

A restructure must leave this fingerprint unchanged. Run it before and after and compare:

    python tools/behaviour_fingerprint.py --out /tmp/before   # on the old commit
    python tools/behaviour_fingerprint.py --out /tmp/after    # on the new commit
    diff -r /tmp/before/fingerprint /tmp/after/fingerprint && echo identical

What it writes under ``OUT/fingerprint/``:

- ``<study>.<preset>.keys``: the sorted cell keys of the selection sweep and of the final sweep
  (final cells built with the first candidate of every selected hyper-parameter, so the keys do
  not depend on a selection having run) for the presets ``quick`` and ``full``;
- ``<study>.quick.results.csv`` and ``<study>.quick.cells``: the quick run's ``results.csv`` with
  the columns that measure time removed (wall/CPU seconds and per-query times change from run to
  run), and the keys of ``cells.jsonl``.

The quick runs use a fresh demonstration cache inside OUT, BLAS on one thread, one job.
"""

import argparse
import csv
import io
import json
import os
import sys
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

#: results.csv columns that measure time (substring match), dropped before comparing.
TIME_MARKERS = ("seconds", "_us", "us_per", "time", "_s_", "wall", "cpu")


def _is_time_column(name):
    low = name.lower()
    return any(m in low for m in TIME_MARKERS) or low.endswith("_s")


def cell_keys(study, preset):
    from taskmp_drake.study import registry, selection
    from taskmp_drake.sweep import Cell
    module = registry.get(study)
    cfg = registry.make_config(study, quick=(preset == "quick"))
    keys = []
    if not all(getattr(cfg, ch.param) is not None for ch in module.CHOICES):
        keys += ["selection " + Cell(c).key for c in module.selection_cells(cfg)]
    chosen = {ch.param: {t: (getattr(cfg, ch.param) if getattr(cfg, ch.param) is not None
                             else selection.candidates(cfg, ch)[0]) for t in cfg.tasks}
              for ch in module.CHOICES}
    keys += ["final " + Cell(c).key for c in module.cells(cfg, chosen)]
    return sorted(keys)


def strip_time(text):
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return text
    keep = [i for i, c in enumerate(rows[0]) if not _is_time_column(c)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow([r[i] if i < len(r) else "" for i in keep])
    return buf.getvalue()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--studies", nargs="*", default=None)
    ap.add_argument("--no-runs", action="store_true", help="cell keys only (seconds, not minutes)")
    ap.add_argument("--quick-keys-only", action="store_true",
                    help="list the quick preset's cell keys only (the full composition list is slow)")
    ap.add_argument("--rebuild", action="store_true",
                    help="rewrite the quick runs' fingerprints from the run folders already in OUT/logs")
    args = ap.parse_args(argv)
    from taskmp_drake.study import registry
    studies = args.studies or list(registry.STUDIES)
    out = Path(args.out)
    fp = out / "fingerprint"
    fp.mkdir(parents=True, exist_ok=True)
    if args.rebuild:
        for study in studies:
            for run_dir in sorted((out / "logs" / study).glob("quick-*")):
                write_run(fp, study, run_dir)
        return 0
    for study in studies:
        for preset in ("quick",) if args.quick_keys_only else ("quick", "full"):
            (fp / f"{study}.{preset}.keys").write_text("\n".join(cell_keys(study, preset)) + "\n")
        if args.no_runs:
            continue
        from taskmp_drake.study import runner
        cfg = registry.make_config(study, quick=True)
        res = runner.run(cfg, out=str(out / "logs"), n_jobs=1, cache_dir=str(out / "cache"))
        write_run(fp, study, Path(res["run_dir"]))
    return 0


def write_run(fp, study, run_dir):
    """The fingerprint files of one quick run folder."""
    (fp / f"{study}.quick.results.csv").write_text(strip_time((run_dir / "results.csv").read_text()))
    keys = sorted(json.loads(line)["key"] for line in (run_dir / "cells.jsonl").read_text().splitlines()
                  if line.strip() and "key" in json.loads(line))
    (fp / f"{study}.quick.cells").write_text("\n".join(keys) + "\n")
    print(f"{study}: {len(keys)} cells, results.csv fingerprinted", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
