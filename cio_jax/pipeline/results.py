"""Typed results of the pipeline and the one JSON encoder every report goes through.

``to_json(obj)`` is the package's one JSON encoder: the CLI's ``--json`` printer
(``cio_jax.cli._options.print_json``, every subcommand), the sweeps' results.json,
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


def _nonfinite_reason(v: float) -> str:
    return "not a number (undefined)" if math.isnan(v) else "infinite"


def to_jsonable(x: Any, undefined: dict | None = None, _path: str = "") -> Any:
    """Plain JSON types from results: dicts, lists, numbers, strings, None.

    A non-finite number or an ``Undefined`` becomes ``None``; when ``undefined`` (a
    dict) is given, it receives ``{path: reason}`` for each of them (``a.b[2]``)."""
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
    entries of ``reasons`` for a key override the generic reason)."""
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


def event_list(outputs, dt: float, t0=None) -> list[dict[str, Any]]:
    """The declared events of detector outputs (E, T): episode, onset and offset time
    [s], peak sqrt(W) [N] and the estimated normal at the peak (body frame)."""
    onset = np.asarray(outputs.onset, bool)
    offset = np.asarray(outputs.offset, bool)
    sw = np.asarray(outputs.sqrt_W)
    nrm = np.asarray(outputs.normal_hat)
    t0 = np.zeros(onset.shape[0]) if t0 is None else np.asarray(t0, float)
    events = []
    for e, k in zip(*np.nonzero(onset)):
        later = np.nonzero(offset[e, k + 1:])[0]
        end = k + 1 + later[0] if later.size else onset.shape[1]
        peak = k + int(np.argmax(sw[e, k:end]))
        events.append({"episode": int(e), "onset_s": float(t0[e] + k * dt), "offset_s": float(t0[e] + end * dt),
                       "peak_sqrt_W_N": float(sw[e, peak]), "normal": nrm[e, peak].tolist()})
    return events


@dataclasses.dataclass(frozen=True)
class DetectResult:
    """What ``pipeline.detect`` returns.

    ``outputs``: the estimator outputs (E, T, ...) (arrays; left out of the JSON);
    ``events``: ``event_list(outputs)``; ``scores``: ``cio_jax.detection.score``
    against truth, or None when there is no truth; ``settings``: what was run."""

    n_episodes: int
    n_steps: int
    dt: float
    settings: dict[str, Any]
    events: list[dict[str, Any]]
    scores: dict[str, Any] | None
    outputs: Any = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self, max_events: int | None = None) -> dict[str, Any]:
        ev = self.events if max_events is None else self.events[:max_events]
        d = {"n_episodes": self.n_episodes, "n_steps": self.n_steps, "sample_time_s": self.dt,
             "settings": self.settings, "n_events": len(self.events), "events": ev,
             "events_truncated": len(ev) < len(self.events), "truth": self.scores is not None}
        if self.scores is not None:
            d.update(self.scores)
        return d

    def to_json(self, indent: int | None = 2) -> str:
        return to_json(self, indent)


@dataclasses.dataclass(frozen=True)
class EvaluateResult:
    """What ``pipeline.evaluate`` returns: ``metrics`` (the JSON-able numbers of
    ``evaluate.score``: CIO and IMU-only velocity RMSE, drift, NEES/NIS) and ``curves``
    (arrays for ``cio_jax.metrics.plot_evaluation``; left out of the JSON)."""

    metrics: dict[str, Any]
    curves: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.metrics)

    def to_json(self, indent: int | None = 2) -> str:
        return to_json(self, indent)

    def as_plot_input(self) -> dict[str, Any]:
        return {"metrics": self.metrics, "curves": self.curves}
