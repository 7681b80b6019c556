"""Maze scenario families and the registry (sim/scenarios/)."""

import numpy as np
import pytest

from cio_jax.errors import ConfigError
from cio_jax.model import default
from cio_jax.sim.scenarios import FAMILIES, KEYS, REGISTRY, Scenario, scenario_from_dict
from cio_jax.sim.scenarios.mazes import CELL, MAX_WALLS, PAPER_RUNS, MazeLayout, cells_from_runs, sample_mazes


def test_registry_has_every_family_once():
    assert FAMILIES == tuple(REGISTRY)
    for f in ("wall", "rolling-wall", "rolling-box", "free-flight", "corridor", "maze", "table2", "table3",
              "paper-maze", "tunnel", "random-maze"):
        sc = Scenario(f)
        assert sc.mission == REGISTRY[f].mission and sc.duration == REGISTRY[f].duration
        assert sc.template()[0].kind == "floor"
        assert set(REGISTRY[f].keys) <= set(KEYS)


def _closed(m: MazeLayout) -> bool:
    """Every edge of every path cell is a wall or leads to the previous/next cell."""
    walls = {(round(x, 6), round(y, 6)) for (x, y), _ in m.walls()}
    cells = [tuple(c) for c in m.cells]
    for k, c in enumerate(cells):
        nb = {cells[k - 1] if k else None, cells[k + 1] if k + 1 < len(cells) else None}
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            o = (c[0] + dx, c[1] + dy)
            mid = (round((c[0] + dx / 2) * CELL, 6), round((c[1] + dy / 2) * CELL, 6))
            if o not in nb and mid not in walls:
                return False
    return True


def test_paper_maze_tunnel_random():
    cfg = default()
    b, mz = sample_mazes(Scenario("paper-maze"), 0, 2, cfg)
    m = mz[0]
    assert len(m.cells) == 1 + sum(k for _, k in PAPER_RUNS)
    assert _closed(m) and m.path_length() == pytest.approx(24.0)
    # a straight P-cell tunnel has 2P + 2 walls
    _, (t,) = sample_mazes(Scenario("tunnel"), 0, 1, cfg)
    assert len(t.walls()) == 2 * len(t.cells) + 2 and np.allclose(t.goal_dir, [1, 0])
    # random mazes: closed, monotone, reproducible from the seed, different per episode
    b1, r1 = sample_mazes(Scenario("random-maze"), 5, 6, cfg)
    b2, r2 = sample_mazes(Scenario("random-maze"), 5, 6, cfg)
    assert all(np.array_equal(a.cells, c.cells) for a, c in zip(r1, r2))
    np.testing.assert_array_equal(b1.obstacle_pos, b2.obstacle_pos)
    assert len({tuple(map(tuple, m.cells)) for m in r1}) > 1
    for m in r1:
        assert _closed(m) and np.all(np.diff(m.cells, axis=0).sum(1) == 1)
        assert len(m.walls()) <= MAX_WALLS
    # one maze for all episodes
    _, fixed = sample_mazes(Scenario("random-maze", maze_seed=3), 5, 3, cfg)
    assert all(np.array_equal(fixed[0].cells, m.cells) for m in fixed)
    # obstacles: floor, ceiling at 2 m looking down, walls where the layout says
    assert b.obstacle_pos.shape == (2, 2 + MAX_WALLS, 3)
    np.testing.assert_allclose(b.obstacle_pos[0, 1], [0, 0, 2.0])
    n_used = int(np.sum(b.obstacle_pos[0, 2:, 2] > -1))
    assert n_used == len(mz[0].walls())
    assert mz[0].in_goal(np.array([mz[0].goal[0], mz[0].goal[1] + 0.5]))
    assert not mz[0].inside(np.array([-5.0, -5.0]))


def test_cells_and_validation():
    np.testing.assert_array_equal(cells_from_runs((("x", 2), ("y", 1))), [[0, 0], [1, 0], [2, 0], [2, 1]])
    assert scenario_from_dict({"family": "random-maze", "maze_seed": 4}).maze_seed == 4
    with pytest.raises(ConfigError, match="scenario.maze_seed"):
        scenario_from_dict({"family": "random-maze", "maze_seed": -1})
    with pytest.raises(ConfigError, match="scenario.speed"):
        scenario_from_dict({"family": "tunnel", "speed": [3, 1]})
    with pytest.raises(ConfigError, match="scenario.family"):
        scenario_from_dict({"family": "labyrinth"})
