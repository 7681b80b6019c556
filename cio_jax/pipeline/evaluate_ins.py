"""Evaluation of the strapdown INS (``cio_jax.ekf``'s ``run_ins_batch``) on a
FlightLog with truth: CIO (collision, and while rolling ground, updates) against the
INS on the IMU alone, scored by ``score`` exactly as ``evaluate_log`` scores the
robot_localization-family filter (body-frame velocity v_b = R̂ᵀ v̂ with its
covariance mapped to first order through the velocity and attitude errors).
docs/ekf.md, "The strapdown INS".

Start (``start``): ``"align"`` (default: the IMU-only alignment of
``cio_jax.ekf.align_log``, zero-velocity updates during the pre-mission rest only, yaw
from the log's AHRS at the first sample when it has one; no truth) or ``"truth"``
(p, v, q from the truth at the first sample, biases zero with their priors: a
study protocol).  Attitude aid (``aid``): ``"auto"`` (default: ``"tilt"`` when the
log has /imu/attitude, else ``"none"``), ``"none"``, ``"tilt"`` or ``"tilt+heading"``,
fused at ``aid_rate_hz`` (default 1 Hz, σ 0.03 rad: measured) from /imu/attitude.
With ``params`` unset, the IMU's range (``imu_limits``: a simulated log records it)
sets the held-sample masking of saturated samples.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax import ekf as ins
from cio_jax.ekf import VEL, AlignConfig, align_log
from cio_jax.errors import CioError, SchemaError
from cio_jax.geometry import quat_conj, quat_mul, quat_rotate, quat_to_axis_angle
from cio_jax.metrics import chi2_bounds, fraction_inside, nees, rmse
from cio_jax.pipeline.compare import (ACCEL_BIAS_PRIOR_STD, GYRO_BIAS_PRIOR_STD, STARTS, ScoreTarget,
                                      run_cio_and_imu, score, wheel_odometry)
from cio_jax.pipeline.drag import DragSetup, drag_metrics, drag_setup
from cio_jax.pipeline.events import log_events
from cio_jax.pipeline.results import EvaluateResult

#: the attitude aid of the evaluation ("auto": the AHRS tilt when the log has /imu/attitude),
#: at AID_RATE_HZ with σ AID_TILT_STD: measured on table2/table3 (docs/ekf.md, "The strapdown INS")
DEFAULT_AID = "auto"
DEFAULT_AID_RATE_HZ = ins.AID_RATE_HZ


class _Scored(NamedTuple):
    """The INS outputs in the shape ``score`` reads (x[..., VEL] = v_b, P's velocity block)."""

    x: np.ndarray
    P: np.ndarray
    ok: np.ndarray
    contact: Any
    gyro: Any = None
    accel: Any = None
    wheel: Any = None
    ground: Any = None


def _for_score(out):
    vb = np.asarray(out.v_body)
    E, T = vb.shape[:2]
    x = np.zeros((E, T, 9), vb.dtype)
    x[..., VEL] = vb
    P = np.zeros((E, T, 9, 9), vb.dtype)
    P[..., VEL, VEL] = np.asarray(out.P_v_body)
    return _Scored(x=x, P=P, ok=np.asarray(out.ok), contact=out.contact, wheel=out.wheel, ground=out.ground)


def truth_start(log, dtype=None):
    """The INS's initial state from the truth at the first sample (pose, world
    velocity), zero biases with the priors of ``evaluate_log``'s bias states.

    Args:
        log: a FlightLog (or anything with ``truth.position``, ``.velocity``, ``.quat``).
        dtype: unused (the arrays are float64 numpy).

    Returns:
        ``(x0, P0)``: (E, 16) and (E, 15, 15).
    """
    tr = log.truth
    q = np.asarray(tr.quat[:, 0], float)
    v_w = np.asarray(quat_rotate(q, np.asarray(tr.velocity[:, 0], float)))
    E = q.shape[0]
    x0 = np.concatenate([np.asarray(tr.position[:, 0], float), v_w, q, np.zeros((E, 6))], axis=1)
    d = np.array([1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [ACCEL_BIAS_PRIOR_STD**2] * 3 + [GYRO_BIAS_PRIOR_STD**2] * 3)
    return x0, np.broadcast_to(np.diag(d), (E, 15, 15)).copy()


def tilt_errors(q_hat, q_true):
    """World-frame attitude error Log(q̂ ⊗ q⁻¹).

    Args:
        q_hat: (..., 4) estimated attitude quaternions.
        q_true: (..., 4) true attitude quaternions.

    Returns:
        (..., 3) rotation vectors [rad]: x, y tilt, z heading.
    """
    return np.asarray(quat_to_axis_angle(quat_mul(np.asarray(q_hat, float), quat_conj(np.asarray(q_true, float)))))


def imu_limits(log) -> tuple[float, float]:
    """(accel_limit, gyro_limit) for the held-sample masking: the IMU's range where the
    log records it (a simulated log's ``generator_json`` "sensor_params": accel_range
    [m/s²], gyro_range [rad/s]; the simulator clips there), else inf (no range known:
    only non-finite samples are held).  The log schema itself has no range field, so
    imported logs get inf.

    Args:
        log: the FlightLog.

    Returns:
        ``(accel_limit, gyro_limit)`` [m/s², rad/s].
    """
    try:
        sp = json.loads(getattr(log, "generator_json", None) or "{}").get("sensor_params") or {}
    except (ValueError, AttributeError):
        sp = {}
    out = []
    for k in ("accel_range", "gyro_range"):
        v = sp.get(k) if isinstance(sp, dict) else None
        out.append(float(v) if isinstance(v, (int, float)) and np.isfinite(v) and v > 0 else np.inf)
    return out[0], out[1]


def resolve_aid(log, aid: str | None = DEFAULT_AID) -> str:
    """The attitude aid for a log.

    Args:
        log: the FlightLog.
        aid: ``None`` or ``"auto"`` (``"tilt"`` when the log has /imu/attitude, else
            ``"none"``), or one of ``AID_MODES``, checked against the log.

    Returns:
        The aid, one of ``AID_MODES``.

    Raises:
        CioError: ``field="aid"`` for another choice.
        SchemaError: an aid on a log without /imu/attitude.
    """
    if aid is None or aid == "auto":
        return "tilt" if log.attitude is not None else "none"
    if aid not in ins.AID_MODES:
        raise CioError(f"expected 'auto' or one of {ins.AID_MODES}, got {aid!r}", field="aid")
    if aid != "none" and log.attitude is None:
        raise SchemaError("/imu/attitude: missing from the log (needed for an attitude aid)")
    return aid


def evaluate_ins_log(log, *, events: str = "auto", start: str = "align", aid: str = DEFAULT_AID,
                     aid_rate_hz: float = DEFAULT_AID_RATE_HZ, config: ins.InsConfig | None = None,
                     params: ins.InsParams | None = None, runner=None, after_s: float = 1.0, when: str = "after",
                     dtype=None, event_data=None, align_settings: AlignConfig = AlignConfig(),
                     sensor_params=None, drag: str | None = "auto", drag_mu: float | None = None,
                     drag_mu_scale: float = 1.0) -> EvaluateResult:
    """Run the INS with CIO updates and the INS on the IMU alone on every episode of
    a FlightLog with truth, and score them with ``score`` (the same dict as
    ``evaluate_log``; extra metrics: world-frame velocity RMSE and NEES, tilt RMS,
    the alignment).

    Args:
        log: the FlightLog, with truth.
        events: the collision source (``choose_events``).
        start: ``"align"`` or ``"truth"``.
        aid: the attitude aid (``resolve_aid``).
        aid_rate_hz: the aid's rate [Hz].
        config: the ``InsConfig``, or ``None``.
        params: the ``InsParams``, or ``None`` (the IMU's noise; ``imu_limits``).
        runner: ``runner(config, params, inputs, x0, P0) -> InsOutputs`` (default
            ``run_ins_batch``; entry points pass a jitted one).
        after_s: the "after collision" window [s] of ``score``.
        when: the update rule of ``events_from_truth``.
        dtype: the float type (default: JAX's default float).
        event_data: ``log_events(..., return_in_event=True)`` reused, or ``None``.
        align_settings: the start-up alignment's ``AlignConfig``.
        sensor_params: the IMU's ``SensorParams`` (noise, alignment).
        drag, drag_mu, drag_mu_scale: the drag-aided estimators (``pipeline.drag_setup``):
            with drag on, two more runs (IMU + drag, CIO + drag) and their metrics
            (``_drag``, ``_cio_drag``; ``metrics["drag"]``).

    Returns:
        ``EvaluateResult``.

    Raises:
        CioError: ``field="start"``, ``"aid"`` or ``"drag"``.
        SchemaError: the log has no truth, or lacks what the run needs.
    """
    tr = log.truth
    missing = [f"/truth/{k}" for k in ("position", "velocity", "quat") if tr is None or getattr(tr, k) is None]
    if missing:
        raise SchemaError(f"{', '.join(missing)}: missing from the log (needed to score the INS against the truth)")
    if start not in STARTS:
        raise CioError(f"expected one of {STARTS}, got {start!r}", field="start")
    aid = resolve_aid(log, aid)
    dtype = dtype or jnp.zeros(()).dtype
    if params is None:
        a_lim, g_lim = imu_limits(log)
        params = ins.default_ins_params(dtype, sensor_params, accel_limit=a_lim, gyro_limit=g_lim)
    config = config or ins.InsConfig(contact="normal", ground=True, aid=aid, zupt=start == "align")
    runner = runner or ins.run_ins_batch
    if event_data is None:
        event_data = log_events(log, events, when=when, return_in_event=True)
    collision, normal, used, in_event = event_data

    al = None
    if start == "align":
        al = align_log(log, settings=align_settings, sensor_params=sensor_params)
        x0, P0, zupt = al.x0, al.P0, al.rest
    else:
        x0, P0 = truth_start(log)
        zupt = np.zeros(np.shape(log.time), bool)
    att = None
    if config.aid != "none":
        att = ins.decimate_aid(log.valid_data("attitude"), log.time, aid_rate_hz)
    wheel = wheel_odometry(log, in_event) if config.wheel else None
    rolling = np.asarray(log.mode) == 1
    inputs = ins.make_ins_inputs(log.time, log.gyro, log.accel, attitude=att, collision=collision, normal=normal,
                                 wheel=wheel, rolling=rolling, zupt=zupt, dtype=dtype)
    x0j, P0j = jnp.asarray(x0, dtype), jnp.asarray(P0, dtype)
    setup = drag_setup(log, params, drag=drag, drag_mu=drag_mu, drag_mu_scale=drag_mu_scale, in_event=in_event,
                       zupt=zupt)
    runs = _runs(config, setup, inputs, x0j, P0j, runner, dtype)
    out_cio, out_imu = runs.cio, runs.imu
    res = score(_for_score(out_cio), _for_score(out_imu), log.time, tr.velocity, collision, mode=log.mode,
                after_s=after_s)
    m = res.metrics
    E = np.shape(log.time)[0]
    lo3, hi3 = chi2_bounds(3, E)
    v_w_true = np.asarray(quat_rotate(np.asarray(tr.quat, float), np.asarray(tr.velocity, float)))

    def world_and_tilt(m, pair):
        for tag, out in pair:
            x = np.asarray(out.x, float)
            ew = x[..., ins.INS_VEL] - v_w_true
            m[f"vel_world_rmse_{tag}"] = float(rmse(ew))
            an = np.nanmean(np.asarray(nees(jnp.asarray(ew), jnp.asarray(np.asarray(out.P_v, float)))), axis=0)
            m[f"vel_world_nees_mean_{tag}"] = float(np.nanmean(an))
            m[f"vel_world_nees_inside_{tag}"] = fraction_inside(an, lo3, hi3)
            te = tilt_errors(x[..., ins.INS_QUAT], tr.quat)
            m[f"tilt_rms_deg_{tag}"] = float(np.degrees(np.sqrt(np.mean(te[..., :2] ** 2))))
            m[f"heading_rms_deg_{tag}"] = float(np.degrees(np.sqrt(np.mean(te[..., 2] ** 2))))
            m[f"imu_held_fraction_{tag}"] = float(np.mean(np.asarray(out.held)))

    world_and_tilt(m, (("cio", out_cio), ("imu", out_imu)))
    if setup.mode is not None:
        rd = score(_for_score(runs.cio_drag), _for_score(runs.drag), log.time, tr.velocity, collision,
                   mode=log.mode, after_s=after_s)
        world_and_tilt(rd.metrics, (("cio", runs.cio_drag), ("imu", runs.drag)))
        _drag_curves(res, rd)
    drag_metrics(m, rd.metrics if setup.mode is not None else {}, setup,
                 (runs.cio_drag, runs.drag) if setup.mode is not None else None)
    m["events"] = used
    m["estimator"] = "ins"
    m["start"] = start
    m["attitude_aid"] = config.aid
    m["attitude_aid_rate_hz"] = float(aid_rate_hz) if config.aid != "none" else None
    m["ground_constraint"] = config.ground
    m["wheel_odometry"] = config.wheel
    m["float"] = str(np.dtype(np.asarray(out_cio.x).dtype))
    lim = lambda v: float(v) if np.isfinite(float(v)) else None  # noqa: E731
    m["imu_limits"] = {"accel": lim(params.accel_limit), "gyro": lim(params.gyro_limit)}
    if al is not None:
        dt = float(np.median(np.diff(np.asarray(log.time), axis=-1)))
        m["alignment"] = {"at_rest": [bool(b) for b in al.at_rest],
                          "rest_s": [float(max(0, b - a) * dt) for a, b in zip(al.rest_start, al.rest_end)],
                          "heading": al.heading, "message": al.message}
    res.curves["tilt_err_cio"] = np.degrees(np.sqrt(np.mean(tilt_errors(
        np.asarray(out_cio.x)[..., ins.INS_QUAT], tr.quat)[..., :2] ** 2, axis=(0, 2))))
    return res


def _runs(config, setup: DragSetup, inputs, x0, P0, runner, dtype):
    """``run_cio_and_imu`` with the drag-aided pair where ``setup`` turns it on."""
    if setup.mode is None:
        return run_cio_and_imu(config, setup.params, inputs, x0, P0, runner=runner)
    inputs = inputs._replace(drag_mu=jnp.asarray(setup.mu, dtype))
    return run_cio_and_imu(dataclasses.replace(config, drag=setup.mode), setup.params, inputs, x0, P0,
                           runner=runner, drag=True)


def _drag_curves(res: EvaluateResult, rd: EvaluateResult) -> None:
    res.curves["vel_err_cio_drag"] = rd.curves["vel_err_cio"]
    res.curves["vel_err_drag"] = rd.curves["vel_err_imu"]


def evaluate_ins_reference(log, target: ScoreTarget, *, event_data, aid, aid_rate_hz, config, params, runner,
                            after_s, dtype, sensor_params, drag="auto", drag_mu=None,
                            drag_mu_scale=1.0) -> EvaluateResult:
    """The INS from the start-up alignment on a log without truth, scored against its
    ``/reference`` (``score_target``): the same runs as ``evaluate_ins_log``'s aligned
    start (its input assembly), the estimate put in the reference's frame (world:
    the INS's world velocity; body: Rᵀv).

    Args:
        log: the FlightLog, with a ``/reference``.
        target: its ``score_target``.
        event_data: ``(collision, normal, source, in_event)``.
        aid: the attitude aid.
        aid_rate_hz: the aid's rate [Hz].
        config: the ``InsConfig``, or ``None``.
        params: the ``InsParams``, or ``None`` (the IMU's noise).
        runner: as ``evaluate_ins_log``'s, or ``None``.
        after_s: the "after collision" window [s] of ``score``.
        dtype: the float type, or ``None``.
        sensor_params: the IMU's ``SensorParams``, or ``None``.
        drag, drag_mu, drag_mu_scale: the drag-aided estimators (``evaluate_ins_log``).

    Returns:
        ``EvaluateResult``.
    """
    dtype = dtype or jnp.zeros(()).dtype
    params = params or ins.default_ins_params(dtype, sensor_params)
    config = config or ins.InsConfig(contact="normal", ground=True, aid=aid, zupt=True)
    runner = runner or ins.run_ins_batch
    collision, normal, used, in_event = event_data
    al = align_log(log, sensor_params=sensor_params)
    att = ins.decimate_aid(log.valid_data("attitude"), log.time, aid_rate_hz) if config.aid != "none" else None
    wheel = wheel_odometry(log, in_event) if config.wheel else None
    inputs = ins.make_ins_inputs(log.time, log.gyro, log.accel, attitude=att, collision=collision, normal=normal,
                                 wheel=wheel, rolling=np.asarray(log.mode) == 1, zupt=al.rest, dtype=dtype)
    x0, P0 = jnp.asarray(al.x0, dtype), jnp.asarray(al.P0, dtype)
    setup = drag_setup(log, params, drag=drag, drag_mu=drag_mu, drag_mu_scale=drag_mu_scale, in_event=in_event,
                       zupt=al.rest)
    outs = _runs(config, setup, inputs, x0, P0, runner, dtype)   # FilterPair(cio, imu) [+ cio_drag, drag]
    scored = []
    for out in outs:
        s = _for_score(out)
        if target.frame == "world":
            s.x[..., VEL] = np.asarray(out.x)[..., ins.INS_VEL]   # the INS's nominal world velocity
        scored.append(s)
    res = score(scored[0], scored[1], log.time, target.velocity, collision, mode=log.mode, after_s=after_s,
                valid=target.valid)
    m = res.metrics
    rd = None
    if setup.mode is not None:
        rd = score(scored[2], scored[3], log.time, target.velocity, collision, mode=log.mode, after_s=after_s,
                   valid=target.valid)
        _drag_curves(res, rd)
    drag_metrics(m, rd.metrics if rd is not None else {}, setup, (outs[2], outs[3]) if rd is not None else None)
    m.update(events=used, estimator="ins", start="align", attitude_aid=config.aid,
             attitude_aid_rate_hz=float(aid_rate_hz) if config.aid != "none" else None,
             ground_constraint=config.ground, wheel_odometry=config.wheel,
             float=str(np.dtype(np.asarray(outs.cio.x).dtype)))
    dt = float(np.median(np.diff(np.asarray(log.time), axis=-1)))
    m["alignment"] = {"at_rest": [bool(b) for b in al.at_rest],
                      "rest_s": [float(max(0, b - a) * dt) for a, b in zip(al.rest_start, al.rest_end)],
                      "heading": al.heading, "message": al.message}
    return res


def jit_ins_runner():
    """A jitted ``run_ins_batch`` (config static) for repeated evaluations.

    Returns:
        ``jax.jit(run_ins_batch, static_argnums=0)``.
    """
    return jax.jit(ins.run_ins_batch, static_argnums=0)
