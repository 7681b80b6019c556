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
import functools
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.geometry import quat_to_rot
from cio_jax.io import FlightLog, Truth
from cio_jax.model import CONTACT_SENSORS
from cio_jax.model.params import VehicleParams
from cio_jax.model.rotors import input_wrench
from cio_jax.sim.aero import aero_in_body, aero_wrench, limit_yaw_step
from cio_jax.sim.aero import interval_mean as aero_interval_mean
from cio_jax.sensors.models import SensorOutputs, SensorParams, SensorConfig, apply_sensors, interval_mean_imu
from cio_jax.sim import controller as ctl
from cio_jax.sim.mission import EpisodeMission, MissionState, setpoint

# sensordata layout (see cio_jax.model.mjcf): accel 3, gyro 3, enc 2, rate 2, then per
# contact sensor pair: [found, force(3), torque(3), pos(3)] + [normal(3)].
N_BASE = 10
PAIR = 13
SENSOR_DIM = N_BASE + PAIR * len(CONTACT_SENSORS)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings."""

    timestep: float = 0.002   # physics step [s]
    substeps: int = 5         # physics steps per control/sensor sample
    sensors: SensorConfig = SensorConfig()
    # aerodynamic drag (cio_jax.sim.aero): applied when the vehicle has a [drag] table,
    # unless switched off here; wind: constant, world frame [m/s] (needs drag)
    drag: bool = True
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)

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
                 em: EpisodeMission, st: CtrlState, t, qpos, qvel, sens, wind=None):
    """One episode's control step.  Returns (new state, ctrl (substeps, n), n at the end);
    with a ``wind`` (3,) (drag simulated, ``cio_jax.sim.aero``) also the drag wrench
    (substeps, 6) on the free joint (world force, body moment)."""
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
    if wind is not None:
        yaw_sp = limit_yaw_step(quat, yaw_sp)
    n_cmd, _ = ctl.command(p, gains, quat, qvel[:3], gyro, v_sp, yaw_sp, em.rolling)
    n_sub = ctl.motor_lag(p, st.rotor, n_cmd, dt, substeps)
    ctrl = p.c_t * n_sub**2
    if wind is None:
        return CtrlState(ms, n_sub[-1]), ctrl, n_sub[-1]
    qfrc, _ = aero_wrench(p, quat, qvel, n_sub, wind)
    return CtrlState(ms, n_sub[-1]), ctrl, n_sub[-1], qfrc


def batched_control_step(p, gains, kind, substeps, dt):
    f = lambda em, st, t, qpos, qvel, sens, wind=None: control_step(  # noqa: E731
        p, gains, kind, substeps, dt, em, st, t, qpos, qvel, sens, wind)
    return jax.vmap(f, in_axes=(0, 0, None, 0, 0, 0, None))


class Recording(NamedTuple):
    """Raw per-sample records (E, T, ...) from a backend, numpy."""

    time: np.ndarray     # (T,)
    qpos: np.ndarray     # (E, T, nq)
    qvel: np.ndarray     # (E, T, nv)
    sens: np.ndarray     # (E, T, SENSOR_DIM)
    rotor: np.ndarray    # (E, T, n)
    aero: np.ndarray | None = None   # (E, T, 3) drag force at each sample, world [N]; None: no drag


class CountedJit:
    """``jax.jit(fn, **options)`` that counts its traces (``traces``): compiled once per
    process, it must not be traced again for a new backend, seed or padded batch (tests).

    Args:
        fn: the function to compile.
        **options: ``jax.jit``'s options (``static_argnames``).
    """

    def __init__(self, fn, **options):
        self.traces = 0

        @functools.wraps(fn)
        def traced(*args, **kw):
            self.traces += 1   # runs at trace time only
            return fn(*args, **kw)

        self._jit = jax.jit(traced, **options)
        self.__doc__ = fn.__doc__

    def __call__(self, *args, **kw):
        return self._jit(*args, **kw)


@jax.jit
def truth_arrays(qpos, qvel, sens, flying):
    """Ground truth per sample from the recorded state and contact sensors (jitted:
    one fused pass instead of dozens of numpy temporaries).

    Args:
        qpos, qvel: (E, T, nq), (E, T, nv) recorded MuJoCo state.
        sens: (E, T, SENSOR_DIM) recorded sensors (contact block included).
        flying: (E,) bool: a floor contact is a collision while flying.

    Returns:
        A dict of truth arrays (position, body velocity, unit quaternion, contact force and
        moment, per-wheel contact force and point, in_collision, normal, floor_contact, ...).
    """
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


@functools.partial(jax.jit, static_argnames=("spec", "pwm_range"))
def episode_sensors(keys, spec: SensorConfig, sp: SensorParams, dt, accel, gyro, wheel_angle, rotor_speed,
                    quat, vehicle, pwm_range, counts_per_rev=None, velocity_world=None) -> SensorOutputs:
    """``apply_sensors`` with one key per episode (``keys`` (E, 2)): episode e's readings
    depend on its key and its true signals only, not on the batch it is simulated in.
    Jitted here once (the sensor parameters are traced; ``spec`` is static).

    Args:
        keys: (E, 2) per-episode keys (``episode_keys``).
        spec: the sensor spec (static).
        sp: the sensor parameters (traced).
        dt: the sample time [s].
        accel, gyro: (E, T, 3) true specific force and angular rate (body).
        wheel_angle: (E, T, 2) true wheel angles [rad].
        rotor_speed: (E, T, n) true rotor speeds [rev/s].
        quat: (E, T, 4) true attitude.
        vehicle: the vehicle parameters (PWM model).
        pwm_range: (pwm_min, pwm_max) (static).
        counts_per_rev: the encoder resolution (traced), or None for ``spec``'s.
        velocity_world: (E, T, 3) true world velocity (the integrating IMU), or None.

    Returns:
        The ``SensorOutputs`` (E, T, ...).
    """
    def one(k, a, g, w, n, q, v):
        so = apply_sensors(k, spec, sp, dt, a[None], g[None], w[None], n[None],
                           quat=None if q is None else q[None], vehicle=vehicle, pwm_range=pwm_range,
                           velocity_world=None if v is None else v[None], counts_per_rev=counts_per_rev)
        return jax.tree.map(lambda x: x[0], so)

    return jax.vmap(one)(keys, accel, gyro, wheel_angle, rotor_speed, quat, velocity_world)


@functools.partial(jax.jit, static_argnames=("decimation",))
def episode_encoder_counts(keys, wheel_angle, counts_per_rev, decimation: int = 1):
    """The encoder readings of ``episode_sensors`` alone (E, T, 2), for a traced
    ``counts_per_rev``: quantisation of the true wheel angles with episode e's count
    offset (the encoder part of its key), so that a sweep over encoder resolution
    re-runs only this, not the IMU/AHRS models.  Equal, count for count, to
    ``episode_sensors(...).encoder_counts`` with the same keys (tested).  Keep the wheel
    angles in float64: at 18 bits a float32 angle is too coarse for the count.

    Args:
        keys: (E, 2) per-episode keys (``episode_keys``).
        wheel_angle: (E, T, 2) true wheel angles [rad] (float64).
        counts_per_rev: the encoder resolution (traced).
        decimation: hold each count this many samples (static).

    Returns:
        (E, T, 2) integer counts.
    """
    def one(k, w):
        ke = jax.random.split(k, 5)[2]   # apply_sensors: ka, kg, ke, kn, kq = split(key, 5)
        offset = jax.random.uniform(ke, (1, 1, 2), w.dtype)
        c = jnp.floor(w[None] * (counts_per_rev / (2 * jnp.pi)) + offset)
        c = c.astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)[0]
        if decimation > 1:
            c = c[(jnp.arange(c.shape[0]) // decimation) * decimation]
        return c

    return jax.vmap(one)(keys, wheel_angle)


def episode_keys(seed: int, start: int, stop: int):
    """Sensor-noise keys of episodes [start, stop) of the stream ``seed``: episode i's key
    is ``fold_in(PRNGKey(seed), i)``.  (Jitted once per (seed, stop - start), the start
    traced: the eager vmap re-traced on every call, ~50 ms a chunk, and cost ~0.35 s on
    a process's first.)

    Args:
        seed: the stream's seed.
        start, stop: the episodes [start, stop).

    Returns:
        (stop - start, 2) keys.
    """
    return _episode_keys(int(seed), jnp.asarray(start, jnp.uint32), int(stop) - int(start))


@functools.partial(jax.jit, static_argnums=(0, 2))
def _episode_keys(seed: int, start, n: int):
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(start + jnp.arange(n, dtype=jnp.uint32))


def _pad_rows(x, n: int):
    """Pad axis 0 of x to n rows (repeating row 0) so that jitted functions see one shape."""
    x = np.asarray(x)
    if x.shape[0] >= n:
        return x
    return np.concatenate([x, np.repeat(x[:1], n - x.shape[0], axis=0)])


def aligned_zeros(shape, dtype=np.float64, align: int = 64) -> np.ndarray:
    """``np.zeros`` whose data starts on an ``align``-byte boundary.  JAX's CPU client
    takes such an array (C-contiguous, of its dtype) by ``jax.device_put`` without
    copying it; NumPy's own large allocations start 16 bytes past a page, and copying a
    recording of 1024 episodes (260 MB) into XLA buffers cost ~0.27 s, mostly page
    faults (BENCHMARKS.md)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64))
    buf = np.zeros(n * dtype.itemsize + align, np.uint8)
    off = (-buf.ctypes.data) % align
    return buf[off:off + n * dtype.itemsize].view(dtype).reshape(shape)


def _device64(x):
    """x as a float64 device array, zero-copy where x allows it (see ``aligned_zeros``).
    Call inside ``jax.enable_x64(True)``."""
    return jax.device_put(np.asarray(x, np.float64))


def recording_truth(rec: Recording, batch, pad_to: int | None = None):
    """Ground truth (``cio_jax.io.Truth``, numpy float64) of a backend recording.

    Args:
        rec: the backend's ``Recording``.
        batch: the episodes' ``EpisodeBatch`` (flying or rolling).
        pad_to: pad the batch to this many episodes for the jitted pass (one shape per chunk).

    Returns:
        The ``Truth`` of the E recorded episodes.
    """
    E = rec.qpos.shape[0]
    P = max(E, pad_to or E)
    pad = lambda x: _pad_rows(x, P)  # noqa: E731
    with jax.enable_x64(True):  # truth is float64 whatever the caller's JAX setting
        tr = truth_arrays(*(_device64(pad(x)) for x in (rec.qpos, rec.qvel, rec.sens)),
                           jnp.asarray(pad(batch.rolling < 0.5)))
        tr = {k: np.asarray(v)[:E] for k, v in tr.items()}
    quat = tr.pop("quat_unit")
    aero = None if rec.aero is None else aero_in_body(rec.qpos, rec.aero)
    return Truth(quat=quat, aero_force=aero, **tr)


class TrueSignals(NamedTuple):
    """What the sensor models read (E, T, ...), numpy: specific force and angular rate
    (body), wheel angles [rad], rotor speeds [rev/s], attitude, flight mode."""

    accel: np.ndarray
    gyro: np.ndarray
    wheel_angle: np.ndarray
    rotor_speed: np.ndarray
    quat: np.ndarray
    mode: np.ndarray     # (E, T) int8, 0 flying / 1 rolling
    velocity_world: np.ndarray  # (E, T, 3) [m/s], for the integrating IMU (sensors.sampling)


def true_signals(rec: Recording, batch, truth) -> TrueSignals:
    """The sensor models' inputs from a recording (to re-run the sensors on recorded truth)."""
    E, T = rec.qpos.shape[:2]
    return TrueSignals(rec.sens[..., 0:3], rec.sens[..., 3:6], rec.sens[..., 6:8], rec.rotor, truth.quat,
                       np.broadcast_to(batch.rolling[:, None], (E, T)).astype(np.int8), rec.qvel[..., :3])


def interval_mean_contact_force(cfg, dt, quat, rec: Recording, pad_to: int | None = None) -> np.ndarray:
    """Truth contact force averaged over each sample interval (E, T, 3), body frame:
    m_t × (true interval-mean specific force) − (rotor force, trapezoid), float64.
    The system momentum is m_t v (the wheels sit symmetrically about the CoM), so
    this is exact up to the thrust's variation within an interval; summed × T_s over
    an event it is the event's impulse whatever the sampling phase."""
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.params())
        E = rec.qpos.shape[0]
        pad = lambda x: _pad_rows(x, max(E, pad_to or E))  # noqa: E731  (one compiled shape per chunk size)
        f = np.asarray(_interval_mean_contact(jnp.asarray(dt, jnp.float64), _device64(pad(quat)),
                                              _device64(pad(rec.qvel)), _device64(pad(rec.sens)),
                                              _device64(pad(rec.rotor)), p))[:E]
    # the drag is an external force too, but not a contact's (the truth's aero_force)
    return f if rec.aero is None else f - aero_interval_mean(aero_in_body(rec.qpos, rec.aero))


@jax.jit
def _interval_mean_contact(dt, quat, qvel, sens, rotor, p):
    """``interval_mean_contact_force``'s arithmetic, one fused pass (the recording's
    whole arrays in, sliced here: no strided copies on the way in)."""
    f_pt = sens[..., 0:3]
    f_sf, _ = interval_mean_imu(dt, quat, qvel[..., :3], f_pt, f_pt)
    f_in, _ = input_wrench(p, rotor)
    f_in_mean = jnp.concatenate([f_in[:, :1], 0.5 * (f_in[:, 1:] + f_in[:, :-1])], axis=1)
    return p.total_mass * f_sf - f_in_mean


def to_flightlog(rec: Recording, batch, cfg, settings: SimConfig, sensor_params: SensorParams, key,
                 generator: dict, pad_to: int | None = None):
    """Ground truth + sensor models -> a FlightLog (numpy, float64).

    ``key``: one key per episode (E, 2) (``episode_keys``: readings independent of the
    batching), or a single key, split into E.  ``pad_to``: pad the batch to this many
    episodes for the jitted truth and sensor passes (a ragged last chunk does not
    recompile); the result has E episodes either way.

    Args:
        rec: the backend's ``Recording``.
        batch: the episodes' ``EpisodeBatch``.
        cfg: the vehicle.
        settings: the simulation settings (sample time, sensor spec).
        sensor_params: the sensor models' parameters.
        key: (E, 2) per-episode keys, or one key.
        generator: the generator record (stored as JSON in the log).
        pad_to: the padded batch size, or None.

    Returns:
        The ``FlightLog``.
    """
    E, T = rec.qpos.shape[:2]
    P = max(E, pad_to or E)
    keys = jnp.asarray(key)
    if keys.ndim == 1:
        keys = jax.random.split(keys, E)
    pad = lambda x: _pad_rows(x, P)  # noqa: E731
    cut = lambda x: None if x is None else np.asarray(x)[:E]  # noqa: E731
    truth = recording_truth(rec, batch, pad_to)
    quat = truth.quat
    sens = rec.sens
    dt = settings.sample_time
    truth = dataclasses.replace(truth, contact_force_mean=interval_mean_contact_force(cfg, dt, quat, rec, pad_to))
    # The sensors read MuJoCo's attitude normalised in NumPy (elementwise): the jitted
    # truth pass vectorises over the (padded) batch, and its last-bit differences would
    # be amplified by the interval means' delta angles, breaking "an episode depends on
    # (seed, index) only".
    q_raw = np.asarray(rec.qpos[..., 3:7], np.float64)
    q_sens = q_raw / np.linalg.norm(q_raw, axis=-1, keepdims=True)
    so = episode_sensors(jnp.asarray(pad(np.asarray(keys))), settings.sensors, sensor_params, jnp.asarray(dt),
                         jnp.asarray(pad(sens[..., 0:3])), jnp.asarray(pad(sens[..., 3:6])),
                         jnp.asarray(pad(sens[..., 6:8])), jnp.asarray(pad(rec.rotor)),
                         jnp.asarray(pad(q_sens)), cfg.params(),
                         (float(cfg.pwm.pwm_min), float(cfg.pwm.pwm_max)),
                         velocity_world=jnp.asarray(pad(rec.qvel[..., :3])))
    so = SensorOutputs(*(cut(x) for x in so))
    opt = lambda x: None if x is None else np.asarray(x, np.float64)
    time = np.broadcast_to(rec.time[None, :], (E, T)).astype(np.float64)
    return FlightLog(
        time=np.ascontiguousarray(time), accel=np.asarray(so.accel, np.float64), gyro=np.asarray(so.gyro, np.float64),
        mode=np.broadcast_to(batch.rolling[:, None], (E, T)).astype(np.int8),
        encoder_counts=np.asarray(so.encoder_counts).astype(np.int64), counts_per_rev=settings.sensors.counts_per_rev,
        rotor_speed=opt(so.rotor_speed), rotor_pwm=opt(so.rotor_pwm), attitude=opt(so.attitude),
        truth=truth, vehicle_toml=cfg.to_toml(),
        generator_json=json.dumps(generator), source="sim")
