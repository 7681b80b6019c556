"""The default estimator of ``cio evaluate`` / ``evaluate_log`` is the strapdown INS from
the start-up alignment (truth-start figures beside), ``--estimator ekf`` keeps the
robot_localization-family filter (its measured preset from the alignment by default), options of one estimator are refused with the other,
and a log scored against a /reference (no truth) works with the INS."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.ekf import EkfConfig
from cio_jax.errors import CioError
from cio_jax.io import FlightLog, Reference, Truth, read_log, write_log
from cio_jax.pipeline import (EvaluateOptions, EvaluateResult, FilterOptions, evaluate_filter, evaluate_ins_log,
                              evaluate_log, imu_limits)

DT = 0.01
T = 400          # 1.5 s at rest, 1 s of constant acceleration along x, 1.5 s at constant speed
ACC = 1.2        # m/s²
#: the INS on this noise-free-but-for-a-small-IMU-noise log: the velocity follows the
#: integrated acceleration to within this [m/s] (the alignment's levelling, no drift worth
#: the name in 4 s)
INS_TOL = 0.05


def _straight(E=2, seed=0):
    """At rest, then a level acceleration along body x = world x (yaw 0), then constant speed."""
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(T) * DT, (E, 1))
    a = np.zeros((E, T, 3))
    on = (t >= 1.5) & (t < 2.5)
    a[..., 0] = np.where(on, ACC, 0.0)
    v = np.cumsum(a[..., 0] * DT, axis=1)                     # world x velocity at the end of each interval
    vel = np.zeros((E, T, 3))
    vel[..., 0] = v
    pos = np.cumsum(vel * DT, axis=1)
    accel = a.copy()
    accel[..., 2] = 9.81
    accel += rng.normal(0, 2e-3 / np.sqrt(DT), accel.shape)   # the default IMU's white noise
    gyro = rng.normal(0, 1.7e-4 / np.sqrt(DT), (E, T, 3))
    q = np.zeros((E, T, 4))
    q[..., 0] = 1.0
    return t, accel, gyro, pos, vel, q


def _truth_log():
    t, accel, gyro, pos, vel, q = _straight()
    E = t.shape[0]
    truth = Truth(position=pos, velocity=vel, quat=q, angular_velocity=np.zeros_like(vel),
                  in_collision=np.zeros((E, T), bool), normal=np.zeros((E, T, 3)))
    return FlightLog(t, accel, gyro, np.zeros((E, T), np.int8), truth=truth, source="synthetic")


def _reference_log():
    t, accel, gyro, pos, vel, q = _straight()
    E = t.shape[0]
    ref = Reference("mocap", "test", velocity=vel, velocity_valid=np.ones((E, T, 3), bool), position=pos,
                    position_valid=np.ones((E, T, 3), bool))
    return FlightLog(t, accel, gyro, np.zeros((E, T), np.int8), reference=ref, source="synthetic")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("evdef")
    return str(write_log(d / "truth.h5", _truth_log())), str(write_log(d / "ref.h5", _reference_log()))


def _metrics(path, filt=FilterOptions(), **kw):
    """What ``cio evaluate PATH`` runs with the filter ``filt``: its metrics."""
    return evaluate_filter(read_log(path), filt, EvaluateOptions(**kw)).metrics


def test_default_is_the_ins_from_the_alignment_with_the_truth_start_beside(logs, capsys, tmp_path):
    m = evaluate_filter(read_log(logs[0]), FilterOptions(), EvaluateOptions(events="none"),
                        plot_dir=str(tmp_path / "plots")).metrics
    assert {p.rsplit("/", 1)[-1] for p in m["plots"]} >= {"fig10_flying_velocity.png", "drift.png", "nees.png"}
    assert m["estimator"] == "ins" and m["start"] == "align"
    assert m["alignment"]["at_rest"] == [True, True] and m["alignment"]["message"] == ""
    assert m["initial_state"].startswith("the start-up alignment")
    assert m["vel_rmse_cio"] < INS_TOL and m["vel_rmse_imu"] < INS_TOL
    ts = m["truth_start"]
    assert ts["vel_rmse_cio"] < INS_TOL and "tilt_rms_deg_cio" in ts and "vel_nees_mean_cio" in ts
    # the truth start starts exactly on the truth: its first-second error is smaller than the aligned start's,
    # and the two runs are different numbers (not one run reported twice)
    assert ts["vel_rmse_cio"] != m["vel_rmse_cio"]
    # the table shows both starts
    assert main(["evaluate", logs[0], "--events", "none"]) == 0
    out = capsys.readouterr().out
    assert "aligned start (default)" in out and "truth start (study)" in out and "strapdown INS" in out


def test_start_truth_and_the_ekf_estimator(logs, capsys):
    m = _metrics(logs[0], events="none", start="truth")
    assert m["estimator"] == "ins" and m["start"] == "truth" and "truth_start" not in m and "alignment" not in m
    assert m["vel_rmse_cio"] < INS_TOL
    # the EKF from the truth start; the previous preset is a named option
    e = _metrics(logs[0], FilterOptions(estimator="ekf"), events="none", start="truth")
    assert e["estimator"] == "ekf" and e["start"] == "truth" and e["motion"] == "rigid"
    assert e["preset"] == "measured" and e["bias_states"] and "truth_start" not in e
    old = _metrics(logs[0], FilterOptions(estimator="ekf", preset="ahrs"), events="none", start="truth")
    assert old["preset"] == "ahrs" and not old["bias_states"] and "process_noise_measured" not in old
    assert old["vel_rmse_cio"] != e["vel_rmse_cio"]
    # the EKF's default start is the start-up alignment, its truth start beside (the same numbers as its own run)
    ea = _metrics(logs[0], FilterOptions(estimator="ekf"), events="none")
    assert ea["estimator"] == "ekf" and ea["start"] == "align" and ea["initial_state"].startswith("the start-up")
    assert ea["truth_start"]["vel_rmse_cio"] == e["vel_rmse_cio"]


@pytest.mark.parametrize("argv, flag", [
    (["--motion", "ros"], "--motion"), (["--bias"], "--bias"), (["--attitude", "off"], "--attitude"),
    (["--contact", "parallel"], "--contact parallel"),
    (["--estimator", "ekf", "--aid", "tilt"], "--aid"), (["--estimator", "ekf", "--aid-rate", "2"], "--aid-rate"),
    (["--preset", "ahrs"], "--preset"),
])
def test_an_option_of_the_other_estimator_is_refused(logs, capsys, argv, flag, tmp_path):
    argv = [str(tmp_path / "x.json") if a == "x.json" else a for a in argv]
    if "--params" in argv:
        (tmp_path / "x.json").write_text("{}")
    rc = main(["evaluate", logs[0], *argv])
    err = capsys.readouterr().err
    assert rc == 2
    line = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert flag in line and "applies to --estimator" in line


def test_ins_against_a_reference_without_truth(logs, capsys):
    m = _metrics(logs[1], events="none")
    assert m["estimator"] == "ins" and m["start"] == "align" and "truth_start" not in m
    assert m["scored_against"] == "reference: motion capture (test)" and m["reference_frame"] == "world"
    assert m["vel_rmse_cio"] < INS_TOL and m["vel_rmse_imu"] < INS_TOL
    assert "vel_nees_mean_cio" not in m                      # a reference is not truth
    rc = main(["evaluate", logs[1], "--events", "none", "--start", "truth"])
    assert rc == 2 and "--start truth" in capsys.readouterr().err


def test_library_default_mirrors_the_cli(logs, capsys):
    log = read_log(logs[0])
    res = evaluate_log(log, events="none", truth_start_beside=False)
    assert isinstance(res, EvaluateResult)
    assert res.metrics["estimator"] == "ins" and res.metrics["start"] == "align" and "truth_start" not in res.metrics
    # the options object and its keywords are one thing
    opts = EvaluateOptions(events="none", start="truth")
    assert evaluate_log(log, opts).to_json() == evaluate_log(log, start="truth", events="none").to_json()
    with pytest.raises(CioError, match="config: expected an InsConfig") as e:
        evaluate_log(log, estimator="ins", events="none", config=EkfConfig())
    assert e.value.field == "config"
    # an EkfConfig without an estimator: the EKF, as before
    assert evaluate_log(log, events="none", config=EkfConfig(motion="rigid")).metrics["estimator"] == "ekf"
    with pytest.raises(CioError, match="estimator: expected one of") as e:
        evaluate_log(log, estimator="kalman")
    assert e.value.field == "estimator"
    # the JSON of the result is what `cio evaluate --json` prints
    assert main(["evaluate", logs[0], "--events", "none", "--start", "truth", "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    lib = evaluate_filter(log, FilterOptions(), opts)
    lib = json.loads(lib.to_json())
    # the library names the option as a keyword, the CLI prints its flag (cli/_phrases.py)
    assert (lib.pop("events_reason"), cli.pop("events_reason")) == ("events='none'", "--events none")
    assert cli == lib


def test_imu_range_of_a_simulated_log_masks_its_saturated_samples():
    """A log that records its IMU's range (a simulated one: generator_json's
    sensor_params) has the samples at the range held by the INS; a log without one
    holds only non-finite samples."""
    base = _truth_log()
    assert imu_limits(base) == (np.inf, np.inf)
    t, accel, gyro, pos, vel, q = _straight()
    accel[:, 200, 0] = 20.0                       # clipped at a 20 m/s² range (the simulator's convention)
    gyro[1, 300, 2] = -3.0                        # at a 3 rad/s range
    gen = json.dumps({"generator": "cio_jax.sim", "sensor_params": {"accel_range": 20.0, "gyro_range": 3.0}})
    log = FlightLog(t, accel, gyro, np.zeros(t.shape, np.int8), truth=base.truth, generator_json=gen, source="sim")
    assert imu_limits(log) == (20.0, 3.0)
    m = evaluate_ins_log(log, events="none").metrics
    assert m["imu_limits"] == {"accel": 20.0, "gyro": 3.0}
    assert m["imu_held_fraction_cio"] == pytest.approx(3 / (2 * T * 2))    # 3 held 3-vectors of (E, T, 2) flags
    m0 = evaluate_ins_log(FlightLog(t, accel, gyro, np.zeros(t.shape, np.int8), truth=base.truth,
                                    source="synthetic"), events="none").metrics
    assert m0["imu_limits"] == {"accel": None, "gyro": None} and m0["imu_held_fraction_cio"] == 0.0
