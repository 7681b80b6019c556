"""Physical consistency of a vehicle config, checked when it is loaded.

``model.config`` checks each key on its own (type, sign, finiteness); this module
checks what only the whole config can tell, so that a config ``cio vehicle`` accepts
never breaks later (MuJoCo, the estimators, the log writer):

* the name is printable text (no control characters; quotes and backslashes are
  fine: ``toml_string`` / ``xml_attr`` escape them on every write);
* every length, mass, speed and inertia lies in a physical range (a 1e100 m rotor
  overflows C_T = rho C_p D^4 to inf);
* the body's principal inertias obey the triangle inequality (I_a + I_b >= I_c);
* derived quantities (C_T, C_Q, hover speed, maximum thrust) are finite and > 0;
* a vehicle whose maximum thrust (all rotors at ``rotor.max_speed``) cannot lift
  its weight gets a ``PhysicsWarning`` (legal for a rolling-only robot, but rarely
  meant).

``check(cfg)`` raises ``ConfigError`` naming the key; ``warnings_for(cfg)`` returns
the warnings' texts (the loader emits them with ``warnings.warn``).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from xml.sax.saxutils import quoteattr

from cio_jax.errors import ConfigError

from cio_jax.geometry import GRAVITY

# Plausible ranges (inclusive).  Far beyond any flying or rolling robot, still far
# from float overflow in the derived quantities.
_RANGES = {
    "mass.total": ("total_mass", 1e-4, 1e5, "kg"),
    "mass.wheel": ("wheel_mass", 0.0, 1e4, "kg"),   # 0 / absent: a vehicle without wheels
    "rotor.diameter": ("rotor_diameter", 1e-3, 50.0, "m"),
    "rotor.arm_length": ("arm_length", 1e-3, 100.0, "m"),
    "rotor.layer_offset": ("layer_offset", 0.0, 100.0, "m"),
    "rotor.max_speed": ("max_rotor_speed", 1e-2, 1e5, "rev/s"),
    "rotor.motor_time_constant": ("motor_time_constant", 1e-6, 100.0, "s"),
    "rotor.air_density": ("air_density", 1e-3, 100.0, "kg/m^3"),
    "rotor.thrust_coefficient": ("rotor_cp", 1e-8, 10.0, "1"),
    "rotor.torque_coefficient": ("rotor_cq", 1e-9, 10.0, "1"),
    "wheel.radius": ("wheel_radius", 0.0, 100.0, "m"),
    "wheel.half_shaft": ("half_shaft", 0.0, 100.0, "m"),
    "wheel.spin_inertia": ("wheel_spin_inertia", 0.0, 1e6, "kg m^2"),
    "wheel.transverse_inertia": ("wheel_transverse_inertia", 0.0, 1e6, "kg m^2"),
    "wheel.bearing_damping": ("bearing_damping", 0.0, 1e6, "N m s/rad"),
    "observer.force_gain": ("force_gain", 1e-6, 1e6, "1/s"),
    "observer.moment_gain": ("moment_gain", 1e-6, 1e6, "1/s"),
    "observer.wheel_torque_gain": ("wheel_torque_gain", 1e-6, 1e6, "1/s"),
}


class PhysicsWarning(UserWarning):
    """A config that is legal but probably not what was meant (e.g. cannot lift off)."""


def toml_string(s: str) -> str:
    """``s`` as a TOML basic string (quotes, backslashes and control characters escaped)."""
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def xml_attr(s: str) -> str:
    """``s`` quoted for an XML attribute value (MJCF)."""
    return quoteattr(s)


def _get(cfg, attr):
    return getattr(cfg, attr, None)


def check(cfg) -> None:
    """Raise ``ConfigError`` naming the key if ``cfg`` is not physically consistent."""
    name = cfg.name
    bad = [c for c in name if ord(c) < 0x20 or ord(c) == 0x7F]
    if bad:
        raise ConfigError(f"name: expected printable text, got {name!r} (control character {bad[0]!r})")
    if len(name) > 200:
        raise ConfigError(f"name: expected at most 200 characters, got {len(name)}")
    for key, (attr, lo, hi, unit) in _RANGES.items():
        v = _get(cfg, attr)
        if v is None:  # a key this version of the config does not have (e.g. no wheels)
            continue
        if not (lo <= v <= hi):
            raise ConfigError(f"{key}: expected {lo:g} <= value <= {hi:g} {unit} (a physical vehicle), got {v!r}")
    I = tuple(cfg.body_inertia)
    for k in range(3):
        a, b, c = I[(k + 1) % 3], I[(k + 2) % 3], I[k]
        if c > (a + b) * (1 + 1e-9):
            axes = "xyz"
            raise ConfigError(
                f"mass.body_inertia: I_{axes[k]}{axes[k]} = {c!r} exceeds I_{axes[(k + 1) % 3] * 2} + "
                f"I_{axes[(k + 2) % 3] * 2} = {a + b!r}; principal inertias of a real body obey the triangle "
                f"inequality (no mass distribution gives {list(I)})")
    if any(v > 1e6 for v in I):
        raise ConfigError(f"mass.body_inertia: expected values <= 1e6 kg m^2, got {list(I)}")
    derived = {"C_T = rho C_p D^4 (rotor.diameter, rotor.thrust_coefficient)": _get(cfg, "c_t"),
               "C_Q = rho C_q D^5 (rotor.diameter, rotor.torque_coefficient)": _get(cfg, "c_q")}
    for what, v in derived.items():
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{what}: derived value {v!r} is not a finite number > 0")
    n = cfg.n_rotors
    if n > 64:
        raise ConfigError(f"rotor.azimuth_deg: expected at most 64 rotors, got {n}")
    tmax = cfg.c_t * cfg.max_rotor_speed ** 2 * n
    if not math.isfinite(tmax):
        raise ConfigError(f"rotor.max_speed: maximum thrust C_T n_max^2 x {n} = {tmax!r} N is not finite")


def thrust_to_weight(cfg) -> float:
    """Maximum total thrust (all rotors at ``max_speed``, axes vertical) over weight.

    Args:
        cfg: the ``VehicleConfig``.

    Returns:
        The ratio (below 1: the vehicle cannot lift off).
    """
    return cfg.c_t * cfg.max_rotor_speed ** 2 * cfg.n_rotors / (cfg.total_mass * GRAVITY)


def warnings_for(cfg) -> list[str]:
    out = []
    tw = thrust_to_weight(cfg)
    if tw < 1.0:
        out.append(f"{cfg.source}: vehicle {cfg.name!r} cannot lift its weight: maximum thrust "
                   f"{cfg.c_t * cfg.max_rotor_speed ** 2 * cfg.n_rotors:.3g} N (rotor.max_speed = "
                   f"{cfg.max_rotor_speed:g} rev/s) < weight {cfg.total_mass * GRAVITY:.3g} N "
                   f"(thrust-to-weight {tw:.2f})")
    return out


def validate(cfg, warn: bool = True):
    """``check(cfg)``, then emit ``warnings_for(cfg)`` as ``PhysicsWarning``s; returns cfg."""
    check(cfg)
    if warn:
        for w in warnings_for(cfg):
            warnings.warn(w, PhysicsWarning, stacklevel=3)
    return cfg


def read_text(path, what: str = "file") -> str:
    """A UTF-8 text file's contents (a BOM is dropped).

    Args:
        path: the file.
        what: what the file is, named in errors ("vehicle config", "CSV file").

    Returns:
        The text.

    Raises:
        ConfigError: a binary file or not UTF-8 (e.g. Latin-1), naming the file and
            the first bad byte's line.
    """
    data = Path(path).read_bytes()
    if b"\x00" in data[:8192]:
        raise ConfigError(f"{path}: a binary file, expected a UTF-8 text {what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} on line {line}); "
                          f"save the {what} as UTF-8") from None
