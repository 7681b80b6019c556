"""Parameter, configuration and sample containers of the observers.

Traced vs static: every field of ``ObserverParams`` is an array,
so a new gain, time constant, sample time or vehicle parameter never recompiles;
``ObserverConfig`` holds the static choices (which pseudo-differentiator form,
which wheel-torque form is reported, optional high-pass) and is hashable.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.model import VehicleParams
from cio_jax.observers._filters import PD_FORMS

WHEEL_FORMS = ("momentum", "direct")


class ObserverParams(NamedTuple):
    """Gains and time constants (all arrays, traced) plus the vehicle parameters."""

    vehicle: VehicleParams
    dt: jnp.ndarray          # sample time T_s [s]
    k_force: jnp.ndarray     # K_f [1/s], force observer (5a)
    k_moment: jnp.ndarray    # K_M [1/s], moment / momentum observer (5b)
    k_wheel: jnp.ndarray     # K_we [1/s], wheel-torque momentum observer (5c)
    k_roll: jnp.ndarray      # (3,) K_fx, K_fy, K_Mz [1/s], rolling observers (7a-7c)
    tau_pd: jnp.ndarray      # pseudo-differentiator time constant tau [s]
    tau_hp: jnp.ndarray      # time constant of the optional IMU high-pass [s]
    tau_pitch: jnp.ndarray   # complementary-filter time constant of the rolling-frame pitch [s]


def observer_params(vehicle: VehicleParams, dt=0.01, *, k_force=None, k_moment=None, k_wheel=None,
                    k_roll=None, tau_pd=0.1, tau_hp=1.0, tau_pitch=0.5) -> ObserverParams:
    """The observers' traced parameters.  Defaults: gains from the vehicle config
    ([observer] section, paper Table 1: K_f = K_M = K_we = 10 /s; rolling gains = K_f,
    K_f, K_M), tau = 100 ms (paper section 2.5), T_s = 10 ms.

    Args:
        vehicle: the vehicle; arrays take the dtype of ``vehicle.total_mass``.
        dt: T_s [s].
        k_force: K_f [1/s] (default the vehicle's).
        k_moment: K_M [1/s] (default the vehicle's).
        k_wheel: K_we [1/s] (default the vehicle's).
        k_roll: the rolling observers' gains (3,) (default K_f, K_f, K_M).
        tau_pd: pseudo-differentiator time constant [s].
        tau_hp: high-pass time constant [s] (used with ``ObserverConfig.highpass``).
        tau_pitch: time constant of the rolling pitch estimate [s].

    Returns:
        ``ObserverParams``.
    """
    dtype = jnp.asarray(vehicle.total_mass).dtype
    g = vehicle.gains
    f = lambda x: jnp.asarray(x, dtype=dtype)
    kf = g[0] if k_force is None else k_force
    km = g[1] if k_moment is None else k_moment
    kw = g[2] if k_wheel is None else k_wheel
    kr = jnp.stack([f(kf), f(kf), f(km)]) if k_roll is None else k_roll
    return ObserverParams(vehicle, f(dt), f(kf), f(km), f(kw), f(kr), f(tau_pd), f(tau_hp), f(tau_pitch))


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    """Static observer choices.

    pd_form: ``"unit"`` (ZOH low-pass of the interval-mean rate, unity ramp gain) or
        ``"paper"`` (the paper's (25a, 25b), 5 % high at T_s/tau = 0.1); see _filters.
    wheel_form: which wheel-torque estimate ``mw_hat`` reports: ``"momentum"``
        (5c, one pseudo-differentiator) or ``"direct"`` (J (w' + gamma_y'), two
        cascaded pseudo-differentiators).  Both are always computed.
    highpass: subtract a first-order low-pass (time constant ``tau_hp``) from the
        IMU-based estimates (5a, 5b) as the paper does to remove IMU offsets
        (section 4.1).  Off by default: it also removes slow true forces.
    wheel_gyroscopic: keep gamma x (J (w_l + w_r) e_y) in (5b) (docs/observers.md).
    rolling_effective_inertia: in rolling mode, use m_t + 2J/r^2 and
        I_z' + 2 J L^2 / r^2 (the ground traction that spins the passive wheels up is
        not a collision); ``False`` uses m_t and I_z' as the paper's (7a, 7c).
    """

    pd_form: str = "unit"
    wheel_form: str = "momentum"
    highpass: bool = False
    wheel_gyroscopic: bool = True
    rolling_effective_inertia: bool = True

    def __post_init__(self):
        if self.pd_form not in PD_FORMS:
            raise ValueError(f"ObserverConfig.pd_form: expected one of {PD_FORMS}, got {self.pd_form!r}")
        if self.wheel_form not in WHEEL_FORMS:
            raise ValueError(f"ObserverConfig.wheel_form: expected one of {WHEEL_FORMS}, got {self.wheel_form!r}")


class ObserverSample(NamedTuple):
    """One sensor sample, body frame (what ``step`` consumes).

    ``dtheta`` is the encoder increment since the previous sample in radians,
    2 pi (c[k] - c[k-1]) / counts_per_rev, formed from the integer counts outside the
    scan (``samples_from_arrays``); at the first sample, the mean increment of the
    first few intervals (``start_increment``: the observers start at the logged
    wheel rate).  ``f_in``, ``m_in``
    come from ``cio_jax.model.input_wrench(params, n)``.
    """

    accel: jnp.ndarray   # (3,) specific force [m/s^2]
    gyro: jnp.ndarray    # (3,) [rad/s]
    dtheta: jnp.ndarray  # (2,) [rad] left, right
    f_in: jnp.ndarray    # (3,) [N]
    m_in: jnp.ndarray    # (3,) [N m]
    mode: jnp.ndarray    # () 0 flying, 1 rolling
