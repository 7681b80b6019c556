"""Detection from what the log holds: which terms of W (8) can run, and their inputs.

A log from an ordinary multirotor has an IMU and, usually, motor outputs (PWM or
speeds); it has no wheel encoders.  The observers need:

* force (5a): m_t a - f_in.  With rotor speeds or PWM, f_in = C_T sum n_i^2 e_z.
  Without any rotor data the thrust is unknown, but it acts along body z only, so the
  lateral components m_t a_xy are still an exact force residual: f_in is then taken as
  (0, 0, m_t a_z) and the force observer sees the lateral force alone (stated).
* moment (5b): needs M_in, hence rotor speeds or PWM.  Without wheel encoders the
  wheels (if any) are assumed not to spin relative to the body.
* wheel (5c): needs encoders and a vehicle with wheels.

``--terms`` names (``parse_terms``): ``auto`` (default: every term the log allows; when
the thrust model does not fit the log, the lateral fallback, ``cio_jax.detection._model_check``),
``full`` (every term the log allows, never the fallback), ``lateral`` (the lateral force
alone, rotor data ignored: no thrust map needed), or a comma-separated list of
``force``, ``lateral``, ``moment``, ``wheel``, ``highg`` (``highg``: the high-g rule
| |a| - g | > 2 g over the whole flight, beside W; ``lateral`` replaces ``force`` and
cannot go with ``moment``, which needs the thrust map too).

``log_inputs`` returns the estimator inputs plus a plain-language account of the
choice (``TermChoice``); ``check_rotor_count`` turns a log/vehicle mismatch into one
clear error instead of a shape error deep inside JAX.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from cio_jax.detection._mode import rolling_semantics
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.observers import EstimatorInputs


TERM_NAMES = ("force", "lateral", "moment", "wheel", "highg")
TERM_KEYWORDS = ("auto", "full", "lateral")


@dataclasses.dataclass(frozen=True)
class TermRequest:
    kind: str                        # "auto", "full" or "list"
    terms: tuple[str, ...] = ()      # for "list": subset of TERM_NAMES, in the given order
    text: str = "auto"

    @property
    def lateral(self) -> bool:
        return self.kind == "list" and "lateral" in self.terms

    @property
    def high_g(self) -> bool:
        return self.kind == "list" and "highg" in self.terms

    @property
    def w_terms(self) -> tuple[str, ...] | None:
        """The terms of W asked for (``lateral`` -> force), None for auto/full."""
        if self.kind != "list":
            return None
        return tuple(dict.fromkeys("force" if t == "lateral" else t for t in self.terms if t != "highg"))


def parse_terms(text, field: str = "terms") -> TermRequest:
    """What the detector is asked to use, from its ``terms`` option.

    Args:
        text: ``"auto"``, ``"full"``, ``"lateral"`` or a comma-separated list (or a
            sequence) of force, lateral, moment, wheel, highg (module doc).
        field: the option's name in the error.

    Returns:
        The ``TermRequest``.

    Raises:
        ConfigError: (``field=field``) for an unknown name or a combination that cannot run.
    """
    expected = (f"expected auto, full, lateral or a comma-separated list of {','.join(TERM_NAMES)}")
    if isinstance(text, (tuple, list)):
        text = ",".join(str(t) for t in text)
    if not isinstance(text, str):
        raise ConfigError(f"{expected}, got {text!r}", field=field)
    t = text.strip().lower()
    if t in ("auto", "full"):
        return TermRequest(t, (), text)
    names = tuple(x.strip() for x in t.split(",") if x.strip())
    bad = [x for x in names if x not in TERM_NAMES]
    if bad or not names:
        raise ConfigError(f"{expected}, got {text!r}" + (f" ({bad[0]!r} is not a term)" if bad else ""), field=field)
    if "lateral" in names and "force" in names:
        raise ConfigError("'lateral' is the force term without the thrust map; give force or lateral, not both",
                          field=field)
    if "lateral" in names and "moment" in names:
        raise ConfigError("'lateral' cannot go with 'moment' (the moment term needs the rotor data's "
                          "thrust map, which the lateral force does without)", field=field)
    if names == ("highg",):
        raise ConfigError("'highg' is a rule beside W; name at least one term of W too (e.g. lateral,highg)",
                          field=field)
    return TermRequest("list", tuple(dict.fromkeys(names)), text)


@dataclasses.dataclass(frozen=True)
class TermChoice:
    terms: tuple[str, ...]          # terms of W used ("force", "moment", "wheel")
    reasons: dict[str, str]         # term -> why it is used or left out
    rotor_source: str               # "speed", "pwm" or "none"
    lateral_force_only: bool        # no rotor data: the force residual's z is not observed
    rotor_valid: np.ndarray         # (E, T) bool: rotor data present at the sample

    def describe(self) -> list[str]:
        return [f"{t}: {self.reasons[t]}" for t in ("force", "moment", "wheel")]


def check_rotor_count(log, cfg, vehicle_src: str) -> None:
    """``SchemaError`` if the log's rotor columns do not match the vehicle's rotor count."""
    n = log.n_rotors
    if n is not None and n != cfg.n_rotors:
        what = "/rotor/speed" if log.rotor_speed is not None else "/rotor/pwm"
        raise SchemaError(f"the log has {n} rotor column(s) but the vehicle {cfg.name!r} ({vehicle_src}) "
                          f"has {cfg.n_rotors} rotors; give the vehicle config of a {n}-rotor aircraft "
                          f"(built-in: crazyflie21, px4_450; or your own file, docs/vehicle.md)", field=what)


def pwm_thrust(cfg, pwm: np.ndarray) -> np.ndarray:
    """Per-rotor thrust [N] from PWM with the vehicle's map, 0 below ``pwm_min`` (PX4
    writes PWM_DISARMED, e.g. 900 us, when disarmed) and clipped at ``pwm_max``."""
    p = cfg.pwm
    x = np.clip(pwm, p.pwm_min, p.pwm_max)
    t = np.maximum(p.a * x**2 + p.b * x + p.c, 0.0)
    return np.where(pwm < p.pwm_min, 0.0, t)


def rotor_speeds(log, cfg) -> tuple[np.ndarray | None, str, np.ndarray]:
    """Rotor speeds from the log: as logged, or equivalent to the PWM thrust
    (n = sqrt(T / C_T)); NaN samples (a stream that did not cover the log) are zero
    and invalid.

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig (its PWM map and C_T).

    Returns:
        (n (E, T, R) [rev/s] or None, source "speed"/"pwm"/"none", valid (E, T)).
    """
    E, T = log.n_episodes, log.n_steps
    valid = np.ones((E, T), bool) if log.rotor_valid is None else np.asarray(log.rotor_valid, bool).copy()
    if log.rotor_speed is not None:
        n, src = np.asarray(log.rotor_speed, np.float64), "speed"
    elif log.rotor_pwm is not None:
        n, src = np.sqrt(pwm_thrust(cfg, np.asarray(log.rotor_pwm, np.float64)) / cfg.c_t), "pwm"
    else:
        return None, "none", np.ones((E, T), bool)
    bad = ~np.isfinite(n).all(-1)
    valid &= ~bad
    n = np.where(valid[..., None], np.nan_to_num(n), 0.0)
    return n, src, valid


def choose_terms(log, cfg, rotor_src: str, requested: tuple[str, ...] | None = None,
                 lateral: str | None = None, rolling: bool | None = None) -> tuple[tuple, dict]:
    """(terms, reasons).  ``lateral``: why the force runs on its lateral components
    only although the log has rotor data (the thrust map is not used: no moment term)."""
    reasons: dict[str, str] = {}
    has_enc = log.encoder_counts is not None
    wheels = cfg.has_wheels if rolling is None else rolling
    if lateral is not None and rotor_src != "none":
        reasons["force"] = f"used, lateral components only ({lateral}; thrust taken along body z, equal to m a_z)"
        reasons["moment"] = f"left out: {lateral} (M_in comes from the same thrust map)"
    elif rotor_src == "none":
        reasons["force"] = "used, lateral components only (no rotor speeds or PWM: thrust unknown, along body z)"
        reasons["moment"] = "left out: no rotor speeds or PWM (M_in unknown)"
    else:
        reasons["force"] = f"used (thrust from rotor {'speeds' if rotor_src == 'speed' else 'PWM via [rotor.pwm]'})"
        reasons["moment"] = (f"used (M_in from rotor {'speeds' if rotor_src == 'speed' else 'PWM'})"
                             + ("" if has_enc or not cfg.has_wheels else
                                "; no encoders: wheels assumed not spinning relative to the body"))
    if not cfg.has_wheels:
        reasons["wheel"] = "left out: the vehicle has no wheels"
    elif not has_enc:
        reasons["wheel"] = "left out: the log has no /encoder/counts"
    elif not wheels:
        reasons["wheel"] = "left out: the log's /mode is not a rolling mode (a [wheel] table alone does not make it one)"
    else:
        reasons["wheel"] = "used (encoders)"
    avail = tuple(t for t in ("force", "moment", "wheel") if reasons[t].startswith("used"))
    if requested is None:
        return avail, reasons
    missing = [t for t in requested if t not in avail]
    if missing:
        raise SchemaError(f"{missing[0]!r} cannot run on this log ({reasons[missing[0]]})", field="terms")
    for t in avail:
        if t not in requested:
            reasons[t] = "left out (not in terms)"
    return tuple(requested), reasons


def log_inputs(log, cfg, vehicle_src: str = "vehicle", dtype=None,
               requested_terms: tuple[str, ...] | None = None, *, lateral: str | None = None,
               rolling: bool | None = None) -> tuple[EstimatorInputs, TermChoice]:
    """Estimator inputs built from whatever the log holds (see the module doc).

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig.
        vehicle_src: how the vehicle was chosen (for the errors).
        dtype: float dtype (default JAX's default float).
        requested_terms: the terms of W asked for (None: every term the log allows).
        lateral: a reason to run the force on its lateral components only, rotor
            data ignored (no thrust map); None otherwise.
        rolling: the log's /mode selects the rolling observers (7a-7c) (default:
            ``rolling_semantics(log, cfg)``).  Otherwise the flying observers run
            throughout (mode 0) and the log's mode (1 = on the ground) gates the
            detector instead (``flight_mode``).

    Returns:
        (``EstimatorInputs``, ``TermChoice``: the terms and why each is used or left out).

    Raises:
        SchemaError: the log's rotor columns do not match the vehicle (named by the
            rotor dataset), or a requested term cannot run on it (``field="terms"``).
    """
    check_rotor_count(log, cfg, vehicle_src)
    if rolling is None:
        rolling = rolling_semantics(log, cfg)[0]
    dtype = dtype or jnp.result_type(float)
    E, T = log.n_episodes, log.n_steps
    n, src, valid = rotor_speeds(log, cfg)
    terms, reasons = choose_terms(log, cfg, src, requested_terms, lateral=lateral, rolling=rolling)
    accel = np.asarray(log.accel, np.float64)
    if lateral is not None:
        n, valid = None, np.ones((E, T), bool)   # rotor data not used: nothing to be missing
    if n is None:
        # thrust along body z taken equal to m a_z: the z residual vanishes, x-y remain
        per = np.maximum(cfg.total_mass * accel[..., 2], 0.0) / (cfg.c_t * cfg.n_rotors)
        n = np.broadcast_to(np.sqrt(per)[..., None], (E, T, cfg.n_rotors)).copy()
    if log.encoder_counts is not None:
        counts, cpr = np.asarray(log.encoder_counts), log.counts_per_rev
    else:
        counts, cpr = np.zeros((E, T, 2), np.int64), 1
    mode = np.asarray(log.mode) if rolling else np.zeros((E, T), np.int32)
    inputs = EstimatorInputs(jnp.asarray(accel, dtype), jnp.asarray(log.gyro, dtype), jnp.asarray(counts),
                             jnp.asarray(cpr, dtype), jnp.asarray(n, dtype), jnp.asarray(mode, jnp.int32))
    return inputs, TermChoice(terms, reasons, src, src == "none" or lateral is not None, valid)
