"""The CIO EKF: model, updates, references, consistency, robustness."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.ekf import (
    EkfConfig, EkfInputs, default_params, kalman_update, make_ekf, make_inputs,
    predict_cov, ros_default_Q, rpy_from_quat, run_batch, run_filter, simulate_bouncing,
    simulate_model, transition, transition_jacobian, wrap_angle, quat_from_rpy, gravity_body,
)
from cio_jax.pipeline import events_from_truth
from cio_jax.errors import ConfigError
from cio_jax.metrics import chi2_bounds, fraction_inside, nees

# named tolerances
TOL_F64 = 1e-10        # float64 algebraic identities
TOL_KF = 1e-9          # EKF vs closed-form KF, float64, over a run
TOL_JAC = 1e-12
TOL_LAYOUT = 1e-11     # run_batch (episode-minor) vs vmap(run_filter): same arithmetic, fusion may reorder

run_batch_jit = jax.jit(run_batch, static_argnums=0)


def _rand_state(rng, scale=0.5):
    x = rng.normal(size=15) * scale
    x[4] = np.clip(x[4], -1.2, 1.2)
    return jnp.asarray(x)


def _rand_spd(rng, n=15):
    A = rng.normal(size=(n, 2 * n))
    return jnp.asarray(A @ A.T / (2 * n) + 0.1 * np.eye(n))


# --------------------------------------------------------------------------- model

def test_jacobian_is_the_derivative_of_the_transfer_function():
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = _rand_state(rng)
        for dt in (0.0, 0.01, 0.2):
            F = transition_jacobian(x, dt)
            Fa = jax.jacfwd(lambda s: transition(s, dt))(x)
            np.testing.assert_allclose(F, Fa, atol=TOL_JAC)


def test_transfer_function_matches_robot_localization_entries():
    """A few entries written out as in robot_localization's Ekf::predict."""
    rng = np.random.default_rng(1)
    x = np.asarray(_rand_state(rng))
    dt = 0.05
    r, p, y = x[3:6]
    sr, cr, sp, cp, sy, cy = np.sin(r), np.cos(r), np.sin(p), np.cos(p), np.sin(y), np.cos(y)
    F = np.asarray(transition_jacobian(jnp.asarray(x), dt))
    assert F[0, 7] == pytest.approx((cy * sp * sr - sy * cr) * dt)
    assert F[1, 8] == pytest.approx((sy * sp * cr - cy * sr) * dt)
    assert F[2, 12] == pytest.approx(0.5 * -sp * dt * dt)
    assert F[3, 10] == pytest.approx(sr * sp / cp * dt)
    assert F[5, 11] == pytest.approx(cr / cp * dt)
    assert F[6, 12] == pytest.approx(dt)
    # Jacobian-only entries: dFR_dP and dFx_dR
    vp, vy = x[10], x[11]
    assert F[3, 4] == pytest.approx((sr * vp + cr * vy) / cp**2 * dt)
    yc, zc = cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr
    dfx_dr = (yc * x[7] + zc * x[8]) * dt + (yc * x[13] + zc * x[14]) * 0.5 * dt * dt
    assert F[0, 3] == pytest.approx(dfx_dr)


def test_structured_predict_equals_dense():
    rng = np.random.default_rng(2)
    x, P = _rand_state(rng), _rand_spd(rng)
    Q = ros_default_Q()
    F = transition_jacobian(x, 0.03)
    np.testing.assert_allclose(predict_cov(P, x, 0.03, Q), F @ P @ F.T + 0.03 * Q, atol=TOL_F64)


def test_ros_default_q():
    np.testing.assert_array_equal(np.diag(ros_default_Q()),
                                  [0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04,
                                   0.01, 0.01, 0.02, 0.01, 0.01, 0.015])


def test_quaternion_and_gravity_helpers():
    rpy = jnp.array([0.3, -0.4, 2.5])
    np.testing.assert_allclose(rpy_from_quat(quat_from_rpy(rpy)), rpy, atol=1e-12)
    # hover: specific force +g on z, linear acceleration zero
    np.testing.assert_allclose(jnp.array([0.0, 0.0, 9.81]) + gravity_body(jnp.zeros(3)), 0.0, atol=1e-15)
    np.testing.assert_allclose(wrap_angle(jnp.array([np.pi + 0.1, -np.pi - 0.1])), [-np.pi + 0.1, np.pi - 0.1])


# --------------------------------------------------------------------------- updates

def _dense_joseph(x, P, y, H, R):
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    A = np.eye(P.shape[0]) - K @ H
    return x + K @ y, A @ P @ A.T + K @ R @ K.T


@pytest.mark.parametrize("kind", ["selection", "normal", "coupled"])
def test_update_equals_dense_joseph(kind):
    rng = np.random.default_rng(3)
    x, P = _rand_state(rng), _rand_spd(rng)
    if kind == "selection":
        Hb = ((6, None),)
        H = np.zeros((3, 15)); H[:, 6:9] = np.eye(3)
        m = 3
    elif kind == "normal":
        n = rng.normal(size=3); n /= np.linalg.norm(n)
        Hb = ((6, jnp.asarray(n[None, :])),)
        H = np.zeros((1, 15)); H[0, 6:9] = n
        m = 1
    else:
        G = rng.normal(size=(3, 3))
        Hb = ((3, jnp.asarray(G)), (12, None))
        H = np.zeros((3, 15)); H[:, 3:6] = G; H[:, 12:15] = np.eye(3)
        m = 3
    R = np.asarray(_rand_spd(rng, m)) * 0.1
    y = rng.normal(size=m)
    xn, Pn, info = kalman_update(x, P, jnp.asarray(y), Hb, jnp.asarray(R), jnp.ones(m, bool), jnp.inf)
    xr, Pr = _dense_joseph(np.asarray(x), np.asarray(P), y, H, R)
    np.testing.assert_allclose(xn, xr, atol=TOL_F64)
    np.testing.assert_allclose(Pn, Pr, atol=TOL_F64)
    assert bool(info.accepted) and int(info.dof) == m
    S = H @ np.asarray(P) @ H.T + R
    assert float(info.nis) == pytest.approx(y @ np.linalg.solve(S, y))
    np.testing.assert_allclose(Pn, Pn.T, rtol=0, atol=1e-15)


def test_masked_component_equals_smaller_update():
    """A NaN component is skipped exactly like robot_localization drops it."""
    rng = np.random.default_rng(4)
    x, P = _rand_state(rng), _rand_spd(rng)
    R = np.diag([0.1, 0.2, 0.3])
    y = np.array([0.3, np.nan, -0.2])
    xn, Pn, info = kalman_update(x, P, jnp.asarray(y), ((9, None),), jnp.asarray(R), jnp.ones(3, bool), jnp.inf)
    H = np.zeros((2, 15)); H[0, 9] = 1; H[1, 11] = 1
    xr, Pr = _dense_joseph(np.asarray(x), np.asarray(P), y[[0, 2]], H, R[np.ix_([0, 2], [0, 2])])
    np.testing.assert_allclose(xn, xr, atol=TOL_F64)
    np.testing.assert_allclose(Pn, Pr, atol=TOL_F64)
    assert int(info.dof) == 2


def test_fully_masked_and_gated_updates_are_exact_no_ops():
    rng = np.random.default_rng(5)
    x, P = _rand_state(rng), _rand_spd(rng)
    R = jnp.eye(3) * 0.01
    xn, Pn, info = kalman_update(x, P, jnp.ones(3), ((6, None),), R, jnp.zeros(3, bool), jnp.inf)
    np.testing.assert_array_equal(xn, x)
    np.testing.assert_array_equal(Pn, P)
    assert not bool(info.accepted)
    # an outlier beyond 3 sigma is rejected, a small innovation accepted
    big = jnp.full(3, 100.0)
    xg, Pg, ig = kalman_update(x, P, big, ((6, None),), R, jnp.ones(3, bool), 3.0)
    np.testing.assert_array_equal(xg, x)
    np.testing.assert_array_equal(Pg, P)
    assert not bool(ig.accepted) and float(ig.nis) > 9.0
    _, _, ia = kalman_update(x, P, jnp.full(3, 0.01), ((6, None),), R, jnp.ones(3, bool), 3.0)
    assert bool(ia.accepted)


def test_attitude_innovation_is_wrapped():
    init, step = make_ekf(EkfConfig(contact="none", use_attitude=True))
    x0 = jnp.zeros(15).at[5].set(3.1)
    state = init(x0, jnp.eye(15) * 0.01)
    q = quat_from_rpy(jnp.array([0.0, 0.0, -3.1]))
    inp = EkfInputs(dt=jnp.asarray(0.0), gyro=jnp.zeros(3), accel=jnp.array([0.0, 0.0, 9.81]),
                    attitude=q, collision=jnp.asarray(False), normal=jnp.zeros(3))
    state, out = step(state, inp, default_params())
    yaw = float(state.x[5])
    # moved towards +pi (through the wrap), not back across zero
    assert abs(yaw) > 3.1 and -np.pi <= yaw < np.pi
    assert float(out.attitude.nis) < 1.0


# --------------------------------------------------------------------------- references

def _linear_kf(x0, P0, Fl, Ql, zs, Hs, Rs):
    x, P, xs, Ps = x0, P0, [], []
    for z, H, R in zip(zs, Hs, Rs):
        x, P = Fl @ x, Fl @ P @ Fl.T + Ql
        for zi, Hi, Ri in zip(z, H, R):
            if zi is None:
                continue
            x, P = _dense_joseph(x, P, zi - Hi @ x, Hi, Ri)
        xs.append(x); Ps.append(P)
    return np.array(xs), np.array(Ps)


@pytest.mark.parametrize("contact", ["normal", "parallel"])
def test_ekf_equals_closed_form_kalman_filter_on_linear_model(contact):
    """Level attitude, zero rates and no attitude/rate uncertainty: the 15-state
    model reduces to the linear constant-acceleration model in (p, v, a)."""
    rng = np.random.default_rng(6)
    T, dt = 60, 0.02
    q9 = np.array([0.05, 0.05, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.015])
    Qd = np.zeros(15); Qd[[0, 1, 2, 6, 7, 8, 12, 13, 14]] = q9
    params = default_params(Q=np.diag(Qd), accel_std=0.2, contact_std=0.1, normal_std=0.05)
    I3 = np.eye(3)
    Fl = np.block([[I3, I3 * dt, I3 * dt * dt / 2], [0 * I3, I3, I3 * dt], [0 * I3, 0 * I3, I3]])
    Ql = np.diag(q9) * dt
    accel = rng.normal(size=(T, 3)) + np.array([0, 0, 9.81])
    coll = rng.random(T) < 0.2
    normals = rng.normal(size=(T, 3))
    time = np.arange(T) * dt
    inputs = make_inputs(time, np.zeros((T, 3)), accel, collision=coll, normal=normals)
    x0 = np.zeros(15); x0[6:9] = [0.5, -0.2, 0.1]
    P0 = np.zeros((15, 15)); P0[np.ix_([0, 1, 2, 6, 7, 8, 12, 13, 14], [0, 1, 2, 6, 7, 8, 12, 13, 14])] = np.eye(9) * 0.01
    P0[np.diag_indices(15)] += 0.0
    _, out = jax.jit(partial(run_filter, EkfConfig(contact=contact)))(params, inputs, jnp.asarray(x0), jnp.asarray(P0))
    # the reference: 9-state linear KF with the same measurement sequence
    sel = [0, 1, 2, 6, 7, 8, 12, 13, 14]
    xl, Pl = np.asarray(x0)[sel], P0[np.ix_(sel, sel)]
    Ha = np.zeros((3, 9)); Ha[:, 6:9] = I3
    Ra = np.asarray(params.R_accel)
    xs, Ps = [], []
    for k in range(T):
        if k > 0:
            xl, Pl = Fl @ xl, Fl @ Pl @ Fl.T + Ql
        xl, Pl = _dense_joseph(xl, Pl, accel[k] - np.array([0, 0, 9.81]) - Ha @ xl, Ha, Ra)
        if coll[k]:
            n = normals[k]
            v = xl[3:6]
            if contact == "normal":
                nh = n / np.linalg.norm(n)
                Hn = np.zeros((1, 9)); Hn[0, 3:6] = nh
                xl, Pl = _dense_joseph(xl, Pl, np.array([-(nh @ v)]), Hn, np.array([[float(params.var_normal)]]))
            else:
                vpar = v - (v @ n) / (n @ n) * n
                Hv = np.zeros((3, 9)); Hv[:, 3:6] = I3
                xl, Pl = _dense_joseph(xl, Pl, vpar - v, Hv, np.asarray(params.R_contact))
        xs.append(xl); Ps.append(Pl)
    np.testing.assert_allclose(np.asarray(out.x)[:, sel], np.array(xs), atol=TOL_KF)
    np.testing.assert_allclose(np.asarray(out.P)[:, sel][:, :, sel], np.array(Ps), atol=TOL_KF)
    assert int(np.asarray(out.contact.accepted).sum()) == int(coll.sum())


def test_optional_cross_check_with_dynamax():
    """Against dynamax's EKF on the same linear-measurement model: gravity removed
    with the AHRS attitude (data, not state), so the sequential 3-D updates equal
    dynamax's joint 6-D update.  The attitude update is gated out (gate 0)."""
    dmx = pytest.importorskip("dynamax.nonlinear_gaussian_ssm")
    T, dt = 40, 0.01
    Q = ros_default_Q()
    x0, P0 = jnp.zeros(15), jnp.eye(15) * 1e-3
    d = simulate_model(jax.random.PRNGKey(0), T, 1, dt=dt, Q=Q, x0=x0, P0=P0)
    params = default_params()._replace(gate_attitude=jnp.asarray(0.0))
    inputs = make_inputs(d["time"][0], d["gyro"][0], d["accel"][0], d["attitude"][0])
    _, ours = run_filter(EkfConfig(contact="none", use_attitude=True), params, inputs, x0, P0)
    assert not bool(jnp.any(ours.attitude.accepted))
    a_lin = inputs.accel + gravity_body(rpy_from_quat(inputs.attitude))
    R = jnp.zeros((6, 6)).at[:3, :3].set(params.R_gyro).at[3:, 3:].set(params.R_accel)
    p = dmx.ParamsNLGSSM(initial_mean=x0, initial_covariance=P0,
                         dynamics_function=lambda z: transition(z, dt), dynamics_covariance=dt * Q,
                         emission_function=lambda z: z[9:15], emission_covariance=R)
    theirs = dmx.extended_kalman_filter(p, jnp.concatenate([inputs.gyro, a_lin], -1))
    # dynamax's psd_solve adds 1e-9 to the diagonal of S (S ~ 1e-3 here): ~1e-6 relative
    TOL_DMX = dict(rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ours.x, theirs.filtered_means, **TOL_DMX)
    np.testing.assert_allclose(ours.P, theirs.filtered_covariances, **TOL_DMX)


# --------------------------------------------------------------------------- CIO

def _bounce_inputs(n_eps, T, mode="flying", key=0, **kw):
    d = simulate_bouncing(jax.random.PRNGKey(key), T, n_eps, mode=mode, **kw)
    c, n = events_from_truth(np.asarray(d["in_collision"]), np.asarray(d["normal"]), "after")
    inputs = make_inputs(d["time"], d["gyro"], d["accel"], collision=c, normal=n)
    x0 = d["state"][:, 0]
    P0 = jnp.broadcast_to(jnp.eye(15) * 1e-4, (n_eps, 15, 15))
    return d, inputs, x0, P0


# normal_std: the billiard impacts are inelastic and the truth flags exact, so N̂ᵀv after an
# impact is ~0: the model-matched σ_n (the library default, 0.7, is measured for detector events)
BOUNCE_PARAMS = dict(gyro_std=0.005, accel_std=0.05, accel_limit=40.0, normal_std=0.05)


@pytest.fixture(scope="module")
def bounce():
    """3 flying + 3 rolling billiard episodes (10 s) and the IMU-only run on them."""
    parts = [_bounce_inputs(3, 1000, mode=m, key=1, accel_bias_std=0.05) for m in ("flying", "rolling")]
    cat = lambda *xs: jnp.concatenate(xs)  # noqa: E731
    d = {k: cat(parts[0][0][k], parts[1][0][k]) for k in ("velocity", "mode")}
    inputs = jax.tree_util.tree_map(cat, parts[0][1], parts[1][1])
    x0, P0 = cat(parts[0][2], parts[1][2]), cat(parts[0][3], parts[1][3])
    params = default_params(**BOUNCE_PARAMS)
    imu = run_batch_jit(EkfConfig(contact="none"), params, inputs, x0, P0)
    return d, inputs, x0, P0, params, imu


@pytest.mark.parametrize("contact", ["parallel", "normal"])
def test_without_collisions_cio_equals_imu_only(bounce, contact):
    d, inputs, x0, P0, params, imu = bounce
    quiet = inputs._replace(collision=jnp.zeros_like(inputs.collision),
                            normal=jnp.asarray(np.random.default_rng(0).normal(size=inputs.normal.shape)))
    a = run_batch_jit(EkfConfig(contact=contact), params, quiet, x0, P0)
    np.testing.assert_array_equal(a.x, imu.x)
    np.testing.assert_array_equal(a.P, imu.P)
    assert not bool(jnp.any(a.contact.accepted))


@pytest.mark.parametrize("contact", ["parallel", "normal"])
def test_cio_lowers_velocity_error_after_collisions(bounce, contact):
    d, inputs, x0, P0, params, imu = bounce
    cio = run_batch_jit(EkfConfig(contact=contact), params, inputs, x0, P0)
    applied = np.asarray(cio.contact.accepted)
    after = np.zeros_like(applied)
    for k in range(100):  # 1 s after each update
        after[:, k:] |= applied[:, : applied.shape[1] - k]
    v = np.asarray(d["velocity"])
    sq = lambda out: np.sum((np.asarray(out.x)[..., 6:9] - v) ** 2, -1)  # noqa: E731
    for mode in (0, 1):  # flying, rolling
        sel = after & (np.asarray(d["mode"]) == mode)
        assert applied[np.asarray(d["mode"])[:, 0] == mode].sum() >= 3
        e_cio, e_imu = np.sqrt(sq(cio)[sel].mean()), np.sqrt(sq(imu)[sel].mean())
        assert e_cio < 0.8 * e_imu, (mode, e_cio, e_imu)
    assert bool(jnp.all(cio.ok)) and bool(jnp.all(imu.ok))


@pytest.mark.parametrize("config", [
    EkfConfig(contact="parallel"),
    EkfConfig(contact="normal", use_attitude=True),
    EkfConfig(contact="none", gravity_coupling=True),
], ids=["parallel", "normal+ahrs", "imu-coupled"])
def test_run_batch_equals_vmapped_per_episode_filter(config):
    """The episode-minor batch path is the per-episode filter, element for element
    (including NaN/saturated samples, gates and collision updates)."""
    d, inputs, x0, P0 = _bounce_inputs(4, 300, mode="flying", key=3)
    q = np.asarray(d["attitude"]).copy()
    q[:, ::7] = np.nan                              # AHRS dropouts
    g = np.asarray(inputs.gyro).copy()
    g[1, 50:60, 0] = np.nan                         # gyro NaN
    inputs = inputs._replace(attitude=jnp.asarray(q), gyro=jnp.asarray(g))
    params = default_params(gyro_std=0.005, accel_std=0.05, accel_limit=40.0, gate=6.0)
    ref = jax.jit(jax.vmap(lambda u, a, b: run_filter(config, params, u, a, b)[1]))(inputs, x0, P0)
    out = run_batch_jit(config, params, inputs, x0, P0)
    assert out.x.shape == ref.x.shape == (4, 300, 15) and out.P.shape == (4, 300, 15, 15)
    np.testing.assert_allclose(out.x, ref.x, rtol=0, atol=TOL_LAYOUT)
    np.testing.assert_allclose(out.P, ref.P, rtol=0, atol=TOL_LAYOUT)
    for name in ("gyro", "accel", "attitude", "contact"):
        a, b = getattr(out, name), getattr(ref, name)
        np.testing.assert_array_equal(a.accepted, b.accepted)
        np.testing.assert_allclose(a.nis, b.nis, rtol=1e-8, atol=TOL_LAYOUT)
    np.testing.assert_array_equal(out.ok, ref.ok)
    assert int(jnp.sum(out.contact.accepted)) > 0 or config.contact == "none"


def test_run_batch_in_episode_chunks_is_the_same_filter(monkeypatch):
    """Chunks of episodes run one after the other (the last padded): the same
    numbers as one scan over the whole batch (episodes are independent; XLA's loops
    over a different batch size may round differently: float64 rounding)."""
    import cio_jax.ekf._filter as filt
    d, inputs, x0, P0 = _bounce_inputs(7, 300, mode="flying", key=3)
    config = EkfConfig(contact="normal", gravity_coupling=True)
    params = default_params(gyro_std=0.005, accel_std=0.05, gate=6.0)
    whole = jax.jit(lambda u, a, b: run_batch(config, params, u, a, b))(inputs, x0, P0)
    monkeypatch.setattr(filt, "EPISODE_CHUNK", 3)            # 3 chunks, 2 padded episodes
    chunked = jax.jit(lambda u, a, b: run_batch(config, params, u, a, b))(inputs, x0, P0)
    assert chunked.x.shape == whole.x.shape == (7, 300, 15)
    for a, b in zip(jax.tree_util.tree_leaves(chunked), jax.tree_util.tree_leaves(whole)):
        if a.dtype == bool:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=TOL_LAYOUT)
    assert int(jnp.sum(whole.contact.accepted)) > 0


#: float32 against float64, the same-model filter on model-matched data over 300
#: steps: velocities, rates and accelerations (m/s, rad/s, m/s²; position and
#: attitude integrate the rounding)
TOL_F32_VS_F64 = 2e-4


def test_float32_batch_stays_close_to_float64():
    E, T = 8, 300
    Q = ros_default_Q()
    x0, P0 = jnp.zeros(15), jnp.eye(15) * 1e-4
    d = jax.jit(partial(simulate_model, n_steps=T, n_episodes=E, dt=0.01, Q=Q, x0=x0, P0=P0))(jax.random.PRNGKey(1))
    cfg = EkfConfig(contact="none", gravity_coupling=True, store_cov=False)
    out = {}
    for dtype in (jnp.float32, jnp.float64):
        inputs = make_inputs(d["time"], d["gyro"], d["accel"], dtype=dtype)
        out[dtype] = run_batch_jit(cfg, default_params(dtype), inputs, jnp.broadcast_to(x0.astype(dtype), (E, 15)),
                                   jnp.broadcast_to(P0.astype(dtype), (E, 15, 15))).x
    err = np.abs(np.asarray(out[jnp.float32], np.float64) - np.asarray(out[jnp.float64]))[..., 6:15]
    assert out[jnp.float32].dtype == jnp.float32
    assert 0 < float(err.max()) < TOL_F32_VS_F64


def test_run_batch_rejects_misshapen_inputs():
    d, inputs, x0, P0 = _bounce_inputs(2, 20, key=4)
    with pytest.raises(ConfigError, match="x0"):
        run_batch(EkfConfig(), default_params(), inputs, x0[:, :14], P0)
    with pytest.raises(ConfigError, match="inputs.gyro"):
        run_batch(EkfConfig(), default_params(), inputs._replace(gyro=inputs.gyro[:1]), x0, P0)


def test_collision_updates_are_zero_information_without_events_inside_jit():
    """Invalid normals (zero, NaN) with the flag set are also skipped."""
    init, step = make_ekf(EkfConfig(contact="parallel"))
    s = init(jnp.zeros(15).at[6].set(1.0), jnp.eye(15) * 0.1)
    params = default_params()
    base = EkfInputs(dt=jnp.asarray(0.01), gyro=jnp.zeros(3), accel=jnp.array([0.0, 0.0, 9.81]),
                     attitude=jnp.full(4, jnp.nan), collision=jnp.asarray(True), normal=jnp.zeros(3))
    for n in (jnp.zeros(3), jnp.array([jnp.nan, 0.0, 1.0])):
        _, out = jax.jit(step)(s, base._replace(normal=n), params)
        assert not bool(out.contact.accepted) and bool(out.ok)
    _, out = jax.jit(step)(s, base._replace(normal=jnp.array([-1.0, 0.0, 0.0])), params)
    assert bool(out.contact.accepted)
    assert abs(float(out.x[6])) < 0.5  # normal velocity pulled towards zero


# --------------------------------------------------------------------------- consistency

def test_nees_inside_bounds_on_model_matched_simulation():
    E, T = 20, 200
    Q = ros_default_Q()
    x0, P0 = jnp.zeros(15), jnp.eye(15) * 1e-4
    d = jax.jit(partial(simulate_model, n_steps=T, n_episodes=E, dt=0.01, Q=Q, x0=x0, P0=P0))(jax.random.PRNGKey(0))
    inputs = make_inputs(d["time"], d["gyro"], d["accel"], d["attitude"])
    cfg = EkfConfig(contact="none", gravity_coupling=True)
    out = run_batch_jit(cfg, default_params(), inputs, jnp.broadcast_to(x0, (E, 15)), jnp.broadcast_to(P0, (E, 15, 15)))
    e = np.array(out.x - d["state"])
    e[..., 3:6] = np.asarray(wrap_angle(jnp.asarray(e[..., 3:6])))
    anees = np.asarray(nees(jnp.asarray(e), out.P)).mean(0)
    lo, hi = chi2_bounds(15, E)
    assert fraction_inside(anees, lo, hi) >= 0.9
    assert lo < anees.mean() < hi
    # NIS of the gyro and accelerometer updates too (3 dof each)
    lo3, hi3 = chi2_bounds(3, E)
    for info in (out.gyro, out.accel):
        assert fraction_inside(np.asarray(info.nis).mean(0), lo3, hi3) >= 0.85


# --------------------------------------------------------------------------- robustness, gradients

def test_long_run_covariance_spd_with_nan_and_saturated_samples():
    """float32 (the harder case; float64 runs everywhere else)."""
    dtype = jnp.float32
    E, T = 2, 3000
    d = simulate_bouncing(jax.random.PRNGKey(2), T, E, mode="flying", dtype=jnp.float64)
    accel = np.array(d["accel"])
    gyro = np.array(d["gyro"])
    rng = np.random.default_rng(0)
    bad_nan = rng.random((E, T)) < 0.01
    bad_sat = rng.random((E, T)) < 0.01
    accel[bad_nan, 1] = np.nan
    gyro[bad_nan, 2] = np.inf
    accel[bad_sat, 0] = 200.0
    c, n = events_from_truth(np.asarray(d["in_collision"]), np.asarray(d["normal"]), "after")
    inputs = make_inputs(d["time"], gyro, accel, collision=c, normal=n, dtype=dtype)
    params = default_params(dtype, accel_limit=150.0)
    x0 = jnp.asarray(d["state"][:, 0], dtype)
    P0 = jnp.broadcast_to(jnp.eye(15, dtype=dtype) * 1e-4, (E, 15, 15))
    out = run_batch_jit(EkfConfig(contact="parallel"), params, inputs, x0, P0)
    assert out.x.dtype == dtype and out.P.dtype == dtype
    assert bool(jnp.all(out.ok))
    P = np.asarray(out.P, np.float64)
    # symmetric up to rounding (the compiler may contract a*b + c*d into an FMA);
    # the prediction re-symmetrises exactly every step
    scale = np.sqrt(np.abs(np.diagonal(P, axis1=-2, axis2=-1)))
    asym = np.abs(P - np.swapaxes(P, -1, -2)) / (scale[..., :, None] * scale[..., None, :])
    assert asym.max() < 1e-5
    assert np.linalg.eigvalsh(P[:, ::50]).min() > 0
    acc_used = np.asarray(out.accel.accepted)
    dof = np.asarray(out.accel.dof)
    assert not acc_used[bad_sat & ~bad_nan].any()        # saturated: whole vector skipped
    assert (dof[bad_nan & ~bad_sat] == 2).all()           # NaN: that component skipped
    assert (np.asarray(out.gyro.dof)[bad_nan] == 2).all()
    assert np.all(np.isfinite(np.asarray(out.x)))


def test_gradients_wrt_Q_R_and_contact_noise_are_finite():
    d, inputs, x0, P0 = _bounce_inputs(1, 60, key=3)
    v = d["velocity"]
    # force two collision updates (normal along body x)
    coll = np.zeros((1, 60), bool)
    coll[0, [20, 40]] = True
    nrm = np.zeros((1, 60, 3))
    nrm[..., 0] = 1.0
    inputs = inputs._replace(collision=jnp.asarray(coll), normal=jnp.asarray(nrm))
    base = default_params()

    def loss(logs):
        q, ra, rc = logs
        p = base._replace(Q=jnp.diag(jnp.diag(base.Q) * jnp.exp(q)), R_accel=base.R_accel * jnp.exp(ra),
                          R_contact=jnp.diag(jnp.diag(base.R_contact) * jnp.exp(rc)))
        out = run_batch(EkfConfig(contact="parallel", store_cov=False), p, inputs, x0, P0)
        return jnp.mean((out.x[..., 6:9] - v) ** 2)

    g = jax.jit(jax.grad(loss))((jnp.zeros(15), jnp.zeros(()), jnp.zeros(3)))
    for leaf in g:
        assert bool(jnp.all(jnp.isfinite(leaf)))
        assert float(jnp.max(jnp.abs(leaf))) > 0.0


def test_second_call_does_not_recompile(bounce):
    d, inputs, x0, P0, params, imu = bounce
    cfg = EkfConfig(contact="normal")
    run_batch_jit(cfg, params, inputs, x0, P0)
    n = run_batch_jit._cache_size()
    other = default_params(accel_std=0.3, contact_std=0.2, gate=3.0, accel_limit=20.0)
    run_batch_jit(cfg, other, inputs, x0, P0).x.block_until_ready()
    assert run_batch_jit._cache_size() == n


def test_config_validation():
    with pytest.raises(ConfigError, match="EkfConfig.contact"):
        make_ekf(EkfConfig(contact="bogus"))
    init, _ = make_ekf(EkfConfig())
    with pytest.raises(ConfigError, match="x0"):
        init(jnp.zeros(14), jnp.eye(15))
    with pytest.raises(ConfigError, match="gyro"):
        make_inputs(np.arange(5.0), np.zeros((4, 3)), np.zeros((5, 3)))
