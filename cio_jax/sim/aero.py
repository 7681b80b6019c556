"""Aerodynamic drag in the simulator: the wrench handed to the physics with the thrust.

Per control step (default 10 ms) and episode, from the state at the step's start
(attitude, CoM velocity, body rate) and the rotor speed of each physics substep
(``cio_jax.model.drag``):

* rotor drag, per rotor at its hub: ``-k_r |n_i| u_perp,i`` with ``u_i = v_air + omega x r_i``
  (the hub's air-relative velocity, its part perpendicular to the rotor axis), and
  the moment ``r_i x F_i`` of those forces about the CoM;
* body drag ``-1/2 rho C_d A |v_air| v_air`` (per body axis) at the CoM;

with ``v_air = R^T (v - wind)`` (the wind a constant world vector, ``SimConfig.wind``).
The sum is applied at the CoM as ``qfrc_applied`` on the free joint (world force,
body moment) for each substep, with that substep's rotor speeds: the thrust's rotor
speeds change per substep, the velocity is held over the step (drag's time constant,
1/mu ~ 3-20 s for the shipped vehicles, is hundreds of control steps).  The
accelerometer (MuJoCo's, from the simulated dynamics) sees it like any other force.

No drag (a vehicle without ``[drag]``, or ``SimConfig(drag=False)``): nothing here
runs and the simulator is bit for bit what it was before drag was modelled (tested).
With drag, the controller's yaw setpoint is limited to 90 deg ahead of the vehicle
(``limit_yaw_step``).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.geometry import quat_to_rot, yaw_from_quat
from cio_jax.model.drag import aero_force, rotor_drag_moment
from cio_jax.model.params import VehicleParams

#: the free joint's generalised forces carried per substep: world force (3), body moment (3)
WRENCH_DIM = 6


def check_wind(wind) -> tuple[float, float, float]:
    """The wind as a validated world-frame vector.

    Args:
        wind: three finite numbers [m/s] (world frame: x, y, z).

    Returns:
        The wind as a tuple of floats.

    Raises:
        ConfigError: not three finite numbers (field "wind").
    """
    try:
        w = tuple(float(x) for x in wind)
    except (TypeError, ValueError):
        raise ConfigError(f"expected three numbers [m/s] (world x, y, z), got {wind!r}", field="wind") from None
    if len(w) != 3 or not all(math.isfinite(x) for x in w):
        raise ConfigError(f"expected three finite numbers [m/s] (world x, y, z), got {wind!r}", field="wind")
    return w


def drag_enabled(cfg, settings) -> bool:
    """Whether the simulation applies aerodynamic drag: the vehicle has a ``[drag]`` table
    (``VehicleConfig.has_drag``) and the settings do not switch it off (``SimConfig.drag``).

    Args:
        cfg: the vehicle (``VehicleConfig``).
        settings: the ``SimConfig``.

    Returns:
        True when drag is simulated.

    Raises:
        ConfigError: a wind that is not three finite numbers, or a non-zero wind without
            drag (field "wind": it would have no effect).
    """
    wind = check_wind(settings.wind)
    on = bool(settings.drag) and bool(cfg.has_drag)
    if not on and any(w != 0.0 for w in wind):
        raise ConfigError("a wind needs aerodynamic drag: the vehicle has no [drag] table or drag is off",
                          field="wind")
    return on


def aero_wrench(p: VehicleParams, quat, qvel, n_sub, wind):
    """The drag wrench of one control step (JAX; vmapped over episodes by the caller).

    Args:
        p: the vehicle parameters.
        quat: (4,) unit attitude at the step's start.
        qvel: the free joint's velocity at the step's start (world linear velocity first,
            then the body angular velocity).
        n_sub: (S, n_rotors) rotor speed of each substep [rev/s].
        wind: (3,) world wind [m/s].

    Returns:
        ``(qfrc, force)``: (S, 6) generalised force on the free joint per substep
        (world force [N], body moment [N m]) and (S, 3) the force in the body frame of
        the step's start [N].
    """
    R = quat_to_rot(quat)
    v_air = R.T @ (qvel[:3] - wind)
    omega = qvel[3:6]
    f = aero_force(p, n_sub, v_air[None, :], omega[None, :])          # (S, 3) body
    m = rotor_drag_moment(p, n_sub, v_air[None, :], omega[None, :])    # (S, 3) body
    return jnp.concatenate([f @ R.T, m], axis=-1), f


#: the largest yaw step the controller is handed with drag on [rad] (``limit_yaw_step``)
MAX_YAW_STEP = math.pi / 2


def limit_yaw_step(quat, yaw_sp):
    """The yaw setpoint moved at most ``MAX_YAW_STEP`` from the current yaw (JAX).

    A yaw error of exactly 180 deg is the geometric attitude controller's singular
    point: its error vector vanishes there, for the tilt as well as the yaw, and the
    vehicle holds its attitude until something perturbs it.  Without drag the
    collisions' asymmetry always did; drag damps the vehicle into that balance (the
    Table 2 flight stalled for 4 s after a turn-around), so with drag the setpoint
    turns at most 90 deg ahead of the vehicle.  Without drag the controller is
    unchanged (bit for bit).

    Args:
        quat: (4,) unit attitude.
        yaw_sp: the mission's yaw setpoint [rad].

    Returns:
        The setpoint handed to the controller [rad].
    """
    yaw = yaw_from_quat(quat)
    err = jnp.arctan2(jnp.sin(yaw_sp - yaw), jnp.cos(yaw_sp - yaw))
    return yaw + jnp.clip(err, -MAX_YAW_STEP, MAX_YAW_STEP)


def control_with_wrench(ctrl, qfrc, nv: int) -> np.ndarray:
    """The rollout control vector ``[ctrl (nu), qfrc_applied (nv)]`` per substep (numpy).

    Args:
        ctrl: (E, S, nu) actuator controls.
        qfrc: (E, S, 6) the free joint's drag wrench (``aero_wrench``).
        nv: the model's degrees of freedom.

    Returns:
        (E, S, nu + nv): the free joint's six first, the wheels' zero.
    """
    E, S, nu = ctrl.shape
    out = np.zeros((E, S, nu + nv))
    out[..., :nu] = ctrl
    out[..., nu:nu + WRENCH_DIM] = qfrc
    return out


def aero_in_body(qpos, force_world) -> np.ndarray:
    """The recorded drag force (world, as applied over the sample's physics step) in the
    body frame of the sample: what the accelerometer sees on top of thrust and contact
    (numpy, float64).

    Args:
        qpos: (E, T, nq) the recorded configurations (attitude at 3:7).
        force_world: (E, T, 3) the recorded drag force, world frame [N].

    Returns:
        (E, T, 3) the force in the body frame [N].
    """
    q = np.asarray(qpos[..., 3:7], np.float64)
    R = np.asarray(quat_to_rot(q / np.linalg.norm(q, axis=-1, keepdims=True)))
    return np.einsum("etji,etj->eti", R, np.asarray(force_world, np.float64))


def interval_mean(force) -> np.ndarray:
    """The trapezoid interval mean (t[k-1], t[k]] of per-sample forces (E, T, 3), as
    ``interval_mean_contact_force`` averages the thrust (the first sample as is).

    Args:
        force: (E, T, 3).

    Returns:
        (E, T, 3).
    """
    f = np.asarray(force, np.float64)
    return np.concatenate([f[:, :1], 0.5 * (f[:, 1:] + f[:, :-1])], axis=1)
