"""Families ``paper-maze``, ``tunnel`` and ``random-maze``: walled mazes with a
ceiling, a start region and a goal region, for closed-loop navigation on the IMU
alone (paper §4.4, Fig. 12/13/15; ``cio navigate``).

A maze is a path of square cells on a grid (``CELL`` m corridors): the start is the
first cell, the goal region the last.  Every cell edge not shared with the previous
or next cell of the path is a wall (a box ``WALL_THICK`` thick, ``WALL_HEIGHT``
high); a ceiling plane at ``CEILING`` m closes the top.  All walls are boxes and the
ceiling a plane, so they collide with the capsule tyres in native MuJoCo and MJX
alike (MJX has no cylinder–box collision: the tyres are capsule rings).

* ``paper-maze``: a fixed staircase like the paper's maze (Fig. 13): corridors
  with five turns, left and right, start on the left, goal on the right
  (``PAPER_RUNS``);
* ``tunnel``: a straight corridor of ``TUNNEL_CELLS`` cells;
* ``random-maze``: a random staircase from a seed (``random_runs``): runs of 1–4
  cells alternating between +x and +y, 8–14 cells in all; each episode draws its
  own maze unless ``scenario.maze_seed`` fixes one for all.

The paths are monotone (+x and +y steps only), so the bearing from start to goal
tells which way each corner turns: the planner uses it to break the tie of a
head-on wall (``MazeLayout.goal_dir``).

The template has ``MAX_WALLS`` wall slots (one compiled model per family); unused
slots are parked far below the floor.  ``sample_mazes(sc, seed, n, cfg)`` gives the
``EpisodeBatch`` of ``Scenario.sample`` and the per-episode geometry
(``MazeLayout``: cells, start, heading, goal) the navigation loop scores against (the mission of
``cio simulate`` on these families bounces off the walls with the true state, as
``corridor``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cio_jax.model import Box, Plane
from cio_jax.sim.scenarios._base import (
    FAR, MISSION_BOUNCE, EpisodeBatch, Family, Scenario, _common, floor_plane, register,
)

CELL = 2.0          # corridor width = cell size [m]
WALL_THICK = 0.2    # [m]
WALL_HEIGHT = 2.4   # [m] (above the ceiling: no gap)
CEILING = 2.0       # ceiling height [m]
START_HEIGHT = 0.8  # CoM height at the start [m]
MAX_CELLS = 16
MAX_WALLS = 2 * MAX_CELLS + 2
TUNNEL_CELLS = 6
# paper-like maze: (direction, cells) runs after the start cell; +x = "x", +y = "y"
PAPER_RUNS = (("x", 3), ("y", 2), ("x", 3), ("y", 2), ("x", 2))
_STEP = {"x": (1, 0), "y": (0, 1)}


@dataclasses.dataclass(frozen=True)
class MazeLayout:
    """One maze: grid cells of the path (start first, goal last), in world metres."""

    cells: np.ndarray        # (P, 2) int grid indices
    cell: float = CELL

    @property
    def centers(self) -> np.ndarray:
        return self.cells * self.cell

    @property
    def start(self) -> np.ndarray:
        return np.array([*self.centers[0], START_HEIGHT])

    @property
    def heading(self) -> np.ndarray:
        """Unit (x, y) of the first corridor leg."""
        d = (self.cells[1] - self.cells[0]).astype(float)
        return d / np.linalg.norm(d)

    @property
    def goal(self) -> np.ndarray:
        return self.centers[-1]

    @property
    def goal_dir(self) -> np.ndarray:
        d = self.goal - self.centers[0]
        return d / np.linalg.norm(d)

    def path_length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.centers, axis=0), axis=1)))

    def in_goal(self, xy: np.ndarray) -> np.ndarray:
        """(...,) bool: inside the goal cell."""
        return np.all(np.abs(np.asarray(xy)[..., :2] - self.goal) <= self.cell / 2, axis=-1)

    def inside(self, xy: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """(...,) bool: inside some path cell (grown by ``margin``)."""
        d = np.abs(np.asarray(xy)[..., None, :2] - self.centers)     # (..., P, 2)
        return np.any(np.all(d <= self.cell / 2 + margin, axis=-1), axis=-1)

    def walls(self) -> list[tuple[tuple[float, float], float]]:
        """(centre (x, y), yaw) of every wall box: a cell edge not shared with the
        previous or next cell of the path."""
        cells = [tuple(c) for c in self.cells]
        out, seen = [], set()
        for k, c in enumerate(cells):
            nb = {cells[k - 1] if k > 0 else None, cells[k + 1] if k + 1 < len(cells) else None}
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                other = (c[0] + dx, c[1] + dy)
                if other in nb:
                    continue
                edge = frozenset((c, other))
                if edge in seen:
                    continue
                seen.add(edge)
                ctr = ((c[0] + dx / 2) * self.cell, (c[1] + dy / 2) * self.cell)
                out.append((ctr, math.pi / 2 if dx != 0 else 0.0))
        return out


def cells_from_runs(runs) -> np.ndarray:
    cells = [(0, 0)]
    for d, k in runs:
        for _ in range(int(k)):
            x, y = cells[-1]
            sx, sy = _STEP[d]
            cells.append((x + sx, y + sy))
    if len(cells) > MAX_CELLS:
        raise ValueError(f"maze: {len(cells)} cells, at most {MAX_CELLS}")
    return np.array(cells, dtype=np.int64)


def random_runs(rng) -> tuple[tuple[str, int], ...]:
    """Runs of 1–4 cells, alternating +x / +y (the first along +x or +y at random),
    until 8–14 cells."""
    target = int(rng.integers(8, 15))
    d = "x" if rng.random() < 0.5 else "y"
    runs, n = [], 1
    while n < target:
        k = int(min(rng.integers(1, 5), target - n))
        if not runs:
            k = max(k, 2)                         # a first leg long enough to get going
        runs.append((d, k))
        n += k
        d = "y" if d == "x" else "x"
    return tuple(runs)


def layout(sc: Scenario, rng) -> MazeLayout:
    if sc.family == "paper-maze":
        return MazeLayout(cells_from_runs(PAPER_RUNS))
    if sc.family == "tunnel":
        return MazeLayout(cells_from_runs((("x", TUNNEL_CELLS - 1),)))
    if sc.maze_seed is not None:
        rng = np.random.default_rng(sc.maze_seed)
    return MazeLayout(cells_from_runs(random_runs(rng)))


def layouts(sc: Scenario, seed: int, n: int) -> list[MazeLayout]:
    """The mazes of the n episodes that ``sc.sample(seed, n, cfg)`` builds."""
    rng = np.random.default_rng([seed, 7])
    return [layout(sc, rng) for _ in range(n)]


def template(sc: Scenario):
    half = (CELL / 2 + WALL_THICK / 2, WALL_THICK / 2, WALL_HEIGHT / 2)
    return ((floor_plane(), Plane("ceiling", (0.0, 0.0, CEILING), (0.0, 0.0, -1.0), "ceiling"))
            + tuple(Box(f"wall{i}", (0.0, 0.0, -FAR), half) for i in range(MAX_WALLS)))


def sample_mazes(sc: Scenario, seed: int, n: int, cfg) -> tuple[EpisodeBatch, list[MazeLayout]]:
    """Sample a maze scenario's episodes together with their layouts.

    Args:
        sc: a maze-family ``Scenario``.
        seed: the sampling seed (the same episodes as ``sc.sample(seed, n, cfg)``).
        n: number of episodes.
        cfg: the ``VehicleConfig``.

    Returns:
        (the ``EpisodeBatch``, the n ``MazeLayout``s).
    """
    return _sample_with_layouts(sc, np.random.default_rng(seed), n, cfg)


def _sample(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    return _sample_with_layouts(sc, rng, n, cfg)[0]


def _sample_with_layouts(sc: Scenario, rng, n: int, cfg):
    c = _common(sc, rng, n)
    mz = layouts(sc, int(rng.integers(2**31)), n)
    K = 2 + MAX_WALLS
    pos = np.zeros((n, K, 3))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K, 1))
    pos[:, 1] = (0.0, 0.0, CEILING)
    quat[:, 1] = (0.0, 1.0, 0.0, 0.0)             # +z -> -z
    pos[:, 2:] = (0.0, 0.0, -FAR)
    heading = np.zeros((n, 3))
    p0 = np.zeros((n, 3))
    for e, m in enumerate(mz):
        for i, ((x, y), yaw) in enumerate(m.walls()):
            pos[e, 2 + i] = (x, y, WALL_HEIGHT / 2)
            quat[e, 2 + i] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        heading[e, :2] = m.heading
        p0[e] = m.start
    speed = rng.uniform(*sc.speed, n)
    init_yaw = np.arctan2(heading[:, 1], heading[:, 0])
    # cio simulate's bounce mission: leave along the first leg, 20 deg off-axis
    side = rng.choice([-1.0, 1.0], n) * math.radians(20)
    d = np.stack([np.cos(init_yaw + side), np.sin(init_yaw + side), np.zeros(n)], -1)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=init_yaw,
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c), mz


_KEYS = ("speed", "friction", "timeconst", "dampratio", "duration")
register(Family("paper-maze", template, _sample, MISSION_BOUNCE, 90.0, _KEYS,
                "a paper-like maze: corridors with five turns, start, goal, ceiling"))
register(Family("tunnel", template, _sample, MISSION_BOUNCE, 60.0, _KEYS, "a straight tunnel with a ceiling"))
register(Family("random-maze", template, _sample, MISSION_BOUNCE, 90.0, _KEYS + ("maze_seed",),
                "a random staircase maze from a seed"))
