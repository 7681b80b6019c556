"""Rigid-body kinematics, bias states, honest collision
updates, wheel odometry and the rolling ground constraint; end to end on simulator logs."""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.ekf import (
    EkfConfig, default_params, imu_only, make_inputs, predict_cov, run_batch, run_filter, transition,
    transition_jacobian,
)
from cio_jax.pipeline import evaluate_log, evaluation_config, initial_state
from cio_jax.ekf import N_STATE_BIAS, normal_velocity_stats, wheel_speed, wheel_speed_std
from cio_jax.ekf._model import cross
from cio_jax.errors import ConfigError
from cio_jax import model
from cio_jax.sensors import SensorConfig
from cio_jax.sim import Scenario, SimConfig, simulate

TOL_JAC = 1e-12
TOL_F64 = 1e-10
# explicit Euler at dt = 1 ms over 1 s against RK4 at 0.1 ms: first-order error
# ~ dt·T·|ω|²|v|/2 ≈ 1e-3 for the values below
TOL_EULER = 3e-3
TOL_DEAD_RECKONING = 0.05   # m/s: rigid EKF vs world-frame integration, same IMU and true attitude

run_batch_jit = jax.jit(run_batch, static_argnums=0)


def _rand(rng, n):
    x = rng.normal(size=n) * 0.5
    x[4] = np.clip(x[4], -1.2, 1.2)
    return jnp.asarray(x)


@pytest.mark.parametrize("n", [15, 21])
@pytest.mark.parametrize("motion", ["ros", "rigid"])
def test_jacobian_and_structured_predict(motion, n):
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = _rand(rng, n)
        for dt in (0.0, 0.01, 0.2):
            F = transition_jacobian(x, dt, motion)
            np.testing.assert_allclose(F, jax.jacfwd(lambda s: transition(s, dt, motion))(x), atol=TOL_JAC)
        A = rng.normal(size=(n, 2 * n))
        P = jnp.asarray(A @ A.T / (2 * n) + 0.1 * np.eye(n))
        Q = jnp.asarray(np.diag(rng.uniform(0.01, 0.1, n)))
        F = transition_jacobian(x, 0.03, motion)
        np.testing.assert_allclose(predict_cov(P, x, 0.03, Q, motion), F @ P @ F.T + 0.03 * Q, atol=TOL_F64)


def test_ros_is_the_default_and_unchanged():
    """motion="ros" is the library default (robot_localization parity: the parity tests
    in test_ekf.py run it) and has no ω×v term; bias rows are carried unchanged."""
    assert EkfConfig().motion == "ros"
    x = _rand(np.random.default_rng(4), 21)
    xr = transition(x, 0.05)
    np.testing.assert_array_equal(xr, transition(x, 0.05, "ros"))
    np.testing.assert_allclose(xr[6:9], x[6:9] + x[12:15] * 0.05, atol=1e-15)
    np.testing.assert_array_equal(xr[15:], x[15:])
    xg = transition(x, 0.05, "rigid")
    np.testing.assert_allclose(xg[6:9], x[6:9] + (x[12:15] - cross(x[9:12], x[6:9])) * 0.05, atol=1e-15)
    with pytest.raises(ConfigError, match="motion"):
        run_filter(EkfConfig(motion="bogus"), default_params(), None, x[:15], jnp.eye(15))


def _rk4_body_velocity(v0, w, a, T, h):
    f = lambda v: a - np.cross(w, v)  # noqa: E731
    v = np.array(v0, float)
    for _ in range(int(round(T / h))):
        k1 = f(v)
        k2 = f(v + 0.5 * h * k1)
        k3 = f(v + 0.5 * h * k2)
        k4 = f(v + h * k3)
        v = v + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return v


def test_rigid_prediction_equals_reference_integration():
    """Constant body rate and acceleration: the rigid model's velocity follows
    v̇ = a − ω×v (RK4 reference); robot_localization's model does not."""
    w = np.array([0.3, -0.5, 1.2])
    a = np.array([0.4, 0.1, -0.2])
    v0 = np.array([1.5, -0.7, 0.3])
    x0 = jnp.zeros(15).at[6:9].set(v0).at[9:12].set(w).at[12:15].set(a)
    dt, T = 1e-3, 1.0
    ref = _rk4_body_velocity(v0, w, a, T, 1e-4)

    def run(motion):
        x, _ = jax.lax.scan(lambda x, _: (transition(x, dt, motion), None), x0, None, length=int(T / dt))
        return np.asarray(x[6:9])

    np.testing.assert_allclose(run("rigid"), ref, atol=TOL_EULER)
    assert np.max(np.abs(run("ros") - ref)) > 100 * TOL_EULER


def test_filter_rigid_step_predicts_with_the_transport_term():
    """One filter step (no measurement) moves x by transition(x, dt, "rigid")."""
    x0 = _rand(np.random.default_rng(5), 15)
    inp = make_inputs(np.array([0.0, 0.02]), np.full((2, 3), np.nan), np.full((2, 3), np.nan))
    _, out = run_filter(EkfConfig(motion="rigid", contact="none"), default_params(), inp, x0, jnp.eye(15) * 1e-3)
    np.testing.assert_allclose(out.x[1], transition(x0, 0.02, "rigid").at[3:6].set(out.x[1, 3:6]), atol=1e-12)


# --------------------------------------------------------------------------- bias states

def _static_imu(T, dt, b_a, b_g, seed=0, std=(0.02, 2e-3)):
    """A robot at rest, level: specific force (0, 0, g) + b_a, gyro b_g, white noise."""
    rng = np.random.default_rng(seed)
    time = np.arange(T) * dt
    acc = np.array([0.0, 0.0, 9.81]) + b_a + rng.normal(size=(T, 3)) * std[0]
    gyr = b_g + rng.normal(size=(T, 3)) * std[1]
    return time, gyr, acc


def test_bias_states_estimate_accel_bias_from_zero_velocity_contacts():
    """At rest with the attitude known and repeated contacts along x, y, z (velocity
    pseudo-measurements), the 21-state filter recovers the accelerometer bias and
    the velocity stays bounded; without bias states the same data drifts.  The
    velocity's process noise is small here (1e-4 (m/s)²/s: v changes only through
    a); with robot_localization's default (0.025–0.04) a velocity random walk
    explains the drift as well as a bias does and the bias converges over minutes."""
    T, dt = 800, 0.01
    b_a = np.array([0.08, -0.05, 0.06])
    time, gyr, acc = _static_imu(T, dt, b_a, np.zeros(3))
    att = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    coll = np.zeros(T, bool)
    coll[20::25] = True
    normal = np.zeros((T, 3))
    axes = np.eye(3)
    for i, k in enumerate(np.nonzero(coll)[0]):
        normal[k] = axes[i % 3]
    inp = make_inputs(time, gyr, acc, att, coll, normal)
    res = {}
    for bias in (False, True):
        cfg = EkfConfig(motion="rigid", contact="normal", use_attitude=True, bias=bias, gravity_coupling=True)
        Q = np.diag(np.r_[[0.05] * 6, [1e-4] * 3, [0.01] * 3, [0.01] * 3])
        p = default_params(bias=bias, accel_std=0.02, gyro_std=2e-3, normal_std=0.01, attitude_std=1e-3, Q=Q)
        x0, P0 = initial_state(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), gyr[0], acc[0], bias=bias)
        _, out = jax.jit(partial(run_filter, cfg))(p, inp, x0, P0)
        res[bias] = out
        assert bool(jnp.all(out.ok))
    x = np.asarray(res[True].x)
    assert x.shape == (T, N_STATE_BIAS)
    np.testing.assert_allclose(x[-1, 15:18], b_a, atol=0.01)
    v_bias = np.abs(np.asarray(res[True].x[-300:, 6:9])).max()
    v_none = np.abs(np.asarray(res[False].x[-300:, 6:9])).max()
    assert v_bias < 0.5 * v_none


def test_bias_config_checks_state_size():
    x0, P0 = initial_state(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), np.array([0, 0, 9.81]))
    inp = make_inputs(np.arange(3) * 0.01, np.zeros((3, 3)), np.tile([0, 0, 9.81], (3, 1)))
    with pytest.raises(ConfigError, match="21"):
        run_filter(EkfConfig(bias=True), default_params(bias=True), inp, x0, P0)
    x0b, P0b = initial_state(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                             np.array([0, 0, 9.81]), bias=True)
    with pytest.raises(ConfigError, match="default_params"):
        run_filter(EkfConfig(bias=True), default_params(), inp, x0b, P0b)


# --------------------------------------------------------------------------- wheel, ground

def _rolling_synthetic(T=600, dt=0.01, seed=1):
    """Level ground, forward speed v(t) along body x, no pitch; IMU with a bias."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * dt
    v = 0.5 * np.sin(0.8 * t) + 0.3
    a = np.gradient(v, dt)
    acc = np.stack([a, np.zeros(T), np.full(T, 9.81)], -1) + np.array([0.05, 0.04, 0.0]) + rng.normal(size=(T, 3)) * 0.02
    gyr = rng.normal(size=(T, 3)) * 1e-3
    vel = np.stack([v, np.zeros(T), np.zeros(T)], -1)
    return t, gyr, acc, vel


def test_wheel_and_ground_updates_bound_rolling_error_and_nan_is_a_no_op():
    t, gyr, acc, vel = _rolling_synthetic()
    T = t.size
    att = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    rng = np.random.default_rng(2)
    wheel = vel[:, 0] + rng.normal(size=T) * 0.02
    x0, P0 = initial_state(np.zeros(3), att[0], vel[0], gyr[0], acc[0])
    p = default_params(wheel_std=0.02)
    base = EkfConfig(motion="rigid", contact="none", use_attitude=True)
    runs = {}
    for name, cfg, kw in (("imu", base, {}),
                          ("wheel", dataclasses.replace(base, wheel=True), dict(wheel=wheel)),
                          ("ground", dataclasses.replace(base, ground=True), dict(rolling=np.ones(T, bool))),
                          ("wheel_nan", dataclasses.replace(base, wheel=True), dict(wheel=np.full(T, np.nan))),
                          ("ground_off", dataclasses.replace(base, ground=True), dict(rolling=np.zeros(T, bool)))):
        inp = make_inputs(t, gyr, acc, att, **kw)
        _, out = jax.jit(partial(run_filter, cfg))(p, inp, x0, P0)
        runs[name] = out
    # the wheels bound the forward error; the ground constraint the lateral and
    # vertical drift (not the forward one)
    ex = {k: float(np.sqrt(np.mean((np.asarray(o.x[:, 6]) - vel[:, 0]) ** 2))) for k, o in runs.items()}
    assert ex["wheel"] < 0.3 * ex["imu"]
    ey = lambda o: float(np.sqrt(np.mean(np.asarray(o.x[:, 7:9]) ** 2)))  # noqa: E731
    assert ey(runs["ground"]) < 0.1 * ey(runs["imu"])
    # rejected samples (NaN wheel speed, not rolling) are zero-information updates
    np.testing.assert_array_equal(runs["wheel_nan"].x, runs["imu"].x)
    np.testing.assert_array_equal(runs["ground_off"].P, runs["imu"].P)
    assert not bool(np.any(runs["wheel_nan"].wheel.accepted))


def test_wheel_speed_from_counts():
    class L:
        pass

    T, dt, cpr, r = 200, 0.01, 4096, 0.25
    t = np.arange(T) * dt
    rate = 2.0 + np.sin(t)                       # wheel rate relative to the body [rad/s]
    ang = np.cumsum(rate) * dt
    log = L()
    log.time = t[None]
    log.encoder_counts = np.floor(np.stack([ang, ang], -1) / (2 * np.pi) * cpr)[None].astype(np.int64)
    log.counts_per_rev = cpr
    log.gyro = np.zeros((1, T, 3))
    log.gyro[..., 1] = 0.3
    log.mode = np.ones((1, T), np.int8)
    log.mode[0, :50] = 0
    reject = np.zeros((1, T), bool)
    reject[0, 120] = True
    v = wheel_speed(log, r, reject=reject, guard_s=0.03)
    assert np.all(np.isnan(v[0, :50])) and np.all(np.isnan(v[0, 117:124])) and np.isfinite(v[0, 60])
    ok = np.isfinite(v[0])
    truth = r * (np.roll(rate, 0) + 0.3)
    sig = wheel_speed_std(cpr, dt, r, floor=0.0)
    assert np.sqrt(np.mean((v[0, ok] - truth[ok]) ** 2)) < 3 * sig


# --------------------------------------------------------------------------- simulator logs

@pytest.fixture(scope="module")
def sim_logs():
    cfg = model.default()
    settings = SimConfig(sensors=SensorConfig(ahrs=True))
    wall = next(simulate(cfg, Scenario("wall"), 6, seed=1, settings=settings))
    roll = next(simulate(cfg, Scenario("rolling-wall"), 4, seed=2, settings=settings))
    return wall, roll


def test_dead_reckoning_rigid_matches_world_frame_integration(sim_logs):
    """With the true attitude, the rigid EKF's IMU-only velocity error is close to
    integrating R f + g in the world frame; robot_localization's model is worse."""
    log = sim_logs[0]
    tr = log.truth
    R = np.asarray(jax.vmap(jax.vmap(_rot))(jnp.asarray(tr.quat)))
    dt = np.diff(log.time, axis=-1, prepend=log.time[:, :1])
    f_w = np.einsum("etij,etj->eti", R, log.accel) + np.array([0.0, 0.0, -9.81])
    incr = np.concatenate([np.zeros_like(f_w[:, :1]), np.cumsum(f_w[:, :-1] * dt[:, 1:, None], axis=1)], axis=1)
    vw = np.einsum("eij,ej->ei", R[:, 0], tr.velocity[:, 0])[:, None] + incr
    vb = np.einsum("etji,etj->eti", R, vw)
    err_world = float(np.sqrt(np.mean(np.sum((vb - tr.velocity) ** 2, -1))))
    log_true = dataclasses.replace(log, attitude=tr.quat)
    errs = {}
    for motion in ("rigid", "ros"):
        cfg = evaluation_config(log_true, motion=motion, attitude="on", contact="none")
        p = default_params(attitude_std=1e-4)
        res = evaluate_log(log_true, events="truth", config=cfg, params=p, runner=run_batch_jit)
        errs[motion] = res.metrics["vel_rmse_imu"]
    assert abs(errs["rigid"] - err_world) < TOL_DEAD_RECKONING + 0.2 * err_world
    assert errs["ros"] > errs["rigid"]


def _rot(q):
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_end_to_end_detector_events_cio_beats_imu_only(sim_logs):
    """Detector (observers on the encoders, rotor speeds, IMU) → collision updates →
    the default evaluation filter (rigid, 1-D normal update, AHRS): CIO beats
    IMU-only on flying wall runs; rolling with the ground constraint, and with wheels."""
    wall, roll = sim_logs
    m = evaluate_log(wall, estimator="ekf", events="detector", runner=run_batch_jit).metrics
    assert m["events"] == "detector" and m["motion"] == "rigid" and m["contact_model"] == "normal"
    assert m["n_collision_updates_cio"] > 0
    assert m["vel_rmse_cio"] < m["vel_rmse_imu"]
    cfg = evaluation_config(roll, ground=True, wheel=True)
    m = evaluate_log(roll, events="detector", config=cfg, runner=run_batch_jit).metrics
    assert m["n_wheel_updates_cio"] > 0
    assert m["vel_rmse_cio"] < 0.5 * m["vel_rmse_imu"]


def test_config_validation_new_options():
    for bad in (dict(bias=1), dict(wheel="yes"), dict(ground=None)):
        with pytest.raises(ConfigError):
            run_filter(EkfConfig(**bad), default_params(), None, jnp.zeros(15), jnp.eye(15))
    assert imu_only(EkfConfig(wheel=True, ground=True, contact="normal")) == EkfConfig(contact="none")


def test_normal_velocity_stats_inflation():
    """Runs of equal errors (ρ = 1) inflate by the run length; independent errors
    (ρ ≈ 0) do not."""
    rng = np.random.default_rng(0)
    E, T, L = 2, 4000, 20
    c = np.zeros((E, T), bool)
    for e in range(E):
        for s in range(100, T - L, 200):
            c[e, s:s + L] = True
    n = np.zeros((E, T, 3))
    n[..., 0] = 2.0                                   # not unit: normalised inside
    v_event = np.zeros((E, T, 3))
    v_white = np.zeros((E, T, 3))
    v_white[..., 0] = rng.normal(size=(E, T)) * 0.1
    for e in range(E):
        for s in range(100, T - L, 200):
            v_event[e, s:s + L, 0] = rng.normal() * 0.1
    se = normal_velocity_stats(c, n, v_event)
    sw = normal_velocity_stats(c, n, v_white)
    assert se["n_events"] == sw["n_events"] == 2 * len(range(100, T - L, 200))
    assert se["updates_per_event"] == L
    assert se["rho_within_event"] == pytest.approx(1.0, abs=1e-9)
    assert se["inflation"] == pytest.approx(L)
    assert sw["rho_within_event"] < 0.2 and sw["inflation"] < 0.2 * L
    assert se["sigma_n_per_sample"] == pytest.approx(se["rms"] * np.sqrt(L))


def test_gradients_through_rigid_bias_wheel_ground_are_finite():
    """The tuner's view: d(loss)/d(traced parameters) is finite and non-zero with
    every issue-10 option on."""
    t, gyr, acc, vel = _rolling_synthetic(T=120)
    T = t.size
    coll = np.zeros(T, bool)
    coll[60:64] = True
    normal = np.zeros((T, 3))
    normal[:, 0] = 1.0
    inp = make_inputs(t, gyr, acc, np.tile([1.0, 0, 0, 0], (T, 1)), coll, normal,
                      wheel=vel[:, 0] + 0.01, rolling=np.ones(T, bool))
    cfg = EkfConfig(motion="rigid", contact="normal", use_attitude=True, bias=True, gravity_coupling=True,
                    wheel=True, ground=True, store_cov=False)
    x0, P0 = initial_state(np.zeros(3), np.array([1.0, 0, 0, 0]), vel[0], gyr[0], acc[0], bias=True)
    base = default_params(bias=True)

    def loss(logs):
        q, vn, vw, rg = logs
        p = base._replace(Q=jnp.diag(jnp.diag(base.Q) * jnp.exp(q)), var_normal=base.var_normal * jnp.exp(vn),
                          var_wheel=base.var_wheel * jnp.exp(vw), R_ground=base.R_ground * jnp.exp(rg))
        _, out = run_filter(cfg, p, inp, x0, P0)
        return jnp.mean((out.x[:, 6:9] - vel) ** 2)

    g = jax.jit(jax.grad(loss))((jnp.zeros(21), jnp.zeros(()), jnp.zeros(()), jnp.zeros(())))
    for leaf in g:
        assert bool(jnp.all(jnp.isfinite(leaf)))
        assert float(jnp.max(jnp.abs(leaf))) > 0.0
