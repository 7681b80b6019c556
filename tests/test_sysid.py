"""Thrust identification (cio_jax.sysid): known truth on SYNTHETIC free-flight logs
(sysid/_synthetic.py, not the simulator), closed-form agreement, bad input, CLI,
and the Crazyflie thrust-stand data."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import cio_jax.model as model
from cio_jax.cli import main
from cio_jax.errors import SchemaError
from cio_jax.io import Truth, read_log, write_log
from cio_jax.sysid import (
    FitOptions,
    SysidError,
    fit_thrust,
    fit_thrust_stand,
    make_fitter,
    prepare,
    simulate_free_flight,
)
from cio_jax.sysid._model import _scales, param_names

CFG = model.default()
from _realdata import find

STAND = (find("crazyflie-thrust-stand/cf2.1-stock-prop.csv") or Path("crazyflie-thrust-stand/x")).parent

# Tolerances (named)
Z_MAX = 4.0                 # |estimate - truth| / standard error
CLOSED_FORM_RTOL = 1e-5     # optax L-BFGS (stops at its gradient tolerance) vs numpy lstsq on the same weighted
#   problem: 2.8e-6 measured (numpy 2.4.6, scipy 1.17.1); far below the fit's sigma
NOISE_FREE_RTOL_CT = 1e-9
NOISE_FREE_RTOL_CQ = 5e-4   # Simpson windows + encoder-rate differences (docs/sysid.md)
TAU_RTOL = 0.02
# C_T relative accuracy on these 2 x 10 s logs.  With the per-episode accelerometer
# bias fitted (the default) a z bias trades against C_T wherever the
# thrust varies little, so C_T's uncertainty is ~1e-3 relative (it was 2.5e-4 without).
CT_RTOL = 3e-3


@pytest.fixture(scope="module")
def flight():
    return simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=11)


def _z(fit, name, true):
    return (fit.values[name] - true) / fit.stderr[name]


def test_known_truth_speed(flight):
    fit = fit_thrust(flight)
    assert fit.converged and fit.inputs == "speed"
    assert abs(_z(fit, "C_T", CFG.c_t)) < Z_MAX and abs(_z(fit, "C_Q", CFG.c_q)) < Z_MAX
    assert abs(fit.values["C_T"] / CFG.c_t - 1) < CT_RTOL
    assert abs(fit.values["C_Q"] / CFG.c_q - 1) < 0.1
    # where the problem is linear, gradient descent equals closed-form least squares
    assert fit.closed_form["max_rel_diff"] < CLOSED_FORM_RTOL
    # the lag-1 robust (sandwich) errors: same for C_T (white force residuals), not larger for C_Q
    assert fit.stderr_robust["C_T"] == pytest.approx(fit.stderr["C_T"], rel=0.2)
    assert 0 < fit.stderr_robust["C_Q"] < 1.2 * fit.stderr["C_Q"]
    # the force observer reads ~zero in free flight: residual = accelerometer noise * mass
    assert np.all(np.abs(fit.residuals["force_mean_N"]) < 0.02)
    np.testing.assert_allclose(fit.residuals["force_rms_N"], 0.05 * CFG.total_mass, rtol=0.1)
    # fitted vehicle config carries the coefficients
    assert fit.vehicle.c_t == pytest.approx(fit.values["C_T"], rel=1e-12)
    assert fit.vehicle.c_q == pytest.approx(fit.values["C_Q"], rel=1e-12)
    json.loads(fit.to_json())


def test_no_recompile_and_finite_gradients(flight):
    fit_thrust(flight)  # compiled (possibly by the test above)
    fitter = make_fitter("speed", FitOptions())
    sizes = [f._cache_size() for f in fitter]
    other = simulate_free_flight(CFG.replace(rotor_cp=0.12), duration_s=10.0, n_episodes=2, seed=12)
    fit = fit_thrust(other)  # same shapes, other data and coefficients
    assert [f._cache_size() for f in fitter] == sizes
    assert abs(fit.values["C_T"] / other.vehicle().c_t - 1) < CT_RTOL
    # gradient health, including the motor-lag path (through the compiled init: value and |grad|)
    for opts in (FitOptions(), FitOptions(motor_lag=True)):
        _grad_ok(flight, opts)


def _grad_ok(log, opts):
    prep = prepare(log, None, opts)
    init = make_fitter("speed", opts).init
    E = log.n_episodes
    scale = jnp.asarray(_scales(CFG, "speed", opts, E))
    u = jnp.full(len(param_names("speed", opts, E)), 0.9)
    st = init(u, prep.data, prep.params, scale)
    assert np.isfinite(float(st.value)) and np.isfinite(float(st.gnorm)) and float(st.gnorm) > 0


def test_noise_free_exact():
    log = simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=3, accel_noise=0.0, gyro_noise=0.0)
    fit = fit_thrust(log)
    assert abs(fit.values["C_T"] / CFG.c_t - 1) < NOISE_FREE_RTOL_CT
    assert abs(fit.values["C_Q"] / CFG.c_q - 1) < NOISE_FREE_RTOL_CQ


def test_motor_lag():
    tau = 0.05
    log = simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=4, motor_tau=tau)
    fit = fit_thrust(log, opts=FitOptions(motor_lag=True))
    assert abs(fit.values["tau"] / tau - 1) < TAU_RTOL
    assert abs(fit.values["C_T"] / CFG.c_t - 1) < 1e-3
    assert abs(fit.values["C_Q"] / CFG.c_q - 1) < 0.1
    assert fit.closed_form is None  # nonlinear in tau: no closed form
    assert fit.vehicle.motor_time_constant == pytest.approx(fit.values["tau"])


def test_pwm_map():
    log = simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=5, log_pwm=True, log_speed=False)
    start = CFG.replace(pwm=model.PwmMap(1.0e-5, -0.02, 10.0, 1000.0, 2000.0))  # a wrong initial map
    fit = fit_thrust(log, start)
    assert fit.inputs == "pwm" and fit.converged
    pw = np.linspace(1530, 1650, 5)  # the excited range (hover ~1590 us)
    true = CFG.pwm.a * pw**2 + CFG.pwm.b * pw + CFG.pwm.c
    got = fit.values["pwm_a"] * pw**2 + fit.values["pwm_b"] * pw + fit.values["pwm_c"]
    np.testing.assert_allclose(got, true, rtol=0.01)
    assert abs(fit.values["C_Q"] / CFG.c_q - 1) < 0.1
    p = fit.vehicle.pwm
    assert (p.a, p.b, p.c) == pytest.approx((fit.values["pwm_a"], fit.values["pwm_b"], fit.values["pwm_c"]))


def test_collisions_excluded_without_truth():
    log = simulate_free_flight(CFG, duration_s=10.0, n_episodes=2, seed=6, collisions=3)
    fit = fit_thrust(log, opts=FitOptions(use_truth=False))
    assert fit.samples["excluded as contact outliers"] >= int(log.truth.in_collision.sum())
    assert not (fit.mask_f & log.truth.in_collision).any()     # every contact sample excluded
    assert abs(_z(fit, "C_T", CFG.c_t)) < Z_MAX and abs(_z(fit, "C_Q", CFG.c_q)) < Z_MAX
    naive = fit_thrust(log, opts=FitOptions(use_truth=False, rounds=1))
    assert abs(naive.values["C_Q"] / CFG.c_q - 1) > abs(fit.values["C_Q"] / CFG.c_q - 1)


# --------------------------------------------------------------------------- bad input

def test_bad_input_messages(flight, tmp_path, capsys):
    with pytest.raises(SchemaError, match=r"/rotor/speed or /rotor/pwm: missing.*thrust fitting"):
        fit_thrust(flight.replace(rotor_speed=None))
    with pytest.raises(SysidError, match=r"no free-flight segment.*rolling \(mode = 1\): 2002"):
        fit_thrust(flight.replace(mode=np.ones_like(flight.mode)))
    with pytest.raises(SysidError, match=r"no free-flight segment.*truth in_collision"):
        fit_thrust(flight.replace(truth=Truth(in_collision=np.ones(flight.mode.shape, bool))))
    with pytest.raises(SysidError, match=r"no free-flight segment.*rotors idle"):
        fit_thrust(flight.replace(rotor_speed=np.zeros_like(flight.rotor_speed)))
    with pytest.raises(SysidError, match=r"/@vehicle_toml: the log has no vehicle config") as e:
        fit_thrust(flight.replace(vehicle_toml=""))
    assert e.value.field == "/@vehicle_toml" and "--" not in e.value.detail
    with pytest.raises(SchemaError, match=r"/rotor/pwm: missing.*inputs='pwm'"):
        fit_thrust(flight, opts=FitOptions(inputs="pwm"))
    # a file without IMU data
    p = write_log(tmp_path / "f.h5", flight[0])
    import h5py

    with h5py.File(p, "r+") as h:
        del h["/imu/accel"]
    with pytest.raises(SchemaError, match=r"/imu/accel: missing \(required\)"):
        read_log(p)
    assert main(["sysid", "thrust", str(p), "--quiet"]) == 2
    # no vehicle anywhere: the CLI names its flag, the library the missing field
    capsys.readouterr()
    p = write_log(tmp_path / "no_vehicle.h5", flight[0].replace(vehicle_toml=""))
    assert main(["sysid", "thrust", str(p), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        "cio sysid: error: /@vehicle_toml: the log has no vehicle config and none was given; thrust fitting needs "
        "the mass, inertia and rotor layout (--vehicle FILE)")


def test_cli_sysid_thrust(flight, tmp_path, capsys):
    p = write_log(tmp_path / "flight.h5", flight)
    plots = tmp_path / "plots"
    assert main(["sysid", "thrust", str(p), "--json", "--quiet", "--plot", str(plots)]) == 0
    rep = json.loads(capsys.readouterr().out)
    ct = rep["parameters"]["C_T"]
    assert abs(ct["value"] / CFG.c_t - 1) < CT_RTOL and ct["stderr"] > 0
    assert rep["closed_form"]["max_rel_diff"] < CLOSED_FORM_RTOL
    fitted = model.load(rep["vehicle_out"])
    assert fitted.c_t == pytest.approx(ct["value"], rel=1e-12)
    assert all(Path(f).is_file() for f in rep["plots"])
    assert main(["sysid", "thrust", str(p), "--quiet", "--vehicle-out", str(tmp_path / "v.toml"),
                 "--episodes", "0:1"]) == 0
    out = capsys.readouterr().out
    assert "C_T" in out and "closed-form least squares" in out and "force residual" in out
    assert "total 1001" in out  # one episode
    assert main(["sysid", "thrust", str(p), "--quiet", "--episodes", "x"]) == 2
    assert "--episodes" in capsys.readouterr().err


# --------------------------------------------------------------------------- real thrust-stand data

@pytest.mark.skipif(not STAND.is_dir(), reason=f"Crazyflie thrust-stand data not found at {STAND}")
def test_crazyflie_thrust_stand(capsys):
    fit = fit_thrust_stand(STAND / "cf2.1-stock-prop.csv")
    a, b, c = fit.pwm.values
    assert 1.0e-11 < a < 2.5e-11 and 5e-7 < b < 1.5e-6 and abs(c) < 5e-3
    assert fit.pwm.rms < 6e-3                     # N per rotor
    assert 7e-7 < fit.speed.values[0] < 9.5e-7    # N/(rev/s)^2
    assert fit.speed.rms < 0.02                   # N, total
    assert fit.pwm.gd_max_rel_diff < 1e-6 and fit.speed.gd_max_rel_diff < 1e-6   # optax = closed form
    assert main(["sysid", "stand", str(STAND / "cf21_stock2.csv"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["fits"][0]["speed_to_thrust"]["parameters"]["C_T"]["value"] > 0
