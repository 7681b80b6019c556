"""cio vehicle, simulate, demo: the workflows through the library, the CLI's surface
(exit codes, JSON, error lines) through ``main``; the parsers' names against the
library's; library messages printed with the command's flags."""

import json

import numpy as np
import pytest

from cio_jax import model, pipeline
from cio_jax.cli import build_parser, main
from cio_jax.cli._fields import error_text
from cio_jax.cli._names import BUILTIN, DEFAULT_MAPPINGS, FAMILIES, INS_FORMAT
from cio_jax.cli._phrases import flags_in, flags_in_doc
from cio_jax.errors import CioError
from cio_jax.io import read_log
from cio_jax.sensors import sensors_from_dict
from cio_jax.sim import SimConfig, simulate_to_file
from cio_jax.sim.scenarios import load_scenario

C_T_TOL = 1e-4       # relative: the Rollocopter's C_T from Table 1
HOVER_TOL = 0.01     # rev/s


def test_help_lists_subcommands_and_free_flight(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = capsys.readouterr().out
    assert "free-flight" in out and "--backend" in out
    names = build_parser()._subparsers._group_actions[0].choices
    for cmd in ("vehicle", "simulate", "demo"):
        assert cmd in names


def test_parser_names_are_the_librarys():
    """The parsers show these names without importing the library: they must be its own."""
    from cio_jax.io import DEFAULT_MAPPINGS as mappings
    from cio_jax.sim.scenarios import FAMILIES as families
    from cio_jax.tuning import INS_FORMAT as ins_format

    assert (FAMILIES, DEFAULT_MAPPINGS, BUILTIN, INS_FORMAT) == (families, mappings, model.BUILTIN, ins_format)


def test_vehicle_derived_and_json(capsys):
    d = model.derived(model.default())
    assert d["C_T_N_per_rps2"] == pytest.approx(3.5447e-4, rel=C_T_TOL)
    assert d["hover_speed_rps"] == pytest.approx(118.16, abs=HOVER_TOL)
    assert np.array(d["mixer"]).shape == (4, 8)
    assert main(["vehicle", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["C_T_N_per_rps2"] == pytest.approx(d["C_T_N_per_rps2"])


def test_vehicle_text_and_bad_config(tmp_path, capsys):
    assert main(["vehicle"]) == 0
    assert "hover" in capsys.readouterr().out
    bad = tmp_path / "v.toml"
    bad.write_text('name = "x"\n')
    assert main(["vehicle", "--config", str(bad)]) == 2
    assert "mass: missing key" in capsys.readouterr().err


def test_simulate_json_and_errors(tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["simulate", "--scenario", "free-flight", "--episodes", "2", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 2 and s["episodes_with_collision"] == 0
    assert read_log(out).n_episodes == 2
    assert main(["simulate", "--scenario", "bogus", "--out", str(tmp_path / "x.h5")]) == 2
    assert "unknown scenario 'bogus'" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()
    assert main(["simulate", "--episodes", "0", "--out", str(tmp_path / "x.h5")]) == 2
    assert "--episodes" in capsys.readouterr().err


def test_scenario_file_with_sensors(tmp_path, capsys):
    f = tmp_path / "sc.toml"
    f.write_text('[scenario]\nfamily = "wall"\nspeed = [0.5, 1.0]\nduration = 1.0\n'
                 '[sensors]\nencoder_bits = 10\nahrs = true\nrotor = "both"\n')
    out = tmp_path / "s.h5"
    scenario, sensors = load_scenario(str(f))
    spec, sensor_params = sensors_from_dict(sensors, source=str(f))
    simulate_to_file(out, model.default(), scenario, 2, settings=SimConfig(sensors=spec), sensor_params=sensor_params)
    log = read_log(out)
    assert log.counts_per_rev == 1024
    assert log.attitude.shape == (2, 100, 4) and log.rotor_pwm.shape == (2, 100, 8)
    # the AHRS attitude is the truth within a few degrees
    dots = np.abs(np.sum(log.attitude * log.truth.quat, axis=-1))
    assert np.all(dots > np.cos(np.radians(5) / 2))
    f.write_text('[scenario]\nfamily = "wall"\n[sensors]\nencoder_bitz = 10\n')
    assert main(["simulate", "--scenario", str(f), "--episodes", "1", "--out", str(out)]) == 2
    assert "sensors.encoder_bitz: unknown key" in capsys.readouterr().err


def test_demo_small(tmp_path):
    out = tmp_path / "demo.h5"
    d = pipeline.demo(model.default(), 4, 0, str(out))
    assert d["episodes"] == 4 and d["n_truth_events"] >= 4
    assert 0.0 <= d["recall"] <= 1.0 and 0.0 <= d["precision"] <= 1.0
    assert d["recall"] >= 0.75           # the wall hits are hundreds of newtons
    assert read_log(out).truth is not None


def _error(f, *a, **kw):
    with pytest.raises(CioError) as e:
        f(*a, **kw)
    return e.value


def test_one_check_per_rule_printed_as_before():
    """Rules the library checks (and the CLI no longer re-checks) print the flags the CLI
    printed: the field as its flag, the other options the message names as theirs."""
    from cio_jax.navigation import loop_config
    from cio_jax.sysid import FitOptions

    e = _error(pipeline.DetectOptions, threshold=1.0, threshold_off=2.0)
    assert error_text(e, "detect") == "--threshold-off: expected less than --threshold = 1, got 2"
    assert str(e) == "threshold_off: expected less than the threshold = 1, got 2"   # the library's own words
    assert error_text(_error(loop_config, filter="ekf", start="truth"), "navigate") == \
        "--start: 'truth' applies to --filter ins only"
    assert error_text(_error(loop_config, rest_s=60.0), "navigate") == "--rest: expected seconds in [0, 60), got 60"
    assert error_text(_error(loop_config, rest_s=0.001), "navigate") == \
        "--rest: the aligned INS start needs a pre-mission rest (>= 0.01 s; 2 s by default), got 0.001"
    e = _error(FitOptions, force_only=True, com_offset=True)
    assert error_text(e, "sysid") == \
        "--com-offset: the CoM offset is seen only by the moment balance; not with --force-only"
    assert "--" not in str(e)


@pytest.mark.parametrize("text, command, printed", [
    ("needs /truth (a reference trajectory is not truth: use loss='mse' against it, or nll)", "tune",
     "needs /truth (a reference trajectory is not truth: use --loss mse against it, or nll)"),
    ("3 non-finite value(s) in the static segment", "noise", "3 non-finite value(s) in the --static segment"),
    ("out: x: holds a sweep already; pass resume=True to continue it", "sweep",
     "out: x: holds a sweep already; pass --resume to continue it"),
    ("balance; C_Q needs longer free-flight segments (or fit_cq=False)", "sysid",
     "balance; C_Q needs longer free-flight segments (or fit_cq=False / --no-cq)"),
    ("/@vehicle_toml: the log has no vehicle config; give one (e.g. vehicle=FILE)", "detect",
     "/@vehicle_toml: the log has no vehicle config; give one (e.g. --vehicle FILE)"),
    ("500 Hz, chosen from the IMU (gyro median interval); override with rate_hz", "import",
     "500 Hz, chosen from the IMU (gyro median interval); override with --rate"),
    ("events='truth'", "evaluate", "--events truth"),
    ("(needed for events='truth'; events='detector' or none run without them)", "tune",
     "(needed for --events truth; --events detector or none run without them)"),
    ("terms='full': the thrust-map terms kept (terms='auto' would fall back)", "detect",
     "--terms full: the thrust-map terms kept (--terms auto would fall back)"),
    ("options.threshold", "detect", "--threshold"),
    ("use loss='mse'", "noise", "use loss='mse'"),   # a command without the flag keeps the library's words
    ("expected a comma-separated subset of a, b for estimator='ins', got x", "tune",
     "expected a comma-separated subset of a, b for --estimator ins, got x"),
    ("got 'cio_jax.tuned/1' (this is the robot_localization export: use it with estimator='ekf')", "evaluate",
     "got 'cio_jax.tuned/1' (this is the robot_localization export: use it with --estimator ekf)"),
    ("a window of samples would span different times: select episodes of one rate (episodes=SEL)", "tune",
     "a window of samples would span different times: select episodes of one rate (--episodes)"),
])
def test_library_phrases_print_as_flags(text, command, printed):
    assert flags_in(text, command) == printed
    assert flags_in_doc({"a": [text, 1.5], "b": (text,)}, command) == {"a": [printed, 1.5], "b": (printed,)}


_LIGHT_RUNNER = """
import sys
from cio_jax.cli import main
sys.argv[0] = "cio"
try:
    rc = main()           # as the program runs (the persistent XLA cache is enabled after the checks)
except SystemExit as e:   # --help exits
    rc = e.code
heavy = [m for m in ("jax", "numpy", "mujoco", "h5py", "cio_jax.io", "cio_jax.model", "cio_jax.pipeline")
         if m in sys.modules]
print("RESULT", rc, ",".join(heavy) or "-", file=sys.stderr)
"""


@pytest.mark.parametrize("argv, rc", [
    (["--help"], 0), (["tune", "--help"], 0), (["evaluate", "--help"], 0), (["tune", "--bogus"], 2),
    (["frobnicate"], 2), (["detect", "nope.h5"], 2), (["vehicle", "--vehicle", "nope.toml"], 2),
    (["simulate", "--episodes", "0", "--out", "x.h5"], 2), (["evaluate", "LOG.h5", "--motion", "ros"], 2),
])
def test_help_and_usage_errors_load_no_jax(tmp_path, argv, rc):
    """``--help``, a wrong option, a missing input file and a refused option combination
    answer before JAX, numpy or the library load (a fresh process: ``sys.modules``)."""
    import subprocess
    import sys

    (tmp_path / "LOG.h5").write_bytes(b"\x89HDF\r\n\x1a\n")   # an existing input: the combination is refused
    p = subprocess.run([sys.executable, "-c", _LIGHT_RUNNER, *argv], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    line = [ln for ln in p.stderr.splitlines() if ln.startswith("RESULT")]
    assert line, p.stderr
    _, got, heavy = line[-1].split()
    assert (int(got), heavy) == (rc, "-"), p.stderr


@pytest.mark.parametrize("name", ["tune", "import_", "sysid", "evaluate"])
def test_the_one_parser_cio_name_builds_is_the_full_parsers(name):
    """``cio NAME ...`` registers NAME's parser alone: the same parser as in the full one."""
    from cio_jax.cli import SUBCOMMANDS

    def sub(parser):
        return parser._subparsers._group_actions[0].choices[name.rstrip("_")]

    assert name in SUBCOMMANDS
    one, full = build_parser(name), build_parser()
    assert list(one._subparsers._group_actions[0].choices) == [name.rstrip("_")]
    assert sub(one).format_help() == sub(full).format_help()


def test_a_command_module_that_fails_to_import_is_one_line(monkeypatch, capsys):
    import cio_jax.cli as cli
    from cio_jax.cli._parser import CioArgumentParser, Command

    def parser(only=None):
        p = CioArgumentParser(prog="cio")
        p.add_subparsers(dest="command", parser_class=CioArgumentParser).add_parser("x").set_defaults(
            func=Command("no_such_command_module_xyz"))
        return p

    monkeypatch.setattr(cli, "build_parser", parser)
    assert cli.main(["x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cio x: error: subcommand 'no_such_command_module_xyz' is unavailable: its module failed "
                          "to import (ModuleNotFoundError") and len(err.strip().splitlines()) == 1
