"""cio_jax.tuning.crops: the tuning gradient of long episodes from time crops started
at the full forward pass's states (docs/tuning.md, "Long episodes: time crops")."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from cio_jax.ekf import EkfConfig, default_params, run_batch, simulate_model
from cio_jax.tuning import (
    TuneSettings, TuneSpace, TuningError, data_from_simulation, init_theta, make_optimizer, node_data, pad_time,
    run_terms, tune,
)
from cio_jax.tuning.crops import CROP_AUTO_MIN, crop_batch, crop_plan, crop_start, draw_crops
from cio_jax.tuning import ident
from cio_jax.tuning.ident import tune_identified
from cio_jax.tuning.program import _objective, states_runner

#: robot_localization's node, as ``cio tune --out`` tunes it
CFG = EkfConfig(contact="none", use_attitude=False, node=True)
SPEC = TuneSpace(("Q", "R_gyro", "R_accel"))
SEG, T, E = 50, 400, 2
P0 = np.eye(15) * 1e-4
#: float64 sums of the same terms in another order / the same program traced twice
REL = 1e-10


@pytest.fixture(scope="module")
def data():
    Q = np.diag([0.01] * 9 + [0.01] * 3 + [1.0] * 3)
    d = simulate_model(jax.random.PRNGKey(3), T, E, Q=Q, x0=np.zeros(15), P0=P0, gyro_std=0.01, accel_std=0.1,
                       attitude_std=0.01)
    return pad_time(node_data(CFG, data_from_simulation(d, P0=P0, with_attitude=False)), SEG)


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def test_crop_start_states_are_the_full_pass_states(data):
    params = default_params()
    _, states = states_runner(CFG, (), SEG)(params, data, None)
    out = jax.jit(lambda p, d: run_batch(dataclasses.replace(CFG, store_cov=True), p, d.inputs, d.x0, d.P0))(
        params, data)
    e = np.array([0, 1, 1, 0], np.int32)
    seg = np.array([0, 1, 3, 7], np.int32)
    st = crop_start(states, e, seg)
    for k, (ei, si) in enumerate(zip(e, seg)):
        s = si * SEG
        x_ref = data.x0[ei] if s == 0 else out.x[ei, s - 1]     # the state before sample s
        P_ref = data.P0[ei] if s == 0 else out.P[ei, s - 1]
        assert _rel(st.x[:, k], x_ref) < REL
        assert _rel(st.P[..., k], P_ref) < REL


def test_crops_tiling_an_episode_sum_to_its_terms(data):
    """Crops that tile each episode, each started at the stored state (node carry
    included), add up to the whole pass's sums: the states and the cutting are right."""
    params = default_params()
    full, states = states_runner(CFG, (), SEG)(params, data, None)
    L = 2 * SEG
    n = T // L
    e = np.repeat(np.arange(E), n).astype(np.int32)
    seg = np.tile(np.arange(n) * (L // SEG), E).astype(np.int32)
    t = jax.jit(lambda p, d: run_terms(CFG, p, crop_batch(d, e, seg * SEG, L), start=crop_start(states, e, seg)))(
        params, data)
    for f in ("nll", "n_meas", "nis"):
        per_episode = np.asarray(getattr(t, f)).reshape(E, n).sum(axis=1)
        assert _rel(per_episode, getattr(full, f)) < REL, f


def test_full_length_crop_gradient_is_the_full_gradient(data):
    base = default_params()
    theta = init_theta(SPEC, base, None)
    full = jax.jit(jax.value_and_grad(lambda th: _objective(CFG, SPEC, "nll", (), SEG)(th, base, data)))
    v_full, g_full = full(theta)
    _, states = states_runner(CFG, (), SEG)(base, data, None)
    crop = _objective(CFG, SPEC, "nll", (), SEG, (T, 0, SEG))
    args = (data, states, np.arange(E, dtype=np.int32), np.zeros(E, np.int32))
    v_crop, g_crop = jax.jit(jax.value_and_grad(lambda th: crop(th, base, args)))(theta)
    assert abs(float(v_crop) - float(v_full)) < REL * abs(float(v_full))
    assert _rel(ravel_pytree(g_crop)[0], ravel_pytree(g_full)[0]) < REL


def test_burn_in_drops_the_first_samples_from_the_sums(data):
    params = default_params()
    _, states = states_runner(CFG, (), SEG)(params, data, None)
    e, seg = np.array([0], np.int32), np.array([2], np.int32)
    L, burn = 3 * SEG, SEG
    run = lambda b, s, n: run_terms(CFG, params, crop_batch(data, e, s * SEG, n),  # noqa: E731
                                    start=crop_start(states, e, s), burn=b)
    burnt = run(burn, seg, L)
    later = run(0, seg + 1, L - burn)             # the same samples, started where the burn-in ends
    assert _rel(burnt.n_meas, later.n_meas) == 0.0
    # the same filter states (the burn-in ran at the stored state's θ): the same sums
    assert _rel(burnt.nll, later.nll) < REL


def test_draw_crops_stay_inside_the_episodes():
    rng = np.random.default_rng(0)
    e, seg = draw_crops(rng, 3, 1000, 100, 300, 50)
    assert e.min() >= 0 and e.max() <= 2
    assert seg.min() >= 0 and (seg * 100 + 300).max() <= 1000
    e, seg = draw_crops(rng, 2, 1000, 100, 300, 4)      # 16 crops to choose from: no repeats
    assert len(set(zip(e.tolist(), seg.tolist()))) == 4


def test_crop_plan_choices_and_errors():
    assert crop_plan("auto", CROP_AUTO_MIN - 100, 100, 300, 100, True, True) is None     # short: full
    assert crop_plan("auto", CROP_AUTO_MIN, 100, 300, 100, True, True) == (300, 100, 100)
    assert crop_plan("auto", 20000, 100, 300, 100, False, True) is None                  # L-BFGS: full
    assert crop_plan("full", 20000, 100, 300, 100, True, True) is None
    with pytest.raises(TuningError) as ei:
        crop_plan("crops", 20000, 100, 300, 100, False, True)
    assert ei.value.field == "gradient" and "L-BFGS" in str(ei.value)
    with pytest.raises(TuningError) as ei:
        crop_plan("crops", 20000, 100, 300, 300, True, True)
    assert ei.value.field == "crop_burn"
    with pytest.raises(TuningError) as ei:
        TuneSettings(gradient="cropped").check()
    assert ei.value.field == "gradient"


CROP_SETTINGS = TuneSettings(loss="nll", spec=SPEC, steps=12, validation=0.5, eval_every=4, segment=SEG,
                             gradient="crops", crops=4, crop_length=2 * SEG, crop_burn=SEG // 2, crop_refresh=3,
                             crop_batches=1, optimizer=make_optimizer("adam", 0.1, 12))


def test_tune_on_crops_lowers_the_validation_loss_and_repeats(data):
    res = tune(CFG, data, CROP_SETTINGS)
    assert res.program.crop == (2 * SEG, SEG // 2, SEG)
    h = res.history
    assert min(h["eval_validation"]) < h["eval_validation"][0]
    again = tune(CFG, data, CROP_SETTINGS)                  # same seed: the same crops, the same numbers
    assert again.history["eval_validation"] == h["eval_validation"]
    assert again.program.traces == res.program.traces      # no second tracing in the process


def test_crops_refresh_at_the_evaluations_by_default(data, monkeypatch):
    """crop_refresh None: the crops start from the states of the last evaluation's pass
    (every eval_every steps), so the run's forward passes are its evaluations only."""
    from cio_jax.tuning import cache

    calls = []
    orig = cache.CachedProgram.__call__

    def counting(self, *a):
        calls.append(self.name)
        return orig(self, *a)

    monkeypatch.setattr(cache.CachedProgram, "__call__", counting)
    s = dataclasses.replace(CROP_SETTINGS, crop_refresh=None)
    res = tune(CFG, data, s)
    n_evals = len(res.history["eval_step"])
    assert res.history["eval_step"] == [0, 4, 8, 12]
    assert calls.count("tune-states") == n_evals
    calls.clear()
    tune(CFG, data, dataclasses.replace(s, crop_refresh=3))     # refreshes at steps 4, 7, 10 run passes of their own
    assert calls.count("tune-states") == n_evals + 3


def test_short_episodes_keep_the_full_gradient(data):
    res = tune(CFG, data, dataclasses.replace(CROP_SETTINGS, gradient="auto", steps=2))
    assert res.program.crop is None


@pytest.mark.parametrize("skip", [False, True])
def test_identifiability_on_crops_holds_what_has_no_information(data, monkeypatch, skip):
    """Position, attitude and velocity noise: no IMU innovation depends on them in the
    node (gravity removed before the update): exactly zero gradient, held, not
    differenced; the second run is skipped only when asked (the held entries never moved)."""
    monkeypatch.setattr(ident, "SKIP_UNMOVED_RETUNE", skip)
    res, rep = tune_identified(CFG, data, CROP_SETTINGS)
    zero = np.asarray(res.zero_gradient["Q"])
    assert zero[:9].all() and not zero[9:].any()
    assert sorted(rep["held"]) == sorted(f"Q[{i}]" for i in range(9))
    assert rep["retuned"] is (not skip)
    assert rep["analysis"]["names"] == [f"Q[{i}]" for i in range(9, 15)] + [f"R_accel[{i}]" for i in range(3)] + \
        [f"R_gyro[{i}]" for i in range(3)]
