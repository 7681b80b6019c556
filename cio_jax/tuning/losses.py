"""The scanned losses: per-episode sums (``Terms``) accumulated inside the filter's
``lax.scan`` (in ``jax.checkpoint`` segments), and the scalar losses and readable
metrics made from them.  See docs/tuning.md for each loss.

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
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (
    EkfConfig, EkfInputs, EkfParams, EkfState, UpdateInfo, make_ekf, node_carry, rot_from_rpy, wrap_angle,
)
from cio_jax.metrics import chi2_bounds
from cio_jax.tuning.data import TuneData, TuningError

LOSSES = ("nll", "truth-nll", "mse", "nees", "nis")
_ATT_IDX = (3, 4, 5)
_VEL = slice(6, 9)
_LOG2PI = math.log(2.0 * math.pi)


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


def update_terms(out, params, dtype, B) -> tuple:
    """The innovation sums of one step over every update the filter reports in ``out``
    (its ``UpdateInfo`` fields; the EKF's and the INS's): ``(nll, n_meas, nis, nis_dof,
    n_rejected, n_bad)``, each of shape ``B`` (episode-minor).

    Args:
        out: the step's output (a NamedTuple with ``UpdateInfo`` fields and ``ok``).
        params: the filter's parameters (their ``gate_<update>`` entries cap the NIS).
        dtype: the sums' dtype.
        B: the batch shape.

    Returns:
        The six sums.
    """
    z = jnp.zeros(B, dtype)
    nll, n_meas, nis, nis_dof, n_rej = z, z, z, z, z
    for name in out._fields:
        info = getattr(out, name)
        if not isinstance(info, UpdateInfo):
            continue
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
    return nll, n_meas, nis, nis_dof, n_rej, (~out.ok).astype(dtype)


def _step_terms(state, out, truth_k, params, truth_idx, with_truth, vel_world=None):
    """Loss contributions of one step, episode-minor: state.x (15, B), state.P
    (15, 15, B), truth_k (15, B); ``vel_world`` (B,) or None: 1 where the velocity
    truth is in the world frame."""
    dtype = state.P.dtype
    B = state.P.shape[2:]
    z = jnp.zeros(B, dtype)
    nll, n_meas, nis, nis_dof, n_rej, n_bad = update_terms(out, params, dtype, B)
    x = state.x
    # velocity squared error over the components that have truth (a reference may give
    # only some, e.g. PX4's vertical velocity without a GPS fix)
    tv = truth_k[_VEL]
    fin = jnp.isfinite(tv)
    v = x[_VEL]
    if vel_world is not None:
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


def run_terms(config: EkfConfig, params: EkfParams, data: TuneData, *, P0=None, truth_idx=(),
              with_truth=True, segment: int = 0, start: EkfState | None = None, burn: int = 0,
              states: bool = False, remat: bool = False, unroll: int = 1):
    """Run the filter over ``data`` (T a multiple of ``segment`` when > 0) and
    return the per-episode ``Terms``.  Episode-minor layout (as ``run_batch``);
    ``segment > 0`` scans in ``jax.checkpoint`` segments.  Not jitted.

    Args:
        config: the ``EkfConfig``.
        params: the ``EkfParams``.
        data: the ``TuneData``.
        P0: a common initial covariance (n, n), or None (the data's).
        truth_idx: the states with truth for the truth terms.
        with_truth: compute the truth terms.
        segment: ``jax.checkpoint`` segment length (0: none).
        start: the filter's state at the first sample, episode-minor (x (n, E), P
            (n, n, E), the node's carry), instead of ``data.x0``, ``data.P0`` (a crop of
            a longer episode: ``cio_jax.tuning.crops``).
        burn: the first ``burn`` steps run the filter but add nothing to the sums (but
            a bad step, which still makes the loss NaN).
        states: also return the filter's state at the start of every segment
            (``segment`` > 0 dividing T): episode-minor, a leading axis of T / segment.
        remat, unroll: as ``scan_terms``.

    Returns:
        The per-episode ``Terms``; with ``states``, ``(Terms, EkfState)``.
    """
    _, step = make_ekf(dataclasses.replace(config, store_cov=False))
    E = data.x0.shape[0]
    dtype = data.x0.dtype
    to_minor = lambda a: jnp.moveaxis(jnp.asarray(a), 0, -1)  # noqa: E731
    x0 = to_minor(data.x0)
    n = data.x0.shape[1]
    P0m = to_minor(data.P0) if P0 is None else jnp.broadcast_to(jnp.asarray(P0, dtype)[..., None], (n, n, E))
    state = EkfState(x0, P0m, node_carry(config, x0)) if start is None else start
    T = data.inputs.dt.shape[1]
    seq = (EkfInputs(*(None if a is None else to_minor(a) for a in data.inputs)), to_minor(data.truth))
    if burn:
        seq = seq + (jnp.arange(T) >= burn,)
    vel_world = None if data.vel_world is None else jnp.asarray(data.vel_world, dtype)
    zero = Terms(*([jnp.zeros((E,), dtype)] * len(Terms._fields)))

    def body(carry, u):
        st, acc = carry
        inp, tk = u[0], u[1]
        with jax.numpy_rank_promotion("allow"):
            st, out = step(st, inp, params)
            t = _step_terms(st, out, tk, params, truth_idx, with_truth, vel_world)
        if burn:   # counted after the burn-in; a bad step always
            t = t._replace(**{f: jnp.where(u[2], getattr(t, f), 0.0) for f in Terms._fields if f != "n_bad"})
        return (st, Terms(*(a + b for a, b in zip(acc, t)))), None

    return scan_terms(body, state, zero, seq, T, segment, states=states, remat=remat, unroll=unroll)


def scan_terms(body, state, zero: Terms, seq, T: int, segment: int, *, states: bool = False,
               remat: bool = False, unroll: int = 1):
    """Scan ``body`` ((filter state, Terms) carry) over the T-step ``seq`` from
    ``(state, zero)`` and return the accumulated ``Terms``; ``segment > 0`` (T a
    multiple of it) scans in ``jax.checkpoint`` segments.  Serves both filters'
    ``run_terms``.

    Args:
        body: the scan body ``((state, Terms), (inputs, truth)) -> ((state, Terms), None)``.
        state: the filter's initial state.
        zero: the zero ``Terms``.
        seq: the inputs and truth, time-major.
        T: the number of steps.
        segment: the segment length (0: one scan).
        states: also return the filter's state at the start of every segment.
        remat: differentiated, recompute each step's intermediates from its carry in
            the backward pass instead of stacking them (``jax.checkpoint`` of the body;
            a no-op without a gradient).  The time crops' gradient: 12 % faster, 613
            kernels against 963 (docs/tuning.md, "Speed").
        unroll: steps per loop iteration (``lax.scan``'s); the forward passes use 2
            (13 % faster on one core, the same compile time).

    Returns:
        The summed ``Terms``; with ``states``, ``(Terms, states)`` (a leading axis of
        T / segment).

    Raises:
        TuningError: T not a multiple of ``segment`` (field ``segment``), or ``states``
            without a segment.
    """
    if states and not segment:
        raise TuningError("the states at segment starts need a segment > 0", field="segment")
    if remat:
        body = jax.checkpoint(body, policy=jax.checkpoint_policies.nothing_saveable, prevent_cse=False)
    if segment and (T > segment or states):
        if T % segment:
            raise TuningError(f"T={T} is not a multiple of segment={segment} (pad with pad_time)", field="segment")
        nseg = T // segment
        seq = jax.tree_util.tree_map(lambda a: jnp.reshape(a, (nseg, segment) + a.shape[1:]), seq)

        def seg_body(carry, useg):
            return jax.lax.scan(body, carry, useg, unroll=unroll)[0], (carry[0] if states else None)

        (_, acc), ys = jax.lax.scan(seg_body if states else jax.checkpoint(seg_body), (state, zero), seq)
        return (acc, ys) if states else acc
    (_, acc), _ = jax.lax.scan(body, (state, zero), seq, unroll=unroll)
    return acc


def loss_from_terms(loss: str, t: Terms, n_truth_states: int):
    """Scalar loss from summed ``Terms`` (see module doc).  NaN when the filter
    reported any bad step (non-PD S, non-finite P): its masked updates would
    otherwise drop out of the sums and hide the failure.

    Args:
        loss: one of ``LOSSES``.
        t: the summed ``Terms``.
        n_truth_states: the number of states with truth (``nees``).

    Returns:
        The scalar loss (NaN on a bad step).

    Raises:
        TuningError: an unknown loss (field ``loss``).
    """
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
    raise TuningError(f"expected one of {', '.join(LOSSES)}, got {loss!r}", field="loss")


def metrics_from_terms(t: Terms, n_truth_states: int, alpha: float = 0.05) -> dict[str, Any]:
    """Readable numbers (JSON-able floats) from per-episode ``Terms``.

    Args:
        t: the per-episode ``Terms``.
        n_truth_states: the number of states with truth.
        alpha: the ANEES bounds' two-sided level.

    Returns:
        ``nll``, ``nis_per_dof``, ``vel_rmse``/``mse`` (with velocity truth), ``anees`` with
        its dof, bounds and ``anees_inside``, ``truth_nll`` (with truth), ``n_bad_steps``,
        ``n_rejected_updates``.
    """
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

