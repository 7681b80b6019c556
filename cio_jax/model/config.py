"""Vehicle configuration: a TOML file loaded into a typed, validated object.

The file format is ``data/vehicles/rollocopter.toml`` (paper Table 1).  No unknown key
is accepted: a typo must not silently fall back to a default.  Errors name the key
(``mass.total``) and what was expected.  Optional parts (docs/vehicle.md):

* ``[wheel]`` and ``mass.wheel``: absent for an ordinary multirotor (no fake wheels);
* ``rotor.thrust_coefficient`` / ``rotor.torque_coefficient`` (dimensionless C_p, C_q)
  or, instead, ``rotor.c_t = { value = ..., units = "N/(rad/s)^2" }`` and
  ``rotor.c_q = { value = ..., units = "N m/(rad/s)^2" }`` given directly (units
  named: per (rev/s)^2, (rad/s)^2 or rpm^2), converted to C_p = C_T / (rho D^4);
* ``rotor.layer_offset`` (default 0: one rotor plane).

``VehicleConfig`` holds plain Python floats and tuples (static, hashable); the
JAX-side parameter pytree is ``cio_jax.model.VehicleParams`` built from it by
``VehicleConfig.params()``.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
from pathlib import Path
from typing import Any

from cio_jax.errors import ConfigError
from cio_jax.model._keys import _SCHEMA, _check_section, _fmt
from cio_jax.model._validate import read_text, toml_string, validate as _physical
from cio_jax.model.params import VehicleParams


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
    has_wheels: bool = True
    # How the coefficients were given (for to_toml and `cio vehicle`): "dimensionless"
    # or the units string of a directly given c_t / c_q.
    coefficient_form: str = "dimensionless"
    sources: str = ""   # free text: where the numbers come from (config key ``sources``)
    # Aerodynamic drag (``[drag]``, model.drag): rotor drag k_r [N s/m per rev/s] per
    # rotor, body C_d A per body axis [m^2], and where the figures come from.
    drag_rotor: float = 0.0
    drag_body_cda: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drag_sources: str = ""
    # The thrust axis's body x, y components per unit z (``[drag] thrust_axis``; tan of its
    # tilt from the IMU's z axis: IMU mounting, tilted motors, a bent frame): in flight the
    # accelerometer's x, y read drag_thrust_axis * f_z besides the drag (docs/vehicle.md).
    drag_thrust_axis: tuple[float, float] = (0.0, 0.0)

    # -- derived quantities (paper eq. 1) ------------------------------------
    @property
    def n_rotors(self) -> int:
        return len(self.rotor_azimuth_deg)

    @property
    def body_mass(self) -> float:
        return self.total_mass - 2.0 * self.wheel_mass

    @property
    def weight(self) -> float:
        """m_t g [N]."""
        return self.total_mass * 9.81

    @property
    def moment_arm(self) -> float:
        """The length L of the moment weight w_M = 1/L^2 in W (8): the wheel half-shaft
        with wheels (paper), the rotor arm l without (a moment M at the arm is the
        force M/l)."""
        return self.half_shaft if self.has_wheels else self.arm_length

    @property
    def c_t(self) -> float:
        """Thrust coefficient C_T = rho C_p D^4 [N/(rev/s)^2]."""
        return self.air_density * self.rotor_cp * self.rotor_diameter**4

    @property
    def c_q(self) -> float:
        """Torque coefficient C_Q = rho C_q D^5 [N m/(rev/s)^2]."""
        return self.air_density * self.rotor_cq * self.rotor_diameter**5

    @property
    def has_drag(self) -> bool:
        """Whether the config describes any aerodynamic drag (a ``[drag]`` table with a
        coefficient > 0)."""
        return self.drag_rotor > 0.0 or any(c > 0.0 for c in self.drag_body_cda)

    @property
    def has_thrust_axis(self) -> bool:
        """Whether ``[drag] thrust_axis`` is off the IMU's z axis (either component ≠ 0)."""
        return any(a != 0.0 for a in self.drag_thrust_axis)

    def params(self):
        """The JAX parameter pytree (arrays; traced, so sweeps do not recompile)."""
        return VehicleParams.from_config(self)

    def to_toml(self) -> str:
        """Serialise back to the file format (round-trips through ``loads``)."""
        def lst(xs):
            return "[" + ", ".join(repr(x) for x in xs) + "]"

        p = self.pwm
        head = [f"name = {toml_string(self.name)}"]
        if self.sources:
            head.append(f"sources = {toml_string(self.sources)}")
        mass = ["[mass]", f"total = {self.total_mass!r}"]
        if self.has_wheels:
            mass.append(f"wheel = {self.wheel_mass!r}")
        wheel = [] if not self.has_wheels else [
            "[wheel]",
            f"radius = {self.wheel_radius!r}",
            f"spin_inertia = {self.wheel_spin_inertia!r}",
            f"transverse_inertia = {self.wheel_transverse_inertia!r}",
            f"half_shaft = {self.half_shaft!r}",
            f"bearing_damping = {self.bearing_damping!r}",
            "",
        ]
        tilted = self.has_thrust_axis
        drag = [] if not (self.has_drag or tilted) else [
            "[drag]",
            f'rotor = {{ value = {self.drag_rotor!r}, units = "N s/m per rev/s" }}',
            f"body_cda = {lst(self.drag_body_cda)}",
            *([f"thrust_axis = {lst(self.drag_thrust_axis)}"] if tilted else []),
            *([f"sources = {toml_string(self.drag_sources)}"] if self.drag_sources else []),
            "",
        ]
        return "\n".join([
            *head,
            "",
            *mass,
            f"body_inertia = {lst(self.body_inertia)}",
            "",
            "[rotor]",
            f"diameter = {self.rotor_diameter!r}",
            *([f"thrust_coefficient = {self.rotor_cp!r}", f"torque_coefficient = {self.rotor_cq!r}"]
              if self.coefficient_form == "dimensionless" else
              [f'c_t = {{ value = {self.c_t!r}, units = "N/(rev/s)^2" }}',
               f'c_q = {{ value = {self.c_q!r}, units = "N m/(rev/s)^2" }}']),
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
            *wheel,
            "[observer]",
            f"force_gain = {self.force_gain!r}",
            f"moment_gain = {self.moment_gain!r}",
            f"wheel_torque_gain = {self.wheel_torque_gain!r}",
            "",
            *drag,
        ])

    def replace(self, **changes) -> "VehicleConfig":
        """A copy with fields changed, re-validated."""
        new = dataclasses.replace(self, **changes)
        return loads(new.to_toml(), source=self.source)


def from_dict(data: dict[str, Any], source: str = "<dict>") -> VehicleConfig:
    """Validate a parsed vehicle TOML document.

    Args:
        data: the parsed TOML.
        source: where it came from, kept as ``VehicleConfig.source``.

    Returns:
        The ``VehicleConfig`` (physically checked: implausible values warn,
        ``PhysicsWarning``).

    Raises:
        ConfigError: a missing, unknown or invalid key (names it).
    """
    if not isinstance(data, dict):
        raise ConfigError(_fmt("<root>", "a table", data))
    data = dict(data)
    name = data.pop("name", None)
    if name is None:
        raise ConfigError("name: missing key")
    if not isinstance(name, str) or not name:
        raise ConfigError(_fmt("name", "a non-empty string", name))
    sources = data.pop("sources", "")
    if not isinstance(sources, str):
        raise ConfigError(_fmt("sources", "a string (where the numbers come from)", sources))
    v = _check_section("", data, _SCHEMA)
    m, r, w, o, d = v["mass"], v["rotor"], v["wheel"], v["observer"], v["drag"]
    d = d if d is not None else {"rotor": 0.0, "body_cda": (0.0, 0.0, 0.0), "thrust_axis": (0.0, 0.0), "sources": ""}
    has_wheels = w is not None
    if has_wheels and m["wheel"] is None:
        raise ConfigError("mass.wheel: missing key (required with a [wheel] section)")
    if not has_wheels and m["wheel"] is not None:
        raise ConfigError("mass.wheel: given without a [wheel] section (remove it, or describe the wheels)")
    form = "dimensionless"
    for dimless, direct, p in (("thrust_coefficient", "c_t", 4), ("torque_coefficient", "c_q", 5)):
        if (r[dimless] is None) == (r[direct] is None):
            raise ConfigError(f"rotor.{dimless}: give exactly one of rotor.{dimless} (dimensionless) "
                              f"or rotor.{direct} = {{ value = ..., units = ... }}")
        if r[direct] is not None:
            # stored dimensionless: C = C_direct / (rho D^p); c_t/c_q give back the value
            r[dimless] = r[direct] / (r["air_density"] * r["diameter"] ** p)
            form = "direct"
    if form == "direct":
        form = "N/(rev/s)^2"
    n = len(r["azimuth_deg"])
    if n < 1:
        raise ConfigError(_fmt("rotor.azimuth_deg", "at least one rotor", r["azimuth_deg"]))
    for key in ("layer", "spin"):
        if len(r[key]) != n:
            raise ConfigError(_fmt(f"rotor.{key}", f"{n} entries (one per rotor, like rotor.azimuth_deg)", r[key]))
    if not has_wheels:
        m["wheel"] = 0.0
        w = {"radius": 0.0, "spin_inertia": 0.0, "transverse_inertia": 0.0, "half_shaft": 0.0,
             "bearing_damping": 0.0}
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
        source=source, has_wheels=has_wheels, coefficient_form=form, sources=sources,
        drag_rotor=d["rotor"], drag_body_cda=tuple(d["body_cda"]), drag_sources=d["sources"],
        drag_thrust_axis=tuple(d["thrust_axis"]),
    ))


BUILTIN = ("rollocopter", "crazyflie21", "px4_450")


def builtin_path(name: str):
    """The shipped config ``data/vehicles/NAME.toml``.

    Args:
        name: one of ``BUILTIN``.

    Returns:
        The package resource.

    Raises:
        ConfigError: no built-in config of that name.
    """
    f = importlib.resources.files("cio_jax._data").joinpath(f"vehicles/{name}.toml")
    if not f.is_file():
        raise ConfigError(f"vehicle {name!r}: not a file and not a built-in config (built-in: {', '.join(BUILTIN)})")
    return f


def loads(text: str, source: str = "<string>") -> VehicleConfig:
    """Parse vehicle config TOML text.

    Args:
        text: the TOML.
        source: where it came from, named in errors and kept as ``source``.

    Returns:
        The ``VehicleConfig``.

    Raises:
        ConfigError: not TOML, or an invalid key (names it).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    return from_dict(data, source=source)


def load(path: str | Path | None = None) -> VehicleConfig:
    """Load a vehicle config.

    Args:
        path: a TOML file, a built-in name (``crazyflie21``, ``px4_450``,
            ``rollocopter``), or None for the built-in Rollocopter (paper Table 1).

    Returns:
        The ``VehicleConfig``.

    Raises:
        ConfigError: no such file or built-in config, not UTF-8 TOML, or an invalid key.
    """
    if path is None:
        path = "rollocopter"
    p = Path(path)
    if not p.is_file() and isinstance(path, str) and "/" not in path and not path.endswith(".toml"):
        return loads(builtin_path(path).read_text(), source=f"<built-in {path}.toml>")
    if not p.is_file():
        raise ConfigError(f"{str(p)}: no such vehicle config file")
    return loads(read_text(p, "vehicle config"), source=str(p))


def default() -> VehicleConfig:
    """The built-in Rollocopter (paper Table 1).

    Returns:
        The ``VehicleConfig``.
    """
    return load(None)
