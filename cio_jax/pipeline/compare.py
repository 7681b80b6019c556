"""CIO against the IMU-only baseline: run both filters on the same inputs
(``run_cio_and_imu``), choose what they are scored against (``score_target``:
truth, or a logged flight's ``/reference``) and score them (``score``: velocity
RMSE overall, per mode, after collisions and at the end of the run; drift rate;
NEES/NIS against chi-square bounds; curves for ``cio_jax.metrics.plot_evaluation``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import dataclasses

import jax.numpy as jnp
import numpy as np

from cio_jax import geometry, model
from cio_jax.ekf import (ATT, N_STATE, VEL, InsConfig, imu_only, ins_imu_only, run_batch, run_ins_batch,
                         wheel_speed, wrap_angle)
from cio_jax.errors import CioError, SchemaError
from cio_jax.metrics import average_nis, chi2_bounds, fraction_inside, nees, rmse
from cio_jax.pipeline.results import EvaluateResult

#: the initial states of the evaluation: the start-up alignment (the first is the default) or the truth
STARTS = ("align", "truth")
#: prior σ of the bias states (x0 = 0): accelerometer [m/s²], gyro [rad/s]
ACCEL_BIAS_PRIOR_STD = 0.05
GYRO_BIAS_PRIOR_STD = 3e-3


# --------------------------------------------------------------------------- the two runs

class FilterPair(NamedTuple):
    """The outputs of the two runs of ``run_cio_and_imu``: ``cio`` (collision, and
    where configured ground and wheel, updates) and ``imu`` (the IMU-only baseline)."""

    cio: Any
    imu: Any


class FilterRuns(NamedTuple):
    """The four runs of ``run_cio_and_imu(..., drag=True)``: ``cio`` and ``imu`` as in
    ``FilterPair`` (no drag measurement), ``cio_drag`` (CIO + drag) and ``drag`` (the
    drag-aided IMU-only INS: IMU + drag, no contact)."""

    cio: Any
    imu: Any
    cio_drag: Any
    drag: Any


def run_cio_and_imu(config, params, inputs, x0, P0, *, runner=None, imu=None, drag: bool = False,
                    drag_imu=None):
    """Run CIO and the IMU-only baseline on the same inputs and initial state.

    The baseline is the same filter without contact updates: for the
    robot_localization family ``imu_only(config)`` on the inputs without wheel speeds
    or rolling flags (the paper's IMU-only comparison); for the strapdown INS
    ``ins_imu_only(config)`` on the same inputs (the alignment's zero-velocity updates
    and the attitude aid stay: they are not contact).

    Args:
        config: an ``EkfConfig`` (the robot_localization family) or an ``InsConfig``
            (the strapdown INS).
        params: the filter's ``EkfParams`` or ``InsParams``.
        inputs: ``EkfInputs`` (``make_inputs``) or ``InsInputs`` (``make_ins_inputs``).
        x0: initial states (E, n).
        P0: initial covariances (E, n, n).
        runner: ``runner(config, params, inputs, x0, P0) -> outputs``; default
            ``run_batch`` or ``run_ins_batch`` (entry points pass a jitted one).
        imu: the baseline's outputs of an earlier call on the same IMU samples,
            parameters and initial state (or what the caller kept of them: the sweep
            keeps its error sums), returned as given instead of running it again (the
            baseline does not see the collision input).
        drag: the strapdown INS only: also run the two drag-aided estimators
            (``InsConfig.drag``, ``inputs.drag_mu``).  ``cio`` and ``imu`` are then
            ``config`` with the drag measurement off, ``cio_drag`` and ``drag`` with it on
            (``config.drag``, or ``"still-air"`` where that is ``"none"``).  Off, the
            two runs are ``config`` as given.
        drag_imu: like ``imu``, for the drag-aided IMU-only run.

    Returns:
        ``FilterPair(cio, imu)`` of the runner's outputs; with ``drag``,
        ``FilterRuns(cio, imu, cio_drag, drag)``.
    """
    ins = isinstance(config, InsConfig)
    if drag:
        if not ins:
            raise CioError("expected an InsConfig with drag=True (the drag measurement is the strapdown INS's)",
                           field="config")
        on = dataclasses.replace(config, drag=config.drag if config.drag != "none" else "still-air")
        pair = run_cio_and_imu(dataclasses.replace(config, drag="none"), params, inputs, x0, P0, runner=runner,
                               imu=imu)
        pair_d = run_cio_and_imu(on, params, inputs, x0, P0, runner=runner, imu=drag_imu)
        return FilterRuns(pair.cio, pair.imu, pair_d.cio, pair_d.imu)
    runner = runner or (run_ins_batch if ins else run_batch)
    out_cio = runner(config, params, inputs, x0, P0)
    if imu is None:
        if ins:
            imu = runner(ins_imu_only(config), params, inputs, x0, P0)
        else:
            imu = runner(imu_only(config), params, inputs._replace(wheel=None, rolling=None), x0, P0)
    return FilterPair(out_cio, imu)


def wheel_odometry(log, in_event):
    """The rolling wheel-speed input of the CIO filter (``cio_jax.ekf.wheel_speed``).

    Args:
        log: a FlightLog with encoder counts; its vehicle (``vehicle_toml``, else the
            built-in Rollocopter) gives the wheel radius.
        in_event: (E, T) in-event flags: the samples rejected (a wheel in a collision).

    Returns:
        What ``wheel_speed`` returns for the log.
    """
    vp = (log.vehicle() if log.vehicle_toml else model.default()).params()
    return wheel_speed(log, float(vp.wheel_radius), reject=in_event)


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
          after_s: float = 1.0, alpha: float = 0.05, valid=None, frame: str = "body") -> EvaluateResult:
    """Score CIO against the IMU-only baseline.

    Args:
        out_cio: the CIO filter's outputs (``x`` with the velocity at ``VEL``, ``P``,
            ``ok``, per-sensor ``UpdateInfo``).
        out_imu: the IMU-only filter's outputs, alike.
        time: (E, T) sample times [s].
        velocity: (E, T, 3) body-frame truth (or a reference).
        collision: (E, T) the flags the CIO filter was given (accepted updates are
            counted from its outputs).
        mode: (E, T) 0 flying / 1 rolling, or ``None``.
        truth_state: (E, T, 15) for the full-state NEES (synthetic data), or ``None``.
        after_s: the window [s] after an accepted collision update of the "after
            collision" RMSE.
        alpha: the chi-square bounds' level (0.05: 95 %).
        valid: (E, T, 3) the components of ``velocity`` that hold data (a reference
            with dropouts or per-axis flags): errors are taken over those only, a
            sample with none is left out, and no NEES is formed (a reference is not
            truth); ``None``: all.
        frame: ``"world"``: ``velocity`` is in the world frame and each estimate is
            rotated there with its own attitude estimate; ``"body"``: as it is.

    Returns:
        ``EvaluateResult``: ``metrics`` (JSON-able numbers: velocity RMSE overall,
        per mode, after collisions and over the last 10 %; drift rate; NEES/NIS with
        their chi-square bounds) and ``curves`` (for ``plot_evaluation``).

    Raises:
        SchemaError: ``valid`` leaves no sample to score.
    """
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
    curves.update(truth_vel=vel if vmask is None else np.where(vmask, vel, np.nan), collision=applied,
                  mode=None if mode is None else np.asarray(mode))
    return EvaluateResult(metrics, curves)


# --------------------------------------------------------------------------- what is scored against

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
    components it does not give there).

    Args:
        log: the FlightLog.

    Returns:
        ``ScoreTarget``.

    Raises:
        SchemaError: the log has neither truth nor a reference velocity.
    """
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


def target_metrics(m: dict[str, Any], log, target: ScoreTarget, delay_s: float) -> None:
    """Add what both estimators report about the score target and the delay to ``m``.

    Args:
        m: the metrics dict of ``score``, updated in place.
        log: the FlightLog scored.
        target: its ``score_target``.
        delay_s: the collision-update delay [s].
    """
    if target.kind == "reference":
        m["reference_source"] = log.reference.describe()
        m["reference_frame"] = target.frame
        m["reference_components"] = [a for i, a in enumerate("xyz") if target.valid[..., i].any()]
    m["delay_s"] = float(delay_s)
