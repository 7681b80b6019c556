"""The detection workflow on a log (``cio_jax.pipeline.detect_log``): the same
events from the library, the CLI and ``cio evaluate``'s detector events; the
thrust-model check and its fallback; the high-g rule through the post-take-off gate;
rolling semantics from the log, not from a [wheel] table; gated spans; plots."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from _realdata import real
from cio_jax import model
from cio_jax.cli import main
from cio_jax.detection import gated_events, parse_terms
from cio_jax.detection.multirotor_synthetic import multirotor_flight
from cio_jax.errors import ConfigError
from cio_jax.io import import_log, import_mapping, read_log, write_log
from cio_jax.jsonio import to_json
from cio_jax.metrics import plot_detection
from cio_jax.pipeline import DetectOptions, detect_log, detector_events, run_estimators

RUN = jax.jit(run_estimators, static_argnames="config")
PX4 = model.load("px4_450")
M = PX4.total_mass
LIFT = 2.0 + 0.5 * (1 - 0.1**2) / (1.1 - 0.1**2)   # multirotor_flight's lift-off (thrust reaches m g)
DT = 0.004


def _det(log, cfg=PX4, **kw):
    return detect_log(log, cfg, DetectOptions(**kw), runner=RUN)


def _takeoff_crash(delay, *, pwm=True, seed=7, **kw):
    """|a| ~ 100 m/s^2 for 55 ms, ``delay`` s after lift-off (lateral: the attitude stays level)."""
    return multirotor_flight(PX4, impacts=((LIFT + delay, (100.0 * M, 0.0, 0.0), 0.055),), pwm=pwm, seed=seed, **kw)


def _with_log_mode(log):
    gen = json.loads(log.generator_json)
    gen["streams"] = {"mode": {"source": "topic 'vehicle_land_detected'"}}
    return log.replace(generator_json=json.dumps(gen))


def _pwm_at(log, hz):
    """The rotor PWM held at ``hz`` (a 10 Hz actuator_outputs topic on a 250 Hz grid)."""
    k = int(round(1.0 / (hz * DT)))
    pw = np.asarray(log.rotor_pwm).copy()
    pw[0] = pw[0][(np.arange(pw.shape[1]) // k) * k]
    return log.replace(rotor_pwm=pw)


def _scaled_map(cfg, s):
    p = cfg.pwm
    return dataclasses.replace(cfg, pwm=dataclasses.replace(p, a=p.a * s, b=p.b * s, c=p.c * s))


# --------------------------------------------------------------------------- terms


@pytest.mark.parametrize("bad, match", [
    ("bogus", "'bogus' is not a term"), ("", "expected auto, full, lateral"), ("lateral,moment", "cannot go with"),
    ("force,lateral", "not both"), ("highg", "at least one term of W"), (3, "expected auto")])
def test_bad_terms_name_the_field(bad, match):
    with pytest.raises(ConfigError, match=match) as e:
        parse_terms(bad)
    assert e.value.field == "terms" and str(e.value).startswith("terms: ")


def test_terms_names():
    assert parse_terms("auto").kind == "auto" and parse_terms(" FULL ").kind == "full"
    r = parse_terms("lateral,highg")
    assert r.lateral and r.high_g and r.w_terms == ("force",)
    assert parse_terms("force,moment").w_terms == ("force", "moment") and not parse_terms("force").high_g


def test_cli_bad_terms_and_missing_file_are_one_line_exit_2(tmp_path, capsys):
    path = write_log(tmp_path / "q.h5", multirotor_flight(PX4, duration=4.0, land_s=3.5, impacts=()))
    for argv, match in ((["detect", str(path), "--terms", "wheels"], "--terms: expected auto, full, lateral"),
                        (["detect", str(path), "--terms", "lateral,moment"], "--terms: 'lateral' cannot go with"),
                        (["detect", str(tmp_path / "missing.h5")], "no such file")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


# --------------------------------------------------------------------------- 1 one workflow


def test_library_cli_and_evaluate_give_the_same_events(tmp_path, capsys):
    log = multirotor_flight(PX4, impacts=((6.0, (0.3 * PX4.weight, 0.0, 0.0), 0.05),), pwm=True, seed=1)
    res = _det(log)
    assert len(res.events) == 1 and 6.0 <= res.events[0]["onset_s"] <= 6.08
    assert res.scores["recall"] == 1.0 and res.scores["precision"] == 1.0
    path = write_log(tmp_path / "q.h5", log)
    assert main(["detect", str(path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n_events"] == 1 and rep["events"][0]["onset_s"] == pytest.approx(res.events[0]["onset_s"])
    assert rep["threshold"]["used_N"] == pytest.approx(res.threshold_on, rel=1e-9)
    # the CLI's JSON is the library's report of the log it read, plus the file
    lib = detect_log(read_log(path), None, DetectOptions(), vehicle_src=rep["vehicle"], runner=RUN)
    assert rep == json.loads(to_json({"file": str(path), **lib.to_dict()}))
    # cio evaluate's detector events: the same workflow, on a multirotor log without wheel encoders
    assert log.encoder_counts is None
    c, n, ine = detector_events(log, return_in_event=True)
    assert np.array_equal(ine, res.out.in_event)
    k = np.nonzero(c[0])[0]
    assert k.size > 0 and 6.0 <= k[0] * DT <= 6.1 and abs(n[0, k[0], 0]) > 0.99


def test_detector_events_on_an_imu_only_log():
    log = multirotor_flight(PX4, impacts=((6.0, (0.4 * PX4.weight, 0.0, 0.0), 0.05),), seed=3).replace(rotor_speed=None)
    c, n = detector_events(log, vehicle="px4_450")
    k = np.nonzero(c[0])[0]
    assert k.size > 0 and 6.0 <= k[0] * DT <= 6.15
    with pytest.raises(ConfigError, match="vehicle: expected a VehicleConfig"):
        detector_events(log, vehicle=PX4.params())


# --------------------------------------------------------------------------- 2 thrust model check, fallback


def test_a_fitting_model_keeps_every_term():
    res = _det(_takeoff_crash(0.5))
    tm = res.thrust_check
    assert tm.fits is True and tm.floor_fraction < 0.02 and abs(tm.residual_fraction) < 0.02 and res.fallback is None
    assert res.terms == ("force", "moment") and res.high_g["where"] == "take-off settling and touchdown"


@pytest.mark.parametrize("scale", [2.0, 0.5, 0.2])
def test_a_wrong_thrust_map_falls_back_and_finds_the_take_off_crash(scale):
    """PWM at 10 Hz and a thrust map off by 2x either way, or 5x too weak (no sample reads
    as flying by the map's thrust), the wrong vehicle: said so, lateral force + high-g
    rule, the impact found with at most one other event."""
    log = _pwm_at(_takeoff_crash(0.5, seed=6), 10.0)
    res = _det(log, _scaled_map(PX4, scale))
    tm = res.thrust_check
    assert tm.fits is False and abs(tm.residual_fraction) > 0.4 and tm.rotor_rate_hz == pytest.approx(10.0)
    if scale == 0.2:
        assert "never reaches 25 % of m g" in tm.detail and "too weak" in tm.detail
    assert res.thrust_warning is None
    if scale < 1:   # stopped rotors, not the map's "idle", mark the ground: 2 s + 2 s of 12 (a weak map reads all as idle)
        assert 0.25 < res.mode.landed_fraction < 0.4
    assert res.fallback and "does not fit" in res.fallback
    assert res.terms == ("force",) and res.choice.lateral_force_only and res.high_g["where"] == "the whole flight"
    assert "lateral" in res.choice.reasons["force"] and res.choice.reasons["moment"].startswith("left out")
    assert res.scores["recall"] == 1.0 and len(res.events) <= 2
    # --terms full keeps the thrust-map terms and misses it (an underestimated map reads the flight as landed)
    full = _det(log, _scaled_map(PX4, scale), terms="full")
    assert full.fallback is None and full.terms == ("force", "moment") and full.thrust_check.fits is False
    # ... and says so: one line, and in the JSON, with what the detector sees
    w = full.thrust_warning
    assert w.startswith("terms='full': the thrust-map terms kept on a log whose thrust model does not fit")
    assert "\n" not in w and full.to_dict()["thrust_model_warning"] == w and "on the ground in" in w
    if scale < 1:
        assert full.scores["recall"] == 0.0 and "on the ground in 100 %" in w


def test_rotor_data_at_10_hz_is_a_misfit_even_with_the_right_map():
    log = _pwm_at(multirotor_flight(PX4, impacts=((6.0, (0.3 * PX4.weight, 0.0, 0.0), 0.05),), pwm=True, seed=6), 10)
    full = _det(log, terms="full")
    assert full.thrust_check.floor_fraction < 0.25 and full.scores["n_false_alarms"] >= 1   # the landing ramp
    res = _det(log)
    assert res.fallback and "rotor data at 10 Hz" in res.thrust_check.detail
    assert res.scores["recall"] == 1.0 and res.scores["n_false_alarms"] == 0


def test_explicit_lateral_skips_the_check():
    res = _det(_takeoff_crash(0.5), terms="lateral")
    assert res.terms == ("force",) and res.thrust_check.checked is False and res.fallback is None
    assert res.scores["recall"] == 1.0 and len(res.events) == 1


# --------------------------------------------------------------------------- 3 post-take-off gate


@pytest.mark.parametrize("delay", [0.05, 0.15, 0.3, 0.5])
@pytest.mark.parametrize("from_log", [False, True])
def test_take_off_crash_is_one_event_whatever_the_delay(delay, from_log):
    log = _takeoff_crash(delay)
    log = _with_log_mode(log) if from_log else log
    res = _det(log)
    assert len(res.events) == 1 and res.scores["recall"] == 1.0, res.events
    ev = res.events[0]
    assert LIFT + delay <= ev["onset_s"] + 0.01 <= LIFT + delay + 0.06
    if delay <= 0.3:   # inside the settling gate: the high-g rule's
        assert ev["rule"] == "high-g" and ev["phase"] == "take-off settling"
    spans = res.to_dict()["gated_spans"]
    st = [s for s in spans if s["why"].startswith("settling after take-off")]
    assert len(st) == 1 and st[0]["end_s"] - st[0]["start_s"] == pytest.approx(0.5, abs=2 * DT)
    assert any(s["why"] == "on the ground" and s["start_s"] == 0.0 for s in spans)
    assert any(s["why"].startswith("touchdown") for s in spans)


def test_without_the_high_g_rule_the_gate_hides_the_take_off_crash():
    res = _det(_with_log_mode(_takeoff_crash(0.05)), high_g_at_ground_edges=False)
    assert res.scores["recall"] == 0.0 and res.events == []


def test_a_fresh_crossing_after_the_gate_opens():
    sw = np.array([[5.0] * 10 + [5.0] * 10 + [0.1] * 5 + [5.0] * 10])
    gate = np.zeros(sw.shape, bool)
    gate[:, 10:] = True
    ine, ons, _ = gated_events(sw, gate, 1.0, 0.7, 0.0, 0.01)
    assert not ine[0, 10:25].any() and ine[0, 25:].all() and ons.sum() == 1


# --------------------------------------------------------------------------- 4 rolling semantics


def test_a_wheel_table_alone_does_not_make_a_quad_roll():
    quad_with_wheels = dataclasses.replace(PX4, has_wheels=True, wheel_radius=0.05, half_shaft=0.15, wheel_mass=0.05,
                                           wheel_spin_inertia=1e-5, wheel_transverse_inertia=1e-5)
    log = multirotor_flight(PX4, impacts=((6.0, (0.3 * PX4.weight, 0.0, 0.0), 0.05),), pwm=True, seed=1)
    res = _det(log, quad_with_wheels)
    assert not res.rolling and res.mode.source == "inferred" and res.mode.landed_fraction > 0.3
    assert "[wheel] table but the log has no /encoder/counts" in res.mode.detail
    assert res.choice.reasons["wheel"] == "left out: the log has no /encoder/counts"
    assert res.scores["recall"] == 1.0 and res.scores["n_false_alarms"] == 0   # nothing on the ground
    # the same log with encoders: the log's /mode is rolling/flying for a wheeled vehicle
    log2 = log.replace(encoder_counts=np.zeros((1, log.n_steps, 2), np.int64), counts_per_rev=4096)
    res2 = _det(log2, quad_with_wheels)
    assert res2.rolling and res2.mode.source == "rolling mode (wheels)" and res2.mode.landed_fraction == 0.0


# --------------------------------------------------------------------------- 6 plots


def test_plots_show_what_was_used(tmp_path, monkeypatch):
    import matplotlib.figure

    figs = []
    orig = matplotlib.figure.Figure.savefig

    def keep(self, *a, **k):
        figs.append([(ax.get_ylabel(), ax.get_title(), ax.get_xlim()) for ax in self.axes] + [self._suptitle])
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    log = multirotor_flight(PX4, duration=60.0, land_s=58.0, pwm=True, seed=8,
                            impacts=((30.0, (0.5 * PX4.weight, 0.3 * PX4.weight, 0.0), 0.055),)).replace(truth=None)
    out = tmp_path / "new" / "plots"          # neither exists
    paths = plot_detection(detect_log(log, None, runner=RUN), out)
    assert sorted(p.name for p in out.iterdir()) == ["detect_ep000.png", "detect_ep000_events.png"]
    assert sorted(p.name for p in map(Path, paths)) == ["detect_ep000.png", "detect_ep000_events.png"]
    whole, zoom = figs
    labels = [x[0] for x in whole[:-1]]
    assert labels == ["force [N]", "moment [N m]", "sqrt(W) [N]", "|a|-g [m/s$^2$]"]   # no wheel torque
    title = whole[0][1]
    assert "true contact" not in title and "brown: on the ground" in title and "yellow: settling" in title
    # the zoom: about a second around the 55 ms contact, not the 60 s axis
    lo, hi = zoom[0][2]
    assert hi - lo < 2.0 and lo < 30.0 < hi
    # the lateral fallback: no moment panel
    figs.clear()
    plot_detection(detect_log(log, None, DetectOptions(terms="lateral"), runner=RUN), out)
    assert [x[0] for x in figs[0][:-1]] == ["force [N] (lateral)", "sqrt(W) [N]", "|a|-g [m/s$^2$]"]


# --------------------------------------------------------------------------- 5 real files


def test_real_betaflight_guessed_vehicle_falls_back_without_false_alarms(tmp_path, capsys):
    """The shared Betaflight sample (first 400 kB: 7.3 s of normal flight) with the docs'
    guessed vehicle: the floor is 44 % of m g, the detector says so, falls back, and
    declares nothing in normal flight."""
    out = tmp_path / "bb.h5"
    mp = import_mapping("blackbox", vehicle="docs/examples/cs110_dshot.toml")
    write_log(out, import_log("blackbox", real("betaflight-blackbox/example_smooth_tune_first400k.BBL"), mp))
    log = read_log(out)
    res = detect_log(log, None, runner=RUN)
    tm = res.thrust_check
    assert tm.fits is False and 0.35 < tm.floor_fraction < 0.55 and 0.35 < tm.residual_fraction < 0.55
    assert res.to_dict()["settings"]["terms"] == ["force"] and res.events == []
    assert res.fallback and "noise floor 0.516 N = 44 % of m g" in tm.detail
    # forced thrust-map terms on the same log: kept, and one warning line (in the JSON too)
    full = detect_log(log, None, DetectOptions(terms="full"), runner=RUN)
    w = full.thrust_warning
    assert full.fallback is None and "\n" not in w and full.to_dict()["thrust_model_warning"] == w
    assert "terms='full': the thrust-map terms kept" in w and "fall back" in w


@pytest.mark.parametrize("field, value", [("threshold", -1.0), ("min_duration", float("nan")), ("tau", 0.0),
                                          ("wheel_form", "x"), ("terms", "wheels")])
def test_bad_options_name_the_field(field, value):
    log = multirotor_flight(PX4, duration=4.0, land_s=3.5, impacts=())
    with pytest.raises(ConfigError, match=f"^{field}: expected"):
        _det(log, **{field: value})
