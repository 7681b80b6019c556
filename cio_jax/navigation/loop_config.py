"""The closed loop's configuration: static choices (``LoopConfig``: estimator, filter,
INS start, pre-mission rest, sensors, planner), traced parameters (``LoopParams``,
``loop_params``) and the filters' starts (``loop_initial_state``, ``ins_truth_start``,
``loop_alignment``).  docs/navigation.md.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (
    AID_RATE_HZ, AlignConfig, EkfConfig, EkfParams, InsConfig, InsParams, align, decimate_aid, default_ins_params,
    default_params, imu_only, ins_imu_only,
)
from cio_jax.errors import ConfigError
from cio_jax.geometry import rpy_from_quat
from cio_jax.navigation.planner import PlannerConfig
from cio_jax.pipeline import EstimatorConfig, EstimatorParams, estimator_params, initial_state
from cio_jax.sensors import SensorParams, SensorConfig
from cio_jax.sim import SimConfig
from cio_jax.sim import controller as ctl

ESTIMATORS = ("truth", "cio", "imu", "frozen")
#: the loop's filter (``cio navigate --filter``): the strapdown INS (default) or the
#: robot_localization-family EKF with bias states (the loop's filter before the INS)
FILTERS = ("ins", "ekf")
#: how the INS starts (``--start``): the IMU-only alignment over the pre-mission rest
#: (default), or the truth at the first sample (a study option)
STARTS = ("align", "truth")
#: the pre-mission rest before take-off [s] (the INS's alignment; docs/navigation.md):
#: the alignment drops the first 0.5 s and needs 0.5 s more (``AlignConfig``)
REST_S = 2.0
#: rolling: the robot settles onto its wheels and rocks for a few seconds first (2 s left
#: 1 of 2 episodes without a still span; 5 s: both aligned at rest, docs/navigation.md)
REST_S_ROLLING = 5.0
#: the previous loop sensors: point-sampled IMU, truth + white-noise AHRS
SENSORS_POINT = SensorConfig(ahrs=True, sampling="point", ahrs_model="noise")
#: the loop's default: the simulator's integrating IMU, the white-noise AHRS
SENSORS_INTEGRATE = SensorConfig(ahrs=True, sampling="integrate", ahrs_model="noise")
#: ``cio navigate --sensors``: "mahony" is the simulator's default SensorConfig()
LOOP_SENSORS = {"integrate": SENSORS_INTEGRATE, "point": SENSORS_POINT, "mahony": SensorConfig()}
#: rolling: no wheel-odometry update within this long after a detector event (the
#: causal half of ``ekf.wheel_speed``'s guard; the filter's innovation gate does the rest)
WHEEL_GUARD_S = 0.05
#: the smallest bias prior σ and random walk the loop gives its EKF (a noiseless IMU has
#: zero; the filter's health flag needs a positive covariance diagonal)
BIAS_FLOOR = 1e-6


def ins_for(spec: SensorConfig) -> InsConfig:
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


def _num(v) -> str:
    """A value in a message: a number as ``:g`` (``60``, not ``60.0``), anything else as ``repr``."""
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else repr(v)


def aid_rate_for(spec: SensorConfig) -> float:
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
    # the sensor models (SensorConfig), run online: the simulator's integrating IMU (interval
    # means) with the white-noise AHRS by default; LOOP_SENSORS has the point-sampled IMU
    # and the simulator's full default (the Mahony AHRS stepped on the noisy IMU)
    # the closed loop's own physics has no aerodynamic drag: its logs say so (drag=False)
    sim: SimConfig = SimConfig(sensors=SENSORS_INTEGRATE, drag=False)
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
            raise ConfigError(f"expected one of {', '.join(ESTIMATORS)}, got {self.estimator!r}", field="estimator")
        if self.filter not in FILTERS:
            raise ConfigError(f"expected one of {', '.join(FILTERS)}, got {self.filter!r}", field="filter")
        if self.start not in STARTS:
            raise ConfigError(f"expected one of {', '.join(STARTS)}, got {self.start!r}", field="start")
        if self.start != "align" and self.filter != "ins":
            raise ConfigError(f"{self.start!r} applies to filter='ins' only", field="start")
        if self.rest_s is not None and not (isinstance(self.rest_s, (int, float)) and 0 <= self.rest_s < 60):
            raise ConfigError(f"expected seconds in [0, 60), got {_num(self.rest_s)}", field="rest_s")
        if self.filter == "ins" and self.start == "align" and self.rest_s is not None and self.rest_s < self.sim.sample_time:
            raise ConfigError(f"the aligned INS start needs a pre-mission rest (>= {self.sim.sample_time:g} s; "
                              f"{REST_S:g} s by default), got {_num(self.rest_s)}", field="rest_s")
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
    detection: EstimatorParams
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
    random walks, floored at ``BIAS_FLOOR``), as ``cio evaluate``'s.

    Args:
        cfg: the vehicle.
        config: the loop's configuration.
        sensors: the IMU's parameters (default ``SensorParams.default()``).
        ekf: the EKF's parameters, or None for the defaults above.
        threshold_on: the detector's threshold [N].
        ins: the INS's parameters, or None for the defaults above.

    Returns:
        The ``LoopParams``.
    """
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
    return LoopParams(vp, ctl.ControllerGains.default(), estimator_params(vp, dt, threshold_on=threshold_on), ekf, sp,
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
                   settings: AlignConfig = AlignConfig()):
    """The loop's INS start: ``ekf.align`` on the pre-mission rest's samples (E, K)
    (the same stage as ``cio evaluate``'s: stillness test, levelling, gyro bias, P0
    with the tilt–bias correlation), yaw from the AHRS at the rest start, the position
    the mission's known start (nothing in the loop observes position).  Returns the
    ``Alignment`` with x0's position set."""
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
    t = np.asarray(time, float)
    return np.isfinite(decimate_aid(np.ones(t.shape + (1,)), t, rate_hz)[..., 0])


def loop_initial_state(config: LoopConfig, sensors: SensorParams, position, quat, velocity, gyro0, accel0, dtype=None):
    """x0, P0 of the loop's EKF (``pipeline.evaluate.initial_state``): with bias states
    their prior σ is the IMU's turn-on bias (``sensors.accel_bias0``, ``gyro_bias0``).

    Args:
        config: the loop's configuration (bias states).
        sensors: the IMU's parameters (turn-on biases).
        position, quat, velocity: (E, ...) the truth at the first sample (velocity: body).
        gyro0, accel0: (E, 3) the first readings.
        dtype: the arrays' dtype, or None.

    Returns:
        (x0, P0).
    """
    kw = {}
    if config.ekf_used.bias:
        kw = dict(bias=True, accel_bias_std=max(float(sensors.accel_bias0), BIAS_FLOOR),
                  gyro_bias_std=max(float(sensors.gyro_bias0), BIAS_FLOOR))
    return initial_state(position, quat, velocity, gyro0, accel0, dtype=dtype, **kw)
