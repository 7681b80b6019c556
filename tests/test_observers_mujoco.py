"""Observers and detector against MuJoCo ground truth (cio_jax.sim, native backend).

Named tolerances.  Impacts in MuJoCo last a few ms, shorter than T_s = 10 ms.  The
default simulated accelerometer integrates over each sample interval (sensors
``sampling = "integrate"``), so the force observer is compared with the first-order
filter of the interval-mean truth ``truth.contact_force_mean`` (like with like; the
instantaneous ``truth.contact_force`` aliases impacts).  The momentum observer integrates H over the interval, i.e. it sees the
impulse; it is compared with the angular impulse of the true motion (H from the true
angular and wheel rates), not with the sampled truth moment (which aliases impacts).
"""

import jax
import numpy as np
import pytest

sim_api = pytest.importorskip("cio_jax.sim.api")

from cio_jax import detection, model, pipeline  # noqa: E402
from cio_jax.sim import Scenario  # noqa: E402

FORCE_TOL_REL = 0.01     # of the peak filtered contact force
FORCE_TOL_ABS = 0.6      # [N] (IMU noise, rotor-speed noise)
IMPULSE_TOL = 0.02       # [N m s] angular impulse over the episode
WHEEL_IMPULSE_TOL = 0.01  # [N m s]
NORMAL_TOL_DEG = 35.0    # friction tilts the force off the normal


@pytest.fixture(scope="module")
def wall():
    cfg = model.default()
    log = next(sim_api.simulate(cfg, Scenario("wall"), 4, seed=3, chunk=4))
    vp = cfg.params()
    inp, dt = detection.inputs_from_log(log, vp)
    out = jax.jit(pipeline.run_estimators)(inp, vp, pipeline.estimator_params(vp, dt))
    return cfg, vp, log, dt, jax.device_get(out)


def _lpf(x, k, dt):
    a = np.exp(-k * dt)
    y = np.zeros_like(x)
    for i in range(1, x.shape[1]):
        y[:, i] = a * y[:, i - 1] + (1 - a) * x[:, i]
    return y


def test_force_matches_mujoco(wall):
    cfg, vp, log, dt, out = wall
    ref = _lpf(np.asarray(log.truth.contact_force_mean), cfg.force_gain, dt)
    err = np.abs(np.asarray(out.observers.f_imu) - ref).max()
    assert err < FORCE_TOL_ABS + FORCE_TOL_REL * np.abs(ref).max()


def test_moment_and_wheel_impulse_match_mujoco(wall):
    cfg, vp, log, dt, out = wall
    tr = log.truth
    H = np.asarray(model.angular_momentum(vp, tr.angular_velocity, tr.wheel_rate))
    _, m_in = model.input_wrench(vp, log.rotor_speed)
    u = np.asarray(m_in) - np.cross(tr.angular_velocity, H)
    impulse_true = (H[:, -1] - H[:, 0]) - dt * np.sum(0.5 * (u[:, 1:] + u[:, :-1]), axis=1)
    impulse_est = dt * np.asarray(out.observers.m_imu)[:, 1:].sum(axis=1)
    # the filter's DC gain is 1: over a window much longer than 1/K the sums agree
    assert np.abs(impulse_est - impulse_true).max() < IMPULSE_TOL
    j = float(vp.wheel_spin_inertia)
    spin = j * (np.asarray(tr.angular_velocity)[..., 1:2] + np.asarray(tr.wheel_rate))
    wimp_true = spin[:, -1] - spin[:, 0]
    wimp_est = dt * np.asarray(out.observers.mw_momentum)[:, 1:].sum(axis=1)
    assert np.abs(wimp_est - wimp_true).max() < WHEEL_IMPULSE_TOL


def test_detection_on_mujoco_walls(wall):
    cfg, vp, log, dt, out = wall
    m = detection.score(out, log.truth, dt)
    assert m["recall"] == 1.0 and m["precision"] == 1.0
    assert m["onset_latency_s"] <= 0.05
    assert m["normal_angle_err_deg"] < NORMAL_TOL_DEG
