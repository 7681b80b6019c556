"""Vehicle configuration: a TOML file loaded into a typed, validated object.

The file format is ``data/vehicles/rollocopter.toml`` (paper Table 1).  Every key is
required and no unknown key is accepted: a typo must not silently fall back to a
default.  Errors name the key (``mass.total``) and what was expected.

``VehicleConfig`` holds plain Python floats and tuples (static, hashable); the
JAX-side parameter pytree is ``cio_jax.model.VehicleParams`` built from it by
``VehicleConfig.params()``.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any


from cio_jax.errors import ConfigError
from cio_jax.model._validate import read_text, toml_string, validate as _physical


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


# The schema: section -> key -> validator.  Order is the file's order.
_SCHEMA: dict[str, dict[str, Any]] = {
    "mass": {
        "total": _positive,
        "wheel": _positive,
        "body_inertia": lambda k, v: _vector(k, v, 3, _positive),
    },
    "rotor": {
        "diameter": _positive,
        "thrust_coefficient": _positive,
        "torque_coefficient": _positive,
        "air_density": _positive,
        "arm_length": _positive,
        "layer_offset": _nonneg,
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
    "wheel": {
        "radius": _positive,
        "spin_inertia": _positive,
        "transverse_inertia": _positive,
        "half_shaft": _positive,
        "bearing_damping": _nonneg,
    },
    "observer": {
        "force_gain": _positive,
        "moment_gain": _positive,
        "wheel_torque_gain": _positive,
    },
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
        if key not in data:
            raise ConfigError(f"{full}: missing key")
        if isinstance(check, dict):
            out[key] = _check_section(full, data[key], check)
        else:
            out[key] = check(full, data[key])
    return out


@dataclasses.dataclass(frozen=True)
class PwmMap:
    """Per-rotor PWM [us] -> thrust [N]: T = a pwm^2 + b pwm + c, clipped at 0."""

    a: float
    b: float
    c: float
    pwm_min: float
    pwm_max: float


@dataclasses.dataclass(frozen=True)
class VehicleConfig:
    """Validated vehicle description (static Python values)."""

    name: str
    total_mass: float
    wheel_mass: float
    body_inertia: tuple[float, float, float]
    rotor_diameter: float
    rotor_cp: float
    rotor_cq: float
    air_density: float
    arm_length: float
    layer_offset: float
    max_rotor_speed: float
    motor_time_constant: float
    rotor_azimuth_deg: tuple[float, ...]
    rotor_layer: tuple[int, ...]
    rotor_spin: tuple[int, ...]
    pwm: PwmMap
    wheel_radius: float
    wheel_spin_inertia: float
    wheel_transverse_inertia: float
    half_shaft: float
    bearing_damping: float
    force_gain: float
    moment_gain: float
    wheel_torque_gain: float
    source: str = "<built-in>"

    # -- derived quantities (paper eq. 1) ------------------------------------
    @property
    def n_rotors(self) -> int:
        return len(self.rotor_azimuth_deg)

    @property
    def body_mass(self) -> float:
        return self.total_mass - 2.0 * self.wheel_mass

    @property
    def c_t(self) -> float:
        """Thrust coefficient C_T = rho C_p D^4 [N/(rev/s)^2]."""
        return self.air_density * self.rotor_cp * self.rotor_diameter**4

    @property
    def c_q(self) -> float:
        """Torque coefficient C_Q = rho C_q D^5 [N m/(rev/s)^2]."""
        return self.air_density * self.rotor_cq * self.rotor_diameter**5

    def params(self):
        """The JAX parameter pytree (arrays; traced, so sweeps do not recompile)."""
        from cio_jax.model.params import VehicleParams

        return VehicleParams.from_config(self)

    def to_toml(self) -> str:
        """Serialise back to the file format (round-trips through ``loads``)."""
        def lst(xs):
            return "[" + ", ".join(repr(x) for x in xs) + "]"

        p = self.pwm
        return "\n".join([
            f"name = {toml_string(self.name)}",
            "",
            "[mass]",
            f"total = {self.total_mass!r}",
            f"wheel = {self.wheel_mass!r}",
            f"body_inertia = {lst(self.body_inertia)}",
            "",
            "[rotor]",
            f"diameter = {self.rotor_diameter!r}",
            f"thrust_coefficient = {self.rotor_cp!r}",
            f"torque_coefficient = {self.rotor_cq!r}",
            f"air_density = {self.air_density!r}",
            f"arm_length = {self.arm_length!r}",
            f"layer_offset = {self.layer_offset!r}",
            f"max_speed = {self.max_rotor_speed!r}",
            f"motor_time_constant = {self.motor_time_constant!r}",
            f"azimuth_deg = {lst(self.rotor_azimuth_deg)}",
            f"layer = {lst(self.rotor_layer)}",
            f"spin = {lst(self.rotor_spin)}",
            "",
            "[rotor.pwm]",
            f"a = {p.a!r}",
            f"b = {p.b!r}",
            f"c = {p.c!r}",
            f"pwm_min = {p.pwm_min!r}",
            f"pwm_max = {p.pwm_max!r}",
            "",
            "[wheel]",
            f"radius = {self.wheel_radius!r}",
            f"spin_inertia = {self.wheel_spin_inertia!r}",
            f"transverse_inertia = {self.wheel_transverse_inertia!r}",
            f"half_shaft = {self.half_shaft!r}",
            f"bearing_damping = {self.bearing_damping!r}",
            "",
            "[observer]",
            f"force_gain = {self.force_gain!r}",
            f"moment_gain = {self.moment_gain!r}",
            f"wheel_torque_gain = {self.wheel_torque_gain!r}",
            "",
        ])

    def replace(self, **changes) -> "VehicleConfig":
        """A copy with fields changed, re-validated."""
        new = dataclasses.replace(self, **changes)
        return loads(new.to_toml(), source=self.source)


def from_dict(data: dict[str, Any], source: str = "<dict>") -> VehicleConfig:
    """Validate a parsed TOML document.  Raises ConfigError naming the key."""
    if not isinstance(data, dict):
        raise ConfigError(_fmt("<root>", "a table", data))
    data = dict(data)
    name = data.pop("name", None)
    if name is None:
        raise ConfigError("name: missing key")
    if not isinstance(name, str) or not name:
        raise ConfigError(_fmt("name", "a non-empty string", name))
    v = _check_section("", data, _SCHEMA)
    m, r, w, o = v["mass"], v["rotor"], v["wheel"], v["observer"]
    n = len(r["azimuth_deg"])
    if n < 1:
        raise ConfigError(_fmt("rotor.azimuth_deg", "at least one rotor", r["azimuth_deg"]))
    for key in ("layer", "spin"):
        if len(r[key]) != n:
            raise ConfigError(_fmt(f"rotor.{key}", f"{n} entries (one per rotor, like rotor.azimuth_deg)", r[key]))
    if m["total"] <= 2 * m["wheel"]:
        raise ConfigError(_fmt("mass.total", f"> 2 * mass.wheel = {2 * m['wheel']}", m["total"]))
    jt, js = w["transverse_inertia"], w["spin_inertia"]
    if js > 2 * jt * (1 + 1e-9):  # triangle inequality of a principal inertia triple
        raise ConfigError(_fmt("wheel.spin_inertia", f"<= 2 * wheel.transverse_inertia = {2 * jt} (physical inertia)", js))
    pw = r["pwm"]
    if pw["pwm_max"] <= pw["pwm_min"]:
        raise ConfigError(_fmt("rotor.pwm.pwm_max", f"> rotor.pwm.pwm_min = {pw['pwm_min']}", pw["pwm_max"]))
    return _physical(VehicleConfig(
        name=name,
        total_mass=m["total"], wheel_mass=m["wheel"], body_inertia=m["body_inertia"],
        rotor_diameter=r["diameter"], rotor_cp=r["thrust_coefficient"], rotor_cq=r["torque_coefficient"],
        air_density=r["air_density"], arm_length=r["arm_length"], layer_offset=r["layer_offset"],
        max_rotor_speed=r["max_speed"], motor_time_constant=r["motor_time_constant"],
        rotor_azimuth_deg=r["azimuth_deg"], rotor_layer=r["layer"], rotor_spin=r["spin"],
        pwm=PwmMap(**pw),
        wheel_radius=w["radius"], wheel_spin_inertia=js, wheel_transverse_inertia=jt,
        half_shaft=w["half_shaft"], bearing_damping=w["bearing_damping"],
        force_gain=o["force_gain"], moment_gain=o["moment_gain"], wheel_torque_gain=o["wheel_torque_gain"],
        source=source,
    ))


def loads(text: str, source: str = "<string>") -> VehicleConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    return from_dict(data, source=source)


def load(path: str | Path | None = None) -> VehicleConfig:
    """Load a vehicle file; ``None`` gives the built-in Rollocopter (Table 1)."""
    if path is None:
        text = importlib.resources.files("cio_jax._data").joinpath("vehicles/rollocopter.toml").read_text()
        return loads(text, source="<built-in rollocopter.toml>")
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{str(p)}: no such vehicle config file")
    return loads(read_text(p, "vehicle config"), source=str(p))


def default() -> VehicleConfig:
    return load(None)
