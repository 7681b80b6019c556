"""One control step of the closed loop for one episode (``make_loop``: vmapped over
the batch and jitted by ``ClosedLoop``): sensor readings from the true sample (the
noise drawn up front, ``draw_noise``), the observers + detector, the filter, the
planner and the flight controller.  docs/navigation.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfInputs, InsInputs, make_ekf, make_ins, quat_from_rpy, rot_from_rpy
from cio_jax.geometry import quat_to_rot
from cio_jax.model import input_wrench
from cio_jax.navigation.loop_config import WHEEL_GUARD_S, LoopConfig, LoopParams
from cio_jax.navigation.planner import Estimates, Events, PlannerParams, make_planner
from cio_jax.observers import ObserverSample
from cio_jax.pipeline import make_estimator
from cio_jax.sensors import SensorParams, SensorConfig, apply_sensors, interval_mean_imu, mahony_step
from cio_jax.sim import controller as ctl
from cio_jax.sim import truth_arrays

class Raw(NamedTuple):
    """One episode's true sample: MuJoCo state + sensors, rotor speed."""

    qpos: jnp.ndarray
    qvel: jnp.ndarray
    sens: jnp.ndarray    # (SENSOR_DIM,)
    rotor: jnp.ndarray   # (n,) true rotor speed at the end of the chunk


class Noise(NamedTuple):
    """One episode's sensor noise at one sample (drawn up front, ``draw_noise``)."""

    accel: jnp.ndarray   # (3,) bias + white
    gyro: jnp.ndarray    # (3,)
    rotor: jnp.ndarray   # (n,)
    ahrs: jnp.ndarray    # (3,) small rotation vector ("noise" AHRS)
    enc_offset: jnp.ndarray  # (2,) code-wheel phase in counts, constant per episode
    heading: jnp.ndarray  # () heading-reference error [rad] (Mahony AHRS: white + per-episode offset)




class Reading(NamedTuple):
    accel: jnp.ndarray
    gyro: jnp.ndarray
    counts: jnp.ndarray      # (2,) int
    rotor_speed: jnp.ndarray
    attitude: jnp.ndarray    # (4,)


class Carry(NamedTuple):
    est: object          # EstimatorState (observers + detector)
    c_prev: jnp.ndarray  # (2,) previous encoder counts
    ekf: object          # EkfState
    ahrs_q: jnp.ndarray  # (4,) Mahony AHRS attitude
    ahrs_b: jnp.ndarray  # (3,) its gyro-bias estimate
    prev_q: jnp.ndarray  # (4,) true attitude at the previous sample (interval-mean IMU)
    prev_vw: jnp.ndarray  # (3,) true world velocity at the previous sample
    in_event: jnp.ndarray  # detector in-event at the previous sample
    normal: jnp.ndarray    # its normal (body)
    planner: object
    rotor: jnp.ndarray   # true rotor speed (motor lag state)
    coll_prev: jnp.ndarray  # truth in-collision at the previous sample
    frozen_v: jnp.ndarray   # (3,) world velocity held by the frozen estimator
    frozen_q: jnp.ndarray   # (4,) attitude held
    since_event: jnp.ndarray  # () samples since the detector was last in an event (wheel guard)


class Record(NamedTuple):
    """What one control step records per episode."""

    position: jnp.ndarray     # (3,) truth, world
    vel_true: jnp.ndarray     # (3,) world
    vel_est: jnp.ndarray      # (3,) world, as the controller sees it
    vel_ref: jnp.ndarray      # (3,) planner reference, world
    in_collision: jnp.ndarray  # () truth
    normal_true: jnp.ndarray  # (3,) world
    onset: jnp.ndarray        # () the event the planner reacted to
    in_event: jnp.ndarray     # () detector
    normal_hat: jnp.ndarray   # (3,) detector, body
    tilt: jnp.ndarray         # () [rad]
    quat_true: jnp.ndarray    # (4,)
    x_ekf: jnp.ndarray        # the filter's state: INS (16,) [p, v, q, b_a, b_g] (the default); EKF (21,)
    #                           with bias states, (15,) without.  In the pre-mission rest: the INS's
    #                           estimate computed at take-off (the rest's samples through ``run_ins``)
    reading: Reading
    vphase: jnp.ndarray
    accel_point: jnp.ndarray  # (3,) true instantaneous specific force (MuJoCo's sensor)
    gyro_point: jnp.ndarray   # (3,)
    wheel_angle: jnp.ndarray  # (2,) true wheel angles
    rotor_true: jnp.ndarray   # (n,) true rotor speed
    ins_in: InsInputs         # what the INS got at this sample (zupt: False; the rest's are set at take-off)


def _counts_dtype():
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


def true_imu(raw: Raw, prev_q, prev_vw, first, dt, sampling: str):
    """True accelerometer / gyro signal of one sample: the instantaneous values
    ("point") or, as ``sensors.apply_sensors`` does by default, the interval means
    from the previous sample's truth (``interval_mean_imu``; the first sample: point)."""
    a_pt, w_pt = raw.sens[0:3], raw.sens[3:6]
    if sampling == "point":
        return a_pt, w_pt
    q = raw.qpos[3:7] / jnp.linalg.norm(raw.qpos[3:7])
    vw = raw.qvel[:3]                      # a free joint's linear velocity is in the world frame
    quat = jnp.stack([prev_q, q])[None]
    vel = jnp.stack([prev_vw, vw])[None]
    a2, w2 = interval_mean_imu(dt, quat, vel, jnp.stack([a_pt, a_pt])[None], jnp.stack([w_pt, w_pt])[None])
    return jnp.where(first, a_pt, a2[0, 1]), jnp.where(first, w_pt, w2[0, 1])


def read_sensors(raw: Raw, noise: Noise, sp: SensorParams, cpr: int, imu=None) -> Reading:
    """The sensor models of ``sensors.apply_sensors`` for one sample (noise given);
    ``imu``: the true (accel, gyro) (default: point values).  The attitude is the
    "noise" AHRS (the Mahony one is stepped by the loop)."""
    a_true, w_true = imu if imu is not None else (raw.sens[0:3], raw.sens[3:6])
    accel = jnp.clip(a_true + noise.accel, -sp.accel_range, sp.accel_range)
    gyro = jnp.clip(w_true + noise.gyro, -sp.gyro_range, sp.gyro_range)
    counts = jnp.floor(raw.sens[6:8] * (cpr / (2 * jnp.pi)) + noise.enc_offset).astype(_counts_dtype())
    n = jnp.maximum(raw.rotor + noise.rotor, 0.0)
    q = raw.qpos[3:7] / jnp.linalg.norm(raw.qpos[3:7])
    dq = jnp.concatenate([jnp.ones(1, q.dtype), 0.5 * noise.ahrs])
    dq = dq / jnp.linalg.norm(dq)
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = dq
    att = jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    att = att * jnp.sign(att[0] + 1e-30)
    return Reading(accel, gyro, counts, n, att)


@functools.partial(jax.jit, static_argnames=("spec", "E", "T", "n_rotors", "dtype"))
def draw_noise(key, spec: SensorConfig, sp: SensorParams, dt: float, E: int, T: int, n_rotors: int, dtype) -> Noise:
    """Noise sequences (E, T, ...) with the offline sensor model: the IMU's comes
    from ``apply_sensors`` on zero signals (bias + white, same key layout)."""
    z3 = jnp.zeros((E, T, 3), dtype)
    so = apply_sensors(key, dataclasses.replace(spec, ahrs=False, rotor="speed", sampling="point"), sp._replace(
        accel_range=jnp.asarray(jnp.inf, dtype), gyro_range=jnp.asarray(jnp.inf, dtype)),
        jnp.asarray(dt, dtype), z3, z3, jnp.zeros((E, T, 2), dtype), jnp.zeros((E, T, n_rotors), dtype))
    ka, kg, ke, kn, kq = jax.random.split(key, 5)
    offset = jax.random.uniform(ke, (E, 1, 2), dtype)
    rotor = jax.random.normal(kn, (E, T, n_rotors), dtype) * sp.rotor_speed_sigma
    ahrs = jax.random.normal(kq, (E, T, 3), dtype) * sp.ahrs_sigma
    kq2, kb = jax.random.split(kq)   # apply_sensors' Mahony heading reference
    heading = (jax.random.normal(kq2, (E, T), dtype) * sp.ahrs_heading_sigma
               + jax.random.normal(kb, (E, 1), dtype) * sp.ahrs_heading_bias0)
    return Noise(so.accel, so.gyro, rotor, ahrs, jnp.broadcast_to(offset, (E, T, 2)), heading)


def episode_truth(raw: Raw, flying: bool = True):
    """Truth at one sample (position, world velocity, quat, contact, world normal),
    from ``sim.core``'s truth assembly (the same as in simulated logs; rolling, floor
    contact is not a collision)."""
    tr = truth_arrays(raw.qpos[None, None], raw.qvel[None, None], raw.sens[None, None],
                       jnp.full(1, flying, bool))
    tr = jax.tree_util.tree_map(lambda a: a[0, 0], tr)
    R = quat_to_rot(tr["quat_unit"])
    return tr["position"], R @ tr["velocity"], tr["quat_unit"], tr["in_collision"], R @ tr["normal"], tr["velocity"]


def make_loop(config: LoopConfig, cfg):
    """``(init, step)`` of the loop for one episode (vmap them over the batch).

    ``init(raw0, noise0, lp, pp, forward, yaw, side, x0, P0) -> Carry`` and
    ``step(carry, raw, noise, lp, pp, t, k, aid_on) -> (carry, ctrl (substeps, n), Record)`` (``aid_on``
    (T,) bool: the samples at which the INS fuses the AHRS, ``aid_mask``).

    Args:
        config: the loop's static configuration.
        cfg: the vehicle (rest rotor speed).

    Returns:
        ``(init, step)`` as above.
    """
    est = make_estimator(config.detection)
    use_ins = config.filter == "ins"
    if use_ins:   # the same step as offline (ekf.run_ins scans it)
        ekf_init, ekf_step = make_ins(config.ins_used)
    else:
        ekf_init, ekf_step = make_ekf(config.ekf_used)
    K_rest = config.rest_samples
    plan_init, plan_step = make_planner(config.planner)
    S = config.sim.substeps
    Ts = config.sim.sample_time
    cpr = config.sim.sensors.counts_per_rev
    estimator = config.estimator

    def sample_of(rd: Reading, c_prev, lp: LoopParams):
        dtype = rd.accel.dtype
        dtheta = (rd.counts - c_prev).astype(dtype) * (jnp.asarray(2.0 * math.pi, dtype) / jnp.asarray(cpr, dtype))
        f_in, m_in = input_wrench(lp.vehicle, rd.rotor_speed)
        return ObserverSample(rd.accel, rd.gyro, dtheta, f_in, m_in, jnp.zeros((), jnp.int32))

    def settings_of(lp: LoopParams):
        return lp.detection._replace(observer=lp.detection.observer._replace(vehicle=lp.vehicle))

    spec = config.sim.sensors
    rolling = config.planner.mode == "rolling"
    guard = max(0, int(round(WHEEL_GUARD_S / Ts)))
    # rotor speed in the pre-mission rest: hover (flying) or idle (rolling, on the wheels)
    n_rest = 0.0 if rolling else float(np.sqrt(cfg.total_mass * 9.81 / (cfg.c_t * cfg.n_rotors)))

    def readings(raw: Raw, noise: Noise, lp: LoopParams, c_prev_q, c_prev_vw, ahrs_q, ahrs_b, first):
        """Sensor readings at one sample and the AHRS state after it."""
        dtype = raw.sens.dtype
        imu = true_imu(raw, c_prev_q, c_prev_vw, first, jnp.asarray(Ts, dtype), spec.sampling)
        rd = read_sensors(raw, noise, lp.sensors, cpr, imu)
        q_true = raw.qpos[3:7] / jnp.linalg.norm(raw.qpos[3:7])
        if spec.ahrs and spec.ahrs_model == "mahony":
            sp = lp.sensors
            yaw_true = jnp.arctan2(2 * (q_true[0] * q_true[3] + q_true[1] * q_true[2]),
                                   1 - 2 * (q_true[2] ** 2 + q_true[3] ** 2))
            q_new, b_new = mahony_step(ahrs_q, ahrs_b, rd.accel, rd.gyro, yaw_true + noise.heading,
                                       jnp.asarray(Ts, dtype), sp.ahrs_kp, sp.ahrs_ki, sp.ahrs_heading_gain)
            # the output at the first sample is the start attitude (as mahony_ahrs)
            q_new = jnp.where(first, q_true, q_new)
            b_new = jnp.where(first, jnp.zeros(3, dtype), b_new)
            rd = rd._replace(attitude=q_new * jnp.sign(q_new[0] + 1e-30))
            ahrs_q, ahrs_b = q_new, b_new
        return rd, ahrs_q, ahrs_b, q_true, raw.qvel[:3]

    def init(raw0: Raw, noise0: Noise, lp: LoopParams, pp: PlannerParams, forward, yaw, side, x0, P0) -> Carry:
        dtype = raw0.sens.dtype
        q0 = raw0.qpos[3:7] / jnp.linalg.norm(raw0.qpos[3:7])
        vw0 = raw0.qvel[:3]
        rd, aq, ab, _, _ = readings(raw0, noise0, lp, q0, vw0, q0, jnp.zeros(3, dtype), jnp.asarray(True))
        st = settings_of(lp)
        es = est.init(sample_of(rd, rd.counts, lp), st)
        pos, v_w, q, coll, n_w, _ = episode_truth(raw0, not rolling)
        return Carry(es, rd.counts, ekf_init(x0, P0), aq, ab, q0, vw0, jnp.asarray(False), jnp.zeros(3, dtype),
                     plan_init(forward, yaw, side, pp), raw0.rotor, jnp.asarray(False), v_w, q,
                     jnp.zeros((), jnp.int32))

    def step(c: Carry, raw: Raw, noise_all: Noise, lp: LoopParams, pp: PlannerParams, t, k, aid_on):
        first = k == 0
        noise = jax.tree_util.tree_map(lambda a: a[k], noise_all)
        rd, aq, ab, q_now, vw_now = readings(raw, noise, lp, c.prev_q, c.prev_vw, c.ahrs_q, c.ahrs_b, first)
        dtype = rd.accel.dtype
        st = settings_of(lp)
        smp = sample_of(rd, c.c_prev, lp)
        if rolling:
            smp = smp._replace(mode=jnp.ones((), jnp.int32))
        es, (o, d) = est.step(c.est, smp, st)
        extra = {}
        # causal wheel guard: no wheel update within WHEEL_GUARD_S after a detector event
        since = jnp.where(d.in_event, 0, jnp.minimum(c.since_event + 1, 10_000))
        use_wheel = config.ins_used.wheel if use_ins else config.ekf_used.wheel
        if use_wheel:
            dth = (rd.counts - c.c_prev).astype(dtype) * (jnp.asarray(2.0 * math.pi / cpr, dtype))
            v_wheel = lp.vehicle.wheel_radius * (jnp.mean(dth) / Ts + rd.gyro[1])
            ok = (since > guard) & ~first
            extra["wheel"] = jnp.where(ok, v_wheel, jnp.nan)
        dt_k = jnp.where(first, 0.0, Ts).astype(dtype)
        resting = k < K_rest
        nan = jnp.asarray(jnp.nan, dtype)
        ins_in = InsInputs(dt=dt_k, gyro=rd.gyro, accel=rd.accel,
                           attitude=jnp.where(aid_on[k], rd.attitude, nan), collision=c.in_event, normal=c.normal,
                           wheel=extra.get("wheel", nan), rolling=jnp.asarray(rolling), zupt=jnp.asarray(False))
        if use_ins:
            ekf_state, eo = ekf_step(c.ekf, ins_in, lp.ins)
            # the pre-mission rest: the INS starts at take-off (``ClosedLoop.run`` aligns and runs
            # the rest's samples through ``run_ins``); until then the state is held
            ekf_state = jax.tree_util.tree_map(lambda a, b: jnp.where(resting, a, b), c.ekf, ekf_state)
            x = eo.x
            q_f = x[6:10] / jnp.linalg.norm(x[6:10])
            R_est, v_f = quat_to_rot(q_f), x[3:6]
        else:
            if config.ekf_used.ground:
                extra["rolling"] = jnp.asarray(rolling)
            inp = EkfInputs(dt=dt_k, gyro=rd.gyro, accel=rd.accel,
                            attitude=rd.attitude, collision=c.in_event, normal=c.normal, **extra)
            ekf_state, eo = ekf_step(c.ekf, inp, lp.ekf)
            x = eo.x
            R_est = rot_from_rpy(x[3:6])
            q_f, v_f = quat_from_rpy(x[3:6]), R_est @ x[6:9]
        pos, v_w, q_true, coll, n_w, _ = episode_truth(raw, not rolling)
        if estimator == "truth":
            v_est, q_est = v_w, q_true
            onset, n_plan, active = coll & ~c.coll_prev, n_w, coll
        elif estimator == "frozen":
            v_est, q_est = c.frozen_v, c.frozen_q
            onset, n_plan, active = d.onset, quat_to_rot(q_est) @ d.normal_hat, d.in_event
        else:
            v_est, q_est = v_f, q_f
            onset, n_plan, active = d.onset, R_est @ d.normal_hat, d.in_event
        yaw_est = jnp.arctan2(2 * (q_est[0] * q_est[3] + q_est[1] * q_est[2]),
                              1 - 2 * (q_est[2] ** 2 + q_est[3] ** 2))
        ps, ref = plan_step(c.planner, Estimates(t, v_est, yaw_est), Events(onset, n_plan, active), pp)
        n_cmd, _ = ctl.command(lp.vehicle, lp.gains, q_est, v_est, rd.gyro, ref.velocity, ref.yaw,
                               jnp.asarray(1.0 if rolling else 0.0, dtype))
        if K_rest:
            # pre-mission rest: no control, the rotors at hover thrust (flying: a motionless hover,
            # as a robot standing on the ground) or idle (rolling: on its wheels); the planner's
            # clocks start at take-off
            n_cmd = jnp.where(resting, n_rest, n_cmd)
            held = c.planner._replace(t_phase=t, t_touch=t)
            ps = jax.tree_util.tree_map(lambda a, b: jnp.where(resting, a, b), held, ps)
            v_est = jnp.where(resting, jnp.zeros_like(v_est), v_est)
        n_sub = ctl.motor_lag(lp.vehicle, c.rotor, n_cmd, jnp.asarray(Ts / S, dtype), S)
        ctrl = lp.vehicle.c_t * n_sub**2
        Rt = quat_to_rot(q_true)
        tilt = jnp.arccos(jnp.clip(Rt[2, 2], -1.0, 1.0))
        rec = Record(pos, v_w, v_est, ref.velocity, coll, n_w, onset, d.in_event, d.normal_hat, tilt, q_true, x, rd,
                     ps.vphase, raw.sens[0:3], raw.sens[3:6], raw.sens[6:8], raw.rotor, ins_in)
        nc = Carry(es, rd.counts, ekf_state, aq, ab, q_now, vw_now, d.in_event, d.normal_hat, ps, n_sub[-1], coll,
                   c.frozen_v, c.frozen_q, since)
        return nc, ctrl, rec

    return init, step
