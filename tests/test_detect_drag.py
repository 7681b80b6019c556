"""The detector and the aerodynamic drag: the force observer's estimate contains the
drag unless the observers are given a velocity; ``detect_log`` subtracts the modelled
drag with the log's velocity (reference, or a simulation's truth), so that fast
flight raises no false alarms."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax import model
from cio_jax.detection import drag_velocity, inputs_from_log
from cio_jax.errors import ConfigError
from cio_jax.io import Reference
from cio_jax.observers import EstimatorInputs, known_wrench
from cio_jax.pipeline.detect import DetectOptions, detect_log
from cio_jax.pipeline.estimators import estimator_params, run_estimators
from cio_jax.sensors.models import SensorParams
from cio_jax.sim import Scenario, SimConfig, episode_keys, sample_episodes
from cio_jax.sim.api import generator_record
from cio_jax.sim.core import to_flightlog
from cio_jax.sim.native import NativeBackend

# The force observer's residual after its transient (K_f = 10 /s: e^-20 after 2 s).
STEADY_FORCE_ATOL_N = 1e-6
# Fast flight (up to ~4 m/s): drag reaches ~3 N, beside the 2 N threshold; with the
# modelled drag subtracted sqrt(W) stays below this.
SUBTRACTED_SQRT_W_MAX_N = 1.0


@pytest.fixture(scope="module")
def cfg():
    return model.default()


def test_known_wrench_is_the_input_wrench_plus_the_modelled_drag(cfg):
    p = cfg.params()
    n = jnp.full((2, cfg.n_rotors), 110.0)
    v = jnp.asarray([[3.0, -1.0, 0.5], [0.0, 2.0, 0.0]])
    w = jnp.asarray([[0.1, 0.0, 0.2], [0.0, 0.0, 0.0]])
    f0, m0 = model.input_wrench(p, n)
    f, m = known_wrench(p, n)
    assert np.array_equal(f, f0) and np.array_equal(m, m0)       # no velocity: exactly (1-2)
    f, m = known_wrench(p, n, v, w)
    np.testing.assert_allclose(f - f0, model.aero_force(p, n, v, w), rtol=1e-12)
    np.testing.assert_allclose(m - m0, model.rotor_drag_moment(p, n, v, w), rtol=1e-12)
    assert float(f[0, 0] - f0[0, 0]) < -0.5, "3 m/s forward: drag along -x"


def test_force_observer_contains_drag_unless_given_the_velocity(cfg):
    """Steady 4 m/s forward flight, no contact: f_hat -> the drag force without a
    velocity, -> 0 with it."""
    p = cfg.params()
    T = 300
    n = jnp.full((1, T, cfg.n_rotors), float(model.hover_speed(p)))
    v = jnp.broadcast_to(jnp.asarray([4.0, 0.0, 0.0]), (1, T, 3))
    f_in, _ = model.input_wrench(p, n)
    f_aero = model.aero_force(p, n, v, jnp.zeros((1, T, 3)))
    accel = (f_in + f_aero) / p.total_mass
    inputs = EstimatorInputs(accel, jnp.zeros((1, T, 3)), jnp.zeros((1, T, 2), jnp.int32), jnp.asarray(4096.0),
                             n, jnp.zeros((1, T), jnp.int32))
    st = estimator_params(p, 0.01)
    plain = run_estimators(inputs, p, st)
    aided = run_estimators(inputs._replace(velocity=v), p, st)
    np.testing.assert_allclose(plain.f_hat[0, -1], f_aero[0, -1], atol=STEADY_FORCE_ATOL_N)
    np.testing.assert_allclose(aided.f_hat[0, -1], 0.0, atol=STEADY_FORCE_ATOL_N)
    assert float(jnp.linalg.norm(f_aero[0, -1])) > 1.5


def _fast_log(cfg, st, seconds=10.0, scale=4.0, seed=0):
    sc = Scenario("free-flight", duration=seconds)
    b = sample_episodes(sc, cfg, seed, 0, 2)
    amp = b.sine_amp.copy()
    amp[:, :2] *= scale
    b = dataclasses.replace(b, sine_amp=amp)
    rec = NativeBackend(cfg, sc, st, chunk=2).run(b, int(round(seconds / st.sample_time)))
    gen = generator_record(sc, st, SensorParams.default(), "native", seed, 2, cfg)
    return to_flightlog(rec, b, cfg, st, SensorParams.default(), episode_keys(seed, 0, 2), gen)


@pytest.fixture(scope="module")
def fast(cfg):
    return _fast_log(cfg, SimConfig()), _fast_log(cfg, SimConfig(drag=False))


def test_fast_flight_false_alarms_with_and_without_subtraction(fast):
    """No collision anywhere: with drag and no subtraction the detector fires; with the
    modelled drag subtracted it does not, no worse than a flight without drag."""
    log_d, log_0 = fast
    assert np.linalg.norm(log_d.truth.velocity, axis=-1).max() > 3.0, "fast flight"
    assert not log_d.truth.in_collision.any()
    opt = DetectOptions(threshold=2.0)
    off = detect_log(log_d, None, dataclasses.replace(opt, drag="off"))
    sub = detect_log(log_d, None, opt)
    ref = detect_log(log_0, None, opt)
    assert len(off.events) > 0 and np.asarray(off.out.sqrt_W).max() > 2.0
    assert len(sub.events) <= len(ref.events) and len(sub.events) == 0
    assert np.asarray(sub.out.sqrt_W).max() < SUBTRACTED_SQRT_W_MAX_N
    assert "true velocity" in sub.choice.reasons["force"]
    assert "simulated without drag" in ref.choice.reasons["force"]
    assert "true velocity" in sub.to_dict()["terms_used"]["force"]


def test_velocity_sources_and_their_statement(cfg, fast):
    log_d, _ = fast
    v, why = drag_velocity(log_d, cfg)
    assert v is log_d.truth.velocity or np.array_equal(v, log_d.truth.velocity)
    # a reference wins over the truth; its invalid samples get no subtraction
    vb = np.asarray(log_d.truth.velocity).copy()
    valid = np.ones(vb.shape[:2], bool)
    valid[:, :10] = False
    vb[~valid] = np.nan
    ref = Reference(source="mocap", label="vicon", velocity_body=vb, velocity_valid=valid)
    v, why = drag_velocity(dataclasses.replace(log_d, reference=ref), cfg)
    assert np.all(v[:, :10] == 0.0) and np.array_equal(v[:, 10:], vb[:, 10:])
    assert "motion capture" in why
    # no velocity at all: no subtraction, said
    bare = dataclasses.replace(log_d, truth=dataclasses.replace(log_d.truth, velocity=None))
    v, why = drag_velocity(bare, cfg)
    assert v is None and "no velocity reference" in why
    plain = dataclasses.replace(cfg, drag_rotor=0.0, drag_body_cda=(0.0, 0.0, 0.0))
    assert drag_velocity(log_d, plain)[0] is None
    with pytest.raises(ConfigError) as e:
        DetectOptions(drag="maybe")
    assert e.value.field == "drag"


def test_no_velocity_leaves_the_estimates_unchanged(cfg, fast):
    """DetectOptions(drag="off") and a log without a velocity run the observers exactly
    as before drag was modelled (no velocity: the input wrench alone)."""
    log_d, _ = fast
    bare = dataclasses.replace(log_d, truth=dataclasses.replace(log_d.truth, velocity=None))
    a = detect_log(bare, None, DetectOptions(threshold=2.0))
    b = detect_log(log_d, None, DetectOptions(threshold=2.0, drag="off"))
    assert np.array_equal(np.asarray(a.out.f_hat), np.asarray(b.out.f_hat))
    assert "no velocity reference" in a.choice.reasons["force"]


def test_inputs_from_log_carry_the_velocity_by_default(cfg, fast):
    log_d, log_0 = fast
    vp = cfg.params()
    inp, _ = inputs_from_log(log_d, vp)
    np.testing.assert_array_equal(np.asarray(inp.velocity), np.asarray(log_d.truth.velocity))
    assert inputs_from_log(log_d, vp, drag="off")[0].velocity is None
    assert inputs_from_log(log_0, vp)[0].velocity is None          # simulated without drag
    with pytest.raises(ConfigError) as e:
        inputs_from_log(log_d, vp, drag="on")
    assert e.value.field == "drag"
