"""Sweep specs (TOML): what to simulate, which parameters to vary, which metrics.

A spec (docs/sweeps.md)::

    name = "reference"
    seed = 0              # base seed: episode i of every point is the same episode
    episodes = 10000      # per point
    chunk = 256           # episodes per work unit
    metrics = ["recall", "precision", ...]          # optional, default: all detection metrics

    [scenario]            # the scenario's parameters (cio_jax.sim.scenarios)
    family = "wall"

    [fixed]               # parameters every point shares (same names as axes)
    "detector.threshold_on" = 2.0

    [design]
    kind = "grid"         # grid | random | sobol
    samples = 64          # random, sobol: number of points (sobol: a power of 2 is best)
    seed = 0              # random, sobol: the design's own seed

    [axes]                # grid: a list of values per axis
    "sensors.encoder_bits" = [6, 8, 10, 12]
    "observer.k_wheel" = [5.0, 10.0, 20.0]
    # random / sobol: {low = 5.0, high = 80.0, log = true}, {low = 6, high = 18, integer = true}
    # or {values = [...]} (a discrete choice)

Axis and fixed names are ``stage.parameter``; nested tables (``[axes.observer]``)
are accepted too.  ``PARAMETERS`` lists every name with its stage, type and whether
it is traced (vmapped, no recompilation) or static (a group of its own).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from cio_jax.errors import CioError
from cio_jax.sim import scenario_from_dict
from cio_jax.sweeps.parameters import (SIM_SETTINGS, DEFAULT_METRICS, ESTIMATOR_DTYPES, METRICS, PARAMETERS, STAGES, SpecError,
                                       check_value)


_TOP = {"name", "description", "seed", "episodes", "chunk", "metrics", "vehicle", "scenario", "fixed", "design",
        "axes", "scoring", "backend", "point_batch", "estimator_dtype"}
_SCORING = {"early": 0.05, "late": 0.3, "merge_gap": 0.1, "quiet_after": 1.0}
DESIGNS = ("grid", "random", "sobol")


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str
    values: tuple | None = None      # grid / discrete choice
    low: float | None = None         # random / sobol range
    high: float | None = None
    log: bool = False
    integer: bool = False


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    description: str
    seed: int
    episodes: int
    chunk: int
    metrics: tuple[str, ...]
    vehicle: str | None
    backend: str
    scenario: dict[str, Any]
    fixed: dict[str, Any]
    design: str
    samples: int
    design_seed: int
    axes: tuple[Axis, ...]
    scoring: dict[str, float]
    point_batch: int
    source: str = "<dict>"
    estimator_dtype: str = "float32"   # observers + detector (sensors and scoring stay float64)

    # ------------------------------------------------------------------ points
    def points(self) -> list[dict[str, Any]]:
        """The design's points (axis name -> value), in a fixed order (point id = index)."""
        if not self.axes:
            return [{}]
        if self.design == "grid":
            names = [a.name for a in self.axes]
            return [dict(zip(names, combo)) for combo in itertools.product(*(a.values for a in self.axes))]
        d = len(self.axes)
        if self.design == "random":
            u = np.random.default_rng(self.design_seed).random((self.samples, d))
        else:
            from scipy.stats import qmc   # heavy: only for a Sobol design

            u = qmc.Sobol(d, scramble=True, seed=self.design_seed).random(self.samples)
        pts = []
        for row in u:
            p = {}
            for a, x in zip(self.axes, row):
                p[a.name] = _from_unit(a, float(x))
            pts.append(p)
        return pts

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("source")
        d["axes"] = [dataclasses.asdict(a) for a in self.axes]
        return d

    def digest(self) -> str:
        """Identity of what is computed (the manifest refuses a resume with another spec)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _from_unit(a: Axis, x: float):
    if a.values is not None:
        return a.values[min(int(x * len(a.values)), len(a.values) - 1)]
    if a.log:
        v = math.exp(math.log(a.low) + x * (math.log(a.high) - math.log(a.low)))
    else:
        v = a.low + x * (a.high - a.low)
    if a.integer:
        return int(min(math.floor(v + 0.5) if not a.log else round(v), a.high))
    return float(v)


def _flatten(table: dict, where: str) -> dict[str, Any]:
    out = {}
    for k, v in table.items():
        if k in STAGES and isinstance(v, dict) and not (set(v) & {"low", "high", "values"}):
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    for k in out:
        if k not in PARAMETERS:
            stage = k.split(".")[0]
            known = sorted(n for n in PARAMETERS if n.startswith(stage + ".")) or sorted(PARAMETERS)
            raise SpecError(f"{where}.{k}: unknown parameter; expected one of {', '.join(known)}")
    return out


def _int(d, key, default, lo, hi=None):
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        raise SpecError(f"{key}: expected an integer >= {lo}" + (f" and <= {hi}" if hi else "") + f", got {v!r}")
    return v


def spec_from_dict(d: dict[str, Any], source: str = "<dict>") -> SweepSpec:
    """A sweep spec from a table (docs/sweeps.md, "The spec").

    Args:
        d: the spec as a table (a parsed TOML document).
        source: where it came from, for the messages and the default name.

    Returns:
        The validated ``SweepSpec``.

    Raises:
        SpecError: a key is unknown or a value invalid (the message names the key).
    """
    if not isinstance(d, dict):
        raise SpecError(f"{source}: expected a table")
    unknown = sorted(set(d) - _TOP)
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown key in {source}; expected one of {', '.join(sorted(_TOP))}")
    name = d.get("name", Path(source).stem if source != "<dict>" else "sweep")
    if not isinstance(name, str) or not name:
        raise SpecError(f"name: expected a non-empty string, got {name!r}")
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise SpecError(f"description: expected a string, got {desc!r}")
    seed = _int(d, "seed", 0, 0, 2**63 - 1)
    episodes = _int(d, "episodes", 256, 1, 10**7)
    chunk = _int(d, "chunk", min(256, episodes), 1, 8192)
    point_batch = _int(d, "point_batch", 16, 1, 4096)
    estimator_dtype = d.get("estimator_dtype", "float32")
    if estimator_dtype not in ESTIMATOR_DTYPES:
        raise SpecError(f"estimator_dtype: expected one of {', '.join(ESTIMATOR_DTYPES)}, got {estimator_dtype!r}")
    backend = d.get("backend", "native")
    if backend not in ("native", "mjx"):
        raise SpecError(f"backend: expected 'native' or 'mjx', got {backend!r}")
    vehicle = d.get("vehicle")
    if vehicle is not None and not isinstance(vehicle, str):
        raise SpecError(f"vehicle: expected a vehicle name or a TOML path, got {vehicle!r}")
    metrics = d.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise SpecError(f"metrics: expected a non-empty list of metric names, got {metrics!r}")
    for m in metrics:
        if m not in METRICS:
            raise SpecError(f"metrics: unknown metric {m!r}; expected one of {', '.join(METRICS)}")
    scen = d.get("scenario", {"family": "wall"})
    if not isinstance(scen, dict):
        raise SpecError(f"scenario: expected a table, got {scen!r}")
    scen = {k: v for k, v in scen.items()}
    for k, v in list(scen.items()):
        full = f"scenario.{k}"
        if full not in PARAMETERS:
            raise SpecError(f"scenario.{k}: unknown parameter; expected one of "
                            f"{', '.join(sorted(n.split('.', 1)[1] for n in PARAMETERS if n.startswith('scenario.')))}")
        scen[k] = check_value(full, full, v)
    _check_scenario(scen, "scenario")
    fixed_raw = d.get("fixed", {})
    if not isinstance(fixed_raw, dict):
        raise SpecError(f"fixed: expected a table, got {fixed_raw!r}")
    fixed = {k: check_value(f"fixed.{k}", k, v) for k, v in _flatten(fixed_raw, "fixed").items()}
    bad = [k for k in fixed if k.startswith("scenario.")]
    if bad:
        raise SpecError(f"fixed.{bad[0]}: scenario parameters go in the [scenario] table")
    design = d.get("design", {})
    if not isinstance(design, dict):
        raise SpecError(f"design: expected a table, got {design!r}")
    extra = sorted(set(design) - {"kind", "samples", "seed"})
    if extra:
        raise SpecError(f"design.{extra[0]}: unknown key; expected kind, samples, seed")
    kind = design.get("kind", "grid")
    if kind not in DESIGNS:
        raise SpecError(f"design.kind: expected one of {', '.join(DESIGNS)}, got {kind!r}")
    samples = design.get("samples", 16)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise SpecError(f"design.samples: expected an integer >= 1, got {samples!r}")
    dseed = design.get("seed", 0)
    if isinstance(dseed, bool) or not isinstance(dseed, int) or dseed < 0:
        raise SpecError(f"design.seed: expected an integer >= 0, got {dseed!r}")
    axes_raw = d.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise SpecError(f"axes: expected a table, got {axes_raw!r}")
    axes = []
    for k, v in _flatten(axes_raw, "axes").items():
        key = f"axes.{k}"
        if k in fixed:
            raise SpecError(f"{key}: also in [fixed]; a parameter is either fixed or an axis")
        axes.append(_axis(key, k, v, kind))
    scoring = dict(_SCORING)
    sc = d.get("scoring", {})
    if not isinstance(sc, dict):
        raise SpecError(f"scoring: expected a table, got {sc!r}")
    for k, v in sc.items():
        if k not in _SCORING:
            raise SpecError(f"scoring.{k}: unknown key; expected one of {', '.join(_SCORING)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise SpecError(f"scoring.{k}: expected a finite number >= 0 [s], got {v!r}")
        scoring[k] = float(v)
    spec = SweepSpec(name, desc, seed, episodes, chunk, tuple(metrics), vehicle, backend, scen, fixed, kind,
                     samples, dseed, tuple(axes), scoring, point_batch, source, estimator_dtype)
    for p in spec.points():     # scenario combinations must be valid before any work
        sp = {k.split(".", 1)[1]: v for k, v in p.items() if k.startswith("scenario.")}
        if sp:
            _check_scenario({**scen, **sp}, "axes")
        _check_estimator({**fixed, **p}, fixed)
    return spec


_EKF_ONLY = ("ekf.contact", "ekf.gyro_std", "ekf.accel_std", "ekf.contact_std")
_INS_ONLY = ("ekf.start", "ekf.drag_mu_scale")


def _check_estimator(p: dict[str, Any], fixed: dict[str, Any]) -> None:
    """Options of one velocity estimator given with the other: one error naming the key."""
    est = p.get("ekf.estimator", "ins")
    bad = [k for k in _EKF_ONLY if k in p] if est == "ins" else [k for k in _INS_ONLY if k in p]
    if bad:
        k = bad[0]
        where = "fixed" if k in fixed else "axes"
        other = "ekf" if est == "ins" else "ins"
        raise SpecError(f"{where}.{k}: applies to ekf.estimator = \"{other}\" only (this point's estimator is "
                        f"\"{est}\"; the default is \"ins\", the strapdown INS)")


def _axis(key: str, name: str, v: Any, design: str) -> Axis:
    p = PARAMETERS[name]
    if isinstance(v, dict):
        extra = sorted(set(v) - {"low", "high", "log", "integer", "values"})
        if extra:
            raise SpecError(f"{key}.{extra[0]}: unknown key; expected low, high, log, integer or values")
        if "values" in v:
            vals = v["values"]
        else:
            if design == "grid":
                raise SpecError(f"{key}: a grid axis is a list of values (low/high ranges need design.kind = "
                                "'random' or 'sobol')")
            if not p.traced or p.kind not in ("float", "int"):
                raise SpecError(f"{key}: a range needs a numeric traced parameter; give values = [...]")
            if "low" not in v or "high" not in v:
                raise SpecError(f"{key}: expected both low and high")
            lo = check_value(f"{key}.low", name, v["low"])
            hi = check_value(f"{key}.high", name, v["high"])
            if not lo < hi:
                raise SpecError(f"{key}: expected low < high, got {lo!r}, {hi!r}")
            log = v.get("log", False)
            if not isinstance(log, bool) or (log and lo <= 0):
                raise SpecError(f"{key}.log: expected true or false (and low > 0 for log), got {log!r}")
            integer = v.get("integer", p.kind == "int")
            if not isinstance(integer, bool) or (p.kind == "int" and not integer):
                raise SpecError(f"{key}.integer: expected true for an integer parameter, got {integer!r}")
            return Axis(name, None, float(lo), float(hi), log, integer)
    else:
        vals = v
    if not isinstance(vals, list):
        raise SpecError(f"{key}: expected a list of values, got {vals!r}")
    if not vals:
        raise SpecError(f"{key}: empty axis; give at least one value")
    return Axis(name, tuple(check_value(f"{key}[{i}]", name, x) for i, x in enumerate(vals)))


def _check_scenario(scen: dict, where: str) -> None:
    d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in scen.items() if k not in SIM_SETTINGS}
    try:
        scenario_from_dict(d, source="the sweep spec")
    except CioError as e:
        raise SpecError(f"{where}: {e}") from None


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec (TOML).

    Args:
        path: the TOML file.

    Returns:
        The validated ``SweepSpec``.

    Raises:
        SpecError: no such file, not UTF-8 or not TOML, or an invalid spec.
    """
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"{path}: no such spec file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise SpecError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML ({e})") from None
    return spec_from_dict(data, source=str(p))
