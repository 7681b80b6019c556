"""Start-up alignment from the IMU alone: a stage of its own, for every filter
(the strapdown INS directly; the robot_localization family through
``ekf_initial_state``).  docs/ekf.md, "Start-up alignment".

1. Stillness test, per sample, on centred moving windows of ``window_s``:
   mean ‖ω̃‖ ≤ ``gyro_thr``, mean |‖f̃‖ − g| ≤ ``accel_thr`` and every axis' moving
   standard deviation of f̃ ≤ ``accel_std_thr``.
2. The pre-mission rest: the longest run of still samples that begins within
   ``start_within_s`` of the log's start, less its first ``margin_s`` (a slow
   coast to a stop passes the test: a rover still rolling at 0.03 m/s reads as
   still), and at least ``min_rest_s`` long after that; it ends at the first sample
   that fails the test (the centred window flags motion half a window early, so
   the span never reaches into the motion).
3. Levelling: the mean specific force f̄ over the rest gives the body up vector
   û = f̄/‖f̄‖ = Rᵀe_z, hence roll and pitch; the gyro bias is the mean rate;
   the accelerometer bias along û is ‖f̄‖ − g (observable at rest), across û zero.
4. P0: across û, tilt and accelerometer bias are not separable at rest (the mean
   specific force fixes g[û]×δθ + b_a⊥ only), so the tilt error is written as
   δθ = M b_a + w with M = [û]×/g: P_θθ = M P_a Mᵀ + σ_f̄²/g² (I − ûûᵀ) + σ_ψ² ûûᵀ,
   P_θa = M P_a, P_a = σ_ba² (I − ûûᵀ) + σ_f̄² ûûᵀ (σ_f̄ = accel density/√T_rest,
   σ_ba the accelerometer-bias prior); P_gg = gyro density²/T_rest.
5. The aligned state holds at the rest start k0.  Samples before it (a rover
   settling onto its wheels, at most ``start_within_s``) are crossed backwards by
   the bias-corrected strapdown equations (the INS's own step, inverted) from
   (q, v = 0) at k0, so that x0 refers to the first sample.
6. Yaw is unobservable at rest without a heading reference: ``heading`` (an
   AHRS's or a compass's yaw at the rest start) when given, else 0 with σ_ψ =
   ``yaw_std_none`` (the body-frame velocity does not depend on it).
7. A log whose start is not still gets a one-line notice (``Alignment.message``)
   and a levelled-only start: roll and pitch from the mean specific force of the
   first ``level_s``, zero biases with their priors, velocity 0 ± ``motion_vel_std``,
   no zero-velocity updates.

Zero-velocity updates (``Alignment.rest``) are for the pre-mission rest only, never
later: standing still and moving at constant velocity read the same on an IMU.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.geometry import (
    GRAVITY, quat_conj, quat_from_axis_angle, quat_from_rpy, quat_mul, quat_to_rot, rpy_from_quat,
)
from cio_jax.sensors import SensorParams


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    window_s: float = 0.25        # moving window of the stillness test [s]
    gyro_thr: float = 0.01        # mean ‖ω̃‖ [rad/s]
    accel_thr: float = 0.1        # mean |‖f̃‖ − g| [m/s²]
    accel_std_thr: float = 0.1    # moving std of each accelerometer axis [m/s²]
    min_rest_s: float = 0.5       # shortest rest that counts [s]
    start_within_s: float = 5.0   # the rest must begin this soon after the log starts [s]
    margin_s: float = 0.5         # dropped from the start of the still run [s]
    level_s: float = 0.2          # levelled-only start: the mean of this first span [s]
    accel_bias_std: float = 0.05  # accelerometer-bias prior σ [m/s²]
    gyro_bias_std: float = 3e-3   # gyro-bias prior σ (no rest) [rad/s]
    yaw_std: float = 0.05         # σ of a given heading [rad]
    yaw_std_none: float = 1.0     # σ of yaw without a heading [rad]
    rest_vel_std: float = 0.01    # σ of v0 at rest [m/s]
    motion_vel_std: float = 0.5   # σ of v0 = 0 for a log that starts in motion [m/s]
    tilt_std_motion: float = 0.05  # σ of the levelled-only tilt [rad]
    pos_std: float = 1e-3         # σ of p0 = 0 [m]
    settle_vel_std: float = 0.03  # σ of v0 when the rest begins after the first sample [m/s]


class Alignment(NamedTuple):
    x0: np.ndarray         # (E, 16) INS nominal state [p, v, q, b_a, b_g]
    P0: np.ndarray         # (E, 15, 15) error-state covariance
    rest: np.ndarray       # (E, T) bool: the pre-mission rest (zero-velocity updates)
    at_rest: np.ndarray    # (E,) bool: the log starts at rest
    rest_start: np.ndarray  # (E,) int sample index (-1 where none)
    rest_end: np.ndarray    # (E,) int: first sample after the rest (-1 where none)
    still: np.ndarray      # (E, T) bool: the stillness test per sample
    heading: str           # where yaw came from: "given" or "none"
    message: str           # "" or a one-line notice (episodes that start in motion)


def _moving_mean(x, w):
    """Centred moving mean over the time axis (axis 1) of (E, T, ...), edge-truncated."""
    c = np.cumsum(np.concatenate([np.zeros_like(x[:, :1]), x], axis=1), axis=1)
    T = x.shape[1]
    lo = np.clip(np.arange(T) - w // 2, 0, T)
    hi = np.clip(np.arange(T) + (w - w // 2), 0, T)
    n = (hi - lo).reshape((1, T) + (1,) * (x.ndim - 2))
    return (c[:, hi] - c[:, lo]) / n


def still_samples(time, accel, gyro, settings: AlignConfig = AlignConfig()):
    """The stillness test of the module doc.

    Args:
        time: (E, T) sample times [s].
        accel, gyro: (E, T, 3) IMU samples.
        settings: the alignment's thresholds.

    Returns:
        (E, T) bool: the samples that pass.
    """
    t = np.asarray(time, float)
    a = np.asarray(accel, float)
    g = np.asarray(gyro, float)
    if t.ndim != 2 or a.shape != t.shape + (3,) or g.shape != t.shape + (3,):
        raise ConfigError(f"align: expected time (E, T), accel and gyro (E, T, 3), got {t.shape}, {a.shape}, {g.shape}")
    dt = float(np.median(np.diff(t, axis=1))) if t.shape[1] > 1 else 1.0
    w = max(1, int(round(settings.window_s / dt)))
    finite = np.all(np.isfinite(a), -1) & np.all(np.isfinite(g), -1)
    a0 = np.where(finite[..., None], a, 0.0)
    g0 = np.where(finite[..., None], g, 0.0)
    mg = _moving_mean(np.linalg.norm(g0, axis=-1), w)
    ma = _moving_mean(np.abs(np.linalg.norm(a0, axis=-1) - GRAVITY), w)
    m1 = _moving_mean(a0, w)
    m2 = _moving_mean(a0 * a0, w)
    sd = np.sqrt(np.maximum(m2 - m1 * m1, 0.0)).max(-1)
    bad = _moving_mean((~finite).astype(float), w) > 0
    return (mg <= settings.gyro_thr) & (ma <= settings.accel_thr) & (sd <= settings.accel_std_thr) & ~bad


def _first_rest(still, dt, s: AlignConfig):
    E, T = still.shape
    k_start = np.full(E, -1)
    k_end = np.full(E, -1)
    n_min = max(1, int(round(s.min_rest_s / dt)))
    n_within = int(round(s.start_within_s / dt))
    n_margin = int(round(s.margin_s / dt))
    for e in range(E):
        st = np.concatenate([[False], still[e], [False]]).astype(np.int8)
        d = np.diff(st)
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        keep = starts <= n_within
        if not keep.any():
            continue
        starts, ends = starts[keep] + n_margin, ends[keep]
        j = int(np.argmax(ends - starts))
        if ends[j] - starts[j] >= n_min:
            k_start[e], k_end[e] = starts[j], ends[j]
    return k_start, k_end


def _rp_from_up(u):
    """(roll, pitch) with Rᵀ e_z = u for R = Rz Ry Rx: u = (−sin p, cos p sin r, cos p cos r)."""
    roll = np.arctan2(u[..., 1], u[..., 2])
    pitch = np.arctan2(-u[..., 0], np.hypot(u[..., 1], u[..., 2]))
    return roll, pitch


def _skew(u):
    z = np.zeros_like(u[..., 0])
    return np.stack([np.stack([z, -u[..., 2], u[..., 1]], -1), np.stack([u[..., 2], z, -u[..., 0]], -1),
                     np.stack([-u[..., 1], u[..., 0], z], -1)], -2)


def _back_propagate(q, k0, t, a, g, b_a, b_g):
    """(q, v) at sample 0 from (q, v = 0) at sample k0, the strapdown step inverted
    (sample k moves the state from k − 1 to k: q_k = q_{k−1} ⊗ Exp(ω_k dt_k),
    v_k = v_{k−1} + (R(q_{k−1}) Exp(ω_k dt_k / 2) f_k + g) dt_k)."""
    q = np.array(q, float)
    v = np.zeros_like(q[:, :3])
    dts = np.diff(t, axis=1, prepend=t[:, :1])
    gw = np.array([0.0, 0.0, -GRAVITY])
    for k in range(int(k0.max()), 0, -1):
        on = k <= k0
        w = np.where(np.isfinite(g[:, k]), g[:, k], 0.0) - b_g
        f = np.where(np.isfinite(a[:, k]), a[:, k], 0.0) - b_a
        dth = w * dts[:, k:k + 1]
        q_prev = np.asarray(quat_mul(q, quat_conj(quat_from_axis_angle(dth))))
        q_prev /= np.linalg.norm(q_prev, axis=-1, keepdims=True)
        Rm = np.asarray(quat_to_rot(quat_mul(q_prev, quat_from_axis_angle(0.5 * dth))))
        v_prev = v - (np.einsum("eij,ej->ei", Rm, f) + gw) * dts[:, k:k + 1]
        q = np.where(on[:, None], q_prev, q)
        v = np.where(on[:, None], v_prev, v)
    return q, v


def align(time, accel, gyro, *, heading=None, settings: AlignConfig = AlignConfig(),
          accel_density: float = 2.0e-3, gyro_density: float = 1.7e-4) -> Alignment:
    """Align every episode of (E, T) IMU data (module doc).

    Args:
        time: (E, T) sample times [s].
        accel, gyro: (E, T, 3) IMU samples.
        heading: yaw [rad], (E, T) per sample (an AHRS or a compass; read at the
            rest start) or (E,); None: no heading (yaw 0, its variance open).
        settings: the alignment's thresholds and σ.
        accel_density, gyro_density: the IMU's white-noise densities
            (``SensorParams``), for P0.

    Returns:
        The ``Alignment`` (x0 (E, 16), P0 (E, 15, 15), the rest found, ...).
    """
    s = settings
    t = np.asarray(time, float)
    a = np.asarray(accel, float)
    g = np.asarray(gyro, float)
    still = still_samples(t, a, g, s)
    E, T = t.shape
    dt = float(np.median(np.diff(t, axis=1))) if T > 1 else 1.0
    k0, k1 = _first_rest(still, dt, s)
    at_rest = k0 >= 0
    n_level = max(1, int(round(s.level_s / dt)))
    rest = np.zeros((E, T), bool)
    f_mean = np.zeros((E, 3))
    w_mean = np.zeros((E, 3))
    n_used = np.zeros(E)
    for e in range(E):
        if at_rest[e]:
            sl = slice(k0[e], k1[e])
            rest[e, sl] = True
        else:
            sl = slice(0, min(n_level, T))
        ok = np.all(np.isfinite(a[e, sl]), -1) & np.all(np.isfinite(g[e, sl]), -1)
        if not ok.any():
            raise ConfigError(f"align: episode {e}: no finite IMU sample in its first {s.level_s} s")
        f_mean[e] = a[e, sl][ok].mean(0)
        w_mean[e] = g[e, sl][ok].mean(0)
        n_used[e] = ok.sum()
    fn = np.linalg.norm(f_mean, axis=-1)
    u = f_mean / fn[:, None]
    roll, pitch = _rp_from_up(u)
    have_heading = heading is not None
    if heading is None:
        yaw = np.zeros(E)
    else:
        hd = np.asarray(heading, float)
        yaw = hd[np.arange(E), np.maximum(k0, 0)] if hd.ndim == 2 else np.broadcast_to(hd, (E,))
    q0 = np.asarray(quat_from_rpy(np.stack([roll, pitch, yaw], -1)))
    T_rest = n_used * dt
    sig_f = accel_density / np.sqrt(T_rest)
    b_g = np.where(at_rest[:, None], w_mean, 0.0)
    b_a = np.where(at_rest[:, None], (fn - GRAVITY)[:, None] * u, 0.0)
    q0, v0 = _back_propagate(q0, np.maximum(k0, 0), t, a, g, b_a, b_g)
    x0 = np.concatenate([np.zeros((E, 3)), v0, q0, b_a, b_g], axis=1)

    uu = u[:, :, None] * u[:, None, :]
    eye = np.eye(3)
    M = _skew(u) / GRAVITY
    s_ba2 = s.accel_bias_std**2
    s_yaw2 = (s.yaw_std if have_heading else s.yaw_std_none) ** 2
    P0 = np.zeros((E, 15, 15))
    for e in range(E):
        if at_rest[e]:
            Pa = s_ba2 * (eye - uu[e]) + sig_f[e] ** 2 * uu[e]
            Pth = M[e] @ Pa @ M[e].T + (sig_f[e] / GRAVITY) ** 2 * (eye - uu[e]) + s_yaw2 * uu[e]
            Pta = M[e] @ Pa
            Pg = eye * (gyro_density**2 / T_rest[e])
            sv = s.rest_vel_std if k0[e] == 0 else max(s.rest_vel_std, s.settle_vel_std)
        else:   # levelled only: tilt from a moving mean, biases unknown
            Pa = eye * s_ba2
            Pth = s.tilt_std_motion**2 * (eye - uu[e]) + s_yaw2 * uu[e]
            Pta = np.zeros((3, 3))
            Pg = eye * s.gyro_bias_std**2
            sv = s.motion_vel_std
        P0[e, 0:3, 0:3] = eye * s.pos_std**2
        P0[e, 3:6, 3:6] = eye * sv**2
        P0[e, 6:9, 6:9] = Pth
        P0[e, 6:9, 9:12] = Pta
        P0[e, 9:12, 6:9] = Pta.T
        P0[e, 9:12, 9:12] = Pa
        P0[e, 12:15, 12:15] = Pg
    n_motion = int((~at_rest).sum())
    message = ""
    if n_motion:
        message = (f"alignment: {n_motion} of {E} episodes start in motion (no still span of {s.min_rest_s} s "
                   f"within {s.start_within_s} s of the start): levelled from the first {s.level_s} s, biases "
                   f"from their priors, no zero-velocity updates")
    return Alignment(x0=x0, P0=P0, rest=rest, at_rest=at_rest, rest_start=k0, rest_end=k1, still=still,
                     heading="given" if have_heading else "none", message=message)


def align_log(log, *, heading: str = "auto", settings: AlignConfig = AlignConfig(), sensor_params=None) -> Alignment:
    """``align`` on a FlightLog.

    Args:
        log: the ``cio_jax.io.FlightLog``.
        heading: "ahrs" (the yaw of /imu/attitude at the rest start), "truth" (of
            /truth/quat: studies only), "none", or "auto" (the AHRS when the log has
            one, else none).
        settings: the alignment's thresholds and σ.
        sensor_params: the IMU's ``SensorParams`` (noise densities); default the
            simulator's default IMU.

    Returns:
        The ``Alignment``, ``heading`` naming the source used.

    Raises:
        ConfigError: an unknown ``heading`` or one the log cannot give.
    """
    if heading not in ("auto", "ahrs", "truth", "none"):
        raise ConfigError(f"heading: expected 'auto', 'ahrs', 'truth' or 'none', got {heading!r}")
    if heading == "auto":
        heading = "ahrs" if log.attitude is not None else "none"
    yaw = None
    if heading == "ahrs":
        if log.attitude is None:
            raise ConfigError("heading: 'ahrs' needs /imu/attitude in the log")
        att = np.asarray(log.valid_data("attitude"), float)
        yaw = np.asarray(rpy_from_quat(np.where(np.isfinite(att), att, np.array([1.0, 0, 0, 0]))))[..., 2]
    elif heading == "truth":
        if log.truth is None or log.truth.quat is None:
            raise ConfigError("heading: 'truth' needs /truth/quat in the log")
        yaw = np.asarray(rpy_from_quat(np.asarray(log.truth.quat, float)))[..., 2]
    sp = sensor_params if sensor_params is not None else SensorParams.default()
    al = align(log.time, log.accel, log.gyro, heading=yaw, settings=settings,
               accel_density=float(sp.accel_density), gyro_density=float(sp.gyro_density))
    return al._replace(heading=heading if yaw is not None else "none")


def ekf_initial_state(al: Alignment, gyro0, accel0, *, bias: bool = False):
    """x0, P0 for the robot_localization-family EKF from an alignment.

    Pose: position 0, the aligned roll, pitch, yaw; velocity 0; the first
    bias-corrected rate; the first specific force with gravity (at the aligned
    tilt) removed.  P0 from the alignment's attitude, velocity and bias blocks (the
    tilt in Euler angles to first order: δrpy ≈ δθ near level), 1e-4 on the rates,
    1e-2 on the accelerations.

    Args:
        al: the ``Alignment``.
        gyro0, accel0: (E, 3) the first IMU samples.
        bias: the 21-state filter (its biases from the alignment).

    Returns:
        ``(x0, P0)``: (E, n) and (E, n, n), n = 15 or 21.
    """
    E = al.x0.shape[0]
    q = al.x0[:, 6:10]
    rpy = np.asarray(rpy_from_quat(q))
    R = np.asarray(quat_to_rot(q))
    g_body = -GRAVITY * R[:, 2, :]            # Rᵀ (0, 0, −g)
    ba, bg = al.x0[:, 10:13], al.x0[:, 13:16]
    w0 = np.where(np.isfinite(gyro0), gyro0, 0.0) - bg
    a0 = np.where(np.isfinite(accel0), accel0, 0.0) - ba + g_body
    x0 = np.concatenate([np.zeros((E, 3)), rpy, np.zeros((E, 3)), w0, a0], axis=1)
    n = 21 if bias else 15
    P0 = np.zeros((E, n, n))
    P0[:, 0:3, 0:3] = al.P0[:, 0:3, 0:3]
    P0[:, 3:6, 3:6] = al.P0[:, 6:9, 6:9]
    P0[:, 6:9, 6:9] = al.P0[:, 3:6, 3:6]
    P0[:, 9:12, 9:12] = np.eye(3) * 1e-4
    P0[:, 12:15, 12:15] = np.eye(3) * 1e-2
    if bias:
        x0 = np.concatenate([x0, ba, bg], axis=1)
        P0[:, 15:18, 15:18] = al.P0[:, 9:12, 9:12]
        P0[:, 18:21, 18:21] = al.P0[:, 12:15, 12:15]
        P0[:, 3:6, 15:18] = al.P0[:, 6:9, 9:12]
        P0[:, 15:18, 3:6] = al.P0[:, 9:12, 6:9]
    return x0, P0
