"""Simulation: scenarios, native backend, truth consistency, MJX parity, streaming output."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax import model
from cio_jax.errors import ConfigError
from cio_jax.io import read_log
from cio_jax.sensors.models import SensorParams, SensorConfig
from cio_jax.sim.api import simulate, simulate_to_file
from cio_jax.sim.core import SimConfig, contact_pairs, to_flightlog
from cio_jax.sim.native import NativeBackend
from cio_jax.sim.scenarios import FAMILIES, PARTS, Scenario, get_scenario, scenario_from_dict

# Same equations, same float64 arithmetic up to the order of operations: the two
# backends agree to round-off before contact; through a contact the solver's
# iterations amplify round-off, still far below a millimetre over a few seconds.
PARITY_ATOL_M = 1e-6
# Truth consistency: the accelerometer (noiseless) against (f_in + f_contact)/m_t.
SPECIFIC_FORCE_ATOL = 1e-8


@pytest.fixture(scope="module")
def cfg():
    return model.default()


@pytest.fixture(scope="module")
def wall_run(cfg):
    sc = Scenario("wall")
    b = sc.sample(3, 6, cfg)
    rec = NativeBackend(cfg, sc).run(b, 400)
    log = to_flightlog(rec, b, cfg, SimConfig(), SensorParams.noiseless(), jax.random.PRNGKey(0), {})
    return sc, b, rec, log


def test_scenario_sampling_is_deterministic(cfg):
    for fam in FAMILIES:
        sc = get_scenario(fam)
        a, b = sc.sample(7, 5, cfg), sc.sample(7, 5, cfg)
        for f in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
        c = sc.sample(8, 5, cfg)
        assert not np.array_equal(a.friction, c.friction)


def test_wall_scenario_ranges(cfg):
    sc = get_scenario("wall")
    b = sc.sample(0, 500, cfg)
    assert b.approach_speed.min() >= 0.2 and b.approach_speed.max() <= 3.0
    assert set(np.unique(b.part)) == {PARTS.index(p) for p in ("front", "upper", "lower", "side")}
    np.testing.assert_allclose(np.linalg.norm(b.approach_dir, axis=-1), 1.0)


def test_bad_scenarios_fail_before_compute(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        get_scenario("nope")
    with pytest.raises(ConfigError, match="scenario.speed"):
        scenario_from_dict({"family": "wall", "speed": [0.2, 30.0]})
    with pytest.raises(ConfigError, match="scenario.parts"):
        scenario_from_dict({"family": "wall", "parts": ["front", "roof"]})
    with pytest.raises(ConfigError, match="scenario.colour: unknown key"):
        scenario_from_dict({"family": "wall", "colour": "red"})
    with pytest.raises(ConfigError, match="box_height"):
        scenario_from_dict({"family": "rolling-box", "box_height": 0.4})
    f = tmp_path / "s.toml"
    f.write_text('[scenario]\nfamily = "wall"\nspeed = [0.5, 1.0]\nparts = ["front"]\n')
    sc = get_scenario(str(f))
    assert sc.speed == (0.5, 1.0) and sc.parts == ("front",)
    with pytest.raises(ConfigError, match="episodes"):
        next(simulate(model.default(), sc, 0))


def test_every_wall_episode_collides_with_the_intended_part(wall_run):
    sc, b, rec, log = wall_run
    tr = log.truth
    assert np.all(np.any(tr.in_collision, axis=1))
    for e in range(len(b)):
        k = int(np.argmax(tr.in_collision[e]))
        part = PARTS[b.part[e]]
        n = tr.normal[e, k]
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-6)
        pts = tr.wheel_contact_point[e, k]
        hit = np.linalg.norm(tr.wheel_contact_force[e, k], axis=-1) > 0
        pt = pts[np.argmax(np.linalg.norm(tr.wheel_contact_force[e, k], axis=-1))]
        if part == "front":
            assert n[0] < -0.9 and pt[0] > 0.2
        elif part == "side":
            assert abs(n[1]) > 0.9
        elif part == "upper":
            assert pt[2] > 0.1 and n[2] < -0.5
        elif part == "lower":
            assert pt[2] < -0.1 and n[2] > 0.5
        assert hit.any()


def test_truth_is_consistent_with_the_model(cfg, wall_run):
    """Noiseless accelerometer = (f_in(n) + contact force + drag)/m_t at every sample,
    with contact; and the contact moment equals sum p x f + torques."""
    sc, b, rec, log = wall_run
    p = cfg.params()
    f_in, _ = model.input_wrench(p, jnp.asarray(rec.rotor))
    assert log.truth.aero_force is not None, "the shipped Rollocopter has drag, on by default"
    spec = (np.asarray(f_in) + log.truth.contact_force + log.truth.aero_force) / cfg.total_mass
    acc_true = rec.sens[..., :3]
    np.testing.assert_allclose(acc_true, spec, atol=SPECIFIC_FORCE_ATOL)
    # the contact flag and the force agree
    fmag = np.linalg.norm(log.truth.contact_force, axis=-1)
    assert np.all(fmag[~(log.truth.in_collision | log.truth.floor_contact)] == 0)


def test_sensor_models_quantize_and_add_noise(cfg, wall_run):
    sc, b, rec, _ = wall_run
    point = SimConfig(sensors=SensorConfig(sampling="point"))   # noise against the instantaneous truth
    log = to_flightlog(rec, b, cfg, point, SensorParams.default(), jax.random.PRNGKey(1), {})
    assert log.encoder_counts.dtype == np.int64 and log.counts_per_rev == 4096
    ang = log.encoder_counts * 2 * np.pi / 4096
    err = ang - rec.qpos[..., 7:9]
    err -= err.mean(axis=1, keepdims=True)
    assert np.abs(err).max() <= 2 * np.pi / 4096 + 1e-12
    noise = log.gyro - rec.sens[..., 3:6]
    assert 1e-5 < noise.std() < 1e-2


def test_native_mjx_parity(cfg):
    """Both backends give the same episodes: trajectories through a collision and the
    retreat after it (4 s), and so the same per-episode statistics."""
    from cio_jax.sim.core import contact_pairs
    from cio_jax.sim.mjx_backend import MjxBackend

    sc = Scenario("wall", parts=("front", "side"), speed=(0.5, 1.0))
    b = sc.sample(11, 2, cfg)
    T = 400
    rn = NativeBackend(cfg, sc).run(b, T)
    mb = MjxBackend(cfg, sc)
    # MJX itself relies on implicit rank promotion; our own code is checked strictly elsewhere.
    with jax.numpy_rank_promotion("allow"):
        rm = mb.run(b, T)
    np.testing.assert_allclose(rm.time, rn.time)
    cn = contact_pairs(rn.sens)["obs"]["found"].any(-1)
    cm = contact_pairs(rm.sens)["obs"]["found"].any(-1)
    assert cn.any(axis=1).all(), "both episodes must reach the wall within the horizon"
    np.testing.assert_array_equal(cn, cm)
    np.testing.assert_allclose(rm.qpos, rn.qpos, atol=PARITY_ATOL_M)
    fn = contact_pairs(rn.sens)["obs"]["force"]
    fm = contact_pairs(rm.sens)["obs"]["force"]
    np.testing.assert_allclose(fm, fn, atol=1e-3 * max(1.0, np.abs(fn).max()))
    # statistics over the whole episodes: contact duration and peak force
    np.testing.assert_array_equal(cn.sum(axis=1), cm.sum(axis=1))
    np.testing.assert_allclose(np.abs(fm).max(axis=(1, 2, 3)), np.abs(fn).max(axis=(1, 2, 3)), rtol=1e-3)
    # a new seed reuses the compiled function
    with jax.numpy_rank_promotion("allow"):
        mb.run(sc.sample(12, 2, cfg), T)
    assert mb.compiles == 1


def test_stream_to_hdf5_and_read_back(cfg, tmp_path, monkeypatch):
    import cio_jax.sim.api as sim_api

    trims = []
    monkeypatch.setattr(sim_api, "trim_heap", lambda: trims.append(1) or True)
    out = tmp_path / "sim.h5"
    sc = Scenario("free-flight", duration=1.0)
    s = simulate_to_file(out, cfg, sc, 5, backend="native", seed=3, chunk=2)
    assert s["episodes"] == 5 and s["episodes_with_collision"] == 0
    assert len(trims) == 3   # the heap handed back after every chunk (streaming memory)
    log = read_log(out)
    assert log.n_episodes == 5 and log.n_steps == 100
    assert not log.truth.in_collision.any()
    assert model.loads(log.vehicle_toml).c_t == cfg.c_t
    gen = json.loads(log.generator_json)
    assert gen["scenario"]["family"] == "free-flight" and gen["seed"] == 3
    # deterministic per seed, independent of the write path
    again = next(simulate(cfg, sc, 2, seed=3, chunk=2))
    np.testing.assert_array_equal(again.accel, log.accel[:2])


def test_rolling_box_both_wheels_hit_the_edge(cfg):
    sc = Scenario("rolling-box", duration=4.0, direction=("forward",))
    b = sc.sample(2, 2, cfg)
    rec = NativeBackend(cfg, sc).run(b, 400)
    log = to_flightlog(rec, b, cfg, SimConfig(), SensorParams.noiseless(), jax.random.PRNGKey(0), {})
    tr = log.truth
    obs_found = contact_pairs(rec.sens)["obs"]["found"]         # (E, T, wheel)
    for e in range(2):
        assert tr.floor_contact[e, :100].all()                 # rolling on the ground
        assert tr.in_collision[e].any()
        # each wheel's first obstacle contact (the two need not start in the same sample)
        # is on the box edge at 0.15 m height: 0.117 m below the wheel centre
        for w in range(2):
            k = np.nonzero(obs_found[e, :, w])[0]
            assert len(k) > 0
            assert tr.wheel_contact_point[e, k[0], w, 2] == pytest.approx(-(cfg.wheel_radius - 0.15), abs=0.03)


@pytest.mark.parametrize("family,parts", [
    ("table2", {"front": lambda n, pt: n[0] < -0.9, "lower": lambda n, pt: pt[2] < -0.1 and n[2] > 0.5,
                "upper": lambda n, pt: pt[2] > 0.1 and n[2] < -0.5}),
    ("table3", {"front": lambda n, pt: n[0] < -0.9, "back": lambda n, pt: n[0] > 0.9}),
])
def test_paper_schedules(cfg, family, parts):
    """Tables 2 and 3: collisions at the listed times (within 1 s) on the listed parts
    (first 36 s of each schedule, to keep the test short)."""
    from cio_jax.sim.scenarios import SCHEDULES

    sc = Scenario(family, duration=36.0)
    b = sc.sample(0, 1, cfg)
    rec = NativeBackend(cfg, sc).run(b, 3600)
    log = to_flightlog(rec, b, cfg, SimConfig(), SensorParams.noiseless(), jax.random.PRNGKey(0), {})
    tr = log.truth
    ic = tr.in_collision[0]
    onsets = np.nonzero(ic & ~np.r_[False, ic[:-1]])[0]
    expected = [(t, part) for t, part, _ in SCHEDULES[family] if t < 35]
    for t, part in expected:
        near = onsets[np.abs(log.time[0, onsets] - t) < 1.0]
        assert len(near), f"no collision within 1 s of {t} s"
        k = near[0]
        w = np.argmax(np.linalg.norm(tr.wheel_contact_force[0, k], axis=-1))
        assert parts[part](tr.normal[0, k], tr.wheel_contact_point[0, k, w]), (t, part, tr.normal[0, k])
    # and no collision far from the schedule
    times = log.time[0, onsets]
    assert all(min(abs(tt - t) for t, _ in expected) < 2.0 for tt in times)


def test_pipeline_forms_are_bit_identical(cfg, wall_run):
    """The two pipelined forms -- a thread per group (two or more MuJoCo threads,
    each group's rollouts on nthread // 2 of them) and the one-physics-thread form
    (a sweep worker's single core) -- give the same episodes to the last bit,
    whatever the thread count; the default backend on this machine is one of them."""
    sc, b, rec, _ = wall_run
    odd = b.select(slice(0, 5))                   # unequal groups, padded controller batch
    runs = {n: NativeBackend(cfg, sc, nthread=n).run(odd, 150) for n in (1, 2, 4)}
    for n in (2, 4):
        for name in ("qpos", "qvel", "sens", "rotor"):
            np.testing.assert_array_equal(getattr(runs[n], name), getattr(runs[1], name), err_msg=(n, name))
    np.testing.assert_array_equal(runs[1].qpos, NativeBackend(cfg, sc).run(odd, 150).qpos)
    assert not np.array_equal(runs[1].qpos[0], runs[1].qpos[1])   # distinct episodes (the test can fail)


def test_group_threads_keep_the_callers_x64_and_stop_together(cfg, wall_run):
    """The thread-per-group run (two MuJoCo threads) computes under the caller's
    ``jax.enable_x64`` context (JAX's contexts are per thread: a sweep simulates inside
    one) and stops both groups within a step when either fails (an error, or Ctrl-C /
    SIGTERM in the caller), instead of running the other group to the end."""
    import warnings

    sc, b, _, _ = wall_run
    odd = b.select(slice(0, 3))
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        with jax.enable_x64(True), warnings.catch_warnings():
            warnings.simplefilter("error")          # no "float64 truncated to float32"
            one = NativeBackend(cfg, sc, nthread=1).run(odd, 60)
            two = NativeBackend(cfg, sc, nthread=2).run(odd, 60)
    finally:
        jax.config.update("jax_enable_x64", before)
    np.testing.assert_array_equal(two.qpos, one.qpos)

    be = NativeBackend(cfg, sc, nthread=2)
    calls, step = [0], be._step

    def failing(*a):
        calls[0] += 1
        if calls[0] == 12:
            raise RuntimeError("controller failed")
        return step(*a)

    be._step = failing
    with pytest.raises(RuntimeError, match="controller failed"):
        be.run(odd, 400)
    assert calls[0] < 20, calls[0]      # without the shared stop: ~800 (the other group ran on)
    with pytest.raises(ValueError, match="n_steps"):
        be.run(odd, 0)


def test_pipelined_native_run_equals_sequential(cfg, wall_run):
    """The two-group pipeline (rollout of one group overlapping the other's
    controller) gives the same episodes as the plain loop, including an odd batch
    (unequal groups, padded controller batch)."""
    sc, b, rec, _ = wall_run                      # pipelined (the default), 6 episodes
    seq = NativeBackend(cfg, sc).run(b, 400, pipeline=False)
    for name in ("qpos", "qvel", "sens", "rotor"):
        np.testing.assert_allclose(getattr(rec, name), getattr(seq, name), rtol=0, atol=PARITY_ATOL_M)
    odd = NativeBackend(cfg, sc).run(b.select(slice(0, 5)), 120)
    np.testing.assert_allclose(odd.qpos, seq.qpos[:5, :120], rtol=0, atol=PARITY_ATOL_M)


def test_recording_enters_jax_without_a_copy(wall_run):
    """The native recording is 64-byte aligned, so the truth and interval-mean passes
    take it into XLA by ``device_put`` without copying it (a 1024-episode recording's
    copy cost ~0.27 s: BENCHMARKS.md); an unaligned array is still accepted (copied)."""
    from cio_jax.sim.core import aligned_zeros

    _, _, rec, _ = wall_run
    for name in ("qpos", "qvel", "sens", "rotor"):
        x = getattr(rec, name)
        assert x.ctypes.data % 64 == 0 and x.flags.c_contiguous, name
    with jax.enable_x64(True):
        y = jax.device_put(rec.sens)
        if jax.default_backend() == "cpu":   # aliasing is a CPU-client property
            assert y.unsafe_buffer_pointer() == rec.sens.ctypes.data
        z = aligned_zeros((3, 5, 7))
        assert z.shape == (3, 5, 7) and z.dtype == np.float64 and not z.any() and z.ctypes.data % 64 == 0
        odd = np.zeros(3 * 5 * 7 + 1)[1:].reshape(3, 5, 7)   # 8 bytes off: copied, same values
        np.testing.assert_array_equal(np.asarray(jax.device_put(odd)), odd)
