"""The CIO EKF: robot_localization's 15-state EKF, IMU updates and the collision
pseudo-measurements of the paper (14, 15), as ``make_ekf(config) -> (init, step)``.

One step per IMU sample k (time t_k, dt_k = t_k − t_{k−1}, dt_0 = 0):

1. predict by dt_k (``_model``): x⁻ = f(x), P⁻ = F P Fᵀ + dt Q, with
   ``motion="ros"`` (robot_localization: v̇ = a) or ``"rigid"`` (v̇ = a − ω×v);
2. optional AHRS attitude (roll, pitch, yaw from the quaternion), angle-wrapped;
3. gyro → (vroll, vpitch, vyaw);
4. accelerometer → (ax, ay, az) after removing gravity, a = f + Rᵀg, with the AHRS
   attitude when fused (as robot_localization does when the IMU message carries an
   orientation) and otherwise the current attitude estimate.  With
   ``gravity_coupling=True`` the raw specific force is fused instead through
   h(x) = a − Rᵀ(rpy) g and its attitude Jacobian (a consistent EKF; not
   robot_localization's behaviour, which ignores that coupling);
5. collision pseudo-measurement when ``inputs.collision``: ``"parallel"`` — the
   paper's 3-D update z = v_∥ = v⁻ − (v⁻·N)/(N·N) N with covariance Σ_ε, H = [0 I 0]
   on the velocity; ``"normal"`` — the 1-D update μ_n = N̂ᵀv + ε, ε ~ N(0, σ_n²);
6. optional wheel odometry (``wheel=True``): z = r·(γ_y + ω_wheel) (forward speed of
   the axle, from the encoders and the gyro, NaN where the caller rejects it: not
   rolling, slip or collision) against h(x) = eᵀv, e the body-frame unit vector
   along the ground perpendicular to the axle (body y), from the attitude estimate;
7. optional ground contact while rolling (``ground=True``, ``inputs.rolling``): the
   paper's rolling-mode constraints (§2, eq. 6: no lateral motion, V_y' = 0, and no
   motion off the ground) as a 2-D pseudo-measurement 0 = (e_yᵀv, n_gᵀv) + ε, e_y
   the axle (body y), n_g = Rᵀe_z the ground normal (level ground), ε ~ N(0, R_ground).

With ``bias=True`` the state has 21 entries (accelerometer bias 15–17, gyro bias
18–20, random walks through Q): the gyro measures ω + b_g, the accelerometer
a − Rᵀg + b_a (gravity coupled through the attitude unless ``gravity_coupling``
is False and an AHRS attitude removes it).

Every update is masked and gated (``_update.kalman_update``): NaN/Inf components
are skipped (robot_localization), a saturated sensor (|component| ≥ limit) skips
its whole 3-vector, a step without a collision is a zero-information update.

``EkfConfig(node=True)`` is robot_localization's *node* instead (``_node.node_step``):
how ros_filter.cpp feeds the same filter (gravity timing and constant, the
message's quaternion, whole-vector drops, the 1e-9 variance floor, first-message
initialisation, the timer: ``node_schedule``); docs/ekf.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cio_jax._devices import episode_mesh
from cio_jax.errors import ConfigError
from cio_jax.ekf._config import EkfConfig, EkfInputs, EkfOutputs, EkfParams, EkfState, check_config, node_carry
from cio_jax.ekf._measure import contact_update, forward_axis, gravity_body_jacobian
from cio_jax.ekf._model import (
    ACC, ATT, BACC, BGYR, I_ACC, I_ATT, I_BACC, I_BGYR, I_RATE, I_VEL, RATE, VEL, bcast, gravity_body_t,
    predict_cov, rpy_from_quat, trailing_batch, transition, trig_rp, wrap_angle,
)
from cio_jax.ekf._node import node_step, with_node_schedule
from cio_jax.ekf._update import empty_info, kalman_update


def make_ekf(config: EkfConfig = EkfConfig()):
    """Build the filter for a static configuration.

    The stage never jits: ``step`` is pure and jit/vmap/scan-able; the caller
    (a driver) decides.

    Args:
        config: the static configuration (changing it rebuilds and recompiles).

    Returns:
        ``(init, step)``: ``init(x0, P0) -> EkfState`` and
        ``step(state, inputs, params) -> (state, EkfOutputs)``.

    Raises:
        ConfigError: an invalid ``config``, or (from ``init``/``step``) states and
            parameters of the wrong size.
    """
    check_config(config)

    n = config.n_state

    def init(x0, P0) -> EkfState:
        x0 = jnp.asarray(x0)
        P0 = jnp.asarray(P0, dtype=x0.dtype)
        if x0.shape != (n,) or P0.shape != (n, n):
            raise ConfigError(f"init: expected x0 ({n},) and P0 ({n}, {n}) (EkfConfig.bias={config.bias}), "
                              f"got {x0.shape} and {P0.shape}")
        return EkfState(x0, P0, node_carry(config, x0))

    if config.node:
        return init, node_step(config)

    @trailing_batch
    def step(state: EkfState, inp: EkfInputs, params: EkfParams):
        # Leading axes are the state/measurement axes; trailing axes, if any, are
        # a batch of episodes (``run_batch``'s episode-minor layout, see _model).
        x, P = state.x, state.P
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        dt = jnp.asarray(inp.dt, dtype)
        if P.shape[:2] != (n, n) or params.Q.shape != (n, n):
            raise ConfigError(f"EkfConfig.bias={config.bias} needs a {n}-state filter: got P {P.shape[:2]}, "
                              f"params.Q {params.Q.shape} (default_params(bias=...))")

        # 1. predict (F linearised at the prior mean, as robot_localization)
        P = predict_cov(P, x, dt, params.Q, config.motion)
        x = transition(x, dt, config.motion)

        # 2. AHRS attitude
        q = jnp.asarray(inp.attitude, dtype)
        att_ok = jnp.all(jnp.isfinite(q), axis=0)
        q = jnp.where(att_ok, q, bcast(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), nb))
        att_meas = jnp.moveaxis(rpy_from_quat(jnp.moveaxis(q, 0, -1)), -1, 0)
        if config.use_attitude:
            x, P, info_att = kalman_update(
                x, P, att_meas - x[ATT], ((I_ATT, None),), params.R_attitude,
                jnp.broadcast_to(att_ok, (3,) + bshape), params.gate_attitude, angle_rows=(0, 1, 2))
        else:
            info_att = empty_info(dtype, bshape)

        # 3. gyro
        gyro = jnp.asarray(inp.gyro, dtype)
        gyro_ok = ~jnp.any(jnp.isfinite(gyro) & (jnp.abs(gyro) >= params.gyro_limit), axis=0)
        if config.bias:
            y_g, H_g = gyro - x[RATE] - x[BGYR], ((I_RATE, None), (I_BGYR, None))
        else:
            y_g, H_g = gyro - x[RATE], ((I_RATE, None),)
        x, P, info_g = kalman_update(x, P, y_g, H_g, params.R_gyro, jnp.isfinite(gyro) & gyro_ok, params.gate_gyro)

        # 4. accelerometer
        acc = jnp.asarray(inp.accel, dtype)
        acc_ok = ~jnp.any(jnp.isfinite(acc) & (jnp.abs(acc) >= params.accel_limit), axis=0)
        acc_mask = jnp.isfinite(acc) & acc_ok
        if config.gravity_coupling:
            gb = gravity_body_t(x[ATT])
            G = gravity_body_jacobian(x[ATT])
            y = acc - (x[ACC] - gb)
            H = ((I_ATT, -G), (I_ACC, None))
        else:
            rpy_g = jnp.where(att_ok, att_meas, x[ATT]) if config.use_attitude else x[ATT]
            a_lin = acc + gravity_body_t(rpy_g)
            y = a_lin - x[ACC]
            H = ((I_ACC, None),)
        if config.bias:
            y = y - x[BACC]
            H = H + ((I_BACC, None),)
        x, P, info_a = kalman_update(x, P, y, H, params.R_accel, acc_mask, params.gate_accel)

        # 5. collision pseudo-measurement
        x, P, info_c = contact_update(config, x, P, inp, params, dtype, nb, bshape)

        # 6. wheel odometry (rolling): forward speed of the axle along the ground
        info_w = None
        if config.wheel:
            if inp.wheel is None or params.var_wheel is None or params.gate_wheel is None:
                raise ConfigError("EkfConfig.wheel=True needs inputs.wheel (make_inputs(wheel=...)) and "
                                  "params.var_wheel, params.gate_wheel (default_params)")
            e = forward_axis(x[ATT])
            z = jnp.asarray(inp.wheel, dtype)
            x, P, info_w = kalman_update(
                x, P, (z - jnp.sum(e * x[VEL], axis=0))[None], ((I_VEL, e[None, :]),),
                jnp.reshape(params.var_wheel, (1, 1)), jnp.isfinite(z)[None], params.gate_wheel)

        # 7. rolling contact with the ground
        info_gr = None
        if config.ground:
            if inp.rolling is None or params.R_ground is None or params.gate_ground is None:
                raise ConfigError("EkfConfig.ground=True needs inputs.rolling (make_inputs(rolling=...)) and "
                                  "params.R_ground, params.gate_ground (default_params)")
            rpy = x[ATT]
            sr, cr, sp, cp = trig_rp(rpy)
            z0 = jnp.zeros_like(sr)
            Mg = jnp.stack([jnp.stack([z0, z0 + 1.0, z0]), jnp.stack([-sp, cp * sr, cp * cr])])   # (2, 3, *b)
            v = x[VEL]
            yg = -jnp.stack([v[1], jnp.sum(Mg[1] * v, axis=0)])
            roll_ok = jnp.asarray(inp.rolling, bool)
            x, P, info_gr = kalman_update(x, P, yg, ((I_VEL, Mg),), params.R_ground,
                                          jnp.broadcast_to(roll_ok, (2,) + bshape), params.gate_ground)

        # robot_localization wraps the angles after every correction; nothing in
        # between depends on the branch (trig and wrapped innovations only)
        x = x.at[ATT].set(wrap_angle(x[ATT]))
        d = jnp.diagonal(P, axis1=0, axis2=1)          # (*b, n)
        bad = info_att.bad | info_g.bad | info_a.bad | info_c.bad
        for extra in (info_w, info_gr):
            if extra is not None:
                bad = bad | extra.bad
        ok = jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(d > 0, axis=-1) & ~bad
        out = EkfOutputs(x=x, P=P if config.store_cov else None, gyro=info_g, accel=info_a,
                         attitude=info_att, contact=info_c, ok=ok, wheel=info_w,
                         ground=info_gr)
        return EkfState(x, P), out

    return init, step


def run_filter(config: EkfConfig, params: EkfParams, inputs: EkfInputs, x0, P0):
    """Scan the filter over one episode.

    Batch with ``jax.vmap(run_filter, in_axes=(None, None, 0, 0, 0))``; the config
    is static: wrap in ``functools.partial`` before ``jax.jit``.

    Args:
        config: the static configuration.
        params: the traced parameters.
        inputs: ``EkfInputs`` with a leading time axis (T, ...).
        x0, P0: the initial mean (n,) and covariance (n, n).

    Returns:
        ``(final EkfState, EkfOutputs stacked over time)``.
    """
    init, step = make_ekf(config)
    state = init(x0, P0)
    if config.node and config.node_frequency > 0 and inputs.node_dt is None:
        inputs = with_node_schedule(config, inputs)
    return jax.lax.scan(lambda s, u: step(s, u, params), state, inputs)


def run_batch(config: EkfConfig, params: EkfParams, inputs: EkfInputs, x0, P0):
    """Run E episodes at once on the episode-minor layout.

    Same numbers as ``vmap(run_filter)`` (tested), but the step runs on x (n, E),
    P (n, n, E) so that every operation is elementwise over a contiguous episode
    axis; on CPU several times faster than ``vmap`` (docs/ekf.md, "Speed").  Not
    jitted: wrap it (config static).  Params are shared by all episodes (vmap over
    ``run_filter`` for per-episode params).

    Args:
        config: the static configuration.
        params: the traced parameters (shared).
        inputs: ``EkfInputs`` (E, T, ...).
        x0, P0: (E, n) and (E, n, n).

    Returns:
        ``EkfOutputs`` stacked (E, T, ...).

    Raises:
        ConfigError: shapes that are not (E, n), (E, n, n) and (E, T, ...).
    """
    _, step = make_ekf(config)
    x0 = jnp.asarray(x0)
    P0 = jnp.asarray(P0, dtype=x0.dtype)
    if config.node and config.node_frequency > 0 and inputs.node_dt is None:
        inputs = with_node_schedule(config, inputs)
    E = x0.shape[0]
    n = config.n_state
    if x0.shape != (E, n) or P0.shape != (E, n, n):
        raise ConfigError(f"run_batch: expected x0 (E, {n}) and P0 (E, {n}, {n}) (EkfConfig.bias={config.bias}), "
                          f"got {x0.shape} and {P0.shape}")
    for name, arr in zip(EkfInputs._fields, inputs):
        if arr is None:
            continue
        if jnp.shape(arr)[:1] != (E,) or jnp.ndim(arr) < 2:
            raise ConfigError(f"run_batch: inputs.{name}: expected a leading (E={E}, T) axis pair, "
                              f"got shape {jnp.shape(arr)}")
    def run(x0, P0, inputs):
        state = EkfState(x0, P0, node_carry(config, x0))
        _, out = jax.lax.scan(lambda s, u: step(s, u, params), state, inputs)
        return out

    return scan_episode_chunks(run, (x0, P0), inputs, EkfInputs, EPISODE_CHUNK)


#: episodes per chunk of ``scan_episode_chunks`` (docs/ekf.md, "Speed")
EPISODE_CHUNK = 512


def scan_episode_chunks(run, init, inputs, inputs_type, chunk: int):
    """Run ``run`` on the episode-minor layout, ``chunk`` episodes at a time.

    With several devices (``cio_jax.use_cpu_cores``; ``cio`` asks for one per core) the
    episodes are first split across them (``cio_jax._devices.episode_mesh``), each
    device running its share as below.  The batch (E, ...) is cut into ⌈E / chunk⌉
    chunks (the last padded with copies of the last episode, dropped again), run one
    after the other (``lax.map``):
    each chunk's covariances stay in the core's L2 cache and each of its loops is
    small enough for XLA:CPU to run on one thread, which measured faster than one
    scan over all episodes (docs/ekf.md, "Speed").  Episodes are independent: the
    same numbers as one scan.

    Args:
        run: ``run(*init_minor, inputs_minor) -> outputs`` (a scan over time), on
            arrays with the episode axis last.
        init: tuple of (E, ...) arrays (the initial state; the first is not None,
            later ones may be None).
        inputs: an ``inputs_type`` NamedTuple of (E, T, ...) arrays (or None).
        inputs_type: the NamedTuple class of ``inputs``.
        chunk: episodes per chunk.

    Returns:
        ``run``'s outputs, (E, T, ...).
    """
    E = init[0].shape[0]
    mesh = episode_mesh(E)
    if mesh is None:
        return _scan_chunks(run, init, inputs, inputs_type, chunk)
    # one share of the episodes per device (``cio_jax._devices``), padded with copies of
    # the last episode to a multiple of the device count and dropped again
    pad = (-E) % mesh.devices.size
    spec = jax.sharding.PartitionSpec("episodes")
    split = jax.shard_map(lambda ini, inp: _scan_chunks(run, ini, inp, inputs_type, chunk), mesh=mesh,
                          in_specs=(spec, spec), out_specs=spec, check_vma=False)
    out = split(tuple(_pad_with_last(a, pad) for a in init), inputs_type(*(_pad_with_last(a, pad) for a in inputs)))
    return jax.tree_util.tree_map(lambda a: a[:E], out) if pad else out


def _pad_with_last(a, pad: int):
    """``a`` (E, ...) with ``pad`` copies of its last episode appended (None stays None)."""
    if a is None or not pad:
        return a
    a = jnp.asarray(a)
    return jnp.concatenate([a, jnp.broadcast_to(a[-1:], (pad,) + a.shape[1:])])


def _scan_chunks(run, init, inputs, inputs_type, chunk: int):
    """``scan_episode_chunks`` on one device."""
    to_minor = lambda a: None if a is None else jnp.moveaxis(jnp.asarray(a), 0, -1)  # (E, T, *f) -> (T, *f, E)  # noqa: E731
    from_minor = lambda a: jnp.moveaxis(a, -1, 0)                 # noqa: E731
    E = init[0].shape[0]
    if E <= chunk:
        seq = inputs_type(*(to_minor(a) for a in inputs))
        return jax.tree_util.tree_map(from_minor, run(*(to_minor(a) for a in init), seq))
    C = -(-E // chunk)
    pad = C * chunk - E

    def split(a):
        a = _pad_with_last(a, pad)
        return None if a is None else a.reshape((C, chunk) + a.shape[1:])

    def one(args):
        ini, inp = args
        out = run(*(to_minor(a) for a in ini), inputs_type(*(None if a is None else to_minor(a) for a in inp)))
        return jax.tree_util.tree_map(from_minor, out)

    chunks = inputs_type(*(None if a is None else split(a) for a in inputs))
    out = jax.lax.map(one, (tuple(split(a) for a in init), chunks))
    return jax.tree_util.tree_map(lambda a: a.reshape((C * chunk,) + a.shape[2:])[:E], out)
