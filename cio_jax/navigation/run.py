"""``navigate``: sample a maze family, run the closed loop, score it (``cio navigate``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.navigation.closed_loop import ClosedLoop
from cio_jax.navigation.loop_config import LOOP_SENSORS, REST_S, REST_S_ROLLING, LoopConfig
from cio_jax.navigation.outcomes import Limits, StopTracker, episode_outcomes, summary
from cio_jax.navigation.planner import MODES, PlannerConfig
from cio_jax.sim.scenarios import Scenario
from cio_jax.sim import sample_mazes

MAZES = {"paper": "paper-maze", "tunnel": "tunnel", "random": "random-maze"}
DEFAULT_TIME_LIMIT = {"paper": 90.0, "tunnel": 40.0, "random": 90.0}


def navigate(cfg, maze: str = "paper", *, episodes: int = 8, estimator: str = "cio", seed: int = 0,
             time_limit: float | None = None, limits: Limits = Limits(), config: LoopConfig | None = None,
             planner=None, progress=None, stop_early: bool = True, mode: str = "flying", filter: str | None = None):
    """Sample a maze family, fly it in the closed loop, and score it.

    ``filter``: the loop's filter, ``"ins"`` (the strapdown INS, default) or ``"ekf"``
    (the robot_localization-family EKF with bias states); None: ``config``'s, else "ins".
    ``mode="rolling"``: the robot starts on the floor and rolls (the planner's rolling
    manoeuvre, the controller's rolling mode); CIO then also fuses the wheel odometry
    and the rolling ground constraint (``InsConfig`` / ``EkfConfig(wheel=True,
    ground=True)``), the IMU-only baseline neither.

    Args:
        cfg: the vehicle.
        maze: "paper", "tunnel" or "random" (``MAZES``).
        episodes: episodes (one maze each, from ``seed``).
        estimator: "cio", "imu", "truth" or "frozen" (``LoopConfig.estimator``).
        seed: the maze and sensor-noise seed.
        time_limit: seconds per episode after take-off (default ``DEFAULT_TIME_LIMIT[maze]``).
        limits: the crash and success rules.
        config: the loop's configuration (default: from ``estimator``, ``mode``, ``filter``).
        planner: the planner's parameters (default ``planner_params()``).
        progress: ``progress(k, T)`` called every simulated second, or None.
        stop_early: stop once every episode is over (reached the goal or crashed).
        mode: "flying" or "rolling".
        filter: "ins" or "ekf"; None: ``config``'s, else "ins".

    Returns:
        (``LoopResult``, per-episode outcomes dict, summary dict).

    Raises:
        ConfigError: an invalid option (its field: maze, episodes, time_limit, mode, ...).
    """
    if maze not in MAZES:
        raise ConfigError(f"expected one of {', '.join(MAZES)}, got {maze!r}", field="maze")
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"expected an integer >= 1, got {episodes!r}", field="episodes")
    tl = DEFAULT_TIME_LIMIT[maze] if time_limit is None else time_limit
    if not (tl > 0):
        raise ConfigError(f"expected seconds > 0, got {time_limit!r}", field="time_limit")
    if mode not in MODES:
        raise ConfigError(f"expected one of {', '.join(MODES)}, got {mode!r}", field="mode")
    if config is None:
        config = LoopConfig(estimator=estimator, planner=PlannerConfig(mode), filter=filter or "ins")
        if mode == "rolling":
            config = rolling_filters(config)
    if filter is not None and config.filter != filter:
        config = dataclasses.replace(config, filter=filter)
    if config.estimator != estimator:
        config = dataclasses.replace(config, estimator=estimator)
    if config.planner.mode != mode:
        raise ConfigError(f"{mode!r} but the loop config's planner is {config.planner.mode!r}", field="mode")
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
    """Rolling: CIO also fuses the wheel odometry and the rolling ground constraint (both filters).

    Args:
        config: the loop's configuration.

    Returns:
        ``config`` with wheel and ground updates on in the EKF's and the INS's configuration.
    """
    return dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, wheel=True, ground=True),
                               ins=dataclasses.replace(config.ins_config, wheel=True, ground=True))


def loop_config(estimator: str = "cio", *, mode: str = "flying", filter: str = "ins", start: str = "align",
                rest_s: float | None = None, bias_states: bool = True, sensors: str = "integrate") -> LoopConfig:
    """The loop's configuration for the options of ``cio navigate``.

    Args:
        estimator: "cio", "imu", "truth" or "frozen".
        mode: "flying" or "rolling" (then ``rolling_filters``).
        filter: "ins" or "ekf".
        start: the INS's start, "align" or "truth".
        rest_s: the pre-mission rest [s]; None: ``LoopConfig.rest``'s default.
        bias_states: the EKF's accelerometer/gyro bias states.
        sensors: the loop's sensor models, a key of ``LOOP_SENSORS``.

    Returns:
        The ``LoopConfig``.

    Raises:
        ConfigError: an invalid combination (its field).
    """
    config = LoopConfig(estimator=estimator, planner=PlannerConfig(mode), filter=filter, start=start, rest_s=rest_s)
    if mode == "rolling":
        config = rolling_filters(config)
    config = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, bias=bias_states))
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, sensors=LOOP_SENSORS[sensors]))


def default_rest(mode: str = "flying", filter: str = "ins", start: str = "align") -> float:
    """The pre-mission rest [s] by default: the aligned INS 2 s (rolling 5 s), else none.

    Args:
        mode: "flying" or "rolling".
        filter: "ins" or "ekf".
        start: the INS's start, "align" or "truth".

    Returns:
        Seconds.
    """
    if filter == "ins" and start == "align":
        return REST_S_ROLLING if mode == "rolling" else REST_S
    return 0.0
