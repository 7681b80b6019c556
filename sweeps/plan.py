"""A sweep's plan: its points, simulation groups and work units (points × seed chunks).

A work unit is (simulation group, chunk of episodes): it simulates its episodes once
and evaluates every point of its group on them.  Points whose static choices differ
(``static_key``) are compiled separately; the traced parameters (``traced_names``) are
stacked and vmapped.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

from cio_jax import model
from cio_jax.sweeps.parameters import PARAMETERS
from cio_jax.sweeps.spec import SweepSpec


class Unit(NamedTuple):
    """One work unit: a simulation group's chunk of episodes [start, stop)."""

    id: str
    group: int      # simulation group
    chunk: int
    start: int      # episodes [start, stop)
    stop: int


@dataclasses.dataclass(frozen=True)
class Plan:
    """The points of a sweep, their simulation groups and the work units."""

    points: list[dict[str, Any]]            # axis values per point (id = index)
    params: list[dict[str, Any]]            # fixed + axis values per point
    sim_groups: list[dict[str, Any]]        # scenario parameters per simulation group
    point_group: list[int]                  # simulation group of each point
    units: list[Unit]


def make_plan(spec: SweepSpec) -> Plan:
    """The plan of a spec.

    Args:
        spec: the sweep spec.

    Returns:
        The ``Plan``: points in the design's order, one simulation group per distinct
        scenario, and the units (group-major, then chunk).
    """
    points = spec.points()
    params = [{**spec.fixed, **p} for p in points]
    keys: dict[str, int] = {}
    sim_groups, point_group = [], []
    for p in params:
        scen = dict(spec.scenario)
        scen.update({k.split(".", 1)[1]: v for k, v in p.items() if k.startswith("scenario.")})
        k = repr(sorted(scen.items()))
        if k not in keys:
            keys[k] = len(sim_groups)
            sim_groups.append(scen)
        point_group.append(keys[k])
    n_chunks = math.ceil(spec.episodes / spec.chunk)
    units = [Unit(f"g{g}_c{c}", g, c, c * spec.chunk, min(spec.episodes, (c + 1) * spec.chunk))
             for g in range(len(sim_groups)) for c in range(n_chunks)]
    return Plan(points, params, sim_groups, point_group, units)


def static_key(p: dict[str, Any]) -> tuple:
    """The static (compile-time) choices of a point: one group, one compile each.

    Args:
        p: a point's parameters (fixed + axis values).

    Returns:
        (wheel form, pd form, high-pass, detector terms, EKF contact update).
    """
    return (p.get("observer.wheel_form", "momentum"), p.get("observer.pd_form", "unit"),
            bool(p.get("observer.highpass", False)), tuple(p.get("detector.terms", ("force", "moment", "wheel"))),
            p.get("ekf.contact", "parallel"))


def traced_names(params: list[dict[str, Any]]) -> tuple[str, ...]:
    """The traced parameters of the sensor/observer/detector call (the EKF's are set per point).

    Args:
        params: the parameters of the points of one static group.

    Returns:
        The sorted names of the traced parameters any of them sets.
    """
    return tuple(sorted({k for p in params for k in p if PARAMETERS[k].traced and not k.startswith("ekf.")}))


def sweep_vehicle(spec: SweepSpec):
    """The spec's vehicle: the built-in Rollocopter, or the TOML file ``spec.vehicle``.

    Args:
        spec: the sweep spec.

    Returns:
        The ``VehicleConfig``.
    """
    return model.default() if spec.vehicle in (None, "default", "rollocopter") else model.load(spec.vehicle)
