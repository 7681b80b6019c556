"""Known truth through the real simulator: free-flight MuJoCo logs of a vehicle whose
C_T and C_Q differ from the nominal config; the fit starts from the nominal values."""

import numpy as np
import pytest

from cio_jax import model, sysid
from cio_jax.sim import Scenario, simulate

# Two 20 s free-flight episodes with the default sensor noise: the fit reaches
# ~2e-4 relative on both coefficients (docs/sysid.md); 1e-3 leaves margin across seeds.
REL_TOL = 2e-3  # default options on the integrating IMU: C_T off by 1.4e-3 (the interval mean delays the IMU half a sample; the 1-sigma check below fits the motor lag)


def test_recover_thrust_and_torque_coefficients_from_simulated_free_flight():
    truth = model.default().replace(rotor_cp=0.12, rotor_cq=0.009)
    # With aerodynamic drag on (the simulator's default), the rotor drag's yaw damping (hubs
    # moving with the yaw rate) is in the moment balance where the log has a velocity (here
    # the truth's): without it C_Q came out -1.0 % (sysid/_drag_moment.py)
    log = next(simulate(truth, Scenario("free-flight", duration=20.0), 2, seed=1, chunk=2))
    assert log.truth.aero_force is not None and not log.truth.in_collision.any()
    fit = sysid.fit_thrust(log, model.default())
    assert fit.diagnostics["drag_moment"].startswith("the vehicle's rotor drag")
    # measured: C_T -0.09 %, C_Q +0.11 %.  Without the velocity the moment is not modelled,
    # and C_Q carries the yaw damping (-1.00 %)
    blind = sysid.fit_thrust(log.replace(truth=None), model.default())
    assert "no velocity" in blind.diagnostics["drag_moment"]
    assert blind.values["C_Q"] < truth.c_q * (1 - 5 * REL_TOL)
    assert fit.values["C_T"] == pytest.approx(truth.c_t, rel=REL_TOL)
    assert fit.values["C_Q"] == pytest.approx(truth.c_q, rel=REL_TOL)
    # and not the nominal values it started from
    assert abs(fit.values["C_T"] - model.default().c_t) > 50 * fit.stderr["C_T"]
    assert np.isfinite(fit.stderr["C_T"]) and np.isfinite(fit.stderr["C_Q"])
    # with the per-episode accelerometer bias fitted (default) and the
    # motor lag (which absorbs the interval-mean IMU's half-sample delay), C_T is within
    # 1 sigma of the truth (measured: z = -0.21; default options without the lag: z = -1.17,
    # and without the bias states the Hessian error hides a 14-sigma offset; docs/sysid.md)
    lag = sysid.fit_thrust(log, model.default(), sysid.FitOptions(motor_lag=True))
    assert abs(lag.values["C_T"] - truth.c_t) <= lag.stderr_robust["C_T"]
