"""The estimator stack online: native MuJoCo physics, the sensor models, observers
(5a–5c) + detector (8), the CIO EKF, the reactive planner and the flight controller
in one closed loop at the sensor rate, batched over episodes.

Per control step k (T_s = ``substeps`` × physics step, 10 ms by default):

1. physics: ``mujoco.rollout`` runs every episode's ``substeps`` steps with the
   rotor thrusts chosen at step k − 1 (C threads, the whole batch at once);
2. sample k (the state before the last substep, as ``sim.native``): the sensor
   models turn the true accelerometer / gyro / wheel angles / rotor speeds into
   readings — IMU white noise + bias random walk + saturation, quantised encoder
   counts, rotor-speed noise, an AHRS attitude — with the same noise model as
   ``sensors.apply_sensors`` (the noise sequences are drawn up front by it, same key
   layout, and stay on the device).  ``LoopConfig.sim.sensors``: the integrating IMU
   (``interval_mean_imu`` from the previous and current sample's truth: causal) by
   default, or point sampling; the white-noise AHRS by default, or the Mahony AHRS
   stepped online (``sensors._ahrs.mahony_step``) — ``LOOP_SENSORS``;
3. the estimators, *the same step functions as offline*: ``pipeline.detect.
   make_estimator`` (observers + detector) and the filter (``LoopConfig.filter``): the
   strapdown INS ``ekf.make_ins`` (default; aligned by ``ekf.align`` over a pre-mission
   rest of ``REST_S`` before take-off, the rest's samples then run through
   ``ekf.run_ins``: ``ClosedLoop._take_off``; the AHRS aid of ``ins_for``), or
   ``ekf.make_ekf`` (``filter="ekf"``, the loop's filter before the INS).  The EKF gets the
   collision pseudo-measurement at k when the detector was in an event at k − 1,
   with that sample's normal (``pipeline.evaluate.events_from_truth(..., "after")``,
   the offline rule).  Its initial state is ``pipeline.evaluate.initial_state`` of
   sample 0 — exactly what ``evaluate_log`` does offline (tested step by step).  By
   default it has accelerometer and gyro bias states (``EkfConfig(bias=True)``) whose
   prior and random walk are the IMU's specification (``loop_params``,
   ``loop_initial_state``): they halve the rise of the velocity error over a maze run
   (docs/navigation.md);
4. the planner (``navigation.planner``) on the estimates and detector onsets
   (normals rotated to the world by the *estimated* attitude), then the flight
   controller (``sim.controller.command``) tracking its reference with the
   *estimated* velocity and attitude and the measured gyro; motor lag; thrusts.

Rolling (``LoopConfig.planner.mode == "rolling"``): the controller's rolling mode, the
observers' mode 1, and (with ``EkfConfig(wheel=True, ground=True)``, as ``navigate``
sets for CIO) the wheel odometry from the encoders — none within ``WHEEL_GUARD_S``
after a detector event — and the rolling ground constraint; floor contact is not a
collision.

Estimators: ``truth`` (the true state and true contacts: the upper bound), ``cio``
(CIO EKF with detector events), ``imu`` (the same EKF without contact updates; the
planner still reacts to detected collisions) and ``frozen`` (the initial state held
forever: shows the loop really uses the estimate).

One jitted function per control step for the whole batch; the Python loop runs
over time steps only (as ``sim.native``), because native MuJoCo's physics runs
between them.
"""

from __future__ import annotations

import copy
import functools
import dataclasses
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from cio_jax.ekf import (
    AID_RATE_HZ, AlignSettings, EkfConfig, EkfInputs, EkfParams, InsConfig, InsInputs, InsParams, align,
    default_ins_params, default_params, imu_only, ins_imu_only, make_ekf, make_ins, run_ins,
)
from cio_jax.ekf._model import quat_from_rpy, rot_from_rpy
from cio_jax.errors import ConfigError
from cio_jax.model.dynamics import quat_to_rot
from cio_jax.model.mjcf import ContactProps, load_model
from cio_jax.model.rotors import input_wrench
from cio_jax.navigation.planner import (
    Estimates, Events, PlannerConfig, PlannerParams, make_planner, planner_params,
)
from cio_jax.observers import ObserverSample
from cio_jax.pipeline.detect import EstimatorConfig, EstimatorSettings, default_settings, make_estimator
from cio_jax.pipeline.evaluate import initial_state
from cio_jax.sensors._ahrs import mahony_step
from cio_jax.sensors.models import SensorParams, SensorSpec, apply_sensors, interval_mean_imu
from cio_jax.sim import controller as ctl
from cio_jax.sim.core import SENSOR_DIM, SimSettings, truth_arrays
from cio_jax.sim.native import apply_episode, initial_qpos, obstacle_body_ids, obstacle_geom_ids, tyre_geom_ids

ESTIMATORS = ("truth", "cio", "imu", "frozen")
#: the loop's filter (``cio navigate --filter``): the strapdown INS (default) or the
#: robot_localization-family EKF with bias states (the loop's filter before the INS)
FILTERS = ("ins", "ekf")
#: how the INS starts (``--start``): the IMU-only alignment over the pre-mission rest
#: (default), or the truth at the first sample (a study option)
STARTS = ("align", "truth")
#: the pre-mission rest before take-off [s] (the INS's alignment; docs/navigation.md):
#: the alignment drops the first 0.5 s and needs 0.5 s more (``AlignSettings``)
REST_S = 2.0
#: rolling: the robot settles onto its wheels and rocks for a few seconds first (2 s left
#: 1 of 2 episodes without a still span; 5 s: both aligned at rest, docs/navigation.md)
REST_S_ROLLING = 5.0
#: the previous loop sensors: point-sampled IMU, truth + white-noise AHRS
SENSORS_POINT = SensorSpec(ahrs=True, sampling="point", ahrs_model="noise")
#: the loop's default: the simulator's integrating IMU, the white-noise AHRS
SENSORS_INTEGRATE = SensorSpec(ahrs=True, sampling="integrate", ahrs_model="noise")
#: ``cio navigate --sensors``: "mahony" is the simulator's default SensorSpec()
LOOP_SENSORS = {"integrate": SENSORS_INTEGRATE, "point": SENSORS_POINT, "mahony": SensorSpec()}
#: rolling: no wheel-odometry update within this long after a detector event (the
#: causal half of ``ekf.wheel_speed``'s guard; the filter's innovation gate does the rest)
WHEEL_GUARD_S = 0.05
#: the smallest bias prior σ and random walk the loop gives its EKF (a noiseless IMU has
#: zero; the filter's health flag needs a positive covariance diagonal)
BIAS_FLOOR = 1e-6


def ins_for(spec: SensorSpec) -> InsConfig:
    """The loop's INS for its sensors: collision updates and the pre-mission rest's
    zero-velocity updates, and the AHRS as an attitude aid matched to the AHRS model
    (docs/navigation.md, "The INS in the loop"): the white-noise AHRS ("noise", the
    loop's default) is fused whole (tilt and heading) at every sample with its specified
    σ (``SensorParams.ahrs_sigma``: its error is white by construction, as the EKF fuses
    it); the Mahony AHRS as ``cio evaluate`` does: tilt only, at ``AID_RATE_HZ`` with
    σ 0.03 rad (its error is correlated); no AHRS: no aid."""
    if not spec.ahrs:
        aid = "none"
    else:
        aid = "tilt+heading" if spec.ahrs_model == "noise" else "tilt"
    return InsConfig(contact="normal", aid=aid, zupt=True)


def aid_rate_for(spec: SensorSpec) -> float:
    """The aid rate [Hz] of ``ins_for``: every sample (inf) for the white-noise AHRS, else ``AID_RATE_HZ``."""
    return math.inf if (spec.ahrs and spec.ahrs_model == "noise") else float(AID_RATE_HZ)


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static choices of the closed loop (changing one recompiles)."""

    estimator: str = "cio"
    # bias states on (21 states): their prior and random walk come from the IMU's
    # specification (``loop_params``, ``loop_initial_state``); docs/navigation.md
    ekf: EkfConfig = EkfConfig(contact="normal", use_attitude=True, store_cov=False, motion="rigid", bias=True)
    detection: EstimatorConfig = EstimatorConfig()
    planner: PlannerConfig = PlannerConfig()
    # the sensor models (SensorSpec), run online: the simulator's integrating IMU (interval
    # means) with the white-noise AHRS by default; LOOP_SENSORS has the point-sampled IMU
    # and the simulator's full default (the Mahony AHRS stepped on the noisy IMU)
    sim: SimSettings = SimSettings(sensors=SENSORS_INTEGRATE)
    # the filter: "ins" (the strapdown INS of cio evaluate, default) or "ekf" (``ekf`` above)
    filter: str = "ins"
    # the INS (``filter="ins"``): collision updates, zero-velocity updates in the pre-mission
    # rest, the AHRS as an attitude aid; rolling: wheel + ground.  None: ``ins_for(sensors)``
    # (the aid matched to the loop's AHRS model, ``aid_rate_hz`` likewise)
    ins: InsConfig | None = None
    aid_rate_hz: float | None = None
    # INS start: "align" (the IMU-only alignment over ``rest_s`` of pre-mission rest) or "truth"
    start: str = "align"
    # the pre-mission rest before take-off [s]; None: REST_S for the aligned INS, else 0
    rest_s: float | None = None

    def __post_init__(self):
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"--estimator: expected one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.filter not in FILTERS:
            raise ConfigError(f"--filter: expected one of {', '.join(FILTERS)}, got {self.filter!r}")
        if self.start not in STARTS:
            raise ConfigError(f"--start: expected one of {', '.join(STARTS)}, got {self.start!r}")
        if self.start != "align" and self.filter != "ins":
            raise ConfigError(f"--start: {self.start!r} applies to --filter ins only (the EKF starts from "
                              "pipeline.evaluate.initial_state)")
        if self.rest_s is not None and not (isinstance(self.rest_s, (int, float)) and 0 <= self.rest_s < 60):
            raise ConfigError(f"--rest: expected seconds in [0, 60), got {self.rest_s!r}")
        if self.filter == "ins" and self.start == "align" and self.rest_s is not None and self.rest_s < self.sim.sample_time:
            raise ConfigError(f"--rest: the aligned INS start needs a pre-mission rest (expected >= "
                              f"{self.sim.sample_time:g} s, {REST_S:g} s by default), got {self.rest_s!r}")
        if self.aid_rate_hz is not None and not (isinstance(self.aid_rate_hz, (int, float)) and self.aid_rate_hz >= 0):
            raise ConfigError(f"LoopConfig.aid_rate_hz: expected a rate >= 0 (inf: every sample), got {self.aid_rate_hz!r}")
        if self.filter == "ekf" and not self.sim.sensors.ahrs and self.ekf.use_attitude:
            raise ConfigError("LoopConfig.sim.sensors.ahrs: the EKF fuses an AHRS attitude (ekf.use_attitude); "
                              "enable the AHRS sensor or set use_attitude=False")
        if self.filter == "ins" and not self.sim.sensors.ahrs and self.ins_config.aid != "none":
            raise ConfigError("LoopConfig.sim.sensors.ahrs: the INS's attitude aid (ins.aid) needs the AHRS sensor; "
                              "enable it or set aid='none'")

    @property
    def ekf_used(self) -> EkfConfig:
        return imu_only(self.ekf) if self.estimator == "imu" else self.ekf

    @property
    def ins_config(self) -> InsConfig:
        """``ins``, or the loop's default for its sensors (``ins_for``)."""
        return self.ins if self.ins is not None else ins_for(self.sim.sensors)

    @property
    def aid_rate(self) -> float:
        """The rate [Hz] at which the INS fuses the AHRS (``aid_rate_hz``, or ``aid_rate_for``)."""
        return float(self.aid_rate_hz) if self.aid_rate_hz is not None else aid_rate_for(self.sim.sensors)

    @property
    def ins_used(self) -> InsConfig:
        return ins_imu_only(self.ins_config) if self.estimator == "imu" else self.ins_config

    @property
    def rest(self) -> float:
        """The pre-mission rest [s] (rotors at hover thrust, no control, before take-off)."""
        if self.rest_s is not None:
            return float(self.rest_s)
        if not (self.filter == "ins" and self.start == "align"):
            return 0.0
        return REST_S_ROLLING if self.planner.mode == "rolling" else REST_S

    @property
    def rest_samples(self) -> int:
        return int(round(self.rest / self.sim.sample_time))


class LoopParams(NamedTuple):
    """Traced parameters of the loop (arrays)."""

    vehicle: object               # VehicleParams
    gains: ctl.ControllerGains
    detection: EstimatorSettings
    ekf: EkfParams
    sensors: SensorParams
    ins: InsParams


def loop_params(cfg, config: LoopConfig, *, sensors: SensorParams | None = None, ekf: EkfParams | None = None,
                threshold_on: float = 2.0, ins: InsParams | None = None) -> LoopParams:
    """The loop's traced parameters.  The EKF's defaults are ``default_params``; with
    bias states (``config.ekf.bias``, the default) their random walks are the IMU's own
    (``sensors.accel_bias_rw``, ``gyro_bias_rw``): the filter is told the sensor's
    specification, as a user would read it off the datasheet.  The INS's are
    ``default_ins_params`` of the loop's ``SensorParams`` (noise densities and bias
    random walks, floored at ``BIAS_FLOOR``), as ``cio evaluate``'s."""
    vp = cfg.params()
    dt = config.sim.sample_time
    sp = sensors if sensors is not None else SensorParams.default()
    if ekf is None:
        kw = {}
        if config.ekf.bias:   # (floored: a noiseless IMU must not leave P with a zero diagonal)
            kw = dict(accel_bias_rw=max(float(sp.accel_bias_rw), BIAS_FLOOR),
                      gyro_bias_rw=max(float(sp.gyro_bias_rw), BIAS_FLOOR))
        ekf = default_params(jnp.zeros(()).dtype, bias=config.ekf.bias, **kw)
    if ins is None:
        kw = {}
        if config.sim.sensors.ahrs and config.sim.sensors.ahrs_model == "noise":
            # the white-noise AHRS: its specified σ per axis (ins_for)
            s_ahrs = max(float(sp.ahrs_sigma), BIAS_FLOOR)
            kw = dict(aid_tilt_std=s_ahrs, aid_yaw_std=s_ahrs)
        ins = default_ins_params(jnp.zeros(()).dtype, _floored(sp), **kw)
    return LoopParams(vp, ctl.ControllerGains.default(), default_settings(vp, dt, threshold_on=threshold_on), ekf, sp,
                      ins)


def _floored(sp: SensorParams) -> SensorParams:
    """The IMU's densities and bias random walks floored at BIAS_FLOOR (a noiseless IMU
    must not leave the INS's P without process noise)."""
    fl = lambda v: jnp.maximum(jnp.asarray(v), BIAS_FLOOR)  # noqa: E731
    return sp._replace(accel_density=fl(sp.accel_density), gyro_density=fl(sp.gyro_density),
                       accel_bias_rw=fl(sp.accel_bias_rw), gyro_bias_rw=fl(sp.gyro_bias_rw))


def ins_truth_start(sensors: SensorParams, position, quat, velocity_world, dtype=None):
    """x0 (E, 16), P0 (E, 15, 15) of the loop's INS from the truth at the first sample
    (``--start truth``, a study option): pose and world velocity, zero biases with the
    IMU's turn-on bias as prior σ (as the loop's EKF)."""
    position = np.asarray(position, float)
    E = position.shape[0]
    x0 = np.concatenate([position, np.asarray(velocity_world, float), np.asarray(quat, float), np.zeros((E, 6))], 1)
    sa = max(float(sensors.accel_bias0), BIAS_FLOOR)
    sg = max(float(sensors.gyro_bias0), BIAS_FLOOR)
    d = np.array([1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [sa**2] * 3 + [sg**2] * 3)
    P0 = np.broadcast_to(np.diag(d), (E, 15, 15)).copy()
    return jnp.asarray(x0, dtype), jnp.asarray(P0, dtype)


def loop_alignment(time, accel, gyro, attitude, position, sensors: SensorParams,
                   settings: AlignSettings = AlignSettings()):
    """The loop's INS start: ``ekf.align`` on the pre-mission rest's samples (E, K)
    (the same stage as ``cio evaluate``'s: stillness test, levelling, gyro bias, P0
    with the tilt–bias correlation), yaw from the AHRS at the rest start, the position
    the mission's known start (nothing in the loop observes position).  Returns the
    ``Alignment`` with x0's position set."""
    from cio_jax.geometry import rpy_from_quat

    att = np.asarray(attitude, float)
    yaw = np.asarray(rpy_from_quat(np.where(np.isfinite(att), att, np.array([1.0, 0, 0, 0]))))[..., 2]
    sp = _floored(sensors)
    al = align(np.asarray(time, float), np.asarray(accel, float), np.asarray(gyro, float), heading=yaw,
               settings=settings, accel_density=float(sp.accel_density), gyro_density=float(sp.gyro_density))
    x0 = al.x0.copy()
    x0[:, 0:3] = np.asarray(position, float)
    return al._replace(x0=x0)


def aid_mask(time, rate_hz):
    """(T,) bool: the samples at which the INS fuses the AHRS (``ekf.decimate_aid``'s rule)."""
    from cio_jax.ekf import decimate_aid

    t = np.asarray(time, float)
    return np.isfinite(decimate_aid(np.ones(t.shape + (1,)), t, rate_hz)[..., 0])


def loop_initial_state(config: LoopConfig, sensors: SensorParams, position, quat, velocity, gyro0, accel0, dtype=None):
    """x0, P0 of the loop's EKF (``pipeline.evaluate.initial_state``): with bias states
    their prior σ is the IMU's turn-on bias (``sensors.accel_bias0``, ``gyro_bias0``)."""
    kw = {}
    if config.ekf_used.bias:
        kw = dict(bias=True, accel_bias_std=max(float(sensors.accel_bias0), BIAS_FLOOR),
                  gyro_bias_std=max(float(sensors.gyro_bias0), BIAS_FLOOR))
    return initial_state(position, quat, velocity, gyro0, accel0, dtype=dtype, **kw)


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
def draw_noise(key, spec: SensorSpec, sp: SensorParams, dt: float, E: int, T: int, n_rotors: int, dtype) -> Noise:
    """Noise sequences (E, T, ...) with the offline sensor model: the IMU's comes
    from ``apply_sensors`` on zero signals (bias + white, same key layout)."""
    z3 = jnp.zeros((E, T, 3), dtype)
    so = apply_sensors(key, spec._replace(ahrs=False, rotor="speed", sampling="point"), sp._replace(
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


def _episode_truth(raw: Raw, flying: bool = True):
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
    (T,) bool: the samples at which the INS fuses the AHRS, ``aid_mask``)."""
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
        pos, v_w, q, coll, n_w, _ = _episode_truth(raw0, not rolling)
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
        pos, v_w, q_true, coll, n_w, _ = _episode_truth(raw, not rolling)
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


_CACHE: dict = {}
_REST_CACHE: dict = {}


def _rest_runner(ins_config: InsConfig):
    """``ekf.run_ins`` vmapped over episodes and jitted (one per INS config)."""
    if ins_config not in _REST_CACHE:
        _REST_CACHE[ins_config] = jax.jit(jax.vmap(functools.partial(run_ins, ins_config), in_axes=(None, 0, 0, 0)))
    return _REST_CACHE[ins_config]


def _compiled(config: LoopConfig, cfg):
    """The jitted, vmapped (init, step) for a static config and vehicle, built once
    per process (a new ClosedLoop of the same config reuses the compiled code)."""
    key = (config, cfg.to_toml())
    if key not in _CACHE:
        init, step = make_loop(config, cfg)
        _CACHE[key] = (jax.jit(jax.vmap(init, in_axes=(0, 0, None, 0, 0, 0, 0, 0, 0))),
                       jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None, 0, None, None, None))))
    return _CACHE[key]


@dataclasses.dataclass
class LoopResult:
    """Numpy records (E, T, ...) of a closed-loop run, plus what scoring needs."""

    time: np.ndarray          # (T,)
    records: Record           # fields (E, T, ...)
    n_steps_run: int
    layouts: list
    estimator: str
    sample_time: float
    k_start: int = 0          # take-off: the samples before it are the pre-mission rest
    filter: str = "ekf"
    alignment: dict | None = None  # the INS's start (aligned: at_rest, rest_s, message per episode)


class ClosedLoop:
    """Batched closed-loop runner on native MuJoCo for one scenario family."""

    def __init__(self, cfg, scenario, config: LoopConfig = LoopConfig(), nthread: int | None = None):
        self.cfg, self.scenario, self.config = cfg, scenario, config
        self.template = scenario.template()
        st = config.sim
        self.model = load_model(cfg, self.template, ContactProps(), st.timestep)
        if self.model.nsensordata != SENSOR_DIM:
            raise RuntimeError(f"sensor layout: expected {SENSOR_DIM} values, model has {self.model.nsensordata}")
        self.nthread = nthread or max(1, min(os.cpu_count() or 1, 8))
        self.obs_ids = obstacle_geom_ids(self.model, self.template)
        self.body_ids = obstacle_body_ids(self.model, self.template)
        self.tyre_ids = tyre_geom_ids(self.model)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(self.model, self._spec)
        nq, nv = self.model.nq, self.model.nv
        self._qpos = slice(1, 1 + nq)
        self._qvel = slice(1 + nq, 1 + nq + nv)
        self._init, self._step = _compiled(config, cfg)

    def _physics(self, models, state, ctrl, st_out, sd_out):
        rollout.rollout(models, self._datas, state, ctrl, nstep=self.config.sim.substeps, state=st_out,
                        sensordata=sd_out, skip_checks=True, persistent_pool=True)

    def run(self, batch, layouts, time_limit: float, *, seed: int = 0, lp: LoopParams | None = None,
            pp: PlannerParams | None = None, progress=None, stop_when=None) -> LoopResult:
        """Run ``len(batch)`` episodes for ``time_limit`` seconds after take-off (the
        pre-mission rest, ``config.rest``, comes before), or until ``stop_when(record, k)``
        — called with every step's ``Record`` (numpy, (E, ...)) — returns True (every
        episode over)."""
        cfg, config = self.cfg, self.config
        E = len(batch)
        S = config.sim.substeps
        Ts = config.sim.sample_time
        if int(round(time_limit / Ts)) < 2:
            raise ConfigError(f"--time-limit: expected at least {2 * Ts} s, got {time_limit}")
        K_rest = config.rest_samples
        T = K_rest + int(round(time_limit / Ts))
        lp = lp if lp is not None else loop_params(cfg, config)
        dtype = jnp.asarray(lp.vehicle.total_mass).dtype
        models = [copy.copy(self.model) for _ in range(E)]
        for i in range(E):
            apply_episode(models[i], batch, i, self.obs_ids, self.body_ids, self.tyre_ids)
        m = self.model
        d = mujoco.MjData(m)
        qpos0 = initial_qpos(m, batch)
        state = np.zeros((E, self._nstate))
        for i in range(E):
            d.qpos[:] = qpos0[i]
            d.qvel[:] = 0.0
            d.time = 0.0
            mujoco.mj_getState(m, d, state[i], self._spec)
        hover = float(np.sqrt(cfg.total_mass * 9.81 / (cfg.c_t * cfg.n_rotors)))
        ctrl = np.full((E, S, cfg.n_rotors), cfg.c_t * hover**2)
        rotor = np.full((E, cfg.n_rotors), hover)
        st_out = np.zeros((E, S, self._nstate))
        sd_out = np.zeros((E, S, SENSOR_DIM))
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
        # the noise sequences stay on the device; the step indexes them by k
        noise = draw_noise(key, config.sim.sensors, lp.sensors, Ts, E, T, cfg.n_rotors, np.dtype(dtype).name)

        def sample(k):
            self._physics(models, state, ctrl, st_out, sd_out)
            before = st_out[:, -2] if S > 1 else state
            sens = sd_out[:, -1]
            raw = Raw(jnp.asarray(before[:, self._qpos], dtype), jnp.asarray(before[:, self._qvel], dtype),
                      jnp.asarray(sens, dtype), jnp.asarray(rotor, dtype))
            state[:] = st_out[:, -1]
            return raw

        nk = lambda k: jax.tree_util.tree_map(lambda a: a[:, k], noise)  # noqa: E731
        if pp is None:
            pp = planner_params()
        goal = np.stack([lay.goal_dir for lay in layouts])
        pp_b = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (E,) + jnp.shape(a)), pp)
        pp_b = pp_b._replace(goal_dir=jnp.asarray(goal, dtype))
        forward = jnp.asarray(np.stack([lay.heading for lay in layouts]), dtype)
        yaw = jnp.asarray(batch.init_yaw, dtype)
        side = jnp.asarray(np.where(np.random.default_rng([seed, 3]).random(E) < 0.5, -1.0, 1.0), dtype)

        raw = sample(0)
        rd0, tr0 = _first(raw, nk(0), lp.sensors, config.sim.sensors.counts_per_rev)
        use_ins = config.filter == "ins"
        if not use_ins:
            x0, P0 = loop_initial_state(config, lp.sensors, np.asarray(tr0[0]), np.asarray(tr0[2]),
                                        np.asarray(tr0[5]), np.asarray(rd0.gyro), np.asarray(rd0.accel), dtype=dtype)
        elif config.start == "truth" and K_rest == 0:
            x0, P0 = ins_truth_start(lp.sensors, np.asarray(tr0[0]), np.asarray(tr0[2]), np.asarray(tr0[1]), dtype)
        else:   # a placeholder until take-off (held through the rest, replaced by the alignment)
            x0 = jnp.asarray(np.tile(np.r_[np.zeros(6), 1.0, np.zeros(9)], (E, 1)), dtype)
            P0 = jnp.asarray(np.broadcast_to(np.eye(15), (E, 15, 15)), dtype)
        carry = self._init(raw, nk(0), lp, pp_b, forward, yaw, side, x0, P0)
        recs = []
        t_axis = (np.arange(T) + 1) * Ts - config.sim.timestep
        aid_on = jnp.asarray(aid_mask(t_axis, config.aid_rate))
        k_run = T
        alignment = None
        check_every = max(1, int(round(1.0 / Ts)))
        for k in range(T):
            carry, c, rec = self._step(carry, raw, noise, lp, pp_b, jnp.asarray(t_axis[k], dtype),
                                       jnp.asarray(k, jnp.int32), aid_on)
            ctrl = np.asarray(c, np.float64)
            rotor = np.asarray(carry.rotor, np.float64)
            recs.append(jax.tree_util.tree_map(np.asarray, rec))
            if use_ins and K_rest and k + 1 == K_rest:
                # take-off: the INS's start from the rest's samples, then the rest through run_ins
                carry, alignment = self._take_off(carry, recs, t_axis[:K_rest], lp, np.asarray(tr0[0]),
                                                  np.asarray(tr0[2]), np.asarray(tr0[1]), dtype)
            if progress is not None and (k + 1) % check_every == 0:
                progress(k + 1, T)
            if stop_when is not None and stop_when(recs[-1], k + 1):
                k_run = k + 1
                break
            if k + 1 < T:
                raw = sample(k + 1)
        records = _stack(recs)
        return LoopResult(t_axis[:k_run], records, k_run, layouts, config.estimator, Ts, k_start=K_rest,
                          filter=config.filter, alignment=alignment)

    def _take_off(self, carry, recs, t_rest, lp, p0, q0, v0, dtype):
        """End of the pre-mission rest (K samples): the INS's start (``loop_alignment``, or
        with ``start="truth"`` the truth at sample 0), its zero-velocity updates over the
        aligned rest, and the rest's logged samples through ``ekf.run_ins`` (vmapped): the
        state at sample K − 1 goes into the carry; the rest's records get the estimates."""
        config = self.config
        K = len(t_rest)
        fi = jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *[r.ins_in for r in recs[:K]])
        E = fi.gyro.shape[0]
        if config.start == "truth":
            x0, P0 = ins_truth_start(lp.sensors, p0, q0, v0, dtype)
            zupt = np.zeros((E, K), bool)
            info = {"start": "truth"}
        else:
            att = np.stack([r.reading.attitude for r in recs[:K]], axis=1)
            al = loop_alignment(np.broadcast_to(t_rest, (E, K)), fi.accel, fi.gyro, att, p0, lp.sensors)
            x0, P0, zupt = jnp.asarray(al.x0, dtype), jnp.asarray(al.P0, dtype), al.rest
            info = {"start": "align", "at_rest": [bool(b) for b in al.at_rest],
                    "rest_s": [float(max(0, b - a) * config.sim.sample_time) for a, b in zip(al.rest_start, al.rest_end)],
                    "message": al.message}
        inputs = InsInputs(*(jnp.asarray(a) for a in fi._replace(zupt=zupt)))
        final, out = _rest_runner(config.ins_used)(lp.ins, inputs, x0, P0)
        xs = np.asarray(out.x)
        for j in range(K):
            recs[j] = recs[j]._replace(x_ekf=xs[:, j], ins_in=recs[j].ins_in._replace(zupt=np.asarray(zupt[:, j])))
        return carry._replace(ekf=final), info


@functools.partial(jax.jit, static_argnames=("cpr",))
def _first(raw, noise, sp, cpr):
    return jax.vmap(read_sensors, in_axes=(0, 0, None, None))(raw, noise, sp, cpr), jax.vmap(_episode_truth)(raw)
    # (the initial state needs only position, attitude and velocity: the same flying or rolling)


def to_flightlog(res: LoopResult, cfg, config: LoopConfig = LoopConfig()):
    """The readings the loop's estimators saw, with the truth, as a FlightLog: save
    it with ``cio_jax.io.write_log`` and re-run any offline tool on it (``cio
    evaluate``, ``cio detect``)."""
    import json

    from cio_jax.io import FlightLog, Truth

    r = res.records
    E, T = r.position.shape[:2]
    R = np.asarray(quat_to_rot(jnp.asarray(r.quat_true)))
    body = lambda v: np.einsum("etji,etj->eti", R, v)  # noqa: E731
    truth = Truth(position=r.position, velocity=body(r.vel_true), quat=r.quat_true,
                  in_collision=r.in_collision.astype(bool), normal=body(r.normal_true))
    rd = r.reading
    return FlightLog(time=np.broadcast_to(res.time, (E, T)).copy(), accel=np.asarray(rd.accel, float),
                     gyro=np.asarray(rd.gyro, float),
                     mode=np.full((E, T), 1 if config.planner.mode == "rolling" else 0, np.int8),
                     attitude=np.asarray(rd.attitude, float) if config.sim.sensors.ahrs else None,
                     encoder_counts=np.asarray(rd.counts).astype(np.int64),
                     counts_per_rev=config.sim.sensors.counts_per_rev,
                     rotor_speed=np.asarray(rd.rotor_speed, float), truth=truth, vehicle_toml=cfg.to_toml(),
                     generator_json=json.dumps({"generator": "cio_jax.navigation", "estimator": res.estimator,
                                                 "filter": res.filter, "rest_samples": res.k_start}),
                     source="sim")


def _stack(recs):
    return jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *recs)
