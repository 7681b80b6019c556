"""cio_jax.tuning: covariance tuning through the EKF.

The expensive part is compiling the gradient of the 15-state filter's scan; the
tests share one tuned result (module fixture) and reuse its compiled functions.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.ekf import (
    EkfConfig, bouncing_log, default_params, params_from_ros_yaml, ros_yaml, rpy_from_quat, run_batch, simulate_bouncing,
    simulate_model,
)
from cio_jax.io import FlightLog, read_log, write_log
from cio_jax.pipeline import events_from_truth
from cio_jax.tuning import (
    LOSSES, NonFiniteLoss, TuneSpace, TuneOptions, TuneSettings, TuningError, apply_theta, allan_noise, auto_loss,
    consistency_scale, data_from_log, data_from_simulation, init_theta, evaluate_params, load_params, loss_from_terms,
    make_optimizer, metrics_from_terms, params_from_noise, provenance, run_terms, scale_covariances, split_episodes,
    stillness, tune, tune_log,
)

# Model-matched truth: robot_localization's model driven by w ~ N(0, dt Q), IMU
# noise different from default_params' so that recovering it means something.
# Each state's random walk per step (dt·Q) equals its sensor's variance (q/r = 1,
# where both are best identified), and the attitude stays far from the Euler
# singularity over the 5 s episodes (the EKF's linearisation holds).
Q_TRUE = np.array([0.01] * 3 + [0.01] * 3 + [0.05] * 3 + [0.01] * 3 + [1.0] * 3)
GYRO_STD, ACCEL_STD, ATT_STD = 0.01, 0.1, 0.01
#: the start: robot_localization's Q and sensor noise far from the truth
START = dict(gyro_std=0.03, accel_std=0.03, attitude_std=0.03)
CFG = EkfConfig(contact="none", use_attitude=True, gravity_coupling=True)
SPEC = TuneSpace(("Q", "R_gyro", "R_accel", "R_attitude"))
#: recovered / true within this for every identifiable entry
REL_TOL = 0.10
#: Q entries the innovations see: attitude, rates, accelerations.  Position and
#: velocity are never measured and feed back into nothing measured: their NLL
#: gradient is exactly zero (docs/tuning.md).
IDENTIFIABLE_Q = list(range(3, 6)) + list(range(9, 15))
P0 = np.eye(15) * 1e-4


E, T = 16, 500
#: L-BFGS converges in ~15 steps here (the NLL moves < 1e-6 relative after step
#: 15, and Q, R agree with a 50-step run to 0.1 %): 20 steps with a relative
#: early-stop tolerance are enough (the test's cost is the gradient's compilation
#: plus these steps)
L_BFGS_STEPS, STOP_TOL = 20, 1e-6
SETTINGS = TuneSettings(loss="nll", spec=SPEC, steps=L_BFGS_STEPS, batch=None, optimizer=make_optimizer("lbfgs"),
                        validation=0.0, eval_every=5, patience=2, tol=STOP_TOL, segment=100)


def _episodes(key):
    d = simulate_model(jax.random.PRNGKey(key), T, E, Q=np.diag(Q_TRUE), x0=np.zeros(15), P0=P0,
                       gyro_std=GYRO_STD, accel_std=ACCEL_STD, attitude_std=ATT_STD)
    return data_from_simulation(d, P0=P0)


@pytest.fixture(scope="module")
def matched():
    """Maximum likelihood (L-BFGS on the innovation NLL) on all 16 episodes,
    from the defaults; the held-out episodes are a separate draw (same shape:
    no recompilation)."""
    data = _episodes(7)
    base = default_params(**START)
    res = tune(CFG, data, SETTINGS, base=base)
    return data, base, res, _episodes(8)


def test_ml_recovers_true_q_and_r_diagonals(matched):
    data, base, res, held = matched
    q = np.diag(np.asarray(res.params.Q))
    ratio_q = q[IDENTIFIABLE_Q] / Q_TRUE[IDENTIFIABLE_Q]
    assert np.all(np.abs(ratio_q - 1) < REL_TOL), ratio_q
    for name, std in (("R_gyro", GYRO_STD), ("R_accel", ACCEL_STD), ("R_attitude", ATT_STD)):
        r = np.diag(np.asarray(getattr(res.params, name))) / std**2
        assert np.all(np.abs(r - 1) < REL_TOL), (name, r)
    # the unobservable entries keep their starting values (zero gradient)
    q0 = np.diag(np.asarray(base.Q))
    np.testing.assert_allclose(q[[0, 1, 2, 6, 7, 8]], q0[[0, 1, 2, 6, 7, 8]], rtol=1e-12)
    # and the starting point was far: Q off by more than 2x somewhere, R by 9x
    assert np.max(np.abs(np.log(q0[IDENTIFIABLE_Q] / Q_TRUE[IDENTIFIABLE_Q]))) > np.log(2)
    assert float(base.R_gyro[0, 0]) / GYRO_STD**2 > 8 and ACCEL_STD**2 / float(base.R_accel[0, 0]) > 8


def test_tuning_improves_validation_loss_over_defaults(matched):
    data, base, res, held = matched
    h = res.history
    assert all(np.isfinite(h["loss_train"])) and h["eval_train"][-1] < h["eval_train"][0]
    # the evaluations' own time (bench_tune's optimiser-only time to reach): cumulative,
    # positive, and inside the wall time since the start at every evaluation
    cost, wall = np.asarray(h["eval_cost_s"]), np.asarray(h["eval_wall_s"])
    assert len(cost) == len(h["eval_step"]) and cost[0] > 0 and np.all(np.diff(cost) > 0)
    assert np.all(cost < wall) and np.all(np.diff(wall) >= np.diff(cost))
    m_tuned = evaluate_params(CFG, res.params, held)
    m_def = evaluate_params(CFG, base, held)
    assert m_tuned["nll"] < m_def["nll"] - 0.05          # nats per measurement, on unseen episodes
    assert abs(m_tuned["nis_per_dof"] - 1) < abs(m_def["nis_per_dof"] - 1)
    # the split used by validation-based early stopping: disjoint, seeded, complete
    tr, va = split_episodes(10, 0.2, seed=3)
    assert len(va) == 2 and sorted(set(tr) | set(va)) == list(range(10)) and not set(tr) & set(va)
    assert np.array_equal(split_episodes(10, 0.2, seed=3)[1], va)


def test_optimiser_step_compiles_once(matched):
    """Every step runs the one compiled program: optax's L-BFGS state starts with a
    weak-typed counter that the step returns strong, which would recompile the whole
    gradient program on the second step (15 s here) unless ``tune`` makes it strong."""
    _, _, res, _ = matched
    assert res.n_steps_run > 2
    assert res.program.traces == 1 and res.program.step._cache_size() == 1


def test_tuned_covariances_positive_definite(matched):
    _, _, res, _ = matched
    for name in ("Q", "R_gyro", "R_accel", "R_attitude"):
        assert np.linalg.eigvalsh(np.asarray(getattr(res.params, name))).min() > 0
    # by construction, for any θ, in both forms (extreme values included)
    rng = np.random.default_rng(0)
    base = default_params()
    for form in ("diag", "chol"):
        spec = TuneSpace(("Q", "R_gyro", "R_accel", "R_contact", "var_normal", "P0"), form, form)
        th0 = init_theta(spec, base, np.eye(15))
        # (θ ± 3 spans variances over e^±12 and more with the off-diagonal terms;
        # far beyond that float64 itself cannot tell a PD matrix from a singular one)
        for scale in (1.0, 3.0):
            th = {k: v + scale * rng.standard_normal(v.shape) for k, v in th0.items()}
            p, P0t = apply_theta(spec, th, base)
            for M in (p.Q, p.R_gyro, p.R_accel, p.R_contact, P0t):
                M = np.asarray(M)
                np.testing.assert_array_equal(M, M.T)
                assert np.all(np.isfinite(np.linalg.cholesky(M)))      # raises LinAlgError if not PD
            assert float(p.var_normal) > 0
    # chol form round-trips a full block
    spec = TuneSpace(("R_accel",), "diag", "chol")
    A = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 0.5]])
    p, _ = apply_theta(spec, init_theta(spec, base._replace(R_accel=jnp.asarray(A))), base)
    np.testing.assert_allclose(np.asarray(p.R_accel), A, rtol=1e-12)


def test_nan_loss_is_reported_not_continued(matched):
    data, base, res, held = matched
    bad = data._replace(x0=data.x0.at[:, 4].set(jnp.nan))    # every episode's pitch
    with pytest.raises(NonFiniteLoss, match="nan") as err:
        tune(CFG, bad, SETTINGS, base=base)
    assert err.value.result is not None and err.value.result.n_steps_run == 0
    with pytest.raises(TuningError, match="positive definite"):
        init_theta(SPEC, base._replace(R_gyro=base.R_gyro.at[0, 0].set(-1.0)))
    with pytest.raises(TuningError, match="subset of") as err:
        tune(CFG, data, TuneSettings(spec=TuneSpace(("Q", "bogus"))))
    assert err.value.field == "tune"
    with pytest.raises(TuningError, match="needs truth") as err:
        tune(CFG, data._replace(truth=jnp.full_like(data.truth, jnp.nan)), TuneSettings(loss="truth-nll"))
    assert (err.value.field, err.value.value) == ("loss", "truth-nll")
    with pytest.raises(TuningError, match="expected one of") as err:
        tune(CFG, data, TuneSettings(loss="bogus"))
    assert err.value.field == "loss"


def test_yaml_export_parses_225_entries_and_round_trips(matched, tmp_path):
    yaml = pytest.importorskip("yaml")
    data, base, res, held = matched
    P0t = np.asarray(data.P0[0])
    for layout in ("ros2", "ros1"):
        text = ros_yaml(res.params, P0t, layout=layout, use_attitude=True, header="test")
        doc = yaml.safe_load(text)
        p = doc["ekf_filter_node"]["ros__parameters"] if layout == "ros2" else doc
        assert len(p["process_noise_covariance"]) == 225 and len(p["initial_estimate_covariance"]) == 225
        assert p["imu0_config"][3:6] == [True] * 3 and p["imu0_config"][9:15] == [True] * 6
        params2, P02, use_att = params_from_ros_yaml(text)
        assert use_att
        for a, b in zip(res.params, params2):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(P02), P0t)
    # same filter: identical outputs on held-out episodes
    assert evaluate_params(CFG, res.params, held) == evaluate_params(CFG, params2, held)
    # provenance JSON → the loader used by `cio evaluate --params`
    prov = provenance(res, data=data, source="test")
    path = tmp_path / "tuned.json"
    path.write_text(json.dumps(prov, allow_nan=False))
    loaded, P0l, cfg = load_params(path)
    for a, b in zip(res.params, loaded):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert prov["split"]["validation"] == [int(i) for i in res.validation_idx]
    assert len(prov["data"]["sha256"]) == 64 and prov["versions"]["jax"]
    assert cfg["use_attitude"] is True and prov["loss"] == "nll"


def test_every_loss_has_finite_nonzero_gradients():
    """Small bouncing episodes with collision updates: all five losses, one
    compilation (the Jacobian of the stacked losses)."""
    d = simulate_bouncing(jax.random.PRNGKey(3), 80, 2, mode="flying")
    c, n = events_from_truth(np.asarray(d["in_collision"]), np.asarray(d["normal"]))
    c = c.copy()
    c[:, [30, 60]] = True
    n = n.copy()
    n[:, [30, 60]] = [1.0, 0.0, 0.0]
    data = data_from_simulation(d, P0=np.eye(15) * 1e-4, collision=c, normal=n)
    data = data._replace(truth=data.truth.at[..., 12:].set(jnp.nan))    # like a log: no acceleration truth
    cfg = EkfConfig(contact="parallel", use_attitude=True)
    spec = TuneSpace(("Q", "R_gyro", "R_accel", "R_attitude", "R_contact"), "diag", "chol")
    base = default_params()
    th = init_theta(spec, base)

    def losses(th):
        p, _ = apply_theta(spec, th, base)
        t = run_terms(cfg, p, data, truth_idx=tuple(range(12)), segment=40)
        return jnp.stack([loss_from_terms(name, t, 12) for name in LOSSES])

    J = jax.jit(jax.jacrev(losses))(th)
    for name, g in J.items():
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), name
        for i, loss in enumerate(LOSSES):
            # robot_localization's model (v' = a) with the AHRS attitude removing
            # gravity: the velocity never sees the gyro or the attitude update
            # (exact zeros)
            if loss == "mse" and name in ("R_gyro", "R_attitude"):
                continue
            assert np.max(np.abs(g[i])) > 0, (loss, name)


def test_allan_noise_reads_white_noise_and_init_applies_it():
    rng = np.random.default_rng(0)
    dt, T = 0.005, 40000
    t = np.arange(T) * dt
    arw, vrw = 0.003, 0.02
    gyro = arw / np.sqrt(dt) * rng.standard_normal((T, 3))
    accel = vrw / np.sqrt(dt) * rng.standard_normal((T, 3)) + [0.0, 0.0, 9.81]
    r = allan_noise(t, gyro, accel, start=0.0, end=1e9)
    np.testing.assert_allclose(r["summary"]["angle_random_walk_rad_per_sqrt_s"], arw, rtol=0.05)
    np.testing.assert_allclose(r["summary"]["velocity_random_walk_m_per_s_per_sqrt_s"], vrw, rtol=0.05)
    np.testing.assert_allclose(r["ekf"]["R_gyro"], arw**2 / dt, rtol=0.1)
    p = params_from_noise(json.loads(json.dumps(r)), default_params())
    np.testing.assert_allclose(np.diag(np.asarray(p.R_accel)), r["ekf"]["R_accel"])
    # the Q entries are lower bounds: raised to them where the base is below, kept where above
    q_base = np.diag(np.asarray(default_params().Q))
    np.testing.assert_array_equal(np.diag(np.asarray(p.Q))[9:12], np.maximum(q_base[9:12], r["ekf"]["Q_rate"]))
    assert np.all(q_base[9:12] > np.asarray(r["ekf"]["Q_rate"]))    # here the defaults are above: kept
    low = default_params()._replace(Q=default_params().Q * 1e-9)
    p_low = params_from_noise(json.loads(json.dumps(r)), low)
    np.testing.assert_allclose(np.diag(np.asarray(p_low.Q))[9:12], r["ekf"]["Q_rate"])   # raised to the bounds
    np.testing.assert_array_equal(np.diag(np.asarray(p_low.Q))[:9], np.diag(np.asarray(low.Q))[:9])
    with pytest.raises(TuningError, match="selects") as err:
        allan_noise(t, gyro, accel, start=5.0, end=5.01)
    assert (err.value.field, err.value.value) == ("static", "5:5.01")
    # the span analysed is reported: the whole log for a request reaching past it
    # (flagged), the samples' own span for one inside it (not flagged)
    assert r["segment_clipped"] and r["segment_used"] == pytest.approx([0.0, T * dt])
    inner = allan_noise(t, gyro, accel, start=10.0, end=60.0)
    assert not inner["segment_clipped"] and inner["segment_used"] == pytest.approx([10.0, 60.0])
    # the stillness check: white noise (even this noisy gyro, 10 deg/sqrt(h)) is static;
    # a 5-degree rocking at 0.5 Hz or a slow 3-degree tilt of the accelerometer is not
    assert r["stillness"]["static"], r["stillness"]
    rock = gyro + np.c_[np.radians(5.0) * np.pi * np.cos(np.pi * t), 0 * t, 0 * t]
    st = stillness(t, rock, accel)
    assert not st["static"] and st["max_rotation_deg"] > 2 * st["thresholds"]["rotation_deg"], st
    tilt = accel + np.c_[9.81 * np.sin(np.radians(3.0) * np.sin(0.2 * np.pi * t)), 0 * t, 0 * t]
    st = stillness(t, gyro, tilt)
    assert not st["static"] and st["accel_window_mean_spread_m_s2"] > st["thresholds"]["accel_m_s2"], st
    # the windows cover the whole segment: motion in its last 0.8 s is seen; a segment
    # shorter than two windows is still cut in two (a tilt in its second half is seen)
    tail = gyro.copy()
    tail[t > t[-1] - 0.8, 0] += 0.5
    assert not stillness(t, tail, accel)["static"]
    short = t < 1.9
    late_tilt = accel[short] + np.c_[9.81 * np.sin(np.radians(3.0) * (t[short] > 0.95)), 0 * t[short], 0 * t[short]]
    assert stillness(t[short], gyro[short], accel[short])["static"]
    assert not stillness(t[short], gyro[short], late_tilt)["static"]
    bad = gyro.copy()
    bad[100, 1] = np.nan
    with pytest.raises(Exception, match="gyro: 1 non-finite"):
        allan_noise(t, bad, accel, start=0.0, end=1e9)


def test_cli_noise_writes_init_json_and_plot(tmp_path, capsys):
    rng = np.random.default_rng(1)
    dt, T = 0.01, 6000
    t = np.arange(T)[None] * dt
    gyro = 0.002 / np.sqrt(dt) * rng.standard_normal((1, T, 3))
    accel = 0.01 / np.sqrt(dt) * rng.standard_normal((1, T, 3)) + [0.0, 0.0, 9.81]
    path = tmp_path / "static.h5"
    write_log(path, FlightLog(time=t, accel=accel, gyro=gyro, mode=np.zeros((1, T), np.int8), source="synthetic"))
    out = tmp_path / "noise.json"
    assert main(["noise", str(path), "--static", "0:60", "--out", str(out), "--plot", str(tmp_path)]) == 0
    doc = json.loads(out.read_text())
    np.testing.assert_allclose(doc["summary"]["angle_random_walk_rad_per_sqrt_s"], 0.002, rtol=0.1)
    assert (tmp_path / "allan.png").exists()
    params_from_noise(doc, default_params())
    assert "not static" not in capsys.readouterr().err
    assert main(["noise", str(path), "--static", "100:200"]) == 2
    assert "--static" in capsys.readouterr().err
    # a segment that moves: the figures are still printed, with a warning naming why
    gyro[0, :, 1] += 0.3 * np.sin(2 * np.pi * 0.3 * t[0])
    moving = tmp_path / "moving.h5"
    write_log(moving, FlightLog(time=t, accel=accel, gyro=gyro, mode=np.zeros((1, T), np.int8), source="synthetic"))
    assert main(["noise", str(moving), "--static", "0:60", "--json"]) == 0
    cap = capsys.readouterr()
    assert "is not static" in cap.err and "turned by up to" in cap.err
    assert json.loads(cap.out)["stillness"]["static"] is False


def quat_mul_z(q, yaw):
    """q (..., 4) turned by ``yaw`` about the world z axis."""
    r = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    w1, x1, y1, z1 = r
    w2, x2, y2, z2 = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def test_data_from_log_reads_truth_events_and_rolling():
    """The log path of `cio tune` (no compilation): truth states, collision
    events, the rolling flag for the ground constraint, and the no-truth start."""
    log = bouncing_log(jax.random.PRNGKey(2), 4, 400, with_attitude=True)
    d = data_from_log(log, events="truth", ground=True)
    assert d.truth.shape == (4, 400, 15) and d.x0.shape == (4, 15) and d.P0.shape == (4, 15, 15)
    np.testing.assert_array_equal(np.asarray(d.truth[..., 6:9]), log.truth.velocity)
    np.testing.assert_array_equal(np.asarray(d.x0[:, 0:3]), log.truth.position[:, 0])
    assert np.all(np.isnan(np.asarray(d.truth[..., 12:])))          # no acceleration truth in a log
    np.testing.assert_array_equal(np.asarray(d.inputs.rolling), np.asarray(log.mode) == 1)
    assert log.truth.in_collision.any() and (np.asarray(log.mode) == 1).any()
    assert np.asarray(d.inputs.collision).any()
    assert data_from_log(log, events="truth").inputs.rolling is None   # ground off: no flag
    blind = data_from_log(log, events="truth", use_truth=False)
    assert np.all(np.isnan(np.asarray(blind.truth)))
    np.testing.assert_array_equal(np.asarray(blind.x0[:, 6:9]), 0.0)  # starts at rest
    # ... at the AHRS attitude, heading included (the attitude update fuses yaw: a zero start
    # yaw against P0's 1e-6 rad^2 was an innovation of the whole heading at the first sample)

    turned = log.replace(attitude=np.asarray(quat_mul_z(log.attitude, 1.2)))
    b2 = data_from_log(turned, events="truth", use_truth=False)
    want = np.asarray(rpy_from_quat(jnp.asarray(turned.attitude[:, 0], jnp.float64)))
    np.testing.assert_allclose(np.asarray(b2.x0[:, 3:6]), want, atol=1e-12)
    b1 = data_from_log(log, events="truth", use_truth=False)
    dyaw = np.angle(np.exp(1j * (np.asarray(b2.x0[:, 5]) - np.asarray(b1.x0[:, 5]))))
    np.testing.assert_allclose(dyaw, 1.2, atol=1e-9)                  # the start follows the AHRS heading
    # per episode: one whose first attitude sample is missing is levelled (yaw 0); the others
    # still start at their AHRS attitude
    gap = np.array(turned.attitude)
    gap[0, 0] = np.nan
    b3 = data_from_log(turned.replace(attitude=gap), events="truth", use_truth=False)
    assert abs(float(b3.x0[0, 5])) < 1e-12
    np.testing.assert_array_equal(np.asarray(b3.x0[1:, 3:6]), np.asarray(b2.x0[1:, 3:6]))
    # cio tune's default loss (--loss auto): the velocity MSE (scale calibrated) where there is truth
    assert auto_loss(d) == "mse" and auto_loss(blind) == "nll"


def _bouncing_data(E=4, T=120):
    d = simulate_bouncing(jax.random.PRNGKey(5), T, E, mode="flying")
    c, n = events_from_truth(np.asarray(d["in_collision"]), np.asarray(d["normal"]))
    data = data_from_simulation(d, P0=np.eye(15) * 1e-4, collision=c, normal=n)
    return data._replace(truth=data.truth.at[..., 12:].set(jnp.nan))


#: x̂ under a common covariance scale: equal to rounding (float64)
SCALE_INVARIANCE_ATOL = 1e-9


def test_common_covariance_scale_leaves_the_estimate_and_scales_nees():
    """Q, every R and P0 times c: the same estimates, P times c, NEES divided by c;
    ``consistency_scale`` then gives ANEES = its degrees of freedom."""
    data = _bouncing_data()
    cfg = EkfConfig(contact="normal", use_attitude=True)
    p = default_params()
    c = 37.0
    ps = scale_covariances(p, c)
    assert float(ps.var_normal) == pytest.approx(c * float(p.var_normal))
    assert np.allclose(np.asarray(ps.Q), c * np.asarray(p.Q)) and np.allclose(np.asarray(ps.R_ground),
                                                                              c * np.asarray(p.R_ground))
    assert np.asarray(ps.gate_accel) == np.asarray(p.gate_accel)   # gates and limits untouched
    out = run_batch(cfg, p, data.inputs, data.x0, data.P0)
    outs = run_batch(cfg, ps, data.inputs, data.x0, data.P0 * c)
    np.testing.assert_allclose(np.asarray(outs.x), np.asarray(out.x), atol=SCALE_INVARIANCE_ATOL)
    np.testing.assert_allclose(np.asarray(outs.P), c * np.asarray(out.P), rtol=1e-8, atol=1e-12)
    tidx = tuple(range(12))
    m = metrics_from_terms(run_terms(cfg, p, data, truth_idx=tidx), 12)
    k = consistency_scale(m)
    t = run_terms(cfg, scale_covariances(p, k), data._replace(P0=data.P0 * k), truth_idx=tidx)
    mk = metrics_from_terms(t, 12)
    assert mk["anees"] == pytest.approx(12.0, rel=1e-6)
    assert mk["vel_rmse"] == pytest.approx(m["vel_rmse"], rel=1e-9)


def test_mse_tuning_calibrates_the_covariance_scale():
    """The velocity MSE is blind to the covariances' scale: tune(loss="mse") sets it so
    that the tuning episodes' ANEES is its dof (P0 is data, not scaled: close, not
    exact), and leaves the velocity error where the MSE put it."""
    data = _bouncing_data()
    cfg = EkfConfig(contact="normal", use_attitude=True)
    spec = TuneSpace(("Q", "R_accel", "var_normal"))
    s = TuneSettings(loss="mse", spec=spec, steps=3, batch=2, optimizer=make_optimizer("adam", 0.1, 3),
                     validation=0.25, eval_every=3, segment=40)
    res = tune(cfg, data, s)
    raw = tune(cfg, data, dataclasses.replace(s, calibrate_scale=False))
    assert raw.covariance_scale == 1.0 and res.covariance_scale != 1.0
    np.testing.assert_allclose(np.asarray(res.params.Q), res.covariance_scale * np.asarray(raw.params.Q), rtol=1e-12)
    tidx = tuple(range(12))
    mr = evaluate_params(cfg, raw.params, data, truth_idx=tidx)
    mc = evaluate_params(cfg, res.params, data, truth_idx=tidx)
    assert abs(np.log(mc["anees"] / 12.0)) < abs(np.log(mr["anees"] / 12.0))
    assert mc["anees"] == pytest.approx(12.0, rel=0.25)
    # only the scale moved: with the start's P0 scaled alike the estimate is the MSE's
    # (unscaled, the start differs: 3.7 % in velocity RMSE on these 1.2 s episodes,
    # 0.07 % on the 4 s default scenarios)
    ms = evaluate_params(cfg, res.params, data._replace(P0=data.P0 * res.covariance_scale), truth_idx=tidx)
    assert ms["vel_rmse"] == pytest.approx(mr["vel_rmse"], rel=1e-9)
    assert provenance(res)["covariance_scale"] == res.covariance_scale


def test_polish_is_lbfgs_from_the_adam_result_with_one_history():
    """tune(polish=N) is Adam, then L-BFGS started at Adam's (calibrated) result: the same
    parameters as the two runs made by hand, and one history whose steps, clocks and
    evaluation counts continue Adam's."""
    data = _bouncing_data()
    cfg = EkfConfig(contact="normal", use_attitude=True)
    spec = TuneSpace(("Q", "R_accel", "var_normal"))
    kw = dict(loss="mse", spec=spec, validation=0.25, segment=40)
    adam_s = TuneSettings(steps=3, batch=2, optimizer=make_optimizer("adam", 0.1, 3), eval_every=3, **kw)
    adam = tune(cfg, data, adam_s)
    lb = tune(cfg, data, TuneSettings(steps=4, batch=None, optimizer=make_optimizer("lbfgs"), eval_every=2,
                                      patience=3, **kw), base=adam.params)
    both = tune(cfg, data, dataclasses.replace(adam_s, polish=4))
    for f in ("Q", "R_accel", "var_normal"):
        np.testing.assert_array_equal(np.asarray(getattr(both.params, f)), np.asarray(getattr(lb.params, f)))
    assert both.covariance_scale == lb.covariance_scale
    n, h, ha, hl = adam.n_steps_run, both.history, adam.history, lb.history
    assert both.n_steps_run == n + lb.n_steps_run and h["step"] == ha["step"] + [n + k for k in hl["step"]]
    assert h["eval_step"] == ha["eval_step"] + [n + k for k in hl["eval_step"][1:]]
    assert h["eval_validation"] == ha["eval_validation"] + hl["eval_validation"][1:]
    assert np.all(np.diff(h["eval_wall_s"]) > 0) and np.all(np.diff(h["eval_cost_s"]) > 0)
    assert both.n_filter_evals == adam.n_filter_evals + lb.n_filter_evals
    assert both.best_step == (adam.best_step if lb.best_step == 0 else n + lb.best_step)
    assert provenance(both)["best_step"] == both.best_step
    # by validation, the polish is never worse than where it started
    assert min(hl["eval_validation"]) <= hl["eval_validation"][0]
    with pytest.raises(TuningError, match="expected an integer >= 0") as err:
        tune(cfg, data, TuneSettings(steps=3, polish=-1, **kw))
    assert err.value.field == "polish"
    # the default optimiser is Adam with the cosine schedule over the steps
    default = tune(cfg, data, TuneSettings(steps=3, batch=2, eval_every=3, **kw))
    explicit = tune(cfg, data, TuneSettings(steps=3, batch=2, eval_every=3, optimizer=make_optimizer("adam", 0.05, 3),
                                            **kw))
    assert default.history["loss_train"] == explicit.history["loss_train"]
    with pytest.raises(TuningError, match="expected adam or lbfgs") as err:
        make_optimizer("sgd")
    assert err.value.field == "optimizer"


def test_tune_log_window_splits_one_long_flight(tmp_path, capsys):
    """One long truth-less flight (the usual real log): without a window there is nothing to
    hold out (1 training / 0 validation episodes); ``window=1`` cuts it into 1-s windows,
    split into training and validation, reported in the summary."""
    rng = np.random.default_rng(4)
    T, dt = 650, 0.01
    t = (np.arange(T) * dt)[None]
    gyro = 0.01 * rng.standard_normal((1, T, 3))
    accel = 0.05 * rng.standard_normal((1, T, 3)) + [0.0, 0.0, 9.81]
    att = np.zeros((1, T, 4))
    att[..., 0], att[..., 3] = np.cos(0.4), np.sin(0.4)      # a heading of 0.8 rad
    path = tmp_path / "flight.h5"
    write_log(path, FlightLog(time=t, accel=accel, gyro=gyro, mode=np.zeros((1, T), np.int8), attitude=att,
                              source="synthetic"))
    report = tune_log(read_log(path), TuneOptions(steps=2, eval_every=1, segment=50, window=1.0))
    out = report.summary
    assert out["window"] == {"window_s": pytest.approx(1.0), "window_samples": 100, "n_windows": 6,
                             "dropped_samples_per_episode": 50}
    assert out["n_train"] + out["n_validation"] == 6 and out["n_validation"] >= 1
    assert out["metrics_on"] == "validation" and np.isfinite(out["loss_validation"])
    # the windows start at the AHRS heading, so the held-out NLL has no start-up spike
    assert out["nll_validation_default"] < 0
    # identifiability (docs/tuning.md): no update sees the position, so its process noise has no
    # information and is held at its default; the status word is one of the three
    assert {"Q[0]", "Q[1]", "Q[2]"} <= set(out["held"]) and out["held"]["Q[0]"]["why"] == "no information"
    assert out["status"] in ("converged", "not-converged", "unidentifiable")
    assert "Q[0]" not in out["identifiability"]["names"]
    assert out["loss"] == "nll" and report.exports == () and not report.has_truth
    # an option the log cannot serve: the library names the field and the value, the CLI the flag
    with pytest.raises(TuningError) as err:
        tune_log(read_log(path), TuneOptions(loss="truth-nll"))
    assert (err.value.field, err.value.value) == ("loss", "truth-nll")
    assert main(["tune", str(path), "--loss", "truth-nll", "--quiet"]) == 2
    assert "cio tune: error: --loss truth-nll: needs /truth (a reference trajectory" in capsys.readouterr().err
    assert main(["tune", str(path), "--window", "100", "--quiet"]) == 2
    assert "--window 100: expected between 2 samples" in capsys.readouterr().err
