"""Drag identification (docs/sysid.md, "Drag fitting"): mu and the body C_d A recovered
from SYNTHETIC logs built from the drag model (sysid/_drag_synthetic.py, not the
simulator), the identifiability verdict (body drag fitted on a wide speed range, held
when the speed range is too small or one-sided), the unidentifiable verdict on a log
without speed, bad input, and the real PX4 sample with its GPS velocity."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cio_jax.model as model
from cio_jax.errors import ConfigError
from cio_jax.io import import_mapping, import_ulog, validate
from cio_jax.sysid import (RHO_COLLINEAR, DragOptions, SysidError, body_velocity, fit_drag, format_drag_fit,
                           has_velocity, plot_drag_fit, simulate_drag_flight)
from _realdata import real

PX4 = model.load("px4_450")
MU_RTOL = 0.05          # the bar: mu within 5 % on simulated logs
CDA_RTOL = 0.25         # body C_d A on a +-6 m/s flight (its standard error is ~13 % there)
Z_MAX = 3.0             # a recovered value within 3 quoted standard errors of the truth
# 2 min at 100 Hz, 0.3 m/s^2 accelerometer noise (vibration-like), bias (0.05, -0.03) m/s^2
FAST = dict(duration_s=120.0, rate_hz=100.0, speed=6.0, accel_bias=(0.05, -0.03), seed=2)


def _true_mu(log) -> float:
    return json.loads(log.generator_json)["true"]["mu_hover"]


@pytest.fixture(scope="module")
def fast():
    log = simulate_drag_flight(PX4, **FAST)
    validate(log)
    return log, fit_drag(log)


def test_recovers_mu_and_body_drag_on_a_wide_speed_range(fast):
    log, fit = fast
    mu = _true_mu(log)
    assert fit.status == "converged", fit.status_reasons
    assert abs(fit.mu / mu - 1.0) < MU_RTOL
    assert abs(fit.mu - mu) < Z_MAX * fit.mu_se
    assert fit.mu_se / mu < 0.5 * MU_RTOL                       # the bar is tighter than the error bar's 2 sigma
    for a in range(2):                                          # the body term is fitted on both axes
        assert fit.cda[a] is not None
        assert fit.cda[a] == pytest.approx(PX4.drag_body_cda[a], rel=CDA_RTOL)
        assert abs(fit.rho_rotor_body["xy"[a]]) < RHO_COLLINEAR
    b = {x["parameter"]: x["value_m_s2"] for x in fit.bias}
    assert b["bias_x"] == pytest.approx(0.05, abs=0.01) and b["bias_y"] == pytest.approx(-0.03, abs=0.01)
    assert fit.noise == pytest.approx([0.3, 0.3], rel=0.05)     # the residual is the accelerometer noise
    v = fit.vehicle                                             # the fitted values are written into [drag]
    assert v.drag_rotor == pytest.approx(fit.k_r) and v.drag_body_cda[:2] == pytest.approx(tuple(fit.cda))
    assert float(model.hover_mu(v.params())) == pytest.approx(fit.mu, rel=1e-9)


def test_against_a_noisy_gps_like_world_frame_reference():
    log = simulate_drag_flight(PX4, **{**FAST, "reference_noise": 0.05})
    fit = fit_drag(log, opts=DragOptions(velocity="reference"))
    assert "rotated by /imu/attitude" in fit.velocity_source
    assert abs(fit.mu / _true_mu(log) - 1.0) < MU_RTOL
    v, ok, _ = body_velocity(log, "reference")                  # the rotation: body velocity = R^T v_world
    assert np.abs(v - log.truth.velocity)[ok].max() < 0.5       # reference noise 0.05 m/s per axis


def test_a_delayed_reference_is_read_ahead_by_its_delay():
    """A reference 0.3 s late (a GPS receiver's own velocity): read 0.3 s ahead, the
    residual is the accelerometer noise again; uncorrected it carries the lag's misfit."""
    log = simulate_drag_flight(PX4, **{**FAST, "reference_noise": 0.05, "reference_delay_s": 0.3})
    late = fit_drag(log, opts=DragOptions(velocity="reference"))
    ahead = fit_drag(log, opts=DragOptions(velocity="reference", reference_delay_s=0.3))
    assert max(ahead.noise) < min(late.noise) - 0.005                      # 0.299 vs 0.308 m/s^2 (measured)
    assert abs(ahead.mu / _true_mu(log) - 1.0) < MU_RTOL
    assert "read 0.3 s ahead" in ahead.velocity_source


def test_a_constant_wind_is_fitted_on_request():
    """A 3.6 m/s wind: the still-air default misfits (residual 0.57 m/s^2 against the
    0.3 of the noise, measured; mu's HAC error bar widens to ~14 %), DragOptions(wind=True)
    recovers mu and the wind."""
    log = simulate_drag_flight(PX4, **{**FAST, "wind": (3.0, -2.0)})
    still = fit_drag(log)
    windy = fit_drag(log, opts=DragOptions(wind=True))
    assert min(still.noise) > 1.5 * max(windy.noise)
    assert abs(windy.mu / _true_mu(log) - 1.0) < MU_RTOL
    w = windy.wind[0]
    assert w["value_m_s"] == pytest.approx([3.0, -2.0], abs=Z_MAX * max(w["stderr_m_s"]) + 0.05)
    assert "a constant wind fitted" in format_drag_fit(windy)


def test_small_speed_range_holds_the_body_term_and_fits_mu_alone():
    """The verdict flips: at +-0.5 m/s the quadratic term is not distinguishable from 0
    and is held at the vehicle's value; mu alone is fitted, with its (wider) error bar."""
    log = simulate_drag_flight(PX4, **{**FAST, "speed": 0.5})
    fit = fit_drag(log)
    assert fit.cda == [None, None]
    assert all("cannot separate the quadratic term" in fit.cda_held[a]["reason"] for a in "xy")
    assert fit.cda_held["x"]["cda_m2"] == pytest.approx(PX4.drag_body_cda[0])
    assert "drag_body_x" not in fit.values and fit.status == "converged"
    assert abs(fit.mu - _true_mu(log)) < Z_MAX * fit.mu_se
    assert fit.mu_body_zero is not None and fit.mu_body_zero != fit.mu      # the held prior's weight on mu
    assert "with no body drag mu would be" in format_drag_fit(fit)


def test_one_sided_speed_range_is_collinear_by_the_rule():
    """Cruise at 5 +- 0.3 m/s: the linear and the quadratic terms are collinear
    (|rho| > RHO_COLLINEAR): the body term is held, mu alone is fitted."""
    log = simulate_drag_flight(PX4, **{**FAST, "speed": 0.3, "cruise": (5.0, 0.0), "duration_s": 60.0})
    fit = fit_drag(log)
    assert fit.cda[0] is None and "not separable from the rotor drag" in fit.cda_held["x"]["reason"]
    assert abs(fit.rho_rotor_body["x"]) > RHO_COLLINEAR
    assert abs(fit.mu / _true_mu(log) - 1.0) < MU_RTOL
    forced = fit_drag(log, opts=DragOptions(body="fit"))         # forcing the term: the status says so
    assert forced.status == "unidentifiable"
    assert any("drag_body_x" in r for r in forced.status_reasons)


def test_no_speed_is_unidentifiable_not_a_tight_wrong_number():
    log = simulate_drag_flight(PX4, **{**FAST, "speed": 0.02, "duration_s": 20.0})
    fit = fit_drag(log)
    assert fit.status == "unidentifiable"
    assert "too small to identify rotor drag" in fit.status_reasons[0]
    assert "UNIDENTIFIABLE" in format_drag_fit(fit)
    assert fit.vehicle.drag_rotor == PX4.drag_rotor                         # nothing untrustworthy written


def test_without_rotor_speeds_uses_the_hover_speed_and_says_so():
    log = simulate_drag_flight(PX4, **{**FAST, "rotor_variation": 0.0})
    fit = fit_drag(log.replace(rotor_speed=None))
    assert "hover speed" in fit.rotor_source and "no /rotor/speed" in fit.rotor_source
    assert abs(fit.mu / _true_mu(log) - 1.0) < MU_RTOL


def test_bad_input_names_the_field():
    log = simulate_drag_flight(PX4, duration_s=2.0, speed=3.0)
    assert has_velocity(log) and not has_velocity(log.replace(truth=None))
    with pytest.raises(SysidError) as e:
        fit_drag(log.replace(truth=None))
    assert e.value.field == "/reference/velocity" and "velocity reference" in str(e.value)
    with pytest.raises(SysidError) as e:
        fit_drag(log.replace(mode=np.ones_like(log.mode)))
    assert e.value.field == "/mode" and "rolling (mode = 1)" in str(e.value)
    ref = simulate_drag_flight(PX4, duration_s=2.0, reference_noise=0.1)
    with pytest.raises(SysidError) as e:
        fit_drag(ref.replace(truth=None, attitude=None))
    assert e.value.field == "/imu/attitude"
    with pytest.raises(SysidError) as e:
        DragOptions(body="maybe")
    assert e.value.field == "body"


def test_plots_are_written(fast, tmp_path):
    _, fit = fast
    files = plot_drag_fit(fit, tmp_path)
    assert [p.split("/")[-1] for p in files] == ["drag_residual.png", "drag_balance.png"]
    assert all((tmp_path / p.split("/")[-1]).stat().st_size > 1000 for p in files)


def test_real_px4_sample_against_gps_velocity():
    """sample_log_small.ulg (a VTOL that never leaves the bench: 1.1 s 'flying' by the land
    detector, GPS speed < 0.3 m/s): the fit runs against the receiver's velocity and
    says that it cannot identify mu; the EKF2 estimate has no valid horizontal velocity."""
    path = real("px4-ulog-samples/sample_log_small.ulg")
    log = import_ulog(path, import_mapping("ulog", "px4_ulog_gps"))
    with pytest.raises(SysidError, match="rotor_gate=False"):
        fit_drag(log)                                           # the VTOL's outputs are not 450-quad motors
    fit = fit_drag(log, opts=DragOptions(rotor_gate=False))
    assert "GPS receiver" in fit.velocity_source and "hover speed" in fit.rotor_source
    assert fit.status == "unidentifiable" and fit.speed["max"] < 0.3
    with pytest.raises(SysidError) as e:
        fit_drag(import_ulog(path, import_mapping("ulog", "px4_ulog")))
    assert e.value.field == "/reference/velocity_valid" and "x 0 %" in str(e.value)


TILT = (0.01, -0.026)     # the thrust axis ~1.6 deg off the IMU's z (x, y per unit z)
TILT_ABS = 0.002          # alpha recovered to 0.002 (0.11 deg; 0.02 m/s^2 at hover): measured within 0.0016
# 30 s of +-2 m/s after 3 s at rest on the ground (rotors stopped), 0.1 m/s^2 noise
TILTED = dict(duration_s=30.0, speed=2.0, accel_bias=(0.05, -0.03), rest_s=3.0, thrust_axis=TILT,
              accel_noise=0.1)


def test_thrust_axis_is_recovered_where_the_rest_anchors_the_bias():
    """The rest on the ground gives the bias (gravity of the attitude only: the ground takes
    the thrust's sideways share); the flight gives bias + alpha f_z: alpha is separable."""
    for seed in (2, 3):
        log = simulate_drag_flight(PX4, **TILTED, seed=seed)
        fit = fit_drag(log)
        assert fit.status == "converged", fit.status_reasons
        for a in range(2):
            assert fit.thrust_axis[a] == pytest.approx(TILT[a], abs=TILT_ABS)
            assert abs(fit.thrust_axis[a] - TILT[a]) < 4 * fit.thrust_axis_se[a]
        b = {x["parameter"]: x["value_m_s2"] for x in fit.bias}
        assert b["bias_x"] == pytest.approx(0.05, abs=0.02) and b["bias_y"] == pytest.approx(-0.03, abs=0.02)
        assert abs(fit.mu / _true_mu(log) - 1.0) < MU_RTOL
        assert fit.samples["rest (thrust-axis anchor)"] > 250
        v = fit.vehicle                                           # written into [drag], and back
        assert v.drag_thrust_axis == tuple(fit.thrust_axis)
        assert model.loads(v.to_toml()).drag_thrust_axis == v.drag_thrust_axis
        assert "thrust axis y = -0.02" in format_drag_fit(fit)
    # held, the in-flight share goes into the bias: alpha_y g of it on y
    held = fit_drag(log, opts=DragOptions(thrust_axis="hold"))
    assert held.thrust_axis == [None, None] and "thrust_axis='hold'" in held.thrust_axis_held["y"]["reason"]
    bh = {x["parameter"]: x["value_m_s2"] for x in held.bias}
    assert bh["bias_y"] == pytest.approx(-0.03 + TILT[1] * 9.81, abs=0.03)


def test_without_a_rest_the_thrust_axis_is_held_and_the_fit_is_unchanged():
    """A flight alone: alpha f_z and the bias are one constant (rho ~ -0.9993 > the rule's
    0.999): alpha is held at the vehicle's value, said why, and every number is the fit's
    without the term."""
    log = simulate_drag_flight(PX4, **{**FAST, "speed": 2.0, "duration_s": 60.0})
    auto, hold = fit_drag(log), fit_drag(log, opts=DragOptions(thrust_axis="hold"))
    assert auto.thrust_axis == [None, None]
    assert all("not separable from the accelerometer bias" in auto.thrust_axis_held[a]["reason"] for a in "xy")
    assert abs(auto.thrust_axis_held["x"]["rho_bias"]) > RHO_COLLINEAR
    assert auto.mu == hold.mu and auto.values == hold.values and auto.noise == hold.noise
    assert auto.vehicle.to_toml() == hold.vehicle.to_toml() and "thrust_axis" not in auto.vehicle.to_toml()
    with pytest.raises(SysidError) as e:
        DragOptions(thrust_axis="tilt")
    assert e.value.field == "thrust_axis"


def test_thrust_axis_key_is_checked():
    base = PX4.to_toml().replace("[drag]\n", "[drag]\nthrust_axis = [0.01, -0.02]\n")
    assert model.loads(base).drag_thrust_axis == (0.01, -0.02)
    for bad, where in (("[0.01]", "drag.thrust_axis"), ("[0.3, 0.0]", "drag.thrust_axis[0]"),
                       ('["a", 0.0]', "drag.thrust_axis[0]")):
        with pytest.raises(ConfigError, match=where.replace("[", r"\[").replace("]", r"\]")):
            model.loads(base.replace("[0.01, -0.02]", bad))
