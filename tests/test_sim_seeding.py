"""Simulator contracts (issues 12 and 14): an episode's data depend on (seed, index)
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
    t0 = native.TRACES["control"]
    # another backend (another scenario) and a ragged batch (padded): no new trace
    NativeBackend(cfg, Scenario("wall", duration=0.3, speed=(0.5, 1.0)), chunk=4).run(b, 3)
    NativeBackend(cfg, Scenario("wall", duration=0.2), chunk=4).run(b.select(slice(0, 3)), 3)
    assert native.TRACES["control"] == t0
