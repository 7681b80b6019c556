"""Wheel odometry for the EKF's optional rolling-mode velocity update (docs/ekf.md).

On the ground the axle's centre moves along the ground, perpendicular to the axle,
at v = r·(γ_y + ω̄): r the wheel radius, γ_y the body's rate about the axle (body
y, from the gyro) and ω̄ the mean wheel rate relative to the body (from the
encoders).  ``wheel_speed`` turns a log into that measurement, NaN where it must
not be used:

* not rolling (``/mode`` ≠ 1);
* a collision or slip, as the observers see it: a sample inside a detector event
  (√W above threshold: the rolling force observer (7a) sees m v̇ − f_in, which a
  wheel slipping or the robot pushing on an obstacle both make large), dilated by
  ``guard_s`` on each side;
* the first sample of each episode (no difference yet).

The wheel rate is the backward difference of the counts over one sample; its
quantisation noise has variance 2·(2π/N)²/12 / T_s² per wheel (two independent
uniform errors), /2 for the mean of two wheels; ``wheel_speed_std`` adds the
gyro's white noise and a floor for unmodelled effects (tyre deflection, bumps).
The filter gates the update again on its own innovation (``gate_wheel`` sigmas),
which catches slip the detector misses.
"""

from __future__ import annotations

import numpy as np

from cio_jax.errors import SchemaError


def dilate_mask(mask, n: int):
    """Grow the True runs of a boolean mask by n samples on each side (last axis).

    Args:
        mask: boolean array (..., T).
        n: samples to add on each side (0: a copy).

    Returns:
        The grown mask (..., T).
    """
    m = np.asarray(mask, bool).copy()
    out = m.copy()
    for k in range(1, n + 1):
        out[..., k:] |= m[..., :-k]
        out[..., :-k] |= m[..., k:]
    return out


def wheel_speed(log, wheel_radius: float, *, reject=None, guard_s: float = 0.05):
    """Rolling forward speed r·(γ_y + ω̄) [m/s] from the encoders and the gyro.

    Args:
        log: the ``cio_jax.io.FlightLog`` (needs /encoder/counts).
        wheel_radius: r [m].
        reject: (E, T) bool, samples to drop (detector events: collision or slip).
        guard_s: drop this long around each rejected sample [s].

    Returns:
        (E, T) [m/s]; NaN where not rolling, near ``reject`` and at each episode's
        first sample.

    Raises:
        SchemaError: the log has no encoder counts.
    """
    if log.encoder_counts is None or log.counts_per_rev is None:
        raise SchemaError("missing from the log (needed for the wheel-odometry update)", field="/encoder/counts")
    t = np.asarray(log.time, float)
    dt = np.diff(t, axis=-1)
    counts = np.asarray(log.encoder_counts, np.float64)
    ang = counts * (2.0 * np.pi / float(log.counts_per_rev))
    rate = np.full(ang.shape, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate[:, 1:] = np.diff(ang, axis=1) / dt[..., None]
    v = wheel_radius * (np.mean(rate, axis=-1) + np.asarray(log.gyro, float)[..., 1])
    ok = np.asarray(log.mode) == 1
    if reject is not None:
        step = float(np.median(dt)) if dt.size else 1.0
        ok &= ~dilate_mask(reject, max(0, int(round(guard_s / step))))
    return np.where(ok & np.isfinite(v), v, np.nan)


def wheel_speed_std(counts_per_rev: int, dt: float, wheel_radius: float, *, gyro_std: float = 0.0,
                    floor: float = 0.01) -> float:
    """σ of ``wheel_speed`` [m/s].

    Encoder quantisation through the one-sample difference, mean of two wheels
    (σ² = r²·2(2π/N)²/12/T_s²/2), the gyro's σ·r, and ``floor`` in quadrature.

    Args:
        counts_per_rev: N.
        dt: the sample interval T_s [s].
        wheel_radius: r [m].
        gyro_std: the gyro's σ [rad/s].
        floor: the σ floor [m/s].

    Returns:
        σ [m/s].
    """
    lsb = 2.0 * np.pi / counts_per_rev
    var_q = wheel_radius**2 * (2.0 * lsb**2 / 12.0) / dt**2 / 2.0
    return float(np.sqrt(var_q + (wheel_radius * gyro_std) ** 2 + floor**2))
