"""Tune the EKF's noise covariances by gradient descent through the filter.

The filter is ``cio_jax.ekf`` (any static ``EkfConfig``: its options pass through
untouched); what is tuned is a subset of its traced parameters:

====================  ==========================================  ======================
name                  parameter                                    θ (unconstrained)
====================  ==========================================  ======================
``Q``                 process-noise rate (15×15)                   log-diagonal (15,) or
                                                                   per-3×3-block Cholesky
``R_gyro``            gyro covariance (3×3, (rad/s)²)              log-diag or Cholesky
``R_accel``           accelerometer covariance (3×3, (m/s²)²)      log-diag or Cholesky
``R_attitude``        AHRS attitude covariance (3×3, rad²)         log-diag or Cholesky
``R_contact``         Σ_ε of the parallel collision update         log-diag or Cholesky
``var_normal``        σ_n² of the 1-D normal collision update      log (scalar)
``P0``                initial covariance (15×15, all episodes)     log-diagonal (15,)
====================  ==========================================  ======================

Every covariance is positive definite by construction (exp of a log-variance, or
L Lᵀ with L's diagonal exp(·)).

Losses (``LOSSES``), each accumulated *inside* the scan, per episode, so that no
per-step covariance is stored:

``nll``
    innovation negative log-likelihood per scalar measurement (the prediction-
    error decomposition, ½ Σ_k [log det S_k + y_kᵀ S_k⁻¹ y_k + m_k log 2π] / Σ m_k)
    over every update the filter makes — gyro, accelerometer, attitude, collision.
    Needs no truth: maximum likelihood on real logs.  Masked components (NaN,
    saturated, no collision) do not count (m_k is the number of unmasked ones); an
    update the gate rejects contributes its log det S and the gate² (y ᵀS⁻¹y
    capped at the threshold: the filter ignores it, and the loss stays continuous
    at the gate).
``truth-nll``
    −log N(x_true; x̂_k, P_k) over the states with truth (angles wrapped), per
    sample.
``mse``
    velocity mean squared error, ‖v̂ − v‖², per sample.
``nees``, ``nis``
    the consistency costs of Chen et al. (FUSION 2018):
    J = |log(mean NEES / n)| and J = |log(Σ NIS / Σ m)|.

Backpropagation runs through ``lax.scan`` in ``jax.checkpoint`` segments
(``segment`` steps each): memory is O(T/segment + segment) filter states per
episode instead of O(T).  The driver (``tune``) is optax: Adam with a cosine
schedule on minibatches of episodes, or L-BFGS on the whole training set; a
held-out validation split with early stopping; a NaN or Inf loss or gradient
raises ``NonFiniteLoss`` (with the last finite result attached), never carries on.
See docs/tuning.md.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time as _time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cio_jax.ekf import (
    N_STATE, EkfConfig, EkfInputs, EkfParams, EkfState, UpdateInfo, default_params, make_ekf, make_inputs,
    rpy_from_quat, wrap_angle,
)
from cio_jax.ekf import node_carry, with_node_schedule  # robot_localization's node mode
from cio_jax.errors import CioError
from cio_jax.files import save_figure

TUNABLE = ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact", "var_normal", "P0")
LOSSES = ("nll", "truth-nll", "mse", "nees", "nis")
FORMS = ("diag", "chol")
_ATT_IDX = (3, 4, 5)
_VEL = slice(6, 9)
_LOG2PI = math.log(2.0 * math.pi)


class TuningError(CioError):
    """Bad tuning input (names the option and what was expected)."""


class NonFiniteLoss(CioError):
    """The loss or its gradient became NaN/Inf; ``.result`` holds the last finite
    ``TuneResult`` (or None)."""

    def __init__(self, message, result=None, *, field=None):
        super().__init__(message, field=field)
        self.result = result


# --------------------------------------------------------------------------- data

class TuneData(NamedTuple):
    """Episodes for tuning, episode-major: ``inputs`` fields (E, T, ...), ``x0``
    (E, 15), ``P0`` (E, 15, 15) and ``truth`` (E, T, 15), NaN where a state has
    no truth (all NaN for a real log without a reference; a velocity reference fills
    the velocity columns where it is valid, per component).  ``vel_world`` (E,) or
    None: 1 where the velocity columns are in the world frame (a world-frame
    reference: the mse loss rotates the estimate there with its own attitude)."""

    inputs: EkfInputs
    x0: jnp.ndarray
    P0: jnp.ndarray
    truth: jnp.ndarray
    vel_world: jnp.ndarray | None = None

    @property
    def n_episodes(self) -> int:
        return int(self.x0.shape[0])

    def take(self, idx) -> "TuneData":
        idx = jnp.asarray(idx)
        return TuneData(*jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0), tuple(self)))


def data_from_simulation(d, *, P0, collision=None, normal=None, with_attitude=True, dtype=jnp.float64,
                         x0_from_truth=True) -> TuneData:
    """``TuneData`` from a synthetic dict (``simulate_model`` / ``simulate_bouncing``):
    full 15-state truth, x0 the true first state."""
    att = d["attitude"] if with_attitude else None
    inputs = make_inputs(d["time"], d["gyro"], d["accel"], att, collision, normal, dtype=dtype)
    state = jnp.asarray(d["state"], dtype)
    E = state.shape[0]
    P0 = jnp.broadcast_to(jnp.asarray(P0, dtype), (E, N_STATE, N_STATE))
    return TuneData(inputs, state[:, 0], P0, state)


def _p0_default(has_truth: bool):
    if has_truth:
        return np.array([1e-6] * 6 + [1e-4] * 6 + [1e-2] * 3)
    # no truth: start at rest, levelled by the first accelerometer sample
    return np.array([1e-6] * 3 + [1e-2, 1e-2, 1e-6] + [1e-2] * 3 + [1e-4] * 3 + [1e-2] * 3)


def data_from_log(log, *, events: str = "auto", when: str = "after", dtype=jnp.float64,
                  use_truth: bool = True, bias: bool = False, ground: bool = False) -> TuneData:
    """``TuneData`` from a ``FlightLog``.  Collision updates from ``events`` (as
    ``cio evaluate``: truth or the detector); truth states from /truth (position,
    attitude from quat, body velocity, angular velocity; no acceleration truth).
    Without truth (or ``use_truth=False``) the filter starts at rest, levelled by
    the first accelerometer sample (yaw 0), or at the AHRS attitude (its yaw included).  ``bias``:
    the filter has bias states (``EkfConfig.bias``): x0 gets zero biases.
    ``ground``: the filter applies the rolling ground-contact constraint
    (``EkfConfig.ground``): ``inputs.rolling`` from /mode = 1, as ``cio evaluate``.
    A log without truth but with a ``/reference`` velocity (motion capture or the
    flight stack's estimate): the velocity columns of ``truth`` hold it (world or
    body frame, ``vel_world``), for ``loss="mse"``, and the filter starts from the
    reference at the first sample (as ``cio evaluate``)."""
    kw = {"bias": True} if bias else {}
    from cio_jax.pipeline import initial_state, log_events

    time = np.asarray(log.time, float)
    E, T = time.shape
    tr = log.truth if use_truth else None
    collision, normal, used = log_events(log, events, when=when)
    if used == "none":
        collision, normal = None, None
    rolling = (np.asarray(log.mode) == 1) if ground else None
    att = log.valid_data("attitude")  # NaN where /valid/attitude is False: the filter skips those samples
    inputs = make_inputs(log.time, log.gyro, log.accel, att, collision, normal, dtype=dtype,
                         rolling=rolling)
    truth = np.full((E, T, N_STATE), np.nan)
    have = tr is not None and tr.position is not None and tr.velocity is not None and tr.quat is not None
    ref = log.reference if use_truth else None
    vel_world = None
    if not have and ref is not None and (ref.velocity is not None or ref.velocity_body is not None):
        from cio_jax.pipeline.evaluate import score_target

        tg = score_target(log)
        truth[..., 6:9] = tg.velocity                 # NaN where the reference gives no component
        vel_world = jnp.full((E,), 1.0 if tg.frame == "world" else 0.0, dtype)
        x0, P0 = initial_state(tg.position0, tg.quat0, tg.velocity0, log.gyro[:, 0], log.accel[:, 0],
                               P0_diag=_p0_default(False), dtype=dtype, **kw)
        return TuneData(inputs, x0, P0, jnp.asarray(truth, dtype), vel_world)
    if have:
        truth[..., 0:3] = tr.position
        truth[..., 3:6] = np.asarray(rpy_from_quat(jnp.asarray(tr.quat, jnp.float64)))
        truth[..., 6:9] = tr.velocity
        if tr.angular_velocity is not None:
            truth[..., 9:12] = tr.angular_velocity
        x0, P0 = initial_state(tr.position[:, 0], tr.quat[:, 0], tr.velocity[:, 0], log.gyro[:, 0],
                               log.accel[:, 0], P0_diag=_p0_default(True), dtype=dtype, **kw)
    else:
        a0 = np.where(np.isfinite(log.accel[:, 0]), log.accel[:, 0], 0.0)
        rpy = np.stack([np.arctan2(a0[:, 1], a0[:, 2]),
                        np.arctan2(-a0[:, 0], np.hypot(a0[:, 1], a0[:, 2])), np.zeros(E)], -1)
        if att is not None:
            # the AHRS attitude, yaw included, per episode where its first sample is finite:
            # it is fused with yaw (R_attitude is roll, pitch, yaw), so a zero start yaw
            # against P0's 1e-6 rad² made the first update an innovation of the whole heading
            # (NLL per measurement -1.63 on a PX4 log, 4.5 when it is cut into 1-s windows,
            # each one starting with that spike)
            a_first = np.asarray(att[:, 0], float)
            ok = np.all(np.isfinite(a_first), axis=-1)
            if ok.any():
                safe = np.where(ok[:, None], a_first, [1.0, 0.0, 0.0, 0.0])
                rpy = np.where(ok[:, None], np.asarray(rpy_from_quat(jnp.asarray(safe, jnp.float64))), rpy)
        q = np.asarray(_quat(rpy))
        x0, P0 = initial_state(np.zeros((E, 3)), q, np.zeros((E, 3)), log.gyro[:, 0], log.accel[:, 0],
                               P0_diag=_p0_default(False), dtype=dtype, **kw)
    return TuneData(inputs, x0, P0, jnp.asarray(truth, dtype))


def _quat(rpy):
    from cio_jax.ekf import quat_from_rpy
    return quat_from_rpy(jnp.asarray(rpy, jnp.float64))


def data_hash(data: TuneData) -> str:
    """SHA-256 of the tuning data's arrays (provenance)."""
    h = hashlib.sha256()
    for a in jax.tree_util.tree_leaves(tuple(data)):
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- parameterisation

class Spec(NamedTuple):
    """What is tuned (static): names from ``TUNABLE``; ``q_form`` / ``r_form``
    ``"diag"`` (log-diagonal) or ``"chol"`` (Cholesky per 3×3 block)."""

    tune: tuple[str, ...] = ("Q", "R_gyro", "R_accel")
    q_form: str = "diag"
    r_form: str = "diag"


def check_spec(spec: Spec) -> Spec:
    tune = tuple(spec.tune)
    bad = [t for t in tune if t not in TUNABLE]
    if bad or not tune:
        raise TuningError(f"--tune: expected a comma-separated subset of {', '.join(TUNABLE)}, got "
                          f"{','.join(tune) or '(nothing)'}")
    for name in ("q_form", "r_form"):
        if getattr(spec, name) not in FORMS:
            raise TuningError(f"{name}: expected one of {FORMS}, got {getattr(spec, name)!r}")
    return Spec(tuple(dict.fromkeys(tune)), spec.q_form, spec.r_form)


_TRIL3 = np.tril_indices(3)


def _chol_block_theta(M):
    L = jnp.linalg.cholesky(M)
    L = L.at[jnp.diag_indices(3)].set(jnp.log(jnp.diagonal(L)))
    return L[_TRIL3]


def _chol_block(t):
    L = jnp.zeros((3, 3), t.dtype).at[_TRIL3].set(t)
    L = L.at[jnp.diag_indices(3)].set(jnp.exp(jnp.diagonal(L)))
    return L @ L.T


def init_theta(spec: Spec, params: EkfParams, P0=None) -> dict:
    """θ for the starting ``params`` (and ``P0`` (15, 15) when it is tuned).
    Off-diagonal terms are dropped in the ``diag`` forms."""
    spec = check_spec(spec)
    th = {}
    for name in spec.tune:
        if name == "P0":
            if P0 is None:
                raise TuningError("P0: tuning it needs a starting P0 (15, 15)")
            th[name] = jnp.log(jnp.diagonal(jnp.asarray(P0)))
        elif name == "var_normal":
            th[name] = jnp.log(jnp.asarray(params.var_normal))
        else:
            M = jnp.asarray(getattr(params, name))
            form = spec.q_form if name == "Q" else spec.r_form
            if form == "diag":
                th[name] = jnp.log(jnp.diagonal(M))
            else:
                nb = M.shape[0] // 3
                th[name] = jnp.stack([_chol_block_theta(M[3 * b:3 * b + 3, 3 * b:3 * b + 3]) for b in range(nb)])
    for k, v in th.items():
        if not bool(jnp.all(jnp.isfinite(v))):
            raise TuningError(f"{k}: the starting value must be positive definite with finite entries")
    return th


def apply_theta(spec: Spec, theta: dict, params: EkfParams, P0=None):
    """(params, P0) with the tuned entries of θ substituted (P0 returned as given
    unless "P0" is tuned, then (15, 15))."""
    upd = {}
    for name, t in theta.items():
        if name == "P0":
            P0 = jnp.diag(jnp.exp(t))
        elif name == "var_normal":
            upd[name] = jnp.exp(t)
        else:
            form = spec.q_form if name == "Q" else spec.r_form
            if form == "diag":
                upd[name] = jnp.diag(jnp.exp(t))
            else:
                blocks = [_chol_block(t[b]) for b in range(t.shape[0])]
                upd[name] = jax.scipy.linalg.block_diag(*blocks)
    return params._replace(**upd), P0


# --------------------------------------------------------------------------- the scanned loss

class Terms(NamedTuple):
    """Per-episode sums accumulated over the scan (each (E,))."""

    nll: jnp.ndarray          # ½ Σ (log det S + min(NIS, gate²) + m log 2π)
    n_meas: jnp.ndarray       # Σ m (unmasked scalar measurements)
    nis: jnp.ndarray          # Σ NIS over accepted updates
    nis_dof: jnp.ndarray      # Σ m over accepted updates
    truth_nll: jnp.ndarray    # Σ −log N(x_true; x̂, P) over samples with truth
    nees: jnp.ndarray         # Σ NEES over the same samples
    n_truth: jnp.ndarray      # samples with truth
    vel_se: jnp.ndarray       # Σ ‖v̂ − v‖²
    n_vel: jnp.ndarray
    n_bad: jnp.ndarray        # steps with ok == False (non-PD S, non-finite P)
    n_rejected: jnp.ndarray   # updates rejected by a gate


def _update_infos(out):
    return [(name, getattr(out, name)) for name in out._fields if isinstance(getattr(out, name), UpdateInfo)]


def _step_terms(state, out, truth_k, params, truth_idx, with_truth, vel_world=None):
    """Loss contributions of one step, episode-minor: state.x (15, B), state.P
    (15, 15, B), truth_k (15, B); ``vel_world`` (B,) or None: 1 where the velocity
    truth is in the world frame."""
    dtype = state.P.dtype
    B = state.P.shape[2:]
    z = jnp.zeros(B, dtype)
    nll, n_meas, nis, nis_dof, n_rej = z, z, z, z, z
    for name, info in _update_infos(out):
        gate = getattr(params, f"gate_{name}", jnp.inf)
        g2 = jnp.asarray(gate, dtype) ** 2
        used = (info.dof > 0) & ~info.bad
        logdet = jnp.asarray(info.logdet, dtype)
        term = 0.5 * (logdet + jnp.minimum(info.nis, g2) + info.dof * _LOG2PI)
        nll = nll + jnp.where(used, term, 0.0)
        n_meas = n_meas + jnp.where(used, info.dof, 0.0)
        nis = nis + jnp.where(info.accepted, info.nis, 0.0)
        nis_dof = nis_dof + jnp.where(info.accepted, info.dof, 0.0)
        n_rej = n_rej + (used & ~info.accepted).astype(dtype)
    n_bad = (~out.ok).astype(dtype)
    x = state.x
    # velocity squared error
    # velocity squared error over the components that have truth (a reference may give
    # only some, e.g. PX4's vertical velocity without a GPS fix)
    tv = truth_k[_VEL]
    fin = jnp.isfinite(tv)
    v = x[_VEL]
    if vel_world is not None:
        from cio_jax.ekf import rot_from_rpy

        vw = jnp.einsum("ijb,jb->ib", rot_from_rpy(x[3:6]), v)
        v = jnp.where(vel_world > 0.5, vw, v)
    ev = jnp.where(fin, v - jnp.where(fin, tv, 0.0), 0.0)
    vel_se = jnp.sum(ev * ev, axis=0)
    n_vel = jnp.any(fin, axis=0).astype(dtype)
    if with_truth and truth_idx:
        idx = np.asarray(truth_idx)
        tk = truth_k[idx]
        tok = jnp.all(jnp.isfinite(tk), axis=0)
        e = x[idx] - jnp.where(tok, tk, 0.0)
        ang = [i for i, s in enumerate(truth_idx) if s in _ATT_IDX]
        if ang:
            a = np.asarray(ang)
            e = e.at[a].set(wrap_angle(e[a]))
        e = jnp.where(tok, e, 0.0)
        Ps = state.P[idx][:, idx]                           # (n, n, B)
        Pb = jnp.moveaxis(Ps, (0, 1), (-2, -1))             # (B, n, n)
        eb = jnp.moveaxis(e, 0, -1)                          # (B, n)
        L = jnp.linalg.cholesky(Pb)
        w = jax.scipy.linalg.solve_triangular(L, eb[..., None], lower=True)[..., 0]
        ne = jnp.sum(w * w, axis=-1)
        ld = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
        n = len(truth_idx)
        tnll = 0.5 * (ne + ld + n * _LOG2PI)
        truth_nll = jnp.where(tok, tnll, 0.0)
        nees = jnp.where(tok, ne, 0.0)
        n_truth = tok.astype(dtype)
    else:
        truth_nll, nees, n_truth = z, z, z
    return Terms(nll, n_meas, nis, nis_dof, truth_nll, nees, n_truth, vel_se, n_vel, n_bad, n_rej)


def pad_time(data: TuneData, segment: int) -> TuneData:
    """Pad T to a multiple of ``segment`` with zero-information samples (dt = 0,
    NaN sensors, no collision, NaN truth): the filter passes them bit for bit."""
    T = data.inputs.dt.shape[1]
    pad = (-T) % segment
    if pad == 0:
        return data

    def p(a, fill):
        width = [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2)
        return jnp.pad(a, width, constant_values=fill)

    def fill(name, a):
        if a.dtype == jnp.bool_:
            return False
        return 0.0 if name in ("dt", "normal", "node_pre", "node_dt", "node_post") else jnp.nan

    kind = type(data.inputs)   # EkfInputs, or InsInputs (tuning.ins)
    inputs = kind(*(None if a is None else p(a, fill(n, a)) for n, a in zip(kind._fields, data.inputs)))
    return TuneData(inputs, data.x0, data.P0, p(data.truth, jnp.nan), data.vel_world)


def run_terms(config: EkfConfig, params: EkfParams, data: TuneData, *, P0=None, truth_idx=(),
              with_truth=True, segment: int = 0) -> Terms:
    """Run the filter over ``data`` (T a multiple of ``segment`` when > 0) and
    return the per-episode ``Terms``.  Episode-minor layout (as ``run_batch``);
    ``segment > 0`` scans in ``jax.checkpoint`` segments.  Not jitted."""
    _, step = make_ekf(config._replace(store_cov=False))
    E = data.x0.shape[0]
    dtype = data.x0.dtype
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)  # noqa: E731
    x0 = to_minor(data.x0)
    n = data.x0.shape[1]
    P0m = to_minor(data.P0) if P0 is None else jnp.broadcast_to(jnp.asarray(P0, dtype)[..., None], (n, n, E))
    state = EkfState(x0, P0m, node_carry(config, x0))
    seq = (EkfInputs(*(None if a is None else to_minor(a) for a in data.inputs)), to_minor(data.truth))
    vel_world = None if data.vel_world is None else jnp.asarray(data.vel_world, dtype)
    zero = Terms(*([jnp.zeros((E,), dtype)] * len(Terms._fields)))

    def body(carry, u):
        st, acc = carry
        inp, tk = u
        with jax.numpy_rank_promotion("allow"):
            st, out = step(st, inp, params)
            t = _step_terms(st, out, tk, params, truth_idx, with_truth, vel_world)
        return (st, Terms(*(a + b for a, b in zip(acc, t)))), None

    return scan_terms(body, state, zero, seq, data.inputs.dt.shape[1], segment)


def scan_terms(body, state, zero: Terms, seq, T: int, segment: int) -> Terms:
    """Scan ``body`` ((filter state, Terms) carry) over the T-step ``seq`` from
    ``(state, zero)`` and return the accumulated ``Terms``; ``segment > 0`` (T a
    multiple of it) scans in ``jax.checkpoint`` segments.  Serves both filters'
    ``run_terms``."""
    if segment and T > segment:
        if T % segment:
            raise TuningError(f"segment: T={T} is not a multiple of segment={segment} (pad with pad_time)")
        nseg = T // segment
        seq = jax.tree_util.tree_map(lambda a: jnp.reshape(a, (nseg, segment) + a.shape[1:]), seq)

        @jax.checkpoint
        def seg_body(carry, useg):
            return jax.lax.scan(body, carry, useg)[0], None

        (_, acc), _ = jax.lax.scan(seg_body, (state, zero), seq)
    else:
        (_, acc), _ = jax.lax.scan(body, (state, zero), seq)
    return acc


class _Backend(NamedTuple):
    """The filter-specific pieces of the driver: the EKF's (robot_localization's model)
    or the INS's (``cio_jax.tuning.ins``)."""

    check_spec: Callable
    default_params: Callable
    init_theta: Callable
    apply_theta: Callable
    run_terms: Callable
    node_data: Callable
    scale: Callable
    vel_cols: frozenset


def _backend(config) -> _Backend:
    from cio_jax.ekf import InsConfig

    if isinstance(config, InsConfig):
        from cio_jax.ekf import default_ins_params
        from cio_jax.tuning import ins as _ins

        return _Backend(_ins.check_spec_ins, lambda dtype: default_ins_params(dtype), _ins.init_theta_ins,
                        _ins.apply_theta_ins, _ins.run_terms_ins, lambda c, d: d, _ins.scale_ins,
                        frozenset(range(3)))
    return _Backend(check_spec, lambda dtype: default_params(dtype), init_theta, apply_theta, run_terms,
                    node_data, scale_covariances, frozenset(range(6, 9)))


def node_data(config: EkfConfig, data: TuneData) -> TuneData:
    """``data`` with robot_localization's timer schedule in its inputs when
    ``config`` is the node mode with a timer (``with_node_schedule``; host-side,
    before jit); otherwise ``data`` itself."""
    if not (config.node and config.node_frequency > 0) or data.inputs.node_dt is not None:
        return data
    return data._replace(inputs=with_node_schedule(config, data.inputs))


def loss_from_terms(loss: str, t: Terms, n_truth_states: int):
    """Scalar loss from summed ``Terms`` (see module doc).  NaN when the filter
    reported any bad step (non-PD S, non-finite P): its masked updates would
    otherwise drop out of the sums and hide the failure."""
    val = _loss_value(loss, t, n_truth_states)
    return jnp.where(jnp.sum(t.n_bad) > 0, jnp.nan, val)


def _loss_value(loss: str, t: Terms, n_truth_states: int):
    s = lambda a: jnp.sum(a)  # noqa: E731
    if loss == "nll":
        return s(t.nll) / jnp.maximum(s(t.n_meas), 1.0)
    if loss == "truth-nll":
        return s(t.truth_nll) / jnp.maximum(s(t.n_truth), 1.0)
    if loss == "mse":
        return s(t.vel_se) / jnp.maximum(s(t.n_vel), 1.0)
    if loss == "nees":
        return jnp.abs(jnp.log(s(t.nees) / jnp.maximum(s(t.n_truth), 1.0) / max(n_truth_states, 1)))
    if loss == "nis":
        return jnp.abs(jnp.log(s(t.nis) / jnp.maximum(s(t.nis_dof), 1.0)))
    raise TuningError(f"--loss: expected one of {', '.join(LOSSES)}, got {loss!r}")


def metrics_from_terms(t: Terms, n_truth_states: int, alpha: float = 0.05) -> dict[str, Any]:
    """Readable numbers (JSON-able floats) from per-episode ``Terms``."""
    from cio_jax.metrics import chi2_bounds

    t = Terms(*(np.asarray(a, float) for a in t))
    out: dict[str, Any] = {}
    nm = t.n_meas.sum()
    out["nll"] = float(t.nll.sum() / nm) if nm else float("nan")
    out["nis_per_dof"] = float(t.nis.sum() / t.nis_dof.sum()) if t.nis_dof.sum() else float("nan")
    if t.n_vel.sum():
        out["vel_rmse"] = float(np.sqrt(t.vel_se.sum() / t.n_vel.sum()))
        out["mse"] = float(t.vel_se.sum() / t.n_vel.sum())
    if t.n_truth.sum() and n_truth_states:
        E = len(t.n_truth)
        anees = float(t.nees.sum() / t.n_truth.sum())
        out["anees"] = anees
        out["anees_dof"] = int(n_truth_states)
        lo, hi = chi2_bounds(n_truth_states, E, alpha)
        out["anees_bounds"] = [lo, hi]
        out["anees_inside"] = bool(lo <= anees <= hi)
        out["truth_nll"] = float(t.truth_nll.sum() / t.n_truth.sum())
    out["n_bad_steps"] = int(t.n_bad.sum())
    out["n_rejected_updates"] = int(t.n_rejected.sum())
    return out


# --------------------------------------------------------------------------- driver

class TuneResult(NamedTuple):
    spec: Spec
    config: EkfConfig
    loss: str
    theta: dict                  # best θ (by validation loss, or training loss without a split)
    params: EkfParams            # tuned parameters
    P0: Any                      # tuned P0 (15, 15) or None (not tuned)
    history: dict                # step, loss_train (minibatch), eval_step, eval_train, eval_validation,
                                 # eval_wall_s (seconds since the start, compilation included),
                                 # eval_cost_s (of which spent in the evaluations, cumulative)
    best_step: int
    train_idx: np.ndarray
    validation_idx: np.ndarray
    n_steps_run: int
    stopped_early: bool
    wall_s: float
    n_filter_evals: int          # episode-passes of the filter (forward+backward count as one)
    truth_idx: tuple
    covariance_scale: float = 1.0   # c applied to every covariance after the loss (``calibrate_scale``)


def truth_states(data: TuneData) -> tuple[int, ...]:
    """States whose truth is finite somewhere in ``data``."""
    fin = np.isfinite(np.asarray(data.truth)).any(axis=(0, 1))
    return tuple(int(i) for i in np.nonzero(fin)[0])


def auto_loss(data: TuneData, config=None) -> str:
    """The recommended loss for ``data``: ``"mse"`` (then the covariances' scale
    calibrated: ``tune``'s ``calibrate_scale``) when it has velocity truth — on the
    default scenarios, held out, it cut the velocity RMSE by 23–26 % against
    robot_localization's defaults, where ``truth-nll`` cut it by 9 %, with ANEES
    8.5 / 12.5 against 11.0 / 14.1 (64- and 256-episode logs; BENCHMARKS.md,
    docs/tuning.md) — else ``"nll"`` (maximum likelihood, no truth)."""
    cols = _backend(config).vel_cols if config is not None else frozenset(range(6, 9))
    return "mse" if cols <= set(truth_states(data)) else "nll"


def split_episodes(n: int, validation: float, seed: int = 0):
    """(train, validation) index arrays: a seeded permutation, ``validation`` the
    held-out fraction (at least one episode each when 0 < validation < 1)."""
    if not (0.0 <= validation < 1.0):
        raise TuningError(f"--validation: expected a fraction in [0, 1), got {validation}")
    perm = np.random.default_rng(seed).permutation(n)
    nv = int(round(validation * n))
    if validation > 0:
        nv = min(max(nv, 1), n - 1)
    if n - nv < 1:
        raise TuningError(f"--validation: {n} episode(s) leave none for training")
    return np.sort(perm[nv:]), np.sort(perm[:nv])


@functools.lru_cache(maxsize=32)
def _compiled(config, spec, loss, truth_idx, segment, optimizer, lr, steps):
    """(optax transformation, jitted optimiser step) for the static settings.  The step's
    ``hold`` (None, or θ's structure of booleans): the gradient of those entries is
    zeroed, so they stay where θ starts them (held parameters, ``tuning.ident``)."""
    objective = _objective(config, spec, loss, truth_idx, segment)

    def masked(g, hold):
        if hold is None:
            return g
        return jax.tree_util.tree_map(lambda a, m: jnp.where(m, jnp.zeros_like(a), a), g, hold)

    if optimizer == "adam":
        sched = optax.cosine_decay_schedule(lr, max(steps, 1), alpha=0.05)
        opt = optax.adam(sched)

        def step(theta, opt_state, base, data, hold=None):
            val, g = jax.value_and_grad(objective)(theta, base, data)
            g = masked(g, hold)
            upd, opt_state = opt.update(g, opt_state, theta)
            return optax.apply_updates(theta, upd), opt_state, val, g
    elif optimizer == "lbfgs":
        # Backtracking (Armijo) line search on values only: one gradient per step
        # to compile and run (the default zoom search differentiates inside its
        # loop, which doubles the compiled program).
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=20, store_grad=False))

        def step(theta, opt_state, base, data, hold=None):
            f = lambda th: objective(th, base, data)  # noqa: E731
            val, g = jax.value_and_grad(f)(theta)
            g = masked(g, hold)
            upd, opt_state = opt.update(g, opt_state, theta, value=val, grad=g, value_fn=f)
            return optax.apply_updates(theta, upd), opt_state, val, g
    else:
        raise TuningError(f"--optimizer: expected adam or lbfgs, got {optimizer!r}")
    return opt, jax.jit(step)


def _objective(config, spec, loss, truth_idx, segment):
    """objective(theta, base, data) -> the scalar loss (not jitted)."""
    be = _backend(config)
    n_truth = len(truth_idx)
    with_truth = loss in ("truth-nll", "nees")

    def objective(theta, base, data):
        params, P0 = be.apply_theta(spec, theta, base, None)
        t = be.run_terms(config, params, data, P0=P0, truth_idx=truth_idx, with_truth=with_truth, segment=segment)
        return loss_from_terms(loss, t, n_truth)

    return objective


def hold_mask(theta: dict, hold: dict | None) -> dict:
    """``hold`` as booleans of θ's shapes (all False when None: the optimiser step is
    compiled for one structure whether or not anything is held)."""
    hold = hold or {}
    extra = sorted(set(hold) - set(theta))
    if extra:
        raise TuningError(f"hold: {', '.join(extra)} not tuned (expected names of {', '.join(theta)})")
    return {k: jnp.array(jnp.broadcast_to(jnp.asarray(hold.get(k, False), bool), jnp.shape(v)))
            for k, v in theta.items()}


def _finite_tree(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree_util.tree_leaves(tree))


#: covariance fields of EkfParams scaled together by ``scale_covariances``
COVARIANCE_FIELDS = ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact", "var_normal", "var_wheel", "R_ground")


def scale_covariances(params: EkfParams, c) -> EkfParams:
    """Every covariance of ``params`` (Q and all measurement noises) times ``c``.
    The EKF's estimate is blind to this (K = P⁻Hᵀ(HP⁻Hᵀ + R)⁻¹ and P⁻ = FPFᵀ + dt Q are
    unchanged in x when P0, Q and every R scale together; tested): only the reported
    covariance scales, by ``c``, and with it NEES and NIS by 1/``c``.  Gates in sigmas
    would see the change; the default gates are off (``inf``)."""
    c = jnp.asarray(c)
    return params._replace(**{k: getattr(params, k) * c for k in COVARIANCE_FIELDS
                              if getattr(params, k) is not None})


def consistency_scale(metrics: dict) -> float:
    """The ``c`` for ``scale_covariances`` that makes the average NEES equal its
    degrees of freedom on the data ``metrics`` came from (``metrics_from_terms``;
    without truth, the average NIS per degree of freedom equal 1)."""
    a, n = metrics.get("anees"), metrics.get("anees_dof") or 0
    if a is not None and n and np.isfinite(a):
        return float(a) / n
    return float(metrics["nis_per_dof"])


def tune(config: EkfConfig, data: TuneData, *, loss: str = "nll", spec: Spec = Spec(),
         base: EkfParams | None = None, P0=None, steps: int = 200, batch: int = 32, lr: float = 0.05,
         optimizer: str = "adam", validation: float = 0.2, seed: int = 0, eval_every: int = 10,
         patience: int = 5, tol: float = 1e-5, segment: int = 100, truth_idx=None, eval_train_max: int = 256,
         callback: Callable[[dict], None] | None = None, calibrate_scale: bool | None = None,
         polish: int = 0, hold: dict | None = None) -> TuneResult:
    """Tune ``spec.tune`` of ``base`` (default ``default_params``) on ``data``.

    Adam: each step draws ``batch`` training episodes (without replacement; the
    same size every step, so one compilation); L-BFGS: the whole training set each
    step.  Every ``eval_every`` steps the loss is evaluated on the full training
    and validation sets; the best θ by validation loss is kept, and training
    stops after ``patience`` evaluations without a relative improvement of
    ``tol`` (the per-measurement NLL is flat near its optimum: a 10 % change of
    one variance moves it by ~1e-4, so keep ``tol`` small).
    The training-set loss at evaluations is over at most ``eval_train_max``
    training episodes (a fixed seeded subset; it is for the curves only).
    ``callback(record)`` is called after every step (progress bars).
    ``calibrate_scale`` (default: on for ``loss="mse"``, off otherwise): the velocity
    MSE cannot see the common scale of the covariances (``scale_covariances``), so
    after the optimiser it is left wherever the start put it (ANEES 840 on the default
    scenarios); calibration then multiplies every covariance (and a tuned P0) by the
    ``consistency_scale`` measured on the tuning episodes (validation plus the training
    episodes the evaluations use, at most ``eval_train_max``: one scalar), which makes
    their average NEES equal its degrees of freedom and leaves the estimates as they are.  The other losses fit the scale themselves.
    ``polish`` (Adam only): then up to that many L-BFGS steps on the whole training
    set, from Adam's result, same loss and split, evaluated every 2 steps (patience 3):
    the result is the L-BFGS run's best by validation loss (its step 0, Adam's result,
    among the candidates), with one history (its steps, evaluation times and counts
    continue Adam's; its step-0 evaluation, Adam's best again, is not repeated) and
    ``covariance_scale`` the scale applied after the last stage.  Adam's minibatches get near the optimum
    cheaply and L-BFGS finishes it: on the default scenarios' held-out episodes 20
    steps took the velocity RMSE from 4.9–5.0 % above the oracle to 0.6–1.9 % (docs/tuning.md).
    ``config`` an ``InsConfig``: the INS's noise (``cio_jax.tuning.ins``; ``spec.tune``
    from its ``INS_TUNABLE``, ``base`` ``InsParams``, ``data`` from ``ins_data_from_log``).
    ``hold`` (θ's names → booleans of θ's shape): entries kept at their starting value
    (their gradient zeroed; ``cio_jax.tuning.ident``).
    Raises ``NonFiniteLoss`` on a NaN/Inf loss or gradient."""
    t_start = _time.perf_counter()
    be = _backend(config)
    spec = be.check_spec(spec)
    if loss not in LOSSES:
        raise TuningError(f"--loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    for name, v, lo in (("--steps", steps, 1), ("batch", batch, 1), ("eval_every", eval_every, 1),
                        ("patience", patience, 1), ("segment", segment, 0), ("polish", polish, 0)):
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise TuningError(f"{name}: expected an integer >= {lo}, got {v!r}")
    if not (np.isfinite(lr) and lr > 0):
        raise TuningError(f"lr: expected a finite number > 0, got {lr}")
    if not (np.isfinite(tol) and tol >= 0):
        raise TuningError(f"tol: expected a finite number >= 0, got {tol}")
    dtype = data.x0.dtype
    base = base if base is not None else be.default_params(dtype)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), base)
    if truth_idx is None:
        truth_idx = truth_states(data)
    truth_idx = tuple(int(i) for i in truth_idx)
    if loss in ("truth-nll", "nees", "mse") and (not truth_idx or (loss == "mse" and not be.vel_cols & set(truth_idx))):
        raise TuningError(f"--loss {loss}: needs truth ({'velocity' if loss == 'mse' else 'states'}) in the data; "
                          "use --loss nll (or nis) for logs without truth")
    if P0 is None and "P0" in spec.tune:
        P0 = data.P0[0]
    theta = be.init_theta(spec, base, P0)
    hold = hold_mask(theta, hold)
    data = be.node_data(config, data)
    data = pad_time(data, segment) if segment else data
    tr_idx, va_idx = split_episodes(data.n_episodes, validation, seed)
    train = data.take(tr_idx)
    valid = data.take(va_idx) if len(va_idx) else None
    if len(tr_idx) > eval_train_max:
        sub = np.sort(np.random.default_rng(seed + 2).choice(len(tr_idx), eval_train_max, replace=False))
        train_eval = train.take(sub)
    else:
        train_eval = train
    b = min(batch, len(tr_idx)) if optimizer == "adam" else len(tr_idx)
    opt, step_fn = _compiled(config, spec, loss, truth_idx, segment, optimizer, float(lr), int(steps))
    # strong types: optax's L-BFGS starts its line-search counter as a weak-typed
    # scalar and the step returns it strong, so the second step recompiled the whole
    # program (measured: 15 s of compile and 3.7 s of tracing, twice)
    opt_state = jax.tree_util.tree_map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), opt.init(theta))
    rng = np.random.default_rng(seed + 1)
    n_truth = len(truth_idx)

    hist = {"step": [], "loss_train": [], "eval_step": [], "eval_train": [], "eval_validation": [],
            "eval_wall_s": [], "eval_cost_s": []}
    n_evals = 0

    runner = eval_runner(config, truth_idx)

    def full_loss(th, d):
        nonlocal n_evals
        n_evals += d.n_episodes
        params, P0t = be.apply_theta(spec, th, base, None)
        return float(loss_from_terms(loss, runner(params, d, P0t), n_truth))

    best = {"theta": theta, "score": np.inf, "step": 0}
    bad_evals = 0
    stopped = False

    def snapshot(k):
        params, P0t = be.apply_theta(spec, best["theta"], base, None)
        return TuneResult(spec, config, loss, best["theta"], params, P0t, hist, best["step"], tr_idx, va_idx, k,
                          stopped, _time.perf_counter() - t_start, n_evals, truth_idx)

    def do_eval(k, th):
        nonlocal bad_evals, stopped
        t_eval = _time.perf_counter()
        lt = full_loss(th, train_eval)
        lv = full_loss(th, valid) if valid is not None else float("nan")
        hist["eval_step"].append(k)
        hist["eval_train"].append(lt)
        hist["eval_validation"].append(lv)
        now = _time.perf_counter()
        hist["eval_wall_s"].append(now - t_start)
        hist["eval_cost_s"].append((hist["eval_cost_s"][-1] if hist["eval_cost_s"] else 0.0) + now - t_eval)
        score = lv if valid is not None else lt
        if not np.isfinite(score):
            raise NonFiniteLoss(f"{'validation' if valid is not None else 'training'} loss is {score} at step {k} "
                                f"(loss {loss}): NaN/Inf in the filter or a step it flagged bad (non-PD S, "
                                "non-finite P); stopped, last finite parameters in .result", snapshot(k))
        improved = (not np.isfinite(best["score"])) or score < best["score"] - tol * abs(best["score"])
        if improved:
            best.update(theta=th, score=score, step=k)
            bad_evals = 0
        else:
            bad_evals += 1
            if bad_evals >= patience:
                stopped = True
        return lt, lv

    if calibrate_scale is None:
        calibrate_scale = loss == "mse"

    def finish(k):
        res = snapshot(k)
        if not calibrate_scale:
            return res
        # on the sets the evaluations ran on (no new compilation), with the data's own P0
        # unless P0 is tuned: P0 is data here, so it is not scaled, and the estimate moves
        # by that alone (0.07 % in velocity RMSE on the default scenarios; with P0 scaled
        # too it is unchanged, tested)
        parts = [runner(res.params, d, res.P0) for d in (train_eval, valid) if d is not None]
        t = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)   # Terms: (E,) per episode
        c = consistency_scale(metrics_from_terms(t, n_truth))
        if not (np.isfinite(c) and c > 0):
            raise NonFiniteLoss(f"calibrate_scale: the consistency scale is {c}; parameters left uncalibrated "
                                "in .result", res)
        return res._replace(params=be.scale(res.params, c),
                            P0=None if res.P0 is None else res.P0 * c, covariance_scale=c)

    do_eval(0, theta)
    k = 0
    for k in range(1, steps + 1):
        if optimizer == "adam":
            idx = rng.choice(len(tr_idx), size=b, replace=False)
            mb = train.take(np.sort(idx))
        else:
            mb = train
        new_theta, opt_state, val, g = step_fn(theta, opt_state, base, mb, hold)
        n_evals += b
        val = float(val)
        if not np.isfinite(val) or not _finite_tree(g):
            what = "loss" if not np.isfinite(val) else "gradient"
            raise NonFiniteLoss(f"training {what} is non-finite ({val}) at step {k} (loss {loss}): NaN/Inf in the "
                                "filter or a step it flagged bad (non-PD S, non-finite P); stopped, last finite "
                                "parameters in .result", snapshot(k))
        theta = new_theta
        hist["step"].append(k)
        hist["loss_train"].append(val)
        rec = {"step": k, "loss": val}
        if k % eval_every == 0 or k == steps:
            lt, lv = do_eval(k, theta)
            rec.update(eval_train=lt, eval_validation=lv)
        if callback is not None:
            callback(rec)
        if stopped:
            break
    res = finish(k)
    if not polish or optimizer != "adam":
        return res
    return _polished(res, tune(config, data, loss=loss, spec=spec, base=res.params,
                               P0=res.P0 if res.P0 is not None else P0, steps=polish, optimizer="lbfgs",
                               validation=validation, seed=seed, eval_every=2, patience=3, tol=tol,
                               segment=segment, truth_idx=truth_idx, eval_train_max=eval_train_max,
                               callback=None if callback is None else
                               (lambda r, n=res.n_steps_run: callback({**r, "step": n + r["step"]})),
                               calibrate_scale=calibrate_scale, hold=hold), t_start)


def _polished(first: TuneResult, second: TuneResult, t_start: float) -> TuneResult:
    """One result of an Adam run followed by an L-BFGS run started at its result: the
    second's parameters (its step 0 is the first's result, so by validation it is no
    worse than that start), the histories joined with the second's steps and clocks
    continuing the first's."""
    n, h1, h2 = first.n_steps_run, first.history, second.history
    w1, c1 = first.wall_s, h1["eval_cost_s"][-1]
    # the second run's evaluation at its step 0 is the first's best again: not repeated
    hist = {"step": h1["step"] + [n + k for k in h2["step"]], "loss_train": h1["loss_train"] + h2["loss_train"],
            "eval_step": h1["eval_step"] + [n + k for k in h2["eval_step"][1:]],
            "eval_train": h1["eval_train"] + h2["eval_train"][1:],
            "eval_validation": h1["eval_validation"] + h2["eval_validation"][1:],
            "eval_wall_s": h1["eval_wall_s"] + [w1 + w for w in h2["eval_wall_s"][1:]],
            "eval_cost_s": h1["eval_cost_s"] + [c1 + c for c in h2["eval_cost_s"][1:]]}
    best = first.best_step if second.best_step == 0 else n + second.best_step
    return second._replace(history=hist, best_step=best, n_steps_run=n + second.n_steps_run,
                           wall_s=_time.perf_counter() - t_start,
                           n_filter_evals=first.n_filter_evals + second.n_filter_evals)


def evaluate_params(config: EkfConfig, params: EkfParams, data: TuneData, *, P0=None, truth_idx=None,
                    runner=None) -> dict[str, Any]:
    """Metrics (``metrics_from_terms``) of fixed parameters on ``data``; one
    forward pass.  ``runner`` defaults to a jitted ``run_terms``."""
    if truth_idx is None:
        truth_idx = truth_states(data)
    truth_idx = tuple(truth_idx)
    runner = runner or eval_runner(config, truth_idx)
    data = _backend(config).node_data(config, data)
    dtype = data.x0.dtype
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)
    t = runner(params, data, None if P0 is None else jnp.asarray(P0, dtype))
    return metrics_from_terms(t, len(truth_idx))


@functools.lru_cache(maxsize=32)
def eval_runner(config, truth_idx):
    """Jitted forward pass → ``Terms`` (shared by the driver's evaluations and
    ``evaluate_params``: one compilation per data shape; P0 None or (n, n))."""
    rt = _backend(config).run_terms
    return jax.jit(lambda params, data, P0: rt(config, params, data, P0=P0, truth_idx=truth_idx, with_truth=True))


# --------------------------------------------------------------------------- starting values

def params_from_noise(noise: dict, base: EkfParams) -> EkfParams:
    """Apply ``cio noise``'s JSON (``noise["ekf"]``: ``R_gyro``, ``R_accel`` as
    3-vectors of variances, optional ``Q_rate``/``Q_accel`` 3-vectors for the
    rate and acceleration states) to ``base``.  R_gyro and R_accel are replaced (the
    sensor's measured white noise); the Q entries are *lower bounds* (the bias wander a
    motionless IMU shows; the vehicle's motion needs more), so each diagonal entry is
    raised to its bound where ``base`` is below it and kept otherwise.  (Until
    2026-12-18 the bounds replaced the entries: Q then started 4-6 orders of magnitude
    below what a flight needs, and on a PX4 log the first training NLL per measurement
    was 1e4.)"""
    ekf = noise.get("ekf") if isinstance(noise, dict) else None
    if not isinstance(ekf, dict):
        raise TuningError("--init: expected the JSON of `cio noise` (an object with key 'ekf')")
    dtype = base.Q.dtype
    upd = {}
    for key in ("R_gyro", "R_accel"):
        if key in ekf and ekf[key] is not None:
            v = np.asarray(ekf[key], float)
            if v.shape != (3,) or not np.all(np.isfinite(v) & (v > 0)):
                raise TuningError(f"--init: ekf.{key}: expected 3 positive variances, got {ekf[key]!r}")
            upd[key] = jnp.diag(jnp.asarray(v, dtype))
    Q = np.array(base.Q, float)
    for key, sl in (("Q_rate", slice(9, 12)), ("Q_accel", slice(12, 15))):
        if ekf.get(key) is not None:
            v = np.asarray(ekf[key], float)
            if v.shape != (3,) or not np.all(np.isfinite(v) & (v > 0)):
                raise TuningError(f"--init: ekf.{key}: expected 3 positive rates, got {ekf[key]!r}")
            idx = np.arange(sl.start, sl.stop)
            Q[idx, idx] = np.maximum(Q[idx, idx], v)
    upd["Q"] = jnp.asarray(Q, dtype)
    return base._replace(**upd)


# --------------------------------------------------------------------------- export

def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for pkg in ("cio_jax", "jax", "jaxlib", "optax", "numpy", "scipy", "allantools"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _arr(a):
    return np.asarray(a, float).tolist()


def params_to_dict(params: EkfParams) -> dict:
    return {k: (None if v is None else _num(v) if np.ndim(v) == 0 else _arr(v)) for k, v in params._asdict().items()}


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))


def _unnum(v):
    return float(v)  # also "inf" / "-inf" / "nan" as written by _num


def provenance(result: TuneResult, *, data: TuneData | None = None, source: str | None = None,
               metrics: dict | None = None, data_sha256: str | None = None,
               format: str = "cio_jax.tuned/1") -> dict:
    """The tuned filter and where it came from (JSON-able; non-finite numbers as
    None, infinite gates and limits as the strings "inf")."""
    h = result.history
    return _clean({
        "format": format,
        "config": dict(result.config._asdict()),
        "params": params_to_dict(result.params),
        "P0": None if result.P0 is None else _arr(result.P0),
        "tuned": list(result.spec.tune),
        "q_form": result.spec.q_form, "r_form": result.spec.r_form,
        "loss": result.loss,
        "loss_train": h["eval_train"][h["eval_step"].index(result.best_step)],
        "loss_validation": h["eval_validation"][h["eval_step"].index(result.best_step)],
        "best_step": result.best_step, "steps_run": result.n_steps_run, "stopped_early": result.stopped_early,
        "covariance_scale": result.covariance_scale,
        "split": {"train": [int(i) for i in result.train_idx], "validation": [int(i) for i in result.validation_idx]},
        "truth_states": list(result.truth_idx),
        "data": {"source": source, "sha256": data_sha256 or (data_hash(data) if data is not None else None),
                 "n_episodes": None if data is None else data.n_episodes,
                 "n_steps": None if data is None else int(data.inputs.dt.shape[1])},
        "metrics": metrics or {},
        "history": {k: list(v) for k, v in h.items()},
        "wall_s": result.wall_s, "filter_episode_evals": result.n_filter_evals,
        "versions": _versions(),
    })


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def load_params(path, base: EkfParams | None = None, dtype=jnp.float64):
    """Read a tuned-parameters JSON (``cio tune``'s provenance file) →
    ``(EkfParams, P0 or None, config dict)``.  Keys missing from the file keep
    ``base``'s values (default ``default_params``)."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise TuningError(f"--params: no such file: {path}") from None
    except (OSError, json.JSONDecodeError) as e:
        raise TuningError(f"--params: {path}: not a JSON file ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("params"), dict):
        raise TuningError(f"--params: {path}: expected the JSON written by `cio tune` (key 'params')")
    base = base if base is not None else default_params(dtype)
    upd = {}
    for k, v in doc["params"].items():
        if k not in EkfParams._fields or v is None:
            continue
        ref = getattr(base, k)
        a = np.asarray(_unnum(v) if np.ndim(v) == 0 else v, float)
        if ref is not None and a.shape != np.shape(ref):
            raise TuningError(f"--params: {path}: params.{k}: expected shape {np.shape(ref)}, got {a.shape}")
        upd[k] = jnp.asarray(a, dtype)
    for k in ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact"):
        if k in upd and np.linalg.eigvalsh(0.5 * (np.asarray(upd[k]) + np.asarray(upd[k]).T)).min() <= 0:
            raise TuningError(f"--params: {path}: params.{k}: expected a positive-definite matrix")
    P0 = None if doc.get("P0") is None else jnp.asarray(doc["P0"], dtype)
    return base._replace(**upd), P0, doc.get("config", {})


def plot_history(result: TuneResult, outdir, *, prefix: str = "") -> list[str]:
    """Training (minibatch and full-set) and validation loss curves → PNG."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    h = result.history
    fig, ax = plt.subplots(figsize=(7, 4))
    if h["step"]:
        ax.plot(h["step"], h["loss_train"], color="0.7", lw=0.8, label="training minibatch")
    ax.plot(h["eval_step"], h["eval_train"], "C0o-", ms=3, label="training set")
    if np.isfinite(h["eval_validation"]).any():
        ax.plot(h["eval_step"], h["eval_validation"], "C3s-", ms=3, label="validation set")
    ax.axvline(result.best_step, color="k", lw=0.8, ls="--", label=f"best (step {result.best_step})")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"loss ({result.loss})")
    ax.set_title(f"cio tune: {', '.join(result.spec.tune)}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = os.path.join(outdir, f"{prefix}tune_curves.png")
    save_figure(fig, p, dpi=110)
    return [p]
