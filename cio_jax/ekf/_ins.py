"""A strapdown inertial navigation system (INS) with an error-state EKF, as
``make_ins(config) -> (init, step)`` (docs/ekf.md, "The strapdown INS"); the model
(nominal step, F, Q, reset) is ``_ins_model``, the types ``_ins_types``.

A gyro or accelerometer 3-vector with a non-finite component or a component at
the sensor's range (``InsParams.gyro_limit``, ``accel_limit``) is *held*: the
step propagates with the last good sample of that sensor (zero-order hold) and
adds ``held_gyro_std``² / ``held_accel_std``² to the input variance of that step
(``InsOutputs.held`` flags it).

Measurements (each a masked, gated Joseph-form update, ``_update.kalman_update``,
followed by the injection x ← x ⊕ δx̂ and the reset P ← G P Gᵀ, G = blockdiag(I,
I, J_r(δθ̂), I, I), Solà §6.3):

* ``zupt``: 0 = v + ε while ``inputs.zupt`` (the pre-mission rest of ``_align``);
* ``aid``: an attitude reference quaternion q_a (an AHRS): the world-frame
  rotation error Log(q_a ⊗ q⁻¹) ≈ R δθ, its x, y components (tilt) and with
  ``aid="tilt+heading"`` its z component (heading); NaN = no update;
* collision: μ_n = N̂ᵀ Rᵀ v + ε (N̂ in the body frame, the 1-D normal update of the
  paper's §3.1 in the form of docs/ekf.md; μ_n the mean rebound of a flying impact,
  0 while ``inputs.rolling``): H_v = N̂ᵀRᵀ, H_θ = N̂ᵀ[v_b]×;
* wheel: the forward speed eᵀ Rᵀ v (e the body-frame unit vector along level
  ground perpendicular to the axle, body y; treated as known at the estimate);
* ground, while ``inputs.rolling``: 0 = (e_yᵀ Rᵀ v, e_zᵀ v) + ε (no velocity along
  the axle, none off level ground);
* drag (``config.drag``), in free flight: the body x, y specific force = the rotor and
  body drag of Rᵀ v (``_drag``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cio_jax.errors import ConfigError
from cio_jax.ekf._drag import drag_update, wind_augment, wind_predict_cov, wind_propagate, wind_reset
from cio_jax.ekf._ins_model import (
    body_velocity, forward_axis_body, predict_cov, propagate_nominal, qconj, qlog, qmul, qrot, reset,
    transition_blocks,
)
from cio_jax.ekf._ins_types import (
    ETH, EV, I_ETH, I_EV, N_ERROR, N_NOMINAL, XBA, XBG, XQ, XV, InsConfig, InsInputs, InsOutputs, InsParams,
    InsState, check_ins_config,
)
from cio_jax.ekf._model import GRAVITY, bcast, mm_small, mT, mv_small, trailing_batch
from cio_jax.ekf import _filter
from cio_jax.ekf._filter import scan_episode_chunks
from cio_jax.ekf._update import empty_info, kalman_update


def make_ins(config: InsConfig = InsConfig()):
    """Build the strapdown INS for a static configuration.

    The stage never jits: ``step`` is pure, jit/vmap/scan-able, and runs on the
    episode-minor layout of ``run_ins_batch`` (trailing batch axes).

    Args:
        config: the static configuration.

    Returns:
        ``(init, step)``: ``init(x0, P0) -> InsState`` (x0 (16,), P0 (15, 15); the
        hold buffer starts at the at-rest IMU reading of x0: gyro b_g, specific
        force Rᵀ(0, 0, g) + b_a) and ``step(state, inputs, params) -> (state, InsOutputs)``.

    Raises:
        ConfigError: an invalid ``config``, or (from ``init``) states of the wrong size.
    """
    check_ins_config(config)

    @trailing_batch
    def init(x0, P0) -> InsState:
        x0 = jnp.asarray(x0)
        P0 = jnp.asarray(P0, x0.dtype)
        if x0.shape[:1] != (N_NOMINAL,) or P0.shape[:2] != (N_ERROR, N_ERROR):
            raise ConfigError(f"init: expected x0 ({N_NOMINAL},) [p, v, q, b_a, b_g] and P0 ({N_ERROR}, {N_ERROR}), "
                              f"got {x0.shape} and {P0.shape}")
        R = qrot(x0[XQ])
        f0 = R[2] * GRAVITY + x0[XBA]       # Rᵀ e_z g
        if config.drag == "wind":
            x0, P0 = wind_augment(x0, P0)
        return InsState(x0, P0, jnp.concatenate([x0[XBG], f0]))

    @trailing_batch
    def step(state: InsState, inp: InsInputs, params: InsParams):
        x, P, hold = state
        dtype = P.dtype
        nb = P.ndim - 2
        bshape = P.shape[2:]
        dt = jnp.asarray(inp.dt, dtype)

        # IMU: hold a masked (non-finite or saturated) 3-vector at its last good value
        gyro = jnp.asarray(inp.gyro, dtype)
        accel = jnp.asarray(inp.accel, dtype)
        g_ok = jnp.all(jnp.isfinite(gyro) & (jnp.abs(gyro) < params.gyro_limit), axis=0)
        a_ok = jnp.all(jnp.isfinite(accel) & (jnp.abs(accel) < params.accel_limit), axis=0)
        gyro = jnp.where(g_ok, gyro, hold[:3])
        accel = jnp.where(a_ok, accel, hold[3:])
        hold = jnp.concatenate([gyro, accel])

        # 1. propagate (dt = 0 at the first sample: F = I, Q = 0)
        blk = transition_blocks(x, gyro, accel, dt)
        var_a = params.accel_density**2 + jnp.where(a_ok, 0.0, params.held_accel_std**2 * dt)
        var_g = params.gyro_density**2 + jnp.where(g_ok, 0.0, params.held_gyro_std**2 * dt)
        # under a cond on "any episode's time advanced" (dt = 0: F = I, Q = 0): a fusion
        # boundary, so that P⁻ is computed once into a buffer instead of re-derived inside
        # each update that reads it (measured: the step with any update 15× slower
        # without it; docs/ekf.md, "Speed"); a select under vmap
        pc = predict_cov if config.drag != "wind" else (
            lambda *a: wind_predict_cov(*a, params.wind_rw**2))   # + the wind states (_drag)
        P = jax.lax.cond(jnp.any(dt > 0),
                         lambda P, blk, va, vg, vba, vbg, dt: pc(P, blk, va, vg, vba, vbg, dt),
                         lambda P, *_: P, P, blk, var_a, var_g, params.accel_bias_rw**2, params.gyro_bias_rw**2, dt)
        x = (propagate_nominal if config.drag != "wind" else wind_propagate)(x, gyro, accel, dt)
        zero_dx = jnp.zeros(P.shape[:1] + bshape, dtype)
        bad = jnp.zeros(bshape, bool)

        def update(x, P, y, H, R, mask, gate):
            starts = tuple(st for st, _ in H)

            def run(x, P, y, Ms, mask):
                dx, P, info = kalman_update(zero_dx, P, y, tuple(zip(starts, Ms)), R, mask, gate)
                # the injection and reset under a cond on "any episode accepted" (δx̂ = 0
                # otherwise, where the reset is the identity): a fusion boundary, and
                # skipped where nothing was accepted
                x, P = jax.lax.cond(jnp.any(info.accepted), reset if config.drag != "wind" else wind_reset,
                                    lambda x, P, dx: (x, P), x, P, dx)
                return x, P, info

            # the whole update under a cond on "any episode has this measurement" (no
            # episode: x, P unchanged and the empty UpdateInfo, exactly what the masked
            # update gives): most steps of the aid and the zero-velocity update skip it.
            # Under vmap both become selects with the same values (docs/ekf.md, "Speed").
            return jax.lax.cond(jnp.any(mask), run, lambda x, P, y, Ms, mask: (x, P, empty_info(dtype, bshape)),
                                x, P, y, tuple(M for _, M in H), mask)

        # 2. zero-velocity update (pre-mission rest only)
        info_z = None
        if config.zupt:
            zm = jnp.broadcast_to(jnp.asarray(inp.zupt, bool), (3,) + bshape)
            x, P, info_z = update(x, P, -x[XV], ((I_EV, None),), jnp.eye(3, dtype=dtype) * params.zupt_std**2,
                                  zm, params.gate_zupt)
            bad = bad | info_z.bad

        # 3. attitude aid
        info_aid = None
        if config.aid != "none":
            qa = jnp.asarray(inp.attitude, dtype)
            aok = jnp.all(jnp.isfinite(qa), axis=0)
            qa = jnp.where(aok, qa, x[XQ])
            r_w = qlog(qmul(qa, qconj(x[XQ])))          # ≈ R δθ (world-frame error)
            R = qrot(x[XQ])
            if config.aid == "tilt":
                y, Hm = r_w[:2], R[:2]
                Ra = jnp.eye(2, dtype=dtype) * params.aid_tilt_std**2
            else:
                y, Hm = r_w, R
                Ra = jnp.diag(jnp.stack([params.aid_tilt_std**2, params.aid_tilt_std**2, params.aid_yaw_std**2]))
            x, P, info_aid = update(x, P, y, ((I_ETH, Hm),), Ra, jnp.broadcast_to(aok, y.shape), params.gate_aid)
            bad = bad | info_aid.bad

        # 4. collision: 0 = N̂ᵀ Rᵀ v + ε
        if config.contact == "none":
            info_c = empty_info(dtype, bshape)
        else:
            N = jnp.asarray(inp.normal, dtype)
            nn = jnp.sum(N * N, axis=0)
            valid = jnp.asarray(inp.collision, bool) & jnp.all(jnp.isfinite(N), axis=0) & (nn > 1e-6)
            N = jnp.where(valid, N, bcast(jnp.array([1.0, 0.0, 0.0], dtype), nb))
            n_hat = N / jnp.sqrt(jnp.where(valid, nn, 1.0))
            vb, Hv, Hth = body_velocity(x)
            hv = mv_small(mT(Hv), n_hat)                 # (N̂ᵀ Rᵀ)ᵀ = R N̂
            hth = mv_small(mT(Hth), n_hat)
            mu = jnp.where(jnp.asarray(inp.rolling, bool), 0.0, params.normal_mean)   # the rebound: flying only
            y = (mu - jnp.sum(n_hat * vb, axis=0))[None]
            x, P, info_c = update(x, P, y, ((I_EV, hv[None]), (I_ETH, hth[None])),
                                  jnp.reshape(params.var_normal, (1, 1)), valid[None], params.gate_contact)
            bad = bad | info_c.bad

        # 5. wheel odometry: forward speed eᵀ Rᵀ v
        info_w = None
        if config.wheel:
            R = qrot(x[XQ])
            e = forward_axis_body(R)
            vb, Hv, Hth = body_velocity(x)
            z = jnp.asarray(inp.wheel, dtype)
            hv = mv_small(mT(Hv), e)
            hth = mv_small(mT(Hth), e)
            x, P, info_w = update(x, P, (z - jnp.sum(e * vb, axis=0))[None], ((I_EV, hv[None]), (I_ETH, hth[None])),
                                  jnp.reshape(params.var_wheel, (1, 1)), jnp.isfinite(z)[None], params.gate_wheel)
            bad = bad | info_w.bad

        # 6. ground: (e_yᵀ Rᵀ v, e_zᵀ v) = 0 while rolling
        info_gr = None
        if config.ground:
            vb, Hv, Hth = body_velocity(x)
            zero = jnp.zeros_like(vb[0])
            Mv = jnp.stack([Hv[1], jnp.stack([zero, zero, zero + 1.0])])      # (2, 3, *b)
            Mth = jnp.stack([Hth[1], jnp.stack([zero, zero, zero])])
            y = -jnp.stack([vb[1], x[XV][2]])
            roll_ok = jnp.broadcast_to(jnp.asarray(inp.rolling, bool), (2,) + bshape)
            x, P, info_gr = update(x, P, y, ((I_EV, Mv), (I_ETH, Mth)), params.R_ground, roll_ok, params.gate_ground)
            bad = bad | info_gr.bad

        # 7. rotor drag in free flight: body x, y specific force = drag(Rᵀ v) + b_a
        info_d = None
        if config.drag != "none":
            x, P, info_d = drag_update(update, x, P, accel, dt, inp, params, a_ok)
            bad = bad | info_d.bad

        vb, Hv, Hth = body_velocity(x)
        # cov(v_b) = [Rᵀ, [v_b]×] P[(v, θ)] [Rᵀ, [v_b]×]ᵀ
        J = jnp.concatenate([Hv, Hth], axis=1)                                # (3, 6, *b)
        Pvt = P[3:9, 3:9]
        Pvb = mm_small(mm_small(J[:, :3], Pvt[:3]) + mm_small(J[:, 3:], Pvt[3:]), mT(J))
        Pvb = 0.5 * (Pvb + mT(Pvb))
        R = qrot(x[XQ])
        Pth_w = mm_small(mm_small(R, P[ETH, ETH]), mT(R))
        tilt_std = jnp.sqrt(jnp.maximum(jnp.stack([Pth_w[0, 0], Pth_w[1, 1]]), 0.0))
        d = jnp.diagonal(P, axis1=0, axis2=1)
        ok = (jnp.all(jnp.isfinite(P), axis=(0, 1)) & jnp.all(d > 0, axis=-1) & jnp.all(jnp.isfinite(x), axis=0)
              & ~bad)
        out = InsOutputs(x=x, P=P if config.store_cov else None, v_body=vb, P_v_body=Pvb, P_v=P[EV, EV], tilt_std=tilt_std,
                         held=jnp.stack([~g_ok, ~a_ok]), contact=info_c, wheel=info_w, ground=info_gr, aid=info_aid,
                         zupt=info_z, ok=ok, drag=info_d)
        return InsState(x, P, hold), out

    return init, step


# --------------------------------------------------------------------------- runs

def run_ins(config: InsConfig, params: InsParams, inputs: InsInputs, x0, P0):
    """Scan the INS over one episode.

    Batch with ``jax.vmap(run_ins, in_axes=(None, None, 0, 0, 0))``; the config is
    static: wrap in ``functools.partial`` before ``jax.jit``.

    Args:
        config: the static configuration.
        params: the traced parameters.
        inputs: ``InsInputs`` with a leading time axis (T, ...).
        x0, P0: the nominal state (16,) and error covariance (15, 15).

    Returns:
        ``(final InsState, InsOutputs stacked over time)``.
    """
    init, step = make_ins(config)
    return jax.lax.scan(lambda s, u: step(s, u, params), init(x0, P0), inputs)


def run_ins_batch(config: InsConfig, params: InsParams, inputs: InsInputs, x0, P0):
    """E episodes at once on the episode-minor layout (as ``run_batch``).

    The same numbers as ``vmap(run_ins)`` (tested).  Not jitted; params shared.

    Args:
        config: the static configuration.
        params: the traced parameters (shared).
        inputs: ``InsInputs`` (E, T, ...).
        x0, P0: (E, 16) and (E, 15, 15).

    Returns:
        ``InsOutputs`` stacked (E, T, ...).

    Raises:
        ConfigError: shapes that are not (E, 16), (E, 15, 15) and (E, T, ...).
    """
    init, step = make_ins(config)
    x0 = jnp.asarray(x0)
    P0 = jnp.asarray(P0, x0.dtype)
    E = x0.shape[0]
    if x0.shape != (E, N_NOMINAL) or P0.shape != (E, N_ERROR, N_ERROR):
        raise ConfigError(f"run_ins_batch: expected x0 (E, {N_NOMINAL}) and P0 (E, {N_ERROR}, {N_ERROR}), "
                          f"got {x0.shape} and {P0.shape}")
    for name, arr in zip(InsInputs._fields, inputs):
        if arr is None:
            continue
        if jnp.shape(arr)[:1] != (E,) or jnp.ndim(arr) < 2:
            raise ConfigError(f"run_ins_batch: inputs.{name}: expected a leading (E={E}, T) axis pair, "
                              f"got shape {jnp.shape(arr)}")

    def run(x0, P0, inputs):
        _, out = jax.lax.scan(lambda s, u: step(s, u, params), init(x0, P0), inputs)
        return out

    return scan_episode_chunks(run, (x0, P0), inputs, InsInputs, _filter.EPISODE_CHUNK)
