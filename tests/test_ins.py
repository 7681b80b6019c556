"""The strapdown INS (cio_jax.ekf._ins, _ins_model) and its alignment (cio_jax.ekf._align):
Jacobians against jax.jacfwd, the reset, model-matched consistency, masking,
online = offline, gradients (docs/ekf.md, "The strapdown INS")."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cio_jax.ekf as ins
from cio_jax.ekf import _ins_model as insm, _ins_types as inst
from cio_jax.errors import ConfigError
from cio_jax.geometry import GRAVITY, quat_conj, quat_from_rpy, quat_mul, quat_to_axis_angle, quat_to_rot, rpy_from_quat
from cio_jax.metrics import chi2_bounds, fraction_inside

JAC_TOL = 1e-9      # analytic vs jacfwd Jacobians (float64, exact formulas)

#: one jitted batch runner for the module (config static): the tests that share a
#: configuration and input shapes share its compiled function
RUN = jax.jit(ins.run_ins_batch, static_argnums=0)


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
    F, ref, blk = _transition_and_jacfwd(x, gyro, accel, dt)
    np.testing.assert_allclose(F, ref, atol=JAC_TOL, rtol=0)
    # the noise inputs: an accelerometer / gyro input error n enters as −(bias error)
    for sl, G in ((inst.EBA, "Ga"), (inst.EBG, "Gg")):
        Gd = jnp.concatenate([b for b in blk[G]], axis=0) * dt
        np.testing.assert_allclose(Gd, -F[:3 * len(blk[G]), sl], atol=JAC_TOL)


@jax.jit
def _transition_and_jacfwd(x, gyro, accel, dt):
    """The analytic F (with its blocks) and jacfwd's, in one compiled call (faster than
    the op-by-op dispatch of an eager jacfwd)."""
    f0 = insm.propagate_nominal(x, gyro, accel, dt)
    ref = jax.jacfwd(lambda d: insm.difference(insm.propagate_nominal(insm.inject(x, d), gyro, accel, dt), f0))(
        jnp.zeros(15))
    blk = insm.transition_blocks(x, gyro, accel, dt)
    return insm.dense_F(blk, x.dtype), ref, blk


def _meas_case(seed):
    rng = np.random.default_rng(seed)
    x = _nominal(rng)
    n = rng.normal(0, 1, 3)
    return x, jnp.asarray(n / np.linalg.norm(n))


@pytest.mark.parametrize("seed", [0, 3])
def test_measurement_jacobians_match_jacfwd(seed):
    x, n_hat = _meas_case(seed)
    r = _measurement_jacobians(x, n_hat)
    # collision: h = N̂ᵀ Rᵀ v
    np.testing.assert_allclose(r["H_contact"], r["ref_contact"], atol=JAC_TOL)
    # ground: (e_yᵀ Rᵀ v, e_zᵀ v)
    np.testing.assert_allclose(r["H_ground"], r["ref_ground"], atol=JAC_TOL)
    # wheel: eᵀ Rᵀ v, e held at the estimate (documented approximation)
    np.testing.assert_allclose(r["H_wheel"], r["ref_wheel"], atol=JAC_TOL)
    # aid: world-frame attitude error Log(q_true ⊗ q⁻¹) = R δθ
    np.testing.assert_allclose(r["ref_aid"][:, inst.ETH], insm.qrot(x[inst.XQ]), atol=JAC_TOL)
    np.testing.assert_allclose(r["ref_aid"][:, :6], 0.0, atol=JAC_TOL)
    # zupt: h = v
    np.testing.assert_allclose(r["ref_zupt"][:, inst.EV], np.eye(3), atol=JAC_TOL)


@jax.jit
def _measurement_jacobians(x, n_hat):
    """The analytic measurement Jacobians and jacfwd's, in one compiled call."""
    z15 = jnp.zeros(15)

    def vb(xx):
        return insm.body_velocity(xx)[0]

    vb0, Hv, Hth = insm.body_velocity(x)
    r = {"ref_contact": jax.jacfwd(lambda d: jnp.dot(n_hat, vb(insm.inject(x, d))))(z15),
         "H_contact": jnp.zeros(15).at[inst.EV].set(Hv.T @ n_hat).at[inst.ETH].set(Hth.T @ n_hat),
         "ref_ground": jax.jacfwd(lambda d: jnp.stack([vb(insm.inject(x, d))[1], insm.inject(x, d)[5]]))(z15),
         "H_ground": jnp.zeros((2, 15)).at[0, inst.EV].set(Hv[1]).at[0, inst.ETH].set(Hth[1]).at[1, 5].set(1.0)}
    e = insm.forward_axis_body(insm.qrot(x[inst.XQ]))
    r["ref_wheel"] = jax.jacfwd(lambda d: jnp.dot(e, vb(insm.inject(x, d))))(z15)
    r["H_wheel"] = jnp.zeros(15).at[inst.EV].set(Hv.T @ e).at[inst.ETH].set(Hth.T @ e)
    qc = insm.qconj(x[inst.XQ])
    r["ref_aid"] = jax.jacfwd(lambda d: insm.qlog(insm.qmul(insm.inject(x, d)[inst.XQ], qc)))(z15)
    r["ref_zupt"] = jax.jacfwd(lambda d: insm.inject(x, d)[inst.XV])(z15)
    return r


def test_reset_and_its_jacobian():
    rng = np.random.default_rng(5)
    x = _nominal(rng)
    dx = jnp.asarray(rng.normal(0, 0.05, 15))
    # the new error after injecting dx: δθ' = Log(Exp(δθ̂)ᵀ Exp(δθ)); its Jacobian at δθ = δθ̂ is J_r(δθ̂)
    a = dx[inst.ETH]
    ref = jax.jacfwd(lambda e: insm.qlog(insm.qmul(insm.qconj(insm.qexp(a)), insm.qexp(a + e))))(jnp.zeros(3))
    np.testing.assert_allclose(insm.reset_jacobian(a), ref, atol=JAC_TOL)
    # first order: I − [δθ̂/2]× (Solà eq. 287)
    np.testing.assert_allclose(insm.reset_jacobian(a), np.eye(3) - 0.5 * np.asarray(insm.skew(a)), atol=np.sum(a**2))
    # reset: x ⊕ dx and P ← G P Gᵀ
    L = rng.normal(0, 0.1, (15, 15))
    P = jnp.asarray(L @ L.T + np.eye(15) * 1e-3)
    x2, P2 = insm.reset(x, P, dx)
    np.testing.assert_allclose(insm.difference(x2, x), dx, atol=1e-12)
    G = jnp.eye(15).at[inst.ETH, inst.ETH].set(insm.reset_jacobian(a))
    np.testing.assert_allclose(P2, G @ P @ G.T, atol=1e-12)
    # a zero correction leaves x and P bit for bit
    x3, P3 = insm.reset(x, P, jnp.zeros(15))
    np.testing.assert_array_equal(P3, P)
    np.testing.assert_allclose(x3, x, atol=1e-15)


# --------------------------------------------------------------------------- model-matched run

def _simulate_ins_model(key, E, T, dt, params, x0, P0, sigma_n, coll_every, aid_every, aid_std):
    """Episodes of the INS's own model: x_true ~ x0 ⊕ N(0, P0), true rates and world
    accelerations sinusoids, IMU = truth + biases (random walks) + white noise with
    the densities the filter assumes.  Every ``coll_every`` samples an impact: a
    random normal N̂ (independent of the state) and a velocity change over the
    sample that leaves N̂ᵀ v_b ~ N(0, σ_n²), seen by the accelerometer as the
    interval-mean specific force.  An attitude aid with world-frame noise aid_std."""
    L0 = jnp.linalg.cholesky(P0)
    ad, gd = params.accel_density, params.gyro_density
    arw, grw = params.accel_bias_rw, params.gyro_bias_rw
    g_w = jnp.array([0.0, 0.0, -GRAVITY])
    kk_all = np.arange(1, T)
    coll_t = jnp.asarray((kk_all % coll_every) == 3)

    def episode(k):
        ks = jax.random.split(k, 6)
        xt = insm.inject(x0, L0 @ jax.random.normal(ks[0], (15,)))
        amp_w = jax.random.uniform(ks[1], (3,), minval=0.3, maxval=1.0)
        amp_a = jax.random.uniform(ks[2], (3,), minval=0.5, maxval=2.0)
        ph = jax.random.uniform(ks[3], (6,), maxval=2 * np.pi)

        def body(xt, inp):
            kk, t, hit = inp
            k1, k2, k3, k4, k5, k6, k7 = jax.random.split(kk, 7)
            w = amp_w * jnp.sin(2.0 * t + ph[:3])
            a_w = amp_a * jnp.sin(1.3 * t + ph[3:])
            q_next = insm.qmul(xt[inst.XQ], insm.qexp(w * dt))
            R_next = insm.qrot(q_next / jnp.linalg.norm(q_next))
            n = jax.random.normal(k5, (3,))
            n = n / jnp.linalg.norm(n)
            eps = sigma_n * jax.random.normal(k6, ())
            v_free = xt[inst.XV] + a_w * dt
            dv = -(jnp.dot(n, R_next.T @ v_free) - eps) * (R_next @ n)
            a_w = a_w + jnp.where(hit, 1.0, 0.0) * dv / dt
            q_mid = insm.qmul(xt[inst.XQ], insm.qexp(0.5 * w * dt))
            f = insm.qrot(q_mid).T @ (a_w - g_w)
            gyro = w + xt[inst.XBG] + gd / jnp.sqrt(dt) * jax.random.normal(k1, (3,))
            accel = f + xt[inst.XBA] + ad / jnp.sqrt(dt) * jax.random.normal(k2, (3,))
            xn = insm.propagate_nominal(xt, w + xt[inst.XBG], f + xt[inst.XBA], jnp.asarray(dt))
            xn = xn.at[inst.XBA].add(arw * jnp.sqrt(dt) * jax.random.normal(k3, (3,)))
            xn = xn.at[inst.XBG].add(grw * jnp.sqrt(dt) * jax.random.normal(k4, (3,)))
            qa = insm.qmul(insm.qexp(aid_std * jax.random.normal(k7, (3,))), xn[inst.XQ])
            return xn, (xn, gyro, accel, n, qa)

        n_t = jnp.arange(1, T) * dt
        _, (xs, gy, ac, nn, qa) = jax.lax.scan(body, xt, (jax.random.split(ks[4], T - 1), n_t, coll_t))
        cat = lambda a0, a: jnp.concatenate([a0[None], a])  # noqa: E731
        return (cat(xt, xs), cat(jnp.zeros(3), gy), cat(jnp.array([0, 0, GRAVITY]) + xt[inst.XBA], ac),
                cat(jnp.array([1.0, 0, 0]), nn), cat(xt[inst.XQ], qa))

    xs, gy, ac, nn, qa = jax.vmap(episode)(jax.random.split(key, E))
    k = np.arange(T)
    coll = np.broadcast_to((k % coll_every == 3) & (k > 0), (E, T))
    aid = np.where(((k % aid_every == 0) & (k > 0))[None, :, None], np.asarray(qa), np.nan)
    return xs, gy, ac, nn, coll, aid


def test_model_matched_nees_inside_bounds():
    E, T, dt = 64, 200, 0.01
    sigma_n = 0.05
    # the model's impacts leave N̂ᵀv_b ~ N(0, σ_n²): no rebound mean
    params = ins.default_ins_params(normal_std=sigma_n, normal_mean=0.0, aid_tilt_std=0.01, aid_yaw_std=0.01)
    x0 = jnp.concatenate([jnp.zeros(3), jnp.array([1.0, 0.5, 0.0]), jnp.array([1.0, 0, 0, 0]), jnp.zeros(6)])
    P0 = jnp.diag(jnp.array([1e-4] * 3 + [1e-2] * 3 + [1e-5] * 3 + [1e-4] * 3 + [1e-6] * 3))
    xs, gy, ac, nn, coll, aid = _simulate_ins_model(jax.random.PRNGKey(7), E, T, dt, params, x0, P0, sigma_n,
                                                    coll_every=29, aid_every=10, aid_std=0.01)
    inputs = ins.make_ins_inputs(np.broadcast_to(np.arange(T) * dt, (E, T)), gy, ac, attitude=aid,
                                 collision=coll, normal=nn)
    cfg = ins.InsConfig(aid="tilt+heading", zupt=False, store_cov=True)
    out = RUN(cfg, params, inputs, jnp.broadcast_to(x0, (E, 16)), jnp.broadcast_to(P0, (E, 15, 15)))
    assert np.all(np.asarray(out.ok))
    assert np.asarray(out.contact.accepted).sum() == coll.sum()
    err = np.asarray(jax.vmap(jax.vmap(insm.difference))(xs, out.x))           # true ⊖ estimate
    P = np.asarray(out.P)
    nees = np.einsum("eti,etij,etj->et", err, np.linalg.inv(P), err)
    mean_t = nees.mean(0)
    lo, hi = chi2_bounds(15, E)
    assert fraction_inside(mean_t[1:], lo, hi) >= 0.85, (mean_t.min(), mean_t.max())
    assert 0.85 * 15 < mean_t.mean() < 1.15 * 15
    ev = err[..., inst.EV]
    nv = np.einsum("eti,etij,etj->et", ev, np.linalg.inv(P[..., inst.EV, inst.EV]), ev).mean(0)
    lo3, hi3 = chi2_bounds(3, E)
    assert fraction_inside(nv[1:], lo3, hi3) >= 0.85
    # the body-frame velocity covariance the evaluation scores with
    vb_true = np.einsum("etji,etj->eti", np.asarray(jax.vmap(jax.vmap(insm.qrot))(xs[..., inst.XQ])), xs[..., inst.XV])
    eb = vb_true - np.asarray(out.v_body)
    nb = np.einsum("eti,etij,etj->et", eb, np.linalg.inv(np.asarray(out.P_v_body)), eb).mean(0)
    assert fraction_inside(nb[1:], lo3, hi3) >= 0.85


# --------------------------------------------------------------------------- masking, online = offline, gradients

def _short_case(T=80, E=3, seed=0):
    """A short random case; the masking and online/offline tests use the same shapes
    (and ``CFG_ALL``), so they share ``RUN``'s compiled function."""
    rng = np.random.default_rng(seed)
    dt = 0.01
    t = np.broadcast_to(np.arange(T) * dt, (E, T)).copy()
    gyro = rng.normal(0, 0.3, (E, T, 3))
    accel = rng.normal(0, 1.0, (E, T, 3)) + [0, 0, GRAVITY]
    coll = np.zeros((E, T), bool)
    coll[:, 40::25] = True
    coll[:, 33] = True
    n = rng.normal(0, 1, (E, T, 3))
    rolling = np.zeros((E, T), bool)
    rolling[:, min(60, T - 10):] = True
    zupt = np.zeros((E, T), bool)
    zupt[:, :20] = True
    x0 = np.tile(np.concatenate([np.zeros(3), [0.3, 0.0, 0.0], [1.0, 0, 0, 0], np.zeros(6)]), (E, 1))
    P0 = np.tile(np.diag([1e-4] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-3] * 3 + [1e-5] * 3), (E, 1, 1))
    return t, gyro, accel, coll, n, rolling, zupt, jnp.asarray(x0), jnp.asarray(P0)


CFG_ALL = ins.InsConfig(contact="normal", ground=True, aid="tilt", zupt=True, store_cov=True)


def test_nan_and_saturated_imu_samples_are_held():
    t, gyro, accel, coll, n, rolling, zupt, x0, P0 = _short_case()
    params = ins.default_ins_params(accel_limit=30.0)
    bad = accel.copy()
    bad[0, 50] = [np.nan, 0.0, 0.0]        # a NaN component: the whole 3-vector held
    bad[1, 70, 2] = 35.0                   # saturated (≥ accel_limit)
    badg = gyro.copy()
    badg[2, 30, 1] = np.inf
    held = accel.copy()
    held[0, 50] = accel[0, 49]
    held[1, 70] = accel[1, 69]
    heldg = gyro.copy()
    heldg[2, 30] = gyro[2, 29]
    run = RUN
    mk = lambda g, a: ins.make_ins_inputs(t, g, a, collision=coll, normal=n, rolling=rolling, zupt=zupt)  # noqa: E731
    out_bad = run(CFG_ALL, params, mk(badg, bad), x0, P0)
    out_ref = run(CFG_ALL, params, mk(heldg, held), x0, P0)
    # the same mean through the held sample (until an update sees the larger P)
    for e, k in ((0, 51), (1, 70), (2, 31)):
        np.testing.assert_allclose(out_bad.x[e, :k], out_ref.x[e, :k], atol=1e-12)
    h = np.asarray(out_bad.held)
    assert h[0, 50, 1] and h[1, 70, 1] and h[2, 30, 0] and h.sum() == 3
    # the held sample's input uncertainty is added: P grows beyond the substituted run's
    assert np.trace(np.asarray(out_bad.P[0, 50])) > np.trace(np.asarray(out_ref.P[0, 50]))
    assert np.all(np.isfinite(np.asarray(out_bad.x))) and np.all(np.asarray(out_bad.ok))
    # a held sample with zero extra variance is exactly the substituted run
    p0 = params._replace(held_accel_std=jnp.asarray(0.0), held_gyro_std=jnp.asarray(0.0))
    np.testing.assert_allclose(run(CFG_ALL, p0, mk(badg, bad), x0, P0).x, run(CFG_ALL, p0, mk(heldg, held), x0, P0).x,
                               atol=1e-12)


def test_online_equals_offline_and_batch_equals_vmap():
    t, gyro, accel, coll, n, rolling, zupt, x0, P0 = _short_case()
    E, T = t.shape
    rng = np.random.default_rng(2)
    att = np.asarray(quat_from_rpy(rng.normal(0, 0.01, (E, T, 3))))
    att[:, 1::7] = np.nan
    params = ins.default_ins_params()
    inputs = ins.make_ins_inputs(t, gyro, accel, attitude=att, collision=coll, normal=n, rolling=rolling, zupt=zupt)
    init, step = ins.make_ins(CFG_ALL)
    jstep = jax.jit(step)
    batch = RUN(CFG_ALL, params, inputs, x0, P0)
    vm = jax.jit(jax.vmap(functools.partial(ins.run_ins, CFG_ALL), in_axes=(None, 0, 0, 0)))(params, inputs, x0, P0)[1]
    np.testing.assert_allclose(batch.x, vm.x, atol=1e-10)
    np.testing.assert_allclose(batch.P, vm.P, atol=1e-12)
    for e in range(1):
        s = init(x0[e], P0[e])
        for k in range(T):
            s, o = jstep(s, jax.tree_util.tree_map(lambda a: a[e, k], inputs), params)
            np.testing.assert_allclose(o.x, vm.x[e, k], atol=1e-12)
            np.testing.assert_allclose(o.P, vm.P[e, k], atol=1e-14)


def test_batch_in_episode_chunks_is_the_same_ins(monkeypatch):
    """Chunks of episodes (the last padded) give the one-scan numbers (to float64 rounding)."""
    import cio_jax.ekf._filter as filt
    t, gyro, accel, coll, n, rolling, zupt, x0, P0 = _short_case(T=60, E=5)
    inputs = ins.make_ins_inputs(t, gyro, accel, collision=coll, normal=n, rolling=rolling, zupt=zupt)
    cfg = ins.InsConfig(contact="normal", ground=True, zupt=True, store_cov=True)
    p = ins.default_ins_params()
    whole = jax.jit(lambda u, a, b: ins.run_ins_batch(cfg, p, u, a, b))(inputs, x0, P0)
    monkeypatch.setattr(filt, "EPISODE_CHUNK", 2)
    chunked = jax.jit(lambda u, a, b: ins.run_ins_batch(cfg, p, u, a, b))(inputs, x0, P0)
    assert chunked.x.shape == whole.x.shape
    for a, b in zip(jax.tree_util.tree_leaves(chunked), jax.tree_util.tree_leaves(whole)):
        if a.dtype == bool:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_gradients_through_a_short_run_are_finite():
    t, gyro, accel, coll, n, rolling, zupt, x0, P0 = _short_case(T=45, E=2)
    inputs = ins.make_ins_inputs(t, gyro, accel, collision=coll, normal=n, zupt=zupt)
    cfg = ins.InsConfig(contact="normal", zupt=True)

    def loss(var_normal, accel_density):
        p = ins.default_ins_params()._replace(var_normal=var_normal, accel_density=accel_density)
        out = ins.run_ins_batch(cfg, p, inputs, x0, P0)
        return jnp.mean(out.v_body ** 2) + jnp.mean(jnp.diagonal(out.P_v_body, axis1=-2, axis2=-1))

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.asarray(0.49), jnp.asarray(2e-3))
    assert all(np.isfinite(float(v)) and float(v) != 0.0 for v in g)


def test_bad_config_and_shapes_name_the_field():
    with pytest.raises(ConfigError, match="InsConfig.aid"):
        ins.make_ins(ins.InsConfig(aid="every"))
    with pytest.raises(ConfigError, match="InsConfig.contact"):
        ins.make_ins(ins.InsConfig(contact="parallel"))
    init, _ = ins.make_ins()
    with pytest.raises(ConfigError, match="x0"):
        init(jnp.zeros(15), jnp.eye(15))
    with pytest.raises(ConfigError, match="gyro"):
        ins.make_ins_inputs(np.zeros((2, 5)), np.zeros((2, 5, 2)), np.zeros((2, 5, 3)))


def test_decimate_aid():
    t = np.broadcast_to(np.arange(250) * 0.01, (2, 250))
    att = np.ones((2, 250, 4))
    d = ins.decimate_aid(att, t, 1.0)
    assert np.isfinite(d[0, :, 0]).sum() == 3 and np.isfinite(d[0, [0, 100, 200], 0]).all()
    assert np.isfinite(ins.decimate_aid(att, t, np.inf)).all()
    assert not np.isfinite(ins.decimate_aid(att, t, 0.0)).any()


# --------------------------------------------------------------------------- alignment

def _imu_log(E, T, dt, rpy, b_a, b_g, rest_s, seed=0, moving_from_start=False):
    """Stationary IMU data at attitude rpy (E, 3) with biases and the default
    densities for rest_s, then a rotation about body x at 0.5 rad/s."""
    rng = np.random.default_rng(seed)
    ad, gd = 2.0e-3, 1.7e-4
    R = np.asarray(quat_to_rot(quat_from_rpy(rpy)))
    f = np.einsum("eji,j->ei", R, [0, 0, GRAVITY])
    t = np.broadcast_to(np.arange(T) * dt, (E, T)).copy()
    accel = f[:, None] + b_a[:, None] + rng.normal(0, ad / np.sqrt(dt), (E, T, 3))
    gyro = b_g[:, None] + rng.normal(0, gd / np.sqrt(dt), (E, T, 3))
    k1 = 0 if moving_from_start else int(rest_s / dt)
    gyro[:, k1:, 0] += 0.5
    accel[:, k1:, 1] += 1.0 * np.sin(np.arange(T - k1) * dt * 3.0)
    return t, accel, gyro


def test_alignment_at_rest_recovers_tilt_and_gyro_bias():
    E, T, dt = 3, 600, 0.01
    rng = np.random.default_rng(1)
    rpy = np.column_stack([rng.uniform(-0.3, 0.3, (E, 2)), rng.uniform(-3, 3, E)])
    b_a = rng.normal(0, 0.03, (E, 3))
    b_g = rng.normal(0, 2e-3, (E, 3))
    t, accel, gyro = _imu_log(E, T, dt, rpy, b_a, b_g, rest_s=3.0)
    al = ins.align(t, accel, gyro, heading=rpy[:, 2])
    assert al.at_rest.all() and al.message == ""
    rest_s = (al.rest_end - al.rest_start) * dt
    assert np.all(rest_s > 2.0) and np.all(al.rest_end * dt <= 3.0)    # never into the motion
    assert not al.rest[:, int(3.0 / dt):].any()
    # gyro bias to 4σ of the mean (σ = density/√T_rest)
    sig_g = 1.7e-4 / np.sqrt(rest_s)
    assert np.all(np.abs(al.x0[:, 13:16] - b_g) < 4 * sig_g[:, None])
    # tilt: the error is the inseparable part M b_a (M = [û]×/g), to the mean's noise
    q_true = quat_from_rpy(rpy)
    err = np.asarray(quat_to_axis_angle(quat_mul(quat_conj(q_true), al.x0[:, 6:10])))   # q_hat = q_true Exp(err)
    u = np.einsum("eji,j->ei", np.asarray(quat_to_rot(q_true)), [0, 0, 1.0])
    pred = np.cross(u, b_a) / GRAVITY            # the true δθ (q_true = q_hat Exp(δθ)) is −err
    TILT_TOL = 4 * 2.0e-3 / np.sqrt(2.0) / GRAVITY + 1e-5
    np.testing.assert_allclose(-err, pred, atol=TILT_TOL)
    assert np.max(np.abs(err)) < 0.01
    # the vertical accelerometer bias is observed; P0 is PD and holds the tilt–bias correlation
    np.testing.assert_allclose(np.sum(al.x0[:, 10:13] * u, -1), np.sum(b_a * u, -1), atol=4 * 2e-3 / np.sqrt(2.0))
    for e in range(E):
        assert np.all(np.linalg.eigvalsh(al.P0[e]) > 0)
        u_hat = np.asarray(quat_to_rot(al.x0[e, 6:10]))[2]        # R̂ᵀ e_z
        M = np.cross(u_hat, np.eye(3)).T / GRAVITY                  # [û]× / g  (column j: û × e_j)
        np.testing.assert_allclose(al.P0[e, 6:9, 9:12], M @ al.P0[e, 9:12, 9:12], atol=2e-8)
    # the robot_localization family's start from the same alignment
    x0, P0 = ins.ekf_initial_state(al, gyro[:, 0], accel[:, 0], bias=True)
    assert x0.shape == (E, 21) and P0.shape == (E, 21, 21)
    np.testing.assert_allclose(x0[:, 3:5], rpy[:, :2], atol=0.01)


def test_alignment_of_a_log_that_starts_in_motion():
    E, T, dt = 2, 300, 0.01
    rpy = np.array([[0.1, -0.05, 0.3], [0.0, 0.2, -1.0]])
    t, accel, gyro = _imu_log(E, T, dt, rpy, np.zeros((E, 3)), np.full((E, 3), 1e-3), rest_s=0.0,
                              moving_from_start=True)
    al = ins.align(t, accel, gyro)
    assert not al.at_rest.any() and not al.rest.any()
    assert al.message.startswith("alignment: 2 of 2 episodes start in motion")
    assert "\n" not in al.message
    np.testing.assert_array_equal(al.x0[:, 13:16], 0.0)          # no gyro bias estimate
    assert al.heading == "none"
    # levelled only: roll and pitch from the mean specific force of the first level_s
    rp = np.asarray(rpy_from_quat(al.x0[:, 6:10]))[:, :2]
    assert np.max(np.abs(rp[:, 1] - rpy[:, 1])) < 0.02
    assert np.all(np.sqrt(al.P0[:, 3, 3]) == ins.AlignConfig().motion_vel_std)


def test_alignment_back_propagates_over_a_settle():
    """A rest that begins after the first sample: x0 refers to sample 0 (the
    strapdown step inverted over the settle)."""
    E, T, dt = 1, 500, 0.01
    t = np.arange(T)[None] * dt
    # truth: a constant rate 0.3 rad/s about x for 0.5 s (the settle), then still
    k_set = 50
    rate = np.zeros((1, T, 3))
    rate[0, 1:k_set + 1, 0] = 0.3
    q = [np.array([1.0, 0, 0, 0])]
    for k in range(1, T):
        q.append(np.asarray(quat_mul(q[-1], np.asarray(insm.qexp(jnp.asarray(rate[0, k] * dt))))))
    q = np.stack(q)[None]
    f = np.einsum("etji,j->eti", np.asarray(quat_to_rot(q)), [0, 0, GRAVITY])
    al = ins.align(t, f, rate, settings=ins.AlignConfig(margin_s=0.0))
    assert al.rest_start[0] > k_set - 1 and al.at_rest[0]
    err = np.asarray(quat_to_axis_angle(quat_mul(quat_conj(q[:, 0]), al.x0[:, 6:10])))
    assert np.max(np.abs(err)) < 2e-3, err        # without back-propagation: 0.15 rad
