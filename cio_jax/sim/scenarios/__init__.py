"""Scenario families as a registry: one module per family behind ``Family``
(template, sampler, mission code, default duration), declarative key validation
(``KEYS``).  Public API unchanged from the former ``scenarios.py``::

    Scenario(family, ...), get_scenario(name_or_file), load_scenario(...),
    scenario_from_dict(d), FAMILIES, PARTS, SCHEDULES, EpisodeBatch

Adding a family: a module here that builds a ``Family`` and calls ``register``,
imported below.
"""

from cio_jax.sim.scenarios._base import (  # noqa: F401
    FAR, KEYS, MISSION_APPROACH, MISSION_BOUNCE, MISSION_FREE, MISSION_SCHEDULE, N_EVENTS, PARTS, REGISTRY, ROOM,
    ROOM_ROLL, SCHEDULES, EpisodeBatch, Family, Key, Scenario, family, get_scenario, load_scenario, register,
    scenario_from_dict,
)
from cio_jax.sim.scenarios import wall, rolling, free_flight, corridor, pillars, schedule, mazes  # noqa: E402,F401
from cio_jax.sim.scenarios.schedule import room_walls  # noqa: F401

FAMILIES = tuple(REGISTRY)

__all__ = ["FAMILIES", "KEYS", "PARTS", "REGISTRY", "SCHEDULES", "EpisodeBatch", "Family", "Key", "Scenario",
           "family", "get_scenario", "load_scenario", "register", "room_walls", "scenario_from_dict"]
