"""What both backends share: the control step between physics chunks, sensor-data
layout, and the assembly of ground truth and sensor readings into a FlightLog.

One control step = ``substeps`` physics steps (default 5 x 2 ms = the 10 ms sensor
period).  Per control step, for each episode: the mission picks a velocity setpoint
from the true state, the controller computes rotor-speed commands, the motor lag
gives the rotor speed at each physics substep, and ``ctrl`` (= thrust C_T n^2 per
rotor) is handed to the physics for those substeps.  Samples are taken at the end
of each control step, at the instant before its last physics substep (MuJoCo
evaluates sensors and contact forces at the start of a step): sample k is at
t = (k + 1) T_s - dt, and the state, the IMU and the contact truth all refer to it.
"""

from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.geometry import quat_to_rot
from cio_jax.model.mjcf import CONTACT_SENSORS
from cio_jax.model.params import VehicleParams
from cio_jax.model.rotors import input_wrench
from cio_jax.sensors.models import SensorParams, SensorSpec, apply_sensors, interval_mean_imu
from cio_jax.sim import controller as ctl
from cio_jax.sim.mission import EpisodeMission, MissionState, setpoint

# sensordata layout (see cio_jax.model.mjcf): accel 3, gyro 3, enc 2, rate 2, then per
# contact sensor pair: [found, force(3), torque(3), pos(3)] + [normal(3)].
N_BASE = 10
PAIR = 13
SENSOR_DIM = N_BASE + PAIR * len(CONTACT_SENSORS)


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """Static simulation settings."""

    timestep: float = 0.002   # physics step [s]
    substeps: int = 5         # physics steps per control/sensor sample
    sensors: SensorSpec = SensorSpec()

    @property
    def sample_time(self) -> float:
        return self.timestep * self.substeps


def contact_pairs(sens):
    """Split contact sensor data (..., SENSOR_DIM) into a dict of (..., 2 wheels, ...) arrays
    for the obstacle (``obs``) and floor partners."""
    xp = np if isinstance(sens, np.ndarray) else jnp
    c = sens[..., N_BASE:].reshape(sens.shape[:-1] + (2, 2, PAIR))  # wheel, partner, data
    out = {}
    for j, partner in enumerate(("obs", "floor")):
        d = c[..., j, :]
        force = -d[..., 1:4]
        # a contact inside the margin with no force is not a contact
        found = (d[..., 0] > 0.5) & (xp.sum(force**2, axis=-1) > 1e-12)
        out[partner] = dict(found=found, force=force, torque=-d[..., 4:7], pos=d[..., 7:10],
                            normal=-d[..., 10:13])
    return out


class CtrlState(NamedTuple):
    mission: MissionState
    rotor: jnp.ndarray   # (n,) actual rotor speeds [rev/s]


def control_step(p: VehicleParams, gains: ctl.ControllerGains, kind: int, substeps: int, dt,
                 em: EpisodeMission, st: CtrlState, t, qpos, qvel, sens):
    """One episode's control step.  Returns (new state, ctrl (substeps, n), n at the end)."""
    pos, quat = qpos[:3], qpos[3:7]
    quat = quat / jnp.linalg.norm(quat)
    gyro = qvel[3:6]
    c = contact_pairs(sens)["obs"]
    found = c["found"]                               # (2,)
    fmag = jnp.linalg.norm(c["force"], axis=-1) * found
    w = jnp.argmax(fmag)
    contact = jnp.any(found)
    normal = jnp.where(contact, c["normal"][w], jnp.zeros(3, qpos.dtype))
    v_sp, yaw_sp, ms = setpoint(kind, em, st.mission, t, pos, contact, normal)
    n_cmd, _ = ctl.command(p, gains, quat, qvel[:3], gyro, v_sp, yaw_sp, em.rolling)
    n_sub = ctl.motor_lag(p, st.rotor, n_cmd, dt, substeps)
    ctrl = p.c_t * n_sub**2
    return CtrlState(ms, n_sub[-1]), ctrl, n_sub[-1]


def batched_control_step(p, gains, kind, substeps, dt):
    f = lambda em, st, t, qpos, qvel, sens: control_step(p, gains, kind, substeps, dt, em, st, t, qpos, qvel, sens)
    return jax.vmap(f, in_axes=(0, 0, None, 0, 0, 0))


class Recording(NamedTuple):
    """Raw per-sample records (E, T, ...) from a backend, numpy."""

    time: np.ndarray     # (T,)
    qpos: np.ndarray     # (E, T, nq)
    qvel: np.ndarray     # (E, T, nv)
    sens: np.ndarray     # (E, T, SENSOR_DIM)
    rotor: np.ndarray    # (E, T, n)


@jax.jit
def _truth_arrays(qpos, qvel, sens, flying):
    """Ground truth per sample from the recorded state and contact sensors (jitted:
    one fused pass instead of dozens of numpy temporaries)."""
    quat = qpos[..., 3:7] / jnp.linalg.norm(qpos[..., 3:7], axis=-1, keepdims=True)
    R = quat_to_rot(quat)                                              # (E, T, 3, 3)

    def to_body(v):  # Rᵀ v per sample, for (E, T, 3) or (E, T, W, 3)
        return jnp.einsum("etji,etj->eti", R, v) if v.ndim == 3 else jnp.einsum("etji,etwj->etwi", R, v)

    pos = qpos[..., :3]
    c = contact_pairs(sens)
    f_obs = c["obs"]["force"] * c["obs"]["found"][..., None]
    f_flr = c["floor"]["force"] * c["floor"]["found"][..., None]
    t_obs = c["obs"]["torque"] * c["obs"]["found"][..., None]
    t_flr = c["floor"]["torque"] * c["floor"]["found"][..., None]
    r_obs = c["obs"]["pos"] - pos[:, :, None, :]
    r_flr = c["floor"]["pos"] - pos[:, :, None, :]
    m_world = jnp.sum(jnp.cross(r_obs, f_obs) + t_obs + jnp.cross(r_flr, f_flr) + t_flr, axis=-2)
    f_wheel = to_body(f_obs + f_flr)                                   # (E, T, 2, 3)
    pt_world = jnp.where(c["obs"]["found"][..., None], r_obs,
                         jnp.where(c["floor"]["found"][..., None], r_flr, 0.0))
    # A collision is any contact with an obstacle, and, while flying, with the floor
    # (a touchdown is a collision for the estimator; rolling on it is not).
    floor_coll = c["floor"]["found"] & flying[:, None, None]
    in_coll = jnp.any(c["obs"]["found"] | floor_coll, axis=-1)
    cand_f = jnp.concatenate([jnp.linalg.norm(f_obs, axis=-1), jnp.linalg.norm(f_flr, axis=-1) * floor_coll], axis=-1)
    cand_n = jnp.concatenate([c["obs"]["normal"], c["floor"]["normal"]], axis=-2)
    w = jnp.argmax(cand_f, axis=-1)
    n_world = jnp.take_along_axis(cand_n, w[..., None, None], axis=-2)[..., 0, :]
    n_world = jnp.where(in_coll[..., None], n_world, 0.0)
    return dict(
        position=pos, velocity=to_body(qvel[..., :3]), quat_unit=quat, angular_velocity=qvel[..., 3:6],
        wheel_angle=qpos[..., 7:9], wheel_rate=qvel[..., 6:8],
        contact_force=jnp.sum(f_wheel, axis=-2), contact_moment=to_body(m_world),
        wheel_contact_force=f_wheel, wheel_contact_point=to_body(pt_world), in_collision=in_coll,
        normal=to_body(n_world), floor_contact=jnp.any(c["floor"]["found"], axis=-1))


def interval_mean_contact_force(cfg, dt, quat, rec: Recording) -> np.ndarray:
    """Truth contact force averaged over each sample interval (E, T, 3), body frame:
    m_t × (true interval-mean specific force) − (rotor force, trapezoid), float64.
    The system momentum is m_t v (the wheels sit symmetrically about the CoM), so
    this is exact up to the thrust's variation within an interval; summed × T_s over
    an event it is the event's impulse whatever the sampling phase."""
    with jax.enable_x64(True):
        q = jnp.asarray(quat, jnp.float64)
        vw = jnp.asarray(rec.qvel[..., :3], jnp.float64)
        f_pt = jnp.asarray(rec.sens[..., 0:3], jnp.float64)
        f_sf, _ = interval_mean_imu(jnp.asarray(dt, jnp.float64), q, vw, f_pt, f_pt)
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.params())
        f_in, _ = input_wrench(p, jnp.asarray(rec.rotor, jnp.float64))
        f_in_mean = jnp.concatenate([f_in[:, :1], 0.5 * (f_in[:, 1:] + f_in[:, :-1])], axis=1)
        return np.asarray(p.total_mass * f_sf - f_in_mean)


def to_flightlog(rec: Recording, batch, cfg, settings: SimSettings, sensor_params: SensorParams, key,
                 generator: dict):
    """Ground truth + sensor models -> a FlightLog (numpy, float64)."""
    from cio_jax.io import FlightLog, Truth

    E, T = rec.qpos.shape[:2]
    with jax.enable_x64(True):  # truth is float64 whatever the caller's JAX setting
        tr = _truth_arrays(*(jnp.asarray(x, jnp.float64) for x in (rec.qpos, rec.qvel, rec.sens)),
                           jnp.asarray(batch.rolling < 0.5))
        tr = {k: np.asarray(v) for k, v in tr.items()}
    quat = tr.pop("quat_unit")
    truth = Truth(quat=quat, **tr)
    sens = rec.sens
    dt = settings.sample_time
    truth = dataclasses.replace(truth, contact_force_mean=interval_mean_contact_force(cfg, dt, quat, rec))
    so = apply_sensors(key, settings.sensors, sensor_params, jnp.asarray(dt), jnp.asarray(sens[..., 0:3]),
                       jnp.asarray(sens[..., 3:6]), jnp.asarray(sens[..., 6:8]), jnp.asarray(rec.rotor),
                       quat=jnp.asarray(quat), vehicle=cfg.params(), pwm_range=(cfg.pwm.pwm_min, cfg.pwm.pwm_max),
                       velocity_world=jnp.asarray(rec.qvel[..., :3]))
    opt = lambda x: None if x is None else np.asarray(x, np.float64)
    time = np.broadcast_to(rec.time[None, :], (E, T)).astype(np.float64)
    return FlightLog(
        time=np.ascontiguousarray(time), accel=np.asarray(so.accel, np.float64), gyro=np.asarray(so.gyro, np.float64),
        mode=np.broadcast_to(batch.rolling[:, None], (E, T)).astype(np.int8),
        encoder_counts=np.asarray(so.encoder_counts).astype(np.int64), counts_per_rev=settings.sensors.counts_per_rev,
        rotor_speed=opt(so.rotor_speed), rotor_pwm=opt(so.rotor_pwm), attitude=opt(so.attitude),
        truth=truth, vehicle_toml=cfg.to_toml(),
        generator_json=json.dumps(generator), source="sim")
