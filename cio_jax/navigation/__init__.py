"""Closed-loop navigation on the IMU alone (paper §3.2, §4.4): the reactive
bouncing planner, the estimator stack online inside a native-MuJoCo loop, outcomes,
and the flight budget.  See docs/navigation.md.

Public API::

    make_planner(PlannerConfig) -> (init, step); planner_params(...); reflect; cone_project
"""

from cio_jax.navigation.planner import (
    CLIMB, CRUISE, DESCEND, Estimates, Events, PlannerConfig, PlannerParams, PlannerState, Reference,
    cone_project, make_planner, planner_params, reflect,
)

__all__ = ["CLIMB", "CRUISE", "DESCEND", "Estimates", "Events", "PlannerConfig", "PlannerParams", "PlannerState",
           "Reference", "cone_project", "make_planner", "planner_params", "reflect"]
