"""``navigate``: sample a maze family, run the closed loop, score it (``cio navigate``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.navigation.closed_loop import ClosedLoop, LoopConfig
from cio_jax.navigation.planner import MODES, PlannerConfig
from cio_jax.navigation.outcomes import Limits, StopTracker, episode_outcomes, summary

MAZES = {"paper": "paper-maze", "tunnel": "tunnel", "random": "random-maze"}
DEFAULT_TIME_LIMIT = {"paper": 90.0, "tunnel": 40.0, "random": 90.0}


def navigate(cfg, maze: str = "paper", *, episodes: int = 8, estimator: str = "cio", seed: int = 0,
             time_limit: float | None = None, limits: Limits = Limits(), config: LoopConfig | None = None,
             planner=None, progress=None, stop_early: bool = True, mode: str = "flying", filter: str | None = None):
    """-> (LoopResult, per-episode outcomes, summary dict).

    ``filter``: the loop's filter, ``"ins"`` (the strapdown INS, default) or ``"ekf"``
    (the robot_localization-family EKF with bias states); None: ``config``'s, else "ins".
    ``mode="rolling"``: the robot starts on the floor and rolls (the planner's rolling
    manoeuvre, the controller's rolling mode); CIO then also fuses the wheel odometry
    and the rolling ground constraint (``InsConfig`` / ``EkfConfig(wheel=True,
    ground=True)``), the IMU-only baseline neither."""
    from cio_jax.sim.scenarios import Scenario
    from cio_jax.sim.scenarios.mazes import sample_mazes

    if maze not in MAZES:
        raise ConfigError(f"--maze: expected one of {', '.join(MAZES)}, got {maze!r}")
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes: expected an integer >= 1, got {episodes!r}")
    tl = DEFAULT_TIME_LIMIT[maze] if time_limit is None else time_limit
    if not (tl > 0):
        raise ConfigError(f"--time-limit: expected seconds > 0, got {time_limit!r}")
    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if config is None:
        config = LoopConfig(estimator=estimator, planner=PlannerConfig(mode), filter=filter or "ins")
        if mode == "rolling":
            config = rolling_filters(config)
    if filter is not None and config.filter != filter:
        config = dataclasses.replace(config, filter=filter)
    if config.estimator != estimator:
        config = dataclasses.replace(config, estimator=estimator)
    if config.planner.mode != mode:
        raise ConfigError(f"--mode: {mode!r} but the loop config's planner is {config.planner.mode!r}")
    sc = Scenario(MAZES[maze])
    batch, layouts = sample_mazes(sc, seed, episodes, cfg)
    if mode == "rolling":   # start on the floor, wheels down
        p0 = np.array(batch.init_pos, float)
        p0[:, 2] = cfg.wheel_radius
        batch = dataclasses.replace(batch, init_pos=p0, rolling=np.ones(len(batch)))
    loop = ClosedLoop(cfg, sc, config)
    stop = StopTracker(layouts, limits) if stop_early else None
    res = loop.run(batch, layouts, tl, seed=seed, pp=planner, progress=progress, stop_when=stop)
    res.time_limit = tl
    out = episode_outcomes(res, limits)
    s = summary(res, out, limits)
    s.update(maze=maze, seed=seed, time_limit_s=tl, mode=mode,
             sensors={"sampling": config.sim.sensors.sampling, "ahrs_model": config.sim.sensors.ahrs_model},
             filter=config.filter, bias_states=bool(config.ekf_used.bias) if config.filter == "ekf" else True)
    if config.filter == "ins":
        s.update(start=config.start, attitude_aid=config.ins_used.aid,
                 attitude_aid_rate_hz=(config.aid_rate if math.isfinite(config.aid_rate) else "every sample")
                 if config.ins_used.aid != "none" else None,
                 alignment=res.alignment)
    return res, out, s


def rolling_filters(config: LoopConfig) -> LoopConfig:
    """Rolling: CIO also fuses the wheel odometry and the rolling ground constraint (both filters)."""
    return dataclasses.replace(config, ekf=config.ekf._replace(wheel=True, ground=True),
                               ins=config.ins_config._replace(wheel=True, ground=True))
