"""robot_localization's *node* (``EkfConfig(node=True)``): how ros_filter.cpp feeds
the filter (gravity timing and constant, the message's quaternion, whole-vector
drops, the 1e-9 variance floor, first-message initialisation) and its timer
(``node_schedule``, ``with_node_schedule``); docs/ekf.md, "robot_localization's node"."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.ekf._config import ROS_MIN_VARIANCE, EkfConfig, EkfInputs, EkfOutputs, EkfParams, EkfState, NodeCarry
from cio_jax.ekf._measure import contact_update
from cio_jax.ekf._model import (
    ACC, ATT, I_ACC, I_ATT, I_RATE, RATE, bcast, gravity_body_quat_t, gravity_body_t, predict_cov, rpy_from_quat,
    trailing_batch, transition, wrap_angle,
)
from cio_jax.ekf._update import empty_info, kalman_update


def _predict_if(x, P, dt, do, params):
    """robot_localization's prediction by ``dt`` where ``do`` (per episode), else
    (x, P) bit for bit."""
    Pn = predict_cov(P, x, dt, params.Q, "ros")
    xn = transition(x, dt, "ros")
    return jnp.where(do, xn, x), jnp.where(do, Pn, P)


def _floor_variances(R):
    """``Ekf::correct``'s guard on a measurement covariance: each variance (the
    diagonal) replaced by its absolute value, then raised to 1e-9 if below it;
    off-diagonal terms untouched."""
    d = jnp.abs(jnp.diagonal(R))
    d = jnp.where(d < ROS_MIN_VARIANCE, ROS_MIN_VARIANCE, d)
    return R.at[jnp.diag_indices(R.shape[0])].set(d)


def node_step(config: EkfConfig):
    """The step of robot_localization's node (``EkfConfig.node``), one IMU
    message per step.  What ros_filter.cpp does, in order:

    0. timer cycles between the previous message and this one that found the
       queue empty: with ``predict_to_current_time``, or when the time since the
       filter's last measurement reached ``sensor_timeout``, the filter predicts to
       the tick (``inputs.node_pre``);
    1. at arrival (``imuCallback``): the orientation part (if fused and present),
       the angular-velocity part and the acceleration part are prepared with the
       state of the last timer cycle (``getState()``): gravity g·Rᵀe_z is removed
       with the message's quaternion when it has one, fused or not, else with that
       state's roll, pitch and yaw; the frame transform (identity here) turns a
       non-finite component into NaN in all three;
    2. at the timer cycle that processes it (``integrateMeasurements``): predict by
       the stamp minus the filter's last time (``inputs.node_dt``, default ``dt``),
       then correct with each part (``Ekf::correct``: variances |σ²| floored at
       1e-9, NaN/Inf components skipped); the very first part processed
       initialises the filter instead (``FilterBase::processMeasurement``: its
       components and their covariance block copied into x and P);
    3. the cycle ends (``inputs.node_tick``, default every sample), after
       ``predict_to_current_time``'s prediction (``inputs.node_post``); the state
       then is what the next messages' callbacks see.

    Parts of one message share a stamp and are popped from the node's priority
    queue in push order when the cycle holds one message; with several messages
    per cycle libstdc++'s heap pops them in another order, which with this model
    changes only rounding (the rotation and translation blocks of P stay
    uncorrelated, so the three selection updates commute; docs/ekf.md).
    """
    g = float(config.node_gravity)
    n = config.n_state

    @trailing_batch
    def step(state: EkfState, inp: EkfInputs, params: EkfParams):
        x, P, nc = state.x, state.P, state.node
        if nc is None:
            raise ConfigError("EkfConfig.node=True: the state has no node carry (start from init(x0, P0) or "
                              "EkfState(x0, P0, node_carry(config, x0)))")
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        if P.shape[:2] != (n, n) or params.Q.shape != (n, n):
            raise ConfigError(f"EkfConfig.node needs a {n}-state filter: got P {P.shape[:2]}, params.Q "
                              f"{params.Q.shape}")
        if config.node_frequency > 0 and inp.node_dt is None:
            raise ConfigError(f"EkfConfig.node_frequency={config.node_frequency:g}: the inputs need the timer's "
                              "schedule (with_node_schedule(config, inputs) before jit)")
        initialized, att_g = nc.initialized, nc.att

        # 0. empty timer cycles before this message arrives
        if inp.node_pre is not None and inp.node_pre.shape[0] > 0:
            pre = jnp.asarray(inp.node_pre, dtype)
            for i in range(pre.shape[0]):
                x, P = _predict_if(x, P, pre[i], initialized & (pre[i] > 0), params)
            att_g = jnp.where(initialized & jnp.any(pre > 0, axis=0), x[ATT], att_g)

        # 1. the message as the callbacks prepare it
        q = jnp.asarray(inp.attitude, dtype)
        att_ok = jnp.all(jnp.isfinite(q), axis=0)   # no orientation = orientation_covariance[0] = -1
        q = jnp.where(att_ok, q, bcast(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), nb))
        att_meas = jnp.moveaxis(rpy_from_quat(jnp.moveaxis(q, 0, -1)), -1, 0)
        gyro = jnp.asarray(inp.gyro, dtype)
        gyro_ok = (jnp.all(jnp.isfinite(gyro), axis=0)
                   & ~jnp.any(jnp.isfinite(gyro) & (jnp.abs(gyro) >= params.gyro_limit), axis=0))
        acc = jnp.asarray(inp.accel, dtype)
        a_lin = acc + jnp.where(att_ok, gravity_body_quat_t(q, g), gravity_body_t(att_g, g))
        acc_ok = (jnp.all(jnp.isfinite(a_lin), axis=0)
                  & ~jnp.any(jnp.isfinite(acc) & (jnp.abs(acc) >= params.accel_limit), axis=0))

        # 2. the timer cycle: predict to the stamp, then the parts
        d = jnp.asarray(inp.dt if inp.node_dt is None else inp.node_dt, dtype)
        x, P = _predict_if(x, P, d, initialized & (d > 0), params)
        if config.use_attitude:
            first = ~initialized & att_ok
            x = x.at[ATT].set(jnp.where(first, att_meas, x[ATT]))
            P = P.at[ATT, ATT].set(jnp.where(first, bcast(jnp.asarray(params.R_attitude, dtype), nb), P[ATT, ATT]))
            x, P, info_att = kalman_update(
                x, P, att_meas - x[ATT], ((I_ATT, None),), _floor_variances(params.R_attitude),
                jnp.broadcast_to(att_ok & ~first, (3,) + bshape), params.gate_attitude, angle_rows=(0, 1, 2))
            initialized = initialized | first
        else:
            info_att = empty_info(dtype, bshape)
        first = ~initialized
        x = x.at[RATE].set(jnp.where(first, gyro, x[RATE]))
        P = P.at[RATE, RATE].set(jnp.where(first, bcast(jnp.asarray(params.R_gyro, dtype), nb), P[RATE, RATE]))
        x, P, info_g = kalman_update(x, P, gyro - x[RATE], ((I_RATE, None),), _floor_variances(params.R_gyro),
                                     jnp.broadcast_to(gyro_ok & ~first, (3,) + bshape), params.gate_gyro)
        initialized = jnp.ones(bshape, bool)
        x, P, info_a = kalman_update(x, P, a_lin - x[ACC], ((I_ACC, None),), _floor_variances(params.R_accel),
                                     jnp.broadcast_to(acc_ok, (3,) + bshape), params.gate_accel)
        # the CIO collision update (not a node input: docs/ekf.md)
        x, P, info_c = contact_update(config, x, P, inp, params, dtype, nb, bshape)
        x = x.at[ATT].set(wrap_angle(x[ATT]))

        # 3. end of the cycle
        tick = jnp.ones(bshape, bool) if inp.node_tick is None else jnp.asarray(inp.node_tick, bool)
        if inp.node_post is not None:
            dp = jnp.asarray(inp.node_post, dtype)
            x, P = _predict_if(x, P, dp, tick & (dp > 0), params)
        att_g = jnp.where(tick, x[ATT], att_g)

        dg = jnp.diagonal(P, axis1=0, axis2=1)
        bad = info_att.bad | info_g.bad | info_a.bad | info_c.bad
        ok = (jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(dg > 0, axis=-1) & ~bad
              & jnp.all(jnp.isfinite(x), axis=0))
        out = EkfOutputs(x=x, P=P if config.store_cov else None, gyro=info_g, accel=info_a,
                         attitude=info_att, contact=info_c, ok=ok)
        return EkfState(x, P, NodeCarry(att_g, initialized)), out

    return step


#: the tolerance [s] within which a stamp counts as at a timer tick (in phase)
NODE_TICK_TOL = 1e-9


def node_schedule(time, frequency: float, *, sensor_timeout: float = 0.0,
                  predict_to_current_time: bool = False) -> dict:
    """robot_localization's timer against the IMU stamps.

    Ticks at t₀ + j/``frequency`` (phase: the first tick at the first stamp; a
    message arrives at its stamp, before a tick at the same time, within
    ``NODE_TICK_TOL``).  Each tick processes the messages that arrived since the
    last one; a tick that finds none predicts to itself when
    ``predict_to_current_time`` or when the time since the filter's last
    measurement is at least ``sensor_timeout``; ``predict_to_current_time`` also
    predicts to the tick after the messages.

    Args:
        time: (..., T) sample stamps [s], finite and non-decreasing.
        frequency: the node's ``frequency`` [Hz], > 0.
        sensor_timeout: the node's ``sensor_timeout`` [s]; 0: 1/frequency (its default).
        predict_to_current_time: the node's ``predict_to_current_time``.

    Returns:
        The ``EkfInputs`` fields as numpy arrays: ``node_pre`` (..., T, K),
        ``node_dt``, ``node_post``, ``node_tick`` (..., T).

    Raises:
        ConfigError: a frequency, timeout or time axis that is not as above.
    """
    time = np.asarray(time, np.float64)
    f = float(frequency)
    if not (np.isfinite(f) and f > 0):
        raise ConfigError(f"frequency: expected a finite number > 0 Hz, got {frequency!r}")
    timeout = float(sensor_timeout) if sensor_timeout else 1.0 / f
    if not (np.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"sensor_timeout: expected a finite number > 0 s, got {sensor_timeout!r}")
    if time.ndim == 0 or time.shape[-1] == 0:
        raise ConfigError("time: expected at least one sample")
    flat = time.reshape(-1, time.shape[-1])
    T = flat.shape[1]
    if np.any(np.diff(flat, axis=-1) < 0) or not np.all(np.isfinite(flat)):
        raise ConfigError("time: expected finite, non-decreasing sample times")
    tol = NODE_TICK_TOL
    period = 1.0 / f
    pres, dts, posts, ticks = [], [], [], []
    for t in flat:
        pre = [[] for _ in range(T)]
        dt_k = np.zeros(T)
        post = np.zeros(T)
        tick = np.zeros(T, bool)
        last = None
        k = 0
        j = 0
        t0 = t[0]
        while k < T:
            Tj = t0 + j * period
            if t[k] <= Tj + tol:           # this tick processes the messages that arrived
                while k < T and t[k] <= Tj + tol:
                    dt_k[k] = 0.0 if last is None else max(t[k] - last, 0.0)
                    last = t[k] if last is None else max(last, t[k])
                    k += 1
                tick[k - 1] = True
                if predict_to_current_time and Tj - last > tol:
                    post[k - 1] = Tj - last
                    last = Tj
            elif last is not None:            # an empty tick
                dl = Tj - last
                if (predict_to_current_time or dl >= timeout - tol) and dl > tol:
                    pre[k].append(dl)
                    last = Tj
            j += 1
        pres.append(pre)
        dts.append(dt_k)
        posts.append(post)
        ticks.append(tick)
    K = max((len(p) for pre in pres for p in pre), default=0)
    pre_arr = np.zeros((flat.shape[0], T, K))
    for e, pre in enumerate(pres):
        for k, p in enumerate(pre):
            pre_arr[e, k, :len(p)] = p
    shape = time.shape
    return {"node_pre": pre_arr.reshape(shape + (K,)), "node_dt": np.stack(dts).reshape(shape),
            "node_post": np.stack(posts).reshape(shape), "node_tick": np.stack(ticks).reshape(shape)}


def with_node_schedule(config: EkfConfig, inputs: EkfInputs, time=None) -> EkfInputs:
    """``inputs`` with the node's timer fields for ``config`` (``node_schedule``).

    Needs concrete arrays: call it outside ``jit``.

    Args:
        config: the filter's configuration.
        inputs: the ``EkfInputs`` (..., T, ...).
        time: (..., T) stamps [s]; default the cumulative sum of ``inputs.dt``.

    Returns:
        ``inputs`` with ``node_pre``, ``node_dt``, ``node_post`` and ``node_tick``
        set; unchanged unless ``config.node`` with ``node_frequency > 0``.

    Raises:
        ConfigError: traced inputs, or a schedule error (``node_schedule``).
    """
    if not (config.node and config.node_frequency > 0):
        return inputs
    if time is None:
        try:
            dt = np.asarray(inputs.dt, np.float64)
        except jax.errors.TracerArrayConversionError:
            raise ConfigError("with_node_schedule: needs concrete inputs (call it outside jit)") from None
        time = np.cumsum(dt, axis=-1)
    t = np.asarray(time, np.float64)
    sch = node_schedule(t, config.node_frequency, sensor_timeout=config.node_sensor_timeout,
                        predict_to_current_time=config.node_predict_to_current_time)
    dtype = jnp.asarray(inputs.dt).dtype
    return inputs._replace(node_pre=jnp.asarray(sch["node_pre"], dtype), node_dt=jnp.asarray(sch["node_dt"], dtype),
                           node_post=jnp.asarray(sch["node_post"], dtype),
                           node_tick=jnp.asarray(sch["node_tick"], bool))
