"""Evaluation: CIO vs the IMU-only baseline on batches with ground truth, or on
logged flights against a reference trajectory (``/reference``: motion capture or
the flight stack's own estimate; scores are then labelled "vs reference (source)").

Collision input of the filter: ``collision (E, T) bool`` — apply the
pseudo-measurement at this sample — and ``normal (E, T, 3)`` (body frame, from
the wall into the robot).  Two sources:

* truth (``events_from_truth``): from ``/truth/in_collision`` and
  ``/truth/normal``.  Default ``when="after"``: every sample that follows an
  in-contact sample, with that sample's normal — the impact has been integrated
  (or skipped, if it saturated the accelerometer), so the velocity's normal
  component should now be ~0.  ``"end"``: only the sample after each contact
  interval; ``"onset"``: the first in-contact sample.
* the detector (``detector_events``: ``cio_jax.pipeline.run_estimators``): its
  in-event flags and force-direction normals, through the same ``when`` rule
  (``delay_events`` shifts bare onset flags, e.g. from another detector).

``score`` turns the two filters' outputs into numbers (velocity RMSE overall, per
mode, after collisions and at the end of the run; drift rate; NEES/NIS against
chi-square bounds) and curves for ``cio_jax.metrics.plot_evaluation``.
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (ATT, N_STATE, N_STATE_BIAS, VEL, EkfConfig, EkfParams, default_params, gravity_body, imu_only,
                         make_inputs, rpy_from_quat, run_batch, wrap_angle)
from cio_jax.errors import CioError, SchemaError
from cio_jax.metrics import average_nis, chi2_bounds, fraction_inside, nees, rmse

EVENT_SOURCES = ("auto", "truth", "detector", "none")
#: the estimators of ``evaluate_log`` (the first is the default) and the starts
ESTIMATORS = ("ins", "ekf")
STARTS = ("align", "truth")


# --------------------------------------------------------------------------- events

def events_from_truth(in_collision, normal, when: str = "after"):
    """Collision flags and normals for the filter from truth (numpy, (..., T))."""
    c = np.asarray(in_collision, bool)
    n = np.asarray(normal, float)
    prev = np.zeros_like(c)
    prev[..., 1:] = c[..., :-1]
    n_prev = np.zeros_like(n)
    n_prev[..., 1:, :] = n[..., :-1, :]
    if when == "after":
        return prev, n_prev
    if when == "end":
        return prev & ~c, n_prev
    if when == "onset":
        return c & ~prev, n
    raise CioError(f"events_from_truth: when must be 'after', 'end' or 'onset', got {when!r}")


def delay_events(collision, normal, n: int):
    """Shift flags and normals ``n ≥ 0`` samples later along the time axis."""
    if n < 0:
        raise CioError(f"delay_events: n must be >= 0, got {n}")
    c = np.asarray(collision, bool)
    v = np.asarray(normal, float)
    if n == 0:
        return c, v
    c2 = np.zeros_like(c)
    v2 = np.zeros_like(v)
    c2[..., n:] = c[..., :-n]
    v2[..., n:, :] = v[..., :-n, :]
    return c2, v2


# --------------------------------------------------------------------------- runs

#: prior σ of the bias states (x0 = 0): accelerometer [m/s²], gyro [rad/s]
ACCEL_BIAS_PRIOR_STD = 0.05
GYRO_BIAS_PRIOR_STD = 3e-3


def initial_state(position, quat, velocity, gyro0, accel0, *, P0_diag=None, dtype=None, bias=False,
                  accel_bias_std=ACCEL_BIAS_PRIOR_STD, gyro_bias_std=GYRO_BIAS_PRIOR_STD):
    """x0 (E, 15) from truth at the first sample (pose, body velocity), the first
    gyro sample and the first accelerometer sample with gravity removed; P0
    diagonal (default: 1e-6 pose, 1e-4 velocity and rates, 1e-2 acceleration).
    ``bias=True``: (E, 21) with zero biases of prior σ ``accel_bias_std``,
    ``gyro_bias_std`` (``P0_diag`` then covers the first 15 states)."""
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


# --------------------------------------------------------------------------- scoring

def _state_error(x_hat, x_true):
    e = np.asarray(x_hat, float) - np.asarray(x_true, float)
    e[..., ATT] = np.asarray(wrap_angle(jnp.asarray(e[..., ATT])))
    return e


def _drift_rate(t, curve):
    ok = np.isfinite(curve)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(t[ok], curve[ok], 1)[0])


def _after_mask(collision, n_after: int):
    """(E, T) samples within n_after samples after an applied collision."""
    c = np.asarray(collision, bool)
    m = np.zeros_like(c)
    for k in range(min(n_after, c.shape[-1])):  # a log shorter than the window: all of it
        m[..., k:] |= c[..., : c.shape[-1] - k]
    return m


def score(out_cio, out_imu, time, velocity, collision, *, mode=None, truth_state=None,
          after_s: float = 1.0, alpha: float = 0.05, valid=None, frame: str = "body") -> dict[str, Any]:
    """Numbers (``result["metrics"]``, JSON-able) and curves (``result["curves"]``).

    ``velocity`` (E, T, 3) body-frame truth (or a reference); ``collision`` (E, T) the
    flags the CIO filter was given (accepted updates are counted from its outputs);
    ``mode`` (E, T) 0 flying / 1 rolling; ``truth_state`` (E, T, 15) for the
    full-state NEES (synthetic data).  ``valid`` (E, T, 3): the components of
    ``velocity`` that hold data (a reference with dropouts or per-axis flags): errors
    are taken over those only, a sample with none is left out, and no NEES is formed
    (a reference is not truth).  ``frame`` "world": ``velocity`` is in the world frame
    and each estimate is rotated there with its own attitude estimate."""
    time = np.asarray(time, float)
    vel = np.asarray(velocity, float)
    vmask = None if valid is None else np.asarray(valid, bool)
    if vmask is not None:
        vel = np.where(vmask, vel, 0.0)
    E, T = vel.shape[:2]
    dt = float(np.median(np.diff(time, axis=-1))) if T > 1 else 0.0
    t_rel = time[0] - time[0, 0]
    metrics: dict[str, Any] = {"n_episodes": int(E), "n_steps": int(T), "dt": dt}
    curves: dict[str, Any] = {"time": t_rel}
    applied = np.asarray(out_cio.contact.accepted, bool)
    metrics["n_collision_flags"] = int(np.asarray(collision, bool).sum())
    metrics["n_collision_updates_cio"] = int(applied.sum())
    after = _after_mask(applied, max(1, int(round(after_s / dt))) if dt > 0 else 1)
    final = np.zeros((E, T), bool)
    final[:, int(0.9 * T):] = True
    lo3, hi3 = chi2_bounds(3, E, alpha)
    if vmask is None:
        metrics["vel_nees_bounds"] = [lo3, hi3]
    scored = np.ones((E, T), bool) if vmask is None else vmask.any(-1)
    if vmask is not None:
        metrics["n_scored_samples"] = int(scored.sum())
        if not scored.any():
            raise SchemaError("/reference: no sample has a valid reference velocity component; nothing to score")
    for tag, out in (("cio", out_cio), ("imu", out_imu)):
        x = np.asarray(out.x, float)
        v_hat = x[..., VEL]
        if frame == "world":
            from cio_jax import geometry

            R = geometry.quat_to_rot(geometry.quat_from_rpy(x[..., ATT]))
            v_hat = np.einsum("...ij,...j->...i", R, v_hat)
        ev = v_hat - vel
        if vmask is not None:
            ev = np.where(vmask, ev, 0.0)
        sq = lambda where: float(rmse(ev, where=where & scored)) if (where & scored).any() else float("nan")  # noqa: E731
        metrics[f"vel_rmse_{tag}"] = sq(np.ones((E, T), bool))
        metrics[f"vel_rmse_final_{tag}"] = sq(final)
        metrics[f"vel_rmse_after_collision_{tag}"] = sq(after)
        with np.errstate(invalid="ignore"):
            curve = np.sqrt(np.sum(np.sum(ev**2, -1) * scored, 0) / np.sum(scored, 0))
        x = x.copy()
        x[..., VEL] = v_hat
        curves[f"vel_err_{tag}"] = curve
        curves[f"vel_{tag}"] = x[..., VEL]
        metrics[f"vel_drift_rate_{tag}"] = _drift_rate(t_rel, curve)
        if mode is not None:
            md = np.asarray(mode)
            for name, val in (("flying", 0), ("rolling", 1)):
                sel = md == val
                if sel.any():
                    metrics.setdefault(name, {})[f"vel_rmse_{tag}"] = sq(sel)
                    metrics[name][f"vel_rmse_after_collision_{tag}"] = sq(sel & after)
        metrics[f"ok_fraction_{tag}"] = float(np.mean(np.asarray(out.ok)))
        if out.P is not None and vmask is None:
            P = np.asarray(out.P, float)
            nv = np.asarray(nees(jnp.asarray(ev), jnp.asarray(P[..., VEL, VEL])))
            an = np.nanmean(nv, axis=0)
            curves[f"vel_nees_{tag}"] = an
            metrics[f"vel_nees_mean_{tag}"] = float(np.nanmean(an))
            metrics[f"vel_nees_inside_{tag}"] = fraction_inside(an, lo3, hi3)
            if truth_state is not None:
                e = _state_error(x[..., :N_STATE], truth_state)
                nf = np.asarray(nees(jnp.asarray(e), jnp.asarray(P[..., :N_STATE, :N_STATE])))
                anf = np.nanmean(nf, axis=0)
                lo, hi = chi2_bounds(N_STATE, E, alpha)
                metrics["nees_bounds"] = [lo, hi]
                curves[f"nees_{tag}"] = anf
                metrics[f"nees_mean_{tag}"] = float(np.nanmean(anf))
                metrics[f"nees_inside_{tag}"] = fraction_inside(anf, lo, hi)
        for sensor in ("gyro", "accel", "contact", "wheel", "ground"):
            info = getattr(out, sensor)
            if info is None:
                continue
            used = np.asarray(info.accepted, bool)
            if not used.any():
                continue
            dof = int(np.max(np.asarray(info.dof)[used]))
            mean_t, cnt = average_nis(jnp.asarray(info.nis), jnp.asarray(info.dof), jnp.asarray(used))
            mean_t, cnt = np.asarray(mean_t), np.asarray(cnt)
            lo, hi = chi2_bounds(dof, E, alpha)
            full = cnt == E
            metrics[f"nis_{sensor}_mean_{tag}"] = float(np.mean(np.asarray(info.nis)[used]))
            metrics[f"nis_{sensor}_dof"] = dof
            if full.any():
                metrics[f"nis_{sensor}_inside_{tag}"] = fraction_inside(mean_t[full], lo, hi)
                metrics[f"nis_{sensor}_bounds"] = [lo, hi]
    for key in ("vel_rmse", "vel_rmse_after_collision", "vel_rmse_final"):
        a, b = metrics[f"{key}_cio"], metrics[f"{key}_imu"]
        metrics[f"{key}_ratio_cio_over_imu"] = float(a / b) if b > 0 else float("nan")
    for name in ("flying", "rolling"):
        if name in metrics:
            a, b = metrics[name]["vel_rmse_cio"], metrics[name]["vel_rmse_imu"]
            metrics[name]["vel_rmse_ratio_cio_over_imu"] = float(a / b) if b > 0 else float("nan")
    curves.update(truth_vel=vel if vmask is None else np.where(vmask, vel, np.nan), collision=applied, mode=None if mode is None else np.asarray(mode))
    return {"metrics": metrics, "curves": curves}


# --------------------------------------------------------------------------- logs

def detector_events(log, *, when: str = "after", vehicle=None, settings=None, return_in_event=False):
    """Collision flags and normals from the project's detector on a FlightLog, the
    same workflow as ``cio detect`` (``cio_jax.pipeline.detect.detect_log``: terms of
    W (8) from the log's contents, flight mode and gate, thrust-model check and
    fallback, threshold, the high-g rule): its in-event flags and force-direction
    normals (the external force pushes the robot away from the wall, i.e. from the
    wall into the robot), turned into update times like ``events_from_truth``.
    Runs on every log ``cio detect`` accepts (a Rollocopter log with encoders, a
    multirotor log with rotor PWM or speeds, an IMU alone).  ``vehicle``: a
    VehicleConfig, built-in name or TOML path (default: the log's vehicle_toml, else
    the built-in Rollocopter); ``settings``: ``EstimatorSettings`` used as given
    instead of the log's default rule."""
    from cio_jax.pipeline.detect import DetectOptions, detect_log

    res = detect_log(log, vehicle, DetectOptions(), settings=settings)
    ine = np.asarray(res.out.in_event, bool)
    c, n = events_from_truth(ine, np.asarray(res.out.normal_hat), when)
    if return_in_event:
        return c, n, ine
    return c, n


class EventChoice(NamedTuple):
    """The collision input chosen for a log: flags (E, T), normals (E, T, 3), the
    source used ("detector", "truth" or "none"), the raw in-event / in-collision
    flags (E, T) and, for ``auto``, why that source was chosen."""

    collision: np.ndarray
    normal: np.ndarray
    source: str
    in_event: np.ndarray
    reason: str


def _has_collision_truth(log) -> bool:
    tr = log.truth
    return tr is not None and tr.in_collision is not None and tr.normal is not None


def choose_events(log, source: str = "auto", *, when: str = "after") -> EventChoice:
    """Collision input for a FlightLog.  ``source``: "detector" (``detector_events``),
    "truth" (/truth/in_collision and /truth/normal), "none" (no collision updates:
    CIO then equals the IMU-only filter), or "auto": the detector when the log has
    what the detector needs (it is tried; a ``SchemaError`` naming a missing field
    means it cannot run), else truth when the log has collision truth, else none."""
    if source not in EVENT_SOURCES:
        raise CioError(f"events: expected one of {EVENT_SOURCES}, got {source!r}")
    E, T = np.shape(log.time)
    reason = f"--events {source}"
    if source == "auto":
        try:
            c, n, ev = detector_events(log, when=when, return_in_event=True)
            return EventChoice(c, n, "detector", ev, "auto: the log has what the detector needs")
        except SchemaError as e:
            why = str(e)
        source = "truth" if _has_collision_truth(log) else "none"
        reason = (f"auto: the detector cannot run on this log ({why}); "
                  + ("collision truth used" if source == "truth" else "no collision truth either: no collision updates"))
    if source == "detector":
        c, n, ev = detector_events(log, when=when, return_in_event=True)
        return EventChoice(c, n, "detector", ev, reason)
    if source == "none":
        return EventChoice(np.zeros((E, T), bool), np.zeros((E, T, 3)), "none", np.zeros((E, T), bool), reason)
    if not _has_collision_truth(log):
        raise SchemaError("/truth/in_collision, /truth/normal: missing from the log "
                          "(needed for --events truth; --events detector or none run without them)")
    truth = log.truth
    c, n = events_from_truth(truth.in_collision, truth.normal, when)
    return EventChoice(c, n, "truth", np.asarray(truth.in_collision, bool), reason)


def log_events(log, source: str = "auto", *, when: str = "after", return_in_event=False):
    """(collision, normal, source_used) for a FlightLog (``choose_events``: "truth",
    "detector", "none" or "auto" = the detector when the log has what it needs, else
    truth when present, else none).  ``return_in_event``: also the raw (E, T)
    in-event/in-collision flags (wheel-odometry gating)."""
    ch = choose_events(log, source, when=when)
    return (ch.collision, ch.normal, ch.source, ch.in_event) if return_in_event else \
        (ch.collision, ch.normal, ch.source)


def evaluation_config(log=None, *, contact: str = "normal", motion: str = "rigid", attitude: str = "auto",
                      bias: bool = False, wheel: bool = False, ground: bool = True, **kw) -> EkfConfig:
    """The ``EkfConfig`` of the evaluation presets (``ekf_preset``: with the
    defaults and ``default_params()`` it is the ``"ahrs"`` preset; the
    ``"measured"`` preset is this with ``bias=True``): rigid-body
    kinematics, the 1-D normal collision update, the AHRS attitude fused when the
    log has one (``attitude`` "auto"/"on"/"off"), the rolling ground-contact
    constraint (on: it applies only to samples with ``/mode`` = 1, so it is a no-op
    in flight), optional bias states and wheel odometry.  With bias states the accelerometer is fused through h(x) = a − Rᵀg
    + b_a (gravity coupled through the attitude).  Other ``EkfConfig`` fields by
    keyword."""
    if attitude not in ("auto", "on", "off"):
        raise CioError(f"attitude: expected 'auto', 'on' or 'off', got {attitude!r}")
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
    noise; ``bias`` optional).  ``param_kw`` go to ``default_params`` (σ_n, limits,
    gates)."""
    if preset not in EKF_PRESETS:
        raise CioError(f"preset: expected one of {EKF_PRESETS}, got {preset!r}")
    dtype = dtype or jnp.zeros(()).dtype
    if preset == "ahrs":
        b = bool(bias)
        cfg = evaluation_config(log, contact=contact, motion=motion, attitude=attitude, bias=b, wheel=wheel,
                                ground=ground)
        return EkfPreset(preset, cfg, default_params(dtype, bias=b, **param_kw), None)
    if bias is False:
        raise CioError("bias: the 'measured' preset always has the bias states; bias=False is the 'ahrs' preset's "
                       "option")
    if log is None:
        raise CioError("log: the 'measured' preset measures its process noise on the log's IMU; got None")
    from cio_jax.ekf import AHRS_AID_RATE_HZ, measured_params, measured_q

    cfg = evaluation_config(log, contact=contact, motion=motion, attitude=attitude, bias=True, wheel=wheel,
                            ground=ground)
    mq = measured_q(log.time, log.gyro, log.accel, sensor_params)
    params = measured_params(log.time, log.gyro, log.accel, dtype, sensor_params=sensor_params, **param_kw)
    return EkfPreset(preset, cfg, params, AHRS_AID_RATE_HZ if cfg.use_attitude else None, mq)


class ScoreTarget(NamedTuple):
    """What ``evaluate_log`` scores against: ``kind`` "truth" or "reference",
    ``velocity`` (E, T, 3) in ``frame`` ("body" or "world"), ``valid`` (E, T, 3) or
    None (all), ``label`` as printed, and the initial state's position (E, 3),
    attitude (E, 4) and body velocity (E, 3) at the first sample, with ``x0_note``."""

    kind: str
    velocity: np.ndarray
    frame: str
    valid: np.ndarray | None
    label: str
    position0: np.ndarray
    quat0: np.ndarray
    velocity0: np.ndarray
    x0_note: str


def score_target(log) -> ScoreTarget:
    """Truth (position, velocity, quat) when the log has it, else its ``/reference``
    velocity; ``SchemaError`` naming what is missing otherwise.  Without truth the
    initial state is the reference at the first sample: its position (0 where not
    valid), its attitude, else the AHRS attitude, else level from the first
    accelerometer sample (yaw 0), and its velocity rotated into the body frame (0 for
    components it does not give there)."""
    tr = log.truth
    have = [k for k in ("position", "velocity", "quat") if tr is not None and getattr(tr, k) is not None]
    if len(have) == 3:
        return ScoreTarget("truth", np.asarray(tr.velocity, float), "body", None, "truth",
                           tr.position[:, 0], tr.quat[:, 0], tr.velocity[:, 0], "truth at the first sample")
    ref = log.reference
    if ref is None or (ref.velocity is None and ref.velocity_body is None):
        missing = [f"/truth/{k}" for k in ("position", "velocity", "quat") if k not in have]
        what = ", ".join(missing) + " (or a /reference velocity)"
        raise SchemaError(f"{what}: missing from the log (needed for cio evaluate, which scores the estimates "
                          "against truth or a reference trajectory); import the flight with a reference stream "
                          "(motion capture or the flight stack's estimate: docs/real-logs.md), or use "
                          "`cio tune LOG --loss nll` (innovation consistency, no reference) or `cio detect LOG`")
    from cio_jax import geometry

    E = log.n_episodes
    notes = []
    world = ref.velocity is not None
    vel = ref.data("velocity" if world else "velocity_body")
    valid = ~np.isnan(vel)
    # attitude at the first sample: the reference's, else the AHRS's, else level
    q0 = np.tile([1.0, 0.0, 0.0, 0.0], (E, 1))
    src = np.full(E, "level from the first accelerometer sample (yaw 0)", dtype=object)
    a0 = np.where(np.isfinite(log.accel[:, 0]), log.accel[:, 0], [0.0, 0.0, 9.81])
    lvl = np.stack([np.arctan2(a0[:, 1], a0[:, 2]), np.arctan2(-a0[:, 0], np.hypot(a0[:, 1], a0[:, 2])),
                    np.zeros(E)], -1)
    q0 = np.asarray(geometry.quat_from_rpy(lvl))
    for name, cand in (("AHRS attitude", log.valid_data("attitude") if log.attitude is not None else None),
                       ("reference attitude", ref.data("quat"))):
        if cand is not None:
            ok = np.isfinite(cand[:, 0]).all(-1)
            q0 = np.where(ok[:, None], np.nan_to_num(cand[:, 0]), q0)
            src = np.where(ok, name, src)
    notes.append("attitude: " + ", ".join(sorted(set(src.tolist()))))
    pos = ref.data("position")
    p0 = np.zeros((E, 3)) if pos is None else np.nan_to_num(pos[:, 0])
    notes.append("position: " + ("reference" if pos is not None and np.isfinite(pos[:, 0]).all() else
                                 "reference where valid, else 0" if pos is not None else "0 (no reference position)"))
    v0 = np.nan_to_num(vel[:, 0])
    if world:
        v0 = np.einsum("eji,ej->ei", np.asarray(geometry.quat_to_rot(q0)), v0)   # R^T v_world
    unknown = [a for i, a in enumerate("xyz") if not valid[:, 0, i].all()]
    notes.append("velocity: reference" + (f" ({', '.join(unknown)} not given there: 0)" if unknown else ""))
    label = f"reference: {ref.describe()}"
    return ScoreTarget("reference", vel, "world" if world else "body", valid, label, p0, q0, v0,
                       "the reference at the first sample: " + "; ".join(notes))


def check_delay(log, delay_s: float) -> int:
    """The collision-update delay in samples; ``CioError`` if it is negative or not
    shorter than the log (every update would fall off its end: CIO would equal IMU-only)."""
    if not (np.isfinite(delay_s) and delay_s >= 0):
        raise CioError(f"--delay: expected a number of seconds >= 0, got {delay_s!r}")
    if not delay_s:
        return 0
    t = np.asarray(log.time, float)
    dt = float(np.median(np.diff(t, axis=-1)))
    span = float(np.min(t[:, -1] - t[:, 0]))
    n = int(round(delay_s / dt))
    if n >= t.shape[-1] - 1 or delay_s >= span:
        raise CioError(f"--delay: {delay_s:g} s is not shorter than the log ({span:.4g} s per episode): every "
                       "collision update would fall after its end (CIO would equal IMU-only); give a delay of "
                       "a fraction of a second")
    return n


def evaluate_ekf_log(log, *, events: str = "auto", config: EkfConfig | None = None,
                     params: EkfParams | None = None, runner=None, after_s: float = 1.0,
                     when: str = "after", delay_s: float = 0.0, dtype=None, event_data=None,
                     start: str = "align", preset: str | None = None,
                     attitude_rate_hz: float | None = None) -> dict[str, Any]:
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
    that rate only (``None``: every sample, or the preset's rate).  ``event_data``
    reuses ``log_events(..., return_in_event=True)`` across calls (the detector is
    the slow part)."""
    if start not in STARTS:
        raise CioError(f"start: expected one of {STARTS}, got {start!r}")
    target = score_target(log)
    n_delay = check_delay(log, delay_s)
    pre = None
    if config is None and params is None:
        pre = ekf_preset(log, preset or EKF_PRESETS[0], dtype=dtype)
        config, params = pre.config, pre.params
        attitude_rate_hz = pre.attitude_rate_hz if attitude_rate_hz is None else attitude_rate_hz
    elif preset is not None:
        raise CioError(f"preset: {preset!r} builds config and params; given with config or params it would be "
                       "ignored (pass ekf_preset(log, preset).config/.params instead)")
    config = config or evaluation_config(log)
    params = params or default_params(dtype or jnp.zeros(()).dtype, bias=config.bias)
    if attitude_rate_hz is not None and not (isinstance(attitude_rate_hz, (int, float)) and attitude_rate_hz > 0):
        raise CioError(f"attitude_rate_hz: expected a rate > 0 [Hz] (inf = every sample) or None, got "
                       f"{attitude_rate_hz!r}")
    dtype = params.Q.dtype
    runner = runner or run_batch
    reason = "given"
    if event_data is None:   # (collision, normal, source, in_event), e.g. from log_events, to reuse
        ch = choose_events(log, events, when=when)
        event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
    collision, normal, used, in_event = event_data
    if n_delay:
        collision, normal = delay_events(collision, normal, n_delay)
    wheel = None
    if config.wheel:
        from cio_jax.ekf import wheel_speed
        from cio_jax.model import default as default_vehicle

        vp = (log.vehicle() if log.vehicle_toml else default_vehicle()).params()
        wheel = wheel_speed(log, float(vp.wheel_radius), reject=in_event)
    attitude = log.valid_data("attitude") if config.use_attitude else None  # /valid/attitude honoured
    if attitude is not None and attitude_rate_hz is not None:
        from cio_jax.ekf import decimate_aid

        attitude = decimate_aid(attitude, log.time, attitude_rate_hz)
    rolling = (np.asarray(log.mode) == 1) if config.ground else None
    inputs = make_inputs(log.time, log.gyro, log.accel, attitude, collision, normal, dtype=dtype, wheel=wheel,
                         rolling=rolling)
    align_msg = ""
    if start == "align":
        from cio_jax.ekf import align_log, ekf_initial_state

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
    out_cio = runner(config, params, inputs, x0, P0)
    # the baseline: the same filter without contact updates (and without wheels
    # or the ground constraint: the paper's IMU-only comparison)
    base = imu_only(config)
    out_imu = runner(base, params, inputs._replace(wheel=None, rolling=None), x0, P0)
    res = score(out_cio, out_imu, log.time, target.velocity, collision, mode=log.mode, after_s=after_s,
                valid=target.valid, frame=target.frame)
    m = res["metrics"]
    if target.kind == "reference":   # the figures' black line is the reference, named as such
        res["curves"]["truth_label"] = f"{target.label} ({target.frame} frame)"
    m["events"] = used
    m["events_reason"] = reason
    m["scored_against"] = target.label
    m["estimator"] = "ekf"
    m["start"] = start
    m["initial_state"] = x0_note
    if start == "align":
        m["alignment_message"] = align_msg
    _target_metrics(m, log, target, delay_s)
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


#: the figures of the truth-start run reported beside the aligned start (``metrics["truth_start"]``)
_BESIDE_PREFIXES = ("vel_rmse", "vel_nees", "vel_drift", "vel_world", "tilt_rms", "heading_rms", "ok_fraction")


def _has_truth(log) -> bool:
    tr = log.truth
    return tr is not None and all(getattr(tr, k) is not None for k in ("position", "velocity", "quat"))


def _evaluate_ins_reference(log, target: ScoreTarget, *, event_data, aid, aid_rate_hz, config, params, runner,
                            after_s, dtype, sensor_params) -> dict[str, Any]:
    """The INS from the start-up alignment on a log without truth, scored against its
    ``/reference`` (``score_target``): the same runs as ``evaluate_ins_log``'s aligned
    start (its input assembly), the estimate put in the reference's frame (world:
    the INS's world velocity; body: Rᵀv)."""
    from cio_jax import ekf as ins
    from cio_jax.ekf import align_log
    from cio_jax.pipeline.evaluate_ins import _for_score

    dtype = dtype or jnp.zeros(()).dtype
    params = params or ins.default_ins_params(dtype, sensor_params)
    config = config or ins.InsConfig(contact="normal", ground=True, aid=aid, zupt=True)
    runner = runner or ins.run_ins_batch
    collision, normal, used, in_event = event_data
    al = align_log(log, sensor_params=sensor_params)
    att = ins.decimate_aid(log.valid_data("attitude"), log.time, aid_rate_hz) if config.aid != "none" else None
    wheel = None
    if config.wheel:
        from cio_jax.ekf import wheel_speed
        from cio_jax.model import default as default_vehicle

        vp = (log.vehicle() if log.vehicle_toml else default_vehicle()).params()
        wheel = wheel_speed(log, float(vp.wheel_radius), reject=in_event)
    inputs = ins.make_ins_inputs(log.time, log.gyro, log.accel, attitude=att, collision=collision, normal=normal,
                                 wheel=wheel, rolling=np.asarray(log.mode) == 1, zupt=al.rest, dtype=dtype)
    x0, P0 = jnp.asarray(al.x0, dtype), jnp.asarray(al.P0, dtype)
    outs = [runner(c, params, inputs, x0, P0) for c in (config, ins.ins_imu_only(config))]
    scored = []
    for out in outs:
        s = _for_score(out)
        if target.frame == "world":
            s.x[..., 6:9] = np.asarray(out.x)[..., 3:6]   # the INS's nominal world velocity (p, v, q, b_a, b_g)
        scored.append(s)
    res = score(scored[0], scored[1], log.time, target.velocity, collision, mode=log.mode, after_s=after_s,
                valid=target.valid)
    m = res["metrics"]
    m.update(events=used, estimator="ins", start="align", attitude_aid=config.aid,
             attitude_aid_rate_hz=float(aid_rate_hz) if config.aid != "none" else None,
             ground_constraint=config.ground, wheel_odometry=config.wheel,
             float=str(np.dtype(np.asarray(outs[0].x).dtype)))
    dt = float(np.median(np.diff(np.asarray(log.time), axis=-1)))
    m["alignment"] = {"at_rest": [bool(b) for b in al.at_rest],
                      "rest_s": [float(max(0, b - a) * dt) for a, b in zip(al.rest_start, al.rest_end)],
                      "heading": al.heading, "message": al.message}
    return res


def evaluate_log(log, *, estimator: str | None = None, start: str | None = None, events: str = "auto",
                 config=None, params=None, runner=None, after_s: float = 1.0, when: str = "after",
                 delay_s: float = 0.0, dtype=None, event_data=None, aid: str | None = None,
                 aid_rate_hz: float | None = None, truth_start_beside: bool = True,
                 sensor_params=None, preset: str | None = None,
                 attitude_rate_hz: float | None = None) -> dict[str, Any]:
    """What ``cio evaluate`` runs: CIO against the same estimator on the IMU alone, on
    every episode of a FlightLog, scored against its truth or, without truth, its
    ``/reference`` (``score_target``).

    ``estimator``: ``"ins"`` (the default, unless ``config`` is an ``EkfConfig`` or
    ``params`` ``EkfParams``: then ``"ekf"``; the strapdown error-state INS,
    ``cio_jax.pipeline.evaluate_ins.evaluate_ins_log``; ``config`` an ``InsConfig``,
    ``params`` ``InsParams``, ``runner`` like ``run_ins_batch``) or ``"ekf"`` (the
    robot_localization-family filter, ``evaluate_ekf_log``; ``EkfConfig``,
    ``EkfParams``, ``run_batch``).  ``start``: ``"align"`` (the IMU-only start-up
    alignment, no truth used; the default of both estimators) or ``"truth"`` (the
    truth, or the reference, at the first sample: a study protocol).  ``preset``,
    ``attitude_rate_hz``: the EKF's evaluation preset (``ekf_preset``: "measured",
    the default, or "ahrs", the previous one) and its AHRS fusion rate
    (``evaluate_ekf_log``).
    ``truth_start_beside``: with ``start="align"`` on a log with truth, also run the
    truth start and put its figures under ``metrics["truth_start"]``.  ``aid``,
    ``aid_rate_hz``: the INS's AHRS attitude aid (``evaluate_ins_log``).  ``event_data``
    reuses ``log_events(..., return_in_event=True)`` across calls (the detector is the
    slow part); ``delay_s`` shifts the collision updates for either estimator.  The
    metrics say ``estimator`` and ``start``."""
    if estimator is None:
        estimator = "ekf" if isinstance(config, EkfConfig) or isinstance(params, EkfParams) else "ins"
    if estimator not in ESTIMATORS:
        raise CioError(f"estimator: expected one of {ESTIMATORS}, got {estimator!r}")
    start = start or "align"
    if start not in STARTS:
        raise CioError(f"start: expected one of {STARTS}, got {start!r}")
    if estimator != "ekf" and (preset is not None or attitude_rate_hz is not None):
        raise CioError("preset, attitude_rate_hz: apply to estimator='ekf' only (the INS's AHRS option is aid, "
                       "aid_rate_hz)")
    if estimator == "ekf":
        if aid is not None or aid_rate_hz is not None:
            raise CioError("aid, aid_rate_hz: apply to estimator='ins' only (the EKF fuses the AHRS through "
                           "evaluation_config(attitude=...))")
        if config is not None and not isinstance(config, EkfConfig):
            raise CioError(f"config: expected an EkfConfig for estimator='ekf', got {type(config).__name__}")
        both = truth_start_beside and start == "align" and _has_truth(log)
        reason = None
        if both and event_data is None:   # the detector runs once for both starts
            score_target(log)
            ch = choose_events(log, events, when=when)
            event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
        kw = dict(events=events, config=config, params=params, runner=runner, after_s=after_s, when=when,
                  delay_s=delay_s, dtype=dtype, event_data=event_data, preset=preset,
                  attitude_rate_hz=attitude_rate_hz)
        res = evaluate_ekf_log(log, start=start, **kw)
        if reason is not None:
            res["metrics"]["events_reason"] = reason
        return _with_beside(res, evaluate_ekf_log(log, start="truth", **kw) if both else None)

    from cio_jax import ekf as ins
    from cio_jax.pipeline.evaluate_ins import DEFAULT_AID_RATE_HZ, evaluate_ins_log, resolve_aid

    if config is not None and not isinstance(config, ins.InsConfig):
        raise CioError(f"config: expected an InsConfig for estimator='ins', got {type(config).__name__} "
                       "(an EkfConfig is for estimator='ekf')")
    if params is not None and not isinstance(params, ins.InsParams):
        raise CioError(f"params: expected InsParams for estimator='ins', got {type(params).__name__} "
                       "(EkfParams, e.g. from cio tune, are for estimator='ekf')")
    aid = resolve_aid(log, aid) if config is None else config.aid
    aid_rate_hz = DEFAULT_AID_RATE_HZ if aid_rate_hz is None else aid_rate_hz
    target = score_target(log)
    n_delay = check_delay(log, delay_s)
    reason = "given"
    if event_data is None:
        ch = choose_events(log, events, when=when)
        event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
    collision, normal, used, in_event = event_data
    if n_delay:
        collision, normal = delay_events(collision, normal, n_delay)
    ev = (collision, normal, used, in_event)
    if config is None:   # zero-velocity updates compiled in for both starts (a truth start has no rest flags)
        config = ins.InsConfig(contact="normal", ground=True, aid=aid, zupt=True)
    if target.kind == "reference":
        if start == "truth":
            raise SchemaError("/truth/position, /truth/velocity, /truth/quat: missing from the log (needed for "
                              "start='truth'; the default start='align' needs no truth)")
        res = _evaluate_ins_reference(log, target, event_data=ev, aid=aid, aid_rate_hz=aid_rate_hz, config=config,
                                      params=params, runner=runner, after_s=after_s, dtype=dtype,
                                      sensor_params=sensor_params)
        res["curves"]["truth_label"] = f"{target.label} ({target.frame} frame)"
        beside = None
    else:
        kw = dict(events=events, aid=aid, aid_rate_hz=aid_rate_hz, config=config, params=params, runner=runner,
                  after_s=after_s, when=when, dtype=dtype, event_data=ev, sensor_params=sensor_params)
        res = evaluate_ins_log(log, start=start, **kw)
        beside = evaluate_ins_log(log, start="truth", **kw) if truth_start_beside and start == "align" else None
    m = res["metrics"]
    m["events_reason"] = reason
    m["scored_against"] = target.label
    al = m.get("alignment")
    m["initial_state"] = ("the truth at the first sample (pose, velocity), biases 0 with their priors"
                          if start == "truth" else "the start-up alignment (IMU only; yaw "
                          + ("from the AHRS)" if al and al["heading"] == "ahrs" else "0: no heading reference)"))
    _target_metrics(m, log, target, delay_s)
    m["contact_model"] = config.contact
    return _with_beside(res, beside)


def _target_metrics(m, log, target: ScoreTarget, delay_s: float) -> None:
    """What both estimators report about the score target and the delay."""
    if target.kind == "reference":
        m["reference_source"] = log.reference.describe()
        m["reference_frame"] = target.frame
        m["reference_components"] = [a for i, a in enumerate("xyz") if target.valid[..., i].any()]
    m["delay_s"] = float(delay_s)


def _with_beside(res, beside):
    """Put the truth-start figures of ``beside`` under ``metrics["truth_start"]``."""
    if beside is None:
        return res
    bm = beside["metrics"]
    sub = {k: v for k, v in bm.items() if k.startswith(_BESIDE_PREFIXES)}
    for mode in ("flying", "rolling"):
        if mode in bm:
            sub[mode] = bm[mode]
    sub["n_collision_updates_cio"] = bm["n_collision_updates_cio"]
    res["metrics"]["truth_start"] = sub
    return res


def metrics_json(result: dict[str, Any]) -> str:
    """The metrics as JSON through the package's one encoder (``results.to_json``; keys sorted)."""
    from cio_jax.jsonio import to_jsonable

    return json.dumps(to_jsonable(result["metrics"]), indent=2, sort_keys=True, allow_nan=False)


def evaluate(log, **kw):
    """``evaluate_log`` as a typed ``EvaluateResult`` (same keywords)."""
    from cio_jax.pipeline.results import EvaluateResult

    res = evaluate_log(log, **kw)
    return EvaluateResult(res["metrics"], res["curves"])
