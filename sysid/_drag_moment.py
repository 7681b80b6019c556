"""Thrust fit, the rotor drag's moment in the moment balance (docs/sysid.md, "Rotor drag in
the moment balance").

Each rotor's drag F_i = -k_r |n_i| u_perp,i acts at its hub r_i (``model.rotor_drag_moment``):
with the hub velocity u_i = v + omega x r_i it damps the yaw rate (-k_r sum_i |n_i| |r_i|^2
omega_z about z) and, with the hubs above or below the CoM (coaxial layers), gives a
roll/pitch moment from the body velocity.  Neither is a thrust or rotor-torque term, so a
fit without it puts the yaw damping into C_Q (-1 % on a simulated Rollocopter flight).  It
is known where the log has a body velocity (truth, or a reference) and rotor speeds and the
vehicle has a rotor-drag coefficient: its window integral is taken off the momentum change
(``FitData.dH``), exactly like any other known external moment.  Elsewhere nothing changes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cio_jax.io import FlightLog
from cio_jax.model import rotor_drag_moment
from cio_jax.sysid._drag_inputs import body_velocity, has_velocity
from cio_jax.sysid._prepare import _window_integral
from cio_jax.sysid._types import FitOptions, Prepared


def with_drag_moment(prep: Prepared, log: FlightLog, opts: FitOptions) -> tuple[Prepared, str]:
    """The prepared fit with the modelled rotor-drag moment taken off the momentum windows.

    Args:
        prep: ``prepare``'s result.
        log: the flight log.
        opts: the fit's options (``window``).

    Returns:
        ``(prep, note)``: the note says what was used, or why nothing was (then ``prep``
        is returned unchanged).
    """
    cfg = prep.cfg
    if not cfg.drag_rotor > 0:
        return prep, "not modelled (the vehicle has no rotor drag)"
    if prep.inputs != "speed" or log.rotor_speed is None:
        return prep, "not modelled (needs logged rotor speeds)"
    gen = log.generator() if log.generator_json else {}
    if isinstance(gen, dict) and gen.get("generator") in ("cio_jax.sim", "cio_jax.navigation") \
            and (gen.get("settings") or {}).get("drag") is not True:
        return prep, "not modelled (the log was simulated without aerodynamic drag)"
    if not has_velocity(log):
        return prep, "not modelled (the log has no velocity: truth or reference)"
    v, ok, src = body_velocity(log)
    n = np.nan_to_num(np.asarray(log.rotor_speed, np.float64))
    gyro = np.nan_to_num(np.asarray(log.gyro, np.float64))
    M = np.asarray(rotor_drag_moment(prep.params, n, np.nan_to_num(v), gyro), np.float64)
    M = np.where(ok[..., None], M, 0.0)
    d = prep.data
    dM = _window_integral(jnp.asarray(M), d.dt, d.w_start, opts.window)
    prep.data = d._replace(dH=d.dH - dM)
    return prep, f"the vehicle's rotor drag (k_r {cfg.drag_rotor:.4g}) at the {src.split(' (')[0]} velocity"
