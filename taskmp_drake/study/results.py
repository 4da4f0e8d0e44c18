"""RESULTS.md from run folders: every number re-rendered from each run's ``results.csv``.

``python -m taskmp_drake.study.results logs --header HEADER.md --out RESULTS.md`` collects the
finished runs under ``logs/<study>/<run-id>/`` (those with a ``summary.md``), names each by the
options in which its configuration differs from the study's defaults (so the command that
reproduces it can be read off), and renders their tables from ``tables.json`` + ``results.csv``
with the same code as ``summary.md`` -- RESULTS.md cannot drift from the data either.

``--compare EARLIER`` adds a table of every claim's verdict in an earlier set of run folders
beside the current one: runs are paired by study and command line apart from the selection
grids (:data:`GRID_OPTIONS`), claims by table title and text; changed verdicts are marked.

The first page is a *claims index* (:func:`render_index`): every claim of the runs at the base
seed, its verdict, ratio [95 % CI], the same claim in the replicate run (the same command with
another ``--seed``) and the run; a verdict is labelled *robust* only where both seeds give the same
*holds* or *fails*. Then every method side by side over the studies and tasks (the "every method"
tables, :func:`render_methods`), and the runs' figures. ``--appendix FILE`` moves the per-run
tables there (RESULTS.md links to it).
"""

import argparse
import csv
import dataclasses
import json
import os
import re
import sys
from pathlib import Path

from taskmp_drake.study import selection
from taskmp_drake.study.registry import STUDIES, get, make_config
from taskmp_drake.study.tables import cell_stats, compare_claim, fmt, markdown_table, render
from taskmp_drake.fileio import atomic_write

#: Tables of a run that RESULTS.md shows (titles matching one of these; claims always).
HEADLINE = (r"mean over trials \[95", r"mean \[95", r"every statistic", r"cost per query",
            r"microseconds per query", r"FK\) evaluations", r"information share",
            r"best non-oracle gate", r"every method", r"representation floor")


#: Options that only widen the hyper-parameter search; runs differing only in them are paired.
GRID_OPTIONS = ("--reg-covar-grid", "--knn-grid")


def _typed_rows(path):
    def typed(v):
        if v == "":
            return None
        for f in (int, float):
            try:
                return f(v)
            except ValueError:
                pass
        if v in ("True", "False"):
            return v == "True"
        return v

    with open(path, newline="") as f:
        return [{k: typed(v) for k, v in r.items()} for r in csv.DictReader(f)]


def differences(study, cfg_json):
    """Options (CLI spelling) in which a run's configuration differs from the full preset's.

    Compared with the configuration a run at the defaults gets (so fields a study derives from
    others, e.g. the composition study's selection units in ``tasks``, differ only when those
    others do)."""
    default = make_config(study).fields()
    out = []
    for f in dataclasses.fields(get(study).Config):
        if f.name not in cfg_json:  # a run made before the option existed (paired as it was)
            continue
        v = cfg_json.get(f.name)
        if v != default.get(f.name):  # fields() omits options left None (model, ee_frame)
            text = " ".join(map(str, v)) if isinstance(v, list) else ("none" if v is None else v)
            out.append(f"--{f.name.replace('_', '-')} {text}")
    return out


def runs(root):
    """Finished runs under ``root``: list of dicts (study, run_dir, config, command, wall)."""
    found = []
    for study in STUDIES:
        for d in sorted((Path(root) / study).glob("*/summary.md")):
            run_dir = d.parent
            cfg = json.loads((run_dir / "config.json").read_text())
            if cfg.get("preset") != "full":
                continue
            diff = differences(study, cfg)
            m = re.search(r"Wall time of this invocation: ([\d.]+) s \(datasets (?:prepared before the "
                          r"cells )?([\d.]+) s",
                          d.read_text())
            found.append({"study": study, "run_dir": run_dir, "config": cfg, "diff": diff,
                          "command": " ".join(["taskmp study", study] + diff),
                          "wall": None if m is None else float(m.group(1)),
                          "data": None if m is None else float(m.group(2))})
    found.sort(key=lambda r: (list(STUDIES).index(r["study"]), len(r["diff"]), r["command"]))
    return found


def render_run(run, headline_only=True):
    run_dir = run["run_dir"]
    rows = _typed_rows(run_dir / "results.csv")
    specs = json.loads((run_dir / "tables.json").read_text())
    sel = json.loads((run_dir / "selection.json").read_text())
    lines = [f"### `{run['command']}`", "",
             f"Run `{run_dir.parent.name}/{run_dir.name}`: {run['config']['trials']} trials, "
             f"{run['config']['n_train']} train / {run['config']['n_validation']} validation / "
             f"{run['config']['n_test']} test points, base seed {run['config']['seed']}; wall time "
             f"{run['wall']} s (datasets prepared before the cells {run['data']} s; shared "
             f"machine). Chosen on validation data: {json.dumps(sel['chosen'], sort_keys=True)}.", ""]
    note = selection.edge_note(sel["chosen"], sel.get("grids", {}))
    if note:
        lines += [note, ""]
    for spec in specs:
        if headline_only and spec["kind"] != "claims" and not any(
                re.search(p, spec["title"]) for p in HEADLINE):
            continue
        lines += [render(spec, rows), ""]
    return "\n".join(lines)


def claim_verdicts(run):
    """``{(table title, claim text): (ratio, low, high, verdict)}`` of a run, from its results.csv."""
    rows = _typed_rows(run["run_dir"] / "results.csv")
    out = {}
    for spec in json.loads((run["run_dir"] / "tables.json").read_text()):
        if spec["kind"] != "claims":
            continue
        for c in spec["claims"]:
            r = compare_claim(rows, c["a"], c["b"], spec["value"], c.get("factor"))
            if r is not None:
                out[(spec["title"], c["text"])] = (r["ratio"], r["ratio_low"], r["ratio_high"], r["verdict"])
    return out


def _search_free(run):
    return (run["study"], tuple(d for d in run["diff"] if not d.startswith(GRID_OPTIONS)))


def _fmt_claim(c):
    return f"{fmt(c[0])} [{fmt(c[1])}, {fmt(c[2])}] {c[3]}"


def render_comparison(earlier_root, current):
    """Markdown: claims of the current runs beside the same claims of paired earlier runs."""
    earlier = {_search_free(r): r for r in runs(earlier_root)}
    body, n_paired, paired_ids = [], 0, []
    for run in current:
        old = earlier.get(_search_free(run))
        if old is None:
            continue
        paired_ids.append(f"`{old['study']}/{old['run_dir'].name}`")
        before, now = claim_verdicts(old), claim_verdicts(run)
        for key, c_now in now.items():
            if key not in before:
                continue
            n_paired += 1
            if before[key][3] != c_now[3]:
                body.append([f"`{run['command']}`", key[0], key[1], _fmt_claim(before[key]),
                             _fmt_claim(c_now)])
    if not n_paired:
        return ""
    lines = ["## Verdicts against the earlier runs", "",
             "Every claim of the runs above beside the same claim in an earlier run folder (paired "
             "by study and command line apart from the selection grids; earlier runs "
             + ", ".join(paired_ids) + "): A / B [95 % CI] and verdict, each recomputed from its "
             "run's `results.csv`.", ""]
    lines += [f"{len(body)} of {n_paired} paired claims changed verdict"
              + (" (the unchanged ones are in each run's claims tables above):" if body else "."), ""]
    if body:
        lines += [markdown_table(["run", "table", "claim", "earlier", "now"], body), ""]
    return "\n".join(lines)


SEED_OPTION = "--seed"


def _replicate_key(run):
    """Runs that differ only in their base seed share this key."""
    return (run["study"], tuple(d for d in run["diff"] if not d.startswith(SEED_OPTION + " ")))


def replicates(found):
    """``[(base run, replicate run or None)]``: each run at the default seed with the run of the
    same command at another seed (the first such, by seed)."""
    others = {}
    for r in sorted(found, key=lambda r: r["config"].get("seed", 0)):
        if any(d.startswith(SEED_OPTION + " ") for d in r["diff"]):
            others.setdefault(_replicate_key(r), r)
    return [(r, others.get(_replicate_key(r))) for r in found
            if not any(d.startswith(SEED_OPTION + " ") for d in r["diff"])]


def robustness(a, b):
    """The label of a claim's verdict ``a`` given the replicate's ``b`` (None: not replicated)."""
    if b is None:
        return "not replicated"
    if a == b and a in ("holds", "fails"):
        return "robust"
    if a.startswith("not resolved") and b.startswith("not resolved"):
        return "not resolved on both seeds"
    return "not robust"


def _verdict_word(v):
    return "not resolved" if v.startswith("not resolved") else v


def render_index(pairs):
    """Markdown claims index: claim | verdict | ratio [CI] | second seed | run."""
    body, counts = [], {}
    for base, rep in pairs:
        now = claim_verdicts(base)
        other = claim_verdicts(rep) if rep is not None else {}
        for (title, text), c in now.items():
            o = other.get((title, text))
            label = robustness(_verdict_word(c[3]), None if o is None else _verdict_word(o[3]))
            counts[label] = counts.get(label, 0) + 1
            body.append([f"{text} ({title.split(' (')[0]})", f"{c[3]} — **{label}**",
                         f"{fmt(c[0])} [{fmt(c[1])}, {fmt(c[2])}]",
                         "—" if o is None else f"{_fmt_claim(o)} (seed {rep['config']['seed']})",
                         f"`{base['study']}/{base['run_dir'].name}`"])
    if not body:
        return ""
    lines = ["## Claims index", "",
             "Every claim of the runs at the base seed (A / B = geometric mean over paired trials "
             "[95 % bootstrap CI]) beside the same claim in the run of the same command at a second "
             "base seed. *robust*: both seeds give the same holds / fails; *not robust*: they "
             "differ; recomputed from each run's `results.csv`. Counts: "
             + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ".", "",
             markdown_table(["claim (table)", "verdict", "A / B [95 % CI]", "second seed", "run"],
                            body), ""]
    return "\n".join(lines)


def render_methods(pairs):
    """Every method beside the others: mean test MSE [95 % CI] of the "every method" tables of
    all base-seed runs, one column per (study, task)."""
    columns, cells, order = [], {}, []
    for base, _rep in pairs:
        specs = json.loads((base["run_dir"] / "tables.json").read_text())
        mine = [s for s in specs if s["kind"] == "stats" and ": every method," in s["title"]]
        if not mine:
            continue
        rows = _typed_rows(base["run_dir"] / "results.csv")
        for spec in mine:
            col = f"{base['study']}: {spec['title'].split(':')[0]}"
            columns.append(col)
            for r in spec["rows"]:
                label = r["label"]
                if label not in order:
                    order.append(label)
                d = cell_stats(rows, {**spec["where"], **r["where"]}, spec["value"])
                cells[(label, col)] = "—" if d is None else \
                    f"{fmt(d['mean'])} [{fmt(d['ci_low'])}, {fmt(d['ci_high'])}]"
    if not columns:
        return ""
    body = [[m] + [cells.get((m, c), "—") for c in columns] for m in order]
    return "\n".join(["## Every method, every task", "",
                      "Test-cycle task MSE, mean over trials [95 % bootstrap CI] (TaskMP methods at "
                      "the K each trial chose on its validation set; `demo-weights` is the "
                      "representation floor: the test demonstrations' own weights).", "",
                      markdown_table(["method"] + columns, body), ""])


def render_figures(pairs, out_dir, figures_dir=None):
    """The base-seed runs' figures, embedded by their path relative to RESULTS.md; with
    ``figures_dir`` each is first copied there (``<study>-<run id>-<name>.png``, atomically), so a
    RESULTS.md kept in a repository shows figures whose run folders are not tracked."""
    lines = []
    if figures_dir is not None:
        Path(figures_dir).mkdir(parents=True, exist_ok=True)
    for base, _rep in pairs:
        figs = sorted(p for p in base["run_dir"].glob("fig*.png"))
        if figs:
            lines += [f"**`{base['command']}`**", ""]
            for f in figs:
                if figures_dir is not None:
                    run = base["run_dir"]
                    f = atomic_write(Path(figures_dir) / f"{run.parent.name}-{run.name}-{f.name}",
                                     f.read_bytes())
                rel = os.path.relpath(Path(f).resolve(), out_dir)
                lines.append(f"![{Path(f).stem}]({rel})")
            lines.append("")
    return "\n".join(["## Key figures", ""] + lines) if lines else ""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="folder holding <study>/<run-id>/ run folders (e.g. logs)")
    p.add_argument("--header", required=True, help="markdown file with the hand-written opening")
    p.add_argument("--footer", default=None, help="markdown file with the closing notes")
    p.add_argument("--out", default="RESULTS.md")
    p.add_argument("--compare", default=None, metavar="EARLIER",
                   help="folder of earlier run folders: add their claims' verdicts beside the current ones")
    p.add_argument("--figures", default=None, metavar="DIR",
                   help="copy the embedded figures into DIR (e.g. a tracked folder) and link them there")
    p.add_argument("--appendix", default=None, metavar="FILE",
                   help="write the per-run tables to FILE (RESULTS.md keeps the index and figures)")
    args = p.parse_args(argv)

    found = runs(args.root)
    pairs = replicates(found)
    out_dir = Path(args.out).resolve().parent
    parts = [Path(args.header).read_text().rstrip(), ""]
    for block in (render_index(pairs), render_methods(pairs), render_figures(pairs, out_dir, args.figures)):
        if block:
            parts += [block, ""]
    per_run = []
    for study in STUDIES:
        mine = [r for r in found if r["study"] == study]
        if mine:
            per_run += [f"## {study}", ""]
            per_run += [render_run(r) for r in mine]
    if args.appendix:
        atomic_write(args.appendix, "\n".join(["# Results: every run's tables", "",
                                               f"The appendix of `{Path(args.out).name}`.", ""]
                                              + per_run) + "\n")
        parts += [f"Every run's tables: [{Path(args.appendix).name}]"
                  f"({os.path.relpath(Path(args.appendix).resolve(), out_dir)}).", ""]
    else:
        parts += per_run
    if args.compare:
        comparison = render_comparison(args.compare, runs(args.root))
        if comparison:
            parts += [comparison]
    if args.footer:
        parts += [Path(args.footer).read_text().rstrip(), ""]
    atomic_write(args.out, "\n".join(parts) + "\n")
    print(f"wrote {args.out} from {sum(1 for _ in runs(args.root))} run(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
