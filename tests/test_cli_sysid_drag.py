"""``cio sysid drag`` and the drag part of ``cio sysid thrust``'s report, through the CLI:
exit codes, the JSON report, a log without a velocity reference, an option's error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import cio_jax.model as model
from cio_jax.cli import main
from cio_jax.io import write_log
from cio_jax.sysid import simulate_drag_flight

PX4 = model.load("px4_450")
MU_REL_TOL = 0.05   # the synthetic 60 s log at 6 m/s recovers mu to ~1 % (tests/test_sysid_drag.py)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("drag")
    log = simulate_drag_flight(PX4, duration_s=60.0, speed=6.0, reference_noise=0.05, seed=2)
    write_log(d / "ref.h5", log)
    write_log(d / "novel.h5", log.replace(reference=None, truth=None))
    write_log(d / "noveh.h5", log.replace(vehicle_toml=""))
    return d


def _run(capsys, argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_drag_json_report(logs, capsys, tmp_path):
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "ref.h5", "--vehicle", "px4_450", "--json",
                                 "--velocity", "reference", "--plot", tmp_path / "plots"])
    assert rc == 0, err
    rep = json.loads(out)
    mu_true = float(model.hover_mu(PX4.params()))
    assert rep["mu_hover_per_s"]["value"] == pytest.approx(mu_true, rel=MU_REL_TOL)
    assert rep["status"] == "converged" and rep["velocity_source"].startswith("reference")
    assert rep["plots"] and all(Path(p).is_file() for p in rep["plots"])


def test_drag_text_report(logs, capsys):
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "ref.h5", "--vehicle", "px4_450", "--body", "hold"])
    assert rc == 0, err
    assert "mu (hover)" in out and "held (--body hold)" in out


def test_drag_without_velocity_is_a_user_error_naming_the_field(logs, capsys):
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "novel.h5", "--vehicle", "px4_450"])
    assert rc == 2 and out == ""
    assert "/reference/velocity" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, flag", [
    (["--reference-delay", "9"], "--reference-delay"),
    (["--velocity", "gps"], "--velocity"),
    (["--vehicle", "nope.toml"], "--vehicle"),
])
def test_drag_bad_option_names_the_flag(logs, capsys, argv, flag):
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "ref.h5", "--vehicle", "px4_450", *argv])
    assert rc == 2 and flag in err


def test_drag_without_a_vehicle_names_the_flag(logs, capsys):
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "noveh.h5"])
    assert rc == 2 and "--vehicle" in err and "/@vehicle_toml" in err
    rc, out, err = _run(capsys, ["sysid", "drag", logs / "ref.h5"])   # the log's own vehicle
    assert rc == 0, err


def test_drag_vehicle_out_carries_the_thrust_axis(capsys, tmp_path):
    """A tilted vehicle's log with a rest: --vehicle-out writes the fitted [drag] (with
    thrust_axis) that cio evaluate --vehicle reads; --thrust-axis hold says so; an
    unidentifiable fit writes nothing."""
    log = simulate_drag_flight(PX4, duration_s=30.0, speed=2.0, accel_bias=(0.05, -0.03), seed=2, rest_s=3.0,
                               thrust_axis=(0.0, -0.026), accel_noise=0.1)
    write_log(tmp_path / "tilt.h5", log)
    out = tmp_path / "fitted.toml"
    rc, text, err = _run(capsys, ["sysid", "drag", tmp_path / "tilt.h5", "--vehicle-out", out])
    assert rc == 0, err
    assert "thrust axis y = -0.02" in text and f"written to {out}" in text
    fitted = model.load(str(out))
    assert fitted.drag_thrust_axis[1] == pytest.approx(-0.026, abs=0.002)
    assert out.read_text().startswith("# Fitted by `cio sysid drag` from ")
    rc, text, err = _run(capsys, ["sysid", "drag", tmp_path / "tilt.h5", "--thrust-axis", "hold"])
    assert rc == 0 and "held (--thrust-axis hold)" in text
    write_log(tmp_path / "still.h5", simulate_drag_flight(PX4, duration_s=20.0, speed=0.02, seed=1))
    rc, text, err = _run(capsys, ["sysid", "drag", tmp_path / "still.h5", "--vehicle-out", tmp_path / "no.toml"])
    assert rc == 2 and "nothing written" in err and not (tmp_path / "no.toml").exists()
