"""Does the thrust model fit the log?  The check behind the detector's fallback.

The force (5a) and moment (5b) terms of W (8) subtract the modelled rotor wrench
f_in = C_T sum n_i^2 e_z, M_in from rotor speeds, or from PWM through the vehicle's
``[rotor.pwm]`` map.  When that model does not fit the vehicle that flew (a guessed
airframe, PWM logged at 10 Hz, motors that are not the config's), the misfit is a
large, steady "external force" in flight: the threshold rises with it
(``_threshold``: 3 x the noise floor) and hides real impacts, or the detector fires on
manoeuvres.  Two numbers show it, each as a fraction of the weight m g:

* the noise floor of sqrt(W) (``_threshold.noise_floor``: quiet flying windows);
* the hover thrust residual: the median over flying samples of m a_z - C_T sum n_i^2,
  the body-z force the model leaves unexplained (0 when the map fits: in flight the
  specific force along body z is the thrust over the mass).  Flying samples: off the
  ground by the log's /mode where the flight stack wrote it, else every sample whose
  modelled thrust is above 0.25 m g (rotors not idle; an inferred mode is no guide
  here: it compares m a_z with the same thrust model).

And the rotor data's own rate: PWM logged at 10 Hz (PX4's default ``actuator_outputs``
rate on some setups) holds the thrust for 0.1 s, as long as the observers' time
constant, so every take-off, landing or manoeuvre leaves a transient thrust error.

``ModelCheckRule``: the thrust model is taken not to fit when the floor exceeds
``floor_fraction`` (0.25) of m g, the residual's magnitude exceeds
``residual_fraction`` (0.25) of m g, or the rotor data update slower than
``min_rotor_rate_hz`` (15 Hz).  Logs whose model fits sit far below (synthetic
flights: < 1 %; a Betaflight quad with a fitted map: ~5 %); the misfits seen on real
logs sit far above (44 % to 109 %).  ``cio detect --terms auto`` then falls back to
the terms that do not need the thrust map (the lateral force and the high-g rule).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from cio_jax.detection._mode import ModeRules
from cio_jax.geometry import GRAVITY


@dataclasses.dataclass(frozen=True)
class ModelCheckRule:
    floor_fraction: float = 0.25
    residual_fraction: float = 0.25
    min_rotor_rate_hz: float = 15.0
    min_samples: int = 20
    min_running_s: float = 1.0     # rotors running this long with no flying sample: the map is too weak


@dataclasses.dataclass(frozen=True)
class ThrustCheck:
    checked: bool                  # False: no rotor data, or no flying samples
    fits: bool | None              # None when not checked
    floor_N: float | None
    floor_fraction: float | None   # floor / (m g)
    residual_N: float | None       # median of m a_z - thrust over flying samples
    residual_fraction: float | None
    n_samples: int
    detail: str                    # one sentence
    rotor_rate_hz: float | None = None   # how often the rotor data change (None: unknown)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def rotor_rate_hz(log) -> float | None:
    """How often the log's rotor data are updated [Hz]: the importer's figure for the
    stream where it gave one, else from the samples where the values change (None
    when they hardly change)."""
    name = "rotor_speed" if log.rotor_speed is not None else "rotor_pwm" if log.rotor_pwm is not None else None
    if name is None:
        return None
    try:
        s = json.loads(log.generator_json or "{}").get("streams", {}).get(name)
    except ValueError:
        s = None
    if isinstance(s, dict) and isinstance(s.get("median_rate_hz"), (int, float)):
        return float(s["median_rate_hz"])
    x = np.asarray(getattr(log, name), np.float64)
    t = np.asarray(log.time, np.float64)
    gaps = []
    for e in range(x.shape[0]):
        ch = np.nonzero(np.any(np.diff(x[e], axis=0) != 0, axis=-1))[0] + 1
        if len(ch) >= 10:
            gaps.append(np.diff(t[e, ch]))
    if not gaps:
        return None
    return float(1.0 / np.median(np.concatenate(gaps)))


def flying_samples(log, cfg, n, mode, valid) -> np.ndarray:
    """The samples the thrust-model check uses (module doc): off the ground by the
    log's mode, else modelled thrust above the idle level.

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig.
        n: rotor speeds (E, T, R) [rev/s].
        mode: the ``FlightMode``.
        valid: (E, T) rotor data present.

    Returns:
        (E, T) bool.
    """
    if mode.source == "log":
        return mode.gate & valid
    thrust = cfg.c_t * np.sum(np.asarray(n, np.float64) ** 2, axis=-1)
    return valid & (thrust > ModeRules().low_thrust * cfg.total_mass * GRAVITY)


def _low_thrust() -> float:
    """``_mode.ModeRules.low_thrust``: the flying rule's fraction of m g."""
    return ModeRules().low_thrust


def check_thrust_model(log, cfg, n: np.ndarray | None, flying: np.ndarray, floor: float | None,
                       rule: ModelCheckRule = ModelCheckRule(), valid: np.ndarray | None = None) -> ThrustCheck:
    """Does the vehicle's thrust map fit the log?

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig.
        n: rotor speeds (E, T, R) [rev/s], as the observers use them, or None (no
            rotor data: not checked).
        flying: (E, T) the samples to check over (``flying_samples``).
        floor: the noise floor of sqrt(W) [N] (``auto_threshold``), or None.
        rule: the limits (``ModelCheckRule``).
        valid: (E, T) rotor data present (None: all).

    Returns:
        ``ThrustCheck``: whether it fits, the floor and hover-residual fractions of
        m g, the rotor data's rate, and one sentence saying why.
    """
    mg = cfg.total_mass * GRAVITY
    ff = None if floor is None else floor / mg
    if n is None:
        return ThrustCheck(False, None, floor, ff, None, None, 0,
                           "not checked: no rotor data used (the force term uses the lateral components only)")
    rate = rotor_rate_hz(log)
    sel = np.asarray(flying, bool)
    k = int(sel.sum())
    thrust = cfg.c_t * np.sum(np.asarray(n, np.float64) ** 2, axis=-1)
    if k < rule.min_samples and valid is not None:
        # no sample where the map's thrust says "flying": a map far too weak reads a whole
        # flight as idle rotors; rotors that run (every one turning) for a while say so
        nn = np.asarray(n, np.float64)
        running = np.all(nn > 0, axis=-1) & np.asarray(valid, bool)
        t = np.asarray(log.time, np.float64)
        dt = float(np.median(np.diff(t[0]))) if t.shape[-1] > 1 else 0.0
        run_s = float(running.sum()) * dt
        if running.sum() >= rule.min_samples and run_s >= rule.min_running_s:
            top = float(np.max(thrust[running])) / mg
            res = float(np.median(cfg.total_mass * np.asarray(log.accel, np.float64)[..., 2][running] - thrust[running]))
            return ThrustCheck(True, False, floor, ff, res, res / mg, int(running.sum()),
                               f"the thrust model does not fit this log: the rotors run for {run_s:.3g} s but the "
                               f"map's thrust never reaches {100 * _low_thrust():.0f} % of m g (at most "
                               f"{100 * top:.1f} %; m a_z - thrust {100 * res / mg:+.0f} % of m g there), so no sample "
                               "reads as flying: the [rotor.pwm]/C_T map is too weak for this aircraft (or the "
                               "vehicle never left the ground)", rate)
    if k < rule.min_samples:
        return ThrustCheck(False, None, floor, ff, None, None, k, "not checked: no flying samples", rate)
    res = float(np.median(cfg.total_mass * np.asarray(log.accel, np.float64)[..., 2][sel] - thrust[sel]))
    rf = res / mg
    bad = []
    if ff is not None and ff > rule.floor_fraction:
        bad.append(f"noise floor {floor:.3g} N = {100 * ff:.0f} % of m g (> {100 * rule.floor_fraction:.0f} %)")
    if abs(rf) > rule.residual_fraction:
        bad.append(f"hover thrust residual m a_z - thrust {res:+.3g} N = {100 * rf:+.0f} % of m g "
                   f"(beyond +-{100 * rule.residual_fraction:.0f} %)")
    if rate is not None and rate < rule.min_rotor_rate_hz:
        bad.append(f"rotor data at {rate:.3g} Hz (< {rule.min_rotor_rate_hz:g} Hz: the thrust is held between "
                   "samples, so every manoeuvre leaves a thrust error)")
    fl = "n/a" if ff is None else f"{100 * ff:.1f} %"
    if bad:
        return ThrustCheck(True, False, floor, ff, res, rf, k,
                           "the thrust model does not fit this log: " + "; ".join(bad)
                           + " (vehicle mass or [rotor.pwm]/C_T map wrong for this aircraft, or rotor data too slow)",
                           rate)
    rt = "" if rate is None else f", rotor data at {rate:.3g} Hz"
    return ThrustCheck(True, True, floor, ff, res, rf, k,
                       f"the thrust model fits: noise floor {fl} of m g, hover thrust residual {100 * rf:+.1f} % of m g"
                       f"{rt} (limits {100 * rule.floor_fraction:.0f} %, +-{100 * rule.residual_fraction:.0f} %, "
                       f">= {rule.min_rotor_rate_hz:g} Hz)", rate)
