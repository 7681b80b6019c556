"""Tuning the strapdown INS's noise (``cio tune --estimator ins``; docs/tuning.md,
"Tuning the INS").

The filter is ``cio_jax.ekf``'s error-state INS (``make_ins``) run exactly as ``cio
evaluate --estimator ins`` runs it: the start-up alignment (zero-velocity updates in
the pre-mission rest), the AHRS tilt aid at its rate where the log has one, the 1-D
collision update, the ground constraint while rolling, optional wheel odometry.  What
is tuned are scalars of ``InsParams``, each through θ = log(value) (positive by
construction; a σ or a noise density, never a variance, so a step in θ is the same
relative change for every name):

========================  =====================================  ==========================
name                      InsParams field                         unit
========================  =====================================  ==========================
``accel_density``         ``accel_density``                       m/s²/√Hz (white noise)
``gyro_density``          ``gyro_density``                        rad/s/√Hz
``accel_bias_rw``         ``accel_bias_rw``                       m/s³/√Hz (bias random walk)
``gyro_bias_rw``          ``gyro_bias_rw``                        rad/s²/√Hz
``normal_std``            σ_n: ``var_normal`` = σ_n²             m/s (collision update)
``ground_lateral_std``    ``R_ground[0, 0]`` = σ²                m/s (no speed along the axle)
``ground_vertical_std``   ``R_ground[1, 1]`` = σ²                m/s (none off the ground)
``wheel_std``             ``var_wheel`` = σ²                     m/s (wheel odometry)
``aid_tilt_std``          ``aid_tilt_std``                        rad (AHRS tilt aid)
``aid_yaw_std``           ``aid_yaw_std``                         rad (AHRS heading aid)
========================  =====================================  ==========================

The data (``TuneData``) hold ``InsInputs`` (E, T, ...), the alignment's x0 (E, 16) and
P0 (E, 15, 15), and as ``truth`` the *world-frame* velocity (E, T, 3) (truth, or a
world-frame reference; a body-frame reference with ``vel_world`` 0: the estimate is
then rotated into the body frame with its own attitude, v_b = R̂ᵀ v̂).  The losses are
those of the EKF tuner (``LOSSES``), over the updates the INS makes (zero-velocity,
aid, collision, ground, wheel) and its world-frame velocity; the IMU is the input, so
it has no innovations of its own and reaches the likelihood through P.
"""

from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (
    INS_VEL, InsConfig, InsInputs, InsParams, align_log, decimate_aid, default_ins_params, make_ins, make_ins_inputs,
    wheel_speed,
)
from cio_jax.geometry import quat_rotate
from cio_jax.model import THRUST_AXIS_MAX, default as default_vehicle
from cio_jax.pipeline.evaluate import choose_events, score_target
from cio_jax.pipeline.evaluate_ins import DEFAULT_AID_RATE_HZ, resolve_aid
from cio_jax.tuning.data import TuneData, TuningError
from cio_jax.tuning.export import _arr, _num, _unnum
from cio_jax.tuning.losses import Terms, scan_terms, update_terms
from cio_jax.tuning.params import TuneSpace

#: name -> (InsParams field, index into it or None, power: the field holds value**power)
INS_FIELDS = {
    "accel_density": ("accel_density", None, 1), "gyro_density": ("gyro_density", None, 1),
    "accel_bias_rw": ("accel_bias_rw", None, 1), "gyro_bias_rw": ("gyro_bias_rw", None, 1),
    "normal_std": ("var_normal", None, 2),
    "ground_lateral_std": ("R_ground", (0, 0), 2), "ground_vertical_std": ("R_ground", (1, 1), 2),
    "wheel_std": ("var_wheel", None, 2),
    "aid_tilt_std": ("aid_tilt_std", None, 1), "aid_yaw_std": ("aid_yaw_std", None, 1),
}
INS_TUNABLE = tuple(INS_FIELDS)
#: what ``cio tune --estimator ins`` tunes by default: the IMU's four noise figures and the
#: σ of every update the evaluation's INS makes; the ones a log cannot inform (no events,
#: never rolling, no AHRS) are then held at their defaults by the identifiability rule
INS_DEFAULT_TUNE = ("accel_density", "gyro_density", "accel_bias_rw", "gyro_bias_rw", "normal_std",
                    "ground_lateral_std", "ground_vertical_std", "aid_tilt_std")
_LOG2PI = float(np.log(2.0 * np.pi))
INS_FORMAT = "cio_jax.tuned-ins/1"
#: InsParams fields that are standard deviations (scale with √c) and variances (with c)
_STD_FIELDS = ("accel_density", "gyro_density", "accel_bias_rw", "gyro_bias_rw", "held_accel_std",
               "held_gyro_std", "aid_tilt_std", "aid_yaw_std", "zupt_std")
_VAR_FIELDS = ("var_normal", "var_wheel", "R_ground")


def check_spec_ins(spec):
    """``spec`` with its names checked against ``INS_TUNABLE`` (duplicates dropped).

    Args:
        spec: a ``TuneSpace`` of INS names.

    Returns:
        The checked ``TuneSpace``.

    Raises:
        TuningError: an unknown name, or none.
    """
    tune = tuple(dict.fromkeys(spec.tune))
    bad = [t for t in tune if t not in INS_FIELDS]
    if bad or not tune:
        raise TuningError(f"expected a comma-separated subset of {', '.join(INS_TUNABLE)} for "
                          f"estimator='ins', got {','.join(spec.tune) or '(nothing)'}", field="tune")
    return TuneSpace(tune, spec.q_form, spec.r_form)


def ins_value(params: InsParams, name: str):
    """The value of the tuned quantity ``name`` (``INS_FIELDS``) in ``params``.

    Args:
        params: the ``InsParams``.
        name: one of ``INS_TUNABLE``.

    Returns:
        The value (a σ or a noise density).
    """
    field, idx, power = INS_FIELDS[name]
    v = getattr(params, field)
    v = v if idx is None else v[idx]
    return v if power == 1 else jnp.sqrt(v)


def init_theta_ins(spec, params: InsParams, P0=None) -> dict:
    """θ (log of each tuned value) at ``params``; ``P0`` unused (the alignment's is data).

    Args:
        spec: the tuned names.
        params: the starting ``InsParams``.
        P0: unused.

    Returns:
        θ, name → log-value.

    Raises:
        TuningError: a starting value that is not finite and > 0.
    """
    th = {}
    for name in check_spec_ins(spec).tune:
        v = jnp.asarray(ins_value(params, name))
        if not bool(jnp.isfinite(v) & (v > 0)):
            raise TuningError(f"{name}: the starting value must be a finite number > 0, got {float(v)}")
        th[name] = jnp.log(v)
    return th


def apply_theta_ins(spec, theta: dict, params: InsParams, P0=None):
    """``(params, P0)`` with θ's values substituted.

    Args:
        spec: the tuned names (unused: θ's keys say).
        theta: name → log-value.
        params: the ``InsParams`` to update.
        P0: returned as given.

    Returns:
        ``(InsParams, P0)``.
    """
    upd = {}
    for name, t in theta.items():
        field, idx, power = INS_FIELDS[name]
        val = jnp.exp(power * t)
        cur = upd.get(field, getattr(params, field))
        upd[field] = val if idx is None else jnp.asarray(cur).at[idx].set(val)
    return params._replace(**upd), P0


def scale_ins(params: InsParams, c) -> InsParams:
    """Every noise figure of ``params`` scaled so that every covariance it makes is
    times ``c`` (standard deviations and densities by √c, variances by c): the INS's
    estimate is blind to that when P0 scales too (as ``scale_covariances``).

    Args:
        params: the ``InsParams``.
        c: the covariance scale.

    Returns:
        The scaled ``InsParams``.
    """
    c = jnp.asarray(c)
    s = jnp.sqrt(c)
    return params._replace(**{k: getattr(params, k) * s for k in _STD_FIELDS},
                           **{k: getattr(params, k) * c for k in _VAR_FIELDS})


def _step_terms_ins(x, P, out, tk, params, with_truth, vel_world):
    """Loss contributions of one INS step, episode-minor (x (16, B), P (15, 15, B),
    tk (3, B) world velocity truth)."""
    dtype = P.dtype
    B = P.shape[2:]
    z = jnp.zeros(B, dtype)
    nll, n_meas, nis, nis_dof, n_rej, n_bad = update_terms(out, params, dtype, B)
    v = x[INS_VEL]
    if vel_world is not None:
        v = jnp.where(vel_world > 0.5, v, out.v_body)
    fin = jnp.isfinite(tk)
    ev = jnp.where(fin, v - jnp.where(fin, tk, 0.0), 0.0)
    vel_se = jnp.sum(ev * ev, axis=0)
    n_vel = jnp.any(fin, axis=0).astype(dtype)
    if with_truth:
        tok = jnp.all(fin, axis=0)
        Pb = jnp.moveaxis(P[3:6, 3:6], (0, 1), (-2, -1))
        eb = jnp.moveaxis(jnp.where(tok, ev, 0.0), 0, -1)
        L = jnp.linalg.cholesky(Pb)
        w = jax.scipy.linalg.solve_triangular(L, eb[..., None], lower=True)[..., 0]
        ne = jnp.sum(w * w, axis=-1)
        ld = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
        truth_nll = jnp.where(tok, 0.5 * (ne + ld + 3 * _LOG2PI), 0.0)
        nees = jnp.where(tok, ne, 0.0)
        n_truth = tok.astype(dtype)
    else:
        truth_nll, nees, n_truth = z, z, z
    return Terms(nll, n_meas, nis, nis_dof, truth_nll, nees, n_truth, vel_se, n_vel, n_bad, n_rej)


def run_terms_ins(config: InsConfig, params: InsParams, data, *, P0=None, truth_idx=(), with_truth=True,
                  segment: int = 0, unroll: int = 1):
    """``run_terms`` for the INS (same ``Terms``; ``P0`` unused: the alignment's P0
    is data).  The truth-based terms use the world-frame velocity (``truth_idx``
    non-empty) or nothing.

    Args:
        config: the ``InsConfig``.
        params: the ``InsParams``.
        data: the INS's ``TuneData``.
        P0: unused.
        truth_idx: non-empty: the truth terms are computed.
        with_truth: compute the truth terms.
        segment: ``jax.checkpoint`` segment length (0: none).
        unroll: steps per loop iteration (``scan_terms``).

    Returns:
        The per-episode ``Terms``.
    """
    init, step = make_ins(dataclasses.replace(config, store_cov=False))
    E = data.x0.shape[0]
    dtype = data.x0.dtype
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)  # noqa: E731
    state = init(to_minor(data.x0), to_minor(data.P0))
    seq = (InsInputs(*(to_minor(a) for a in data.inputs)), to_minor(data.truth))
    vel_world = None if data.vel_world is None else jnp.asarray(data.vel_world, dtype)
    with_truth = bool(with_truth and truth_idx) and vel_world is None
    zero = Terms(*([jnp.zeros((E,), dtype)] * len(Terms._fields)))

    def body(carry, u):
        st, acc = carry
        inp, tk = u
        with jax.numpy_rank_promotion("allow"):
            st, out = step(st, inp, params)
            t = _step_terms_ins(st.x, st.P, out, tk, params, with_truth, vel_world)
        return (st, Terms(*(a + b for a, b in zip(acc, t)))), None

    return scan_terms(body, state, zero, seq, data.inputs.dt.shape[1], segment, unroll=unroll)


class InsTuneSetup(NamedTuple):
    """What ``ins_data_from_log`` built besides the data: the filter's configuration,
    the aid rate, the collision source and the alignment's one-line notice."""

    config: InsConfig
    aid_rate_hz: float
    events: str
    events_reason: str
    alignment_message: str | None


def ins_data_from_log(log, *, events: str = "auto", when: str = "after", aid: str | None = "auto",
                      aid_rate_hz: float | None = None, ground: bool = True, wheel: bool = False,
                      use_truth: bool = True, dtype=jnp.float64, sensor_params=None):
    """``(TuneData, InsTuneSetup)`` for the INS from a ``FlightLog``, built as ``cio
    evaluate --estimator ins`` builds its run (``evaluate_log``): the alignment's start
    (no truth), the AHRS aid (``aid``: auto = tilt when the log has /imu/attitude)
    decimated to ``aid_rate_hz`` (default 1 Hz), collision updates from ``events``
    (``choose_events``), rolling from /mode, wheel speeds when ``wheel``.  ``truth``:
    the world-frame velocity from /truth (or the reference's velocity, ``vel_world``
    saying its frame); all NaN without either (then only nll and nis apply).

    Args:
        log: a ``FlightLog``.
        events: the collision source.
        when: which sample of an event the update uses.
        aid: the AHRS aid (auto, none, tilt, tilt+heading).
        aid_rate_hz: the aid's rate (default 1 Hz).
        ground: the rolling ground constraint.
        wheel: fuse wheel odometry.
        use_truth: use /truth (or /reference) for the truth columns.
        dtype: the arrays' dtype.
        sensor_params: the alignment's sensor parameters (default the log's).

    Returns:
        ``(TuneData, InsTuneSetup)``.
    """
    aid = resolve_aid(log, aid)
    rate = DEFAULT_AID_RATE_HZ if aid_rate_hz is None else float(aid_rate_hz)
    config = InsConfig(contact="normal", ground=bool(ground), wheel=bool(wheel), aid=aid, zupt=True)
    ch = choose_events(log, events, when=when)
    collision, normal = (None, None) if ch.source == "none" else (ch.collision, ch.normal)
    al = align_log(log, sensor_params=sensor_params)
    att = decimate_aid(log.valid_data("attitude"), log.time, rate) if aid != "none" else None
    wh = None
    if wheel:
        vp = (log.vehicle() if log.vehicle_toml else default_vehicle()).params()
        wh = wheel_speed(log, float(vp.wheel_radius), reject=ch.in_event)
    inputs = make_ins_inputs(log.time, log.gyro, log.accel, attitude=att, collision=collision, normal=normal,
                                  wheel=wh, rolling=np.asarray(log.mode) == 1, zupt=al.rest, dtype=dtype)
    E, T = np.shape(log.time)
    truth = np.full((E, T, 3), np.nan)
    vel_world = None
    tr = log.truth if use_truth else None
    if tr is not None and tr.velocity is not None and tr.quat is not None:
        truth[:] = np.asarray(quat_rotate(np.asarray(tr.quat, float), np.asarray(tr.velocity, float)))
    elif use_truth and log.reference is not None and (log.reference.velocity is not None
                                                      or log.reference.velocity_body is not None):
        tg = score_target(log)
        truth[:] = tg.velocity
        vel_world = jnp.full((E,), 1.0 if tg.frame == "world" else 0.0, dtype)
    data = TuneData(inputs, jnp.asarray(al.x0, dtype), jnp.asarray(al.P0, dtype), jnp.asarray(truth, dtype),
                    vel_world)
    msg = al.message if isinstance(getattr(al, "message", None), str) else None
    return data, InsTuneSetup(config, rate, ch.source, ch.reason, msg)


def ins_params_to_dict(params: InsParams) -> dict:
    """``params`` as JSON-able numbers (non-finite ones as strings).

    Args:
        params: the ``InsParams``.

    Returns:
        field → number, nested list or None (an optional parameter left unset).
    """
    return {k: (None if v is None else _num(v) if np.ndim(v) == 0 else _arr(v)) for k, v in params._asdict().items()}


def load_ins_params(path, base: InsParams | None = None, dtype=jnp.float64):
    """Read ``cio tune --estimator ins``'s JSON (format ``cio_jax.tuned-ins/1``) →
    ``(InsParams, document)``.  Every field of ``params`` is checked: a known
    ``InsParams`` name, the shape of the default, finite and > 0 (gates and limits
    may be "inf"; ``normal_mean`` any finite number); fields the file lacks keep
    ``base``'s values (default ``default_ins_params``).  A bad file raises
    ``TuningError`` naming the field.

    Args:
        path: the JSON file.
        base: the parameters the file's missing fields keep.
        dtype: the arrays' dtype.

    Returns:
        ``(InsParams, document)``.

    Raises:
        TuningError: a missing, unreadable or bad file.
    """
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise TuningError(f"no such file: {path}", field="params") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TuningError(f"{path}: not a JSON file ({e})", field="params") from None
    if not isinstance(doc, dict) or doc.get("format") != INS_FORMAT or not isinstance(doc.get("params"), dict):
        fmt = doc.get("format") if isinstance(doc, dict) else None
        hint = (" (this is the robot_localization export: use it with estimator='ekf')"
                if fmt == "cio_jax.tuned/1" else "")
        raise TuningError(f"{path}: format: expected {INS_FORMAT!r} (the JSON written by "
                          f"`cio tune --estimator ins --out`), got {fmt!r}{hint}", field="params")
    base = base if base is not None else default_ins_params(dtype)
    upd = {}
    for k, v in doc["params"].items():
        if k not in InsParams._fields:
            raise TuningError(f"{path}: params.{k}: not an INS parameter (expected one of "
                              f"{', '.join(InsParams._fields)})", field="params")
        if v is None and getattr(base, k) is None:   # an optional parameter left unset (written as null)
            continue
        ref = (2,) if k == "drag_thrust_axis" else np.shape(getattr(base, k))
        try:
            a = np.asarray(_unnum(v) if np.ndim(v) == 0 and not isinstance(v, list) else v, float)
        except (TypeError, ValueError):
            raise TuningError(f"{path}: params.{k}: expected a number or an array of shape {ref}, "
                              f"got {v!r}", field="params") from None
        if a.shape != ref:
            raise TuningError(f"{path}: params.{k}: expected shape {ref}, got {a.shape}", field="params")
        if k == "normal_mean":
            ok = np.all(np.isfinite(a))
        elif k.startswith("gate_") or k.endswith("_limit"):
            ok = np.all(a > 0) and not np.any(np.isnan(a))
        elif k == "R_ground":
            ok = np.all(np.isfinite(a)) and np.all(np.linalg.eigvalsh(0.5 * (a + a.T)) > 0)
        elif k == "drag_body":   # the drag measurement's body drag: 0 = none
            ok = np.all(np.isfinite(a) & (a >= 0))
        elif k == "drag_thrust_axis":   # the thrust axis's body x, y per unit z (either sign)
            ok = np.all(np.isfinite(a) & (np.abs(a) <= THRUST_AXIS_MAX))   # the vehicle config's bound
        else:
            ok = np.all(np.isfinite(a) & (a > 0))
        if not ok:
            what = "a finite number" if k == "normal_mean" else "finite numbers >= 0" if k == "drag_body" else (
                f"two finite numbers of magnitude <= {THRUST_AXIS_MAX}" if k == "drag_thrust_axis" else
                "a positive-definite matrix" if k == "R_ground" else
                "a number > 0 (or \"inf\")" if k.startswith("gate_") or k.endswith("_limit") else "a finite number > 0")
            raise TuningError(f"{path}: params.{k}: expected {what}, got {v!r}", field="params")
        upd[k] = jnp.asarray(a, dtype)
    return base._replace(**upd), doc
