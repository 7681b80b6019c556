"""The measurement models the filter and robot_localization's node share: the
collision pseudo-measurement (paper eq. (14), (15) and the 1-D normal update of
docs/ekf.md), the wheel's forward axis and the gravity Jacobian of the coupled
accelerometer update."""

from __future__ import annotations

import jax.numpy as jnp

from cio_jax.ekf._model import GRAVITY, I_VEL, VEL, bcast, trailing_batch, trig_rp
from cio_jax.ekf._update import empty_info, kalman_update


@trailing_batch
def forward_axis(rpy):
    """Body-frame unit vector along level ground, perpendicular to the axle
    (body y): e ∝ e_y × (Rᵀ e_z) = (cos p cos r, 0, sin p).  Treated as known at the
    current estimate (its attitude derivative multiplies the velocity across the
    ground plane, ~0 while rolling)."""
    _, cr, sp, cp = trig_rp(rpy)
    ex = cp * cr
    nrm = jnp.sqrt(ex * ex + sp * sp)
    return jnp.stack([ex / nrm, jnp.zeros_like(ex), sp / nrm])


@trailing_batch
def gravity_body_jacobian(rpy):
    """∂(Rᵀg)/∂rpy for Rᵀg = g (sin p, −cos p sin r, −cos p cos r); rpy (3, *b)."""
    sr, cr, sp, cp = trig_rp(rpy)
    z = jnp.zeros_like(sr)
    return GRAVITY * jnp.stack([jnp.stack([z, cp, z]),
                                jnp.stack([-cp * cr, sp * sr, z]),
                                jnp.stack([cp * sr, sp * cr, z])])


def contact_update(config, x, P, inp, params, dtype, nb, bshape):
    """Step 5: the collision pseudo-measurement (``config.contact``)."""
    if config.contact == "none":
        info_c = empty_info(dtype, bshape)
    else:
        N = jnp.asarray(inp.normal, dtype)
        nn = jnp.sum(N * N, axis=0)
        valid = inp.collision & jnp.all(jnp.isfinite(N), axis=0) & (nn > 1e-6)
        N = jnp.where(valid, N, bcast(jnp.array([1.0, 0.0, 0.0], dtype), nb))
        nn = jnp.where(valid, nn, 1.0)
        v = x[VEL]
        if config.contact == "parallel":
            v_par = v - jnp.sum(v * N, axis=0) / nn * N        # eq. (14)
            x, P, info_c = kalman_update(
                x, P, v_par - v, ((I_VEL, None),), params.R_contact,
                jnp.broadcast_to(valid, (3,) + bshape), params.gate_contact)
        else:  # "normal": μ_n = N̂ᵀ v + ε, ε ~ N(0, σ_n²)
            n_hat = N / jnp.sqrt(nn)
            mu = 0.0 if params.normal_mean is None else params.normal_mean
            x, P, info_c = kalman_update(
                x, P, (mu - jnp.sum(n_hat * v, axis=0))[None], ((I_VEL, n_hat[None, :]),),
                jnp.reshape(params.var_normal, (1, 1)), valid[None], params.gate_contact)
    return x, P, info_c
