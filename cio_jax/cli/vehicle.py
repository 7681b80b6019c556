"""``cio vehicle``: the derived quantities of a vehicle config (``cio_jax.model.derived``).
The parser is ``cio_jax.cli.args.vehicle``."""

from __future__ import annotations

import math

import numpy as np

from cio_jax import model
from cio_jax.cli._common import enable_x64, print_json


def run(args) -> int:
    enable_x64()
    d = model.derived(model.load(None if args.vehicle == "builtin" else args.vehicle))
    if args.json:
        print_json(d)
    else:
        render(d)
    return 0


def render(d: dict) -> None:
    """The derived quantities as ``cio vehicle`` prints them."""
    np.set_printoptions(precision=4, suppress=False, linewidth=120)
    n = d["n_rotors"]
    layout = {4: "quadrotor", 6: "hexarotor", 8: "octorotor"}.get(n, f"{n}-rotor")
    print(f"vehicle {d['name']}  ({d['source']})")
    print(f"  {n} rotors ({layout}), {'two wheels' if d['wheels'] else 'no wheels'}")
    how = "rho C_p D^4" if d["coefficients_given"] == "dimensionless" else "given"
    print(f"  C_T ({how}) = {d['C_T_N_per_rps2']:.5e} N/(rev/s)^2 = "
          f"{d['C_T_N_per_rps2'] / (2 * math.pi) ** 2:.5e} N/(rad/s)^2")
    print(f"  C_Q ({how.replace('D^4', 'D^5').replace('C_p', 'C_q')}) = {d['C_Q_Nm_per_rps2']:.5e} N m/(rev/s)^2 = "
          f"{d['C_Q_Nm_per_rps2'] / (2 * math.pi) ** 2:.5e} N m/(rad/s)^2")
    print(f"  total mass m_t = {d['total_mass_kg']:.4g} kg (body {d['body_mass_kg']:.4g} kg), weight {d['weight_N']:.4g} N")
    print(f"  hover: {d['hover_speed_rps']:.2f} rev/s per rotor, {d['hover_thrust_per_rotor_N']:.3f} N each")
    print(f"  max thrust (all rotors at n_max) = {d['max_thrust_N']:.1f} N "
          f"(thrust-to-weight {d['thrust_to_weight']:.2f})")
    print("  I_sys [kg m^2]" + (" (body + wheels: transverse, orbital 2 m_w L^2, spin 2J about y):"
                               if d["wheels"] else " (body):"))
    for row in d["I_sys_kgm2"]:
        print("    " + "  ".join(f"{v:9.5f}" for v in row))
    print(f"  mixer C (rows f_z, M_x, M_y, M_z; columns n_1^2 .. n_{n}^2):")
    for name, row in zip(d["mixer_rows"], d["mixer"]):
        print(f"    {name:4s}" + "  ".join(f"{v:+.3e}" for v in row))
    if d["sources"]:
        print("  sources: " + d["sources"])
