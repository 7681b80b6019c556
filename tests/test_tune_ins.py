"""``cio tune --estimator ins``: the INS's noise tuned on a tiny synthetic log, exported as
our JSON and read back by ``cio evaluate --estimator ins --params`` (the round trip
reproduces the tuned loss); a bad file is a one-line error naming the field; the
identifiability rule holds a parameter without data at its default and a pair that is
collinear by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.io import FlightLog, Truth, read_log, write_log
from cio_jax.sysid import RHO_COLLINEAR
from cio_jax.tuning import TuneOptions, analyse, tune_log, write_outputs

DT = 0.01
T = 300
#: the tuned loss of cio tune (mse over the episodes) against cio evaluate's
#: world-velocity RMSE² of the same run: the same filter, inputs and float64 arithmetic
ROUNDTRIP_RTOL = 1e-9


def _log(E=3, seed=0):
    """At rest 1.5 s, 0.5 s of level acceleration along x, a wall hit at 2.5 s (the velocity
    stops within one sample; /truth/in_collision with the normal from the wall)."""
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(T) * DT, (E, 1))
    a = np.zeros((E, T, 3))
    a[..., 0] = np.where((t >= 1.5) & (t < 2.0), 1.5 + 0.2 * np.arange(E)[:, None], 0.0)
    k = int(round(2.5 / DT))
    v = np.cumsum(a[..., 0] * DT, axis=1)
    a[:, k, 0] = -v[:, k - 1] / DT
    v = np.cumsum(a[..., 0] * DT, axis=1)
    vel = np.zeros((E, T, 3))
    vel[..., 0] = v
    accel = a.copy()
    accel[..., 2] = 9.81
    accel += rng.normal(0, 2e-3 / np.sqrt(DT), accel.shape)
    gyro = rng.normal(0, 1.7e-4 / np.sqrt(DT), (E, T, 3))
    q = np.zeros((E, T, 4))
    q[..., 0] = 1.0
    inc = np.zeros((E, T), bool)
    inc[:, k:k + 3] = True
    nrm = np.zeros((E, T, 3))
    nrm[:, k:k + 3] = [-1.0, 0.0, 0.0]
    truth = Truth(position=np.cumsum(vel * DT, axis=1), velocity=vel, quat=q, angular_velocity=np.zeros_like(vel),
                  in_collision=inc, normal=nrm)
    return FlightLog(t, accel, gyro, np.zeros((E, T), np.int8), truth=truth, source="synthetic")


def _run(capsys, argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune_ins")
    log = str(write_log(d / "log.h5", _log()))
    out = d / "ins.json"
    report = tune_log(read_log(log), TuneOptions(estimator="ins", events="truth", loss="mse", validation=0.0, steps=3,
                                                 eval_every=1, segment=100, out=str(out), source=log))
    assert write_outputs(report) == [str(out)] and report.summary["estimator"] == "ins"
    return log, out, d


def test_tune_export_evaluate_round_trip_reproduces_the_tuned_loss(tuned, capsys):
    log, path, _ = tuned
    doc = json.loads(path.read_text())
    assert doc["format"] == "cio_jax.tuned-ins/1" and doc["export"]["estimator"] == "ins"
    for key in ("loss", "split", "data", "versions", "history", "identifiability", "metrics", "config"):
        assert key in doc
    assert len(doc["data"]["sha256"]) == 64 and doc["config"]["aid"] == "none"
    # the tuned values in the file are the parameters it holds
    assert doc["params"]["accel_density"] == pytest.approx(doc["values"]["accel_density"], rel=1e-12)
    m = _run(capsys, ["evaluate", log, "--estimator", "ins", "--params", path, "--events", "truth", "--json"])
    assert m["estimator"] == "ins"
    # the optimiser's best loss (validation 0: over every episode) is the exported parameters' loss ...
    assert doc["loss_exported"] == pytest.approx(doc["loss_train"], rel=1e-12)
    # ... and cio evaluate reproduces it
    assert m["vel_world_rmse_cio"] ** 2 == pytest.approx(doc["loss_train"], rel=ROUNDTRIP_RTOL)
    # the estimator follows the file when --estimator is not given
    m2 = _run(capsys, ["evaluate", log, "--params", path, "--events", "truth", "--json"])
    assert m2["estimator"] == "ins" and m2["vel_world_rmse_cio"] == m["vel_world_rmse_cio"]
    # the file holds tuned values, not the defaults
    assert any(doc["values"][n] != doc["defaults"][n] for n in doc["tuned"])


def test_a_parameter_without_data_is_held_at_its_default(tuned):
    _, path, _ = tuned
    doc = json.loads(path.read_text())
    idt = doc["identifiability"]
    # the log never rolls: the ground constraint makes no update, its sigmas have no information
    assert set(idt["held"]) >= {"ground_lateral_std", "ground_vertical_std"}
    assert idt["held"]["ground_lateral_std"]["why"] == "no information"
    assert idt["held"]["ground_lateral_std"]["value"] == pytest.approx(0.01, rel=1e-12)     # GROUND_STD
    assert doc["covariance_scale"] == 1.0                     # the INS's mse is not calibrated (docs/tuning.md)
    R = np.asarray(doc["params"]["R_ground"])
    assert np.diag(R) == pytest.approx(np.array([0.01, 0.03]) ** 2, rel=1e-12)
    assert "ground_lateral_std" not in idt["names"] and "normal_std" in idt["names"]
    assert idt["status"] in ("converged", "not-converged")
    assert all(n in doc["values"] for n in idt["names"])


def test_bad_params_file_is_one_line_naming_the_field(tuned, capsys):
    log, path, d = tuned
    doc = json.loads(path.read_text())
    for field, value in (("gyro_density", -1.0), ("R_ground", [1.0, 2.0]), ("var_normal", "x")):
        bad = dict(doc, params=dict(doc["params"], **{field: value}))
        p = d / f"bad_{field}.json"
        p.write_text(json.dumps(bad))
        rc = main(["evaluate", log, "--estimator", "ins", "--params", str(p), "--events", "truth"])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2 and len(err) == 1 and f"params.{field}" in err[0], err
    p = d / "bad_format.json"
    p.write_text(json.dumps({"params": {}}))
    assert main(["evaluate", log, "--estimator", "ins", "--params", str(p)]) == 2
    assert "format" in capsys.readouterr().err
    assert main(["evaluate", log, "--estimator", "ekf", "--params", str(path)]) == 2
    assert "--estimator ins" in capsys.readouterr().err


def test_options_of_the_other_estimator_are_refused(tuned, capsys):
    log, _, d = tuned
    for argv, flag in ((["--estimator", "ins", "--layout", "ros1"], "--layout"),
                       (["--estimator", "ins", "--attitude", "on"], "--attitude"),
                       (["--aid", "tilt"], "--aid"), (["--estimator", "ins", "--out", str(d / "x.yaml")], "--out"),
                       (["--estimator", "ins", "--tune", "Q"], "--tune")):
        rc = main(["tune", log, *argv, "--steps", "1", "--quiet"])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2 and flag in err[-1], err


def test_collinear_pair_by_construction_is_held():
    """The loss sees θa and θb only through their sum (and θa alone a millionth as much):
    |ρ| > 0.999, the one with less information of its own (θb) is held; θc is free; a
    parameter the loss never sees has no information."""
    J = np.array([[1.0, 1.0, 0.0, 0.0], [1e-3, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])   # residual rows
    H = J.T @ J
    names = ["a", "b", "c", "d"]
    r = analyse(H, names, names)
    assert r["no_information"] == ["d"]
    assert [p["pair"] for p in r["collinear"]] == [["a", "b"]] and abs(r["collinear"][0]["rho"]) > RHO_COLLINEAR
    assert r["hold"] == ["d", "b"]
    assert r["condition_number"] > 1e6
    # with b held the rest is well determined
    r2 = analyse(H, names, ["a", "c"])
    assert r2["collinear"] == [] and r2["no_information"] == [] and r2["condition_number"] < 10


def test_text_output_names_the_status_and_the_held_parameters(tuned, capsys):
    log, _, _ = tuned
    rc = main(["tune", log, "--estimator", "ins", "--events", "truth", "--loss", "mse", "--validation", "0",
               "--steps", "3", "--eval-every", "1", "--segment", "100", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "status: " in out and "held at its default: ground_lateral_std = 0.01 (no information" in out
    assert "condition number" in out and "normal_std" in out


def test_ins_params_file_takes_an_unset_or_a_signed_thrust_axis(tmp_path):
    """The INS export writes ``drag_thrust_axis`` as null when the vehicle has none; the
    reader keeps it unset, reads a signed pair, and names the field of a bad one."""
    from cio_jax.ekf import default_ins_params
    from cio_jax.tuning.ins import INS_FORMAT, ins_params_to_dict, load_ins_params
    from cio_jax.tuning.data import TuningError

    base = ins_params_to_dict(default_ins_params())
    assert base["drag_thrust_axis"] is None
    p = tmp_path / "p.json"
    for value, expect in ((None, None), ([0.012, -0.026], [0.012, -0.026])):
        p.write_text(json.dumps({"format": INS_FORMAT, "params": {**base, "drag_thrust_axis": value}}))
        params, _ = load_ins_params(str(p))
        if expect is None:
            assert params.drag_thrust_axis is None
        else:
            np.testing.assert_allclose(np.asarray(params.drag_thrust_axis), expect, rtol=0, atol=0)
    for bad in ([0.5, 0.0], [0.01]):
        p.write_text(json.dumps({"format": INS_FORMAT, "params": {**base, "drag_thrust_axis": bad}}))
        with pytest.raises(TuningError, match="params.drag_thrust_axis: expected"):
            load_ins_params(str(p))
