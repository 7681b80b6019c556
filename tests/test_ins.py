"""The strapdown INS (cio_jax.ekf._ins) and its alignment (cio_jax.ekf._align):
Jacobians against jax.jacfwd, the reset, model-matched consistency, masking,
online = offline, gradients (docs/ekf.md, "The strapdown INS")."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.ekf import _ins as ins
from cio_jax.geometry import GRAVITY, quat_from_rpy

JAC_TOL = 1e-9      # analytic vs jacfwd Jacobians (float64, exact formulas)


def _nominal(rng, speed=1.5):
    q = quat_from_rpy(rng.uniform(-0.6, 0.6, 3))
    return jnp.asarray(np.concatenate([rng.normal(0, 1, 3), rng.normal(0, speed, 3), q,
                                       rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3)]))


@pytest.mark.parametrize("seed", [0, 1])
def test_transition_jacobian_matches_jacfwd(seed):
    rng = np.random.default_rng(seed)
    x = _nominal(rng)
    gyro = jnp.asarray(rng.normal(0, 2.0, 3))          # large rates: J_r(Δθ) matters
    accel = jnp.asarray(rng.normal(0, 5.0, 3) + [0, 0, GRAVITY])
    dt = jnp.asarray(0.02)
    f0 = ins.propagate_nominal(x, gyro, accel, dt)
    ref = jax.jacfwd(lambda d: ins.difference(ins.propagate_nominal(ins.inject(x, d), gyro, accel, dt), f0))(
        jnp.zeros(15))
    F = ins.dense_F(ins.transition_blocks(x, gyro, accel, dt), x.dtype)
    np.testing.assert_allclose(F, ref, atol=JAC_TOL, rtol=0)
    # the noise inputs: an accelerometer / gyro input error n enters as −(bias error)
    for sl, G in ((ins.EBA, "Ga"), (ins.EBG, "Gg")):
        blocks = ins.transition_blocks(x, gyro, accel, dt)[G]
        Gd = jnp.concatenate([b for b in blocks], axis=0) * dt
        np.testing.assert_allclose(Gd, -F[:3 * len(blocks), sl], atol=JAC_TOL)


def _meas_case(seed):
    rng = np.random.default_rng(seed)
    x = _nominal(rng)
    n = rng.normal(0, 1, 3)
    return x, jnp.asarray(n / np.linalg.norm(n))


@pytest.mark.parametrize("seed", [0, 3])
def test_measurement_jacobians_match_jacfwd(seed):
    x, n_hat = _meas_case(seed)
    z15 = jnp.zeros(15)

    def vb(xx):
        return ins.body_velocity(xx)[0]

    vb0, Hv, Hth = ins.body_velocity(x)
    # collision: h = N̂ᵀ Rᵀ v
    ref = jax.jacfwd(lambda d: jnp.dot(n_hat, vb(ins.inject(x, d))))(z15)
    H = jnp.zeros(15).at[ins.EV].set(Hv.T @ n_hat).at[ins.ETH].set(Hth.T @ n_hat)
    np.testing.assert_allclose(H, ref, atol=JAC_TOL)
    # ground: (e_yᵀ Rᵀ v, e_zᵀ v)
    ref = jax.jacfwd(lambda d: jnp.stack([vb(ins.inject(x, d))[1], ins.inject(x, d)[5]]))(z15)
    Hg = jnp.zeros((2, 15)).at[0, ins.EV].set(Hv[1]).at[0, ins.ETH].set(Hth[1]).at[1, 5].set(1.0)
    np.testing.assert_allclose(Hg, ref, atol=JAC_TOL)
    # wheel: eᵀ Rᵀ v, e held at the estimate (documented approximation)
    e = ins._forward_axis_body(ins.qrot(x[ins.XQ]))
    ref = jax.jacfwd(lambda d: jnp.dot(e, vb(ins.inject(x, d))))(z15)
    Hw = jnp.zeros(15).at[ins.EV].set(Hv.T @ e).at[ins.ETH].set(Hth.T @ e)
    np.testing.assert_allclose(Hw, ref, atol=JAC_TOL)
    # aid: world-frame attitude error Log(q_true ⊗ q⁻¹) = R δθ
    qc = ins.qconj(x[ins.XQ])
    ref = jax.jacfwd(lambda d: ins.qlog(ins.qmul(ins.inject(x, d)[ins.XQ], qc)))(z15)
    np.testing.assert_allclose(ref[:, ins.ETH], ins.qrot(x[ins.XQ]), atol=JAC_TOL)
    np.testing.assert_allclose(ref[:, :6], 0.0, atol=JAC_TOL)
    # zupt: h = v
    ref = jax.jacfwd(lambda d: ins.inject(x, d)[ins.XV])(z15)
    np.testing.assert_allclose(ref[:, ins.EV], np.eye(3), atol=JAC_TOL)


def test_reset_and_its_jacobian():
    rng = np.random.default_rng(5)
    x = _nominal(rng)
    dx = jnp.asarray(rng.normal(0, 0.05, 15))
    # the new error after injecting dx: δθ' = Log(Exp(δθ̂)ᵀ Exp(δθ)); its Jacobian at δθ = δθ̂ is J_r(δθ̂)
    a = dx[ins.ETH]
    ref = jax.jacfwd(lambda e: ins.qlog(ins.qmul(ins.qconj(ins.qexp(a)), ins.qexp(a + e))))(jnp.zeros(3))
    np.testing.assert_allclose(ins.reset_jacobian(a), ref, atol=JAC_TOL)
    # first order: I − [δθ̂/2]× (Solà eq. 287)
    np.testing.assert_allclose(ins.reset_jacobian(a), np.eye(3) - 0.5 * np.asarray(ins.skew(a)), atol=np.sum(a**2))
    # reset: x ⊕ dx and P ← G P Gᵀ
    L = rng.normal(0, 0.1, (15, 15))
    P = jnp.asarray(L @ L.T + np.eye(15) * 1e-3)
    x2, P2 = ins.reset(x, P, dx)
    np.testing.assert_allclose(ins.difference(x2, x), dx, atol=1e-12)
    G = jnp.eye(15).at[ins.ETH, ins.ETH].set(ins.reset_jacobian(a))
    np.testing.assert_allclose(P2, G @ P @ G.T, atol=1e-12)
    # a zero correction leaves x and P bit for bit
    x3, P3 = ins.reset(x, P, jnp.zeros(15))
    np.testing.assert_array_equal(P3, P)
    np.testing.assert_allclose(x3, x, atol=1e-15)
