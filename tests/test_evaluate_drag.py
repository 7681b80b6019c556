"""The evaluation's four estimators (cio_jax.pipeline.drag): IMU-only and CIO are the
same numbers with the drag-aided pair on or off, the pair is reported and helps on a
model-matched drag flight, and the options are checked."""

import jax
import numpy as np
import pytest

from cio_jax import ekf, model, pipeline
from cio_jax.errors import CioError
from cio_jax.sysid import fit_drag, simulate_drag_flight

RUN = pipeline.jit_ins_runner()


@pytest.fixture(scope="module")
def log():
    # 2 × 20 s of random free flight of the PX4 450's drag model, a constant accelerometer bias
    return ekf.drag_flight_log(jax.random.PRNGKey(2), 2, 2000, vehicle="px4_450", v_change_s=5.0, v_max=3.0,
                               accel_bias=(0.03, -0.02, 0.0))


def _flat(d, p=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, p + k + ".") if isinstance(v, dict) else {p + k: v})
    return out


def test_drag_pair_leaves_cio_and_imu_unchanged_and_helps(log):
    kw = dict(events="none", start="truth", runner=RUN)
    on = pipeline.evaluate_log(log, **kw).metrics
    off = pipeline.evaluate_log(log, drag="off", **kw).metrics
    fa, fb = _flat(off), _flat(on)
    for k, v in fa.items():
        if k != "drag.model" and k != "drag.reason":
            assert fb[k] == v or (isinstance(v, float) and np.isnan(v) and np.isnan(fb[k])), k
    assert off["drag"] == {"model": "off", "reason": "off"}
    assert on["drag"]["model"] == "still-air" and on["drag"]["mu_source"] == "hover"
    # the bias makes the unaided INS drift; the drag update pins the horizontal body velocity
    # (what is left is vertical: drag does not see it)
    assert on["vel_rmse_drag"] < 0.5 * on["vel_rmse_imu"], (on["vel_rmse_drag"], on["vel_rmse_imu"])
    assert on["vel_rmse_final_imu"] > 1.2 * on["vel_rmse_imu"]
    text = pipeline.evaluation_text(pipeline.EvaluateResult(on, {}), "x.h5")
    assert "rotor-drag aid: still air" in text and "IMU+drag" in text


def test_drag_options_are_checked(log):
    with pytest.raises(CioError) as e:
        pipeline.evaluate_log(log, events="none", start="truth", drag="gust", runner=RUN)
    assert e.value.field == "drag"
    with pytest.raises(CioError) as e:
        pipeline.evaluate_log(log, events="none", start="truth", drag_mu_scale=-1.0, runner=RUN)
    assert e.value.field == "drag_mu_scale"
    with pytest.raises(CioError) as e:
        pipeline.evaluate_log(log, events="none", estimator="ekf", drag="still-air")
    assert "drag" in e.value.field
    nov = log.replace(vehicle_toml="")
    assert pipeline.evaluate_log(nov, events="none", start="truth", runner=RUN).metrics["drag"]["model"] == "off"
    with pytest.raises(CioError) as e:
        pipeline.evaluate_log(nov, events="none", start="truth", drag="still-air", runner=RUN)
    assert e.value.field == "drag_mu"
    m = pipeline.evaluate_log(nov, events="none", start="truth", drag_mu=0.14, runner=RUN).metrics
    assert m["drag"]["mu_source"] == "given" and np.isfinite(m["vel_rmse_drag"])


TILT = (0.0, -0.026)     # a thrust axis 1.5° off the IMU's z about body x (0.26 m/s² on y at hover)


def test_thrust_axis_fitted_on_one_flight_restores_the_drag_aid_on_another():
    """The issue's protocol on synthetic data: the thrust axis (and μ) fitted by
    ``sysid.fit_drag`` on flight A (a rest, then ±2 m/s), the drag-aided INS evaluated on an
    independent flight B of the same tilted vehicle.  Without the term the tilt's 0.26 m/s²
    on body y is read as velocity (IMU + drag 0.378 against IMU-only 0.414, measured); with
    the fitted one the drag aid is what it is on an untilted vehicle (0.112)."""
    cfg = model.load("px4_450")
    A = simulate_drag_flight(cfg, duration_s=30.0, speed=2.0, accel_bias=(0.05, -0.03), seed=2, rest_s=3.0,
                             thrust_axis=TILT, accel_noise=0.1)
    fit = fit_drag(A)
    assert fit.status == "converged" and fit.thrust_axis[1] == pytest.approx(TILT[1], abs=0.002)
    B = ekf.drag_flight_log(jax.random.PRNGKey(2), 2, 2000, vehicle="px4_450", v_change_s=5.0, v_max=3.0,
                            accel_bias=(0.03, -0.02, 0.0), thrust_axis=TILT)
    kw = dict(events="none", start="truth", runner=RUN)
    blind = pipeline.evaluate_log(B.replace(vehicle_toml=fit.vehicle.replace(drag_thrust_axis=(0.0, 0.0)).to_toml()),
                                  **kw).metrics
    known = pipeline.evaluate_log(B.replace(vehicle_toml=fit.vehicle.to_toml()), **kw).metrics
    assert "thrust_axis" not in blind["drag"] and known["drag"]["thrust_axis"] == pytest.approx(fit.thrust_axis)
    assert known["vel_rmse_imu"] == blind["vel_rmse_imu"]            # IMU-only does not read the drag model
    assert blind["vel_rmse_drag"] > 0.8 * blind["vel_rmse_imu"]       # the tilt takes the drag aid's gain away
    assert known["vel_rmse_drag"] < 0.5 * known["vel_rmse_imu"], (known["vel_rmse_drag"], known["vel_rmse_imu"])
    assert known["vel_rmse_drag"] < 0.5 * blind["vel_rmse_drag"]
    text = pipeline.evaluation_text(pipeline.EvaluateResult(known, {}), "x.h5")
    assert "thrust axis (+0.00" in text
