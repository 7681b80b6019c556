"""CLI smoke tests: cio vehicle, simulate, demo; errors exit 2 with the field named."""

import json

import numpy as np
import pytest

from cio_jax.cli import build_parser, main
from cio_jax.io import read_log


def test_help_lists_subcommands_and_free_flight(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = capsys.readouterr().out
    assert "free-flight" in out and "--backend" in out
    names = build_parser()._subparsers._group_actions[0].choices
    for cmd in ("vehicle", "simulate", "demo"):
        assert cmd in names


def test_vehicle_json(capsys):
    assert main(["vehicle", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["C_T_N_per_rps2"] == pytest.approx(3.5447e-4, rel=1e-4)
    assert d["hover_speed_rps"] == pytest.approx(118.16, abs=0.01)
    assert np.array(d["mixer"]).shape == (4, 8)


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
    assert main(["simulate", "--scenario", str(f), "--episodes", "2", "--out", str(out), "--json"]) == 0
    log = read_log(out)
    assert log.counts_per_rev == 1024
    assert log.attitude.shape == (2, 100, 4) and log.rotor_pwm.shape == (2, 100, 8)
    # the AHRS attitude is the truth within a few degrees
    dots = np.abs(np.sum(log.attitude * log.truth.quat, axis=-1))
    assert np.all(dots > np.cos(np.radians(5) / 2))
    f.write_text('[scenario]\nfamily = "wall"\n[sensors]\nencoder_bitz = 10\n')
    assert main(["simulate", "--scenario", str(f), "--episodes", "1", "--out", str(out)]) == 2
    assert "sensors.encoder_bitz: unknown key" in capsys.readouterr().err


def test_demo_small(tmp_path, capsys):
    out = tmp_path / "demo.h5"
    assert main(["demo", "--episodes", "4", "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["episodes"] == 4 and d["n_truth_events"] >= 4
    assert 0.0 <= d["recall"] <= 1.0 and 0.0 <= d["precision"] <= 1.0
    assert d["recall"] >= 0.75           # the wall hits are hundreds of newtons
    assert read_log(out).truth is not None
