"""Flight mode of a vehicle without wheels, and the detector gate it implies.

A multirotor standing on the ground feels the ground's reaction: m_t a - f_in = N, a
large, steady "external force" that is not a collision.  The detector is therefore
gated off while the vehicle is on the ground, and for a settling time after it leaves
the ground (the observers are first-order filters: the ground reaction they had
converged to decays as exp(-K t); 5/K leaves 0.7 %).

Where the mode comes from (``mode_source``):

* ``"log"``: the log's ``/mode`` was imported from the flight stack (PX4
  ``vehicle_land_detected.landed``; Betaflight's ARM flag) - 1 = on the ground;
* ``"inferred"``: otherwise, from thrust and acceleration, sustained over
  ``window_s`` (a morphological opening, so a brief push is never "landed"):
  with rotor data: on the ground when the rotors carry little
  (thrust < ``low_thrust`` m g and the specific force is about g), or when the
  ground carries much (m a_z - thrust > ``support`` m g) and the body does not turn;
  without rotor data: only a still vehicle (|gyro| and the spread of |a| below the
  floor of spinning propellers) counts as on the ground.

What ``/mode`` means comes from the log (``rolling_semantics``): it selects the rolling
observers (7a-7c) only for a vehicle with wheels whose log carries the wheels'
encoders (``/encoder/counts``), as a Rollocopter log does; nothing is gated then.  A
``[wheel]`` table in the vehicle config alone never does: on a log without encoders
(every PX4, Betaflight or Crazyflie log) ``/mode`` = 1 means on the ground and gates
the detector as above.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from cio_jax.geometry import GRAVITY


@dataclasses.dataclass(frozen=True)
class ModeRules:
    """The thresholds of the flight-mode inference (module doc): windows, thrust fractions of m g, rates, settling."""
    window_s: float = 0.5       # a state must hold this long (opening of the raw mask)
    low_thrust: float = 0.25    # x m g: rotors idle or off
    off_thrust: float = 0.02    # x m g: rotors stopped (below pwm_min), the idle rule when the map does not fit
    support: float = 0.2        # x m g: ground reaction along body z
    max_rate: float = 0.5       # [rad/s] |gyro| while supported
    still_rate: float = 0.05    # [rad/s] without rotor data
    still_accel_std: float = 0.1  # [m/s^2] spread of |a| without rotor data
    settle_gains: float = 5.0   # settling after take-off: settle_gains / min(K_f, K_M) [s] (e^-5 < 1 %)
    touchdown_s: float = 0.25   # the first part of a landed span after flight (half the window: the
                                # means smear the edge), where the high-g rule stays on


@dataclasses.dataclass(frozen=True)
class FlightMode:
    landed: np.ndarray     # (E, T) bool: on the ground
    gate: np.ndarray       # (E, T) bool: the detector may declare events
    source: str            # "log", "inferred", "rolling mode (wheels)"
    detail: str            # how it was decided, one sentence
    landed_fraction: float
    settling: np.ndarray | None = None   # (E, T) bool: off for the settling time after a take-off
    settle_s: float = 0.0
    touchdown: np.ndarray | None = None  # (E, T) bool: the first touchdown_s of each landed span after flight

    def as_dict(self) -> dict:
        return {"source": self.source, "detail": self.detail, "landed_fraction": self.landed_fraction,
                "settle_after_takeoff_s": self.settle_s}


def _opening(x: np.ndarray, w: int) -> np.ndarray:
    """Keep only runs of True at least w samples long (erosion then dilation, along the last axis)."""
    if w <= 1:
        return x
    out = np.zeros_like(x)
    for e in range(x.shape[0]):
        row = x[e].astype(np.int8)
        d = np.diff(np.concatenate([[0], row, [0]]))
        starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
        for a, b in zip(starts, ends):
            if b - a >= w:
                out[e, a:b] = True
    return out


def _moving_mean(x: np.ndarray, w: int) -> np.ndarray:
    """Centred moving mean over w samples along axis 1 of (E, T, k), edges shortened."""
    c = np.cumsum(np.concatenate([np.zeros_like(x[:, :1]), x], axis=1), axis=1)
    T = x.shape[1]
    lo = np.clip(np.arange(T) - w // 2, 0, T)
    hi = np.clip(np.arange(T) - w // 2 + w, 0, T)
    return (c[:, hi] - c[:, lo]) / (hi - lo)[None, :, None]


def _rolling_std(x: np.ndarray, w: int) -> np.ndarray:
    k = np.ones(w) / w
    m = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), -1, x)
    m2 = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), -1, x * x)
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def mode_from_log(log) -> str | None:
    """The source of /mode if an importer took it from the flight stack, else None."""
    try:
        s = json.loads(log.generator_json).get("streams", {}).get("mode")
    except (ValueError, AttributeError):
        return None
    return s.get("source") if isinstance(s, dict) else None


def infer_landed(log, cfg, n: np.ndarray | None, dt: float, rules: ModeRules = ModeRules(),
                 thrust_fits: bool = True) -> tuple[np.ndarray, str]:
    """(landed (E, T), how).  ``thrust_fits=False`` (the thrust model does not fit the
    log, ``_model_check``): the "ground carries much" rule, which compares m a_z with
    the modelled thrust, is dropped; idle rotors, or a still vehicle, count as landed."""
    w = max(1, int(round(rules.window_s / dt)))
    # the rules apply to moving averages over the window (sensor noise and propeller
    # vibration average out; a state must then also hold for the whole window)
    a = _moving_mean(np.asarray(log.accel, np.float64), w)
    raw_a = np.asarray(log.accel, np.float64)
    g = _moving_mean(np.asarray(log.gyro, np.float64), w)
    mg = cfg.total_mass * GRAVITY
    rate = np.linalg.norm(g, axis=-1)
    anorm = np.linalg.norm(a, axis=-1)
    if n is not None:
        thrust = _moving_mean(cfg.c_t * np.sum(n**2, axis=-1)[..., None], w)[..., 0]
        idle = (thrust < rules.low_thrust * mg) & (np.abs(anorm - GRAVITY) < 0.25 * GRAVITY)
        supported = (cfg.total_mass * a[..., 2] - thrust > rules.support * mg) & (rate < rules.max_rate)
        if thrust_fits:
            raw = idle | supported
            how = (f"inferred from thrust and acceleration ({rules.window_s:g} s means): on the ground where thrust < {rules.low_thrust:g} m g "
                   f"with |a| ~ g, or m a_z - thrust > {rules.support:g} m g with |gyro| < {rules.max_rate:g} rad/s, "
                   f"held >= {rules.window_s:g} s")
        else:
            # the map's thrust is no guide to "idle" either (a map 5x too weak reads a hover
            # as idle rotors): only stopped rotors count
            off = (thrust < rules.off_thrust * mg) & (np.abs(anorm - GRAVITY) < 0.25 * GRAVITY)
            still = ((rate < rules.still_rate) & (_rolling_std(np.linalg.norm(raw_a, axis=-1), w) < rules.still_accel_std)
                     & (np.abs(anorm - GRAVITY) < 0.05 * GRAVITY))
            raw = off | still
            how = (f"inferred from stopped rotors or stillness ({rules.window_s:g} s means; the thrust model does not fit, so "
                   f"m a_z - thrust is not used): on the ground where thrust < {rules.off_thrust:g} m g with |a| ~ g, or "
                   f"|gyro| < {rules.still_rate:g} rad/s and std |a| < {rules.still_accel_std:g} m/s^2, held >= {rules.window_s:g} s")
    else:
        still = ((rate < rules.still_rate) & (_rolling_std(np.linalg.norm(raw_a, axis=-1), w) < rules.still_accel_std)
                 & (np.abs(anorm - GRAVITY) < 0.05 * GRAVITY))
        raw = still
        how = (f"inferred from stillness only (no rotor data): on the ground where |gyro| < {rules.still_rate:g} rad/s "
               f"and std |a| < {rules.still_accel_std:g} m/s^2 over {rules.window_s:g} s (a hover this still would "
               "read as landed)")
    return _opening(raw, w), how


def rolling_semantics(log, cfg) -> tuple[bool, str]:
    """Whether the log's /mode is rolling/flying and selects the observers.

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig.

    Returns:
        (True for a wheeled vehicle's log with encoders, why).
    """
    if not cfg.has_wheels:
        return False, "the vehicle has no wheels: /mode = 1 means on the ground"
    if log.encoder_counts is None:
        return False, ("the vehicle config has a [wheel] table but the log has no /encoder/counts: /mode = 1 "
                       "read as on the ground (a multirotor), not rolling")
    return True, "the vehicle has wheels and the log their encoders: /mode is rolling/flying and selects the observers"


def flight_mode(log, cfg, n: np.ndarray | None, dt: float, rules: ModeRules = ModeRules(),
                rolling: bool | None = None, thrust_fits: bool = True) -> FlightMode:
    """On the ground or flying, per sample, and where the detector may declare events.

    Args:
        log: the FlightLog.
        cfg: the VehicleConfig.
        n: rotor speeds (E, T, R) [rev/s] as the thrust map gives them, or None.
        dt: sample time [s].
        rules: the thresholds of the inference (``ModeRules``).
        rolling: the log's /mode selects the rolling observers (default:
            ``rolling_semantics``); then nothing is gated.
        thrust_fits: False when the thrust model does not fit the log (the thrust
            rules are then not used to infer the ground).

    Returns:
        ``FlightMode``: landed and gate (E, T), how they were decided, the settling and
        touchdown spans.
    """
    E, T = log.n_episodes, log.n_steps
    roll, why = rolling_semantics(log, cfg)
    if rolling is None:
        rolling = roll
    if rolling:
        return FlightMode(np.zeros((E, T), bool), np.ones((E, T), bool), "rolling mode (wheels)",
                          why + "; nothing gated", 0.0)
    src = mode_from_log(log)
    inferred, how = infer_landed(log, cfg, n, dt, rules, thrust_fits)
    if src is not None:
        landed = np.asarray(log.mode) == 1
        if log.mode_valid is not None:
            mv = np.asarray(log.mode_valid, bool)
            landed = np.where(mv, landed, inferred)
            detail = f"from the log ({src}); where it does not reach, {how}"
        else:
            detail = f"from the log ({src})"
        source = "log"
    else:
        landed, detail, source = inferred, how, "inferred"
    if cfg.has_wheels:
        detail = why + "; " + detail
    k = min(cfg.force_gain, cfg.moment_gain)
    settle = int(np.ceil(rules.settle_gains / k / dt))
    settling = np.zeros((E, T), bool)
    for e in range(E):   # settling after each take-off (a landed -> flying edge)
        ends = np.nonzero(landed[e, :-1] & ~landed[e, 1:])[0] + 1
        for i in ends:
            settling[e, i:i + settle] = True
    settling &= ~landed
    gate = ~landed & ~settling
    touchdown = np.zeros((E, T), bool)
    nt = max(1, int(round(rules.touchdown_s / dt)))
    for e in range(E):   # flying -> landed edges
        for i in np.nonzero(~landed[e, :-1] & landed[e, 1:])[0] + 1:
            touchdown[e, i:i + nt] = True
    touchdown &= landed
    detail += (f"; W off on the ground and for {settle * dt:.2f} s after each take-off (5/K settling: the observers "
               "forget the ground reaction)")
    return FlightMode(landed, gate, source, detail, float(landed.mean()), settling, settle * dt, touchdown)
