"""Tuning data: episodes of filter inputs with their truth, cut from a flight log
or a simulation, and the host-side preparation the driver needs (padding, the
node's timer schedule, the training / validation split, windows of a long log).
See docs/tuning.md."""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import N_STATE, EkfConfig, EkfInputs, make_inputs, quat_from_rpy, rpy_from_quat, with_node_schedule
from cio_jax.errors import CioError
from cio_jax.pipeline import initial_state, log_events
from cio_jax.pipeline.evaluate import score_target


class TuningError(CioError):
    """Bad tuning input: ``field`` names the option, the detail what was expected.

    Args:
        detail: what is wrong and what was expected.
        field: the option (``"loss"``, ``"window"``, ...) or None.
        value: the option's offending value when the message is about it (the CLI
            prints ``--loss truth-nll: detail``), else None.
    """

    def __init__(self, detail: str = "", *, field: str | None = None, value=None):
        super().__init__(detail, field=field)
        self.value = value

    def __reduce__(self):
        return (_rebuild_tuning_error, (type(self), self.detail, self.field, self.value))


def _rebuild_tuning_error(cls, detail, field, value):
    return cls(detail, field=field, value=value)


class NonFiniteLoss(CioError):
    """The loss or its gradient became NaN/Inf; ``.result`` holds the last finite
    ``TuneResult`` (or None).

    Args:
        message: what became non-finite, where.
        result: the last finite ``TuneResult``, or None.
        field: the option concerned, or None.
    """

    def __init__(self, message, result=None, *, field=None):
        super().__init__(message, field=field)
        self.result = result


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
        """The episodes ``idx`` (a host-side gather: ``jnp.take`` compiled one small
        program per array shape, 1.9 s of a cold ``cio tune``)."""
        idx = np.asarray(idx)
        return TuneData(*jax.tree_util.tree_map(lambda a: jnp.asarray(np.take(np.asarray(a), idx, axis=0)),
                                                tuple(self)))


def data_from_simulation(d, *, P0, collision=None, normal=None, with_attitude=True, dtype=jnp.float64,
                         x0_from_truth=True) -> TuneData:
    """``TuneData`` from a synthetic dict (``simulate_model`` / ``simulate_bouncing``):
    full 15-state truth, x0 the true first state.

    Args:
        d: the simulation's dict (``time``, ``gyro``, ``accel``, ``attitude``, ``state``).
        P0: the initial covariance (15, 15), broadcast to every episode.
        collision, normal: collision events (E, T) and normals (E, T, 3), or None.
        with_attitude: fuse the simulated AHRS attitude.
        dtype: the arrays' dtype.
        x0_from_truth: x0 is the true first state.

    Returns:
        The ``TuneData``.
    """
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
    reference at the first sample (as ``cio evaluate``).

    Args:
        log: a ``FlightLog``.
        events: the collision source (auto, truth, detector, none).
        when: which sample of an event the update uses.
        dtype: the arrays' dtype.
        use_truth: use /truth (and /reference) for the truth columns and the start.
        bias: the filter has bias states.
        ground: the filter applies the rolling ground-contact constraint.

    Returns:
        The ``TuneData``.
    """
    kw = {"bias": True} if bias else {}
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
        q = np.asarray(quat_from_rpy(jnp.asarray(rpy, jnp.float64)))
        x0, P0 = initial_state(np.zeros((E, 3)), q, np.zeros((E, 3)), log.gyro[:, 0], log.accel[:, 0],
                               P0_diag=_p0_default(False), dtype=dtype, **kw)
    return TuneData(inputs, x0, P0, jnp.asarray(truth, dtype))



def data_hash(data: TuneData) -> str:
    """SHA-256 of the tuning data's arrays (provenance).

    Args:
        data: the tuning data.

    Returns:
        The hex digest.
    """
    h = hashlib.sha256()
    for a in jax.tree_util.tree_leaves(tuple(data)):
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()

def pad_time(data: TuneData, segment: int) -> TuneData:
    """Pad T to a multiple of ``segment`` with zero-information samples (dt = 0,
    NaN sensors, no collision, NaN truth): the filter passes them bit for bit.

    Args:
        data: the tuning data.
        segment: the segment length (T padded to a multiple of it).

    Returns:
        The padded data (``data`` itself when T is a multiple already).
    """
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


def node_data(config: EkfConfig, data: TuneData) -> TuneData:
    """``data`` with robot_localization's timer schedule in its inputs when
    ``config`` is the node mode with a timer (``with_node_schedule``; host-side,
    before jit); otherwise ``data`` itself.

    Args:
        config: the filter's static configuration.
        data: the tuning data.

    Returns:
        The data with the node's schedule, or ``data``.
    """
    if not (config.node and config.node_frequency > 0) or data.inputs.node_dt is not None:
        return data
    return data._replace(inputs=with_node_schedule(config, data.inputs))


def truth_states(data: TuneData) -> tuple[int, ...]:
    """States whose truth is finite somewhere in ``data``.

    Args:
        data: the tuning data.

    Returns:
        The state indices, ascending.
    """
    fin = np.isfinite(np.asarray(data.truth)).any(axis=(0, 1))
    return tuple(int(i) for i in np.nonzero(fin)[0])



def split_episodes(n: int, validation: float, seed: int = 0):
    """(train, validation) index arrays: a seeded permutation, ``validation`` the
    held-out fraction (at least one episode each when 0 < validation < 1).

    Args:
        n: the number of episodes.
        validation: the held-out fraction, in [0, 1).
        seed: the permutation's seed.

    Returns:
        ``(train, validation)`` sorted index arrays.

    Raises:
        TuningError: a fraction out of range, or none left for training (field ``validation``).
    """
    if not (0.0 <= validation < 1.0):
        raise TuningError(f"expected a fraction in [0, 1), got {validation}", field="validation")
    perm = np.random.default_rng(seed).permutation(n)
    nv = int(round(validation * n))
    if validation > 0:
        nv = min(max(nv, 1), n - 1)
    if n - nv < 1:
        raise TuningError(f"{n} episode(s) leave none for training", field="validation")
    return np.sort(perm[nv:]), np.sort(perm[:nv])



def windows(log, seconds: float):
    """``log`` cut into consecutive windows of ``seconds`` each, every window an episode
    of its own (the remainder of each episode dropped), so that one long flight gives
    training and validation episodes.

    Args:
        log: a ``FlightLog``.
        seconds: the window length.

    Returns:
        ``(FlightLog, record)``; the record (JSON-able): ``window_s``, ``window_samples``,
        ``n_windows``, ``dropped_samples_per_episode``.

    Raises:
        TuningError: episodes sampled at different rates, or a window outside
            [2 samples, the log's length].
    """
    dts = np.diff(np.asarray(log.time), axis=-1)
    dt = float(np.median(dts)) if dts.size else float("nan")
    if dts.size and log.n_episodes > 1:
        per = np.median(dts, axis=-1)
        if not np.all(np.abs(per - dt) <= 0.02 * dt):
            raise TuningError(f"the episodes are sampled at different rates (median intervals "
                              f"{per.min():.4g}-{per.max():.4g} s); a window of samples would span different "
                              "times: select episodes of one rate (episodes=SEL)", field="window")
    n_win = int(round(seconds / dt)) if np.isfinite(dt) and dt > 0 else 0
    if n_win < 2 or n_win > log.n_steps:
        raise TuningError(f"expected between 2 samples ({2 * dt:.3g} s) and the log's length ({log.n_steps} "
                          f"samples, {log.n_steps * dt:.4g} s) at its {dt:.3g} s sampling", field="window",
                          value=f"{seconds:g}")
    T_src = log.n_steps
    out = log.windows(n_win)
    return out, {"window_s": n_win * dt, "window_samples": n_win, "n_windows": out.n_episodes,
                 "dropped_samples_per_episode": T_src % n_win}


def pad_episodes(data: TuneData, n: int) -> TuneData:
    """``data`` with copies of its first episode appended up to ``n`` episodes, so that
    a pass compiled for ``n`` episodes serves any smaller set: drop the copies' terms
    (``Terms`` are per episode; a copy runs the filter as its original does, so it can
    neither fail nor change the others).

    Args:
        data: the tuning data (1 ≤ E ≤ ``n`` episodes).
        n: the episode count wanted.

    Returns:
        The padded data (``data`` itself when it has ``n`` episodes).

    Raises:
        TuningError: no episode, or more than ``n`` (field ``episodes``).
    """
    E = data.n_episodes
    if not 1 <= E <= n:
        raise TuningError(f"expected 1 to {n} episodes, got {E}", field="episodes")
    if E == n:
        return data
    return data.take(np.concatenate([np.arange(E), np.zeros(n - E, int)]))
