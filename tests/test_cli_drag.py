"""The rotor-drag flags reach the library: ``cio simulate --no-drag / --wind``,
``cio detect --drag``, ``cio evaluate --drag / --drag-mu / --drag-mu-scale``; bad
values exit 2 naming the flag."""

import pytest

from cio_jax.cli import main
from cio_jax.cli import detect as detect_cmd
from cio_jax.cli import evaluate as evaluate_cmd
from cio_jax.errors import CioError
from cio_jax.io import read_log


def _stop():
    """What a stand-in library call raises once it has seen its options (exit 2)."""
    return CioError("stand-in stops here")


@pytest.fixture
def short_scenario(tmp_path):
    f = tmp_path / "short.toml"
    f.write_text('[scenario]\nfamily = "free-flight"\nduration = 0.5\n')
    return str(f)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("drag")
    (d / "short.toml").write_text('[scenario]\nfamily = "free-flight"\nduration = 0.5\n')
    out = d / "s.h5"
    assert main(["simulate", "--scenario", str(d / "short.toml"), "--episodes", "1", "--quiet",
                 "--wind", "1,0,0", "--out", str(out)]) == 0
    return out


def test_simulate_wind_and_no_drag(tmp_path, short_scenario, sim_log, capsys):
    st = read_log(sim_log).generator()["settings"]
    assert st["drag"] is True and st["wind"] == [1.0, 0.0, 0.0]
    out = tmp_path / "off.h5"
    assert main(["simulate", "--scenario", short_scenario, "--episodes", "1", "--quiet", "--no-drag",
                 "--out", str(out)]) == 0
    st = read_log(out).generator()["settings"]
    assert st["drag"] is False and st["wind"] == [0.0, 0.0, 0.0]
    capsys.readouterr()
    # the library refuses a wind without drag (field "wind"): printed as --wind, nothing written
    bad = tmp_path / "bad.h5"
    assert main(["simulate", "--scenario", short_scenario, "--episodes", "1", "--quiet", "--no-drag",
                 "--wind", "1,0,0", "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--wind" in err and "drag" in err and "Traceback" not in err
    assert not bad.exists()
    assert main(["simulate", "--wind", "1,2", "--out", str(bad)]) == 2
    assert "--wind" in capsys.readouterr().err


def test_detect_drag_reaches_options(sim_log, monkeypatch, capsys):
    seen = {}

    def fake(log, cfg, opts, **kw):
        seen["drag"] = opts.drag
        raise _stop()

    monkeypatch.setattr(detect_cmd.pipeline, "detect_log", fake)
    for value in ("off", "auto"):
        argv = ["detect", str(sim_log), "--quiet"] + (["--drag", value] if value != "auto" else [])
        assert main(argv) == 2
        assert seen.pop("drag") == value
    assert main(["detect", str(sim_log), "--drag", "wind"]) == 2
    assert "--drag" in capsys.readouterr().err


def test_evaluate_drag_reaches_options(sim_log, monkeypatch, capsys):
    seen = {}

    def fake(log, filt, opts, **kw):
        seen.update(drag=opts.drag, mu=opts.drag_mu, scale=opts.drag_mu_scale)
        raise _stop()

    monkeypatch.setattr(evaluate_cmd, "evaluate_filter", fake)
    assert main(["evaluate", str(sim_log), "--quiet", "--drag", "wind", "--drag-mu", "0.3", "--drag-mu-scale", "2"]) == 2
    assert seen == {"drag": "wind", "mu": 0.3, "scale": 2.0}
    assert main(["evaluate", str(sim_log), "--quiet"]) == 2
    assert seen == {"drag": "auto", "mu": None, "scale": 1.0}
    assert main(["evaluate", str(sim_log), "--drag", "bogus"]) == 2
    assert "--drag" in capsys.readouterr().err


@pytest.mark.parametrize("argv, flag", [
    (["--drag-mu", "-1"], "--drag-mu:"), (["--drag-mu-scale", "0"], "--drag-mu-scale:"),
    (["--estimator", "ekf", "--drag", "still-air"], "--drag / --drag-mu / --drag-mu-scale: apply to --estimator ins only")])
def test_evaluate_drag_library_errors_name_the_flag(sim_log, argv, flag, capsys):
    # the library checks the values (field drag_mu, drag_mu_scale, ...); the CLI prints the flag
    assert main(["evaluate", str(sim_log), "--quiet"] + argv) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
