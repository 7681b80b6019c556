"""Every observer in one step (``make_observer``), sharing the pseudo-differentiators."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.observers._filters import lowpass
from cio_jax.observers._observers import (
    Observer,
    WheelRateState,
    _force_update,
    _moment_known,
    _moment_update,
    _momentum,
    _wheel_rate_init,
    _wheel_rate_update,
    _wheel_update,
)
from cio_jax.observers._rolling import RollingState, _rolling_init, _rolling_update, rolling_to_body
from cio_jax.observers._types import ObserverConfig


class ObserverState(NamedTuple):
    """``make_observer``'s carry."""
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
    """Every observer's output for one sample (``make_observer``)."""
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
    ``m_hat`` select the flying (IMU) or rolling (encoder) estimates by ``sample.mode``.

    Args:
        config: ``ObserverConfig`` (static).

    Returns:
        ``Observer(init, step)``; output ``ObserverOutput``.
    """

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
