"""Plain JSON values and typed JSON schemas of the run log's MCAP messages.

:func:`to_jsonable` is the package's one converter of numpy-laden values to JSON (the sweep store
uses it for result rows); :func:`infer_json_schema` types a message from an example so Foxglove
can plot its numbers; :data:`SCHEMAS` are the explicit schemas of the channels
:class:`~taskmp_drake.runlog.RunLog` defines.
"""

import math
import numbers
from collections.abc import Mapping

import numpy as np


def to_jsonable(value, stringify_keys=False):
    """Convert numpy arrays/scalars (nested in dicts, lists, tuples) to plain JSON values.

    Non-finite floats become ``None`` (JSON has no NaN or infinity). The one converter of the
    package: the sweep store uses it for result rows (with ``stringify_keys=True``).

    Parameters
    ----------
    value : object
    stringify_keys : bool, default False
        Write non-string mapping keys as ``str(key)`` instead of raising.

    Raises
    ------
    TypeError
        If a value has no JSON representation (e.g. an arbitrary object), or a key is not a str
        (unless ``stringify_keys``).
    """
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                if not stringify_keys:
                    raise TypeError(f"JSON object keys must be str, got {type(k).__name__} {k!r}")
                k = str(k)
            out[k] = to_jsonable(v, stringify_keys)
        return out
    if isinstance(value, (list, tuple)):
        if all(type(v) is float for v in value):  # e.g. a row of positions: no call per number
            return [v if math.isfinite(v) else None for v in value]
        return [to_jsonable(v, stringify_keys) for v in value]
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biu" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            return value.tolist()  # plain bools, ints or finite floats: nothing to convert
        return to_jsonable(value.tolist(), stringify_keys)
    try:
        value = json_scalar(value)
    except TypeError:
        raise TypeError(f"value of type {type(value).__name__} is not JSON-serialisable: "
                        f"{value!r}") from None
    return None if isinstance(value, float) and not math.isfinite(value) else value


def json_scalar(value):
    """The plain JSON scalar (None, bool, int, float, str) of a Python or numpy scalar.

    Floats keep their value, NaN and infinity included (the caller decides what a non-finite
    number becomes); anything else raises ``TypeError``.
    """
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    raise TypeError(f"{type(value).__name__} is not a JSON scalar: {value!r}")


def _value_schema(value):
    """Typed JSON schema of one (already :func:`to_jsonable`) value, recursing into containers.

    Integers are ``"integer"``, other numbers ``"number"`` (nullable: NaN and infinity are written
    as null), arrays carry ``items`` (the schema of their elements; mixed integer and real elements
    are numbers), objects their ``properties``. Only a value that is itself null is typed null.
    """
    if value is None:
        return {"type": "null"}
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": ["number", "null"]}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        items = [_value_schema(v) for v in value if v is not None]
        if not items:
            return {"type": "array"}
        first = items[0]
        if all(it == first for it in items):
            item = first
        elif all(it.get("type") in ("integer", ["number", "null"]) for it in items):
            item = {"type": ["number", "null"]}
        else:
            item = {}
        if len(items) < len(value) and item.get("type") not in (None, ["number", "null"]):
            kind = item["type"]
            item = {**item, "type": [kind, "null"]}
        return {"type": "array", "items": item} if item else {"type": "array"}
    if isinstance(value, dict):
        return {"type": "object", "properties": {k: _value_schema(v) for k, v in value.items()}}
    raise TypeError(f"no JSON schema for a value of type {type(value).__name__}")


def infer_json_schema(message, title):
    """An explicit JSON schema (draft 2020-12) of a message dict, derived from an example.

    Every field is typed (integer, number, string, boolean, nested object, array with ``items``)
    rather than left open, so tools such as Foxglove can plot its numbers; see
    :func:`_value_schema` for the rules. Fields are not marked required (rows of one topic may
    carry different optional columns).
    """
    schema = _value_schema(to_jsonable(message))
    if schema.get("type") != "object":
        raise TypeError(f"a message must be a dict, got {type(message).__name__}")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, **schema}


def _number_array(depth=1):
    item = {"type": ["number", "null"]}
    for _ in range(depth):
        item = {"type": "array", "items": item}
    return item


#: Explicit schemas of the channels :class:`RunLog` itself defines (one message per time step
#: where a plot over time is natural).
SCHEMAS = {
    "joint_step": {
        "type": "object",
        "properties": {
            "trajectory": {"type": "integer", "description": "index of the trajectory"},
            "step": {"type": "integer", "description": "sample index along the trajectory"},
            "time": {"type": "number", "description": "seconds from the start of the motion"},
            "n_joints": {"type": "integer"},
            "positions": {**_number_array(1), "description": "joint angles (rad) at this time"},
        },
        "required": ["trajectory", "step", "time", "positions"],
    },
    "curve_step": {
        "type": "object",
        "properties": {
            "entity": {"type": "string"},
            "timeline": {"type": "string", "description": "name of the x axis"},
            "step": {"type": "integer", "description": "x value (e.g. number of components)"},
            "values": {"type": "object", "description": "one number per series name",
                       "additionalProperties": {"type": ["number", "null"]}},
        },
        "required": ["entity", "timeline", "step", "values"],
    },
    "task_errors": {
        "type": "object",
        "properties": {
            "entity": {"type": "string"},
            "X_desired": _number_array(2),
            "X_achieved": _number_array(2),
            "squared_error": _number_array(1),
            "mse": {"type": ["number", "null"]},
        },
        "required": ["entity", "X_desired", "X_achieved", "squared_error", "mse"],
    },
}


def _titled(name, title):
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            **SCHEMAS[name]}
