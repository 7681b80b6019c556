"""Evaluation against a reference trajectory on logged flights: /reference in the
schema (mocap or the flight stack's estimate), reference streams in mappings (ULog,
CSV), `cio evaluate` without collision truth, the --delay refusal, the readable table
and the progress line when stderr is not a terminal."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from _realdata import find
from cio_jax.cli import main
from cio_jax.cli._options import progress
from cio_jax.ekf import EkfConfig, default_params
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.io import (FlightLog, Reference, import_log, import_mapping, parse_mapping, read_log, validate,
                        write_log)
from cio_jax.pipeline import evaluate_log
from cio_jax.tuning import data_from_log, evaluate_params

REPO = Path(__file__).resolve().parents[1]
PX4_SMALL = "px4-ulog-samples/sample_log_small.ulg"


def _run(capsys, argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# --------------------------------------------------------------------------- schema

def _bare(T=60, **kw):
    t = np.arange(T)[None] * 0.02
    acc = np.zeros((1, T, 3))
    acc[..., 2] = 9.81
    return FlightLog(t, acc, np.zeros((1, T, 3)), np.zeros((1, T), np.int8), **kw)


def test_reference_group_round_trip_and_validation(tmp_path):
    T = 60
    v = np.random.default_rng(0).normal(size=(1, T, 3))
    m = np.ones((1, T, 3), bool)
    m[0, :10, :2] = False
    v[~m] = np.nan
    q = np.zeros((1, T, 4))
    q[..., 0] = 1.0
    ref = Reference("estimate", "PX4 vehicle_local_position", velocity=v, velocity_valid=m, quat=q)
    p = write_log(tmp_path / "r.h5", _bare(T, reference=ref))
    back = read_log(p).reference
    assert back.source == "estimate" and back.label == "PX4 vehicle_local_position"
    assert np.array_equal(back.velocity, v, equal_nan=True) and np.array_equal(back.velocity_valid, m)
    assert np.array_equal(back.quat, q) and back.position is None and back.velocity_body is None
    assert back.describe() == "estimate (PX4 vehicle_local_position)"
    with h5py.File(p) as h:
        assert h["/reference"].attrs["source"] == "estimate"
        assert h["/reference/velocity"].attrs["frame"] == "world"
    # episode selection and windows carry the reference
    lg = read_log(p)
    assert lg.windows(20).reference.velocity.shape == (3, 20, 3)
    # validated like the other fields, naming the field
    bad_nan = v.copy()
    bad_nan[0, 20, 0] = np.nan          # where the mask says valid
    for r, msg in ((Reference("sonar", velocity=np.zeros((1, T, 3))), "/reference@source"),
                   (Reference("mocap", velocity=bad_nan, velocity_valid=m), "/reference/velocity: 1 non-finite"),
                   (Reference("mocap", velocity=np.zeros((1, T, 3)), velocity_body=np.zeros((1, T, 3))), "not both"),
                   (Reference("mocap", velocity=np.zeros((1, T, 2))), "/reference/velocity: expected shape"),
                   (Reference("mocap", quat=np.ones((1, T, 4))), "/reference/quat: expected unit"),
                   (Reference("mocap"), "holds no position")):
        with pytest.raises(SchemaError, match=msg.replace("(", r"\(")):
            validate(_bare(T, reference=r))
    # a file whose /reference group lost its source attribute is refused on read
    with h5py.File(p, "a") as h:
        del h["/reference"].attrs["source"]
    with pytest.raises(SchemaError, match="/reference@source: missing"):
        read_log(p)


# --------------------------------------------------------------------------- CSV + mocap

MOCAP_MAPPING = """
format = "csv"
rate_hz = 50.0
[csv]
time = "t"
[streams.accel]
fields = ["ax", "ay", "az"]
units = "m/s^2"
[streams.gyro]
fields = ["gx", "gy", "gz"]
units = "rad/s"
[streams.reference_position]
fields = ["px", "py", "pz"]
units = "mm"
source = "mocap"
label = "vicon"
valid = "tracked"
[streams.reference_velocity]
fields = ["vx", "vy", "vz"]
frame = "world"
source = "mocap"
label = "vicon"
valid = "tracked"
[streams.reference_attitude]
fields = ["qw", "qx", "qy", "qz"]
source = "mocap"
label = "vicon"
valid = "tracked"
"""


def _mocap_csv(path: Path, T=150, dt=0.02):
    """A level vehicle yawed by 90 deg, gliding at 1 m/s along world x (its body -y),
    IMU noise-free; motion capture loses it for 10 samples and writes nan for 3 more."""
    t = np.arange(T) * dt
    yaw = math.pi / 2
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    rows = ["t,ax,ay,az,gx,gy,gz,px,py,pz,vx,vy,vz,qw,qx,qy,qz,tracked"]
    for k, tk in enumerate(t):
        tracked = 0 if 60 <= k < 70 else 1
        vx = "nan" if 100 <= k < 103 else "1.0"
        rows.append(f"{tk:.4f},0,0,9.81,0,0,0,{1000 * tk:.3f},0,0,{vx},0,0,{q[0]},{q[1]},{q[2]},{q[3]},{tracked}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_csv_mocap_reference_import_and_evaluate(tmp_path, capsys):
    csv = _mocap_csv(tmp_path / "flight.csv")
    mp = tmp_path / "mocap.toml"
    mp.write_text(MOCAP_MAPPING)
    out = tmp_path / "flight.h5"
    rc, o, err = _run(capsys, ["import", "csv", csv, "--mapping", mp, "--out", out])
    assert rc == 0, err
    assert "reference (motion capture (vicon))" in o and "x invalid in 13, y invalid in 10" in o
    ref = read_log(out).reference
    assert ref.source == "mocap" and ref.label == "vicon"
    v, m = ref.velocity, ref.velocity_valid
    assert not m[0, 60:70].any() and not m[0, 100:103, 0].any() and m[0, 100:103, 1:].all()
    assert np.isnan(v[0, 60:70]).all() and np.allclose(v[0, m[0, :, 0], 0], 1.0)
    assert np.allclose(ref.position[0, 50, 0], 1.0)            # mm -> m
    assert ref.quat_valid.sum() == 150 - 10                     # the grid is the CSV's own stamps here
    # scored in the world frame: the estimate (body velocity (0, -1, 0) at yaw 90 deg)
    # rotated by the filter's own attitude; a frame mistake would give an error of ~2 m/s.
    # The EKF from the reference at the first sample: the log starts gliding at constant
    # speed, which the IMU cannot tell from rest (the INS's start-up alignment takes it
    # for rest; its reference scoring: tests/test_evaluate_default.py)
    res = evaluate_log(read_log(out), estimator="ekf", start="truth", events="none").metrics
    assert res["start"] == "truth" and res["initial_state"].startswith("the reference at the first sample")
    assert res["scored_against"] == "reference: motion capture (vicon)"
    assert res["reference_frame"] == "world" and res["reference_components"] == ["x", "y", "z"]
    assert res["events"] == "none" and res["n_collision_updates_cio"] == 0
    assert res["vel_rmse_imu"] < 0.02 and res["vel_rmse_cio"] < 0.02
    assert res["n_scored_samples"] == 150 - 10
    assert "vel_nees_mean_cio" not in res                       # a reference is not truth

    # tune's mse against the same reference: the loss rotates the estimate into the world frame
    data = data_from_log(read_log(out), events="none")
    assert data.vel_world is not None and float(data.vel_world[0]) == 1.0
    cfg = EkfConfig(contact="normal", motion="rigid", use_attitude=False)
    good = evaluate_params(cfg, default_params(jnp.float64), data)["vel_rmse"]
    wrong = evaluate_params(cfg, default_params(jnp.float64), data._replace(vel_world=data.vel_world * 0))["vel_rmse"]
    assert good < 0.02 and wrong > 1.0


def test_mapping_reference_errors_name_the_key(tmp_path, capsys):
    base = {"format": "csv", "csv": {"time": "t"},
            "streams": {"accel": {"fields": ["a", "b", "c"]}, "gyro": {"fields": ["d", "e", "f"]}}}

    def with_stream(name, d):
        m = json.loads(json.dumps(base))
        m["streams"][name] = d
        return m

    cases = [
        (with_stream("velocity", {"fields": ["x", "y", "z"]}), "streams.velocity: unknown stream; expected one of"),
        (with_stream("reference_velocity", {"fields": ["x", "y", "z"], "frame": "world"}),
         "streams.reference_velocity.source: expected 'mocap'"),
        (with_stream("reference_velocity", {"fields": ["x", "y", "z"], "source": "sonar", "frame": "world"}),
         "streams.reference_velocity.source"),
        (with_stream("reference_velocity", {"fields": ["x", "y", "z"], "source": "mocap"}),
         "streams.reference_velocity.frame: expected 'world' or 'body'"),
        (with_stream("reference_position", {"fields": ["x", "y", "z"], "source": "mocap", "frame": "body"}),
         "streams.reference_position.frame"),
        (with_stream("reference_position", {"fields": ["x", "y", "z"], "source": "mocap", "valid": ["a", "b"]}),
         "streams.reference_position.valid"),
        (with_stream("gyro", {"fields": ["d", "e", "f"], "source": "mocap"}), "streams.gyro.source: only for"),
    ]
    for data, msg in cases:
        with pytest.raises(ConfigError, match=msg.replace("(", r"\(")):
            parse_mapping(data)
    two = with_stream("reference_velocity", {"fields": ["x", "y", "z"], "source": "mocap", "frame": "world"})
    two["streams"]["reference_position"] = {"fields": ["p", "q", "r"], "source": "estimate"}
    with pytest.raises(ConfigError, match="a log has one reference"):
        parse_mapping(two)
    # the CLI: one line, exit 2, nothing written
    csv = _mocap_csv(tmp_path / "f.csv", T=20)
    mp = tmp_path / "bad.toml"
    mp.write_text(MOCAP_MAPPING.replace('frame = "world"\n', ""))
    out = tmp_path / "f.h5"
    rc, o, err = _run(capsys, ["import", "csv", csv, "--mapping", mp, "--out", out])
    assert rc == 2 and "streams.reference_velocity.frame" in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".f.h5*"))


# --------------------------------------------------------------------------- real PX4 log

@pytest.fixture(scope="module")
def px4_small(tmp_path_factory):
    src = find(PX4_SMALL)
    if src is None:
        pytest.skip(f"{PX4_SMALL} not found")
    out = tmp_path_factory.mktemp("px4") / "small.h5"
    write_log(out, import_log("ulog", src, import_mapping("ulog")))
    return src, out


def test_px4_vehicle_local_position_is_the_reference_estimate(px4_small):
    from pyulog import ULog

    src, out = px4_small
    log = read_log(out)
    ref = log.reference
    assert ref.source == "estimate" and ref.describe() == "estimate (PX4 vehicle_local_position)"
    # PX4's flags: no GPS fix in this log, so only z (position and velocity) is valid
    assert ref.velocity_valid[..., 2].all() and not ref.velocity_valid[..., :2].any()
    assert ref.position_valid[..., 2].all() and not ref.position_valid[..., :2].any()
    # NED -> ours: our z velocity is -vz, interpolated onto the IMU grid
    u = ULog(str(src), ["vehicle_local_position"])
    d = u.get_dataset("vehicle_local_position").data
    t_src = (d["timestamp"] - u.start_timestamp) * 1e-6
    want = np.interp(log.time[0], t_src, -d["vz"].astype(float))
    assert np.allclose(ref.velocity[0, :, 2], want, atol=1e-5)


def test_px4_evaluate_against_the_reference(px4_small, capsys):
    _, out = px4_small
    m = evaluate_log(read_log(out)).metrics
    assert m["reference_source"] == "estimate (PX4 vehicle_local_position)"
    assert m["scored_against"] == "reference: estimate (PX4 vehicle_local_position)"
    assert m["reference_components"] == ["z"] and m["reference_frame"] == "world"
    assert m["events"] in ("detector", "none")      # auto: the detector when it can run, else none (no truth)
    assert 0.01 < m["vel_rmse_imu"] < 5.0 and math.isfinite(m["vel_rmse_cio"])
    # the table: labelled, and an undefined cell never runs into the next one
    rc, o, err = _run(capsys, ["evaluate", out, "--events", "none"])
    assert rc == 0, err
    assert "velocity RMSE vs reference [m/s]" in o
    assert "scored against the reference: estimate (PX4 vehicle_local_position) (not ground truth)" in o
    assert ")n/a" not in o and "n/a [1]" in o and "[1] n/a (no collision updates)" in o
    rows = [line for line in o.splitlines() if line.startswith("velocity RMSE vs reference")]
    cio, imu = (float(x) for x in rows[0].split()[-2:])      # the table: CIO, IMU-only
    assert cio == pytest.approx(m["vel_rmse_cio"], abs=1e-3) or m["events"] == "detector"
    assert imu == pytest.approx(m["vel_rmse_imu"], abs=1e-4)
    if "vel_rmse_drag" in m:                                  # the rotor-drag block: IMU+drag, CIO+drag
        imu_drag, cio_drag = (float(x) for x in rows[1].split()[-2:])
        assert imu_drag == pytest.approx(m["vel_rmse_drag"], abs=1e-4)
        assert cio_drag == pytest.approx(m["vel_rmse_cio_drag"], abs=1e-3) or m["events"] == "detector"


def test_evaluate_delay_longer_than_the_log_exits_2(px4_small, capsys):
    _, out = px4_small
    t0 = time.perf_counter()
    rc, o, err = _run(capsys, ["evaluate", out, "--delay", "10"])
    assert rc == 2 and o == ""
    assert err.strip().splitlines() == [err.strip()] and "--delay: 10 s is not shorter than the log (6.493 s" in err
    assert time.perf_counter() - t0 < 10          # refused before anything compiles


def test_evaluate_without_truth_or_reference_says_what_is_missing(tmp_path, capsys):
    p = write_log(tmp_path / "imu.h5", _bare(120))
    rc, o, err = _run(capsys, ["evaluate", p])
    assert rc == 2 and "(or a /reference velocity): missing from the log" in err


def test_tune_truth_losses_refused_against_a_reference(px4_small, capsys):
    _, out = px4_small
    rc, o, err = _run(capsys, ["tune", out, "--loss", "nees", "--steps", "1"])
    assert rc == 2 and "--loss nees: needs /truth (a reference trajectory is not truth" in err


# --------------------------------------------------------------------------- progress

def test_progress_plain_line_when_stderr_is_not_a_terminal(monkeypatch):
    buf = io.StringIO()                       # isatty() is False
    monkeypatch.setattr(sys, "stderr", buf)
    monkeypatch.setenv("CIO_PROGRESS", "1")
    monkeypatch.setenv("CIO_PROGRESS_INTERVAL", "0.05")
    with progress(10, "tune (first step compiles)", types.SimpleNamespace(quiet=False, json=False), unit="step") as bar:
        time.sleep(0.2)                       # a long compile: reported too
        bar.set(3, desc="tune", loss="-1.25", validation="-1.3")
        time.sleep(0.2)
    lines = buf.getvalue().splitlines()
    assert any(ln.startswith("tune (first step compiles): 0/10 step, ") for ln in lines)
    assert any(ln.startswith("tune: 3/10 step, ") and ln.endswith("loss -1.25, validation -1.3") for ln in lines)
    n = len(lines)
    time.sleep(0.15)
    assert len(buf.getvalue().splitlines()) == n          # the timer stops with the block
    for quiet, js in ((True, False), (False, True)):
        b2 = io.StringIO()
        monkeypatch.setattr(sys, "stderr", b2)
        with progress(5, "x", types.SimpleNamespace(quiet=quiet, json=js)):
            time.sleep(0.15)
        assert b2.getvalue() == ""
    # a command shorter than the interval prints nothing
    monkeypatch.setenv("CIO_PROGRESS_INTERVAL", "10")
    b3 = io.StringIO()
    monkeypatch.setattr(sys, "stderr", b3)
    with progress(5, "x", types.SimpleNamespace(quiet=False, json=False)) as bar:
        bar.update(5)
    assert b3.getvalue() == ""


def test_progress_line_through_a_pipe(px4_small):
    """A real command run from a script: stderr is a pipe, the line arrives every interval."""
    _, out = px4_small
    env = dict(os.environ, CIO_PROGRESS="1", CIO_PROGRESS_INTERVAL="0.5", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-m", "cio_jax.cli", "evaluate", str(out), "--events", "none"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "evaluate (compiles first): 0/1 run, " in r.stderr and " s elapsed" in r.stderr
    assert "velocity RMSE vs reference" in r.stdout


# Velocity RMSE bound against the GPS receiver's velocity on the shared PX4 sample: the
# receiver reports a speed accuracy (s_variance_m_s) of 0.46-0.72 m/s there, its velocity
# scatters by ~0.1 m/s per axis while landed, and the flight is 1.1 s of a 6.5-s log.
GPS_VEL_RMSE_BOUND = 0.5   # [m/s]


def test_real_px4_gps_velocity_reference_through_the_cli(tmp_path, capsys):
    """The shared PX4 sample has a 3D GPS fix (14-15 satellites) but EKF2's
    vehicle_local_position never has a valid horizontal velocity: `cio import ulog
    --mapping px4_ulog_gps` takes the receiver's own velocity as the reference, and
    ``evaluate_log`` (defaults) scores against it, labelled as what it is."""
    ulg = find("px4-ulog-samples/sample_log_small.ulg")
    if ulg is None:
        pytest.skip("sample_log_small.ulg not found")
    out = tmp_path / "g.h5"
    assert main(["import", "ulog", str(ulg), "--mapping", "px4_ulog_gps", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "reference (GPS receiver (PX4 vehicle_gps_position))" in text
    assert "velocity (world frame) valid x 98.3 %, y 98.3 %, z 98.3 %" in text   # the topic starts 0.11 s late
    ref = read_log(out).reference
    assert ref.source == "gps" and ref.velocity is not None and ref.position is None
    res = evaluate_log(read_log(out)).metrics
    assert res["reference_source"] == "GPS receiver (PX4 vehicle_gps_position)"
    assert res["scored_against"] == "reference: GPS receiver (PX4 vehicle_gps_position)"
    assert res["reference_components"] == ["x", "y", "z"] and res["n_scored_samples"] > 1250
    v, v_imu = res["vel_rmse_cio"], res["vel_rmse_imu"]
    assert math.isfinite(v) and 0.0 < v < GPS_VEL_RMSE_BOUND and math.isfinite(v_imu)
    assert "vel_nees_mean_cio" not in res                       # a reference is not ground truth
