"""The CLI contract (docs/cli.md): a bad-input corpus generated at test time.

Every bad case, one per failure class and per subcommand, must give exit code 2, ONE
message line on stderr naming the problem, no traceback, and leave the working
directory exactly as it was (no file at --out or beside it, an existing file intact).
The corpus runs in-process (``cio_jax.cli.main``); subprocesses only for signals and
the file-size limit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import h5py
import jax
import numpy as np
import pytest

import cio_jax.cli as cli
from cio_jax import _jaxcache, model
from cio_jax.cli import SIGTERM_GRACE_S, SUBCOMMANDS, Terminated, _fields, build_parser, main
from cio_jax.cli._options import print_json, progress
from cio_jax.cli._parser import CioArgumentParser
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.files import WriteError, save_figure
from cio_jax.io import ULOG_MAGIC, FlightLog, Truth, read_log, ulog_truncation, write_log
from cio_jax.jsonio import Undefined
from cio_jax.model.mjcf import vehicle_mjcf
from cio_jax.tuning import data_from_log

BUILTIN = model.default()
ROTORS8 = BUILTIN.n_rotors


# --------------------------------------------------------------------------- fixtures

def _log(E=2, T=60, *, gap=False, accel_spike=None, collisions=True, vehicle=BUILTIN) -> FlightLog:
    rng = np.random.default_rng(1)
    t = np.tile(np.arange(T) * 0.01, (E, 1))
    if gap:
        t[:, T // 2:] += 1.0  # a 1 s hole in /time
    quat = np.zeros((E, T, 4)); quat[..., 0] = 1.0
    coll = np.zeros((E, T), bool)
    if collisions:
        coll[:, 20:25] = True
    normal = np.zeros((E, T, 3)); normal[coll] = [1.0, 0.0, 0.0]
    accel = rng.normal(0, 0.1, (E, T, 3)) + [0, 0, 9.81]
    truth = Truth(position=np.zeros((E, T, 3)), velocity=np.zeros((E, T, 3)), quat=quat,
                  angular_velocity=np.zeros((E, T, 3)), in_collision=coll, normal=normal,
                  contact_force=np.zeros((E, T, 3)))
    return FlightLog(time=t, accel=accel, gyro=rng.normal(0, 0.01, (E, T, 3)),
                     mode=np.zeros((E, T), np.int8),
                     encoder_counts=np.zeros((E, T, 2), np.int64), counts_per_rev=4096,
                     rotor_speed=np.full((E, T, vehicle.n_rotors), 110.0), truth=truth,
                     vehicle_toml=vehicle.to_toml(), generator_json="{}", source="test")


def _stand_csv(nan_cell=False) -> str:
    rows = ["weight[g],pwm,vbat[V],rpm1,rpm2,rpm3,rpm4"]
    for lvl in range(0, 8):
        pwm = lvl * 8000
        rpm = 0 if lvl == 0 else 4000 + 2500 * lvl
        w = 0.0 if lvl == 0 else 1.2e-7 * 4 * rpm ** 2 / 9.81 * 1e3 / 3600
        for k in range(6):
            rows.append(f"{w + 0.01 * k:.4f},{pwm},3.9,{rpm},{rpm},{rpm},{rpm}")
    if nan_cell:  # one NaN load-cell reading in a steady sample (level 4, its 5th sample)
        rows[1 + 4 * 6 + 4] = "nan," + rows[1 + 4 * 6 + 4].split(",", 1)[1]
    return "\n".join(rows) + "\n"


def _flight_csv(n=200) -> str:
    head = "t_ms,ax,ay,az,gx,gy,gz," + ",".join(f"rpm{i}" for i in range(1, 9))
    lines = [head]
    for k in range(n):
        lines.append(f"{k * 10},0,0,1,0,0,0," + ",".join(["6000"] * 8))
    return "\n".join(lines) + "\n"


def _vehicle_toml(**edits) -> str:
    text = BUILTIN.to_toml()
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus")
    write_log(d / "log.h5", _log())
    write_log(d / "gap.h5", _log(gap=True))
    # absurd IMU samples: written behind the writer's back (the reader must flag them)
    write_log(d / "spike.h5", _log())
    with h5py.File(d / "spike.h5", "r+") as h:
        a = h["/imu/accel"][...]
        a[0, 5, 0] = 1e200
        h["/imu/accel"][...] = a
    v4 = _vehicle_toml(**{
        "azimuth_deg = [-45.0, 45.0, 135.0, -135.0, 45.0, -45.0, -135.0, 135.0]": "azimuth_deg = [-45.0, 45.0, 135.0, -135.0]",
        "layer = [1, 1, 1, 1, -1, -1, -1, -1]": "layer = [1, 1, 1, 1]",
        "spin = [1, -1, 1, -1, -1, 1, -1, 1]": "spin = [1, -1, 1, -1]"})
    (d / "v4.toml").write_text(v4)
    (d / "good.toml").write_text(BUILTIN.to_toml())
    (d / "latin1.toml").write_bytes(BUILTIN.to_toml().replace('name = "rollocopter"', 'name = "caf\xe9"').encode("latin-1"))
    (d / "inertia.toml").write_text(_vehicle_toml(**{"body_inertia = [0.09, 0.074, 0.09]": "body_inertia = [0.5, 0.074, 0.09]"}))
    (d / "huge.toml").write_text(_vehicle_toml(**{"diameter = 0.2286": "diameter = 1e100"}))
    (d / "weak.toml").write_text(_vehicle_toml(**{"max_speed = 200.0": "max_speed = 20.0"}))
    (d / "quote.toml").write_text(_vehicle_toml(**{'name = "rollocopter"': 'name = "rollo\\"copter\\\\ <x&y>"'}))
    (d / "binary.csv").write_bytes(bytes(range(256)) * 4)
    (d / "stand.csv").write_text(_stand_csv())
    (d / "stand_bom.csv").write_bytes(b"\xef\xbb\xbf" + _stand_csv().encode())
    (d / "stand_nan.csv").write_text(_stand_csv(nan_cell=True))
    (d / "flight.csv").write_text(_flight_csv())
    (d / "existing.h5").write_bytes(b"precious bytes")
    (d / "plotfile").write_text("not a directory")
    (d / "outdir").mkdir()
    (d / "good.json").write_text("{}")
    (d / "scenario_latin1.toml").write_bytes('[scenario]\nfamily = "wall"\n# caf\xe9\n'.encode("latin-1"))
    return d


def _snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def _run(capsys, argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# --------------------------------------------------------------------------- the corpus
# (class, argv with {d} for the corpus directory, a fragment the one line must contain)

CASES = [
    # 1. an output that would destroy an input
    ("1", ["sysid", "thrust", "{d}/log.h5", "--vehicle", "{d}/good.toml", "--vehicle-out", "{d}/good.toml"], "would destroy the input"),
    ("1", ["import", "ulog", "{d}/existing.h5", "--out", "{d}/existing.h5"], "would destroy the input"),
    ("1", ["import", "csv", "{d}/flight.csv", "--out", "{d}/flight.csv"], "--out"),
    ("1", ["simulate", "--scenario", "{d}/scenario_latin1.toml", "--out", "{d}/scenario_latin1.toml"], "--"),
    ("5", ["sweep", "{d}/scenario_latin1.toml", "--out", "{d}/sw"], "not UTF-8"),
    # 3. write failures, checked before the work
    ("3", ["sweep", "{d}/nope.toml", "--out", "{d}/sw"], "nope.toml"),
    ("3", ["simulate", "--episodes", "1", "--out", "{d}/outdir"], "is a directory"),
    ("3", ["demo", "--episodes", "1", "--out", "{d}/nodir/x.h5"], "does not exist"),
    ("3", ["import", "csv", "{d}/flight.csv", "--out", "{d}/outdir"], "is a directory"),
    ("3", ["detect", "{d}/log.h5", "--plot", "{d}/plotfile"], "expected a directory"),
    ("3", ["evaluate", "{d}/log.h5", "--plot", "{d}/plotfile"], "expected a directory"),
    ("3", ["sysid", "thrust", "{d}/log.h5", "--vehicle-out", "{d}/nodir/fit.toml"], "--vehicle-out"),
    ("3", ["sysid", "stand", "{d}/stand.csv", "--plot", "{d}/plotfile"], "expected a directory"),
    ("3", ["encoder", "--ts", "0.01", "--tau", "0.1", "--signal", "0.05", "--plot", "{d}/noise.jpg"], "unsupported plot format"),
    # 4. unbounded requests
    ("4", ["simulate", "--episodes", "1000000000", "--out", "{d}/big.h5"], "--episodes"),
    ("4", ["simulate", "--episodes", "200000", "--chunk", "200000", "--out", "{d}/big.h5"], "memory"),
    ("4", ["demo", "--episodes", "1e9", "--out", "{d}/big.h5"], "--episodes"),
    ("4", ["import", "csv", "{d}/flight.csv", "--rate", "1e9", "--out", "{d}/big.h5"], "--rate"),
    ("4", ["import", "csv", "{d}/flight.csv", "--rate", "1e13", "--force", "--out", "{d}/big.h5"], "memory"),
    ("4", ["encoder", "--ts", "0.01", "--tau", "0.1", "--signal", "0.05", "--plot", "{d}/outdir", "--mc-steps", "1e9"], "--mc-steps"),
    # 5. text that is not UTF-8
    ("5", ["vehicle", "--vehicle", "{d}/latin1.toml"], "not UTF-8"),
    ("5", ["simulate", "--scenario", "{d}/scenario_latin1.toml", "--out", "{d}/s.h5"], "not UTF-8"),
    ("5", ["import", "csv", "{d}/binary.csv", "--out", "{d}/b.h5"], "binary"),
    ("5", ["import", "csv", "{d}/flight.csv", "--mapping", "{d}/latin1.toml", "--out", "{d}/b.h5"], "not UTF-8"),
    ("5", ["sysid", "stand", "{d}/binary.csv"], "binary"),
    ("5", ["detect", "{d}/log.h5", "--config", "{d}/latin1.toml"], "not UTF-8"),
    # 6. NaN and nonsense options
    ("6", ["detect", "{d}/log.h5", "--threshold", "nan"], "--threshold"),
    ("6", ["detect", "{d}/log.h5", "--tau", "nan"], "--tau"),
    ("6", ["detect", "{d}/log.h5", "--wheel-weight", "nan"], "--wheel-weight"),
    ("6", ["detect", "{d}/log.h5", "--threshold", "inf"], "--threshold"),
    ("6", ["detect", "{d}/log.h5", "--threshold", "1", "--threshold-off", "3"], "--threshold-off"),
    ("6", ["detect", "{d}/log.h5", "--threshold-off", "1e6"], "--threshold-off"),
    ("6", ["detect", "{d}/log.h5", "--threshold-off", "-1"], "--threshold-off"),
    ("6", ["detect", "{d}/log.h5", "--min-duration", "-1"], "--min-duration"),
    ("6", ["detect", "{d}/log.h5", "--episodes", "::0"], "--episodes"),
    ("6", ["demo", "--threshold", "-1", "--out", "{d}/d.h5"], "--threshold"),
    ("6", ["simulate", "--seed", "-1", "--out", "{d}/s.h5"], "--seed"),
    ("6", ["simulate", "--seed", str(2 ** 80), "--out", "{d}/s.h5"], "--seed"),
    ("6", ["import", "csv", "{d}/flight.csv", "--rate", "inf", "--out", "{d}/s.h5"], "--rate"),
    ("6", ["sysid", "stand", "{d}/stand.csv", "--rotors", "0"], "--rotors"),
    ("6", ["evaluate", "{d}/log.h5", "--delay", "nan"], "--delay"),
    ("6", ["encoder", "--ts", "nan", "--tau", "0.1", "--signal", "0.05"], "--ts"),
    ("6", ["vehicle", "--json", "--vehicle", "{d}/missing.toml"], "no such file"),
    # 7. results that are not numbers
    ("7", ["sysid", "stand", "{d}/stand_nan.csv"], "stand_nan.csv"),
    ("7", ["detect", "{d}/spike.h5"], "beyond any sensor's range"),
    ("7", ["sysid", "thrust", "{d}/spike.h5"], "beyond any sensor's range"),
    # 8. configs that would break later
    ("8", ["vehicle", "--vehicle", "{d}/inertia.toml"], "triangle inequality"),
    ("8", ["vehicle", "--vehicle", "{d}/huge.toml"], "rotor.diameter"),
    ("8", ["simulate", "--config", "{d}/inertia.toml", "--out", "{d}/s.h5"], "mass.body_inertia"),
    # 9. mismatches
    ("9", ["detect", "{d}/log.h5", "--vehicle", "{d}/v4.toml"], "4 rotors"),
    ("9", ["evaluate", "{d}/log.h5", "--vehicle", "{d}/v4.toml"], "4 rotors"),
    ("9", ["sysid", "thrust", "{d}/log.h5", "--vehicle", "{d}/v4.toml"], "4 rotors"),
    ("9", ["detect", "{d}/gap.h5"], "/time: a hole"),
    ("9", ["evaluate", "{d}/gap.h5"], "/time: a hole"),
    ("9", ["sysid", "thrust", "{d}/gap.h5"], "/time: a hole"),
    # 10. messages that name the flag, not a file or a temporary
    ("10", ["detect", "{d}/log.h5", "--episodes", "-1"], "--episodes"),
    ("10", ["sysid", "thrust", "{d}/log.h5", "--vehicle", "nope.toml"], "--vehicle"),
    ("10", ["evaluate", "{d}/log.h5", "--episodes", "5"], "--episodes: episode 5 out of range"),
    ("10", ["tune", "{d}/log.h5", "--episodes", "5"], "--episodes: episode 5 out of range"),  # one syntax
    ("6", ["tune", "{d}/log.h5", "--episodes", "3:3"], "--episodes"),
    ("10", ["simulate", "--episodes", "-1", "--out", "{d}/s.h5"], "--episodes"),
    # the subcommands added with tuning, navigation and the flight budget
    ("1", ["noise", "{d}/log.h5", "--static", "0:0.1", "--out", "{d}/log.h5"], ".json"),
    ("1", ["tune", "{d}/log.h5", "--out", "{d}/good.yaml", "--init", "{d}/good.json"], "would overwrite the input --init"),
    ("3", ["tune", "{d}/log.h5", "--plot", "{d}/plotfile"], "expected a directory"),
    ("6", ["tune", "{d}/log.h5", "--validation", "nan"], "--validation"),
    ("6", ["tune", "{d}/log.h5", "--lr", "-1"], "--lr"),
    ("6", ["tune", "{d}/log.h5", "--polish", "-1"], "--polish"),
    ("6", ["tune", "{d}/log.h5", "--window", "100"], "--window 100: expected between 2 samples"),
    ("6", ["tune", "{d}/log.h5", "--window", "0"], "--window"),
    ("6", ["noise", "{d}/log.h5", "--static", "0:0.1", "--episode", "-1"], "--episode"),
    ("6", ["navigate", "--maze", "paper", "--episodes", "0"], "--episodes"),
    ("6", ["budget", "--bound", "nan"], "--bound"),
]


@pytest.mark.parametrize("cls,argv,fragment", CASES, ids=[f"class{c}-{a[0]}-{i}" for i, (c, a, _) in enumerate(CASES)])
def test_bad_input(corpus, capsys, monkeypatch, cls, argv, fragment):
    # the progress lines a slow machine prints before a late error (every ~10 s of work, tested on
    # their own below) are not part of the error: the one-line rule is about the error itself
    monkeypatch.setenv("CIO_PROGRESS", "0")
    before = _snapshot(corpus)
    rc, out, err = _run(capsys, [a.format(d=corpus) for a in argv])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert "Traceback" not in err and "Traceback" not in out
    assert len(lines) == 1, err
    assert fragment in lines[0], lines[0]
    assert lines[0].startswith("cio "), lines[0]
    assert "nan" not in out.lower()
    assert _snapshot(corpus) == before  # nothing left at --out or beside it; existing files intact


def test_every_subcommand_in_the_corpus():
    names = {a[0] for _, a, _ in CASES}

    assert {s.rstrip("_") for s in SUBCOMMANDS} <= names


def test_permission_denied_is_one_line(corpus, capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores modes: the write itself must fail cleanly instead
            ro.chmod(0o700)
            (ro / "x.h5").mkdir()
            argv = ["import", "csv", corpus / "flight.csv", "--out", ro / "x.h5"]
            frag = "is a directory"
        else:
            argv = ["import", "csv", corpus / "flight.csv", "--out", ro / "x.h5"]
            frag = "permission denied"
        rc, _, err = _run(capsys, argv)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and frag in err
    finally:
        ro.chmod(0o700)


# --------------------------------------------------------------------------- valid controls

def test_controls_pass(corpus, capsys, tmp_path):
    # a name with quotes, a backslash and XML metacharacters is escaped in TOML and MJCF
    rc, out, err = _run(capsys, ["vehicle", "--json", "--vehicle", corpus / "quote.toml"])
    assert rc == 0, err
    cfg = model.load(corpus / "quote.toml")
    assert model.loads(cfg.to_toml()).name == 'rollo"copter\\ <x&y>'
    import mujoco


    mujoco.MjModel.from_xml_string(vehicle_mjcf(cfg))
    # a vehicle that cannot lift its weight loads, with one warning line
    rc, out, err = _run(capsys, ["vehicle", "--vehicle", corpus / "weak.toml"])
    assert rc == 0 and "cannot lift its weight" in err and len(err.strip().splitlines()) == 1
    # a UTF-8 BOM (Excel) in a CSV is fine
    rc, out, err = _run(capsys, ["sysid", "stand", corpus / "stand_bom.csv", "--json"])
    assert rc == 0, err
    fit = json.loads(out)["fits"][0]
    assert np.isfinite(fit["speed_to_thrust"]["parameters"]["C_T"]["value"])
    # an encoder signal so large that any encoder meets the rule: no negative bit count
    rc, out, err = _run(capsys, ["encoder", "--ts", "0.01", "--tau", "0.1", "--signal", "1e300", "--json"])
    assert rc == 0, err
    for row in json.loads(out)["results"].values():
        assert row["bits"] == 1 and "any encoder" in row["note"]
    # import, then --vehicle and --config mean the same
    out_h5 = tmp_path / "flight.h5"
    rc, out, err = _run(capsys, ["import", "csv", corpus / "flight.csv", "--out", out_h5, "--config", "builtin"])
    assert rc == 0, err
    assert read_log(out_h5).n_steps > 100


def test_evaluate_free_flight_prints_no_nan(corpus, capsys, tmp_path):
    """No collisions: 'within 1 s after collisions' is n/a (text) and null (JSON)."""
    p = tmp_path / "free.h5"
    write_log(p, _log(E=1, T=150, collisions=False))  # > 1 s: ekf._evaluate._after_mask fails on shorter logs
    rc, out, err = _run(capsys, ["evaluate", p, "--events", "truth"])
    assert rc == 0, err
    assert "nan" not in out.lower() and "n/a (no collision updates)" in out
    rc, out, err = _run(capsys, ["evaluate", p, "--events", "truth", "--json"])
    assert rc == 0, err
    m = json.loads(out)  # allow_nan=False in the printer: NaN cannot appear
    assert m["vel_rmse_after_collision_cio"] is None


# --------------------------------------------------------------------------- library side (classes 5, 8, 11)

def test_library_errors_name_the_file_and_key(corpus):
    with pytest.raises(ConfigError, match="latin1.toml: not UTF-8"):
        model.load(corpus / "latin1.toml")
    with pytest.raises(ConfigError, match="no such vehicle config file"):  # no CLI flag in a library message
        model.load(corpus / "missing.toml")
    with pytest.raises(SchemaError, match="/imu/accel: value 1e\\+200"):
        read_log(corpus / "spike.h5")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        model.load(corpus / "weak.toml")
    assert any("cannot lift" in str(x.message) for x in w)


def test_output_files_respect_umask(tmp_path):
    old = os.umask(0o022)
    try:
        write_log(tmp_path / "a.h5", _log(E=1))
        assert (tmp_path / "a.h5").stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        write_log(tmp_path / "b.h5", _log(E=1))
        assert (tmp_path / "b.h5").stat().st_mode & 0o777 == 0o600
    finally:
        os.umask(old)


def test_fletcher32_detects_a_flipped_byte(tmp_path):
    p = tmp_path / "c.h5"
    write_log(p, _log(E=1))
    with h5py.File(p) as h:
        ds = h["/imu/gyro"]
        assert ds.fletcher32
        off = ds.id.get_chunk_info(0).byte_offset  # chunked: the first chunk
    raw = bytearray(p.read_bytes())
    raw[off + 17] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(SchemaError, match="/imu/gyro.*checksum"):
        read_log(p)


def test_chunks_fit_small_logs(tmp_path):
    p = tmp_path / "four.h5"
    log = _log(E=4, T=400)
    write_log(p, log)
    data = sum(np.asarray(getattr(log, f)).nbytes for f in ("time", "accel", "gyro", "mode", "encoder_counts", "rotor_speed"))
    data += sum(np.asarray(getattr(log.truth, f)).nbytes for f in ("position", "velocity", "quat", "angular_velocity",
                                                                    "in_collision", "normal", "contact_force"))
    assert p.stat().st_size < 1.3 * data + 64 * 1024, (p.stat().st_size, data)


def test_truncated_ulog_is_detected(tmp_path):
    msgs = b"".join(len(b).to_bytes(2, "little") + b"D" + b for b in (b"x" * 30, b"y" * 50, b"z" * 70))
    whole = ULOG_MAGIC + b"\x01" + b"\x00" * 8 + msgs
    (tmp_path / "ok.ulg").write_bytes(whole)
    (tmp_path / "cut.ulg").write_bytes(whole[:-20])
    assert ulog_truncation(tmp_path / "ok.ulg") is None
    assert "truncated ULog" in ulog_truncation(tmp_path / "cut.ulg")


def test_broken_subcommand_is_an_error(monkeypatch, capsys):
    monkeypatch.setattr(cli, "SUBCOMMANDS", cli.SUBCOMMANDS + ("no_such_module_xyz",))
    rc = cli.main(["no_such_module_xyz"])
    err = capsys.readouterr().err
    assert rc == 2 and "failed to import" in err and len(err.strip().splitlines()) == 1


def _one_subcommand(monkeypatch, name, func):
    """``cio NAME`` runs ``func`` through ``cio_jax.cli.main`` (its error printing)."""

    def parser(only=None):
        p = CioArgumentParser(prog="cio")
        sub = p.add_subparsers(dest="command", parser_class=CioArgumentParser)
        sub.add_parser(name).set_defaults(func=func)
        return p

    monkeypatch.setattr(cli, "build_parser", parser)


@pytest.mark.parametrize("field, flags, command, printed", [
    ("loss", {"loss": "--loss"}, "tune", "cio tune: error: --loss: expected nll or mse, got 'x'"),
    ("episodes", {"episodes": {"tune": "--episodes", "sweep": "--runs"}}, "sweep",
     "cio sweep: error: --runs: expected nll or mse, got 'x'"),
    ("episodes", {"episodes": {"tune": "--episodes"}}, "noise", "cio noise: error: episodes: expected nll or mse, got 'x'"),
    ("vehicle.mass", {"loss": "--loss"}, "tune", "cio tune: error: vehicle.mass: expected nll or mse, got 'x'"),
    (None, {"loss": "--loss"}, "tune", "cio tune: error: expected nll or mse, got 'x'"),
])
def test_library_error_prints_the_flag_of_its_field(monkeypatch, capsys, field, flags, command, printed):
    """A library error names its field, never a flag; the CLI prints the flag that sets
    the field in that subcommand (cli/_fields.py), else the field as it is."""

    def run(args):
        raise ConfigError("expected nll or mse, got 'x'", field=field)

    _one_subcommand(monkeypatch, command, run)
    monkeypatch.setattr(_fields, "FLAGS", flags)
    rc = main([command])
    assert rc == 2
    assert capsys.readouterr().err == printed + "\n"


def test_the_field_table_names_each_field_once():
    """A field written twice in cli/_fields.py's FLAGS literal silently loses one entry:
    each key appears once (merge the per-command flags into one dict)."""
    import ast

    tree = ast.parse(Path(_fields.__file__).read_text())
    table = next(n.value for n in ast.walk(tree) if isinstance(n, ast.AnnAssign)
                 and getattr(n.target, "id", "") == "FLAGS")
    keys = [k.value for k in table.keys]
    assert sorted(k for k in set(keys) if keys.count(k) > 1) == []
    assert len(keys) == len(_fields.FLAGS) > 10


# --------------------------------------------------------------------------- subprocesses: signals, file-size limit

def _env():
    # (the persistent compilation cache off: these tests do not read or write the user's)
    env = dict(os.environ, CIO_PROGRESS="0", JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", CIO_JAX_CACHE="off")
    return env


def test_cio_process_keeps_its_compiles_and_library_calls_leave_jax_alone(tmp_path, capsys):
    """A `cio` process writes what it compiles into CIO_JAX_CACHE (one subdirectory per
    jaxlib and XLA_FLAGS), a second run finds it there, `off` writes nothing, and
    ``main([...])`` called from Python leaves JAX's cache setting as it was."""

    log = tmp_path / "x.h5"
    write_log(log, _log())
    cache, home = tmp_path / "xla", tmp_path / "home"
    home.mkdir()
    cmd = [sys.executable, "-m", "cio_jax.cli", "detect", str(log), "--json"]
    # (every compile is kept, however short: the test does not depend on this machine's speed)
    env = {**_env(), "CIO_JAX_CACHE": str(cache), "HOME": str(home), "CIO_JAX_CACHE_MIN_S": "0"}
    r = subprocess.run(cmd, capture_output=True, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    first = sorted(p.relative_to(cache) for p in cache.rglob("*") if p.is_file())
    assert first and all(len(p.parts) == 2 for p in first), first   # <config subdir>/<entry>
    r = subprocess.run(cmd, capture_output=True, env={**env, "JAX_LOG_COMPILES": "1"}, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    assert "Persistent compilation cache hit" in r.stderr.decode()     # loaded, not compiled again
    assert {p.relative_to(cache) for p in cache.rglob("*") if p.is_file()} >= set(first)
    kept = {p.relative_to(cache) for p in cache.rglob("*") if p.is_file()}
    r = subprocess.run(cmd, capture_output=True, env={**env, "CIO_JAX_CACHE": "off"}, cwd=tmp_path, timeout=300)
    assert r.returncode == 0 and not any(home.rglob("*")), list(home.rglob("*"))
    assert not (tmp_path / "off").exists() and {p.relative_to(cache) for p in cache.rglob("*") if p.is_file()} == kept
    before = jax.config.jax_compilation_cache_dir
    assert main(["detect", str(log), "--json"]) == 0
    capsys.readouterr()
    assert jax.config.jax_compilation_cache_dir == before


def test_compilation_cache_settings_pruning_and_unwritable_dirs(tmp_path, monkeypatch):
    """``_jaxcache``: the directory from CIO_JAX_CACHE (then the earlier
    CIO_SWEEP_JAX_CACHE, then ~/.cache), ``off`` disables; an unusable directory turns
    the cache off instead of failing (or warning on every compile); an oversized
    directory loses its oldest entries down to 3/4 of the cap."""


    monkeypatch.delenv("CIO_JAX_CACHE", raising=False)
    monkeypatch.setenv("CIO_SWEEP_JAX_CACHE", str(tmp_path / "old"))
    assert _jaxcache.cache_dir() == str(tmp_path / "old")
    monkeypatch.setenv("CIO_JAX_CACHE", str(tmp_path / "new"))
    assert _jaxcache.cache_dir() == str(tmp_path / "new")
    for off in ("off", "OFF", "", "none", "0"):
        monkeypatch.setenv("CIO_JAX_CACHE", off)
        assert _jaxcache.cache_dir() is None and _jaxcache.enable() is None
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("CIO_JAX_CACHE", str(tmp_path / "file" / "cache"))   # under a regular file
    before = jax.config.jax_compilation_cache_dir
    assert _jaxcache.enable() is None and jax.config.jax_compilation_cache_dir == before
    d = tmp_path / "entries"
    d.mkdir()
    for i in range(10):                  # 10 x 100 bytes, entry 0 the oldest
        p = d / f"e{i}"
        p.write_bytes(b"x" * 100)
        os.utime(p, (1000 + i, 1000 + i))
    assert _jaxcache.prune(str(d), max_bytes=2000) == 0 and len(list(d.iterdir())) == 10
    assert _jaxcache.prune(str(d), max_bytes=800) == 400           # down to <= 600 bytes
    assert sorted(p.name for p in d.iterdir()) == [f"e{i}" for i in range(4, 10)]


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_signal_keeps_existing_output(tmp_path, sig, code):
    out = tmp_path / "run.h5"
    out.write_bytes(b"the previous run")
    cmd = [sys.executable, "-m", "cio_jax.cli", "simulate", "--scenario", "free-flight", "--episodes", "100000",
           "--chunk", "2", "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), cwd=tmp_path)
    try:
        t0 = time.monotonic()
        while not any(x.name.endswith(".tmp") for x in tmp_path.iterdir()):  # the writer has started
            assert p.poll() is None, p.communicate()
            assert time.monotonic() - t0 < 240, "simulate never started writing"
            time.sleep(0.2)
        time.sleep(1.0)
        p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    err = err.decode()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert p.returncode == code, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert ("SIGTERM" if sig == signal.SIGTERM else "SIGINT") in lines[0]
    assert out.read_bytes() == b"the previous run"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["run.h5"]


def test_file_size_limit_is_one_line(corpus, tmp_path):
    """EFBIG (a file-size limit; ENOSPC takes the same path): one line, exit 2, no crash."""
    import resource

    big = tmp_path / "big.csv"
    big.write_text(_flight_csv(n=20000))
    out = tmp_path / "out.h5"
    out.write_bytes(b"keep me")

    assert resource.RLIMIT_FSIZE  # the limit is set inside the child (no preexec_fn with threads)
    prog = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000)); "
            "from cio_jax.cli import main; sys.exit(main(sys.argv[1:]))")
    cmd = [sys.executable, "-c", prog, "import", "csv", str(big), "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, env=_env(), cwd=tmp_path, timeout=300)
    err = r.stderr.decode()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert r.returncode == 2, err
    assert "Traceback" not in err and len(lines) == 1 and "too large" in lines[0], err
    assert out.read_bytes() == b"keep me"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["big.csv", "out.h5"]


def test_disk_full_is_one_line_before_writing(corpus, capsys, tmp_path, monkeypatch):
    """ENOSPC: the writer sees the free space cannot hold the chunk and stops first."""
    import types

    out = tmp_path / "full.h5"
    out.write_bytes(b"keep me")
    real = os.statvfs

    def full(path):
        st = real(path)
        return types.SimpleNamespace(f_bavail=0, f_frsize=st.f_frsize, f_blocks=st.f_blocks)

    monkeypatch.setattr(os, "statvfs", full)
    rc, _, err = _run(capsys, ["import", "csv", corpus / "flight.csv", "--out", out])
    monkeypatch.undo()
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "no space left" in err, err
    assert out.read_bytes() == b"keep me"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["full.h5"]


# --------------------------------------------------------------------------- more failure classes
# Figures and reports are written atomically; one precision option; one JSON printer;
# one progress bar; the EKF honours /valid masks; a fresh hostile corpus.

FLOAT32_RTOL = 2e-3   # float32 vs float64 metrics of a 1.2 s filter run (relative)
FLOAT32_ATOL = 1e-5   # ... and absolute [m/s], for metrics near zero

_REPO = Path(__file__).resolve().parents[1]


def _sources():
    for sub in ("cio_jax", "sweeps", "sysid"):
        yield from sorted((_REPO / sub).rglob("*.py"))


def test_every_writer_goes_through_the_atomic_helper():
    """No figure, GIF, CSV or JSON is written in place: savefig / mimsave / open(..., 'w')
    / write_text / np.save appear only in cio_jax/files.py (the one atomic helper)."""
    import re

    pats = re.compile(r"\.savefig\(|mimsave\(|mimwrite\(|imwrite\(|\.write_text\(|\.write_bytes\(|np\.save\(|"
                      r"\.to_csv\(|open\([^)]*['\"][wax]b?['\"]")
    bad = []
    for f in _sources():
        if f == _REPO / "cio_jax" / "files.py":
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if pats.search(line) and "tmp.write" not in line:
                bad.append(f"{f.relative_to(_REPO)}:{i}: {line.strip()}")
    assert not bad, bad


@pytest.mark.parametrize("failure,code", [("enospc", 2), ("sigint", 130), ("sigterm", 143)])
def test_plot_failure_leaves_no_partial_file(corpus, capsys, tmp_path, monkeypatch, failure, code):
    """A figure write that fails or is interrupted half-way: the old figure is intact,
    no temporary is left, one line, the conventional exit code."""
    import errno

    import matplotlib.figure


    plots = tmp_path / "plöts"  # a unicode directory name
    plots.mkdir()
    (plots / "stand_stand.png").write_bytes(b"the previous figure")

    def half_then_fail(self, fname, *a, **k):
        Path(fname).write_bytes(b"\x89PNG half a figure")
        raise {"enospc": OSError(errno.ENOSPC, "No space left on device"), "sigint": KeyboardInterrupt(),
               "sigterm": Terminated()}[failure]

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_then_fail)
    rc, out, err = _run(capsys, ["sysid", "stand", corpus / "stand.csv", "--plot", plots])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == code, err
    assert len(lines) == 1 and "Traceback" not in err, err
    if failure == "enospc":
        assert "no space left" in lines[0] and "stand_stand.png" in lines[0]
    assert sorted(p.name for p in plots.iterdir()) == ["stand_stand.png"]
    assert (plots / "stand_stand.png").read_bytes() == b"the previous figure"


def test_figures_respect_umask(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    old = os.umask(0o027)
    try:
        save_figure(plt.figure(), tmp_path / "a.svg")
        assert (tmp_path / "a.svg").stat().st_mode & 0o777 == 0o640
        assert (tmp_path / "a.svg").read_text().lstrip().startswith("<?xml")
    finally:
        os.umask(old)
    with pytest.raises(WriteError, match="unsupported figure format '.jpg'"):
        save_figure(plt.figure(), tmp_path / "a.jpg")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.svg"]


# --- one precision option

PRECISION_COMMANDS = ("demo", "detect", "evaluate", "tune", "navigate")


def test_precision_option_is_shared(corpus):
    parser = build_parser()
    log = str(corpus / "log.h5")
    base = {"demo": [], "detect": [log], "evaluate": [log], "tune": [log], "navigate": []}
    for cmd in PRECISION_COMMANDS:
        assert parser.parse_args([cmd, *base[cmd]]).precision == "float64"
        assert parser.parse_args([cmd, *base[cmd], "--float32"]).precision == "float32"
        with pytest.raises(SystemExit):
            parser.parse_args([cmd, *base[cmd], "--float32", "--float64"])


def test_float32_changes_the_dtype_and_agrees(capsys, tmp_path):
    p = tmp_path / "prec.h5"
    write_log(p, _log(E=1, T=120))
    x64 = bool(jax.config.jax_enable_x64)
    res = {}
    for prec in ("float32", "float64"):
        rc, out, err = _run(capsys, ["evaluate", p, "--events", "truth", "--json", "--" + prec])
        assert rc == 0, err
        res[prec] = json.loads(out)
        assert res[prec]["float"] == prec  # the dtype the filter ran in (its state's)
        assert bool(jax.config.jax_enable_x64) == x64  # the switch does not leak out of the command
    for key in ("vel_rmse_cio", "vel_rmse_imu", "vel_rmse_final_cio", "vel_nees_mean_cio"):
        assert res["float32"][key] == pytest.approx(res["float64"][key], rel=FLOAT32_RTOL, abs=FLOAT32_ATOL), key


# --- one JSON printer, one progress bar

def test_one_json_printer(capsys):
    print_json({"a": np.float32(1.5), "b": np.arange(2), "c": float("nan"), "d": np.inf, "e": Undefined("no collisions"),
                "f": np.bool_(True), "g": np.int64(3), "h": [np.nan], "i": {"j": np.float64("nan")}},
               reasons={"c": "no samples"})
    text = capsys.readouterr().out
    assert "NaN" not in text and "Infinity" not in text
    d = json.loads(text)
    assert d["a"] == 1.5 and d["b"] == [0, 1] and d["f"] is True and d["g"] == 3
    assert d["c"] is None and d["d"] is None and d["e"] is None and d["h"] == [None]
    assert d["null_reasons"] == {"c": "no samples", "d": "infinite", "e": "no collisions",
                                 "h[0]": "not a number (undefined)", "i.j": "not a number (undefined)"}


def test_one_encoder_and_one_progress_bar_in_the_sources():
    """Every subcommand prints JSON through print_json and shows progress through
    _options.progress: no second encoder, no hand-made bar."""
    import re

    bad = []
    for f in _sources():
        rel = str(f.relative_to(_REPO))
        src = f.read_text()
        if rel != "cio_jax/jsonio.py" and re.search(r"^def to_json(able)?\(", src, re.M):
            if "from cio_jax.jsonio import" not in src.split("def to_json", 1)[1][:600]:
                bad.append(f"{rel}: a second JSON encoder")
        if rel != "cio_jax/cli/_progress.py" and re.search(r"\btqdm\(|stderr\.write\(f?[\"']\\r", src):
            bad.append(f"{rel}: a progress bar of its own")
        if "progress_bar(" in src:
            bad.append(f"{rel}: progress_bar")
        if rel.startswith("cio_jax/cli/") and re.search(r"json\.dumps?\((?!to_jsonable)", src):
            bad.append(f"{rel}: json.dump without the encoder")
    assert not bad, bad


def test_progress_bar_with_the_engines_eta(monkeypatch):
    import io
    import types


    buf = io.StringIO()
    buf.isatty = lambda: True
    monkeypatch.setattr(sys, "stderr", buf)
    monkeypatch.setenv("CIO_PROGRESS", "1")
    with progress(0, "sweep x", types.SimpleNamespace(quiet=False, json=False), unit="units", eta="postfix") as bar:
        bar.set(3, total=10, ETA="42 s")
    assert "3/10 units" in buf.getvalue() and "ETA=42 s" in buf.getvalue()
    buf2 = io.StringIO()
    buf2.isatty = lambda: True
    monkeypatch.setattr(sys, "stderr", buf2)
    with progress(5, "x", types.SimpleNamespace(quiet=True, json=False)) as bar:
        bar.update(1)
    assert buf2.getvalue() == ""


# --- the EKF reads the importer's /valid masks

def _late_attitude_logs(tmp_path):
    log = _log(E=2, T=150)
    att = np.zeros((2, 150, 4)); att[..., 0] = 1.0
    valid = np.ones((2, 150), bool); valid[:, :40] = False  # the attitude topic starts 0.4 s late
    nan = att.copy(); nan[:, :40] = np.nan
    held = att.copy(); held[:, :40] = [0.0, 1.0, 0.0, 0.0]  # a value an importer held: upside down
    write_log(tmp_path / "att_late.h5", log.replace(attitude=nan, attitude_valid=valid))
    write_log(tmp_path / "att_held.h5", log.replace(attitude=held, attitude_valid=valid))
    return log, valid


def test_evaluate_honours_the_attitude_mask(capsys, tmp_path):
    _late_attitude_logs(tmp_path)
    res = {}
    for name in ("att_late", "att_held"):
        # the EKF fuses the AHRS attitude (the INS's aid is opt-in: --aid)
        rc, out, err = _run(capsys, ["evaluate", tmp_path / f"{name}.h5", "--estimator", "ekf", "--events", "truth",
                                     "--json"])
        assert rc == 0, err
        assert "NaN" not in out
        res[name] = json.loads(out)
        assert res[name]["attitude_fused"] is True
        assert np.isfinite(res[name]["vel_rmse_cio"]) and res[name]["ok_fraction_cio"] == 1.0
    # masked samples are skipped: what the importer left there does not matter
    assert res["att_late"]["vel_rmse_cio"] == res["att_held"]["vel_rmse_cio"]
    assert res["att_late"]["nis_gyro_mean_cio"] == res["att_held"]["nis_gyro_mean_cio"]
    rc, out, err = _run(capsys, ["evaluate", tmp_path / "att_late.h5", "--estimator", "ekf", "--events", "truth"])
    assert rc == 0 and "nan" not in out.lower(), out


def test_tune_inputs_honour_the_attitude_mask(tmp_path):
    """cio tune's log -> EKF input assembly: masked attitude samples are NaN (skipped)."""


    _, valid = _late_attitude_logs(tmp_path)
    with jax.enable_x64(True):
        data = data_from_log(read_log(tmp_path / "att_held.h5"), events="truth")
    att = np.asarray(data.inputs.attitude)
    assert np.isnan(att[:, :40]).all() and np.isfinite(att[:, 40:]).all()
    assert np.isfinite(np.asarray(data.x0)).all()


# --- a fresh bad-input corpus (other paths, other option combinations, real files)

_REAL = _REPO / "tests" / "data" / "real"


@pytest.fixture(scope="module")
def corpus2(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus2") / "dïr ✓"   # a unicode path with a space
    d.mkdir()
    write_log(d / "log.h5", _log(E=2, T=60))
    write_log(d / "one.h5", _log(E=1, T=1))        # a one-sample log
    write_log(d / "notruth.h5", dataclasses.replace(_log(E=1, T=60), truth=None))   # like a logged flight
    two = _log(E=2, T=60)
    write_log(d / "tworate.h5", two.replace(time=two.time * np.array([[1.0], [2.0]])))   # 100 Hz and 50 Hz
    for name in ("empty.h5", "empty.csv", "empty.toml", "empty.ulg", "empty.BBL", "empty.json"):
        (d / name).write_bytes(b"")
    (d / "flight.csv").write_text(_flight_csv())
    (d / "stand.csv").write_text(_stand_csv())
    (d / "veh.toml").write_text(BUILTIN.to_toml())
    (d / "link.h5").symlink_to(d / "log.h5")          # outputs that are inputs through a symlink
    (d / "link.toml").symlink_to(d / "veh.toml")
    (d / "tuned.json").symlink_to(d / "log.h5")       # tune's provenance file beside --out
    (d / "notdir").write_text("a file")
    (d / "plots").mkdir()
    (d / "spec.toml").write_text((_REPO / "sweeps" / "thresholds.toml").read_text())
    return d


CASES2 = [
    # wrong file types and empty files
    ("empty", ["detect", "{d}/empty.h5"], "not a readable HDF5 file"),
    ("empty", ["tune", "{d}/empty.h5"], "not a readable HDF5 file"),
    ("empty", ["noise", "{d}/empty.h5", "--static", "0:0.5"], "not a readable HDF5 file"),
    ("empty", ["sysid", "stand", "{d}/empty.csv"], "empty file"),
    ("empty", ["import", "ulog", "{d}/empty.ulg", "--out", "{d}/o.h5"], "empty file"),
    ("empty", ["import", "blackbox", "{d}/empty.BBL", "--out", "{d}/o.h5"], "empty file"),
    ("empty", ["sweep", "{d}/empty.toml", "--out", "{d}/sw"], "an empty sweep spec"),
    ("empty", ["budget", "--imu", "{d}/empty.toml"], "no sensor keys"),
    ("empty", ["vehicle", "--vehicle", "{d}/empty.toml"], "name"),
    ("empty", ["evaluate", "{d}/log.h5", "--estimator", "ekf", "--params", "{d}/empty.json"], "not a JSON file"),
    ("type", ["import", "ulog", f"{_REAL}/betaflight-blackbox/example_smooth_tune_first400k.BBL", "--out", "{d}/o.h5"],
     "use `cio import blackbox`"),
    ("type", ["vehicle", "--vehicle", "{d}/log.h5"], "binary"),
    ("type", ["detect", "{d}/veh.toml"], "it is a text file (.toml), not a flight log"),
    ("type", ["tune", "{d}/flight.csv"], "flight.csv --out log.h5` (thrust-stand data: `cio sysid stand`)"),
    ("rate", ["tune", "{d}/tworate.h5", "--window", "0.2"], "--window: the episodes are sampled at different rates"),
    ("truth", ["evaluate", "{d}/notruth.h5"], "(or a /reference velocity): missing from the log"),
    ("type", ["sysid", "stand", f"{_REAL}/betaflight-blackbox/LICENSE"], "LICENSE"),
    # zero-length logs
    ("short", ["detect", "{d}/one.h5"], "at least 2 samples"),
    ("short", ["evaluate", "{d}/one.h5"], "at least 2 samples"),
    ("short", ["sysid", "thrust", "{d}/one.h5"], "at least 2 samples"),
    ("short", ["noise", "{d}/one.h5", "--static", "0:1"], "need >= 16"),
    # an output that is an input through a symlink
    ("alias", ["sysid", "thrust", "{d}/log.h5", "--vehicle", "{d}/veh.toml", "--vehicle-out", "{d}/link.toml"],
     "would destroy the input"),
    ("alias", ["tune", "{d}/log.h5", "--out", "{d}/tuned.yaml"], "would overwrite the input"),
    ("alias", ["detect", "{d}/link.h5", "--plot", "{d}/link.h5"], "expected a directory"),
    ("alias", ["sysid", "thrust", "{d}/log.h5", "--vehicle", "{d}/veh.toml", "--vehicle-out", "{d}/./veh.toml"],
     "would destroy the input"),
    ("alias", ["import", "csv", "{d}/flight.csv", "--out", "{d}/../dïr ✓/link.h5", "--mapping", "{d}/link.h5"],
     "--mapping"),
    ("empty", ["simulate", "--scenario", "{d}/empty.toml", "--out", "{d}/o.h5"], "[scenario]"),
    ("plot", ["demo", "--episodes", "1", "--out", "{d}/notdir/x.h5"], "is not a directory"),
    ("number", ["demo", "--float32", "--episodes", "1e9", "--out", "{d}/d.h5"], "--episodes"),
    # plot paths
    ("plot", ["sysid", "stand", "{d}/stand.csv", "--plot", "{d}/fig.gif"], "looks like a file name"),
    ("plot", ["evaluate", "{d}/log.h5", "--plot", "{d}/notdir/sub"], "is not a directory"),
    ("plot", ["navigate", "--gif", "--episodes", "1"], "--gif"),
    ("plot", ["encoder", "--ts", "0.01", "--tau", "0.1", "--signal", "0.05", "--plot", "{d}/plots/a.tiff"],
     "unsupported plot format"),
    ("plot", ["sweep", "{d}/spec.toml", "--out", "{d}/notdir"], "not a directory"),
    ("plot", ["sweep", "{d}/spec.toml", "--out", "{d}/sw", "--plot", "{d}/notdir"], "expected a directory"),
    # huge, negative, NaN numbers
    ("number", ["navigate", "--time-limit", "1e9", "--episodes", "1"], "--time-limit"),
    ("number", ["navigate", "--speed", "1e300"], "--speed"),
    ("number", ["navigate", "--max-tilt", "400"], "--max-tilt"),
    ("number", ["budget", "--monte-carlo", "100000", "--horizon", "1e6"], "--horizon"),
    ("number", ["budget", "--normal-std", "1e300"], "--normal-std"),
    ("number", ["evaluate", "{d}/log.h5", "--normal-std", "1e300"], "--normal-std"),
    ("number", ["detect", "{d}/log.h5", "--highpass", "1e-300"], "--highpass"),
    ("number", ["detect", "{d}/log.h5", "--tau", "1e300"], "--tau"),
    ("number", ["encoder", "--ts", "1e-300", "--tau", "0.1", "--signal", "0.05"], "T_s/tau"),
    ("number", ["noise", "{d}/log.h5", "--static", "nan:1"], "--static"),
    ("number", ["sysid", "thrust", "{d}/log.h5", "--window", "1e12"], "window"),
    ("number", ["detect", "{d}/log.h5", "--float32", "--float64"], "not allowed"),
]


@pytest.mark.parametrize("kind,argv,fragment", CASES2, ids=[f"{k}-{a[0]}-{i}" for i, (k, a, _) in enumerate(CASES2)])
def test_fresh_bad_input(corpus2, capsys, monkeypatch, kind, argv, fragment):
    test_bad_input(corpus2, capsys, monkeypatch, kind, argv, fragment)


def test_fresh_corpus_covers_every_subcommand():
    assert {s.rstrip("_") for s in SUBCOMMANDS} <= {a[0] for _, a, _ in CASES2}


def test_read_only_directory_is_one_line(corpus2, capsys, tmp_path, monkeypatch):
    """A directory the process may not write (EACCES when the temporary is created; as
    root, modes do not stop writes, so the failure is injected): one line, nothing left."""
    import errno
    import tempfile

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    plots = tmp_path / "ro"
    plots.mkdir()
    monkeypatch.setattr(tempfile, "mkstemp", denied)
    rc, out, err = _run(capsys, ["sysid", "stand", corpus2 / "stand.csv", "--plot", plots])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Permission denied" in lines[0], err
    assert list(plots.iterdir()) == []


def _wait_then_signal(p, sig, seconds):
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        assert p.poll() is None, p.communicate()
        time.sleep(0.2)
    p.send_signal(sig)


def test_signals_mid_run_evaluate_sweep_navigate_tune(tmp_path):
    """SIGTERM / SIGINT while evaluate, sweep, navigate and tune run: 143 / 130, one
    line, no temporary anywhere, an existing output intact."""
    write_log(tmp_path / "log.h5", _log(E=2, T=300))
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "keep.png").write_bytes(b"old")
    (tmp_path / "tuned.yaml").write_text("old yaml")
    spec = (_REPO / "sweeps" / "thresholds.toml").read_text()
    (tmp_path / "spec.toml").write_text(spec)
    runs = [
        (["evaluate", "log.h5", "--events", "truth", "--plot", "plots"], signal.SIGTERM, 143),
        (["tune", "log.h5", "--steps", "100000", "--out", "tuned.yaml"], signal.SIGINT, 130),
        (["navigate", "--episodes", "1", "--time-limit", "60", "--plot", "plots"], signal.SIGTERM, 143),
        (["sweep", "spec.toml", "--out", "sw"], signal.SIGINT, 130),
    ]
    procs = []
    for argv, sig, code in runs:
        cmd = [sys.executable, "-m", "cio_jax.cli", *argv]
        procs.append((subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), cwd=tmp_path),
                      argv, sig, code))
    try:
        time.sleep(20.0)  # all four are past their imports and working (compiling or running)
        for p, argv, sig, code in procs:
            assert p.poll() is None, (argv, p.communicate())
            p.send_signal(sig)
        for p, argv, sig, code in procs:
            _, err = p.communicate(timeout=180)
            err = err.decode()
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert p.returncode == code, (argv, err)
            assert "Traceback" not in err and len(lines) == 1, (argv, err)
    finally:
        for p, *_ in procs:
            if p.poll() is None:
                p.kill()
    left = [str(x.relative_to(tmp_path)) for x in tmp_path.rglob("*") if x.name.endswith(".tmp")]
    assert not left, left
    assert sorted(x.name for x in plots.iterdir()) == ["keep.png"] and (plots / "keep.png").read_bytes() == b"old"
    assert (tmp_path / "tuned.yaml").read_text() == "old yaml"


def _run_as_cio(name: str, func: str) -> str:
    """Program text: register ``func`` as the only subcommand ``name`` and run it through
    ``cio_jax.cli.main`` (its signal handling and cleanup), as the subprocess tests need."""
    return f'''
def parser(only=None):
    p = CioArgumentParser(prog="cio")
    sub = p.add_subparsers(dest="command", parser_class=CioArgumentParser)
    sub.add_parser("{name}").set_defaults(func={func})
    return p

cli.build_parser = parser
sys.argv = ["cio", "{name}"]
sys.exit(cli.main())
'''


def test_sigterm_while_stuck_in_native_code(tmp_path):
    """The main thread inside a native call that never returns to the interpreter (here
    pause(2); in practice a long XLA compile): the watchdog removes the temporary,
    prints one line and exits 143 after SIGTERM_GRACE_S; the existing output is intact."""
    (tmp_path / "out.txt").write_text("the previous output")
    prog = r'''
import ctypes, signal, sys
import cio_jax.cli as cli
from cio_jax.cli._options import CioArgumentParser
from cio_jax.files import atomic_path

def stuck(args):
    with atomic_path("out.txt") as tmp:
        tmp.write_text("half")
        pause = ctypes.CDLL(None).pause
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # this thread never sees it (blocked
        print("writing", flush=True)                                 # before the test may send it):
        pause()                                                       # as if inside a long native call

''' + _run_as_cio("stuck", "stuck")
    p = subprocess.Popen([sys.executable, "-c", prog], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(),
                         cwd=tmp_path)
    try:
        assert p.stdout.readline().strip() == b"writing"
        assert len([x for x in tmp_path.iterdir() if x.name.endswith(".tmp")]) == 1
        # Python runs a signal's handler in the main thread at its next bytecode,
        # whatever that thread's signal mask: a SIGTERM that arrives before the main
        # thread is inside pause() is handled at once (seen under load: exit after
        # 5 ms, not the watchdog's grace).  Give it time to get there.
        time.sleep(1.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
        waited = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()

    err = err.decode()
    assert p.returncode == 143, err
    assert len([ln for ln in err.splitlines() if ln.strip()]) == 1 and "SIGTERM" in err, err
    assert waited >= SIGTERM_GRACE_S - 0.5
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.txt"]
    assert (tmp_path / "out.txt").read_text() == "the previous output"


def test_sigterm_inside_a_gc_callback(tmp_path):
    """SIGTERM landing in a callback whose exceptions Python ignores (XLA's gc callback,
    seen under load): no 'Exception ignored' traceback; delivered again, 143, one line."""
    prog = r'''
import gc, os, signal, sys, time
import cio_jax.cli as cli
from cio_jax.cli._options import CioArgumentParser

def cb(phase, info):
    if phase == "start" and getattr(cb, "armed", False):
        cb.armed = False
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):
            pass  # the handler runs here, inside the callback

def work(args):
    gc.callbacks.append(cb)
    cb.armed = True
    gc.collect()
    for _ in range(100):
        time.sleep(0.01)
    print("not interrupted")

''' + _run_as_cio("gc", "work")
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, env=_env(), cwd=tmp_path, timeout=120)
    err = r.stderr.decode()
    assert r.returncode == 143, (r.stdout, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert len([ln for ln in err.splitlines() if ln.strip()]) == 1 and b"not interrupted" not in r.stdout
