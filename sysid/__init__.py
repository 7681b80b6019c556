"""System identification (issue 7), installed as ``cio_jax.sysid`` (never top-level ``sysid``).

- ``fit_thrust(log, cfg=None, opts=FitOptions(), progress=None) -> ThrustFit``: C_T, C_Q,
  optionally the motor time constant, or the PWM -> thrust quadratic, from the
  free-flight part of a flight log, by optax L-BFGS through the compiled model;
  Hessian standard errors, residuals, closed-form check where linear.
- ``fit_thrust_stand(...)``: PWM -> thrust and RPM -> thrust maps of a thrust stand
  (the Crazyflie data in ../shared/data/real/crazyflie-thrust-stand/).
- ``simulate_free_flight(cfg, ...)``: SYNTHETIC free-flight logs with known
  coefficients, for tests and benchmarks (not the simulator).

Importers live in ``cio_jax.io`` (``import_ulog``, ``import_rosbag``, ``import_csv``).
"""

from cio_jax.sysid._stand import StandFit, fit_thrust_stand, read_thrust_stand
from cio_jax.sysid._synthetic import simulate_free_flight
from cio_jax.sysid._thrust import (
    FitOptions,
    SysidError,
    ThrustFit,
    closed_form,
    fit_thrust,
    fitted_vehicle,
    free_flight_mask,
    make_fitter,
    prepare,
    pwm_coeffs_from_normalised,
)

__all__ = [
    "FitOptions", "StandFit", "SysidError", "ThrustFit", "closed_form", "fit_thrust", "fit_thrust_stand",
    "fitted_vehicle", "free_flight_mask", "make_fitter", "prepare", "pwm_coeffs_from_normalised",
    "read_thrust_stand", "simulate_free_flight",
]
from cio_jax.sysid._ident import RHO_COLLINEAR, information  # noqa: E402

__all__ += ["RHO_COLLINEAR", "information"]
