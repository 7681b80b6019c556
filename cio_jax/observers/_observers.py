"""Disturbance observers (SPEC section 4; paper 5a-5c, 6, 7a-7c), exact ZOH.

Each observer is ``make_x(config) -> Observer(init, step)`` with

    init(sample0, params) -> carry
    step(carry, sample, params) -> (carry, output)

pure, scanned over time (``jax.lax.scan``) and vmapped over episodes.  ``sample``
is an ``ObserverSample`` (body frame), ``params`` an ``ObserverParams`` (arrays:
gradients with respect to gains and vehicle parameters flow through, and a new
value never recompiles).  The derivations are in docs/observers.md.

Wheel rates.  All encoder-based terms use the *absolute* wheel spin rate about the
shaft, Omega_i = gamma_y + omega_i, obtained by pseudo-differentiating the absolute
wheel angle phi_i = theta_i + int gamma_y dt (increment dtheta_i + T_s gamma_y[k]).
Differentiating theta_i alone and adding the raw gyro would give the gyro term no
lag and the encoder term a lag tau: in free flight (Omega constant, omega_i = -gamma_y
+ const) the mismatch reads as a spurious wheel torque J tau gamma_y'.  With phi the
two parts share one filter and a free wheel reads exactly zero torque.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.model.params import system_inertia
from cio_jax.model.rotors import GRAVITY
from cio_jax.observers._filters import lowpass, pd_gain, pseudo_diff, zoh_pole
from cio_jax.observers._types import ObserverConfig, ObserverParams, ObserverSample


class Observer(NamedTuple):
    init: Callable
    step: Callable


def _ey(x):
    z = jnp.zeros_like(x)
    return jnp.stack([z, x, z], axis=-1)


# ---------------------------------------------------------------- wheel rates (PD)

class WheelRateState(NamedTuple):
    omega: jnp.ndarray      # (2,) Omega_i = gamma_y + omega_i, first pseudo-differentiator
    omega_dot: jnp.ndarray  # (2,) Omega_i', second (cascaded) pseudo-differentiator


def _wheel_rate_init(sample: ObserverSample, params: ObserverParams) -> WheelRateState:
    # Start at the logged rate: the first sample's dtheta is the increment assumed for
    # the interval before it (``start_increment``), so a log cut mid-motion with the
    # wheels spinning shows no start-up transient (zero dtheta: wheels at rest).
    om = sample.dtheta / params.dt + sample.gyro[1]
    return WheelRateState(om, jnp.zeros_like(om))


def _wheel_rate_update(s: WheelRateState, sample: ObserverSample, params: ObserverParams, form: str) -> WheelRateState:
    a, c = pd_gain(params.tau_pd, params.dt, form)
    dphi = sample.dtheta + params.dt * sample.gyro[1]
    om = pseudo_diff(s.omega, dphi, a, c)
    omd = pseudo_diff(s.omega_dot, om - s.omega, a, c)
    return WheelRateState(om, omd)


def make_wheel_rate(config: ObserverConfig = ObserverConfig()) -> Observer:
    """Absolute wheel rates Omega (one pseudo-differentiator) and Omega' (two)."""

    def step(s, sample, params):
        s = _wheel_rate_update(s, sample, params, config.pd_form)
        return s, s

    return Observer(_wheel_rate_init, step)


# ---------------------------------------------------------------- force (5a)

def _force_update(f, sample: ObserverSample, params: ObserverParams):
    a = zoh_pole(params.k_force, params.dt)
    u = params.vehicle.total_mass * sample.accel - sample.f_in
    return lowpass(f, u, a)


def make_force_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """(5a): f_e^ = K_f int (m_t a - f_in - f_e^) dt; carry and output f_e^ (3,)."""

    def init(sample, params):
        # zero, not the first sample's m_t a - f_in: one unfiltered noisy sample (0.8 N
        # per axis at 0.2 m/s^2 accelerometer noise) would itself read as an event
        return jnp.zeros_like(sample.accel)

    def step(f, sample, params):
        f = _force_update(f, sample, params)
        return f, f

    return Observer(init, step)


# ---------------------------------------------------------------- moment (5b)

def _momentum(params: ObserverParams, gyro, omega_abs):
    """H = (I_sys - 2 J e_y e_y^T) gamma + J (Omega_l + Omega_r) e_y
         = I_sys gamma + J (omega_l + omega_r) e_y   (SPEC section 3)."""
    vp = params.vehicle
    j = vp.wheel_spin_inertia
    ib = jnp.diagonal(system_inertia(vp)) - _ey(2.0 * j)
    return ib * gyro + _ey(j * (omega_abs[0] + omega_abs[1]))


def _moment_known(sample: ObserverSample, h, params: ObserverParams, gyroscopic: bool):
    """u = M_in - gamma x H: the known torques of (3b)."""
    if gyroscopic:
        hg = h
    else:  # the paper's (3b): gamma x (I_sys gamma) only
        hg = jnp.diagonal(system_inertia(params.vehicle)) * sample.gyro
    return sample.m_in - jnp.cross(sample.gyro, hg)


def _moment_update(m, h_prev, u_prev, sample: ObserverSample, omega_abs, params: ObserverParams, gyroscopic: bool):
    """Momentum observer step.  The interval mean of H' is exactly (H[k] - H[k-1]) / T_s;
    the interval mean of the known torques u is taken by the trapezoid
    (u[k-1] + u[k]) / 2 (second order: gamma x H varies fast while the body turns),
    then held (ZOH) through the exact first-order filter."""
    h = _momentum(params, sample.gyro, omega_abs)
    u = _moment_known(sample, h, params, gyroscopic)
    a = zoh_pole(params.k_moment, params.dt)
    m = lowpass(m, (h - h_prev) / params.dt - 0.5 * (u + u_prev), a)
    return m, h, u


class MomentState(NamedTuple):
    wheel: WheelRateState
    m: jnp.ndarray       # (3,) M_e^
    h_prev: jnp.ndarray  # (3,) H at the previous sample
    u_prev: jnp.ndarray  # (3,) M_in - gamma x H at the previous sample


def make_moment_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """(5b) generalized-momentum observer on the total angular momentum H:
    M_e^ = K_M [H(t) - H(0) - int (M_in - gamma x H + M_e^) dt]; output M_e^ (3,)."""

    def init(sample, params):
        w = _wheel_rate_init(sample, params)
        h = _momentum(params, sample.gyro, w.omega)
        u = _moment_known(sample, h, params, config.wheel_gyroscopic)
        return MomentState(w, jnp.zeros_like(sample.gyro), h, u)

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        m, h, u = _moment_update(s.m, s.h_prev, s.u_prev, sample, w.omega, params, config.wheel_gyroscopic)
        return MomentState(w, m, h, u), m

    return Observer(init, step)


# ---------------------------------------------------------------- wheel torque (5c)

def _wheel_update(mw, p_prev, sample: ObserverSample, w: WheelRateState, params: ObserverParams):
    vp = params.vehicle
    j = vp.wheel_spin_inertia
    p = j * w.omega                                  # J (gamma_y + omega_i)
    omega_rel = w.omega - sample.gyro[1]
    damp = vp.bearing_damping * omega_rel            # J Omega' = M_we - b omega
    a = zoh_pole(params.k_wheel, params.dt)
    mw = lowpass(mw, (p - p_prev) / params.dt + damp, a)
    direct = j * w.omega_dot + damp                  # J (omega' + gamma_y'), two PDs
    return mw, p, direct


class WheelTorqueState(NamedTuple):
    wheel: WheelRateState
    mw: jnp.ndarray      # (2,) momentum-observer estimate
    p_prev: jnp.ndarray  # (2,) J Omega at the previous sample


class WheelTorqueOutput(NamedTuple):
    momentum: jnp.ndarray  # (2,) (5c), momentum observer
    direct: jnp.ndarray    # (2,) J (omega' + gamma_y'), two cascaded pseudo-differentiators


def make_wheel_torque_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """(5c): M_we,i^ = K_we [J (gamma_y + w_i) - J (gamma_y + w_i)(0) - int (M_we,i^ - b w_i) dt],
    and the direct form J (w_i' + gamma_y'); output ``WheelTorqueOutput``."""

    def init(sample, params):
        w = _wheel_rate_init(sample, params)
        return WheelTorqueState(w, jnp.zeros_like(w.omega), params.vehicle.wheel_spin_inertia * w.omega)

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        mw, p, direct = _wheel_update(s.mw, s.p_prev, sample, w, params)
        return WheelTorqueState(w, mw, p), WheelTorqueOutput(mw, direct)

    return Observer(init, step)


# ---------------------------------------------------------------- rolling mode (6, 7a-7c)

class RollingState(NamedTuple):
    pitch_cs: jnp.ndarray  # (2,) (cos, sin) of the body pitch relative to the rolling frame
    f: jnp.ndarray         # (2,) f_ex'^, f_ey'^ (rolling frame)
    mz: jnp.ndarray        # () M_ez'^
    vx_prev: jnp.ndarray   # () v_x' at the previous sample
    gz_prev: jnp.ndarray   # () gamma_z' at the previous sample
    mode_prev: jnp.ndarray


class RollingOutput(NamedTuple):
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
    """Rolling-mode observers (7a-7c) from the nonholonomic model (6), rolling frame."""

    def init(sample, params):
        w = _wheel_rate_init(sample, params)
        return RollingObserverState(w, _rolling_init(sample, w.omega, params))

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        r, out = _rolling_update(s.rolling, sample, w, params, config.rolling_effective_inertia)
        return RollingObserverState(w, r), out

    return Observer(init, step)


def rolling_to_body(pitch, v):
    """Rotate a rolling-frame vector (..., 3) into the body frame (pitch about y).
    ``pitch`` is an angle (...) or its (cos, sin) pair (..., 2)."""
    if jnp.ndim(pitch) == jnp.ndim(v):
        c, s = pitch[..., 0], pitch[..., 1]
    else:
        c, s = jnp.cos(pitch), jnp.sin(pitch)
    return jnp.stack([c * v[..., 0] - s * v[..., 2], v[..., 1], s * v[..., 0] + c * v[..., 2]], axis=-1)


# ---------------------------------------------------------------- all of them

class ObserverState(NamedTuple):
    wheel: WheelRateState
    f: jnp.ndarray       # (3,) (5a) before the optional high-pass
    m: jnp.ndarray       # (3,) (5b)
    h_prev: jnp.ndarray
    u_prev: jnp.ndarray
    mw: jnp.ndarray      # (2,) (5c)
    p_prev: jnp.ndarray
    hp_f: jnp.ndarray    # (3,) low-pass states of the optional high-pass
    hp_m: jnp.ndarray
    rolling: RollingState


class ObserverOutput(NamedTuple):
    f_hat: jnp.ndarray        # (3,) body: (5a) flying, (7a, 7b) rotated to body rolling
    m_hat: jnp.ndarray        # (3,) body: (5b) flying, (7c) rotated to body rolling
    mw_hat: jnp.ndarray       # (2,) (5c), momentum or direct form (config.wheel_form)
    f_imu: jnp.ndarray        # (3,) (5a), every mode (after the optional high-pass)
    m_imu: jnp.ndarray        # (3,) (5b), every mode
    mw_momentum: jnp.ndarray  # (2,)
    mw_direct: jnp.ndarray    # (2,)
    f_roll: jnp.ndarray       # (3,) rolling frame (f_ex', f_ey', 0)
    m_roll: jnp.ndarray       # (3,) rolling frame (0, 0, M_ez')
    wheel_rate: jnp.ndarray   # (2,) Omega_i = gamma_y + omega_i (first PD)
    pitch: jnp.ndarray        # () rolling-frame pitch estimate
    v_x: jnp.ndarray          # () encoder odometry


def make_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """All observers in one step, sharing the pseudo-differentiators.  ``f_hat``,
    ``m_hat`` select the flying (IMU) or rolling (encoder) estimates by ``sample.mode``."""

    def init(sample, params):
        vp = params.vehicle
        w = _wheel_rate_init(sample, params)
        z3 = jnp.zeros_like(sample.accel)
        h = _momentum(params, sample.gyro, w.omega)
        u = _moment_known(sample, h, params, config.wheel_gyroscopic)
        return ObserverState(w, z3, z3, h, u, jnp.zeros_like(w.omega),
                             vp.wheel_spin_inertia * w.omega, z3, z3, _rolling_init(sample, w.omega, params))

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        f = _force_update(s.f, sample, params)
        m, h, u = _moment_update(s.m, s.h_prev, s.u_prev, sample, w.omega, params, config.wheel_gyroscopic)
        mw, p, direct = _wheel_update(s.mw, s.p_prev, sample, w, params)
        roll, rout = _rolling_update(s.rolling, sample, w, params, config.rolling_effective_inertia)
        if config.highpass:
            ah = jnp.exp(-params.dt / params.tau_hp)
            hp_f, hp_m = lowpass(s.hp_f, f, ah), lowpass(s.hp_m, m, ah)
            f_imu, m_imu = f - hp_f, m - hp_m
        else:
            hp_f, hp_m = s.hp_f, s.hp_m
            f_imu, m_imu = f, m
        rolling = sample.mode == 1
        f_hat = jnp.where(rolling, rolling_to_body(rout.pitch_cs, rout.force), f_imu)
        m_hat = jnp.where(rolling, rolling_to_body(rout.pitch_cs, rout.moment), m_imu)
        mw_hat = mw if config.wheel_form == "momentum" else direct
        out = ObserverOutput(f_hat, m_hat, mw_hat, f_imu, m_imu, mw, direct, rout.force, rout.moment,
                             w.omega, rout.pitch, rout.v_x)
        return ObserverState(w, f, m, h, u, mw, p, hp_f, hp_m, roll), out

    return Observer(init, step)
