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

``log_inputs`` returns the estimator inputs plus a plain-language account of the
choice (``TermChoice``); ``check_rotor_count`` turns a log/vehicle mismatch into one
clear error instead of a shape error deep inside JAX.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import SchemaError
from cio_jax.observers._run import EstimatorInputs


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
        raise SchemaError(f"{what}: the log has {n} rotor column(s) but the vehicle {cfg.name!r} ({vehicle_src}) "
                          f"has {cfg.n_rotors} rotors; give --vehicle with a {n}-rotor config "
                          f"(built-in: crazyflie21, px4_450; or your own file, docs/vehicle.md)")


def pwm_thrust(cfg, pwm: np.ndarray) -> np.ndarray:
    """Per-rotor thrust [N] from PWM with the vehicle's map, 0 below ``pwm_min`` (PX4
    writes PWM_DISARMED, e.g. 900 us, when disarmed) and clipped at ``pwm_max``."""
    p = cfg.pwm
    x = np.clip(pwm, p.pwm_min, p.pwm_max)
    t = np.maximum(p.a * x**2 + p.b * x + p.c, 0.0)
    return np.where(pwm < p.pwm_min, 0.0, t)


def rotor_speeds(log, cfg) -> tuple[np.ndarray | None, str, np.ndarray]:
    """(n (E, T, R) rev/s or None, source, valid (E, T)): speeds as logged, or the
    speeds equivalent to the PWM thrust (n = sqrt(T / C_T)); NaN samples (a stream
    that did not cover the log) are zero and invalid."""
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


def choose_terms(log, cfg, rotor_src: str, requested: tuple[str, ...] | None = None) -> tuple[tuple, dict]:
    reasons: dict[str, str] = {}
    has_enc = log.encoder_counts is not None
    if rotor_src == "none":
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
    else:
        reasons["wheel"] = "used (encoders)"
    avail = tuple(t for t in ("force", "moment", "wheel") if reasons[t].startswith("used"))
    if requested is None:
        return avail, reasons
    missing = [t for t in requested if t not in avail]
    if missing:
        raise SchemaError(f"--terms: {missing[0]!r} cannot run on this log ({reasons[missing[0]]})")
    for t in avail:
        if t not in requested:
            reasons[t] = "left out (--terms)"
    return tuple(requested), reasons


def log_inputs(log, cfg, vehicle_src: str = "vehicle", dtype=None,
               requested_terms: tuple[str, ...] | None = None) -> tuple[EstimatorInputs, TermChoice]:
    """Estimator inputs built from whatever the log holds (see the module doc).

    Vehicles without wheels always run the flying observers (mode 0): the log's mode
    (1 = on the ground) gates the detector instead (``cio_jax.detection._mode``)."""
    check_rotor_count(log, cfg, vehicle_src)
    dtype = dtype or jnp.result_type(float)
    E, T = log.n_episodes, log.n_steps
    n, src, valid = rotor_speeds(log, cfg)
    terms, reasons = choose_terms(log, cfg, src, requested_terms)
    accel = np.asarray(log.accel, np.float64)
    if n is None:
        # thrust along body z taken equal to m a_z: the z residual vanishes, x-y remain
        per = np.maximum(cfg.total_mass * accel[..., 2], 0.0) / (cfg.c_t * cfg.n_rotors)
        n = np.broadcast_to(np.sqrt(per)[..., None], (E, T, cfg.n_rotors)).copy()
    if log.encoder_counts is not None:
        counts, cpr = np.asarray(log.encoder_counts), log.counts_per_rev
    else:
        counts, cpr = np.zeros((E, T, 2), np.int64), 1
    mode = np.asarray(log.mode) if cfg.has_wheels else np.zeros((E, T), np.int32)
    inputs = EstimatorInputs(jnp.asarray(accel, dtype), jnp.asarray(log.gyro, dtype), jnp.asarray(counts),
                             jnp.asarray(cpr, dtype), jnp.asarray(n, dtype), jnp.asarray(mode, jnp.int32))
    return inputs, TermChoice(terms, reasons, src, src == "none", valid)
