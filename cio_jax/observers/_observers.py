"""Disturbance observers (paper eqs. (5a)-(5c); docs/observers.md), exact ZOH.

Each observer is ``make_x(config) -> Observer(init, step)`` with

    init(sample0, params) -> carry
    step(carry, sample, params) -> (carry, output)

pure, scanned over time (``jax.lax.scan``) and vmapped over episodes.  ``sample``
is an ``ObserverSample`` (body frame), ``params`` an ``ObserverParams`` (arrays:
gradients with respect to gains and vehicle parameters flow through, and a new
value never recompiles).  The derivations are in docs/observers.md.  The rolling-mode
observers (6, 7a-7c) are in ``_rolling``, all of them in one step in ``_combined``.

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

from cio_jax.model import system_inertia
from cio_jax.observers._filters import lowpass, pd_gain, pseudo_diff, zoh_pole
from cio_jax.observers._types import ObserverConfig, ObserverParams, ObserverSample


class Observer(NamedTuple):
    """A pure observer: ``init(sample, params) -> carry`` and ``step(carry, sample, params) -> (carry, output)``."""
    init: Callable
    step: Callable


def _ey(x):
    z = jnp.zeros_like(x)
    return jnp.stack([z, x, z], axis=-1)


# ---------------------------------------------------------------- wheel rates (PD)

class WheelRateState(NamedTuple):
    """The wheel-rate pseudo-differentiators' carry."""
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
    """Absolute wheel rates Omega (one pseudo-differentiator) and Omega' (two).

    Args:
        config: ``ObserverConfig`` (static: the pseudo-differentiator's form).

    Returns:
        ``Observer(init, step)``.
    """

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
    """The force observer (5a): f_e^ = K_f int (m_t a - f_in - f_e^) dt.

    Args:
        config: ``ObserverConfig`` (static).

    Returns:
        ``Observer(init, step)``; carry and output f_e^ (3,).
    """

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
         = I_sys gamma + J (omega_l + omega_r) e_y   (docs/observers.md)."""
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
    """The moment observer's carry."""
    wheel: WheelRateState
    m: jnp.ndarray       # (3,) M_e^
    h_prev: jnp.ndarray  # (3,) H at the previous sample
    u_prev: jnp.ndarray  # (3,) M_in - gamma x H at the previous sample


def make_moment_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """The generalized-momentum moment observer (5b) on the total angular momentum H:
    M_e^ = K_M [H(t) - H(0) - int (M_in - gamma x H + M_e^) dt].

    Args:
        config: ``ObserverConfig`` (static).

    Returns:
        ``Observer(init, step)``; output M_e^ (3,).
    """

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
    """The wheel-torque observer's (5c) output: momentum and direct forms (2,) each."""
    momentum: jnp.ndarray  # (2,) (5c), momentum observer
    direct: jnp.ndarray    # (2,) J (omega' + gamma_y'), two cascaded pseudo-differentiators


def make_wheel_torque_observer(config: ObserverConfig = ObserverConfig()) -> Observer:
    """The wheel-torque observer (5c):
    M_we,i^ = K_we [J (gamma_y + w_i) - J (gamma_y + w_i)(0) - int (M_we,i^ - b w_i) dt],
    and the direct form J (w_i' + gamma_y').

    Args:
        config: ``ObserverConfig`` (static).

    Returns:
        ``Observer(init, step)``; output ``WheelTorqueOutput``.
    """

    def init(sample, params):
        w = _wheel_rate_init(sample, params)
        return WheelTorqueState(w, jnp.zeros_like(w.omega), params.vehicle.wheel_spin_inertia * w.omega)

    def step(s, sample, params):
        w = _wheel_rate_update(s.wheel, sample, params, config.pd_form)
        mw, p, direct = _wheel_update(s.mw, s.p_prev, sample, w, params)
        return WheelTorqueState(w, mw, p), WheelTorqueOutput(mw, direct)

    return Observer(init, step)
