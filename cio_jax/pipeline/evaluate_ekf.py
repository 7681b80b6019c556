"""Evaluation of the robot_localization-family filter (``estimator="ekf"`` of
``evaluate_log``): its evaluation presets (``ekf_preset``: "measured", the default,
and "ahrs"), the initial state from the truth (``initial_state``) and the run on a
FlightLog (``evaluate_ekf_log``).  docs/ekf.md.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (AHRS_AID_RATE_HZ, N_STATE, N_STATE_BIAS, EkfConfig, EkfParams, align_log, decimate_aid,
                         default_params, ekf_initial_state, gravity_body, make_inputs, measured_params, measured_q,
                         rpy_from_quat, run_batch)
from cio_jax.errors import CioError, SchemaError
from cio_jax.pipeline.compare import (ACCEL_BIAS_PRIOR_STD, GYRO_BIAS_PRIOR_STD, STARTS, run_cio_and_imu, score,
                                      score_target, target_metrics, wheel_odometry)
from cio_jax.pipeline.events import check_delay, choose_events, delay_events
from cio_jax.pipeline.results import EvaluateResult

def initial_state(position, quat, velocity, gyro0, accel0, *, P0_diag=None, dtype=None, bias=False,
                  accel_bias_std=ACCEL_BIAS_PRIOR_STD, gyro_bias_std=GYRO_BIAS_PRIOR_STD):
    """x0 (E, 15) from truth at the first sample (pose, body velocity), the first
    gyro sample and the first accelerometer sample with gravity removed; P0
    diagonal (default: 1e-6 pose, 1e-4 velocity and rates, 1e-2 acceleration).
    ``bias=True``: (E, 21) with zero biases of prior σ ``accel_bias_std``,
    ``gyro_bias_std`` (``P0_diag`` then covers the first 15 states).

    Args:
        position: (E, 3) world position at the first sample.
        quat: (E, 4) attitude at the first sample.
        velocity: (E, 3) body velocity at the first sample.
        gyro0: (E, 3) the first gyro sample (non-finite: 0).
        accel0: (E, 3) the first accelerometer sample (non-finite: 0).
        P0_diag: the diagonal of P0 over the first 15 states, or ``None``.
        dtype: the arrays' float type (default: JAX's default float).
        bias: add the six bias states.
        accel_bias_std: prior σ of the accelerometer biases [m/s²].
        gyro_bias_std: prior σ of the gyro biases [rad/s].

    Returns:
        ``(x0, P0)``: (E, n) and (E, n, n) JAX arrays, n = 15 or 21.
    """
    rpy = np.asarray(rpy_from_quat(jnp.asarray(quat, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)))
    acc = np.asarray(accel0) + np.asarray(gravity_body(jnp.asarray(rpy)))
    acc = np.where(np.isfinite(acc), acc, 0.0)
    gyr = np.where(np.isfinite(gyro0), gyro0, 0.0)
    x0 = np.concatenate([position, rpy, velocity, gyr, acc], axis=-1)
    if P0_diag is None:
        P0_diag = np.array([1e-6] * 6 + [1e-4] * 6 + [1e-2] * 3)
    if bias:
        x0 = np.concatenate([x0, np.zeros(x0.shape[:-1] + (6,))], axis=-1)
        P0_diag = np.concatenate([np.asarray(P0_diag, float), [accel_bias_std**2] * 3, [gyro_bias_std**2] * 3])
    n = N_STATE_BIAS if bias else N_STATE
    P0 = np.broadcast_to(np.diag(P0_diag), x0.shape[:-1] + (n, n))
    dtype = dtype or jnp.zeros(()).dtype
    return jnp.asarray(x0, dtype), jnp.asarray(P0, dtype)


def evaluation_config(log=None, *, contact: str = "normal", motion: str = "rigid", attitude: str = "auto",
                      bias: bool = False, wheel: bool = False, ground: bool = True, **kw) -> EkfConfig:
    """The ``EkfConfig`` of the evaluation presets (``ekf_preset``: with the
    defaults and ``default_params()`` it is the ``"ahrs"`` preset; the
    ``"measured"`` preset is this with ``bias=True``): rigid-body
    kinematics, the 1-D normal collision update, the AHRS attitude fused when the
    log has one (``attitude`` "auto"/"on"/"off"), the rolling ground-contact
    constraint (on: it applies only to samples with ``/mode`` = 1, so it is a no-op
    in flight), optional bias states and wheel odometry.  With bias states the
    accelerometer is fused through h(x) = a − Rᵀg + b_a (gravity coupled through the
    attitude).

    Args:
        log: the FlightLog (whether it has an AHRS attitude), or ``None``.
        contact: the collision update ("normal" or "parallel").
        motion: the motion model ("rigid" or "ros").
        attitude: fuse the AHRS attitude: "auto" (when the log has one), "on", "off".
        bias: the bias states.
        wheel: wheel odometry.
        ground: the rolling ground-contact constraint.
        **kw: other ``EkfConfig`` fields.

    Returns:
        The ``EkfConfig``.

    Raises:
        CioError: ``field="attitude"`` for another choice.
        SchemaError: ``attitude="on"`` on a log without /imu/attitude.
    """
    if attitude not in ("auto", "on", "off"):
        raise CioError(f"expected 'auto', 'on' or 'off', got {attitude!r}", field="attitude")
    has_att = log is not None and log.attitude is not None
    if attitude == "on" and not has_att:
        raise SchemaError("/imu/attitude: missing from the log (needed for attitude='on')")
    use_att = has_att if attitude == "auto" else attitude == "on"
    kw.setdefault("gravity_coupling", bias)
    return EkfConfig(contact=contact, motion=motion, use_attitude=use_att, bias=bias, wheel=wheel,
                     ground=ground, **kw)


#: the evaluation presets of the robot_localization family (``ekf_preset``; the first is the default)
EKF_PRESETS = ("measured", "ahrs")


class EkfPreset(NamedTuple):
    """What ``ekf_preset`` gives: the preset's ``name``, its ``config`` and
    ``params``, the rate [Hz] at which the AHRS attitude is fused (``None``: every
    sample) and, for ``"measured"``, the ``MeasuredQ`` its process noise came from."""

    name: str
    config: EkfConfig
    params: EkfParams
    attitude_rate_hz: float | None
    measured: Any = None


def ekf_preset(log, preset: str = "measured", *, attitude: str = "auto", motion: str = "rigid",
               contact: str = "normal", ground: bool = True, wheel: bool = False, bias: bool | None = None,
               dtype=None, sensor_params=None, **param_kw) -> EkfPreset:
    """The robot_localization-family filter ``cio evaluate --estimator ekf`` runs
    (docs/ekf.md, "The measured preset").

    ``"measured"`` (default): the filter keeps its own attitude from the gyro (the
    21-state filter: accelerometer and gyro bias states, the specific force fused
    through h(x) = a − Rᵀg + b_a with its attitude Jacobian), Q on the rate and
    acceleration states measured from the log's IMU increments and none on
    position, attitude or velocity (``cio_jax.ekf.measured_params``), the IMU's
    datasheet noise; the AHRS (``attitude`` "auto": when the log has one) is an aid
    only, fused at ``AHRS_AID_RATE_HZ`` with σ 0.03 rad tilt, 0.05 rad heading.
    ``"ahrs"``: the previous preset (``evaluation_config``: the AHRS attitude fused
    at every sample removes gravity; robot_localization's default Q and sensor
    noise; ``bias`` optional).

    Args:
        log: the FlightLog (the measured preset measures its IMU).
        preset: one of ``EKF_PRESETS``.
        attitude: the AHRS fusion ("auto", "on", "off"; ``evaluation_config``).
        motion: the motion model.
        contact: the collision update.
        ground: the rolling ground-contact constraint.
        wheel: wheel odometry.
        bias: the bias states ("ahrs" only; ``None``: the preset's).
        dtype: the parameters' float type (default: JAX's default float).
        sensor_params: the IMU's ``SensorParams`` (default: the simulator's IMU).
        **param_kw: ``default_params`` keywords (σ_n, limits, gates).

    Returns:
        ``EkfPreset``.

    Raises:
        CioError: ``field="preset"``, ``"bias"`` (``False`` with "measured") or
            ``"log"`` (``None`` with "measured").
    """
    if preset not in EKF_PRESETS:
        raise CioError(f"expected one of {EKF_PRESETS}, got {preset!r}", field="preset")
    dtype = dtype or jnp.zeros(()).dtype
    if preset == "ahrs":
        b = bool(bias)
        cfg = evaluation_config(log, contact=contact, motion=motion, attitude=attitude, bias=b, wheel=wheel,
                                ground=ground)
        return EkfPreset(preset, cfg, default_params(dtype, bias=b, **param_kw), None)
    if bias is False:
        raise CioError("the 'measured' preset always has the bias states; bias=False is the 'ahrs' preset's "
                       "option", field="bias")
    if log is None:
        raise CioError("the 'measured' preset measures its process noise on the log's IMU; got None", field="log")
    cfg = evaluation_config(log, contact=contact, motion=motion, attitude=attitude, bias=True, wheel=wheel,
                            ground=ground)
    mq = measured_q(log.time, log.gyro, log.accel, sensor_params)
    params = measured_params(log.time, log.gyro, log.accel, dtype, sensor_params=sensor_params, **param_kw)
    return EkfPreset(preset, cfg, params, AHRS_AID_RATE_HZ if cfg.use_attitude else None, mq)


def evaluate_ekf_log(log, *, events: str = "auto", config: EkfConfig | None = None,
                     params: EkfParams | None = None, runner=None, after_s: float = 1.0,
                     when: str = "after", delay_s: float = 0.0, dtype=None, event_data=None,
                     start: str = "align", preset: str | None = None,
                     attitude_rate_hz: float | None = None) -> EvaluateResult:
    """The robot_localization-family filter (``estimator="ekf"`` of ``evaluate_log``):
    run CIO and the IMU-only baseline on every episode of a FlightLog and score them
    against its truth (position, velocity, quat), or, without truth, against its
    ``/reference`` velocity (``score_target``; metrics ``scored_against`` and
    ``reference_source`` say which).

    ``runner(config, params, inputs, x0, P0) -> EkfOutputs`` defaults to
    ``run_batch``; entry points pass a jitted one.  ``start`` "align" (default): the
    IMU-only start-up alignment (``cio_jax.ekf.align_log`` through
    ``ekf_initial_state``; no truth used); "truth": the truth (or the reference) at
    the first sample (``initial_state``).  Without ``config`` and ``params`` the
    filter is ``ekf_preset(log, preset)`` (default "measured"); with either, the
    other defaults to ``evaluation_config(log)`` / ``default_params(bias=config.bias)``
    (``preset`` is then refused).  ``attitude_rate_hz``: fuse the AHRS attitude at
    that rate only (``None``: every sample, or the preset's rate).

    Args:
        log: the FlightLog.
        events: the collision source (``choose_events``).
        config: the ``EkfConfig``, or ``None``.
        params: the ``EkfParams``, or ``None``.
        runner: ``runner(config, params, inputs, x0, P0) -> EkfOutputs`` (default
            ``run_batch``; entry points pass a jitted one).
        after_s: the "after collision" window [s] of ``score``.
        when: the update rule of ``events_from_truth``.
        delay_s: shift the collision updates this many seconds later.
        dtype: the float type when neither ``config`` nor ``params`` is given.
        event_data: ``log_events(..., return_in_event=True)`` reused across calls
            (the detector is the slow part), or ``None``.
        start: ``"align"`` or ``"truth"``.
        preset: the preset when neither ``config`` nor ``params`` is given.
        attitude_rate_hz: the AHRS fusion rate [Hz], or ``None``.

    Returns:
        ``EvaluateResult`` (metrics also say what was run: preset, start, events,
        contact model, motion, attitude fusion, bias states, ...).

    Raises:
        CioError: ``field="start"``, ``"preset"`` (given with ``config`` or
            ``params``), ``"attitude_rate_hz"``, ``"delay_s"``, ``"events"``.
        SchemaError: the log lacks what the run needs.
    """
    if start not in STARTS:
        raise CioError(f"expected one of {STARTS}, got {start!r}", field="start")
    target = score_target(log)
    n_delay = check_delay(log, delay_s)
    pre = None
    if config is None and params is None:
        pre = ekf_preset(log, preset or EKF_PRESETS[0], dtype=dtype)
        config, params = pre.config, pre.params
        attitude_rate_hz = pre.attitude_rate_hz if attitude_rate_hz is None else attitude_rate_hz
    elif preset is not None:
        raise CioError(f"{preset!r} builds config and params; given with config or params it would be "
                       "ignored (pass ekf_preset(log, preset).config/.params instead)", field="preset")
    config = config or evaluation_config(log)
    params = params or default_params(dtype or jnp.zeros(()).dtype, bias=config.bias)
    if attitude_rate_hz is not None and not (isinstance(attitude_rate_hz, (int, float)) and attitude_rate_hz > 0):
        raise CioError(f"expected a rate > 0 [Hz] (inf = every sample) or None, got {attitude_rate_hz!r}",
                       field="attitude_rate_hz")
    dtype = params.Q.dtype
    runner = runner or run_batch
    reason = "given"
    if event_data is None:   # (collision, normal, source, in_event), e.g. from log_events, to reuse
        ch = choose_events(log, events, when=when)
        event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
    collision, normal, used, in_event = event_data
    if n_delay:
        collision, normal = delay_events(collision, normal, n_delay)
    wheel = wheel_odometry(log, in_event) if config.wheel else None
    attitude = log.valid_data("attitude") if config.use_attitude else None  # /valid/attitude honoured
    if attitude is not None and attitude_rate_hz is not None:
        attitude = decimate_aid(attitude, log.time, attitude_rate_hz)
    rolling = (np.asarray(log.mode) == 1) if config.ground else None
    inputs = make_inputs(log.time, log.gyro, log.accel, attitude, collision, normal, dtype=dtype, wheel=wheel,
                         rolling=rolling)
    align_msg = ""
    if start == "align":
        al = align_log(log)
        x0, P0 = ekf_initial_state(al, log.gyro[:, 0], log.accel[:, 0], bias=config.bias)
        x0, P0 = jnp.asarray(x0, dtype), jnp.asarray(P0, dtype)
        align_msg = al.message
        x0_note = "the start-up alignment (IMU only; yaw " + (
            "from the AHRS)" if al.heading == "ahrs" else "0: no heading reference)")
    else:
        x0, P0 = initial_state(target.position0, target.quat0, target.velocity0, log.gyro[:, 0],
                               log.accel[:, 0], dtype=dtype, bias=config.bias)
        x0_note = target.x0_note
    out_cio, out_imu = run_cio_and_imu(config, params, inputs, x0, P0, runner=runner)
    res = score(out_cio, out_imu, log.time, target.velocity, collision, mode=log.mode, after_s=after_s,
                valid=target.valid, frame=target.frame)
    m = res.metrics
    if target.kind == "reference":   # the figures' black line is the reference, named as such
        res.curves["truth_label"] = f"{target.label} ({target.frame} frame)"
    m["events"] = used
    m["events_reason"] = reason
    m["scored_against"] = target.label
    m["estimator"] = "ekf"
    m["start"] = start
    m["initial_state"] = x0_note
    if start == "align":
        m["alignment_message"] = align_msg
    target_metrics(m, log, target, delay_s)
    m["contact_model"] = config.contact
    m["motion"] = config.motion
    m["attitude_fused"] = config.use_attitude
    m["attitude_rate_hz"] = (None if not config.use_attitude or attitude_rate_hz is None
                             or not np.isfinite(attitude_rate_hz) else float(attitude_rate_hz))
    m["preset"] = pre.name if pre is not None else "given"
    if pre is not None and pre.measured is not None:
        m["process_noise_measured"] = {"q_rate": [float(v) for v in pre.measured.q_rate],
                                       "q_accel": [float(v) for v in pre.measured.q_accel]}
    m["bias_states"] = config.bias
    m["wheel_odometry"] = config.wheel
    m["ground_constraint"] = config.ground
    m["float"] = str(np.dtype(out_cio.x.dtype))
    if config.wheel:
        m["n_wheel_updates_cio"] = int(np.asarray(out_cio.wheel.accepted).sum())
    return res
