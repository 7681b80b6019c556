"""Family ``corridor``: fly down a corridor of two parallel walls, bouncing off them
(reflection, paper eq. 16)."""

from __future__ import annotations

import numpy as np

from cio_jax.model import Plane
from cio_jax.sim.scenarios._base import (
    FAR, MISSION_BOUNCE, EpisodeBatch, Family, Scenario, _common, _quat_z_to, floor_plane, register,
)


def template(sc: Scenario):
    return (floor_plane(), Plane("wall_l", (0, FAR, 0), (0, -1, 0)), Plane("wall_r", (0, -FAR, 0), (0, 1, 0)))


def _sample_corridor(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    w = sc.corridor_width
    speed = rng.uniform(*sc.speed, n)
    inc = np.deg2rad(rng.uniform(max(sc.incidence_deg[0], 10.0), min(sc.incidence_deg[1], 60.0), n))
    sgn = rng.choice([-1.0, 1.0], n)
    d = np.stack([np.cos(inc), sgn * np.sin(inc), np.zeros(n)], -1)
    pos = np.zeros((n, 3, 3))
    pos[:, 1] = (0, w / 2, 0)
    pos[:, 2] = (0, -w / 2, 0)
    quat = np.zeros((n, 3, 4))
    quat[:, 0] = (1, 0, 0, 0)
    quat[:, 1] = _quat_z_to(np.tile([0, -1.0, 0], (n, 1)))
    quat[:, 2] = _quat_z_to(np.tile([0, 1.0, 0], (n, 1)))
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 1.5)], -1)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=np.zeros(n),
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)



register(Family("corridor", template, _sample_corridor, MISSION_BOUNCE, 4.0,
                ("speed", "incidence_deg", "corridor_width", "friction", "timeconst", "dampratio", "duration"),
                "bounce down a corridor of two parallel walls"))
