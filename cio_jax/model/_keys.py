"""The keys of a vehicle config file: one validator per key, in the file's order
(``_SCHEMA``), and the table walk that checks a parsed document against it (unknown
and missing keys are errors naming the key)."""

from __future__ import annotations

import math
from typing import Any

from cio_jax.errors import ConfigError


def _fmt(key: str, expected: str, got: Any) -> str:
    return f"{key}: expected {expected}, got {got!r}"


def _positive(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(_fmt(key, "a finite number > 0", v))
    return float(v)


def _nonneg(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ConfigError(_fmt(key, "a finite number >= 0", v))
    return float(v)


def _finite(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(_fmt(key, "a finite number", v))
    return float(v)


def _vector(key: str, v: Any, n: int | None, elem) -> tuple:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        want = f"a list of {n} numbers" if n is not None else "a list of numbers"
        raise ConfigError(_fmt(key, want, v))
    return tuple(elem(f"{key}[{i}]", x) for i, x in enumerate(v))


def _sign(key: str, v: Any) -> int:
    if v not in (1, -1) or isinstance(v, bool):
        raise ConfigError(_fmt(key, "+1 or -1", v))
    return int(v)


class _Optional:
    """Schema marker: the key (or section) may be absent; ``default`` is used then."""

    def __init__(self, check, default=None):
        self.check, self.default = check, default


# Units of directly given coefficients -> factor to N/(rev/s)^2 (or N m/(rev/s)^2).
# A coefficient per (rad/s)^2 is (2 pi)^2 times larger per (rev/s)^2; per rpm^2, 60^2.
COEFF_UNITS = {"(rev/s)^2": 1.0, "(rad/s)^2": (2.0 * math.pi) ** 2, "rpm^2": 60.0**2}


def _coefficient(kind: str):
    base = "N" if kind == "thrust" else "N m"
    allowed = [f"{base}/{u}" for u in COEFF_UNITS]

    def check(key: str, v: Any) -> float:
        if not isinstance(v, dict) or set(v) != {"value", "units"}:
            raise ConfigError(_fmt(key, f"a table {{ value = NUMBER, units = one of {allowed} }}", v))
        val = _positive(f"{key}.value", v["value"])
        u = v["units"]
        if u not in allowed:
            raise ConfigError(_fmt(f"{key}.units", f"one of {allowed}", u))
        return val * COEFF_UNITS[u.split("/", 1)[1]]   # -> per (rev/s)^2

    return check


# Units of a rotor-drag coefficient k_r (F_i = -k_r |n_i| v_perp) -> factor to
# N s/m per rev/s.  Per rad/s (the Gazebo / PX4 SITL motor model's rotorDragCoefficient,
# equal to kg/rad) is 2 pi times smaller per unit of speed.
DRAG_UNITS = {"N s/m per rev/s": 1.0, "N s/m per rad/s": 2.0 * math.pi, "kg/rad": 2.0 * math.pi}


def _drag_coefficient(key: str, v: Any) -> float:
    allowed = list(DRAG_UNITS)
    if not isinstance(v, dict) or set(v) != {"value", "units"}:
        raise ConfigError(_fmt(key, f"a table {{ value = NUMBER, units = one of {allowed} }}", v))
    val = _nonneg(f"{key}.value", v["value"])
    if v["units"] not in DRAG_UNITS:
        raise ConfigError(_fmt(f"{key}.units", f"one of {allowed}", v["units"]))
    return val * DRAG_UNITS[v["units"]]


#: the largest thrust-axis offset accepted [tan of the tilt]: 0.2 is 11 degrees, far beyond a
#: mounting error (a frame built that crooked is a different vehicle)
THRUST_AXIS_MAX = 0.2


def _thrust_axis(key: str, v: Any) -> tuple[float, float]:
    xs = _vector(key, v, 2, _finite)
    for i, x in enumerate(xs):
        if abs(x) > THRUST_AXIS_MAX:
            raise ConfigError(_fmt(f"{key}[{i}]", f"|value| <= {THRUST_AXIS_MAX} (the body x, y component of the "
                                   "thrust axis per unit z: tan of its tilt from the IMU's z axis)", x))
    return xs


def _text(key: str, v: Any) -> str:
    if not isinstance(v, str):
        raise ConfigError(_fmt(key, "a string", v))
    return v


# The schema: section -> key -> validator.  Order is the file's order.
_SCHEMA: dict[str, dict[str, Any]] = {
    "mass": {
        "total": _positive,
        "wheel": _Optional(_positive),
        "body_inertia": lambda k, v: _vector(k, v, 3, _positive),
    },
    "rotor": {
        "diameter": _positive,
        "thrust_coefficient": _Optional(_positive),
        "torque_coefficient": _Optional(_positive),
        "c_t": _Optional(_coefficient("thrust")),
        "c_q": _Optional(_coefficient("torque")),
        "air_density": _positive,
        "arm_length": _positive,
        "layer_offset": _Optional(_nonneg, 0.0),
        "max_speed": _positive,
        "motor_time_constant": _positive,
        "azimuth_deg": lambda k, v: _vector(k, v, None, _finite),
        "layer": lambda k, v: _vector(k, v, None, _sign),
        "spin": lambda k, v: _vector(k, v, None, _sign),
        "pwm": {
            "a": _finite,
            "b": _finite,
            "c": _finite,
            "pwm_min": _finite,
            "pwm_max": _finite,
        },
    },
    "wheel": _Optional({
        "radius": _positive,
        "spin_inertia": _positive,
        "transverse_inertia": _positive,
        "half_shaft": _positive,
        "bearing_damping": _nonneg,
    }),
    "observer": {
        "force_gain": _positive,
        "moment_gain": _positive,
        "wheel_torque_gain": _positive,
    },
    # Aerodynamic drag (model.drag); absent: no drag.
    "drag": _Optional({
        "rotor": _Optional(_drag_coefficient, 0.0),
        "body_cda": _Optional(lambda k, v: _vector(k, v, 3, _nonneg), (0.0, 0.0, 0.0)),
        # the thrust axis's body x, y components per unit z (tan of its tilt from the IMU's z):
        # in flight the accelerometer's x, y read thrust_axis * f_z besides the drag
        "thrust_axis": _Optional(_thrust_axis, (0.0, 0.0)),
        "sources": _Optional(_text, ""),
    }),
}


def _check_section(prefix: str, data: Any, schema: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(_fmt(prefix or "<root>", "a table", data))
    unknown = sorted(set(data) - set(schema))
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ConfigError(f"{where}: unknown key; expected one of {sorted(schema)} in [{prefix or 'root'}]")
    out: dict[str, Any] = {}
    for key, check in schema.items():
        full = f"{prefix}.{key}" if prefix else key
        if isinstance(check, _Optional):
            if key not in data:
                out[key] = check.default
                continue
            check = check.check
        if key not in data:
            raise ConfigError(f"{full}: missing key")
        if isinstance(check, dict):
            out[key] = _check_section(full, data[key], check)
        else:
            out[key] = check(full, data[key])
    return out
