"""Flight controller (paper Fig. 6), pure JAX.

velocity setpoint (world) -> desired force -> attitude -> body rates -> wrench
-> allocation -> rotor-speed commands -> first-order motor lag.

It flies the simulated scenarios from the true state (like a motion-capture loop);
the estimators under test never see its internals.  ``step`` is a pure function of
arrays, so it runs inside MJX's scan and vectorised (vmap) between native chunks.

Rolling mode: the wheels carry the weight; the vertical thrust is held at
``rolling_lift`` times m_t g and only the horizontal velocity is controlled (the body
pitches about the axle to tilt the thrust).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.geometry import quat_to_rot, yaw_from_quat
from cio_jax.model.params import VehicleParams, system_inertia
from cio_jax.model.rotors import GRAVITY, allocate


class ControllerGains(NamedTuple):
    vel: jnp.ndarray          # (3,) velocity P gains [1/s]
    att: jnp.ndarray          # (3,) attitude gains [1/s^2] (scaled by inertia)
    rate: jnp.ndarray         # (3,) body-rate gains [1/s]
    max_tilt: jnp.ndarray     # [rad]
    max_accel: jnp.ndarray    # horizontal acceleration limit [m/s^2]
    rolling_lift: jnp.ndarray  # fraction of m_t g carried by the rotors when rolling
    max_yaw_rate: jnp.ndarray  # [rad/s]
    yaw_authority: jnp.ndarray  # fraction of the hover yaw authority the yaw loop may use

    @classmethod
    def default(cls, dtype=None):
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        return cls(vel=f([2.0, 2.0, 2.5]), att=f([60.0, 60.0, 20.0]), rate=f([14.0, 14.0, 8.0]),
                   max_tilt=f(0.6), max_accel=f(4.0), rolling_lift=f(0.55), max_yaw_rate=f(1.0),
                   yaw_authority=f(0.4))


def _vee(m: jnp.ndarray) -> jnp.ndarray:
    return jnp.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], axis=-1)


def command(p: VehicleParams, g: ControllerGains, quat, vel_world, gyro, v_sp, yaw_sp, rolling) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Rotor-speed command (n,) and the saturation flag for one vehicle.

    ``rolling`` is a 0/1 array: blended branchlessly.
    """
    R = quat_to_rot(quat)
    m = p.total_mass
    acc = g.vel * (v_sp - vel_world)
    h = acc[:2]
    hn = jnp.sqrt(jnp.sum(h**2) + 1e-12)
    h = h * jnp.minimum(1.0, g.max_accel / hn)
    az_fly = acc[2] + GRAVITY
    az_roll = g.rolling_lift * GRAVITY
    az = rolling * az_roll + (1.0 - rolling) * az_fly
    f_des = m * jnp.concatenate([h, az[None]])
    # Limit the tilt of the desired thrust direction.
    fz = jnp.maximum(f_des[2], 0.2 * m * GRAVITY)
    fh = f_des[:2]
    fhn = jnp.sqrt(jnp.sum(fh**2) + 1e-12)
    fh = fh * jnp.minimum(1.0, fz * jnp.tan(g.max_tilt) / fhn)
    f_des = jnp.concatenate([fh, fz[None]])
    z_des = f_des / jnp.linalg.norm(f_des)
    x_c = jnp.stack([jnp.cos(yaw_sp), jnp.sin(yaw_sp), jnp.zeros_like(yaw_sp)])
    y_des = jnp.cross(z_des, x_c)
    y_des = y_des / jnp.linalg.norm(y_des)
    x_des = jnp.cross(y_des, z_des)
    R_des = jnp.stack([x_des, y_des, z_des], axis=-1)
    e_R = 0.5 * _vee(R_des.T @ R - R.T @ R_des)
    thrust = jnp.dot(f_des, R[:, 2])
    I = jnp.diagonal(system_inertia(p))
    w_des = -g.att / g.rate * e_R
    # yaw has little authority (rotor drag torques): limit its rate and moment so that a
    # yaw manoeuvre never saturates the rotors needed for thrust, roll and pitch
    w_des = w_des.at[2].set(jnp.clip(w_des[2], -g.max_yaw_rate, g.max_yaw_rate))
    moment = I * g.rate * (w_des - gyro) + jnp.cross(gyro, I * gyro)
    yaw_cap = g.yaw_authority * 8.0 * p.c_q * (p.total_mass * GRAVITY / (8.0 * p.c_t))
    moment = moment.at[2].set(jnp.clip(moment[2], -yaw_cap, yaw_cap))
    alloc = allocate(p, jnp.concatenate([thrust[None], moment]))
    return alloc.speed, alloc.saturated


def motor_lag(p: VehicleParams, n: jnp.ndarray, n_cmd: jnp.ndarray, dt: jnp.ndarray, substeps: int) -> jnp.ndarray:
    """Exact first-order lag over ``substeps`` physics steps of ``dt`` each.

    Returns (substeps, n_rotors): the rotor speed at the end of each substep.
    """
    a = jnp.exp(-dt / p.motor_time_constant)
    k = jnp.arange(1, substeps + 1, dtype=n.dtype)
    return n_cmd[None, :] + (n - n_cmd)[None, :] * (a ** k)[:, None]


yaw_of = yaw_from_quat


batched_command = jax.vmap(command, in_axes=(None, None, 0, 0, 0, 0, 0, 0))
