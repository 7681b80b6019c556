"""``navigate``: sample a maze family, run the closed loop, score it (``cio navigate``)."""

from __future__ import annotations

from cio_jax.errors import ConfigError
from cio_jax.navigation.closed_loop import ClosedLoop, LoopConfig
from cio_jax.navigation.outcomes import Limits, StopTracker, episode_outcomes, summary

MAZES = {"paper": "paper-maze", "tunnel": "tunnel", "random": "random-maze"}
DEFAULT_TIME_LIMIT = {"paper": 90.0, "tunnel": 40.0, "random": 90.0}


def navigate(cfg, maze: str = "paper", *, episodes: int = 8, estimator: str = "cio", seed: int = 0,
             time_limit: float | None = None, limits: Limits = Limits(), config: LoopConfig | None = None,
             planner=None, progress=None, stop_early: bool = True):
    """-> (LoopResult, per-episode outcomes, summary dict)."""
    from cio_jax.sim.scenarios import Scenario
    from cio_jax.sim.scenarios.mazes import sample_mazes

    if maze not in MAZES:
        raise ConfigError(f"--maze: expected one of {', '.join(MAZES)}, got {maze!r}")
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes: expected an integer >= 1, got {episodes!r}")
    tl = DEFAULT_TIME_LIMIT[maze] if time_limit is None else time_limit
    if not (tl > 0):
        raise ConfigError(f"--time-limit: expected seconds > 0, got {time_limit!r}")
    config = config or LoopConfig(estimator=estimator)
    if config.estimator != estimator:
        config = type(config)(**{**config.__dict__, "estimator": estimator})
    sc = Scenario(MAZES[maze])
    batch, layouts = sample_mazes(sc, seed, episodes, cfg)
    loop = ClosedLoop(cfg, sc, config)
    stop = StopTracker(layouts, limits) if stop_early else None
    res = loop.run(batch, layouts, tl, seed=seed, pp=planner, progress=progress, stop_when=stop)
    res.time_limit = tl
    out = episode_outcomes(res, limits)
    s = summary(res, out, limits)
    s.update(maze=maze, seed=seed, time_limit_s=tl)
    return res, out, s
