"""System identification, installed as ``cio_jax.sysid`` (never top-level ``sysid``).

- ``fit_thrust(log, cfg=None, opts=FitOptions(), progress=None) -> ThrustFit``: C_T, C_Q,
  optionally the motor time constant, or the PWM -> thrust quadratic, from the
  free-flight part of a flight log, by optax L-BFGS through the compiled model;
  Hessian standard errors, residuals, closed-form check where linear.
- ``fit_thrust_stand(...) -> StandFit``: PWM -> thrust and RPM -> thrust maps of a
  thrust stand (the Crazyflie 2.1 stand sweeps of docs/sysid.md).
- ``simulate_free_flight(cfg, ...)``: SYNTHETIC free-flight logs with known
  coefficients, for tests and benchmarks (not the simulator).
- ``format_thrust_fit``, ``format_stand_fit``, ``plot_thrust_fit``, ``plot_stand_fit``:
  the text reports and plots of ``cio sysid``; ``check_finite``: a fit whose values are
  not finite is an error.
- ``information``, ``RHO_COLLINEAR``: the identifiability measure and rule.
- ``fit_drag(log, cfg=None, opts=DragOptions()) -> DragFit``: rotor drag (mu at hover,
  PX4's EKF2_MCOEF) and, where the data separate it, the body C_d A on x and y, from a
  log with a velocity reference; ``format_drag_fit``, ``plot_drag_fit``; ``body_velocity``
  (the velocity it fits against), ``has_velocity`` (whether a log has one); ``simulate_drag_flight``: SYNTHETIC drag logs.

Importers live in ``cio_jax.io`` (``import_ulog``, ``import_rosbag``, ``import_csv``).
"""

from cio_jax.sysid._drag import fit_drag
from cio_jax.sysid._drag_inputs import body_velocity, has_velocity
from cio_jax.sysid._drag_report import format_drag_fit, plot_drag_fit
from cio_jax.sysid._drag_synthetic import simulate_drag_flight
from cio_jax.sysid._drag_types import DragFit, DragOptions
from cio_jax.sysid._ident import RHO_COLLINEAR, information
from cio_jax.sysid._model import closed_form, fitted_vehicle, pwm_coeffs_from_normalised
from cio_jax.sysid._optimize import make_fitter
from cio_jax.sysid._prepare import free_flight_mask, prepare
from cio_jax.sysid._report import (
    check_finite, fitted_vehicle_text, format_stand_fit, format_thrust_fit, plot_stand_fit, plot_thrust_fit,
)
from cio_jax.sysid._stand import StandFit, fit_thrust_stand, read_thrust_stand
from cio_jax.sysid._synthetic import simulate_free_flight
from cio_jax.sysid._thrust import fit_thrust
from cio_jax.sysid._types import FitOptions, SysidError, ThrustFit

__all__ = [
    "DragFit", "DragOptions", "body_velocity", "fit_drag", "format_drag_fit", "has_velocity", "plot_drag_fit", "simulate_drag_flight",
    "FitOptions", "RHO_COLLINEAR", "StandFit", "SysidError", "ThrustFit", "check_finite", "closed_form",
    "fit_thrust", "fit_thrust_stand", "fitted_vehicle", "fitted_vehicle_text", "format_stand_fit",
    "format_thrust_fit", "free_flight_mask", "information", "make_fitter", "plot_stand_fit", "plot_thrust_fit",
    "prepare", "pwm_coeffs_from_normalised", "read_thrust_stand", "simulate_free_flight",
]
