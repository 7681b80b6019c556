"""Families ``rolling-wall`` and ``rolling-box``: roll into a wall, or a box hit by
both wheels (paper Table 3 and section 4.2), forwards or backwards."""

from __future__ import annotations

import math

import numpy as np

from cio_jax.model import Box, Plane
from cio_jax.sim.scenarios._base import (
    FAR, MISSION_APPROACH, EpisodeBatch, Family, Scenario, _common, _quat_z_to, _rotz, floor_plane, register,
)


def template_wall(sc: Scenario):
    return (floor_plane(), Plane("wall", (FAR, 0, 0), (-1, 0, 0)))


def template_box(sc: Scenario):
    return (floor_plane(), Box("box", (0.0, 0.0, -FAR), (0.3, 1.0, sc.box_height / 2)))


def _sample_rolling(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(max(sc.speed[0], 0.2), min(sc.speed[1], 1.5), n)
    backward = rng.choice(np.array([d == "backward" for d in sc.direction]), n)
    sgn = np.where(backward, -1.0, 1.0)
    fwd = _rotz(yaw, np.tile([1.0, 0, 0], (n, 1)))
    d = fwd * sgn[:, None]
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, cfg.wheel_radius)], -1)
    gap = np.maximum(0.3, 2.0 * speed)
    K = len(sc.template()) - 1
    pos = np.zeros((n, K + 1, 3))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K + 1, 1))
    if sc.family == "rolling-wall":
        pt = p0 + d * (cfg.wheel_radius + gap)[:, None]
        pt[:, 2] = 0.0
        pos[:, 1] = pt
        quat[:, 1] = _quat_z_to(-d)
    else:  # box: near face at distance gap from the wheel's front, both wheels hit its top edge
        depth = 0.3
        ctr = p0 + d * (math.sqrt(max(cfg.wheel_radius**2 - (cfg.wheel_radius - sc.box_height) ** 2, 0.0)) + gap + depth)[:, None]
        ctr[:, 2] = sc.box_height / 2
        pos[:, 1] = ctr
        quat[:, 1] = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], -1)
    c["part"] = np.where(backward, -2, -1).astype(np.int64)
    c["retreat_speed"] = np.full(n, 0.3)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=yaw, rolling=np.ones(n),
                        approach_dir=d, approach_speed=speed, **c)



_KEYS = ("speed", "direction", "friction", "timeconst", "dampratio", "duration")
register(Family("rolling-wall", template_wall, _sample_rolling, MISSION_APPROACH, 4.0, _KEYS,
                "roll into a wall (paper Table 3)"))
register(Family("rolling-box", template_box, _sample_rolling, MISSION_APPROACH, 4.0, _KEYS + ("box_height",),
                "roll into a box hit by both wheels (paper section 4.2)"))
