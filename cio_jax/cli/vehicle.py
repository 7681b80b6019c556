"""``cio vehicle``: derived quantities of a vehicle config."""

from __future__ import annotations

import numpy as np

from cio_jax.cli._common import enable_x64, print_json
from cio_jax.cli._options import add_json, add_vehicle


def register(sub) -> None:
    p = sub.add_parser("vehicle", help="print the vehicle's derived quantities (C_T, C_Q, hover speed, I_sys, mixer)")
    add_vehicle(p, "vehicle TOML file (default: the built-in Rollocopter, paper Table 1); --config is an alias")
    add_json(p)
    p.set_defaults(func=run)


def derived(cfg) -> dict:
    from cio_jax import model
    from cio_jax.model._validate import thrust_to_weight

    p = cfg.params()
    return {
        "name": cfg.name,
        "source": cfg.source,
        "C_T_N_per_rps2": cfg.c_t,
        "C_Q_Nm_per_rps2": cfg.c_q,
        "hover_speed_rps": float(model.hover_speed(p)),
        "hover_thrust_per_rotor_N": cfg.total_mass * model.GRAVITY / cfg.n_rotors,
        "total_mass_kg": cfg.total_mass,
        "body_mass_kg": cfg.body_mass,
        "I_sys_kgm2": np.asarray(model.system_inertia(p)).tolist(),
        "mixer_rows": ["f_z", "M_x", "M_y", "M_z"],
        "mixer": np.asarray(model.mixer4(p)).tolist(),
        "rotor_positions_m": np.asarray(p.rotor_pos).tolist(),
        "max_thrust_N": cfg.c_t * cfg.max_rotor_speed**2 * cfg.n_rotors,
        "thrust_to_weight": thrust_to_weight(cfg),
    }


def run(args) -> int:
    from cio_jax import model

    enable_x64()
    cfg = model.load(None if args.vehicle == "builtin" else args.vehicle)
    d = derived(cfg)
    if args.json:
        print_json(d)
        return 0
    np.set_printoptions(precision=4, suppress=False, linewidth=120)
    print(f"vehicle {d['name']}  ({d['source']})")
    print(f"  C_T = rho C_p D^4 = {d['C_T_N_per_rps2']:.5e} N/(rev/s)^2")
    print(f"  C_Q = rho C_q D^5 = {d['C_Q_Nm_per_rps2']:.5e} N m/(rev/s)^2")
    print(f"  total mass m_t = {d['total_mass_kg']:.4g} kg (body {d['body_mass_kg']:.4g} kg)")
    print(f"  hover: {d['hover_speed_rps']:.2f} rev/s per rotor, {d['hover_thrust_per_rotor_N']:.3f} N each")
    print(f"  max thrust (all rotors at n_max) = {d['max_thrust_N']:.1f} N "
          f"(thrust-to-weight {d['thrust_to_weight']:.2f})")
    print("  I_sys [kg m^2] (body + wheels: transverse, orbital 2 m_w L^2, spin 2J about y):")
    for row in d["I_sys_kgm2"]:
        print("    " + "  ".join(f"{v:9.5f}" for v in row))
    print("  mixer C (rows f_z, M_x, M_y, M_z; columns n_1^2 .. n_8^2):")
    for name, row in zip(d["mixer_rows"], d["mixer"]):
        print(f"    {name:4s}" + "  ".join(f"{v:+.3e}" for v in row))
    return 0
