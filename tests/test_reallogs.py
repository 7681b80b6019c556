"""Ordinary multirotor logs - wheel-less vehicles, detection from what the log
holds, flight mode, scaled thresholds, honest ULog import (real files and synthetic)."""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from _realdata import find, real
from cio_jax import model
from cio_jax.cli import main
from cio_jax.detection.multirotor_synthetic import multirotor_flight
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.io import (builtin_mapping, import_log, import_mapping, import_summary, import_ulog, read_log, validate,
                        write_log)
from cio_jax.jsonio import to_json
from cio_jax.pipeline import DetectOptions, detect_log, run_estimators

# --------------------------------------------------------------------------- 1 vehicles

QUAD = """
name = "q"
[mass]
total = 1.0
body_inertia = [0.01, 0.01, 0.02]
[rotor]
diameter = 0.2
{coeffs}
air_density = 1.2
arm_length = 0.2
max_speed = 150.0
motor_time_constant = 0.02
azimuth_deg = {az}
layer = {one}
spin = {spin}
[rotor.pwm]
a = 1e-6
b = 0.0
c = 0.0
pwm_min = 1000.0
pwm_max = 2000.0
[observer]
force_gain = 10.0
moment_gain = 10.0
wheel_torque_gain = 10.0
"""


def _quad(coeffs='c_t = { value = 1e-5, units = "N/(rad/s)^2" }\nc_q = { value = 2e-7, units = "N m/(rad/s)^2" }',
          n=4):
    az = [360.0 * i / n + 45.0 for i in range(n)]
    spin = [1 if i % 2 == 0 else -1 for i in range(n)]
    return QUAD.format(coeffs=coeffs, az=az, one=[1] * n, spin=spin)


def test_wheelless_config_units_and_layouts():
    cfg = model.loads(_quad())
    assert not cfg.has_wheels and cfg.wheel_mass == 0.0 and cfg.body_mass == cfg.total_mass
    # N/(rad/s)^2 -> N/(rev/s)^2: times (2 pi)^2 (one rev/s = 2 pi rad/s)
    assert cfg.c_t == pytest.approx(1e-5 * (2 * math.pi) ** 2, rel=1e-12)
    assert cfg.c_q == pytest.approx(2e-7 * (2 * math.pi) ** 2, rel=1e-12)
    rpm = model.loads(_quad('c_t = { value = 3e-8, units = "N/rpm^2" }\ntorque_coefficient = 0.01'))
    assert rpm.c_t == pytest.approx(3e-8 * 3600, rel=1e-12)          # 1 rev/s = 60 rpm
    assert rpm.c_q == pytest.approx(1.2 * 0.01 * 0.2**5, rel=1e-12)  # dimensionless C_q still works
    back = model.loads(cfg.to_toml())
    assert back.c_t == pytest.approx(cfg.c_t, rel=1e-12) and not back.has_wheels
    # hover: n = sqrt(m g / (N C_T)); physical check of the wheel-less params
    p = cfg.params()
    assert float(model.hover_speed(p)) == pytest.approx(math.sqrt(9.81 / (4 * cfg.c_t)), rel=1e-9)
    assert float(p.half_shaft) == cfg.arm_length   # the moment weight's length without wheels
    for n in (6, 8):   # hexa, octo: the mixer has one column per rotor and balances yaw
        c = model.loads(_quad(n=n))
        mix = np.asarray(model.mixer4(c.params()))
        assert mix.shape == (4, n) and abs(mix[3].sum()) < 1e-15 and abs(mix[1].sum()) < 1e-12


@pytest.mark.parametrize("coeffs, match", [
    ('thrust_coefficient = 0.1\nc_t = { value = 1e-5, units = "N/(rad/s)^2" }\ntorque_coefficient = 0.01',
     r"rotor.thrust_coefficient: give exactly one of"),
    ('c_t = { value = 1e-5, units = "N/(rad/min)^2" }\ntorque_coefficient = 0.01', r"rotor.c_t.units: expected one of"),
    ('c_t = 1e-5\ntorque_coefficient = 0.01', r"rotor.c_t: expected a table \{ value"),
    ('c_t = { value = -1e-5, units = "N/(rad/s)^2" }\ntorque_coefficient = 0.01', r"rotor.c_t.value: expected"),
    ('torque_coefficient = 0.01', r"rotor.thrust_coefficient: give exactly one"),
])
def test_coefficient_errors_name_the_key(coeffs, match):
    with pytest.raises(ConfigError, match=match):
        model.loads(_quad(coeffs))


def test_wheel_keys_go_together():
    with pytest.raises(ConfigError, match=r"mass.wheel: given without a \[wheel\] section"):
        model.loads(_quad().replace("total = 1.0", "total = 1.0\nwheel = 0.1"))
    roll = model.default().to_toml().replace("wheel = 0.283\n", "")
    with pytest.raises(ConfigError, match=r"mass.wheel: missing key \(required with a \[wheel\] section\)"):
        model.loads(roll)


def test_shipped_configs(capsys):
    cf, px = model.load("crazyflie21"), model.load("px4_450")
    assert cf.n_rotors == px.n_rotors == 4 and not cf.has_wheels and not px.has_wheels
    assert "thrust-stand" in cf.sources and "iris" in px.sources
    # Crazyflie: the stand's C_T hovers 27 g at ~17 000 rpm (the stand reached 23 700 rpm at full command)
    assert 15_000 < float(model.hover_speed(cf.params())) * 60 < 19_000
    # the PWM map reproduces the stand's thrust at the hover command ~ T = m g / 4
    d = model.derived(cf)
    assert d["n_rotors"] == 4 and d["wheels"] is False and len(d["mixer"][0]) == 4
    assert main(["vehicle", "--config", "px4_450"]) == 0
    out = capsys.readouterr().out
    assert "4 rotors (quadrotor), no wheels" in out and "columns n_1^2 .. n_4^2" in out


def test_crazyflie_config_matches_the_stand():
    from cio_jax.sysid import fit_thrust_stand

    fit = fit_thrust_stand(real("crazyflie-thrust-stand/cf2.1-stock-prop.csv"))
    cf = model.load("crazyflie21")
    assert cf.c_t == pytest.approx(float(fit.speed.values[0]), rel=1e-3)
    np.testing.assert_allclose([cf.pwm.a, cf.pwm.b, cf.pwm.c], fit.pwm.values, rtol=1e-3)


# --------------------------------------------------------------------------- 2-4 detection

RUN = jax.jit(run_estimators, static_argnames="config")


def _detect_json(path, **options):
    """The detection report of a log file, as JSON (``cio detect --json`` prints it with
    the file name and the options' flags)."""
    return json.loads(to_json(detect_log(read_log(path), None, DetectOptions(**options), runner=RUN).to_dict()))


@pytest.mark.parametrize("name, pwm", [("px4_450", True), ("crazyflie21", False)])
def test_synthetic_quad_without_encoders_one_impact(tmp_path, capsys, name, pwm):
    cfg = model.load(name)
    # a gentle push: 0.3 m g peak for 50 ms (a high-g rule at 2 g never sees it)
    log = multirotor_flight(cfg, impacts=((6.0, (0.3 * cfg.weight, 0.0, 0.0), 0.05),), pwm=pwm, seed=1)
    path = write_log(tmp_path / "q.h5", log)
    rep = _detect_json(path)
    assert rep["settings"]["terms"] == ["force", "moment"]
    assert rep["terms_used"]["wheel"].startswith("left out")
    assert rep["flight_mode"]["source"] == "inferred"
    assert rep["n_events"] == 1, rep["events"]
    ev = rep["events"][0]
    assert 6.0 <= ev["onset_s"] <= 6.0 + 0.05 + 0.03       # within the push (+ min duration)
    assert abs(ev["normal"][0]) > 0.99                     # along the push
    # nothing while landed (0..~2.45 s and from 10 s), nothing at take-off or touchdown
    assert rep["recall"] == 1.0 and rep["precision"] == 1.0
    # the threshold scales with the vehicle: 5 % of its weight here (the log is quieter)
    th = rep["threshold"]
    assert th["used_N"] == pytest.approx(0.05 * cfg.weight, rel=1e-9) and th["noise_floor_N"] > 0


def test_threshold_from_noise_floor_and_override(tmp_path, capsys):
    cfg = model.load("px4_450")
    noisy = multirotor_flight(cfg, impacts=(), accel_noise=3.0, seed=2)
    rep = _detect_json(write_log(tmp_path / "n.h5", noisy))
    th = rep["threshold"]
    assert th["used_N"] == pytest.approx(3.0 * th["noise_floor_N"], rel=1e-9)
    assert th["used_N"] > 0.05 * cfg.weight
    assert rep["n_events"] == 0
    rep = _detect_json(tmp_path / "n.h5", threshold=0.5)
    assert rep["threshold"]["used_N"] == 0.5 and rep["threshold"]["chosen_by"] == "options.threshold"
    assert rep["n_events"] > 0       # far below the noise: what a 2 N-style fixed threshold does


def test_no_rotor_data_uses_the_lateral_force(tmp_path, capsys):
    cfg = model.load("px4_450")
    log = multirotor_flight(cfg, impacts=((6.0, (0.4 * cfg.weight, 0.0, 0.0), 0.05),), seed=3)
    log = log.replace(rotor_speed=None)
    rep = _detect_json(write_log(tmp_path / "imu.h5", log))
    assert rep["settings"]["terms"] == ["force"] and "lateral" in rep["terms_used"]["force"]
    assert rep["n_events"] == 1 and 6.0 <= rep["events"][0]["onset_s"] <= 6.1


def test_rotor_count_mismatch_is_one_clear_error(tmp_path, capsys):
    cfg = model.load("px4_450")
    log = multirotor_flight(cfg, duration=4.0, land_s=3.5, impacts=())
    path = write_log(tmp_path / "q.h5", log)
    assert main(["detect", str(path), "--vehicle", "rollocopter"]) == 2
    err = capsys.readouterr().err
    assert "the vehicle 'rollocopter' has 8 rotors, the log's /rotor data have 4 columns" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    # without any vehicle: the default (8-rotor Rollocopter) does not fit, and it says so
    path = write_log(tmp_path / "nov.h5", log.replace(vehicle_toml=""))
    assert main(["detect", str(path)]) == 2
    err = capsys.readouterr().err
    assert "no vehicle config and 4 rotor column(s)" in err and "--vehicle" in err


def test_mode_from_the_log_is_used(tmp_path, capsys):
    cfg = model.load("px4_450")
    log = multirotor_flight(cfg, impacts=(), seed=4)
    gen = json.loads(log.generator_json)
    gen["streams"] = {"mode": {"source": "topic 'vehicle_land_detected'"}}
    rep = _detect_json(write_log(tmp_path / "m.h5", log.replace(generator_json=json.dumps(gen))))
    assert rep["flight_mode"]["source"] == "log" and rep["n_events"] == 0
    assert rep["flight_mode"]["landed_fraction"] == pytest.approx(float(log.mode.mean()), abs=1e-12)


# --------------------------------------------------------------------------- 5 ULog import

def test_masked_nan_is_valid_only_where_masked():
    cfg = model.load("px4_450")
    log = multirotor_flight(cfg, duration=2.0, land_s=1.5, impacts=())
    att = log.attitude.copy()
    att[0, :100] = np.nan
    mask = np.ones(log.time.shape, bool)
    mask[0, :100] = False
    validate(log.replace(attitude=att, attitude_valid=mask))
    mask[0, 50] = True
    with pytest.raises(SchemaError, match=r"/imu/attitude: 4 non-finite value\(s\) \(NaN first at index \(0, 50, 0\)\)"):
        validate(log.replace(attitude=att, attitude_valid=mask))


def test_ulog_late_attitude_keeps_the_imu_span(tmp_path, monkeypatch, capsys):
    import pyulog

    path = real("px4-ulog-samples/sample.ulg")
    Orig = pyulog.ULog

    class LateAttitude(Orig):   # the same log with vehicle_attitude starting 5 s late
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            for d in self.data_list:
                if d.name == "vehicle_attitude":
                    keep = d.data["timestamp"] > d.data["timestamp"][0] + 5_000_000
                    d.data = {k2: v[keep] for k2, v in d.data.items()}

    full = import_ulog(path, builtin_mapping("px4_ulog"))
    monkeypatch.setattr(pyulog, "ULog", LateAttitude)
    log = import_ulog(path, builtin_mapping("px4_ulog"))
    np.testing.assert_array_equal(log.time, full.time)         # the IMU's span, not the attitude's
    v = log.attitude_valid[0]
    late = log.time[0] < log.time[0, 0] + 4.9
    assert not v[late].any() and v[log.time[0] > log.time[0, 0] + 5.1].all()
    assert np.isnan(log.attitude[0][~v]).all() and np.isfinite(log.attitude[0][v]).all()
    gen = json.loads(log.generator_json)
    assert any("vehicle_attitude" in m and "late" in m for m in gen["streams"]["lost"])
    # times since the log start, the boot offset kept
    assert 0.0 <= log.time[0, 0] < 0.2 and gen["time_origin_s"] == pytest.approx(112.500176)
    back = read_log(write_log(tmp_path / "late.h5", log))
    np.testing.assert_array_equal(back.attitude_valid, log.attitude_valid)
    monkeypatch.setattr(pyulog, "ULog", Orig)


def test_real_px4_logs_import_and_detect(tmp_path, capsys):
    for name in ("sample.ulg", "sample_log_small.ulg"):
        src = real(f"px4-ulog-samples/{name}")
        out = tmp_path / (name + ".h5")
        log = import_log("ulog", src, import_mapping("ulog"))
        imp = import_summary(log, write_log(out, log))
        assert imp["vehicle"] == "px4_450" and imp["rate_hz"] == pytest.approx(250 if name == "sample.ulg" else 205,
                                                                               rel=0.01)
        rep = _detect_json(out)
        # the bench log (disarmed, PWM 900 us) is on the ground or carried throughout: no collision
        if name == "sample.ulg":
            assert rep["settings"]["terms"] == ["force", "moment"]
            assert rep["flight_mode"]["source"] == "inferred" and rep["flight_mode"]["landed_fraction"] > 0.99
            assert rep["n_events"] == 0 and rep["thrust_model"]["checked"] is False and rep["fallback"] is None
        else:  # the land detector is in the log: the mode comes from it
            assert rep["flight_mode"]["source"] == "log" and 0.5 < rep["flight_mode"]["landed_fraction"] < 1.0
            # a VTOL flown with the generic quad: the thrust model does not fit (floor and residual ~64 % of
            # m g, PWM at 9 Hz), said so, and the detector falls back to the lateral force and the high-g rule
            tm = rep["thrust_model"]
            assert tm["fits"] is False and tm["floor_fraction"] > 0.5 and tm["residual_fraction"] > 0.5
            assert tm["rotor_rate_hz"] < 15 and rep["fallback"].startswith("the thrust model does not fit")
            assert rep["settings"]["terms"] == ["force"] and "lateral" in rep["terms_used"]["force"]
            assert rep["settings"]["high_g_rule"] == "the whole flight" and rep["n_events"] == 0
            # the gated spans are listed: on the ground, settling after take-off, touchdown
            whys = {s["why"].split(" (")[0] for s in rep["gated_spans"]}
            assert whys == {"on the ground", "settling after take-off", "touchdown"}
            # --terms full keeps the thrust-map terms (and still says that the model does not fit)
            rep = _detect_json(out, terms="full")
            assert rep["settings"]["terms"] == ["force", "moment"] and rep["fallback"] is None
            assert rep["thrust_model"]["fits"] is False


# --------------------------------------------------------------------------- 6 blackbox, 8 wrong files

def _bbl():
    return find("betaflight-blackbox/example_smooth_tune.BBL") or real(
        "betaflight-blackbox/example_smooth_tune_first400k.BBL")


def test_blackbox_imports_in_si_units(tmp_path, capsys):
    from cio_jax.io import import_blackbox

    cut = real("betaflight-blackbox/example_smooth_tune_first400k.BBL")
    log = import_blackbox(cut)
    gen = json.loads(log.generator_json)
    assert gen["acc_1G"] == 2048 and gen["gyro_deg_s_per_lsb"] == 1.0 and "Betaflight 3.1.5" in gen["firmware"]
    assert gen["frames"]["truncated"] and gen["frames"]["dropped_before_first_I_frame"] == 7
    # uniform grid at the log's ~1980 Hz, seconds since the first frame
    assert log.time[0, 0] == 0.0 and np.median(np.diff(log.time[0])) == pytest.approx(1 / 1980, rel=1e-9)
    # SI: hovering, the specific force is ~ g along body z (FLU), rates a few rad/s at most
    a = log.accel[0]
    assert 9.3 < np.median(a[:, 2]) < 10.8 and np.abs(np.median(a[:, :2], axis=0)).max() < 0.5
    assert 0.5 < np.abs(log.gyro[0]).max() < 20.0            # rad/s, not deg/s
    # motor outputs in the log's DShot units, within its motorOutput range [138, 2047]
    assert log.rotor_pwm.shape == (1, log.n_steps, 4)
    assert log.rotor_pwm.min() >= 138 and log.rotor_pwm.max() <= 2047 and log.rotor_pwm.max() > 500
    assert gen["flight_modes"]["armed"] > 0.9
    # CLI, and the full file where it is available
    out = tmp_path / "bb.h5"
    assert main(["import", "blackbox", str(_bbl()), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["vehicle"] == "unknown" and "rotor_pwm" in s["fields"]
    back = read_log(out)
    assert back.source == "blackbox" and back.n_rotors == 4
    # no vehicle, 4 motors: detect says what to give
    assert main(["detect", str(out)]) == 2
    assert "no vehicle config and 4 rotor column(s)" in capsys.readouterr().err


def test_wrong_file_type_is_one_clear_line(tmp_path, capsys):
    ulg = real("px4-ulog-samples/sample_log_small.ulg")
    cases = [
        (["import", "csv", str(ulg)], "this is a PX4 ULog file, not a CSV text file with a header row; use `cio import ulog`"),
        (["import", "rosbag", str(ulg)], "this is a PX4 ULog file, not a ROS 1 .bag"),
        (["import", "ulog", str(_bbl())], "this is a Betaflight/Cleanflight blackbox log, not a PX4 ULog file"),
        (["import", "blackbox", str(ulg)], "this is a PX4 ULog file, not a Betaflight/Cleanflight blackbox log"),
    ]
    binary = tmp_path / "x.csv"
    binary.write_bytes(bytes(range(256)) * 8)
    cases.append((["import", "csv", str(binary)], "this is a binary file, not a CSV text file"))
    latin = tmp_path / "latin.csv"
    latin.write_bytes(b"t,ax\n" + b"1,2\n" * 10 + "caf\u00e9,3\n".encode("latin-1"))
    cases.append((["import", "csv", str(latin)], "not UTF-8 text"))
    for argv, msg in cases:
        assert main([*argv, "--out", str(tmp_path / "o.h5")]) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------- 9 baselines

def _quiet(T=2000, dt=0.004, seed=0):
    rng = np.random.default_rng(seed)
    a = np.zeros((1, T, 3))
    a[..., 2] = 9.81
    a += 0.2 * rng.standard_normal(a.shape)
    g = 0.02 * rng.standard_normal((1, T, 3))
    return a, g, dt


def test_baselines_fire_on_their_rule_and_not_on_a_quiet_flight():
    from cio_jax.detection import baselines as bl

    a, g, dt = _quiet()
    quiet = [bl.high_g(a, dt), bl.high_g(a, dt, axis="x"), bl.betaflight_crash(g, dt),
             bl.arducopter_crash_check(a, dt), bl.crazyflie_supervisor(a, dt)]
    assert [int(e.onset.sum()) for e in quiet] == [0] * 5
    k = 1000
    # high-g: a 3 g deceleration spike along x for 20 ms (ArduPilot Plane CRASH_ACC_THRESH, 2 g)
    hit = a.copy()
    hit[0, k:k + 5, 0] = -3.0 * 9.81
    for axis in ("x", "norm"):
        ev = bl.high_g(hit, dt, axis=axis)
        assert ev.onset.sum() == 1 and np.argmax(ev.onset[0]) == k
    # Betaflight: the rate jumps to 600 deg/s within 5 ms (d/dt ~ 120 000 deg/s^2 > 50 000) at zero setpoint
    gy = g.copy()
    gy[0, k:, 0] = np.minimum(np.arange(2000 - k) * dt / 0.005, 1.0) * 600 * np.pi / 180
    ev = bl.betaflight_crash(gy, dt)
    assert ev.onset.sum() == 1 and k <= np.argmax(ev.onset[0]) <= k + 5
    # ...and a commanded flip at the same rate is not a crash (setpoint above 350 deg/s)
    assert bl.betaflight_crash(gy, dt, setpoint=gy).onset.sum() == 0
    # ArduCopter: lying at 45 deg, still, for 2 s -> fires 2 s after it starts
    tilt = a.copy()
    tilt[0, k:] = [0.0, 9.81 * np.sin(np.pi / 4), 9.81 * np.cos(np.pi / 4)]
    ev = bl.arducopter_crash_check(tilt, dt)
    assert ev.onset.sum() == 1 and np.argmax(ev.onset[0]) == pytest.approx(k + 2.0 / dt - 1, abs=2)
    short = a.copy()
    short[0, k:k + 400] = tilt[0, k]                           # 1.6 s only: no crash
    assert bl.arducopter_crash_check(short, dt).onset.sum() == 0
    # Crazyflie: upside down (a_z = -g) for 0.1 s; free fall (|a| ~ 0) for 1 s
    up = a.copy()
    up[0, k:k + 50, 2] = -9.81
    ev = bl.crazyflie_supervisor(up, dt)
    assert ev.onset.sum() == 1 and np.argmax(ev.onset[0]) == pytest.approx(k + 0.1 / dt - 1, abs=1)
    ff = a.copy()
    ff[0, k:k + 300] = 0.0
    ev = bl.crazyflie_supervisor(ff, dt)
    assert ev.onset.sum() == 1 and np.argmax(ev.onset[0]) == pytest.approx(k + 1.0 / dt - 1, abs=1)


def test_cli_baselines_on_a_gentle_contact(tmp_path, capsys):
    cfg = model.load("px4_450")
    log = multirotor_flight(cfg, impacts=((6.0, (0.3 * cfg.weight, 0.0, 0.0), 0.05),), pwm=True, seed=7)
    rep = _detect_json(write_log(tmp_path / "g.h5", log), baselines=True)
    names = [b["name"] for b in rep["baselines"]]
    assert names == ["high_g", "betaflight_crash", "arducopter_crash_check", "crazyflie_supervisor"]
    assert rep["recall"] == 1.0 and rep["false_alarms_per_min"] == 0.0      # ours finds the gentle push
    assert all(b["recall"] == 0.0 and b["n_false_alarms"] == 0 for b in rep["baselines"])  # theirs miss it
