"""Sensor models: the integrating IMU.

Reference: the analytic impulse of a prescribed short contact (raised-cosine
edges, shorter than one sample interval) applied to the model's own dynamics,
integrated by RK4 at 20 sub-steps per sample (cio_jax.observers.synthetic).  The
impulse the force observer (5a) sees, sum(f^) T_s over a window much longer than
1/K_f (the filter's DC gain is 1), must equal it whatever the impact's phase
relative to the sample grid.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.errors import ConfigError
from cio_jax.model import default
from cio_jax.observers import make_force_observer, observer_params, samples_from_arrays, scan_episode
from cio_jax.observers import synthetic as syn
from cio_jax.sensors import SensorParams, SensorConfig, apply_sensors, sensors_from_dict

DT = 0.01
IMPULSE_TOL_REL = 0.01   # measured 1.4e-4 at 110 samples (the bound: "within a few per cent")
PHASES = (0.0, 0.2, 0.4, 0.6, 0.8)
VP = default().params()
F_PUSH = 60.0            # [N] total, both wheels, against -x
DURATION, RAMP = 0.006, 0.002   # [s]: shorter than T_s


@pytest.fixture(scope="module")
def impulses():
    run = {}
    obs = make_force_observer()
    par = observer_params(VP, DT)
    for sampling in ("integrate", "point"):
        @jax.jit
        def one(onset, sampling=sampling):
            # push through the wheel centres' height (no lever arm about y) at the front rims
            point = jnp.stack([syn.rim_point(VP, 0, 0.0), syn.rim_point(VP, 1, 0.0)])
            c = syn.make_contacts(onset, DURATION, jnp.array([-F_PUSH / 2, 0.0, 0.0]), point, ramp=RAMP)
            inp, _ = syn.simulate_flying(VP, c, 110, DT, substeps=20, control=False, sampling=sampling)
            f = scan_episode(obs, samples_from_arrays(inp, VP), par)
            return DT * jnp.sum(f, axis=0)
        run[sampling] = np.array([one(jnp.asarray(0.2 + p * DT)) for p in PHASES])
    true = np.array([-F_PUSH * (DURATION - RAMP), 0.0, 0.0])
    return run, true


def test_integrating_imu_sees_the_true_impulse_at_any_phase(impulses):
    run, true = impulses
    err = np.abs(run["integrate"][:, 0] - true[0]) / abs(true[0])
    print("integrate: impulse / true per phase", run["integrate"][:, 0] / true[0])
    assert err.max() < IMPULSE_TOL_REL, (run["integrate"][:, 0], true[0])


def test_point_sampling_aliases(impulses):
    """The reason for the default: an instantaneous IMU misses or multiplies a short
    impact depending on where it falls between samples."""
    run, true = impulses
    ratio = run["point"][:, 0] / true[0]
    print("point: impulse / true per phase", ratio)
    assert ratio.max() - ratio.min() > 0.5, ratio


def _truth(E=2, T=50, seed=0):
    rng = np.random.default_rng(seed)
    rv = np.cumsum(rng.normal(0, 0.02, (E, T, 3)), axis=1)
    from cio_jax.geometry import quat_from_axis_angle
    q = quat_from_axis_angle(rv)
    v = np.cumsum(rng.normal(0, 0.05, (E, T, 3)), axis=1)
    return q, v


def test_interval_mean_reference():
    """Constant world acceleration a and constant body rate w: the means are exact."""
    from cio_jax.geometry import GRAVITY, quat_from_axis_angle, quat_to_rot
    from cio_jax.sensors import interval_mean_imu
    T = 20
    w = np.array([0.3, -0.2, 0.5])
    t = np.arange(T) * DT
    q = quat_from_axis_angle(t[:, None] * w)[None]             # (1, T, 4), constant body rate
    a = np.array([0.5, -1.0, 2.0])
    v = (t[:, None] * a)[None]
    f, g = interval_mean_imu(DT, jnp.asarray(q), jnp.asarray(v), jnp.zeros((1, T, 3)), jnp.zeros((1, T, 3)))
    np.testing.assert_allclose(np.asarray(g)[0, 1:], np.tile(w, (T - 1, 1)), rtol=1e-4)
    R = quat_to_rot(q[0])
    f_ref = np.einsum("tji,j->ti", R, a + [0, 0, GRAVITY])       # instantaneous
    f_mean_ref = 0.5 * (f_ref[1:] + f_ref[:-1])                   # ~ interval mean (rotation ~ 5 mrad/step)
    np.testing.assert_allclose(np.asarray(f)[0, 1:], f_mean_ref, atol=1e-4)


def test_sampling_option_and_errors():
    assert SensorConfig().sampling == "integrate"
    spec, _ = sensors_from_dict({"sampling": "point"})
    assert spec.sampling == "point"
    with pytest.raises(ConfigError, match="sensors.sampling"):
        sensors_from_dict({"sampling": "mean"})
    q, v = _truth()
    E, T = q.shape[:2]
    z = jnp.zeros((E, T, 3))
    args = (jax.random.PRNGKey(0), SensorConfig(), SensorParams.noiseless(), jnp.asarray(DT), z, z,
            jnp.zeros((E, T, 2)), jnp.ones((E, T, 8)))
    with pytest.raises(ConfigError, match="sampling"):
        apply_sensors(*args)
    out = apply_sensors(*args, quat=jnp.asarray(q), velocity_world=jnp.asarray(v))
    assert out.accel.shape == (E, T, 3) and np.all(np.isfinite(np.asarray(out.accel)))


# ---------------------------------------------------------------- AHRS

AHRS_TILT_TOL_DEG = 0.5    # noiseless, unaccelerated, gyro bias 0.01 rad/s: tilt error after convergence
AHRS_YAW_TOL_DEG = 1.0


def _attitude_run(T=1500, bias=0.01, accel_world=None, q_err=None):
    from cio_jax.geometry import GRAVITY, quat_conj, quat_from_rpy, quat_mul, quat_to_axis_angle, quat_to_rot
    from cio_jax.sensors import mahony_ahrs
    t = np.arange(T) * DT
    rpy = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.sin(1.1 * t + 1.0), 0.4 * t], -1)
    q = quat_from_rpy(rpy)
    rv = quat_to_axis_angle(quat_mul(quat_conj(q[:-1]), q[1:]))
    gyro = np.concatenate([rv[:1] / DT, rv / DT]) + bias
    aw = np.zeros((T, 3)) if accel_world is None else accel_world
    accel = np.einsum("tji,tj->ti", quat_to_rot(q), aw + [0, 0, GRAVITY])
    q0 = q[0] if q_err is None else quat_mul(q[0], q_err)
    f = lambda x: jnp.asarray(x)[None]
    att = mahony_ahrs(f(accel), f(gyro), DT, f(q0), f(rpy[:, 2]), jnp.asarray(1.0), jnp.asarray(0.3),
                      jnp.asarray(0.2))[0]
    err = quat_to_axis_angle(quat_mul(quat_conj(q), np.asarray(att)))      # body-frame error
    tilt = np.degrees(np.hypot(err[:, 0], err[:, 1]))
    return t, tilt, np.degrees(np.abs(err[:, 2]))


def test_ahrs_tracks_and_converges():
    # from a 10 degree initial tilt error it converges (1/kp = 1 s), and learns the gyro bias
    from cio_jax.geometry import quat_from_axis_angle
    t, tilt, yaw = _attitude_run(q_err=quat_from_axis_angle(np.radians([10.0, 0, 0])))
    assert tilt[0] > 9.0
    late = t > 10.0
    assert tilt[late].max() < AHRS_TILT_TOL_DEG and yaw[late].max() < AHRS_YAW_TOL_DEG


def test_ahrs_error_model_is_a_real_ahrs():
    """A sustained horizontal acceleration (2 m/s^2 for 3 s) pulls the tilt towards
    atan(2/g) = 11.5 deg (the gate passes |a| = 1.02 g; the integral term overshoots a
    little): the correlated error a real complementary filter has (the "noise" model
    would not show it)."""
    T = 1500
    aw = np.zeros((T, 3))
    aw[500:800, 0] = 2.0
    t, tilt, _ = _attitude_run(T, accel_world=aw)
    assert tilt[:500].max() < 1.0
    assert 3.0 < tilt[500:800].max() < 15.0


def test_ahrs_is_on_by_default_in_the_suite():
    spec = SensorConfig()
    assert spec.ahrs and spec.ahrs_model == "mahony"
    with pytest.raises(ConfigError, match="sensors.ahrs_model"):
        sensors_from_dict({"ahrs_model": "kalman"})


def test_datasheet_ahrs_error_has_the_specified_spread_and_correlation():
    """ahrs_model "datasheet": a Gauss-Markov error per body axis with the datasheet's
    spread (MTi-30: 0.5 deg roll/pitch, 1.0 deg yaw) and the stated correlation time."""
    import math
    from cio_jax.sensors.models import SensorParams, gauss_markov_error
    sp = SensorParams.default(jnp.float64) if jax.config.jax_enable_x64 else SensorParams.default()
    dt, T, E = 0.01, 20000, 8
    e = np.asarray(gauss_markov_error(jax.random.PRNGKey(3), (E, T), dt, sp))
    rms = np.sqrt(np.mean(e ** 2, axis=(0, 1)))
    np.testing.assert_allclose(rms, [math.radians(0.5)] * 2 + [math.radians(1.0)], rtol=0.15)
    lag = int(round(float(sp.ahrs_tau) / dt))                       # autocorrelation at one tau: exp(-1)
    rho = np.mean(e[:, lag:] * e[:, :-lag], axis=(0, 1)) / np.mean(e ** 2, axis=(0, 1))
    np.testing.assert_allclose(rho, math.exp(-1.0), atol=0.12)
    spec, _ = sensors_from_dict({"ahrs_model": "datasheet", "ahrs_tau": 1.0})
    assert spec.ahrs_model == "datasheet"
    # through the sensor suite: the attitude output is the truth rotated by that error
    from cio_jax.geometry import quat_conj, quat_mul, quat_to_axis_angle
    q, v = _truth()
    E, T = q.shape[:2]
    z = jnp.zeros((E, T, 3), jnp.asarray(q).dtype)
    out = apply_sensors(jax.random.PRNGKey(1), spec, SensorParams.default(jnp.asarray(q).dtype), jnp.asarray(DT), z, z,
                        jnp.zeros((E, T, 2)), jnp.ones((E, T, 8)), quat=jnp.asarray(q), velocity_world=jnp.asarray(v))
    err = np.asarray(quat_to_axis_angle(quat_mul(quat_conj(jnp.asarray(q)), out.attitude)))
    assert np.all(np.isfinite(err)) and 0.0 < np.abs(err).max() < math.radians(6.0)
