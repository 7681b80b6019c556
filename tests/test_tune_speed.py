"""cio_jax.tuning's compiled programs: one forward-pass shape per run (padded chunks),
and the programs exported to disk and loaded by a later run without tracing
(``cio_jax.tuning.cache``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.ekf import EkfConfig, default_params, simulate_model
from cio_jax.tuning import (
    TuneSettings, TuneSpace, data_from_simulation, eval_runner, loss_from_terms, make_optimizer, tune,
)
from cio_jax.tuning import cache, program
from cio_jax.tuning.data import pad_episodes
from cio_jax.tuning.tune import eval_chunks, eval_terms

#: a small model-matched batch: 5 episodes (4 training, 1 validation), 300 steps
E, T = 5, 300
CFG = EkfConfig(contact="none", use_attitude=True, gravity_coupling=True)
SPEC = TuneSpace(("Q", "R_gyro"))
P0 = np.eye(15) * 1e-4
#: a padded, chunked pass against one pass of every episode: the lanes are independent
#: (elementwise arithmetic along the episode axis), so only the last bits may differ
PAD_RTOL = 1e-12
#: an exported-and-loaded step against the freshly traced one
EXPORT_RTOL = 1e-12


@pytest.fixture(scope="module")
def data():
    d = simulate_model(jax.random.PRNGKey(3), T, E, Q=np.eye(15) * 0.01, x0=np.zeros(15), P0=P0,
                       gyro_std=0.02, accel_std=0.05, attitude_std=0.02)
    return data_from_simulation(d, P0=P0)


def test_padded_chunked_evaluation_equals_one_pass(data):
    runner = eval_runner(CFG, ())
    base = default_params(jnp.float64)
    whole = runner(base, data, None)
    for size in (2, 3):   # 3 chunks (the last padded with a copy), 2 chunks (the last padded with 1)
        chunks = eval_chunks(data, size)
        assert all(c.n_episodes == size for c, _ in chunks) and sum(n for _, n in chunks) == E
        parts = eval_terms(runner, base, chunks)
        for a, b in zip(parts, whole):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=PAD_RTOL, atol=0)
        np.testing.assert_allclose(float(loss_from_terms("nll", parts, 0)), float(loss_from_terms("nll", whole, 0)),
                                   rtol=PAD_RTOL)
    assert pad_episodes(data, E) is data


def test_exported_step_is_loaded_by_a_second_run_and_gives_the_same_loss(data, tmp_path, monkeypatch):
    pytest.importorskip("flatbuffers")   # jax.export's serialization (without it: plain jit, STATS["fallbacks"])
    monkeypatch.setattr(cache, "EXPORT_DIR", str(tmp_path))
    opt = make_optimizer("adam", 0.05, 3)
    s = TuneSettings(loss="nll", spec=SPEC, steps=3, batch=2, optimizer=opt, eval_every=3)
    fresh = tune(CFG, data, s)                       # traced, exported, written
    assert fresh.program.traces == 1 and any(tmp_path.iterdir())
    before = dict(cache.STATS)
    program.step_program.cache_clear()               # a new process: no program in memory
    program.eval_runner.cache_clear()
    again = tune(CFG, data, s)
    assert again.program is not fresh.program
    assert again.program.traces == 0                 # the step was loaded, not traced
    assert cache.STATS["hits"] - before["hits"] == 2   # the step and the forward pass
    assert cache.STATS["misses"] == before["misses"]
    np.testing.assert_allclose(again.history["loss_train"], fresh.history["loss_train"], rtol=EXPORT_RTOL)
    np.testing.assert_allclose(again.history["eval_validation"], fresh.history["eval_validation"], rtol=EXPORT_RTOL)
    # and against the plain jit (no export directory): the same numbers
    monkeypatch.setattr(cache, "EXPORT_DIR", None)
    program.step_program.cache_clear()
    program.eval_runner.cache_clear()
    plain = tune(CFG, data, s)
    np.testing.assert_allclose(plain.history["loss_train"], fresh.history["loss_train"], rtol=EXPORT_RTOL)
