"""Baseline crash detectors: the simple rules flight stacks ship, from their documentation.

Each takes the log's arrays (E, T, ...) in our units and frames (body FLU, specific
force in m/s^2, rates in rad/s) and returns ``BaselineEvents`` (in_event, onset (E, T)
bool) that ``cio_jax.detection.score`` scores like our detector.  Where a rule needs
a quantity the log may not hold, the substitute is stated.

* ``high_g`` - ArduPilot Plane's ``CRASH_ACC_THRESH``: an impact is declared when the
  deceleration along body x exceeds the threshold (ArduPilot docs: "X-Axis
  deceleration threshold to notify the crash detector that there was a possible
  impact", 10..127 m/s^2).  ``axis="norm"`` applies the same threshold to
  | |a| - g |, the common "high-g" form for multirotors that crash in any direction.
  Default threshold 2 g (19.6 m/s^2).
* ``betaflight_crash`` - Betaflight's crash detection (``crash_recovery``; pid.c): on
  roll or pitch, |d gyro/dt| > ``crash_dthreshold`` (50, Betaflight multiplies it by
  1000: 50 000 deg/s^2), |rate error| > ``crash_gthreshold`` (400 deg/s) and
  |setpoint| < ``crash_setpoint_threshold`` (350 deg/s).  Without the pilot's
  setpoint in our schema, the setpoint is taken as 0 (hover): the rate error is the
  gyro rate.  The D term's derivative is taken on the gyro low-passed at
  ``dterm_lpf_hz`` (Betaflight's default D-term filter is ~100 Hz).
* ``arducopter_crash_check`` - ArduCopter's crash check (crash_check.cpp): armed, not
  landed, the attitude error above ``CRASH_CHECK_ANGLE_DEVIATION_DEG`` = 30 deg and the
  earth-frame acceleration (gravity removed, filtered) below ``CRASH_CHECK_ACCEL_MAX``
  = 3 m/s^2, continuously for ``CRASH_CHECK_TRIGGER_SEC`` = 2 s.  Without the
  controller's target, the attitude error is the tilt from level (a hover target);
  the tilt comes from the log's attitude, else from the specific force's direction.
* ``crazyflie_supervisor`` - the Crazyflie's supervisor (crazyflie-firmware
  src/modules/src/supervisor.c, as we read it): tumbled when the body-z specific
  force is below 0.5 g (tilted > 60 deg at rest) for 1 s, or below -0.2 g (upside
  down) for 0.1 s; free fall when every axis reads below 0.1 g for ``free_fall_s``.

Real flight stacks add arming, flight-mode and landed conditions; ``gate`` (E, T) bool
(True: the rule may fire) carries ours (on the ground -> off).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cio_jax.detection._log import log_sample_time
from cio_jax.detection._score import score
from cio_jax.geometry import GRAVITY

DEG = np.pi / 180.0


@dataclasses.dataclass(frozen=True)
class BaselineEvents:
    """A baseline detector's events: its name, the rule in words, in-event and onset flags (E, T)."""
    name: str
    rule: str
    in_event: np.ndarray   # (E, T) bool
    onset: np.ndarray      # (E, T) bool

    @property
    def f_hat(self):       # for cio_jax.detection.score (no force estimate: zeros)
        return np.zeros(self.in_event.shape + (3,))

    @property
    def m_hat(self):
        return np.zeros(self.in_event.shape + (3,))


def _edges(x: np.ndarray) -> np.ndarray:
    prev = np.concatenate([np.zeros_like(x[:, :1]), x[:, :-1]], axis=1)
    return x & ~prev


def _held(cond: np.ndarray, n: int) -> np.ndarray:
    """True where ``cond`` has held for the last n samples (inclusive)."""
    if n <= 1:
        return cond
    c = np.cumsum(np.concatenate([np.zeros_like(cond[:, :1], dtype=np.int64), (~cond).astype(np.int64)], axis=1),
                  axis=1)
    T = cond.shape[1]
    k = np.arange(T)
    lo = np.clip(k + 1 - n, 0, T)
    return cond & ((c[:, k + 1] - c[:, lo]) == 0) & (k + 1 >= n)


def _lowpass(x: np.ndarray, dt: float, hz: float) -> np.ndarray:
    a = np.exp(-2 * np.pi * hz * dt)
    y = np.empty_like(x)
    y[:, 0] = x[:, 0]
    for k in range(1, x.shape[1]):
        y[:, k] = a * y[:, k - 1] + (1 - a) * x[:, k]
    return y


def _latch(trigger: np.ndarray, hold: int) -> np.ndarray:
    """Events: a trigger starts one that lasts ``hold`` samples after the last trigger."""
    if hold <= 1:
        return trigger
    T = trigger.shape[1]
    idx = np.broadcast_to(np.arange(T), trigger.shape)
    last = np.maximum.accumulate(np.where(trigger, idx, -10 * T), axis=1)
    return (idx - last) < hold


def _gated(name, rule, cond, gate):
    ine = cond if gate is None else cond & np.asarray(gate, bool)
    return BaselineEvents(name, rule, ine, _edges(ine))


def high_g(accel, dt, *, threshold=2.0 * GRAVITY, axis="norm", hold_s=0.1, gate=None) -> BaselineEvents:
    """The high-g rule (module doc): | |a| - g | (or one axis) above a threshold, held.

    Args:
        accel: specific force (E, T, 3) [m/s^2].
        dt: sample time [s].
        threshold: [m/s^2] (default 2 g).
        axis: ``"norm"`` (| |a| - g |) or ``"x"`` (the deceleration along body x).
        hold_s: each trigger holds the event this long [s].
        gate: (E, T) bool, where the rule may fire (None: everywhere).

    Returns:
        ``BaselineEvents``.
    """
    a = np.asarray(accel, np.float64)
    if axis == "x":
        x = -a[..., 0]
        rule = f"deceleration along body x > {threshold:g} m/s^2 (ArduPilot Plane CRASH_ACC_THRESH)"
    elif axis == "norm":
        x = np.abs(np.linalg.norm(a, axis=-1) - GRAVITY)
        rule = f"| |a| - g | > {threshold:g} m/s^2 (high-g)"
    else:
        raise ValueError(f"high_g: axis: expected 'x' or 'norm', got {axis!r}")
    trig = x > threshold
    return _gated("high_g", rule, _latch(trig, max(1, int(round(hold_s / dt)))), gate)


def betaflight_crash(gyro, dt, *, gthreshold_dps=400.0, dthreshold=50.0, setpoint=None,
                     setpoint_threshold_dps=350.0, dterm_lpf_hz=100.0, crash_time_s=0.5, gate=None) -> BaselineEvents:
    """Betaflight's crash detection (module doc).

    Args:
        gyro: body rates (E, T, 3) [rad/s].
        dt: sample time [s].
        gthreshold_dps: rate-error threshold [deg/s].
        dthreshold: D-term threshold (x 1000 deg/s^2).
        setpoint: the pilot's rate setpoint (E, T, 3) [rad/s] (None: 0, hover).
        setpoint_threshold_dps: the setpoint must stay below this [deg/s].
        dterm_lpf_hz: low-pass of the gyro before the derivative [Hz].
        crash_time_s: each trigger holds the event this long [s].
        gate: (E, T) bool, where the rule may fire.

    Returns:
        ``BaselineEvents``.
    """
    g = np.asarray(gyro, np.float64)[..., :2] / DEG                          # roll, pitch [deg/s]
    sp = np.zeros_like(g) if setpoint is None else np.asarray(setpoint, np.float64)[..., :2] / DEG
    gf = _lowpass(g, dt, dterm_lpf_hz)
    d = np.concatenate([np.zeros_like(gf[:, :1]), np.diff(gf, axis=1) / dt], axis=1)   # [deg/s^2]
    err = sp - g
    trig = ((np.abs(d) > dthreshold * 1000.0) & (np.abs(err) > gthreshold_dps)
            & (np.abs(sp) < setpoint_threshold_dps)).any(-1)
    rule = (f"roll/pitch |dgyro/dt| > {dthreshold * 1000:g} deg/s^2 and |rate error| > {gthreshold_dps:g} deg/s with "
            f"|setpoint| < {setpoint_threshold_dps:g} deg/s (Betaflight crash_recovery; setpoint "
            f"{'from the log' if setpoint is not None else 'taken as 0'})")
    return _gated("betaflight_crash", rule, _latch(trig, max(1, int(round(crash_time_s / dt)))), gate)


def _tilt(accel, attitude):
    if attitude is not None:
        q = np.asarray(attitude, np.float64)
        w, x, y, z = (q[..., i] for i in range(4))
        cz = 1.0 - 2.0 * (x * x + y * y)            # body z . world z
        return np.arccos(np.clip(cz, -1.0, 1.0))
    a = np.asarray(accel, np.float64)
    return np.arccos(np.clip(a[..., 2] / np.maximum(np.linalg.norm(a, axis=-1), 1e-9), -1.0, 1.0))


def arducopter_crash_check(accel, dt, *, attitude=None, angle_deg=30.0, accel_max=3.0, trigger_s=2.0,
                           accel_filter_hz=1.0, gate=None) -> BaselineEvents:
    """ArduCopter's crash check (module doc).

    Args:
        accel: specific force (E, T, 3) [m/s^2].
        dt: sample time [s].
        attitude: attitude quaternions (E, T, 4) (None: the tilt from the specific force).
        angle_deg: attitude-error threshold [deg].
        accel_max: earth-frame acceleration below this [m/s^2].
        trigger_s: both held this long [s].
        accel_filter_hz: low-pass of the acceleration [Hz].
        gate: (E, T) bool, where the rule may fire.

    Returns:
        ``BaselineEvents``.
    """
    a = np.asarray(accel, np.float64)
    # earth-frame acceleration with gravity removed, magnitude: | |a| - g | to first order
    # for any attitude (|R a| = |a|), low-passed as ArduCopter's land_accel_ef_filter
    acc = _lowpass(np.abs(np.linalg.norm(a, axis=-1) - GRAVITY)[..., None], dt, accel_filter_hz)[..., 0]
    cond = (_tilt(a, attitude) > angle_deg * DEG) & (acc < accel_max)
    held = _held(cond, max(1, int(round(trigger_s / dt))))
    rule = (f"tilt from level > {angle_deg:g} deg and filtered |a - g| < {accel_max:g} m/s^2 for {trigger_s:g} s "
            f"(ArduCopter crash check; tilt from {'the attitude' if attitude is not None else 'the accelerometer'})")
    return _gated("arducopter_crash_check", rule, held & cond, gate)


def crazyflie_supervisor(accel, dt, *, tilt_az_g=0.5, tilt_s=1.0, upside_az_g=-0.2, upside_s=0.1,
                         free_fall_g=0.1, free_fall_s=1.0, gate=None) -> BaselineEvents:
    """The Crazyflie supervisor's tumble and free-fall rules (module doc).

    Args:
        accel: specific force (E, T, 3) [m/s^2].
        dt: sample time [s].
        tilt_az_g: tumbled when body-z specific force is below this [g] ...
        tilt_s: ... for this long [s].
        upside_az_g: upside down below this [g] ...
        upside_s: ... for this long [s].
        free_fall_g: free fall when every axis is below this [g] ...
        free_fall_s: ... for this long [s].
        gate: (E, T) bool, where the rule may fire.

    Returns:
        ``BaselineEvents``.
    """
    a = np.asarray(accel, np.float64) / GRAVITY
    n = lambda s: max(1, int(round(s / dt)))
    tilted = _held(a[..., 2] < tilt_az_g, n(tilt_s))
    upside = _held(a[..., 2] < upside_az_g, n(upside_s))
    fall = _held((np.abs(a) < free_fall_g).all(-1), n(free_fall_s))
    rule = (f"a_z < {tilt_az_g:g} g for {tilt_s:g} s, or a_z < {upside_az_g:g} g for {upside_s:g} s, or all axes "
            f"< {free_fall_g:g} g for {free_fall_s:g} s (Crazyflie supervisor tumble / free fall)")
    return _gated("crazyflie_supervisor", rule, tilted | upside | fall, gate)


BASELINES = ("high_g", "betaflight_crash", "arducopter_crash_check", "crazyflie_supervisor")


def run_baselines(log, gate=None) -> list[BaselineEvents]:
    """Every baseline on a FlightLog: the impact rules gated like ours (off on the
    ground: touchdowns), the tumble and crash-state rules not (a crashed vehicle looks
    landed).

    Args:
        log: the FlightLog (one sample time, as ``cio detect`` requires).
        gate: (E, T) bool, where the impact rules may fire (None: everywhere).

    Returns:
        ``BaselineEvents`` of high_g, betaflight_crash, arducopter_crash_check,
        crazyflie_supervisor, in that order.
    """
    dt = log_sample_time(log)
    # the impact rules are gated like ours (off on the ground: touchdowns); the
    # tumble / crash-state rules are not (a crashed vehicle looks "landed")
    return [
        high_g(log.accel, dt, gate=gate),
        betaflight_crash(log.gyro, dt, gate=gate),
        arducopter_crash_check(log.accel, dt, attitude=log.attitude if log.attitude_valid is None else None),
        crazyflie_supervisor(log.accel, dt),
    ]


def summarize(ev: BaselineEvents, dt: float, truth=None, t0=None) -> dict:
    """A baseline's events and, with truth, the same metrics as our detector.

    Args:
        ev: ``BaselineEvents``.
        dt: sample time [s].
        truth: the log's Truth (or None).
        t0: (E,) start time of each episode [s], to list the first 20 onsets.

    Returns:
        A dict: name, rule, n_events, events_per_min, onsets_s (with ``t0``) and, with
        truth, recall, precision, false_alarms_per_min, onset_latency_s, n_truth,
        n_hits, n_false_alarms.
    """
    E, T = ev.onset.shape
    out = {"name": ev.name, "rule": ev.rule, "n_events": int(ev.onset.sum()),
           "events_per_min": float(ev.onset.sum() / (E * T * dt / 60.0))}
    if t0 is not None:
        e, k = np.nonzero(ev.onset)
        out["onsets_s"] = [float(t0[i] + j * dt) for i, j in zip(e[:20], k[:20])]
    if truth is not None and getattr(truth, "in_collision", None) is not None:
        m = score(ev, truth, dt)
        out.update({k: m[k] for k in ("recall", "precision", "false_alarms_per_min", "onset_latency_s",
                                     "n_truth", "n_hits", "n_false_alarms")})
    return out
