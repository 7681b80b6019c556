"""Flight-log schema (cio_jax.io): round trips, streaming, every bad-input case, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import cio_jax.model as model
from cio_jax.errors import SchemaError
from cio_jax.io import (
    FIELDS,
    TRUTH_FIELDS,
    FlightLog,
    LogWriter,
    Truth,
    concat,
    iter_log,
    log_info,
    read_log,
    require,
    validate,
    write_log,
)

VEHICLE = model.default().to_toml()


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def make_log(E=3, T=50, *, truth=True, rotor=("speed", "pwm"), encoder=True, attitude=True,
             seed=0, n_rotors=8) -> FlightLog:
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.01 + rng.uniform(0, 1, (E, 1))
    kw = dict(
        time=t,
        accel=rng.normal(size=(E, T, 3)) + np.array([0, 0, 9.81]),
        gyro=rng.normal(size=(E, T, 3)),
        mode=(rng.uniform(size=(E, T)) > 0.5).astype(np.int8),
        vehicle_toml=VEHICLE,
        generator_json=json.dumps({"scenario": "test", "seed": seed}),
        source="sim",
    )
    if attitude:
        kw["attitude"] = _unit(rng.normal(size=(E, T, 4)))
    if encoder:
        kw["encoder_counts"] = rng.integers(-5000, 5000, size=(E, T, 2)).astype(np.int64)
        kw["counts_per_rev"] = 4096
    if "speed" in rotor:
        kw["rotor_speed"] = rng.uniform(50, 150, (E, T, n_rotors))
    if "pwm" in rotor:
        kw["rotor_pwm"] = rng.uniform(1000, 2000, (E, T, n_rotors))
    if truth:
        coll = rng.uniform(size=(E, T)) > 0.8
        normal = _unit(rng.normal(size=(E, T, 3))) * coll[..., None]
        kw["truth"] = Truth(
            position=rng.normal(size=(E, T, 3)), velocity=rng.normal(size=(E, T, 3)),
            quat=_unit(rng.normal(size=(E, T, 4))), angular_velocity=rng.normal(size=(E, T, 3)),
            wheel_angle=rng.normal(size=(E, T, 2)), wheel_rate=rng.normal(size=(E, T, 2)),
            contact_force=rng.normal(size=(E, T, 3)), contact_moment=rng.normal(size=(E, T, 3)),
            wheel_contact_force=rng.normal(size=(E, T, 2, 3)),
            wheel_contact_point=rng.normal(size=(E, T, 2, 3)),
            in_collision=coll, normal=normal, floor_contact=rng.uniform(size=(E, T)) > 0.5,
        )
    return FlightLog(**kw)


def assert_logs_equal(a: FlightLog, b: FlightLog):
    for f in FIELDS:
        x, y = getattr(a, f.attr), getattr(b, f.attr)
        assert (x is None) == (y is None), f.path
        if x is not None:
            assert x.dtype == y.dtype, f.path
            np.testing.assert_array_equal(x, y, err_msg=f.path)
    assert (a.truth is None) == (b.truth is None)
    if a.truth is not None:
        for f in TRUTH_FIELDS:
            x, y = getattr(a.truth, f.attr), getattr(b.truth, f.attr)
            assert (x is None) == (y is None), f.path
            if x is not None:
                assert x.dtype == y.dtype, f.path
                np.testing.assert_array_equal(x, y, err_msg=f.path)
    for k in ("counts_per_rev", "vehicle_toml", "generator_json", "source"):
        assert getattr(a, k) == getattr(b, k), k


def _no_temp(d: Path):
    return [p.name for p in d.iterdir() if p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("E", [1, 4])
@pytest.mark.parametrize("truth", [True, False])
def test_round_trip(tmp_path, E, truth):
    log = make_log(E=E, truth=truth)
    p = write_log(tmp_path / "a.h5", log)
    back = read_log(p)
    assert_logs_equal(log, back)
    assert back.n_episodes == E and back.n_steps == 50 and back.n_rotors == 8
    assert model.loads(back.vehicle_toml) == model.loads(VEHICLE)
    assert back.generator()["scenario"] == "test"
    assert _no_temp(tmp_path) == []


def test_minimal_imu_only_log(tmp_path):
    log = make_log(E=2, truth=False, rotor=(), encoder=False, attitude=False)
    back = read_log(write_log(tmp_path / "imu.h5", log))
    assert_logs_equal(log, back)
    assert back.n_rotors is None
    with pytest.raises(SchemaError, match=r"/rotor/speed or /rotor/pwm: missing.*thrust fitting"):
        require(back, "rotor", purpose="thrust fitting")
    with pytest.raises(SchemaError, match="/encoder/counts"):
        require(back, "encoder")
    with pytest.raises(SchemaError, match="/truth"):
        require(back, "truth")
    require(back, "imu", "vehicle")  # present


def test_partial_truth_and_require(tmp_path):
    log = make_log(E=2, truth=False).replace(truth=Truth(position=np.zeros((2, 50, 3))))
    back = read_log(write_log(tmp_path / "p.h5", log))
    assert back.truth.present() == ("position",)
    require(back, "truth", "truth/position", "rotor", "/rotor/pwm")
    with pytest.raises(SchemaError, match="/truth/contact_force"):
        require(back, "truth/contact_force")
    with pytest.raises(SchemaError, match="unknown field"):
        require(back, "rotor/speeds")


def test_episode_selection(tmp_path):
    log = make_log(E=6)
    p = write_log(tmp_path / "s.h5", log)
    assert_logs_equal(read_log(p, episodes=2), log[2])
    assert_logs_equal(read_log(p, episodes=-1), log[5])
    assert_logs_equal(read_log(p, episodes=slice(1, 4)), log[1:4])
    assert_logs_equal(read_log(p, episodes=[4, 0, 4]), log[[4, 0, 4]])
    assert log[1:3].truth.wheel_contact_force.shape == (2, 50, 2, 3)
    assert log[3].n_episodes == 1
    with pytest.raises(SchemaError, match="out of range"):
        read_log(p, episodes=[7])
    with pytest.raises(SchemaError, match="out of range"):
        read_log(p, episodes=6)


def test_streaming_writer(tmp_path):
    chunks = [make_log(E=e, seed=i) for i, e in enumerate([3, 1, 5])]
    chunks = [c.replace(generator_json=chunks[0].generator_json) for c in chunks]
    p = tmp_path / "stream.h5"
    with LogWriter(p) as w:
        for c in chunks:
            w.append(c)
        assert not p.exists()  # only after the block ends
    assert w.n_episodes == 9
    back = read_log(p)
    assert_logs_equal(back, concat(chunks))
    # chunked, resizable datasets
    with h5py.File(p) as h:
        assert h["/imu/gyro"].maxshape[0] is None and h["/imu/gyro"].chunks is not None
        assert h["/imu/gyro"].attrs["units"] == "rad/s" and h["/imu/gyro"].attrs["frame"] == "body"
    got = list(iter_log(p, chunk_episodes=4))
    assert [c.n_episodes for c in got] == [4, 4, 1]
    assert_logs_equal(concat(got), back)
    info = log_info(p)
    assert info["n_episodes"] == 9 and info["n_steps"] == 50 and "/truth/normal" in info["fields"]


def test_streaming_many_episodes_bounded(tmp_path):
    """1e4 episodes in chunks of 500 (memory bounded by one chunk)."""
    base = make_log(E=500, T=20, truth=False, encoder=False, attitude=False, rotor=("speed",))
    p = tmp_path / "big.h5"
    with LogWriter(p, source="sim", generator_json='{"bench": 1}') as w:
        for _ in range(20):
            w.append(base)
    info = log_info(p)
    assert info["n_episodes"] == 10_000 and info["generator_json"] == '{"bench": 1}'
    np.testing.assert_array_equal(read_log(p, episodes=9_999).gyro[0], base.gyro[-1])


def test_streaming_incompatible_chunks(tmp_path):
    p = tmp_path / "x.h5"
    with pytest.raises(SchemaError, match="fields differ.*'/rotor/pwm'"):
        with LogWriter(p) as w:
            w.append(make_log(E=2))
            w.append(make_log(E=2, rotor=("speed",)))
    assert not p.exists() and _no_temp(tmp_path) == []
    with pytest.raises(SchemaError, match="T = 30 differs"):
        with LogWriter(p) as w:
            w.append(make_log(E=2))
            w.append(make_log(E=2, T=30))
    with pytest.raises(SchemaError, match="no episodes"):
        with LogWriter(p):
            pass
    assert not p.exists() and _no_temp(tmp_path) == []


# --------------------------------------------------------------------------- atomic writes

def test_failed_stream_leaves_nothing(tmp_path):
    p = tmp_path / "fail.h5"
    with pytest.raises(RuntimeError):
        with LogWriter(p) as w:
            w.append(make_log(E=2))
            raise RuntimeError("simulator crashed")
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "keep.h5"
    good = make_log(E=1)
    write_log(p, good)
    import cio_jax.files
    from cio_jax.errors import WriteError

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(cio_jax.files.os, "replace", boom)
    with pytest.raises(WriteError, match="disk full"):  # one line naming the file, not an OSError
        write_log(p, make_log(E=2, seed=5))
    monkeypatch.undo()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.h5"]
    assert_logs_equal(read_log(p), good)


def test_invalid_log_never_written(tmp_path):
    log = make_log(E=2)
    bad = log.replace(gyro=log.gyro[..., :2])
    with pytest.raises(SchemaError, match="/imu/gyro"):
        write_log(tmp_path / "b.h5", bad)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- validate (in memory)

def test_validate_messages():
    log = make_log(E=4, T=100)
    assert validate(log) is log
    cases = [
        (log.replace(gyro=log.gyro[..., 0]),
         r"^/imu/gyro: expected shape \(E, T, 3\) = \(4, 100, 3\), got \(4, 100\)$"),
        (log.replace(accel=log.accel.astype(np.float32)), r"^/imu/accel: expected dtype float64, got float32$"),
        (log.replace(accel=None), r"^/imu/accel: missing \(required\)$"),
        (log.replace(mode=log.mode.astype(np.int64)), r"^/mode: expected dtype int8"),
        (log.replace(mode=np.full((4, 100), 3, np.int8)), r"^/mode: expected 0 \(flying\) or 1"),
        (log.replace(rotor_pwm=log.rotor_pwm[..., :4]), r"^/rotor/pwm: expected shape \(E, T, n_rotors\) = \(4, 100, 8\)"),
        (log.replace(attitude=log.attitude * 2), r"^/imu/attitude: expected unit quaternions"),
        (log.replace(counts_per_rev=0), r"^/encoder/counts@counts_per_rev: expected an int > 0"),
        (log.replace(counts_per_rev=None), r"^/encoder/counts@counts_per_rev"),
        (log.replace(encoder_counts=log.encoder_counts.astype(np.float64)), r"^/encoder/counts: expected dtype int64"),
        (log.replace(vehicle_toml="name = 3"), r"^/@vehicle_toml: not a valid vehicle config"),
        (log.replace(generator_json="{"), r"^/@generator_json: not valid JSON"),
        (log.replace(source=""), r"^/@source"),
        (log.replace(truth=Truth(normal=np.ones((4, 100, 3)))), r"^/truth/normal: expected unit \(or zero\)"),
        (log.replace(truth=Truth(in_collision=np.zeros((4, 100), np.int8))), r"^/truth/in_collision: expected dtype bool"),
        (log.replace(truth=Truth(wheel_contact_point=np.zeros((4, 100, 3)))),
         r"^/truth/wheel_contact_point: expected shape \(E, T, 2, 3\) = \(4, 100, 2, 3\)"),
    ]
    for bad, pattern in cases:
        with pytest.raises(SchemaError, match=pattern):
            validate(bad)
    # rotor count must match the vehicle
    quad = log.replace(rotor_speed=log.rotor_speed[..., :4], rotor_pwm=log.rotor_pwm[..., :4])
    with pytest.raises(SchemaError, match=r"^/rotor: 4 rotor columns but the vehicle config"):
        validate(quad)
    validate(quad.replace(vehicle_toml=""))  # vehicle unknown: fine


def test_validate_time_and_nonfinite():
    log = make_log(E=2, T=10)
    t = log.time.copy()
    t[1, 5] = t[1, 4]
    with pytest.raises(SchemaError, match=r"^/time: not strictly increasing in episode 1 at sample 5"):
        validate(log.replace(time=t))
    g = log.gyro.copy()
    g[0, 3, 1] = np.nan
    with pytest.raises(SchemaError, match=r"^/imu/gyro: 1 non-finite value\(s\) \(NaN first at index \(0, 3, 1\)\)"):
        validate(log.replace(gyro=g))
    v = log.truth.velocity.copy()
    v[1, 0, 0] = np.inf
    with pytest.raises(SchemaError, match=r"^/truth/velocity: .*Inf"):
        validate(log.replace(truth=Truth(velocity=v)))
    with pytest.raises(SchemaError, match=r"^/time: expected shape \(E, T\)"):
        validate(log.replace(time=log.time[0]))


# --------------------------------------------------------------------------- bad files

def _corrupt(path: Path, fn):
    with h5py.File(path, "r+") as h:
        fn(h)


def _replace_ds(h, name, data, attrs_from=None):
    old = dict(h[name].attrs)
    del h[name]
    ds = h.create_dataset(name, data=data)
    for k, v in old.items():
        ds.attrs[k] = v


BAD_FILES = {
    "missing gyro": (lambda h: h.__delitem__("/imu/gyro"), r"/imu/gyro: missing \(required\)"),
    "wrong shape": (lambda h: _replace_ds(h, "/imu/gyro", h["/imu/gyro"][..., 0]),
                    r"/imu/gyro: expected shape \(E, T, 3\) = \(4, 100, 3\), got \(4, 100\)"),
    "wrong dtype": (lambda h: _replace_ds(h, "/imu/accel", h["/imu/accel"][()].astype(np.float32)),
                    r"/imu/accel: expected dtype float64, got float32"),
    "wrong units": (lambda h: h["/imu/gyro"].attrs.__setitem__("units", "deg/s"),
                    r"/imu/gyro@units: expected 'rad/s', got 'deg/s'"),
    "missing frame": (lambda h: h["/imu/accel"].attrs.__delitem__("frame"), r"/imu/accel@frame: missing attribute"),
    "time not increasing": (lambda h: h["/time"].__setitem__((2, 7), 0.0), r"/time: not strictly increasing in episode 2"),
    "nan": (lambda h: h["/rotor/speed"].__setitem__((0, 1, 2), np.nan), r"/rotor/speed: 1 non-finite"),
    "inf in truth": (lambda h: h["/truth/contact_force"].__setitem__((3, 1, 0), np.inf), r"/truth/contact_force: .*Inf"),
    "unknown field": (lambda h: h.create_dataset("/imu/gyros", data=np.zeros(3)), r"/imu/gyros: unknown field in /imu"),
    "unknown group": (lambda h: h.create_group("/junk"), r"/junk: unknown member"),
    "no counts_per_rev": (lambda h: h["/encoder/counts"].attrs.__delitem__("counts_per_rev"),
                          r"/encoder/counts@counts_per_rev: missing"),
    "bad counts_per_rev": (lambda h: h["/encoder/counts"].attrs.__setitem__("counts_per_rev", -2),
                           r"/encoder/counts@counts_per_rev: expected an int > 0"),
    "wrong schema": (lambda h: h.attrs.__setitem__("schema", "other"), r"/@schema: expected 'cio_jax.flightlog'"),
    "wrong version": (lambda h: h.attrs.__setitem__("schema_version", 2), r"/@schema_version"),
    "no vehicle attr": (lambda h: h.attrs.__delitem__("vehicle_toml"), r"/@vehicle_toml: missing root attribute"),
    "bad vehicle": (lambda h: h.attrs.__setitem__("vehicle_toml", "x = 1"), r"/@vehicle_toml: not a valid vehicle"),
    "mode values": (lambda h: h["/mode"].__setitem__((0, 0), 7), r"/mode: expected 0 \(flying\) or 1"),
    "bad quaternion": (lambda h: h["/truth/quat"].__setitem__((1, 1), [1.0, 1.0, 0.0, 0.0]),
                       r"/truth/quat: expected unit quaternions"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file(tmp_path, case):
    fn, pattern = BAD_FILES[case]
    p = write_log(tmp_path / "bad.h5", make_log(E=4, T=100))
    _corrupt(p, fn)
    with pytest.raises(SchemaError, match=pattern) as ei:
        read_log(p)
    assert str(p) in str(ei.value)


def test_extra_group_ignored_and_not_hdf5(tmp_path):
    p = write_log(tmp_path / "x.h5", make_log(E=1))
    _corrupt(p, lambda h: h.create_dataset("/extra/notes", data=np.arange(3)))
    read_log(p)
    q = tmp_path / "text.h5"
    q.write_text("not hdf5")
    with pytest.raises(SchemaError, match="not a readable HDF5 file.*a text file.*cio import csv"):
        read_log(q)
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "nope.h5")
    # a raw log given where a flight log is expected: the error says which importer
    u = tmp_path / "flight.ulg"
    u.write_bytes(b"ULog\x01\x12\x35" + bytes(64))
    with pytest.raises(SchemaError, match=r"a PX4 ULog file.*`cio import ulog .*flight\.ulg --out log\.h5`"):
        read_log(u)
    b = tmp_path / "noise.bin"
    b.write_bytes(b"\x00\x01" * 50)
    with pytest.raises(SchemaError, match="not a readable HDF5 file.*looks like a binary file$"):
        read_log(b)


def test_trim_heap_finds_glibc_on_linux():
    """``cio_jax._heap.trim_heap`` (streaming memory) is a real malloc_trim on Linux
    with glibc, a no-op elsewhere; it never raises."""
    import platform
    import sys

    from cio_jax import _heap

    assert isinstance(_heap.trim_heap(), bool)
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert _heap._glibc() is not None


def test_peak_rss_is_the_process_own_not_its_parents():
    """``cio_jax._heap.peak_rss_mb`` (the benchmarks' peak memory) reports a child's own
    peak: Linux carries ``ru_maxrss`` across exec, so a child of a parent holding 300 MB
    would report at least that (it did: the streaming benchmark's 1247 MB was its parent's)."""
    import subprocess
    import sys

    import numpy as np

    from cio_jax._heap import peak_rss_mb

    held = np.ones(300 * 2**20 // 8)   # 300 MB, touched
    assert peak_rss_mb() >= 300
    code = "from cio_jax._heap import peak_rss_mb; print(peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    del held
    assert 0 < child < 200, child


def test_windows_cut_episodes_into_consecutive_windows():
    """``FlightLog.windows(n)``: (E, T, ...) -> (E * (T // n), n, ...), episode by episode,
    every field and every truth field alike, the remainder of each episode dropped."""
    log = make_log(E=2)
    T = log.n_steps
    n = T // 3 - 1                       # 3 windows per episode and a remainder
    w = log.windows(n)
    assert w.n_episodes == 6 and w.n_steps == n
    for e in range(2):
        for k in range(3):
            src = slice(k * n, (k + 1) * n)
            np.testing.assert_array_equal(w.time[3 * e + k], log.time[e, src])
            np.testing.assert_array_equal(w.accel[3 * e + k], log.accel[e, src])
            np.testing.assert_array_equal(w.truth.velocity[3 * e + k], log.truth.velocity[e, src])
    validate(w)
    with pytest.raises(SchemaError, match="longer than the log"):
        log.windows(T + 1)
    with pytest.raises(SchemaError, match="integer >= 2"):
        log.windows(1)
