"""Identifiability, plausibility and status of thrust fits (docs/sysid.md, "Identifiability
and plausibility"): a SYNTHETIC hover-only Crazyflie flight where C_T and the z
accelerometer bias are collinear by construction (sysid/_synthetic.py, not the simulator),
a well-excited flight where the rule must not fire, the plausibility messages, the
single-level thrust-stand CSV, the Crazyflie spin signs against Bitcraze's mixer, and a
real Betaflight log."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import cio_jax.model as model
from cio_jax.cli import main
from cio_jax.io import write_log
from cio_jax.sysid import RHO_COLLINEAR, FitOptions, SysidError, fit_thrust, fit_thrust_stand, simulate_free_flight
from _realdata import real

CF = model.load("crazyflie21")
HOVER_RTOL = 0.015          # the bar: default C_T within 1.5 % of m g / mean(sum n^2)
# A hover: n_i^2 varies by 3 % (sum n^2 by ~1 %), with a 50 ms motor lag the fit does not
# model: with the z bias free, the bias absorbs the lag misfit and C_T comes out ~39 % low
# (measured), "converged" before the identifiability rule.
HOVER = dict(duration_s=20.0, seed=3, amplitude=0.03, motor_tau=0.05, encoder_cpr=None, accel_noise=0.3,
             freq_hz=(1.0, 4.0))


@pytest.fixture(scope="module")
def hover_log():
    return simulate_free_flight(CF, **HOVER)


@pytest.fixture(scope="module")
def hover_fit(hover_log):
    return fit_thrust(hover_log)


def test_hover_only_default_holds_the_z_bias(hover_fit):
    fit = hover_fit
    hov = fit.diagnostics["hover"]
    assert hov["sum_n2_cv"] < 0.02                                        # a hover by construction
    assert abs(fit.values["C_T"] / hov["C_T_hover"] - 1) < HOVER_RTOL
    assert abs(fit.values["C_T"] / CF.c_t - 1) < HOVER_RTOL               # and the truth (no bias in this log)
    fixed = fit.identifiability["fixed"]
    assert [f["parameter"] for f in fixed] == ["bias_z"]
    assert set(fixed[0]["pair"]) == {"C_T", "bias_z[0]"} and abs(fixed[0]["rho"]) > RHO_COLLINEAR
    assert all(ax == ["x", "y"] for ax in (b["axes"] for b in fit.accel_bias))
    assert any("held at 0" in w and "C_T" in w and "--fit-accel-bias" in w for w in fit.warnings)
    # the roll/pitch moment rows do not fit (the lag): C_T comes from the force rows alone, the
    # status says the moment model does not fit, and its C_Q is not written
    assert fit.diagnostics["ct_from"].startswith("force rows")
    assert fit.status == "misfit" and not fit.converged
    assert "C_T comes from the force rows" in fit.status_reasons[0]
    assert "C_Q" not in fit.written and fit.vehicle.c_q == CF.c_q
    json.loads(fit.to_json())


def test_hover_only_forced_bias_is_never_converged(hover_log, hover_fit, tmp_path, capsys):
    free = fit_thrust(hover_log, opts=FitOptions(bias_auto=False))
    assert abs(free.values["C_T"] / CF.c_t - 1) > 0.2                     # what the issue saw
    assert free.status == "unidentifiable" and not free.converged
    assert any("C_T" in r and "bias_z[0]" in r for r in free.status_reasons)
    # plausibility messages: the bias beyond the IMU bound, the hover figure
    assert any("accelerometer bias on z" in w and "consumer MEMS IMU" in w and "0.5 m/s^2" in w for w in free.warnings)
    assert any("from the hover figure" in w and "rev/s" in w for w in free.warnings)
    assert not free.plausibility["accel_bias"]["ok"] and not free.plausibility["hover"]["ok"]
    # the CLI: one line naming the pair and the option, exit 2, nothing written
    path = write_log(tmp_path / "hover.h5", hover_log)
    out = tmp_path / "v.toml"
    assert main(["sysid", "thrust", str(path), "--quiet", "--fit-accel-bias", "--vehicle-out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "C_T from bias_z[0]" in err[0] and "--fit-accel-bias" in err[0]
    assert not out.exists()
    # the default CLI run: status and the hover check beside the fit
    assert main(["sysid", "thrust", str(path), "--quiet", "--vehicle-out", str(out), "--plot",
                 str(tmp_path / "p")]) == 0
    text = capsys.readouterr().out
    assert "status: MISFIT (moment model)" in text and "hover check" in text and "bias_z held at 0" in text
    assert (tmp_path / "p" / "thrust_balance.png").is_file()
    assert model.load(out).c_t == pytest.approx(hover_fit.values["C_T"], rel=1e-12)


def test_excited_flight_identifies_bias_and_ct():
    bias = [0.05, -0.03, 0.1]
    log = simulate_free_flight(CF, duration_s=20.0, seed=3, amplitude=0.25, encoder_cpr=None, accel_noise=0.3,
                               freq_hz=(1.0, 4.0), accel_bias=bias)
    fit = fit_thrust(log)
    assert fit.identifiability["fixed"] == [] and fit.identifiability["unidentified_pairs"] == []
    assert fit.status == "converged"
    b = fit.accel_bias[0]
    assert b["axes"] == ["x", "y", "z"]
    assert np.all(np.abs(np.asarray(b["value_m_s2"]) - bias) < 4 * np.asarray(b["stderr_m_s2"]))
    assert abs(fit.values["C_T"] / CF.c_t - 1) < 3e-3
    assert abs(fit.values["C_T"] / fit.diagnostics["hover"]["C_T_hover"] - 1) < HOVER_RTOL
    # the correct mixer (spin signs): C_Q positive and near the config's
    assert abs(fit.values["C_Q"] / CF.c_q - 1) < 0.1
    # the moment rows agree here, so C_T used them too
    assert fit.diagnostics["ct_from"].startswith("force and moment rows")


def test_thrust_to_weight_is_about_the_fitted_config(hover_log, recwarn):
    # the log's config has T/W 1.30; the forced-bias fit's C_T (~39 % low) leaves the fitted config ~0.8:
    # the message is about the fitted config, and the config loader's warning no longer names the log's
    margin = CF.replace(max_rotor_speed=1.14 * float(model.hover_speed(CF.params())))
    fit = fit_thrust(hover_log.replace(vehicle_toml=margin.to_toml()), opts=FitOptions(bias_auto=False))
    tw = fit.plausibility["thrust_to_weight"]
    assert not tw["ok"] and tw["value"] < 1.0
    msg = [w for w in fit.warnings if "thrust-to-weight" in w]
    assert msg and msg[0].startswith("the fitted vehicle config (from this fit) cannot lift its weight")
    assert not any("log vehicle_toml" in str(w.message) for w in recwarn)


def test_all_rotors_idle_says_why(hover_log):
    slow = hover_log.replace(rotor_speed=hover_log.rotor_speed / 60.0)      # e.g. rev/min taken as rev/s the wrong way
    with pytest.raises(SysidError, match=r"rotors idle: 2001\).*below 20 % of the hover speed .* rev/s of the vehicle "
                                         r"'crazyflie21'.*must be in rev/s"):
        fit_thrust(slow)


def test_stand_reports_identifiability():
    fit = fit_thrust_stand(real("crazyflie-thrust-stand/cf2.1-stock-prop.csv"))
    idf = fit.pwm.identifiability
    assert idf["separable"] and idf["condition_number"] < 100 and abs(idf["max_abs_corr"]["rho"]) < 0.9
    assert "identifiability" in fit.as_dict()["pwm_to_thrust_per_rotor"]


def test_crazyflie_spin_signs_match_bitcraze_mixer():
    # Bitcraze crazyflie-firmware, power_distribution_quadrotor.c (force-torque mode), per motor:
    # m1 = T - roll - pitch - yaw, m2 = T - roll + pitch + yaw, m3 = T + roll + pitch - yaw, m4 = T + roll - pitch + yaw
    bitcraze = np.array([[-1, -1, -1], [-1, +1, +1], [+1, +1, -1], [+1, -1, +1]])
    C = np.asarray(model.mixer4(CF.params()))          # rows f_z, M_x, M_y, M_z; columns n_1^2 .. n_4^2
    alloc = np.linalg.inv(C)                            # n^2 per unit (f_z, M_x, M_y, M_z)
    assert np.array_equal(np.sign(alloc[:, 1:]).astype(int), bitcraze)
    assert np.all(alloc[:, 0] > 0)
    assert CF.rotor_spin == (1, -1, 1, -1)             # M1, M3 counter-clockwise from above


def test_real_betaflight_reports_identifiability_and_no_tight_wrong_fit(tmp_path, capsys):
    bbl = real("betaflight-blackbox/example_smooth_tune_first400k.BBL")
    h5 = tmp_path / "bb.h5"
    example = Path(__file__).resolve().parents[1] / "docs" / "examples" / "cs110_dshot.toml"
    assert main(["import", "blackbox", str(bbl), "--out", str(h5), "--vehicle", str(example)]) == 0
    capsys.readouterr()
    assert main(["sysid", "thrust", str(h5), "--quiet", "--json", "--vehicle-out", str(tmp_path / "f.toml")]) == 0
    rep = json.loads(capsys.readouterr().out)
    idf = rep["identifiability"]
    assert np.isfinite(idf["condition_number"]) and idf["max_abs_corr"] is not None
    assert idf["unidentified_pairs"] == []            # in the flown range's basis the map's terms separate
    # the moment balance fails on this guessed vehicle: C_T (the map) from the force rows only
    assert rep["diagnostics"]["ct_from"].startswith("force rows")
    hov = rep["diagnostics"]["hover"]
    assert abs(hov["thrust_rel_to_weight"]) < 0.05    # the map carries the weight in hover
    # the quadratic fitted over DShot 550..727 extrapolates to a negative full-throttle thrust: not "converged"
    assert rep["status"] == "implausible" and not rep["converged"]
    assert not rep["plausibility"]["thrust_to_weight"]["ok"]
    # the quoted errors are the HAC ones (correlated residuals): wider than the white-noise Hessian's
    pa = rep["parameters"]["pwm_alpha"]
    assert pa["stderr_robust"] > 2 * pa["stderr"]
