"""Family ``maze`` (historical name): bounce through a field of box pillars.  The
walled navigation mazes are ``paper-maze``, ``tunnel`` and ``random-maze``
(``mazes.py``)."""

from __future__ import annotations

import numpy as np

from cio_jax.model import Box
from cio_jax.sim.scenarios._base import FAR, MISSION_BOUNCE, EpisodeBatch, Family, Scenario, _common, floor_plane, register

_MAZE_PILLARS = 6


def template(sc: Scenario):
    return (floor_plane(),) + tuple(Box(f"pillar{i}", (0.0, 0.0, -FAR), (0.25, 0.25, 2.0)) for i in range(_MAZE_PILLARS))


def _sample_maze(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    K = _MAZE_PILLARS
    ang = rng.uniform(0, 2 * np.pi, (n, K))
    rad = rng.uniform(1.2, 2.5, (n, K))
    pos = np.zeros((n, K + 1, 3))
    pos[:, 1:, 0] = rad * np.cos(ang)
    pos[:, 1:, 1] = rad * np.sin(ang)
    pos[:, 1:, 2] = 2.0
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K + 1, 1))
    yaw = rng.uniform(-np.pi, np.pi, (n, K))
    quat[:, 1:] = np.stack([np.cos(yaw / 2), np.zeros((n, K)), np.zeros((n, K)), np.sin(yaw / 2)], -1)
    speed = rng.uniform(*sc.speed, n)
    th = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.cos(th), np.sin(th), np.zeros(n)], -1)
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 1.5)], -1)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=rng.uniform(-np.pi, np.pi, n),
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)



register(Family("maze", template, _sample_maze, MISSION_BOUNCE, 4.0,
                ("speed", "friction", "timeconst", "dampratio", "duration"), "bounce through a field of pillars"))
