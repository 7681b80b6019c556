"""Importers: PX4 ULog (real sample files), ROS 1/ROS 2 bags written here with rosbags, CSV."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.errors import ConfigError
from cio_jax.io import (
    LogImportError,
    builtin_mapping,
    convert_attitude,
    import_csv,
    import_rosbag,
    import_ulog,
    load_mapping,
    parse_mapping,
    read_log,
)
from cio_jax.geometry import quat_to_rot as _quat_to_matrix

from _realdata import find

ULOG = (find("px4-ulog-samples/sample.ulg") or Path("px4-ulog-samples/sample.ulg")).parent
needs_ulog = pytest.mark.skipif(not (ULOG / "sample.ulg").is_file(),
                                reason="real ULog samples not found (tests/_realdata.py)")


def _px4(**changes) -> dict:
    import tomllib

    d = tomllib.loads(builtin_mapping("px4_ulog").read_text())
    for k, v in changes.items():
        if k.startswith("streams."):
            d["streams"][k.split(".", 1)[1]] = v
        else:
            d[k] = v
    return d


# --------------------------------------------------------------------------- frames

def test_attitude_conversion_ned_frd_to_enu_flu():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    W = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])    # NED -> ENU
    B = np.diag([1.0, -1.0, -1.0])                         # FRD -> FLU
    out = convert_attitude(q, W, B)
    np.testing.assert_allclose(_quat_to_matrix(out), W @ _quat_to_matrix(q) @ B.T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-12)
    # identity PX4 attitude (body FRD aligned with NED: nose north) = ours: nose north, z up
    o = convert_attitude(np.array([[1.0, 0, 0, 0]]), W, B)
    np.testing.assert_allclose(_quat_to_matrix(o)[0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x_body -> north = +y ENU
    np.testing.assert_allclose(_quat_to_matrix(o)[0] @ [0, 0, 1], [0, 0, 1], atol=1e-12)


# --------------------------------------------------------------------------- ULog

@needs_ulog
def test_ulog_sample_frames_and_units(tmp_path):
    log = import_ulog(ULOG / "sample.ulg", builtin_mapping("px4_ulog"))
    assert log.source == "ulog" and log.n_episodes == 1 and log.n_steps > 10_000
    assert log.rotor_pwm.shape == (1, log.n_steps, 4) and log.encoder_counts is None
    np.testing.assert_array_equal(log.rotor_pwm, 900.0)    # disarmed bench log: PWM_DISARMED
    np.testing.assert_allclose(np.median(np.diff(log.time[0])), 0.004, rtol=0.01)  # sensor_combined stamps
    # FLU: at rest the accelerometer reads about +g on z
    a = log.accel[0].mean(axis=0)
    assert 9.3 < a[2] < 10.2 and np.linalg.norm(a) == pytest.approx(9.81, abs=0.3)
    # attitude consistent with the accelerometer: R^T e_z (up in body) is along the specific force
    R = _quat_to_matrix(log.attitude[0])
    up_body = R[:, 2, :]                                    # (R^T e_z) = third row of R
    cos = np.sum(up_body * log.accel[0], -1) / np.linalg.norm(log.accel[0], axis=-1)
    assert np.median(cos) > 0.995
    gen = json.loads(log.generator_json)
    assert gen["importer"] == "ulog" and gen["streams"]["accel"]["source"] == "topic 'sensor_combined'"
    back = read_log(__import__("cio_jax.io", fromlist=["write_log"]).write_log(tmp_path / "u.h5", log))
    np.testing.assert_array_equal(back.accel, log.accel)


@needs_ulog
def test_ulog_small_with_mode_and_rate():
    d = _px4(rate_hz=100.0, **{"streams.mode": {"topic": "vehicle_land_detected", "fields": ["landed"]}})
    log = import_ulog(ULOG / "sample_log_small.ulg", parse_mapping(d, format="ulog"))
    np.testing.assert_allclose(np.diff(log.time[0]), 0.01, atol=1e-9)
    assert set(np.unique(log.mode)) == {0, 1}              # took off and landed
    assert log.rotor_pwm.max() > 1400


@needs_ulog
def test_ulog_errors_name_topic_and_field():
    with pytest.raises(LogImportError, match=r"topic 'actuator_outputs_x' .*not in the log"):
        import_ulog(ULOG / "sample.ulg", parse_mapping(_px4(**{"streams.rotor_pwm": {
            "topic": "actuator_outputs_x", "fields": ["output[0]"]}}), format="ulog"))
    with pytest.raises(LogImportError, match=r"topic 'sensor_combined': no field 'gyro_deg\[0\]'"):
        import_ulog(ULOG / "sample.ulg", parse_mapping(_px4(**{"streams.gyro": {
            "topic": "sensor_combined", "fields": ["gyro_deg[0]", "gyro_rad[1]", "gyro_rad[2]"]}}), format="ulog"))
    with pytest.raises(LogImportError, match=r"topic 'actuator_outputs': gap of .* exceeds max_gap_s"):
        import_ulog(ULOG / "sample.ulg", parse_mapping(_px4(max_gap_s=0.08, **{"streams.rotor_pwm": {
            "topic": "actuator_outputs", "fields": ["output[0]"], "interp": "linear"}}), format="ulog"))
    with pytest.raises(LogImportError, match="this is a text file, not a PX4 ULog file"):
        import_ulog(Path(__file__), builtin_mapping("px4_ulog"))


def test_mapping_errors_name_the_key(tmp_path):
    base = {"format": "csv", "csv": {"time": "t"}, "streams": {
        "accel": {"fields": ["a", "b", "c"]}, "gyro": {"fields": ["d", "e", "f"]}}}
    parse_mapping(base)
    cases = [
        ({"streams": {"accel": base["streams"]["accel"]}}, r"streams.gyro: missing"),
        ({"streams": {**base["streams"], "gyros": {"fields": ["x"]}}}, r"streams.gyros: unknown stream"),
        ({"streams": {**base["streams"], "accel": {"fields": ["a", "b"]}}}, r"streams.accel.fields: expected 3"),
        ({"streams": {**base["streams"], "accel": {"fields": ["a", "b", "c"], "axes": ["x", "x", "z"]}}},
         r"streams.accel.axes: .* uses an input axis twice"),
        ({"streams": {**base["streams"], "gyro": {"fields": ["d", "e", "f"], "units": "furlong/s"}}},
         r"streams.gyro.units: cannot convert 'furlong/s' to 'rad/s'"),
        ({"streams": {**base["streams"], "encoder": {"fields": ["l", "r"]}}}, r"streams.encoder.counts_per_rev"),
        ({"rate_hz": -1}, r"rate_hz: expected a finite number > 0"),
        ({"format": "xml"}, r"format: expected one of"),
        ({"bogus": 1}, r"bogus: unknown key"),
    ]
    for change, pattern in cases:
        with pytest.raises(ConfigError, match=pattern):
            parse_mapping({**base, **change})
    with pytest.raises(ConfigError, match="the importer is 'ulog'"):
        parse_mapping(base, format="ulog")
    p = tmp_path / "m.toml"
    p.write_text("format = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_mapping(p)


# --------------------------------------------------------------------------- CSV

def _write_csv(path: Path, t_ms, cols: dict):
    names = ["t_ms", *cols]
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        for i, t in enumerate(t_ms):
            fh.write(",".join([repr(float(t))] + [repr(float(cols[c][i])) for c in cols]) + "\n")


def test_csv_units_and_resampling(tmp_path):
    t = np.arange(0, 2000, 7.0)                            # 7 ms steps, resampled to 100 Hz
    s = t * 1e-3
    cols = {"ax": 0.1 * s, "ay": -0.2 + 0 * s, "az": 1.0 + 0 * s,        # g
            "gx": 10 * s, "gy": 0 * s, "gz": -5 + 0 * s}                  # deg/s
    cols.update({f"rpm{i + 1}": 6000 + 60 * s + i for i in range(8)})    # rpm
    _write_csv(tmp_path / "f.csv", t, cols)
    log = import_csv(tmp_path / "f.csv", builtin_mapping("flight_csv"))
    g = 9.80665
    np.testing.assert_allclose(np.diff(log.time[0]), 0.01, atol=1e-12)
    np.testing.assert_allclose(log.accel[0, :, 0], 0.1 * log.time[0] * g, atol=1e-12)  # linear: exact
    np.testing.assert_allclose(log.accel[0, :, 2], g)
    np.testing.assert_allclose(log.gyro[0, :, 0], np.deg2rad(10 * log.time[0]), atol=1e-12)
    np.testing.assert_allclose(log.rotor_speed[0, :, 3], (6003 + 60 * log.time[0]) / 60, rtol=1e-12)
    assert log.vehicle().name == "rollocopter"


def test_csv_errors_name_the_column(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("t_ms,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n10,1,,3,4,5,6\n")
    with pytest.raises(LogImportError, match=r"column 'ay', row 3: not a number"):
        import_csv(p, builtin_mapping("flight_csv"))
    p.write_text("t_ms,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n10,1,2,3,4,5,6\n")
    with pytest.raises(LogImportError, match=r"column 'rpm1' \(stream rotor_speed\) not in the file"):
        import_csv(p, builtin_mapping("flight_csv"))
    p.write_text("t_ms,ax,ay,az,gx,gy,gz,rpm1,rpm2,rpm3,rpm4,rpm5,rpm6,rpm7,rpm8\n"
                 "0,1,2,3,4,5,6,1,1,1,1,1,1,1,1\n0,1,2,3,4,5,6,1,1,1,1,1,1,1,1\n")
    with pytest.raises(LogImportError, match="duplicate time stamp"):
        import_csv(p, builtin_mapping("flight_csv"))


# --------------------------------------------------------------------------- ROS bags

def _ros_messages(ts, ros1: bool, n=300):
    """IMU at 200 Hz (linear signals: interpolation is exact), joints at 50 Hz, rotors at 100 Hz."""
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Imu, JS = T["sensor_msgs/msg/Imu"], T["sensor_msgs/msg/JointState"]
    F64, Layout = T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/MultiArrayLayout"]
    t0 = 1000.0

    def hdr(t):
        stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return Header(seq=0, stamp=stamp, frame_id="base") if ros1 else Header(stamp=stamp, frame_id="base")

    out = []
    z9 = np.zeros(9)
    c, s = math.cos(0.1), math.sin(0.1)
    for k in range(n):
        t = t0 + k * 0.005
        msg = Imu(header=hdr(t), orientation=Q(x=0.0, y=0.0, z=s, w=c), orientation_covariance=z9,
                  angular_velocity=V3(x=0.5 * (t - t0), y=0.0, z=-0.1), angular_velocity_covariance=z9,
                  linear_acceleration=V3(x=0.0, y=1.0, z=9.81), linear_acceleration_covariance=z9)
        out.append(("/imu/data", Imu, msg, t + 0.002))
    for k in range(n // 4):
        t = t0 + k * 0.02
        ang = 2.0 * (t - t0)
        msg = JS(header=hdr(t), name=["left", "right"], position=np.array([ang, -ang]),
                 velocity=np.array([2.0, -2.0]), effort=np.zeros(2))
        out.append(("/wheels/joint_states", JS, msg, t + 0.001))
    for k in range(n // 2):
        t = t0 + k * 0.01
        msg = F64(layout=Layout(dim=[], data_offset=0), data=np.full(8, 2 * math.pi * (100.0 + (t - t0))))
        out.append(("/rotors/speed", F64, msg, t))
    out.sort(key=lambda m: m[3])
    return out


def _write_bag(path: Path, ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        w = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        w = Writer(path, version=9)
        ser = ts.serialize_cdr
    conns = {}
    with w:
        for topic, typ, msg, t in _ros_messages(ts, ros1):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ.__msgtype__, typestore=ts)
            w.write(conns[topic], int(round(t * 1e9)), ser(msg, typ.__msgtype__))
    return path


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_rosbag_import(tmp_path, ros1):
    bag = _write_bag(tmp_path / ("f.bag" if ros1 else "f_ros2"), ros1)
    log = import_rosbag(bag, builtin_mapping("ros_imu"))
    t = log.time[0]
    assert log.source == "rosbag" and log.n_rotors == 8
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    np.testing.assert_allclose(log.gyro[0, :, 0], 0.5 * (t - 1000.0), atol=1e-6)
    np.testing.assert_allclose(log.accel[0], np.broadcast_to([0.0, 1.0, 9.81], log.accel[0].shape))
    np.testing.assert_allclose(log.attitude[0], np.broadcast_to([math.cos(0.1), 0, 0, math.sin(0.1)], (len(t), 4)),
                               atol=1e-12)
    # rotor speeds: rad/s -> rev/s, bag receive time, linear in t
    np.testing.assert_allclose(log.rotor_speed[0, :, 0], 100.0 + (t - 1000.0), atol=1e-6)
    # encoders: rad -> counts (4096/rev), zero-order hold of 50 Hz joint states
    assert log.counts_per_rev == 4096 and log.encoder_counts.dtype == np.int64
    held = 2.0 * (np.floor((t - 1000.0) / 0.02 + 1e-9) * 0.02)
    np.testing.assert_allclose(log.encoder_counts[0, :, 0], np.rint(held * 4096 / (2 * math.pi)), atol=1)
    np.testing.assert_array_equal(log.encoder_counts[0, :, 1], -log.encoder_counts[0, :, 0])


def test_rosbag_errors(tmp_path):
    bag = _write_bag(tmp_path / "g.bag", True)
    import tomllib

    d = tomllib.loads(builtin_mapping("ros_imu").read_text())
    d["streams"]["rotor_speed"]["topic"] = "/rotors/rpm"
    with pytest.raises(LogImportError, match=r"topic '/rotors/rpm' not in the bag"):
        import_rosbag(bag, parse_mapping(d, format="rosbag"))
    d = tomllib.loads(builtin_mapping("ros_imu").read_text())
    d["streams"]["gyro"]["fields"] = ["angular_velocity.x", "angular_velocity.y", "angular_velocity.w"]
    with pytest.raises(LogImportError, match=r"topic '/imu/data'.* has no field 'w'"):
        import_rosbag(bag, parse_mapping(d, format="rosbag"))
    d = tomllib.loads(builtin_mapping("ros_imu").read_text())
    d["streams"]["rotor_speed"]["time"] = "header"
    with pytest.raises(LogImportError, match=r"topic '/rotors/speed'.*no header"):
        import_rosbag(bag, parse_mapping(d, format="rosbag"))


# --------------------------------------------------------------------------- CLI

@needs_ulog
def test_cli_import_ulog(tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["import", "ulog", str(ULOG / "sample.ulg"), "--out", str(out), "--rate", "100", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] > 6000 and summary["vehicle"] == "px4_450"  # the mapping's generic stand-in
    log = read_log(out)
    assert log.rotor_pwm is not None and log.source == "ulog"
    # the bench log cannot be fitted: the rotors never spin (PWM_DISARMED throughout)
    assert main(["sysid", "thrust", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "rotors idle" in err


def test_cli_import_errors(tmp_path, capsys):
    assert main(["import", "csv", str(tmp_path / "none.csv"), "--out", str(tmp_path / "x.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "some.csv").write_text("t,ax\n0,1\n")  # inputs are checked first (docs/cli.md)
    assert main(["import", "csv", str(tmp_path / "some.csv"), "--mapping", "nosuch",
                 "--out", str(tmp_path / "x.h5")]) == 2
    assert "no built-in mapping" in capsys.readouterr().err


_LPOS = """std_msgs/Header header
float32 x
float32 y
float32 z
float32 vx
float32 vy
float32 vz
bool xy_valid
bool z_valid
bool v_xy_valid
bool v_z_valid
"""


def test_rosbag_reference_validity_flags(tmp_path):
    """Reference streams from a bag honour validity flags in the same message, as the ULog
    and CSV mappings do (PX4's ROS 2 ``VehicleLocalPosition``: v_xy_valid, v_z_valid;
    here a ROS 1 bag, which carries its message definitions): flagged samples are NaN
    and masked per component, and the import reports them."""
    import tomllib

    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(_LPOS, "px4_msgs/msg/VehicleLocalPosition"))
    T = ts.types
    Time, Header, LP = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"], T["px4_msgs/msg/VehicleLocalPosition"]
    path = tmp_path / "ref.bag"
    msgs = list(_ros_messages(ts, True))
    for k in range(150):                       # 100 Hz over the IMU's 1.5 s; xy invalid for t < 1000.5
        t = 1000.0 + k * 0.01
        hdr = Header(seq=0, stamp=Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9))), frame_id="map")
        msgs.append(("/fmu/out/vehicle_local_position", LP,
                     LP(header=hdr, x=0.0, y=0.0, z=0.0, vx=1.0, vy=2.0, vz=-0.5, xy_valid=False, z_valid=True,
                        v_xy_valid=t >= 1000.5, v_z_valid=True), t))
    msgs.sort(key=lambda m: m[3])
    conns = {}
    with Writer(path) as w:
        for topic, typ, msg, t in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ.__msgtype__, typestore=ts)
            w.write(conns[topic], int(round(t * 1e9)), ts.serialize_ros1(msg, typ.__msgtype__))
    d = tomllib.loads(builtin_mapping("ros_imu").read_text())
    ref = dict(topic="/fmu/out/vehicle_local_position", fields=["vy", "vx", "vz"], axes=["x", "y", "-z"],
               units="m/s", time="header", frame="world", source="estimate", label="PX4 vehicle_local_position")
    d["streams"]["reference_velocity"] = dict(ref, valid=["v_xy_valid", "v_xy_valid", "v_z_valid"])
    d["streams"]["reference_position"] = dict(ref, fields=["y", "x", "z"], units="m", valid=["xy_valid", "xy_valid",
                                                                                          "z_valid"])
    del d["streams"]["reference_position"]["frame"]
    log = import_rosbag(path, parse_mapping(d, format="rosbag"))
    r, t = log.reference, log.time[0]
    assert r.source == "estimate" and r.label == "PX4 vehicle_local_position"
    vv, pv = np.asarray(r.velocity_valid[0]), np.asarray(r.position_valid[0])
    late = t >= 1000.5 - 1e-9                  # on a valid source sample, or both bracketing ones valid
    np.testing.assert_array_equal(vv[:, 0], late & (t <= 1001.49 + 1e-9))
    np.testing.assert_array_equal(vv[:, 0], vv[:, 1])
    assert vv[:, 2][t <= 1001.49].all() and not pv[:, :2].any() and pv[:, 2][t <= 1001.49].all()
    v = np.asarray(r.velocity[0])
    np.testing.assert_allclose(v[vv[:, 0]][:, :2], np.broadcast_to([2.0, 1.0], (int(vv[:, 0].sum()), 2)))
    assert np.isnan(v[~vv[:, 0], 0]).all() and np.allclose(v[vv[:, 2], 2], 0.5)
    lost = " ".join(json.loads(log.generator_json)["streams"]["lost"])
    assert "x invalid in 50" in lost and "y invalid in 50 of 150 source samples" in lost
    # a flag path the message lacks names the stream's valid key
    d["streams"]["reference_velocity"]["valid"] = ["v_valid"]
    with pytest.raises(LogImportError, match=r"reference_velocity\.valid.*has no field 'v_valid'"):
        import_rosbag(path, parse_mapping(d, format="rosbag"))
