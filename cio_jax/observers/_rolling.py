"""Rolling-mode observers (paper eqs. (6), (7a)-(7c); docs/observers.md), exact ZOH.

From the nonholonomic model (6), in the rolling frame: the force (7a, 7b) and the
moment (7c) from the encoders' wheel rates and the IMU, and the rolling-frame pitch.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.geometry import GRAVITY
from cio_jax.model import system_inertia
from cio_jax.observers._filters import lowpass, zoh_pole
from cio_jax.observers._observers import Observer, WheelRateState, _wheel_rate_init, _wheel_rate_update
from cio_jax.observers._types import ObserverConfig, ObserverParams, ObserverSample


class RollingState(NamedTuple):
    pitch_cs: jnp.ndarray  # (2,) (cos, sin) of the body pitch relative to the rolling frame
    f: jnp.ndarray         # (2,) f_ex'^, f_ey'^ (rolling frame)
    mz: jnp.ndarray        # () M_ez'^
    vx_prev: jnp.ndarray   # () v_x' at the previous sample
    gz_prev: jnp.ndarray   # () gamma_z' at the previous sample
    mode_prev: jnp.ndarray


class RollingOutput(NamedTuple):
    """The rolling-mode observers' (7a-7c) output for one sample."""
    force: jnp.ndarray    # (3,) (f_ex', f_ey', 0), rolling frame
    moment: jnp.ndarray   # (3,) (0, 0, M_ez'), rolling frame
    pitch: jnp.ndarray    # () [rad]
    v_x: jnp.ndarray      # () encoder odometry (6)
    gamma_z: jnp.ndarray  # () encoder yaw rate (6)
    pitch_cs: jnp.ndarray  # (2,) cos, sin of the pitch


def _unit2(x, z, fallback):
    n2 = x * x + z * z
    ok = n2 > 1e-12
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return jnp.where(ok, jnp.stack([x * inv, z * inv]), fallback), ok


def _accel_pitch_cs(accel, vdot, fallback):
    """(cos, sin) of the body pitch relative to the rolling frame from the specific force.

    On flat ground the specific force in the rolling frame is (v_x', ., g); in a body
    pitched by theta about +y its (x, z) part is that vector rotated by theta:
    theta = arg(a_x + i a_z) - arg(v_x' + i g), computed as a complex quotient (no
    trigonometry in the hot loop).  ``vdot`` (from the encoders) removes the bias
    atan(v_x'/g) that longitudinal acceleration would otherwise cause."""
    g = jnp.asarray(GRAVITY, accel.dtype)
    ax, az = accel[0], accel[2]
    return _unit2(ax * vdot + az * g, az * vdot - ax * g, fallback)


def _accel_pitch(accel, vdot=None):
    """Pitch angle from the specific force (see ``_accel_pitch_cs``)."""
    vdot = jnp.zeros_like(accel[0]) if vdot is None else vdot
    cs, _ = _accel_pitch_cs(accel, vdot, jnp.stack([jnp.ones_like(vdot), jnp.zeros_like(vdot)]))
    return jnp.arctan2(cs[1], cs[0])


def _rolling_kin(params: ObserverParams, omega_abs):
    vp = params.vehicle
    r, L = vp.wheel_radius, vp.half_shaft
    return 0.5 * r * (omega_abs[0] + omega_abs[1]), r / (2.0 * L) * (omega_abs[1] - omega_abs[0])


def _rolling_init(sample: ObserverSample, omega_abs, params: ObserverParams) -> RollingState:
    vx, gz = _rolling_kin(params, omega_abs)
    z = jnp.zeros_like(vx)
    cs, _ = _accel_pitch_cs(sample.accel, z, jnp.stack([z + 1.0, z]))
    # (7b) is algebraic: start it at the first sample's constraint force (turning at
    # the start of a log is not a lateral event); (7a), (7c) need a rate change: 0.
    fy = params.vehicle.total_mass * vx * gz - sample.f_in[1]
    return RollingState(cs, jnp.stack([z, fy]), z, vx, gz, jnp.asarray(sample.mode))


def _rolling_update(s: RollingState, sample: ObserverSample, w: WheelRateState, params: ObserverParams,
                    effective: bool):
    vp = params.vehicle
    dt = params.dt
    omega_abs = w.omega
    entering = (sample.mode == 1) & (s.mode_prev != 1)
    # Rolling-frame pitch: complementary filter of the gyro (theta' = gamma_y) and the
    # accelerometer's gravity direction (corrected for the encoder acceleration), on
    # the unit circle: predict by rotating (cos, sin) by T_s gamma_y (2nd order), blend
    # towards the accelerometer by 1 - exp(-T_s/tau_pitch), renormalise.
    ap = jnp.exp(-dt / params.tau_pitch)
    h = dt * sample.gyro[1]
    c0, s0 = s.pitch_cs[0], s.pitch_cs[1]
    cr, sr = 1.0 - 0.5 * h * h, h
    pred = jnp.stack([c0 * cr - s0 * sr, s0 * cr + c0 * sr])
    vdot = 0.5 * vp.wheel_radius * (w.omega_dot[0] + w.omega_dot[1])
    acc, ok = _accel_pitch_cs(sample.accel, vdot, pred)
    blend = pred + (1.0 - ap) * (acc - pred)
    cs, _ = _unit2(blend[0], blend[1], pred)
    cs = jnp.where(entering & ok, acc, cs)
    c, sn = cs[0], cs[1]
    fin_x = c * sample.f_in[0] + sn * sample.f_in[2]
    fin_y = sample.f_in[1]
    min_z = -sn * sample.m_in[0] + c * sample.m_in[2]

    vx, gz = _rolling_kin(params, omega_abs)
    vx_prev = jnp.where(entering, vx, s.vx_prev)
    gz_prev = jnp.where(entering, gz, s.gz_prev)
    r, L, j = vp.wheel_radius, vp.half_shaft, vp.wheel_spin_inertia
    isys = jnp.diagonal(system_inertia(vp))
    izz = sn * sn * isys[0] + c * c * isys[2]
    m_eq = vp.total_mass
    if effective:
        m_eq = m_eq + 2.0 * j / r**2
        izz = izz + 2.0 * j * L**2 / r**2
    ux = m_eq * (vx - vx_prev) / dt - fin_x                 # (7a)
    uy = vp.total_mass * vx * gz - fin_y                    # (7b): constraint force
    uz = izz * (gz - gz_prev) / dt - min_z                  # (7c)
    k = params.k_roll
    fx = lowpass(s.f[0], ux, zoh_pole(k[0], dt))
    fy = lowpass(s.f[1], uy, zoh_pole(k[1], dt))
    mz = lowpass(s.mz, uz, zoh_pole(k[2], dt))
    f = jnp.where(entering, 0.0, jnp.stack([fx, fy]))
    mz = jnp.where(entering, 0.0, mz)
    new = RollingState(cs, f, mz, vx, gz, jnp.asarray(sample.mode, dtype=s.mode_prev.dtype))
    zero = jnp.zeros_like(mz)
    out = RollingOutput(jnp.stack([f[0], f[1], zero]), jnp.stack([zero, zero, mz]), jnp.arctan2(sn, c), vx, gz, cs)
    return new, out


class RollingObserverState(NamedTuple):
    wheel: WheelRateState
    rolling: RollingState


def make_rolling_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """Rolling-mode observers (7a-7c) from the nonholonomic model (6), rolling frame.

    Args:
        config: ``ObserverConfig`` (static).

    Returns:
        ``Observer(init, step)``; output ``RollingOutput``.
    """

    def init(sample, params):
        w = _wheel_rate_init(sample, params)
        return RollingObserverState(w, _rolling_init(sample, w.omega, params))

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        r, out = _rolling_update(s.rolling, sample, w, params, config.rolling_effective_inertia)
        return RollingObserverState(w, r), out

    return Observer(init, step)


def rolling_to_body(pitch, v):
    """Rotate a rolling-frame vector into the body frame (pitch about y).

    Args:
        pitch: an angle (...) or its (cos, sin) pair (..., 2).
        v: the vectors (..., 3).

    Returns:
        The vectors in the body frame (..., 3).
    """
    if jnp.ndim(pitch) == jnp.ndim(v):
        c, s = pitch[..., 0], pitch[..., 1]
    else:
        c, s = jnp.cos(pitch), jnp.sin(pitch)
    return jnp.stack([c * v[..., 0] - s * v[..., 2], v[..., 1], s * v[..., 0] + c * v[..., 2]], axis=-1)
