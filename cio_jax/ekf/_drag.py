"""The INS's rotor-drag measurement (``InsConfig(drag="still-air")``; docs/ekf.md,
"Rotor drag as a velocity aid").

In free flight a multirotor's thrust is along body z, so the accelerometer's body x
and y read only the aerodynamic forces (Leishman, Macdonald, Beard and McLain,
"Quadrotors and accelerometers: state estimation with an improved dynamic model",
IEEE Control Systems Magazine 34(1), 2014; PX4 EKF2's drag fusion, ``EKF2_DRAG_CTRL``,
``EKF2_MCOEF``, ``EKF2_BCOEF_X/Y``)::

    z_i = f̃_i = −μ v_b,i − c_i |v_b| v_b,i + b_a,i + ε,   i ∈ {x, y}

with v_b = Rᵀ(v − w) the air-relative body velocity (still air: w = 0), μ = k_r Σ|n_j| / m_t
the rotor-drag coefficient at this sample's rotor speeds (``inputs.drag_mu``, NaN = no
update; ``drag_mu_input``), c_i = ½ρ(C_d A)_i / m_t the body drag per unit mass
(``InsParams.drag_body``), both from the vehicle config (``cio_jax.model.drag``), and
``InsParams.drag_mu_scale`` a factor on μ (1; a study of a wrong μ scales it).
A thrust axis off the IMU's z axis (``InsParams.drag_thrust_axis`` = α, the vehicle's
``[drag] thrust_axis``: the axis's body x, y components per unit z) adds the thrust's
own share, ``+ α_i (f̃_z − b_a,z)`` (the thrust specific force, measured by the
accelerometer's z in free flight): it scales with the thrust and is absent at rest, so
the accelerometer bias learnt on the ground does not hold it.  None (the default) leaves
the term out: the measurement is then exactly the one without it.  The
rotors are taken along body z and the hub velocity as the CoM's (ω × r dropped:
|ω| |r| ≈ 0.1 m/s at 0.5 rad/s on a 0.2 m arm).

The error-state Jacobian, through v_b = Rᵀ v (δv_b = Rᵀ δv + [v_b]× δθ):

    ∂h_i/∂v_b = −μ e_i − c_i (|v_b| e_i + v_b,i v_b/|v_b|)
    H_v = (∂h_i/∂v_b) Rᵀ,   H_θ = (∂h_i/∂v_b) [v_b]×,   H_ba = e_iᵀ − α_i e_zᵀ

Two sequential scalar updates (x, then y, re-linearised), each whitened by its σ
(σ² = accel_density²/dt + ``var_drag``: the sample's white noise plus the model and
vibration residual) and gated at ``gate_drag`` sigmas (5: EKF2's
``EKF2_DRAG_GATE``).  Applied only in free flight: a finite ``drag_mu``, the
accelerometer sample not held, and neither ``zupt`` nor ``rolling`` nor ``collision``
at this sample (the pipeline also leaves out the samples in and near a detected
contact and, with rotor speeds in the log, those with the rotors below a third of hover).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cio_jax.ekf._ins_model import _F_row_blocks, _apply, predict_cov, propagate_nominal, qrot, reset, skew
from cio_jax.ekf._ins_types import I_EBA, I_ETH, I_EV, N_ERROR, N_NOMINAL, WIND_PRIOR_STD, XBA, XQ, XV
from cio_jax.ekf._model import bcast, mT, mv_small, trailing_batch
from cio_jax.ekf._update import UpdateInfo
from cio_jax.model import drag_mu, hover_mu, hover_speed

#: the rotors count as spinning (free flight possible) above this fraction of the hover speed
ROTOR_MIN_FRACTION = 1.0 / 3.0


@trailing_batch
def drag_prediction(vb, mu, c):
    """h(v_b) of the drag measurement and its Jacobian in v_b.

    Args:
        vb: (3, *b) air-relative body velocity [m/s].
        mu: (*b) rotor-drag coefficient [1/s].
        c: (2,) or (2, *b) body drag per unit mass on x, y [1/m].

    Returns:
        ``(h, J)``: h (2, *b) the predicted drag specific force on body x, y [m/s²]
        (without the bias), J (2, 3, *b) = ∂h/∂v_b.
    """
    speed = jnp.sqrt(jnp.sum(vb * vb, axis=0) + 1e-12)
    c = jnp.reshape(c, (2,) + (1,) * (vb.ndim - 1)) if jnp.ndim(c) == 1 else c
    eye = jnp.eye(3, dtype=vb.dtype)[:2]
    eye = jnp.reshape(eye, (2, 3) + (1,) * (vb.ndim - 1))
    h = -(mu + c * speed) * vb[:2]
    J = -(mu + c * speed)[:, None] * eye - (c * vb[:2])[:, None] * (vb / speed)[None]
    return h, J


@trailing_batch
def drag_row(x, mu, c, i: int, thrust_axis=None, fz=None):
    """h_i(x) = drag_i(Rᵀ(v − w)) + b_a,i [+ α_i (f̃_z − b_a,z)] and its error-state
    Jacobian rows (module doc).

    Args:
        x: (16, *b) the INS's nominal state, or (18, *b) with the wind (x, y, world) last.
        mu: (*b) rotor-drag coefficient [1/s].
        c: (2,) body drag per unit mass [1/m].
        i: 0 (body x) or 1 (body y).
        thrust_axis: (2,) α, the thrust axis's body x, y per unit z, or None (no term).
        fz: (*b) the sample's measured specific force on body z [m/s²] (with ``thrust_axis``).

    Returns:
        ``(h, H_v, H_θ, H_ba, H_w)``: h (*b) [m/s²], the three (3, *b) rows (δv, δθ, δb_a)
        and the wind's (2, *b) row (None without wind states).
    """
    R = qrot(x[XQ])
    v_air = x[XV]
    if x.shape[0] > N_NOMINAL:
        v_air = v_air - jnp.concatenate([x[N_NOMINAL:N_NOMINAL + 2], jnp.zeros_like(x[:1])])
    vb = mv_small(mT(R), v_air)
    h, J = drag_prediction(vb, mu, c)
    dh = J[i]                                           # (3, *b)
    hv = mv_small(R, dh)                                # (Rᵀ)ᵀ ∂h = R ∂h
    hth = mv_small(mT(skew(vb)), dh)                    # [v_b]×ᵀ ∂h
    hba = jnp.zeros_like(dh).at[i].set(1.0)
    hw = -hv[:2] if x.shape[0] > N_NOMINAL else None
    hi = h[i] + x[XBA][i]
    if thrust_axis is not None:                         # the thrust's share: α_i (f̃_z − b_a,z)
        a = jnp.asarray(thrust_axis, x.dtype)[i]
        hi = hi + a * (fz - x[XBA][2])
        hba = hba.at[2].set(-a)
    return hi, hv, hth, hba, hw


def drag_update(update, x, P, accel, dt, inp, params, a_ok):
    """The two scalar drag updates of one INS step (module doc).

    Args:
        update: the step's ``update(x, P, y, H, R, mask, gate)`` (masked, gated, with
            injection and reset).
        x, P: the state (16, *b) and covariance (15, 15, *b) after the other updates.
        accel: (3, *b) this sample's specific force (held where masked).
        dt: (*b) the step [s].
        inp: the step's ``InsInputs`` (``drag_mu``, ``zupt``, ``rolling``, ``collision``).
        params: ``InsParams`` (``drag_body``, ``drag_mu_scale``, ``var_drag``,
            ``gate_drag``, ``accel_density``, ``drag_thrust_axis``: None leaves its term out).
        a_ok: (*b) the accelerometer sample is good (not held).

    Returns:
        ``(x, P, UpdateInfo)``: the info summed over the two axes (nis, dof, logdet) and
        or-ed (accepted, bad).
    """
    dtype = P.dtype
    mu_in = jnp.asarray(inp.drag_mu, dtype)
    free = (jnp.isfinite(mu_in) & a_ok & (dt > 0) & ~jnp.asarray(inp.zupt, bool) & ~jnp.asarray(inp.rolling, bool)
            & ~jnp.asarray(inp.collision, bool))
    mu = jnp.where(free, mu_in, 0.0) * params.drag_mu_scale
    sigma = jnp.sqrt(params.accel_density**2 / jnp.where(dt > 0, dt, 1.0) + params.var_drag)
    c = jnp.asarray(params.drag_body, dtype)
    infos = []
    for i in (0, 1):
        h, hv, hth, hba, hw = drag_row(x, mu, c, i, params.drag_thrust_axis, accel[2])
        y = (accel[i] - h) / sigma
        H = ((I_EV, (hv / sigma)[None]), (I_ETH, (hth / sigma)[None]), (I_EBA, (hba / sigma)[None]))
        if hw is not None:
            H = H + ((N_ERROR, (hw / sigma)[None]),)
        x, P, info = update(x, P, y[None], H, jnp.ones((1, 1), dtype), free[None], params.gate_drag)
        infos.append(info)
    a, b = infos
    return x, P, UpdateInfo(nis=a.nis + b.nis, dof=a.dof + b.dof, accepted=a.accepted | b.accepted,
                            bad=a.bad | b.bad, logdet=a.logdet + b.logdet)


def drag_body_per_mass(vehicle_params):
    """c = ½ρ(C_d A) / m_t on body x, y [1/m] of a vehicle (``InsParams.drag_body``).

    Args:
        vehicle_params: ``VehicleParams``.

    Returns:
        (2,) numpy array.
    """
    return np.asarray(vehicle_params.drag_body, float)[:2] / float(vehicle_params.total_mass)


def drag_mu_input(vehicle_params, free, rotor_speed=None):
    """The per-sample μ input of the drag measurement (``make_ins_inputs(drag_mu=...)``).

    μ = k_r Σ|n_j| / m_t at the logged rotor speeds where they are finite (a sample with a
    rotor below ``ROTOR_MIN_FRACTION`` of the hover speed: no update, the vehicle may
    be on the ground), else at hover (``model.hover_mu``); NaN (no update) where ``free`` is
    False.

    Args:
        vehicle_params: ``VehicleParams`` (``drag_rotor``, the rotor model).
        free: (E, T) bool: free flight (the caller's rule).
        rotor_speed: (E, T, n_rotors) [rev/s] (NaN = not logged), or None.

    Returns:
        (E, T) float64 μ [1/s], NaN where no update.
    """
    free = np.asarray(free, bool)
    mu_h = float(hover_mu(vehicle_params))
    mu = np.full(free.shape, mu_h)
    if rotor_speed is not None:
        n = np.asarray(rotor_speed, float)
        ok = np.all(np.isfinite(n), axis=-1)
        mu_n = np.asarray(drag_mu(vehicle_params, np.where(ok[..., None], n, 0.0)), float)
        n_h = float(hover_speed(vehicle_params))
        spinning = np.all(np.abs(np.where(ok[..., None], n, 0.0)) >= ROTOR_MIN_FRACTION * n_h, axis=-1)
        if float(vehicle_params.drag_rotor) > 0:
            mu = np.where(ok, mu_n, mu)
            free = free & (spinning | ~ok)
    return np.where(free, mu, np.nan)


# --------------------------------------------------------------------------- wind states

@trailing_batch
def wind_augment(x0, P0):
    """The nominal state and covariance with the two wind states appended (0 ± ``WIND_PRIOR_STD``).

    Args:
        x0: (16, *b); P0: (15, 15, *b).

    Returns:
        ``(x0 (18, *b), P0 (17, 17, *b))``.
    """
    bshape = x0.shape[1:]
    x = jnp.concatenate([x0, jnp.zeros((2,) + bshape, x0.dtype)])
    z = jnp.zeros((N_ERROR, 2) + bshape, P0.dtype)
    Pw = bcast(jnp.eye(2, dtype=P0.dtype) * WIND_PRIOR_STD**2, len(bshape)) + jnp.zeros((2, 2) + bshape, P0.dtype)
    return x, jnp.concatenate([jnp.concatenate([P0, z], axis=1), jnp.concatenate([mT(z), Pw], axis=1)], axis=0)


@trailing_batch
def wind_propagate(x, gyro, accel, dt):
    """The nominal step of the 16 INS numbers; the wind (a random walk) is held."""
    return jnp.concatenate([propagate_nominal(x[:N_NOMINAL], gyro, accel, dt), x[N_NOMINAL:]])


@trailing_batch
def wind_predict_cov(P, blk, var_a, var_g, var_ba, var_bg, dt, var_w):
    """P⁻ of the 17 error states: the INS's 15 through ``predict_cov``, their cross
    covariance with the wind through F, and the wind's random walk (rate ``var_w``)."""
    P15 = predict_cov(P[:N_ERROR, :N_ERROR], blk, var_a, var_g, var_ba, var_bg, dt)
    C = P[:N_ERROR, N_ERROR:]                                          # (15, 2, *b)
    Fr = _F_row_blocks(blk)
    FC = jnp.concatenate([sum(_apply(M, C[3 * c:3 * c + 3]) for c, M in Fr[r]) for r in range(5)], axis=0)
    Pw = P[N_ERROR:, N_ERROR:] + bcast(jnp.eye(2, dtype=P.dtype), P.ndim - 2) * (var_w * dt)
    return jnp.concatenate([jnp.concatenate([P15, FC], axis=1), jnp.concatenate([mT(FC), Pw], axis=1)], axis=0)


@trailing_batch
def wind_reset(x, P, dx):
    """Inject δx̂ (the wind additively) and reset P (the wind's rows as identity)."""
    x16, P = reset(x[:N_NOMINAL], P, dx)
    return jnp.concatenate([x16, x[N_NOMINAL:] + dx[N_ERROR:]]), P
