"""MJCF generation from a vehicle config (and optional obstacles).

The model loads in native MuJoCo and in MJX.  Geometry choices, because MJX has no
cylinder–box collision:

* each wheel's tyre is a ring of ``n_segments`` capsules (capsule–plane and
  capsule–box collide in both MuJoCo and MJX).  The capsule axes form a regular
  polygon in the wheel plane; its circumradius is chosen so that the tyre's outer
  surface is at the wheel radius r on average between a polygon vertex and an edge
  midpoint (24 segments: the radius ripples by +-1.1 mm, 0.4 % of r);
* the body, arms and rotors are visual only (``contype = conaffinity = 0``): all
  contacts happen on the wheels, the paper's assumption (4a), by construction;
* obstacles are planes (floor, ceiling, infinite walls) and boxes.  The floor
  belongs to the world body; every other obstacle to a static body ``obstacles``,
  so that contact sensors tell ground contact from collisions.

Bodies: ``body`` (free joint; inertial = the body alone: m_t - 2 m_w, Table 1's I),
``wheel_left`` / ``wheel_right`` on hinges about body y at (0, +-L, 0), inertia
diag(J_t, J, J_t).  Actuators: one per rotor, on a site at the rotor with its z axis
along the thrust axis; ``ctrl`` is the rotor thrust T_i [N] and the gear's torque
part adds the drag torque -spin_i (C_Q/C_T) T_i about the same axis.  Sensors:
accelerometer and gyro at the ``imu`` site (the CoM), wheel joint positions and
velocities, and one net-force contact sensor per wheel.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.model._validate import xml_attr
from cio_jax.geometry import GRAVITY, quat_z_to

N_SEGMENTS = 24
TYRE_RADIUS = 0.02  # capsule radius [m]
WHEEL_NAMES = ("wheel_left", "wheel_right")


@dataclasses.dataclass(frozen=True)
class Plane:
    """An infinite plane through ``point`` with unit ``normal`` pointing into free space."""

    name: str
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    kind: str = "wall"  # "floor" | "wall" | "ceiling"


@dataclasses.dataclass(frozen=True)
class Box:
    name: str
    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    yaw: float = 0.0  # rotation about world z [rad]
    kind: str = "obstacle"


@dataclasses.dataclass(frozen=True)
class ContactProps:
    friction: float = 0.6         # sliding friction coefficient
    timeconst: float = 0.01       # solref time constant [s] (stiffness)
    dampratio: float = 1.0        # solref damping ratio (restitution falls as it rises)


def _vec(x: Sequence[float]) -> str:
    return " ".join(f"{float(v):.10g}" for v in x)


def tyre_polygon_radius(wheel_radius: float, n_segments: int = N_SEGMENTS, tyre: float = TYRE_RADIUS) -> float:
    """Circumradius of the capsule-axis polygon whose mean outer radius is the wheel's.

    Args:
        wheel_radius: the wheel's outer radius [m].
        n_segments: capsules in the tyre polygon.
        tyre: the capsules' radius [m].

    Returns:
        The polygon's circumradius [m].
    """
    return (wheel_radius - tyre) / (0.5 * (1.0 + math.cos(math.pi / n_segments)))


def obstacle_xml(obstacles: Sequence[Plane | Box], props: ContactProps, bodies: bool) -> str:
    """Geoms for the obstacles.  With ``bodies``, each obstacle is a geom at the origin
    of its own static body ``<name>_body`` whose pose is the obstacle pose: moving an
    obstacle at run time then means writing ``body_pos``/``body_quat`` (MuJoCo's
    bounding volumes are per body, in the body frame, so they stay valid)."""
    solref = f'solref="{props.timeconst:.6g} {props.dampratio:.6g}"'
    fr = f'friction="{props.friction:.6g} 0.005 0.0001"'
    out = []
    for ob in obstacles:
        if isinstance(ob, Plane):
            n = np.asarray(ob.normal, dtype=float)
            if not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
                raise ConfigError(f"obstacle {ob.name}.normal: expected a non-zero finite vector, got {ob.normal}")
            pose = f'pos="{_vec(ob.point)}" quat="{_vec(quat_z_to(n))}"'
            geom = f'<geom name="{ob.name}" type="plane" size="0 0 1" {fr} {solref} rgba=".6 .6 .65 1"'
        elif isinstance(ob, Box):
            if any(h <= 0 for h in ob.half_size):
                raise ConfigError(f"obstacle {ob.name}.half_size: expected positive numbers, got {ob.half_size}")
            q = (math.cos(ob.yaw / 2), 0.0, 0.0, math.sin(ob.yaw / 2))
            pose = f'pos="{_vec(ob.center)}" quat="{_vec(q)}"'
            geom = f'<geom name="{ob.name}" type="box" size="{_vec(ob.half_size)}" {fr} {solref} rgba=".7 .5 .3 1"'
        else:
            raise ConfigError(f"obstacle: expected Plane or Box, got {type(ob).__name__}")
        if bodies:
            out.append(f'<body name="{ob.name}_body" {pose}>{geom}/></body>')
        else:
            out.append(f'{geom} {pose}/>')
    return "\n      ".join(out)


# Contact sensors, per wheel and per partner: "obs" = the static ``obstacles`` body
# (walls, ceiling, boxes), "floor" = the world body.  ``netforce`` reduces all contacts
# of a pair to one force (world frame, sign: on the partner, so the force ON the wheel
# is minus it) applied at their force-weighted centroid ``pos``; the ``maxforce``
# sensor gives the geometric normal of the strongest contact.
CONTACT_SENSORS = tuple(
    (f"{w}_{partner}", w, body2) for w in WHEEL_NAMES for partner, body2 in (("obs", "subtree2"), ("floor", "body2"))
)


def _contact_sensors() -> str:
    out = []
    for name, wheel, how in CONTACT_SENSORS:
        partner = 'subtree2="obstacles"' if how == "subtree2" else 'body2="world"'
        out.append(f'    <contact name="{name}" subtree1="{wheel}" {partner} data="found force torque pos" reduce="netforce" num="1"/>')
        out.append(f'    <contact name="{name}_n" subtree1="{wheel}" {partner} data="normal" reduce="maxforce" num="1"/>')
    return "\n".join(out)


def vehicle_mjcf(cfg, obstacles: Sequence[Plane | Box] = (), props: ContactProps = ContactProps(),
                 timestep: float = 0.002, n_segments: int = N_SEGMENTS, contact_sensors: bool = True) -> str:
    """MJCF text for the vehicle described by ``cfg`` (a VehicleConfig).

    ``contact_sensors=False`` leaves out the contact sensors (MJX implements only
    geom-matched, non-reduced contact sensors; the MJX backend computes the same
    quantities from its contact data instead)."""
    if not getattr(cfg, "has_wheels", True):
        raise ConfigError(f"vehicle {cfg.name!r} has no wheels: the simulator models the Rollocopter's two wheels "
                          "(all contacts are on them); simulate a vehicle with a [wheel] section")
    if not (0 < timestep <= 0.01):
        raise ConfigError(f"timestep: expected 0 < timestep <= 0.01 s, got {timestep}")
    L, r = cfg.half_shaft, cfg.wheel_radius
    jt, j = cfg.wheel_transverse_inertia, cfg.wheel_spin_inertia
    ib = cfg.body_inertia
    rho = tyre_polygon_radius(r, n_segments)
    k_q = cfg.c_q / cfg.c_t
    sol = f'solref="{props.timeconst:.6g} {props.dampratio:.6g}" friction="{props.friction:.6g} 0.005 0.0001"'

    def tyre(prefix: str) -> str:
        geoms = []
        for s in range(n_segments):
            a0 = 2 * math.pi * s / n_segments
            a1 = 2 * math.pi * (s + 1) / n_segments
            p0 = (rho * math.cos(a0), 0.0, rho * math.sin(a0))
            p1 = (rho * math.cos(a1), 0.0, rho * math.sin(a1))
            geoms.append(f'<geom name="{prefix}_tyre{s}" type="capsule" size="{TYRE_RADIUS}" '
                         f'fromto="{_vec(p0)} {_vec(p1)}" {sol} rgba=".15 .15 .15 1"/>')
        # spokes: visual only
        geoms.append(f'<geom type="cylinder" size="{r * 0.9:.6g} 0.004" euler="90 0 0" contype="0" '
                     f'conaffinity="0" rgba=".3 .3 .3 .25"/>')
        return "\n        ".join(geoms)

    sites, acts = [], []
    az = np.deg2rad(np.asarray(cfg.rotor_azimuth_deg))
    for i in range(cfg.n_rotors):
        pos = (cfg.arm_length * math.cos(az[i]), cfg.arm_length * math.sin(az[i]),
               cfg.layer_offset * cfg.rotor_layer[i])
        sites.append(f'<site name="rotor{i}" pos="{_vec(pos)}" size="0.01"/>')
        sites.append(f'<geom type="cylinder" size="{cfg.rotor_diameter / 2:.6g} 0.003" pos="{_vec(pos)}" '
                     f'contype="0" conaffinity="0" rgba=".2 .4 .8 .4"/>')
        tmax = cfg.c_t * cfg.max_rotor_speed**2
        acts.append(f'<general name="rotor{i}" site="rotor{i}" gear="0 0 1 0 0 {-cfg.rotor_spin[i] * k_q:.10g}" '
                    f'ctrllimited="true" ctrlrange="0 {tmax:.6g}"/>')

    wheels = []
    for name, y in ((WHEEL_NAMES[0], L), (WHEEL_NAMES[1], -L)):
        wheels.append(f'''<body name="{name}" pos="0 {y:.10g} 0">
        <joint name="{name}" type="hinge" axis="0 1 0" damping="{cfg.bearing_damping:.10g}"/>
        <inertial pos="0 0 0" mass="{cfg.wheel_mass:.10g}" diaginertia="{jt:.10g} {j:.10g} {jt:.10g}"/>
        {tyre(name)}
      </body>''')

    return f'''<mujoco model={xml_attr(cfg.name)}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.6g}" gravity="0 0 {-GRAVITY:.10g}" integrator="implicitfast">
    <flag eulerdamp="disable"/>
  </option>
  <worldbody>
    {obstacle_xml([o for o in obstacles if o.kind == "floor"], props, bodies=False)}
    <body name="obstacles">
      <geom name="obstacles_anchor" type="sphere" size="0.001" pos="0 0 -100" contype="0" conaffinity="0"/>
      {obstacle_xml([o for o in obstacles if o.kind != "floor"], props, bodies=True)}
    </body>
    <body name="body" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{cfg.body_mass:.10g}" diaginertia="{_vec(ib)}"/>
      <geom type="box" size="0.12 0.06 0.05" contype="0" conaffinity="0" rgba=".8 .8 .8 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      {chr(10).join("      " + s for s in sites).strip()}
      {chr(10).join(wheels)}
    </body>
  </worldbody>
  <actuator>
    {chr(10).join("    " + a for a in acts).strip()}
  </actuator>
  <sensor>
    <accelerometer name="accel" site="imu"/>
    <gyro name="gyro" site="imu"/>
    <jointpos name="enc_left" joint="{WHEEL_NAMES[0]}"/>
    <jointpos name="enc_right" joint="{WHEEL_NAMES[1]}"/>
    <jointvel name="rate_left" joint="{WHEEL_NAMES[0]}"/>
    <jointvel name="rate_right" joint="{WHEEL_NAMES[1]}"/>
{_contact_sensors() if contact_sensors else ""}
  </sensor>
</mujoco>
'''


def load_model(cfg, obstacles=(), props: ContactProps = ContactProps(), timestep: float = 0.002,
               contact_sensors: bool = True):
    """Compile the vehicle's MJCF (with obstacles) into a native ``mujoco.MjModel``.

    Args:
        cfg: the ``VehicleConfig``.
        obstacles: ``Plane``/``Box`` obstacles of the scene.
        props: contact properties.
        timestep: physics step [s].
        contact_sensors: include the per-obstacle contact sensors.

    Returns:
        The ``mujoco.MjModel``.
    """
    import mujoco

    return mujoco.MjModel.from_xml_string(vehicle_mjcf(cfg, obstacles, props, timestep,
                                                       contact_sensors=contact_sensors))
