"""Simulator contracts: an episode's data depend on (seed, index)
only, and a new backend reuses the compiled controller."""

import numpy as np

from cio_jax import model
from cio_jax.sim import NativeBackend, Scenario, sample_episodes, simulate
from cio_jax.sim import native

FIELDS = ("accel", "gyro", "encoder_counts", "rotor_speed", "mode")


def _cat(logs, f):
    return np.concatenate([getattr(lg, f) for lg in logs])


def test_episode_depends_on_seed_and_index_only():
    cfg = model.default()
    sc = Scenario("wall", duration=0.5)
    two = list(simulate(cfg, sc, 2, seed=5))
    four = list(simulate(cfg, sc, 4, seed=5))
    ragged = list(simulate(cfg, sc, 4, seed=5, chunk=3))      # chunks of 3 and 1
    for f in FIELDS:
        a, b, c = _cat(two, f), _cat(four, f), _cat(ragged, f)
        np.testing.assert_array_equal(a, b[:2], err_msg=f)
        np.testing.assert_array_equal(b, c, err_msg=f)
    np.testing.assert_array_equal(two[0].truth.position,
                                  four[0].truth.position[:2])
    other = next(simulate(cfg, sc, 2, seed=6))
    assert not np.array_equal(other.accel, two[0].accel)
    # the scenario sample of episode i is the same in any window of the stream
    w = sample_episodes(sc, cfg, 5, 60, 70)
    whole = sample_episodes(sc, cfg, 5, 0, 130)
    np.testing.assert_array_equal(w.obstacle_pos, whole.obstacle_pos[60:70])


def test_new_backend_reuses_the_compiled_controller():
    cfg = model.default()
    b = Scenario("wall", duration=0.2).sample(0, 4, cfg)
    NativeBackend(cfg, Scenario("wall", duration=0.2), chunk=4).run(b, 3)
    t0 = native.control_batch.traces
    # another backend (another scenario) and a ragged batch (padded): no new trace
    NativeBackend(cfg, Scenario("wall", duration=0.3, speed=(0.5, 1.0)), chunk=4).run(b, 3)
    NativeBackend(cfg, Scenario("wall", duration=0.2), chunk=4).run(b.select(slice(0, 3)), 3)
    assert native.control_batch.traces == t0


def test_encoder_counts_alone_equal_the_full_sensor_model():
    """The sweeps' encoder-resolution axis quantises the true wheel angles alone
    (``episode_encoder_counts``); count for count what ``episode_sensors`` gives."""
    import jax
    import jax.numpy as jnp

    from cio_jax.sensors.models import SensorParams, SensorConfig
    from cio_jax.sim import episode_encoder_counts, episode_keys, episode_sensors

    cfg = model.default()
    rng = np.random.default_rng(0)
    E, T = 3, 40
    with jax.enable_x64(True):
        keys = episode_keys(7, 10, 10 + E)
        wheel = jnp.asarray(np.cumsum(rng.normal(0.0, 0.05, (E, T, 2)), axis=1) + rng.uniform(-50, 50, (E, 1, 2)))
        z3 = jnp.asarray(rng.normal(0.0, 1.0, (E, T, 3)))
        quat = jnp.tile(jnp.asarray([1.0, 0.0, 0.0, 0.0]), (E, T, 1))
        rotor = jnp.full((E, T, 8), 80.0)
        for dec in (1, 2):
            spec = SensorConfig(ahrs=False, encoder_decimation=dec)
            for bits in (6, 12, 18):
                cpr = jnp.asarray(2.0 ** bits)
                full = episode_sensors(keys, spec, SensorParams.default(jnp.float64), jnp.asarray(0.01), z3, z3,
                                       wheel, rotor, quat, cfg.params(), (1000.0, 2000.0), counts_per_rev=cpr,
                                       velocity_world=z3).encoder_counts
                alone = episode_encoder_counts(keys, wheel, cpr, decimation=dec)
                np.testing.assert_array_equal(np.asarray(alone), np.asarray(full), err_msg=f"bits {bits} dec {dec}")
