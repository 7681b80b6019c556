"""Closed-loop navigation on the IMU alone (paper §3.2, §4.4): the reactive
bouncing planner, the estimator stack online inside a native-MuJoCo loop, outcomes,
and the flight budget.  See docs/navigation.md.

    planner.py      the reactive planner (16)(17): make_planner(PlannerConfig) -> (init, step)
    loop_config.py  LoopConfig (static), LoopParams (traced), the filters' starts
    loop_step.py    one control step of one episode: make_loop(config, cfg) -> (init, step)
    closed_loop.py  ClosedLoop: MuJoCo physics + the jitted, vmapped step; to_flightlog
    outcomes.py     success, crashes, errors; plots
    run.py          navigate(cfg, maze, ...) -> (LoopResult, outcomes, summary)
    budget.py       flight budget from the covariance propagation

Public API::

    navigate(cfg, maze="paper", *, episodes=8, estimator="cio", ...) -> (LoopResult, outcomes, summary)
    ClosedLoop(cfg, scenario, LoopConfig()).run(batch, layouts, time_limit) -> LoopResult
    make_planner(PlannerConfig) -> (init, step); planner_params(...); reflect; cone_project
    budget(model, bound, ...); BudgetModel.from_sensors(...); load_imu(path)
"""

from cio_jax.navigation.budget import BudgetModel, budget, load_imu, monte_carlo, propagate
from cio_jax.navigation.closed_loop import ClosedLoop, LoopResult, to_flightlog
from cio_jax.navigation.loop_config import (
    LOOP_SENSORS, REST_S, REST_S_ROLLING, LoopConfig, LoopParams, loop_initial_state, loop_params,
)
from cio_jax.navigation.outcomes import Limits, animate_episode, episode_outcomes, plot_errors, plot_trajectories, summary
from cio_jax.navigation.planner import (
    CLIMB, CRUISE, DESCEND, Estimates, Events, PlannerConfig, PlannerParams, PlannerState, Reference,
    cone_project, make_planner, planner_params, reflect,
)
from cio_jax.navigation.run import DEFAULT_TIME_LIMIT, MAZES, default_rest, loop_config, navigate, rolling_filters

__all__ = ["CLIMB", "CRUISE", "DESCEND", "DEFAULT_TIME_LIMIT", "LOOP_SENSORS", "MAZES", "REST_S", "REST_S_ROLLING",
           "BudgetModel", "ClosedLoop", "default_rest", "Estimates", "Events", "Limits", "LoopConfig", "LoopParams", "LoopResult",
           "PlannerConfig", "PlannerParams", "PlannerState", "Reference", "animate_episode", "budget", "cone_project",
           "episode_outcomes", "load_imu", "loop_config", "loop_initial_state", "loop_params", "make_planner", "monte_carlo",
           "navigate", "planner_params", "plot_errors", "plot_trajectories", "propagate", "reflect",
           "rolling_filters", "summary", "to_flightlog"]
