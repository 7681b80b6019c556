"""The INS's rotor-drag measurement (cio_jax.ekf._drag; docs/ekf.md, "Rotor drag as a
velocity aid"): it reduces the velocity error of a synthetic free flight, its gate
rejects a collision-size spike, off it changes nothing, and its Jacobian matches
finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cio_jax.ekf as ins
from cio_jax import model
from cio_jax.ekf import _drag, _ins_model as insm
from cio_jax.errors import ConfigError
from cio_jax.sensors import SensorParams

FD_TOL = 1e-6        # analytic Jacobian rows vs central differences (float64, step 1e-6)
MU, C_BODY = 0.12, (0.05, 0.10)
ACCEL_STD, GYRO_STD = 0.02, 1e-3      # the synthetic IMU's white noise per sample (dt 0.01 s)
RUN = jax.jit(ins.run_ins_batch, static_argnums=0)


@pytest.fixture(scope="module")
def flight():
    """2 episodes × 12 s of constant-velocity free flight with drag, started with a
    0.5 m/s velocity error (the alignment's bias prior: 5 mm/s²)."""
    d = ins.simulate_drag_flight(jax.random.PRNGKey(3), 1200, 2, mu=MU, drag_body=C_BODY, v_ref=(1.5, -0.8, 0.0),
                                 accel_std=ACCEL_STD, gyro_std=GYRO_STD)
    E, T = d["time"].shape
    x0 = d["state"][:, 0].copy()
    x0[:, 3:6] += [0.5, -0.3, 0.0]
    P0 = np.broadcast_to(np.diag([1e-6] * 3 + [0.25] * 3 + [1e-6] * 3 + [0.005**2] * 3 + [1e-6] * 3),
                         (E, 15, 15)).copy()
    sp = SensorParams.default()._replace(accel_density=jnp.asarray(ACCEL_STD * 0.1),
                                         gyro_density=jnp.asarray(GYRO_STD * 0.1))
    return d, x0, P0, sp


def _run(flight, drag, accel=None, mu=MU, collision=None, **pkw):
    d, x0, P0, sp = flight
    E, T = d["time"].shape
    inp = ins.make_ins_inputs(d["time"], d["gyro"], d["accel"] if accel is None else accel,
                              drag_mu=np.full((E, T), mu), collision=collision)
    prm = ins.default_ins_params(sensor_params=sp, drag_body=C_BODY, **pkw)
    return RUN(ins.InsConfig(contact="none", zupt=False, drag=drag), prm, inp, x0, P0)


def _rmse(out, d, sl=slice(None)):
    e = np.asarray(out.v_body)[:, sl] - d["v_body"][:, sl]
    return float(np.sqrt(np.mean(np.sum(e**2, -1))))


def test_drag_update_reduces_the_velocity_error(flight):
    d = flight[0]
    none, drag = _run(flight, "none"), _run(flight, "still-air")
    r_none, r_drag = _rmse(none, d), _rmse(drag, d)
    # the unaided INS keeps its initial 0.58 m/s error; the drag update pulls it in
    assert r_none > 0.4
    assert r_drag < 0.35 * r_none, (r_drag, r_none)
    assert _rmse(drag, d, slice(-100, None)) < 0.1
    assert np.mean(np.asarray(drag.drag.accepted)) > 0.99
    assert np.all(np.asarray(drag.ok))


def test_gate_rejects_a_collision_size_spike(flight):
    d = flight[0]
    k = 800
    spiked = d["accel"].copy()
    spiked[:, k, 0] += 30.0            # a wall impact's ~3 g on body x, for one sample
    base, out = _run(flight, "still-air"), _run(flight, "still-air", accel=spiked)
    acc = np.asarray(out.drag.accepted)      # either axis accepted (y still is at k)
    assert acc[:, k - 1].all() and acc[:, k + 2].all()
    nis = np.asarray(out.drag.nis)           # x's NIS is far beyond the gate: rejected
    assert (nis[:, k] > ins.DRAG_GATE**2).all()
    # the spike still enters through the strapdown step (30 m/s² × 0.01 s = 0.3 m/s), but not
    # through the drag update: without the gate it would be fused as a 30 m/s² residual
    ungated = _run(flight, "still-air", accel=spiked, drag_gate=np.inf)
    assert np.asarray(ungated.drag.accepted)[:, k].all()
    dv = lambda o: np.abs(np.asarray(o.v_body)[:, k, 0] - np.asarray(base.v_body)[:, k, 0])  # noqa: E731
    assert (dv(out) < 0.5 * dv(ungated)).all(), (dv(out), dv(ungated))
    # and a flagged collision sample gets no drag update at all
    coll = np.zeros(d["time"].shape, bool)
    coll[:, k] = True
    flagged = _run(flight, "still-air", accel=spiked, collision=coll, drag_gate=np.inf)
    assert not np.asarray(flagged.drag.accepted)[:, k].any()


def test_drag_off_is_bit_identical(flight):
    d, x0, P0, sp = flight
    E, T = d["time"].shape
    plain = ins.make_ins_inputs(d["time"], d["gyro"], d["accel"])
    ref = RUN(ins.InsConfig(contact="none", zupt=False), ins.default_ins_params(sensor_params=sp), plain, x0, P0)
    # drag off, with a finite μ input and drag parameters set: nothing of it is read
    mu = np.random.default_rng(0).uniform(0.05, 0.2, (E, T))
    withmu = ins.make_ins_inputs(d["time"], d["gyro"], d["accel"], drag_mu=mu)
    prm = ins.default_ins_params(sensor_params=sp, drag_body=(0.3, 0.2), drag_mu_scale=1.7, drag_std=0.2)
    out = RUN(ins.InsConfig(contact="none", zupt=False), prm, withmu, x0, P0)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert out.drag is None
    # inputs without the field at all (InsInputs built by keyword elsewhere) run too
    nofield = plain._replace(drag_mu=None)
    out2 = RUN(ins.InsConfig(contact="none", zupt=False), prm, nofield, x0, P0)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("seed, wind, tilt", [(0, False, False), (1, False, False), (2, True, False),
                                              (3, False, True), (4, True, True)])
def test_drag_jacobian_matches_finite_differences(seed, wind, tilt):
    rng = np.random.default_rng(seed)
    q = np.asarray(ins.quat_from_rpy(rng.uniform(-0.5, 0.5, 3)))
    x = np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 2.0, 3), q, rng.normal(0, 0.05, 3),
                        rng.normal(0, 0.01, 3)] + ([rng.normal(0, 2.0, 2)] if wind else []))
    x = jnp.asarray(x)
    n = 17 if wind else 15
    mu, c = jnp.asarray(rng.uniform(0.05, 0.3)), jnp.asarray(rng.uniform(0.0, 0.2, 2))
    alpha = jnp.asarray(rng.uniform(-0.05, 0.05, 2)) if tilt else None     # a thrust axis off z
    fz = jnp.asarray(rng.uniform(8.0, 12.0))
    eps = 1e-6
    row = lambda xx, i: _drag.drag_row(xx, mu, c, i, alpha, fz)  # noqa: E731

    def plus(dx):   # x ⊕ δx, the wind additive
        xi = insm.inject(x[:16], jnp.asarray(dx[:15]))
        return jnp.concatenate([xi, x[16:] + dx[15:]]) if wind else xi

    for i in (0, 1):
        h0, hv, hth, hba, hw = row(x, i)
        assert (hw is None) == (not wind)
        H = np.concatenate([np.zeros(3), np.asarray(hv), np.asarray(hth), np.asarray(hba), np.zeros(3)]
                           + ([np.asarray(hw)] if wind else []))
        fd = np.zeros(n)
        for j in range(n):
            dx = np.zeros(n)
            dx[j] = eps
            fd[j] = (float(row(plus(dx), i)[0]) - float(row(plus(-dx), i)[0])) / (2 * eps)
        np.testing.assert_allclose(H, fd, atol=FD_TOL, rtol=0)
        # h itself: the model of cio_jax.model.drag for rotors along body z
        v_air = np.asarray(x[3:6]) - (np.r_[np.asarray(x[16:18]), 0.0] if wind else 0.0)
        vb = np.asarray(insm.qrot(x[6:10])).T @ v_air
        ref = -float(mu) * vb[i] - float(c[i]) * np.linalg.norm(vb) * vb[i] + float(x[10 + i])
        if tilt:          # the thrust's share through the tilted axis: α_i (f̃_z − b_a,z)
            ref += float(alpha[i]) * (float(fz) - float(x[12]))
        assert abs(float(h0) - ref) < 1e-12


def test_wind_states_take_a_steady_wind_still_air_does_not():
    """A steady 2.2 m/s wind: the still-air model reads it as a velocity error; the wind
    states estimate it (the INS's own velocity from a truth start with a known bias tells
    ground from air velocity here; with no velocity reference at all they only widen P)."""
    d = ins.simulate_drag_flight(jax.random.PRNGKey(4), 1500, 2, mu=MU, drag_body=C_BODY, v_change_s=4.0,
                                 v_max=3.0, wind=(2.0, -1.0), accel_std=ACCEL_STD, gyro_std=GYRO_STD)
    E, T = d["time"].shape
    P0 = np.broadcast_to(np.diag([1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [0.005**2] * 3 + [1e-6] * 3),
                         (E, 15, 15)).copy()
    inp = ins.make_ins_inputs(d["time"], d["gyro"], d["accel"], drag_mu=np.full((E, T), MU))
    prm = ins.default_ins_params(drag_body=C_BODY)
    still = RUN(ins.InsConfig(contact="none", zupt=False, drag="still-air"), prm, inp, d["state"][:, 0], P0)
    wind = RUN(ins.InsConfig(contact="none", zupt=False, drag="wind"), prm, inp, d["state"][:, 0], P0)
    assert np.asarray(wind.x).shape[-1] == 18 and np.all(np.asarray(wind.ok))
    np.testing.assert_allclose(np.asarray(wind.x)[:, -1, 16:], np.broadcast_to([2.0, -1.0], (E, 2)), atol=0.15)
    assert _rmse(wind, d) < 0.3 * _rmse(still, d), (_rmse(wind, d), _rmse(still, d))


def test_drag_mu_input_and_config_checks():
    vp = model.load("px4_450").params()
    free = np.array([[True, True, False]])
    mu = ins.drag_mu_input(vp, free)
    assert np.isnan(mu[0, 2]) and np.allclose(mu[0, :2], float(model.hover_mu(vp)))
    n_h = float(model.hover_speed(vp))
    n = np.full((1, 3, vp.rotor_axis.shape[0]), n_h)
    n[0, 1] = 0.1 * n_h                # rotors nearly stopped: on the ground, no update
    mu = ins.drag_mu_input(vp, np.ones((1, 3), bool), n)
    assert np.isclose(mu[0, 0], float(model.hover_mu(vp))) and np.isnan(mu[0, 1])
    with pytest.raises(ConfigError, match="InsConfig.drag"):
        ins.make_ins(ins.InsConfig(drag="wind?"))


TILT = (0.0, -0.026)     # the thrust axis 1.5° off the IMU's z, about body x


def test_thrust_axis_term_takes_the_tilt_and_zero_is_neutral(flight):
    d0, x0, P0, sp = flight
    d = ins.simulate_drag_flight(jax.random.PRNGKey(3), 1200, 2, mu=MU, drag_body=C_BODY, v_ref=(1.5, -0.8, 0.0),
                                 accel_std=ACCEL_STD, gyro_std=GYRO_STD, thrust_axis=TILT)
    # the tilt is in the data: beyond the drag of the true body velocity, body y reads TILT × f_z
    vb = d["v_body"]
    drag_y = -(MU + C_BODY[1] * np.linalg.norm(vb, axis=-1)) * vb[..., 1]
    extra = np.mean(d["accel"][..., 1] - drag_y) / np.mean(d["accel"][..., 2])
    assert abs(extra - TILT[1]) < 0.002, extra
    tflight = (d, x0, P0, sp)
    blind = _run(tflight, "still-air")                          # the drag model without the tilt
    known = _run(tflight, "still-air", drag_thrust_axis=TILT)
    r_blind, r_known = _rmse(blind, d), _rmse(known, d)
    # without the term the 0.26 m/s² is read as body-y velocity (0.85 m/s RMSE when written);
    # with it the drag aid is back to a few cm/s (0.050)
    assert r_blind > 0.5, r_blind
    assert r_known < 0.1 * r_blind and r_known < 0.1, (r_known, r_blind)
    # α = 0 given explicitly: the same numbers, bit for bit, as the measurement without the term
    ref = _run(flight, "still-air")
    zero = _run(flight, "still-air", drag_thrust_axis=(0.0, 0.0))
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(zero)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
