"""Family ``wall``: fly into a plane (or the floor, or the ceiling) once.

0.2–3 m/s, incidence 0–70 deg, hitting the wheel's front, upper, lower or side
(paper Table 2).  Template: floor, one wall plane, one ceiling plane (parked far
unless the episode hits it)."""

from __future__ import annotations

import math

import numpy as np

from cio_jax.model import Plane
from cio_jax.sim.scenarios._base import (
    FAR, MISSION_APPROACH, PARTS, EpisodeBatch, Family, Scenario, _common, _quat_z_to, _rodrigues, _rotz,
    _support, floor_plane, register,
)


def template(sc: Scenario):
    return (floor_plane(), Plane("wall", (FAR, 0, 0), (-1, 0, 0)), Plane("ceiling", (0, 0, FAR), (0, 0, -1), "ceiling"))


def _sample_wall(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    part = rng.choice(np.array([PARTS.index(p) for p in sc.parts]), n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(*sc.speed, n)
    inc = np.deg2rad(rng.uniform(*sc.incidence_deg, n)) * rng.choice([-1.0, 1.0], n)
    e = math.sqrt(0.5)
    nb = {"front": (-1, 0, 0), "upper": (-e, 0, -e), "lower": (-e, 0, e), "side": (0, -1, 0),
          "floor": (0, 0, 1), "ceiling": (0, 0, -1)}
    n_body = np.array([nb[PARTS[k]] for k in part], dtype=float)
    n_world = _rotz(yaw, n_body)
    # incidence: rotate -n about a horizontal axis perpendicular to n (z for floor/ceiling normals)
    axis = np.cross(n_world, np.array([0.0, 0.0, 1.0]))
    flat = np.linalg.norm(axis, axis=-1) < 1e-9
    axis[flat] = _rotz(yaw[flat], np.tile([0.0, 1.0, 0.0], (int(flat.sum()), 1)))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(flat[:, None], axis, np.array([0.0, 0.0, 1.0]))  # vertical walls: tilt in the horizontal plane
    d = _rodrigues(-n_world, axis, inc)
    base = np.maximum(0.15, 1.5 * speed)  # distance flown along d before contact
    # start high enough that a downward approach (lower-part walls) meets the wall, not the floor
    h0 = np.where(part == PARTS.index("ceiling"), 1.2, np.maximum(1.6, 1.0 + base * np.maximum(-d[:, 2], 0.0)))
    p0 = np.stack([np.zeros(n), np.zeros(n), h0], axis=-1)
    sup = _support(cfg, -n_body)
    gap = base * np.cos(inc)  # distance along the normal to cover
    pos = np.tile(np.array(sc.template()[1].point, dtype=float), (n, 3, 1))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, 3, 1))
    pos[:, 0] = 0.0
    quat[:, 0] = (1, 0, 0, 0)
    # wall plane through p0 - n (sup + gap); the ceiling stays far unless hit
    is_ceiling = part == PARTS.index("ceiling")
    is_floor = part == PARTS.index("floor")
    wall_pt = p0 - n_world * (sup + gap)[:, None]
    wall = ~(is_ceiling | is_floor)
    pos[:, 1] = np.where(wall[:, None], wall_pt, np.array([FAR, 0, 0]))
    quat[:, 1] = np.where(wall[:, None], _quat_z_to(n_world), _quat_z_to(np.tile([-1.0, 0, 0], (n, 1))))
    ceil_pt = p0 + np.array([0, 0, 1.0]) * (sup + gap)[:, None]
    pos[:, 2] = np.where(is_ceiling[:, None], ceil_pt, np.array([0, 0, FAR]))
    quat[:, 2] = _quat_z_to(np.tile([0, 0, -1.0], (n, 1)))
    # floor hits: lower the vehicle's start so that the floor is gap away
    p0 = np.where(is_floor[:, None], np.stack([np.zeros(n), np.zeros(n), sup + gap], -1), p0)
    c["part"] = part.astype(np.int64)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=yaw,
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)



register(Family("wall", template, _sample_wall, MISSION_APPROACH, 4.0,
                ("speed", "incidence_deg", "parts", "friction", "timeconst", "dampratio", "duration"),
                "fly into a plane once (paper Table 2 parts)"))
