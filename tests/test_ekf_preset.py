"""The robot_localization family's evaluation presets (docs/ekf.md, "The measured
preset"): the measured Q is the IMU-increment statistic it says, the preset puts it
where it says, ``cio evaluate --estimator ekf`` starts from the alignment with the
measured preset, the previous preset stays reachable by name, and bad options get
one line naming them."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.ekf import (AHRS_AID_RATE_HZ, AHRS_AID_TILT_STD, AHRS_AID_YAW_STD, default_params, measured_params,
                         measured_q, run_batch)
from cio_jax.errors import CioError
from cio_jax.io import FlightLog, Truth, write_log
from cio_jax.pipeline import EKF_PRESETS, ekf_preset, evaluate_log, evaluation_config
from cio_jax.sensors import SensorParams

DT = 0.01
SP = SensorParams.default()


def _random_walk_imu(E=8, T=4000, q_rate=0.02, q_acc=0.5, seed=0):
    """Gyro and accelerometer: random walks of rate q (Cov(Δx) = q dt) plus a constant
    bias plus the datasheet white noise density²/dt."""
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(T) * DT, (E, 1))
    w = np.cumsum(rng.normal(0, np.sqrt(q_rate * DT), (E, T, 3)), axis=1)
    a = np.cumsum(rng.normal(0, np.sqrt(q_acc * DT), (E, T, 3)), axis=1)
    gyro = w + 1e-3 + rng.normal(0, float(SP.gyro_density) / np.sqrt(DT), (E, T, 3))
    accel = a + [0.0, 0.0, 9.81] + rng.normal(0, float(SP.accel_density) / np.sqrt(DT), (E, T, 3))
    return t, gyro, accel


def test_measured_q_recovers_a_known_random_walk_rate():
    t, gyro, accel = _random_walk_imu()
    gyro[0, 5] = np.nan                                    # non-finite samples are left out
    mq = measured_q(t, gyro, accel)
    assert mq.dt == pytest.approx(DT)
    assert mq.gyro_var == pytest.approx(float(SP.gyro_density) ** 2 / DT)
    # 8 × 3999 increments per axis: the sample variance is within ~2 % (1σ); 8 % is 4σ
    np.testing.assert_allclose(mq.q_rate, 0.02, rtol=0.08)
    np.testing.assert_allclose(mq.q_accel, 0.5, rtol=0.08)
    # the noise term is removed: pure noise gives the floor, not 2σ²/dt
    t0, g0, a0 = _random_walk_imu(q_rate=0.0, q_acc=0.0, seed=1)
    mq0 = measured_q(t0, g0, a0)
    assert np.all(mq0.q_rate < 0.05 * 2 * mq0.gyro_var / DT)
    assert np.all(mq0.q_rate > 0) and np.all(mq0.q_accel > 0)


def test_measured_params_put_q_and_r_where_they_say():
    t, gyro, accel = _random_walk_imu(E=2, T=500)
    mq = measured_q(t, gyro, accel)
    p = measured_params(t, gyro, accel, jnp.float64, normal_std=0.5)
    Q = np.asarray(p.Q)
    assert Q.shape == (21, 21) and np.count_nonzero(Q - np.diag(np.diag(Q))) == 0
    d = np.diag(Q)
    assert np.all(d[0:9] == 0)                             # nothing on position, attitude, velocity
    np.testing.assert_array_equal(d[9:12], mq.q_rate)
    np.testing.assert_array_equal(d[12:15], mq.q_accel)
    np.testing.assert_allclose(d[15:18], float(SP.accel_bias_rw) ** 2)
    np.testing.assert_allclose(d[18:21], float(SP.gyro_bias_rw) ** 2)
    np.testing.assert_allclose(np.diag(np.asarray(p.R_gyro)), mq.gyro_var)
    np.testing.assert_allclose(np.diag(np.asarray(p.R_accel)), mq.accel_var)
    np.testing.assert_allclose(np.diag(np.asarray(p.R_attitude)),
                               [AHRS_AID_TILT_STD**2, AHRS_AID_TILT_STD**2, AHRS_AID_YAW_STD**2])
    assert float(p.var_normal) == pytest.approx(0.25)


def _log(E=2, T=300, attitude=True):
    """1.5 s at rest, 0.5 s of level acceleration along x (2 m/s²: the stillness test
    sees it), then constant speed; AHRS = truth attitude."""
    rng = np.random.default_rng(3)
    t = np.tile(np.arange(T) * DT, (E, 1))
    a = np.where((t >= 1.5) & (t < 2.0), 2.0, 0.0)
    vel = np.zeros((E, T, 3))
    vel[..., 0] = np.cumsum(a * DT, axis=1)
    accel = np.zeros((E, T, 3))
    accel[..., 0] = a
    accel[..., 2] = 9.81
    accel += rng.normal(0, float(SP.accel_density) / np.sqrt(DT), accel.shape)
    gyro = rng.normal(0, float(SP.gyro_density) / np.sqrt(DT), (E, T, 3))
    q = np.zeros((E, T, 4))
    q[..., 0] = 1.0
    truth = Truth(position=np.cumsum(vel * DT, axis=1), velocity=vel, quat=q, angular_velocity=np.zeros_like(vel),
                  in_collision=np.zeros((E, T), bool), normal=np.zeros((E, T, 3)))
    return FlightLog(t, accel, gyro, np.zeros((E, T), np.int8), truth=truth, attitude=q.copy() if attitude else None,
                     source="synthetic")


def test_presets_by_name_and_the_previous_one_unchanged():
    log = _log()
    assert EKF_PRESETS[0] == "measured"
    old = ekf_preset(log, "ahrs", dtype=jnp.float64)
    assert old.config == evaluation_config(log) and old.attitude_rate_hz is None and old.measured is None
    ref = default_params(jnp.float64)
    for a, b in zip(jax.tree_util.tree_leaves(old.params), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    new = ekf_preset(log, dtype=jnp.float64)
    assert new.name == "measured" and new.config.bias and new.config.gravity_coupling and new.config.use_attitude
    assert new.config.motion == "rigid" and new.config.ground and new.attitude_rate_hz == AHRS_AID_RATE_HZ
    assert not ekf_preset(_log(attitude=False), dtype=jnp.float64).config.use_attitude
    with pytest.raises(CioError, match="^preset: expected one of"):
        ekf_preset(log, "fast")
    with pytest.raises(CioError, match="^bias:"):
        ekf_preset(log, "measured", bias=False)


def test_evaluate_ekf_defaults_to_the_aligned_start_and_the_measured_preset():
    with jax.enable_x64(True):
        log = _log()
        seen = []

        def runner(c, p, u, x0, P0):
            seen.append((c, np.asarray(x0), u))
            return run_batch(c, p, u, x0, P0)

        m = evaluate_log(log, estimator="ekf", events="none", runner=runner, truth_start_beside=False).metrics
        assert m["start"] == "align" and m["initial_state"].startswith("the start-up alignment")
        assert m["preset"] == "measured" and m["attitude_rate_hz"] == AHRS_AID_RATE_HZ and m["bias_states"]
        cfg, x0, u = seen[0]
        assert cfg.bias and x0.shape == (2, 21)
        # the AHRS is fused once per second (decimated), not at every sample
        kept = np.isfinite(np.asarray(u.attitude)).all(-1)    # (E, T)
        assert kept.sum(1).tolist() == [3, 3]
        # the aligned start is levelled from the IMU (the truth start would copy the truth exactly)
        assert np.all(np.abs(x0[:, 6:9]) == 0) and m["vel_rmse_cio"] < 0.05
        with pytest.raises(CioError, match="^preset:"):
            evaluate_log(log, estimator="ekf", events="none", preset="ahrs", config=evaluation_config(log))
        with pytest.raises(CioError, match="^preset, attitude_rate_hz: apply to estimator='ekf'"):
            evaluate_log(log, events="none", preset="ahrs")


def test_cli_preset_option(tmp_path, capsys):
    path = tmp_path / "log.h5"
    write_log(path, _log())
    rc = main(["evaluate", str(path), "--estimator", "ekf", "--events", "none", "--preset", "ahrs", "--json"])
    m = json.loads(capsys.readouterr().out)
    assert rc == 0 and m["preset"] == "ahrs" and m["attitude_rate_hz"] is None and not m["bias_states"]
    assert m["start"] == "align" and "truth_start" in m
    # a bad value: one line naming the option, exit 2
    assert main(["evaluate", str(path), "--estimator", "ekf", "--preset", "fast"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert "--preset" in err[-1] and "fast" in err[-1]
    (tmp_path / "t.json").write_text("{}")
    assert main(["evaluate", str(path), "--preset", "measured", "--params", str(tmp_path / "t.json")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err[-1].count("\n") == 0 and "--preset measured" in err[-1] and "--params" in err[-1]
