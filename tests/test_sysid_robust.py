"""Robust thrust fits: accelerometer bias in the
fit and in the uncertainty, force-only fits, C_Q that is not identified, HAC errors,
force-vs-moment disagreement and the CoM offset fit.  Synthetic logs with known truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cio_jax.model as model
from cio_jax.cli import main
from cio_jax.io import write_log
from cio_jax.sysid import FitOptions, fit_thrust, simulate_free_flight

CFG = model.default()
BIAS = [[0.05, -0.03, 0.08], [-0.02, 0.04, -0.06]]   # [m/s^2] per episode, ~ a consumer IMU's turn-on bias
Z_MAX = 4.0


@pytest.fixture(scope="module")
def biased():
    return simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=21, accel_bias=BIAS)


def test_accel_bias_fitted_and_in_the_uncertainty(biased):
    fit = fit_thrust(biased)
    z = (fit.values["C_T"] - CFG.c_t) / fit.stderr_robust["C_T"]
    assert abs(z) <= 1.0, z                                    # within 1 sigma
    assert abs((fit.values["C_T"] - CFG.c_t) / fit.stderr["C_T"]) <= 1.0
    b = np.array([e["value_m_s2"] for e in fit.accel_bias])
    sb = np.array([e["stderr_m_s2"] for e in fit.accel_bias])
    assert np.all(np.abs(b - np.asarray(BIAS)) < Z_MAX * sb + 1e-12)   # the biases themselves, per episode
    # without the bias states the Hessian error hides the systematic: C_T is off by > 3 of its sigmas
    naive = fit_thrust(biased, opts=FitOptions(accel_bias=False))
    assert abs((naive.values["C_T"] - CFG.c_t) / naive.stderr["C_T"]) > 3.0


def test_force_only(biased):
    fit = fit_thrust(biased, opts=FitOptions(force_only=True))
    assert "C_Q" not in fit.values and fit.samples["used moment windows"] == 0
    assert abs((fit.values["C_T"] - CFG.c_t) / fit.stderr_robust["C_T"]) < Z_MAX
    assert fit.vehicle.c_q == CFG.c_q                          # held
    assert fit.closed_form["max_rel_diff"] < 1e-8              # linear: L-BFGS = lstsq, bias columns included


def test_nonpositive_cq_warns_and_still_reports(biased, tmp_path, capsys):
    # the log's rotors spin the other way round from the config: the yaw balance wants C_Q < 0
    flipped = CFG.replace(rotor_spin=tuple(-s for s in CFG.rotor_spin))
    path = write_log(tmp_path / "f.h5", biased.replace(vehicle_toml=flipped.to_toml()))
    out = tmp_path / "fitted.toml"
    assert main(["sysid", "thrust", str(path), "--quiet", "--vehicle-out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "C_Q came out non-positive" in cap.out and "warning: C_Q came out non-positive" in cap.err
    assert "C_T" in cap.out and out.is_file()
    written = model.load(out)
    assert written.c_q == pytest.approx(flipped.c_q, rel=1e-12)        # kept, not the negative value
    assert abs(written.c_t / CFG.c_t - 1) < 5e-3                         # C_T still fitted and written
    assert "WARNING" in out.read_text()
    assert main(["sysid", "thrust", str(path), "--quiet", "--json", "--vehicle-out", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["parameters"]["C_Q"]["value"] < 0 and "C_Q" not in rep["vehicle_written"]


def test_hac_errors_follow_correlated_residuals(biased):
    rng = np.random.default_rng(5)
    # add slowly varying (AR(1), 0.2 s correlation) accelerometer error: white-noise errors are too small
    E, T = biased.time.shape
    a = np.exp(-0.01 / 0.2)
    w = rng.normal(0, 0.1 * np.sqrt(1 - a * a), (E, T, 3))
    x = np.zeros_like(w)
    for k in range(1, T):
        x[:, k] = a * x[:, k - 1] + w[:, k]
    fit = fit_thrust(biased.replace(accel=biased.accel + x))
    # the bandwidth follows the residuals' correlation time (0.2 s = 20 samples: e^-1 at 20 lags)
    assert fit.diagnostics["hac_lags"] >= 20
    assert abs((fit.values["C_T"] - CFG.c_t) / fit.stderr_robust["C_T"]) < Z_MAX
    white = fit_thrust(biased)
    assert white.diagnostics["hac_lags"] <= 10 < fit.diagnostics["hac_lags"]
    # white residuals: HAC and Hessian agree
    assert white.stderr_robust["C_T"] == pytest.approx(white.stderr["C_T"], rel=0.2)


def test_com_offset_warning_and_fit():
    c = (0.004, -0.003)
    log = simulate_free_flight(CFG, duration_s=5.0, n_episodes=2, seed=31, com_offset=c)
    fit = fit_thrust(log)
    assert any("centre-of-mass offset" in w for w in fit.warnings), fit.warnings
    com = fit_thrust(log, opts=FitOptions(com_offset=True))
    assert com.values["com_x"] == pytest.approx(c[0], abs=Z_MAX * com.stderr_robust["com_x"] + 2e-4)
    assert com.values["com_y"] == pytest.approx(c[1], abs=Z_MAX * com.stderr_robust["com_y"] + 2e-4)
    assert not any("centre-of-mass" in w for w in com.warnings)
    assert abs((com.values["C_T"] - CFG.c_t) / com.stderr_robust["C_T"]) < Z_MAX
