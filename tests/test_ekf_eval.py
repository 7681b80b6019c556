"""CIO evaluation: events, metrics, the CIO and IMU-only runs, ``evaluate_log`` and ``cio evaluate``."""

import json

import jax
import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.ekf import (EkfConfig, bouncing_log, default_params, imu_only, make_inputs, ros_default_Q, ros_yaml,
                         run_batch)
from cio_jax.io import read_log, write_log
from cio_jax.metrics import chi2_bounds, fraction_inside, nees, rmse
from cio_jax.pipeline import (EvaluateOptions, EvaluateResult, FilterOptions, delay_events, evaluate_filter,
                              events_from_truth, initial_state, run_cio_and_imu)


def test_events_from_truth_and_delay():
    c = np.array([[0, 1, 1, 0, 0, 1, 0]], bool)
    n = np.zeros((1, 7, 3))
    n[0, 1:3, 0] = 1.0
    n[0, 5, 1] = 1.0
    after, na = events_from_truth(c, n, "after")
    np.testing.assert_array_equal(after[0], [0, 0, 1, 1, 0, 0, 1])
    np.testing.assert_array_equal(na[0, 3], [1, 0, 0])
    np.testing.assert_array_equal(na[0, 6], [0, 1, 0])
    end, _ = events_from_truth(c, n, "end")
    np.testing.assert_array_equal(end[0], [0, 0, 0, 1, 0, 0, 1])
    onset, no = events_from_truth(c, n, "onset")
    np.testing.assert_array_equal(onset[0], [0, 1, 0, 0, 0, 1, 0])
    d, nd = delay_events(onset, no, 2)
    np.testing.assert_array_equal(d[0], [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(nd[0, 3], [1, 0, 0])


def test_metric_helpers():
    e = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert float(rmse(e)) == pytest.approx(np.sqrt(12.5))
    assert float(rmse(e, where=np.array([True, False]))) == pytest.approx(5.0)
    P = np.diag([4.0, 1.0])
    assert float(nees(np.array([2.0, 1.0]), P)) == pytest.approx(2.0)
    lo, hi = chi2_bounds(3, 1)
    assert lo < 3 < hi
    lo50, hi50 = chi2_bounds(3, 50)
    assert lo < lo50 < 3 < hi50 < hi
    assert fraction_inside([1.0, 2.0, np.nan, 10.0], 0.5, 5.0) == pytest.approx(2 / 3)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("ekf") / "bounce.h5"
    write_log(path, bouncing_log(jax.random.PRNGKey(5), 4, 600, accel_bias_std=0.05))
    return str(path)


def test_cio_and_imu_only_runs_on_the_same_inputs(log_path):
    log = read_log(log_path)
    cfg = EkfConfig(contact="normal", use_attitude=False)
    params = default_params()
    c, n = events_from_truth(log.truth.in_collision, log.truth.normal)
    inputs = make_inputs(log.time, log.gyro, log.accel, None, c, n)
    x0, P0 = initial_state(log.truth.position[:, 0], log.truth.quat[:, 0], log.truth.velocity[:, 0],
                           log.gyro[:, 0], log.accel[:, 0])
    pair = run_cio_and_imu(cfg, params, inputs, x0, P0)
    np.testing.assert_array_equal(np.asarray(pair.cio.x), np.asarray(run_batch(cfg, params, inputs, x0, P0).x))
    base = run_batch(imu_only(cfg), params, inputs, x0, P0)
    np.testing.assert_array_equal(np.asarray(pair.imu.x), np.asarray(base.x))
    assert int(np.asarray(pair.cio.contact.accepted).sum()) > 0 == int(np.asarray(pair.imu.contact.accepted).sum())
    # the baseline of an earlier call is reused as it is (it does not see the collisions)
    again = run_cio_and_imu(cfg, params, inputs._replace(collision=np.zeros_like(c)), x0, P0, imu=pair.imu)
    assert again.imu is pair.imu and int(np.asarray(again.cio.contact.accepted).sum()) == 0


def test_evaluate_json_and_plots(log_path, tmp_path):
    # the robot_localization-family filter with robot_localization's noise model (preset ahrs)
    # from the truth, on data simulated from that model (the strapdown INS, the default, is not
    # model-matched here: tests/test_evaluate_default.py; nor is the measured preset: docs/ekf.md)
    res = evaluate_filter(read_log(log_path), FilterOptions(estimator="ekf", preset="ahrs", accel_limit=40.0),
                          EvaluateOptions(start="truth", events="truth"), plot_dir=str(tmp_path / "plots"))
    assert isinstance(res, EvaluateResult)
    m = json.loads(res.to_json())
    assert set(m) - {"null_reasons"} == set(res.to_dict()) and m["preset"] == "ahrs" and not m["node_parity"]
    keys = [k for k in m if "rmse" in k and "vel" in k]
    assert any("cio" in k for k in keys) and any("imu" in k for k in keys)
    assert m["events"] == "truth" and m["n_collision_updates_cio"] > 0
    assert m["vel_rmse_cio"] < m["vel_rmse_imu"]
    assert set(m["flying"]) >= {"vel_rmse_cio", "vel_rmse_imu"} and "rolling" in m
    names = {p.rsplit("/", 1)[-1] for p in m["plots"]}
    assert {"fig10_flying_velocity.png", "fig11_rolling_velocity.png", "fig14_collision_update.png",
            "drift.png", "nees.png"} <= names


def test_cli_evaluate_text_and_errors(log_path, tmp_path, capsys):
    assert main(["evaluate", log_path, "--estimator", "ekf", "--events", "truth", "--accel-limit", "40"]) == 0
    out = capsys.readouterr().out
    assert "velocity RMSE" in out and "CIO" in out and "IMU only" in out
    assert main(["evaluate", log_path, "--delay", "-1"]) == 2
    assert "--delay" in capsys.readouterr().err
    # a log without truth: a clear error naming the field
    log = read_log(log_path)
    bare = tmp_path / "bare.h5"
    write_log(bare, log.replace(truth=None))
    assert main(["evaluate", str(bare)]) == 2
    assert "/truth/" in capsys.readouterr().err


def test_ros_yaml_export():
    yaml = pytest.importorskip("yaml")
    text = ros_yaml(default_params(gate=5.0), np.eye(15) * 1e-9)
    p = yaml.safe_load(text)["ekf_filter_node"]["ros__parameters"]
    np.testing.assert_allclose(np.reshape(p["process_noise_covariance"], (15, 15)), ros_default_Q())
    assert len(p["initial_estimate_covariance"]) == 225
    assert p["imu0_twist_rejection_threshold"] == 5
