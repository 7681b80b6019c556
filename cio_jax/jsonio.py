"""The one JSON encoder every report goes through.

``to_json(obj)`` is the package's one JSON encoder: the CLI's ``--json`` printer
(every subcommand's ``--json``), the sweeps' results.json,
the tuning provenance and anything else that writes results: NamedTuples and dataclasses become
objects, numpy / JAX arrays lists, and a non-finite number (an undefined metric)
becomes ``null`` -- a report never contains ``NaN`` or ``Infinity``; the CLI lists
the reason of each ``null`` under ``null_reasons``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np


class Undefined:
    """A metric that has no value, with the reason (``n/a (reason)`` in text, ``null``
    in JSON with the reason under ``null_reasons``)."""

    __slots__ = ("reason",)

    def __init__(self, reason: str = "undefined"):
        self.reason = reason

    def __repr__(self):
        return f"Undefined({self.reason!r})"

    def __float__(self):
        return float("nan")


def undefined_reason(v: Any, reason: str = "undefined") -> str | None:
    """Why a metric has no value, or None when it has one.

    Args:
        v: the value.
        reason: the reason given for None or a non-finite float.

    Returns:
        ``v.reason`` for an ``Undefined``, ``reason`` for None or a non-finite float,
        else None (the value is defined).
    """
    if isinstance(v, Undefined):
        return v.reason
    if v is None or (isinstance(v, (float, np.floating)) and not math.isfinite(float(v))):
        return reason
    return None


def _nonfinite_reason(v: float) -> str:
    return "not a number (undefined)" if math.isnan(v) else "infinite"


def to_jsonable(x: Any, undefined: dict | None = None, _path: str = "") -> Any:
    """Plain JSON types from results: dicts, lists, numbers, strings, None.

    A non-finite number or an ``Undefined`` becomes ``None``; when ``undefined`` (a
    dict) is given, it receives ``{path: reason}`` for each of them (``a.b[2]``).

    Args:
        x: a result: NamedTuples, dataclasses, objects with ``to_dict()``, dicts,
            sequences, NumPy/JAX arrays and scalars.
        undefined: optional dict that collects the reason of each ``None``.

    Returns:
        The same data in plain JSON types.
    """
    def sub(v, key):
        return to_jsonable(v, undefined, key)

    def at(k):
        return f"{_path}.{k}" if _path else str(k)

    def none(reason):
        if undefined is not None:
            undefined[_path or "$"] = reason
        return None

    if isinstance(x, Undefined):
        return none(x.reason)
    if hasattr(x, "to_dict") and callable(x.to_dict):
        return sub(x.to_dict(), _path)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: sub(getattr(x, f.name), at(f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, tuple) and hasattr(x, "_asdict"):
        return {k: sub(v, at(k)) for k, v in x._asdict().items()}
    if isinstance(x, dict):
        return {str(k): sub(v, at(k)) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [sub(v, f"{_path}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else none(_nonfinite_reason(float(x)))
    if hasattr(x, "__array__"):
        a = np.asarray(x)
        if a.dtype.kind in "cOSUV":  # complex, objects, strings: as lists of their own
            return sub(a.tolist(), _path)
        return sub(a.item(), _path) if a.ndim == 0 else sub(a.tolist(), _path)
    if isinstance(x, complex):
        return none("a complex number") if not (math.isfinite(x.real) and math.isfinite(x.imag)) else str(x)
    if x is None or isinstance(x, str):
        return x
    return str(x)


def to_json(obj: Any, indent: int | None = 2, *, reasons: dict | None = None) -> str:
    """JSON text of a result (``allow_nan=False``: undefined values are ``null``).

    With ``reasons`` (a dict, e.g. ``{}``) and a dict result, every ``null`` that was an
    undefined number is explained under the key ``null_reasons`` (``{path: reason}``;
    entries of ``reasons`` for a key override the generic reason).

    Args:
        obj: the result (anything ``to_jsonable`` takes).
        indent: JSON indentation (None: one line).
        reasons: optional ``{path or key: reason}`` for the ``null_reasons`` list.

    Returns:
        The JSON text.
    """
    if reasons is None:
        return json.dumps(to_jsonable(obj), indent=indent, allow_nan=False, sort_keys=False)
    found: dict[str, str] = {}
    doc = to_jsonable(obj, found)
    if found and isinstance(doc, dict):
        for path in found:
            leaf = path.split(".")[-1].split("[")[0]
            if path in reasons or leaf in reasons:
                found[path] = reasons.get(path, reasons.get(leaf))
        doc["null_reasons"] = found
    return json.dumps(doc, indent=indent, allow_nan=False, sort_keys=False)
