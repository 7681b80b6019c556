"""Derived quantities of a vehicle config: what ``cio vehicle`` prints."""

from __future__ import annotations

import numpy as np

from cio_jax.model._validate import thrust_to_weight
from cio_jax.model.config import VehicleConfig
from cio_jax.model.params import system_inertia
from cio_jax.model.rotors import GRAVITY, hover_speed, mixer4


def derived(cfg: VehicleConfig) -> dict:
    """The quantities a vehicle config implies, as plain JSON-ready values.

    Args:
        cfg: the vehicle config.

    Returns:
        A dict: ``name``, ``source``, ``n_rotors``, ``wheels``, ``coefficients_given``,
        ``weight_N``, ``sources``, the thrust and torque coefficients
        ``C_T_N_per_rps2`` and ``C_Q_Nm_per_rps2`` [N/(rev/s)^2, N m/(rev/s)^2],
        ``hover_speed_rps`` and ``hover_thrust_per_rotor_N``, ``total_mass_kg`` and
        ``body_mass_kg``, the system inertia ``I_sys_kgm2`` (3x3 list), the mixer
        ``mixer`` (rows ``mixer_rows``: f_z, M_x, M_y, M_z; one column per rotor),
        ``rotor_positions_m``, ``max_thrust_N`` (all rotors at n_max) and
        ``thrust_to_weight``.  Call it with float64 enabled for full precision.
    """
    p = cfg.params()
    return {
        "name": cfg.name,
        "source": cfg.source,
        "n_rotors": cfg.n_rotors,
        "wheels": cfg.has_wheels,
        "coefficients_given": cfg.coefficient_form,
        "weight_N": cfg.weight,
        "sources": cfg.sources,
        "C_T_N_per_rps2": cfg.c_t,
        "C_Q_Nm_per_rps2": cfg.c_q,
        "hover_speed_rps": float(hover_speed(p)),
        "hover_thrust_per_rotor_N": cfg.total_mass * GRAVITY / cfg.n_rotors,
        "total_mass_kg": cfg.total_mass,
        "body_mass_kg": cfg.body_mass,
        "I_sys_kgm2": np.asarray(system_inertia(p)).tolist(),
        "mixer_rows": ["f_z", "M_x", "M_y", "M_z"],
        "mixer": np.asarray(mixer4(p)).tolist(),
        "rotor_positions_m": np.asarray(p.rotor_pos).tolist(),
        "max_thrust_N": cfg.c_t * cfg.max_rotor_speed**2 * cfg.n_rotors,
        "thrust_to_weight": thrust_to_weight(cfg),
    }
