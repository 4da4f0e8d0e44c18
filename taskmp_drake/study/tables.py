"""Result tables: rows -> tables, described by data so that they can be rebuilt.

A *table* is a JSON-able spec (:func:`table`): a title, a filter every counted row matches
(``where``, always naming its ``split``), a value column (``mse`` ...), row specs and column
specs, each with its own extra filter and (for columns) the statistic of the cell. A cell is the
statistic (:mod:`.stats`) of the value over the result rows that match ``where`` + the row's
filter + the column's filter -- one row per trial. The run writes every spec of its
``summary.md`` to ``tables.json``, so a test (and a reader) can rebuild every number from
``results.csv`` alone.

A *claims* table (:func:`claims_table`) lists claims "A lower than B" (or "A lower than f B"
for a claim with a ``factor`` f, e.g. "within 2x of B"), each with the filters of A and B; its
numbers are :func:`.stats.compare` of their paired trials (of A and f B; the ratio shown is A / B).
"""

import math

from taskmp_drake.study import stats

def fmt(v, stat="mean"):
    """The text of one number (3 significant digits; failure rates as per cent)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, str):
        return v
    if stat == "failure_rate":
        return f"{100 * v:.0f} %"
    if stat == "n":
        return str(int(v))
    return f"{v:.3g}"


def table(title, where, rows, columns, value="mse", row_label="K", note=None):
    """A table spec.

    Parameters
    ----------
    title : str
    where : dict
        Filter of every counted row; must include ``split``.
    rows : list of (label, dict)
    columns : list of (label, dict, stat) or (label, dict, stat, value)
        ``stat`` in :data:`.stats.STATS` or ``"mean_ci"`` (mean with its interval); ``value``
        (optional) a result column of this column other than the table's.
    value : str
        Result column summarised.
    """
    if "split" not in where:
        raise ValueError(f"table {title!r}: where must name the split")
    return {"kind": "stats", "title": title, "where": dict(where), "value": value,
            "row_label": row_label, "note": note,
            "rows": [{"label": str(lb), "where": dict(w)} for lb, w in rows],
            "columns": [{"label": str(c[0]), "where": dict(c[1]), "stat": c[2],
                         **({"value": c[3]} if len(c) > 3 else {})} for c in columns]}


def claims_table(title, claims, value="mse"):
    """A claims spec: ``claims`` is a list of ``(text, where_a, where_b)`` (each with its split),
    or ``(text, where_a, where_b, factor)`` for the claim "A lower than factor x B"."""
    out = []
    for c in claims:
        text, wa, wb = c[:3]
        if "split" not in wa or "split" not in wb:
            raise ValueError(f"claim {text!r}: both sides must name the split")
        entry = {"text": text, "a": dict(wa), "b": dict(wb)}
        if len(c) > 3 and c[3] != 1:
            if not (isinstance(c[3], (int, float)) and c[3] > 0):
                raise ValueError(f"claim {text!r}: factor must be a positive number, got {c[3]!r}")
            entry["factor"] = float(c[3])
        out.append(entry)
    return {"kind": "claims", "title": title, "value": value, "claims": out}


def match(rows, where):
    """The rows whose values equal ``where``'s (in their order). One key per pass: the first
    pass over every row compares one value, the rest only the survivors (reports call this
    thousands of times)."""
    out = rows
    for k, v in where.items():
        out = [r for r in out if r.get(k) == v]
    return list(out)


def _values(rows, where, value):
    sel = match(rows, where)
    trials = [r.get("trial") for r in sel]
    if len(set(trials)) != len(trials):
        raise ValueError(f"filter {where} matches more than one row per trial: the table would "
                         "mix rows")
    return {r["trial"]: r.get(value) for r in sel}


def cell_stats(rows, where, value):
    vals = _values(rows, where, value)
    return stats.describe([vals[t] for t in sorted(vals)])


def render_cell(d, stat):
    if d is None:
        return "—"
    if stat == "mean_ci":
        return f"{fmt(d['mean'])} [{fmt(d['ci_low'])}, {fmt(d['ci_high'])}]"
    return fmt(d[stat], stat)


def compare_claim(rows, a, b, value, factor=None):
    va, vb = _values(rows, a, value), _values(rows, b, value)
    common = sorted(set(va) & set(vb))
    xs = [va[t] for t in common if va[t] is not None and vb[t] is not None]
    ys = [vb[t] for t in common if va[t] is not None and vb[t] is not None]
    if not xs:
        return None
    if factor is not None:  # "A lower than factor x B": judged on A / (f B), shown as A / B
        out = stats.compare(xs, [factor * y for y in ys])
        for k in ("ratio", "ratio_low", "ratio_high"):
            out[k] *= factor
    else:
        out = stats.compare(xs, ys)
    out["mean_a"] = sum(xs) / len(xs)
    out["mean_b"] = sum(ys) / len(ys)
    return out


CLAIM_HEADER = ["claim", "A mean", "B mean", "A / B (geometric mean) [95 % CI]", "verdict"]


def render(spec, rows):
    """Markdown of a table spec over result rows (list of dicts)."""
    lines = [f"**{spec['title']}**", ""]
    if spec["kind"] == "claims":
        header = CLAIM_HEADER
        body = []
        for c in spec["claims"]:
            r = compare_claim(rows, c["a"], c["b"], spec["value"], c.get("factor"))
            if r is None:
                body.append([c["text"], "—", "—", "—", "—"])
            else:
                body.append([c["text"], fmt(r["mean_a"]), fmt(r["mean_b"]),
                             f"{fmt(r['ratio'])} [{fmt(r['ratio_low'])}, {fmt(r['ratio_high'])}]",
                             r["verdict"]])
    else:
        header = [spec["row_label"]] + [c["label"] for c in spec["columns"]]
        body = []
        for r in spec["rows"]:
            line = [r["label"]]
            for c in spec["columns"]:
                d = cell_stats(rows, {**spec["where"], **r["where"], **c["where"]},
                               c.get("value", spec["value"]))
                line.append(render_cell(d, c["stat"]))
            body.append(line)
    lines.append(markdown_table(header, body))
    if spec.get("note"):
        lines += ["", spec["note"]]
    return "\n".join(lines)


def markdown_table(header, body):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in body:
        out.append("| " + " | ".join(fmt(v) for v in r) + " |")
    return "\n".join(out)


def stats_columns(label_where=None):
    """Columns of a long table: every statistic of one cell."""
    w = dict(label_where or {})
    return [("trials", w, "n"), ("mean", w, "mean"), ("median", w, "median"),
            ("95 % CI low", w, "ci_low"), ("95 % CI high", w, "ci_high"),
            ("failed (> 10x median)", w, "failure_rate")]


def aggregate(rows, by, value="mse"):
    """Statistics of ``value`` per group of ``by`` columns: ``{key tuple: describe(...)}``."""
    groups = {}
    for r in rows:
        v = r.get(value)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            continue
        groups.setdefault(tuple(r.get(b) for b in by), []).append(float(v))
    out = {}
    for k, v in groups.items():
        d = stats.describe(v)
        import numpy as np

        d["std"] = float(np.std(v))
        out[k] = d
    return out


def curve(rows, x, label, value="mse", style=None, **where):
    """One plotting curve: mean / std of ``value`` over trials vs column ``x``."""
    import numpy as np

    sel = match(rows, where)
    agg = aggregate(sel, (x,), value)
    xs = sorted(k[0] for k in agg)
    return {"label": label, "x": np.array(xs, float),
            "mean": np.array([agg[(k,)]["mean"] for k in xs]),
            "std": np.array([agg[(k,)]["std"] for k in xs]), "style": style or {}}
