"""Cells: a sweep's points as JSON-serialisable parameter dicts with a stable key."""

import hashlib
import itertools
import json
import math
from collections.abc import Mapping

from taskmp_drake.runlog.jsonvalues import json_scalar


def _normalise(value, where):
    """Plain JSON value (tuples -> lists, numpy scalars -> Python) or TypeError/ValueError."""
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: parameter names must be str, got {k!r}")
            out[k] = _normalise(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [_normalise(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "dtype") and hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()  # numpy scalar or 0-d array
    try:
        value = json_scalar(value)
    except TypeError:
        raise TypeError(
            f"{where}: cell parameters must be JSON values (None, bool, int, float, str, lists, "
            f"dicts), got {type(value).__name__} {value!r}"
        ) from None
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where}: cell parameters must be finite, got {value}")
    return value


def canonical_json(params):
    """Canonical JSON text of a parameter dict: sorted keys, no spaces, ASCII."""
    return json.dumps(params, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def _sort_value(v):
    if isinstance(v, bool):
        return (0, int(v), "")
    if isinstance(v, (int, float)):
        return (0, v, "")
    if isinstance(v, str):
        return (1, 0, v)
    if v is None:
        return (2, 0, "")
    return (3, 0, json.dumps(v, sort_keys=True))


class Cell(Mapping):
    """One sweep cell: an immutable, hashable mapping of JSON parameters with a stable key.

    Parameters
    ----------
    params : mapping, optional
        Parameter names (str) -> JSON values (None, bool, int, float, str, lists, dicts; tuples
        and numpy scalars are converted). Keyword arguments are merged in.

    Attributes
    ----------
    key : str
        sha256 hex digest of the canonical JSON (:func:`canonical_json`); equal parameters give
        equal keys in every process and session. Note ``3`` and ``3.0`` are different values.
    """

    __slots__ = ("_params", "_json", "key")

    def __init__(self, params=None, **kwargs):
        if params is None:
            params = {}
        if not isinstance(params, Mapping):
            raise TypeError(f"a cell must be a mapping of parameters, got {type(params).__name__}")
        merged = dict(params)
        merged.update(kwargs)
        if not merged:
            raise ValueError("a cell needs at least one parameter")
        self._params = _normalise(merged, "cell")
        self._json = canonical_json(self._params)
        self.key = hashlib.sha256(self._json.encode("ascii")).hexdigest()

    @property
    def params(self):
        """A fresh plain-dict copy of the parameters (safe to mutate)."""
        return json.loads(self._json)

    def to_json(self):
        return self._json

    def sort_key(self):
        """Deterministic order for cells (numbers compare as numbers)."""
        return tuple((k, _sort_value(self._params[k])) for k in sorted(self._params))

    def __getitem__(self, name):
        return self._params[name]

    def __iter__(self):
        return iter(self._params)

    def __len__(self):
        return len(self._params)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        if isinstance(other, Cell):
            return self.key == other.key
        return Mapping.__eq__(self, other)

    def __repr__(self):
        return f"Cell({self._json})"

    def __reduce__(self):
        return (Cell, (self._params,))


def grid(**axes):
    """All combinations of the given axes as cells, in ``itertools.product`` order.

    Each axis is a list, tuple, range or 1-D array of values; any other value (e.g. a string)
    is a single fixed value. ``grid(task="task1", n_components=[2, 3], trial=range(2))`` gives
    4 cells, the last axis varying fastest.
    """
    if not axes:
        raise ValueError("grid needs at least one axis, e.g. grid(trial=range(5))")
    names, values = [], []
    for name, axis in axes.items():
        if isinstance(axis, (list, tuple, range)) or (hasattr(axis, "ndim") and axis.ndim == 1):
            axis = list(axis)
            if not axis:
                raise ValueError(f"grid axis {name!r} is empty")
        else:
            axis = [axis]
        names.append(name)
        values.append(axis)
    return [Cell(dict(zip(names, combo))) for combo in itertools.product(*values)]


def _as_cells(cells):
    if isinstance(cells, (Mapping, str, bytes)) or not hasattr(cells, "__iter__"):
        raise TypeError(f"cells must be a list of Cell or dict, got {type(cells).__name__}")
    out = [c if isinstance(c, Cell) else Cell(c) for c in cells]
    if not out:
        raise ValueError("cells is empty: a sweep needs at least one cell")
    seen = {}
    for i, c in enumerate(out):
        if c.key in seen:
            raise ValueError(f"duplicate cells: #{seen[c.key]} and #{i} are both {c!r}")
        seen[c.key] = i
    return out
