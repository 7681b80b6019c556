"""The closed loop: online estimators = offline pipeline step by step; the loop
really uses the estimate; a crash ends the episode."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.ekf import EkfConfig, default_params, run_batch, make_inputs
from cio_jax.model import default
from cio_jax.navigation import LOOP_SENSORS, ClosedLoop, LoopConfig, to_flightlog
from cio_jax.navigation.outcomes import Limits, episode_outcomes, summary
from cio_jax.navigation.run import navigate
from cio_jax.pipeline import estimator_params, run_estimators
from cio_jax.pipeline import events_from_truth, initial_state
from cio_jax.detection import inputs_from_log
from cio_jax.sensors.models import SensorParams, SensorConfig, apply_sensors
from cio_jax.sim import SimConfig
from cio_jax.sim.scenarios import Scenario
from cio_jax.sim.scenarios.mazes import sample_mazes

# float64 throughout; online (vmapped steps) vs offline (scan / episode-minor batch)
# differ only by operation order
TOL_OBS = 1e-9
TOL_EKF = 1e-8


@pytest.fixture(scope="module")
def cfg():
    return default()


@pytest.fixture(scope="module")
def cio_run(cfg):
    """4 s of two tunnel episodes with CIO in the loop, the old EKF (``filter="ekf"``) and
    the simulator's default sensors (integrating IMU, Mahony AHRS stepped online)."""
    sc = Scenario("tunnel")
    batch, lays = sample_mazes(sc, 1, 2, cfg)
    config = LoopConfig(estimator="cio", sim=SimConfig(sensors=LOOP_SENSORS["mahony"]), filter="ekf")
    return ClosedLoop(cfg, sc, config).run(batch, lays, 4.0, seed=1), config


def test_online_sensors_equal_offline_sensor_models(cio_run):
    """The loop's readings are ``sensors.apply_sensors`` (integrating IMU, Mahony AHRS,
    encoders, rotor speed) on the loop's own truth with the same key."""
    res, config = cio_run
    r = res.records
    spec = config.sim.sensors
    assert spec == SensorConfig()   # the simulator's defaults
    key = jax.random.fold_in(jax.random.PRNGKey(1), 1)
    so = apply_sensors(key, spec, SensorParams.default(), jnp.asarray(res.sample_time), jnp.asarray(r.accel_point),
                       jnp.asarray(r.gyro_point), jnp.asarray(r.wheel_angle), jnp.asarray(r.rotor_true),
                       quat=jnp.asarray(r.quat_true), velocity_world=jnp.asarray(r.vel_true),
                       counts_per_rev=spec.counts_per_rev)
    np.testing.assert_allclose(r.reading.accel, np.asarray(so.accel), atol=TOL_OBS, rtol=0)
    np.testing.assert_allclose(r.reading.gyro, np.asarray(so.gyro), atol=TOL_OBS, rtol=0)
    np.testing.assert_array_equal(r.reading.counts, np.asarray(so.encoder_counts))
    np.testing.assert_allclose(r.reading.rotor_speed, np.asarray(so.rotor_speed), atol=TOL_OBS, rtol=0)
    np.testing.assert_allclose(r.reading.attitude, np.asarray(so.attitude), atol=TOL_OBS, rtol=0)
    # the IMU really integrates: interval means differ from the point values
    assert np.max(np.abs(r.reading.accel - r.accel_point)) > 0.05


def test_online_equals_offline_step_by_step(cfg, cio_run):
    res, config = cio_run
    r = res.records
    assert r.in_event.any(), "the run should contain detected collisions"
    log = to_flightlog(res, cfg, config)
    vp = cfg.params()
    inputs, dt = inputs_from_log(log, vp)
    out = run_estimators(inputs, vp, estimator_params(vp, dt))
    np.testing.assert_array_equal(np.asarray(out.in_event), r.in_event)
    np.testing.assert_allclose(np.asarray(out.normal_hat), r.normal_hat, atol=TOL_OBS)
    coll, nrm = events_from_truth(np.asarray(out.in_event), np.asarray(out.normal_hat), "after")
    ekf_in = make_inputs(log.time, log.gyro, log.accel, log.attitude, coll, nrm)
    tr = log.truth
    # the loop's EKF: bias states with the IMU's specification as prior and random walk
    assert config.ekf.bias
    sp = SensorParams.default()
    x0, P0 = initial_state(tr.position[:, 0], tr.quat[:, 0], tr.velocity[:, 0], log.gyro[:, 0], log.accel[:, 0],
                           bias=True, accel_bias_std=float(sp.accel_bias0), gyro_bias_std=float(sp.gyro_bias0))
    ekf_p = default_params(bias=True, accel_bias_rw=float(sp.accel_bias_rw), gyro_bias_rw=float(sp.gyro_bias_rw))
    eo = run_batch(config.ekf, ekf_p, ekf_in, x0, P0)
    assert res.filter == "ekf" and res.k_start == 0   # the EKF: no pre-mission rest, as before the INS
    assert r.x_ekf.shape[-1] == 21
    np.testing.assert_allclose(np.asarray(eo.x), r.x_ekf, atol=TOL_EKF, rtol=0)
    assert int(np.asarray(eo.contact.accepted).sum()) > 0


def test_tunnel_truth_reaches_goal_frozen_does_not(cfg):
    _, o_t, s_t = navigate(cfg, "tunnel", episodes=2, estimator="truth", time_limit=30.0, seed=0)
    assert s_t["success_rate"] == 1.0, s_t
    assert np.all(o_t["t_goal"] < 30.0)
    _, o_f, s_f = navigate(cfg, "tunnel", episodes=2, estimator="frozen", time_limit=30.0, seed=0)
    assert s_f["success_rate"] == 0.0, s_f


def test_crash_is_detected_and_ends_the_episode(cfg):
    # a tilt limit the normal bouncing flight exceeds: every episode crashes early
    lim = Limits(max_tilt_deg=3.0)
    res, o, s = navigate(cfg, "tunnel", episodes=2, estimator="truth", time_limit=10.0, seed=0, limits=lim)
    assert s["crash_rate"] == 1.0 and s["crash_reasons"]["tilt"] == 2
    assert np.all(o["k_end"] <= len(res.time)) and not o["success"].any()
    # the run stopped early (every episode over), and errors count only until the crash
    assert len(res.time) < 1000
    assert np.all(o["active"].sum(1) == o["k_end"] - res.k_start)   # after take-off (the INS's rest)


def test_rolling_closed_loop_backs_up_turns_and_goes(cfg):
    """Rolling mode in the loop (paper: back up, turn by (16), go; a front collision
    turns 90 deg): on the floor the whole time, the first corner's wall ahead is hit,
    the robot backs up, turns towards the goal and rolls up the second corridor."""
    from cio_jax.navigation.planner import BACK, TURN

    res, o, s = navigate(cfg, "paper", episodes=1, estimator="truth", time_limit=22.0, seed=0, mode="rolling")
    r = res.records
    assert s["mode"] == "rolling" and s["crash_rate"] == 0.0, s
    z = r.position[0, :, 2]
    assert np.all(np.abs(z - cfg.wheel_radius) < 0.05), (z.min(), z.max())   # never took off
    ph = r.vphase[0]
    assert (ph == BACK).any() and (ph == TURN).any()
    k_back = int(np.argmax(ph == BACK))
    assert r.position[0, k_back, 0] > 5.5        # the first hit is the corner's wall ahead (x ~ 6.7)
    assert r.position[0, -1, 1] > 1.0            # then up the +y corridor
    assert r.vel_ref[0, k_back, 0] < 0           # backing up along the old heading


def test_loop_ekf_bias_states_take_the_imu_specification(cfg):
    """The loop's EKF has bias states by default, with the IMU's turn-on bias as prior σ
    and its bias instability as random walk; ``bias=False`` is the 15-state filter."""
    from cio_jax.ekf._filter import BACC, BGYR
    from cio_jax.navigation import loop_initial_state, loop_params

    config = LoopConfig()
    assert config.ekf.bias and config.ekf_used.bias
    sp = SensorParams.default()._replace(accel_bias0=jnp.asarray(0.03), gyro_bias0=jnp.asarray(2e-3),
                                         accel_bias_rw=jnp.asarray(3e-4), gyro_bias_rw=jnp.asarray(4e-6))
    lp = loop_params(cfg, config, sensors=sp)
    Q = np.asarray(lp.ekf.Q)
    assert Q.shape == (21, 21)
    np.testing.assert_allclose(np.diag(Q)[BACC], 3e-4**2, rtol=1e-12)
    np.testing.assert_allclose(np.diag(Q)[BGYR], 4e-6**2, rtol=1e-12)
    z3 = np.zeros((1, 3))
    q0 = np.array([[1.0, 0.0, 0.0, 0.0]])
    x0, P0 = loop_initial_state(config, sp, z3, q0, z3, z3, np.array([[0.0, 0.0, 9.81]]))
    assert x0.shape == (1, 21)
    np.testing.assert_allclose(np.diag(np.asarray(P0[0]))[BACC], 0.03**2, rtol=1e-12)
    np.testing.assert_allclose(np.diag(np.asarray(P0[0]))[BGYR], 2e-3**2, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(x0[0, 15:]), 0.0)
    # the IMU-only baseline keeps them; bias=False is the 15-state filter
    assert LoopConfig(estimator="imu").ekf_used.bias
    off = LoopConfig(ekf=dataclasses.replace(config.ekf, bias=False))
    assert loop_params(cfg, off).ekf.Q.shape == (15, 15)
    assert loop_initial_state(off, sp, z3, q0, z3, z3, np.array([[0.0, 0.0, 9.81]]))[0].shape == (1, 15)
    # a noiseless IMU: the bias prior and random walk are floored, never zero
    quiet = SensorParams.noiseless()
    assert np.all(np.diag(np.asarray(loop_params(cfg, config, sensors=quiet).ekf.Q)) > 0)
    assert np.all(np.diag(np.asarray(loop_initial_state(config, quiet, z3, q0, z3, z3,
                                                         np.array([[0.0, 0.0, 9.81]]))[1][0])) > 0)
