"""Scenario families: parameterised, randomised per seed, selectable by name or file.

A scenario turns (seed, n) into an ``EpisodeBatch``: per-episode obstacle poses,
contact properties, initial state and the mission (velocity-setpoint program).
The obstacle *template* (which geoms exist) is fixed per family, so one compiled
model serves the whole batch; poses and contact properties are per-episode data.

Each family lives in its own module of this package and registers a ``Family``
(template, sampler, mission code, default duration) in ``REGISTRY``; ``Scenario``
delegates to it, and ``KEYS`` validates scenario files declaratively.  Families
(``FAMILIES``):

* ``wall`` (default, ``wall.py``): fly into a plane at 0.2–3 m/s, incidence 0–70 deg,
  hitting the wheel's front, upper, lower or side (paper Table 2), or the floor or ceiling;
* ``rolling-wall``, ``rolling-box`` (``rolling.py``): roll into a wall or a 15 cm box hit
  by both wheels (paper Table 3 and section 4.2), forwards or backwards;
* ``free-flight`` (``free_flight.py``): rich manoeuvres (sums of sinusoids, yaw) with no
  contact, for system identification;
* ``corridor`` (``corridor.py``): fly down a corridor of two parallel walls, bouncing off them;
* ``maze`` (``pillars.py``): bounce through a field of box pillars;
* ``table2``, ``table3`` (``schedule.py``): one long flight (100 s) / roll (85 s) in a
  walled room with collisions at the times and on the wheel parts of the paper's
  Tables 2 and 3 (``SCHEDULES``), including the paper's 53 s case as a slow, small contact;
* ``paper-maze``, ``tunnel``, ``random-maze`` (``mazes.py``): walled mazes with a
  ceiling, start and goal regions, for closed-loop navigation (``cio navigate``).

Every plane and box collides with the capsule tyres in both backends.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cio_jax import geometry
from cio_jax.errors import ConfigError
from cio_jax.model import N_SEGMENTS, TYRE_RADIUS, Box, Plane, tyre_polygon_radius

FAR = 500.0  # unused obstacles are parked this far away

PARTS = ("front", "upper", "lower", "side", "floor", "ceiling")

# Mission kinds (a static code per family, executed branchlessly in JAX).
MISSION_APPROACH, MISSION_FREE, MISSION_BOUNCE, MISSION_SCHEDULE = 0, 1, 2, 3
N_EVENTS = 12  # schedule slots per episode (unused slots never start)

# The paper's collision schedules.  Table 2 lists ten times but only five parts
# (F, F, FW, FU, FL(45 deg)); our reading cycles those five over the ten times, with
# the 53 s collision made the paper's "small, slow contact" (0.05 m/s).  Parts:
# front / lower (FW) / upper (FU) / front-left at 45 deg yaw (FL) / back (B, rolling).
# Entries: (contact time [s], part, approach speed [m/s]).
SCHEDULES = {
    "table2": ((20, "front", 1.0), (24, "front", 1.0), (30, "lower", 1.0), (34, "upper", 1.0),
               (53, "front", 0.05), (61, "front-left", 1.0), (67, "front", 1.0), (78, "lower", 1.0),
               (85, "upper", 1.0), (90, "front-left", 1.0)),
    "table3": ((16, "front", 0.8), (26, "front", 0.8), (32, "back", 0.8), (34, "front", 0.8), (41, "front", 0.8),
               (52, "front", 0.8), (78, "front", 0.8)),
}
ROOM = 3.0  # half width of the flying schedule room [m]
ROOM_ROLL = 1.0  # half length of the rolling corridor (front and back walls) [m]


@dataclasses.dataclass(frozen=True)
class EpisodeBatch:
    """Per-episode data for n episodes (numpy).  K = number of template obstacles."""

    obstacle_pos: np.ndarray      # (n, K, 3) world
    obstacle_quat: np.ndarray     # (n, K, 4)
    friction: np.ndarray          # (n,)
    timeconst: np.ndarray         # (n,) solref[0] [s]
    dampratio: np.ndarray         # (n,) solref[1]
    init_pos: np.ndarray          # (n, 3)
    init_yaw: np.ndarray          # (n,)
    init_wheel: np.ndarray        # (n, 2) wheel angles [rad]
    rolling: np.ndarray           # (n,) 0 flying, 1 rolling
    approach_dir: np.ndarray      # (n, 3) world unit vector
    approach_speed: np.ndarray    # (n,) [m/s]
    t_go: np.ndarray              # (n,) start of the approach [s]
    retreat_speed: np.ndarray     # (n,) [m/s]
    retreat_time: np.ndarray      # (n,) [s]
    sine_amp: np.ndarray          # (n, 4, M) free-flight setpoint amplitudes (vx, vy, vz, yaw rate)
    sine_freq: np.ndarray         # (n, 4, M) [rad/s]
    sine_phase: np.ndarray        # (n, 4, M)
    part: np.ndarray              # (n,) int index into PARTS (-1 where not applicable)
    sched_start: np.ndarray       # (n, N_EVENTS) approach start times [s] (1e9: unused)
    sched_dir: np.ndarray         # (n, N_EVENTS, 3) approach directions (world)
    sched_speed: np.ndarray       # (n, N_EVENTS)
    sched_yaw: np.ndarray         # (n, N_EVENTS) yaw during the approach
    sched_stage: np.ndarray       # (n, N_EVENTS, 3) staging point the approach starts from

    def __len__(self) -> int:
        return self.init_pos.shape[0]

    def select(self, idx) -> "EpisodeBatch":
        return EpisodeBatch(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A scenario family with its parameter ranges (validated)."""

    family: str
    duration: float | None = None   # [s]; None: the family's default (``Family.duration``)
    speed: tuple[float, float] = (0.2, 3.0)
    incidence_deg: tuple[float, float] = (0.0, 70.0)
    parts: tuple[str, ...] = ("front", "upper", "lower", "side")
    friction: tuple[float, float] = (0.3, 0.9)
    timeconst: tuple[float, float] = (0.01, 0.04)
    dampratio: tuple[float, float] = (0.7, 1.5)
    box_height: float = 0.15
    corridor_width: float = 2.0
    direction: tuple[str, ...] = ("forward", "backward")
    maze_seed: int | None = None    # random-maze: one maze for every episode (None: one per episode)

    def __post_init__(self):
        if self.duration is None:
            object.__setattr__(self, "duration", family(self.family).duration)

    @property
    def spec(self) -> "Family":
        return family(self.family)

    @property
    def mission(self) -> int:
        return self.spec.mission

    def template(self) -> tuple[Plane | Box, ...]:
        """The obstacle geoms (their poses here are placeholders; per-episode poses
        come from ``sample``).  Index 0 is always the floor."""
        return self.spec.template(self)

    # -- sampling -------------------------------------------------------------
    def sample(self, seed: int, n: int, cfg) -> EpisodeBatch:
        if n < 1:
            raise ConfigError(f"episodes: expected >= 1, got {n}")
        rng = np.random.default_rng(seed)
        return self.spec.sample(self, rng, n, cfg)


# --------------------------------------------------------------------------- registry

@dataclasses.dataclass(frozen=True)
class Family:
    """One scenario family: what ``Scenario`` delegates to (one module per family
    under ``cio_jax/sim/scenarios/`` registers one or more of these).

    ``template(sc)`` -> the obstacle geoms (fixed per family: one compiled model per
    batch); ``sample(sc, rng, n, cfg)`` -> ``EpisodeBatch``; ``mission``: the static
    mission code the sim runs (``MISSION_*``); ``duration``: default [s]; ``keys``:
    the scenario keys the family reads (documentation and ``cio simulate --help``)."""

    name: str
    template: Callable[[Scenario], tuple]
    sample: Callable[..., EpisodeBatch]
    mission: int = MISSION_APPROACH
    duration: float = 4.0
    keys: tuple[str, ...] = ()
    summary: str = ""


REGISTRY: dict[str, Family] = {}


def register(fam: Family) -> Family:
    if fam.name in REGISTRY:
        raise ValueError(f"scenario family {fam.name!r} registered twice")
    REGISTRY[fam.name] = fam
    return fam


def family(name: str) -> Family:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ConfigError(f"scenario.family: unknown {name!r}; expected one of {', '.join(REGISTRY)}") from None


def floor_plane() -> Plane:
    return Plane("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), "floor")


_quat_z_to = geometry.quat_z_to
_rotz = geometry.rotz


def _support(cfg, u_body: np.ndarray) -> np.ndarray:
    """Support distance of the tyres in body direction u (unit), from the CoM."""
    rho = tyre_polygon_radius(cfg.wheel_radius, N_SEGMENTS)
    return cfg.half_shaft * np.abs(u_body[..., 1]) + rho * np.hypot(u_body[..., 0], u_body[..., 2]) + TYRE_RADIUS


def _common(sc: Scenario, rng, n: int) -> dict[str, Any]:
    M = 3
    return dict(
        friction=rng.uniform(*sc.friction, n), timeconst=rng.uniform(*sc.timeconst, n),
        dampratio=rng.uniform(*sc.dampratio, n), init_wheel=rng.uniform(-np.pi, np.pi, (n, 2)),
        t_go=np.full(n, 0.5), retreat_speed=np.full(n, 0.5), retreat_time=np.full(n, 1.0),
        sine_amp=np.zeros((n, 4, M)), sine_freq=np.ones((n, 4, M)), sine_phase=np.zeros((n, 4, M)),
        part=np.full(n, -1, dtype=np.int64),
        sched_start=np.full((n, N_EVENTS), 1e9), sched_dir=np.tile([1.0, 0, 0], (n, N_EVENTS, 1)),
        sched_speed=np.zeros((n, N_EVENTS)), sched_yaw=np.zeros((n, N_EVENTS)),
        sched_stage=np.zeros((n, N_EVENTS, 3)),
    )


def _rodrigues(v: np.ndarray, k: np.ndarray, ang: np.ndarray) -> np.ndarray:
    ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
    return v * ca + np.cross(k, v) * sa + k * np.sum(k * v, -1, keepdims=True) * (1 - ca)


def _qmul(p, q):
    return tuple(float(c) for c in geometry.quat_mul(p, q))


_qrot = geometry.quat_rotate


def _range(key: str, v: Any, lo: float, hi: float) -> tuple[float, float]:
    if (not isinstance(v, (list, tuple)) or len(v) != 2 or
            not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise ConfigError(f"{key}: expected [min, max], got {v!r}")
    a, b = float(v[0]), float(v[1])
    if not (lo <= a <= b <= hi):
        raise ConfigError(f"{key}: expected {lo} <= min <= max <= {hi}, got {v!r}")
    return (a, b)


@dataclasses.dataclass(frozen=True)
class Key:
    """Declarative validation of one scenario key: ``kind`` is ``"range"`` ([min, max]
    within [lo, hi]), ``"number"`` (lo <= x <= hi, or lo <= x < hi with ``open_hi``),
    ``"int"`` or ``"choices"`` (a non-empty list drawn from ``choices``); ``what``
    names the unit / meaning in the error message."""

    kind: str
    lo: float = -math.inf
    hi: float = math.inf
    choices: tuple[str, ...] = ()
    what: str = ""
    open_hi: bool = False

    def parse(self, key: str, v: Any):
        name = f"scenario.{key}"
        if self.kind == "range":
            return _range(name, v, self.lo, self.hi)
        if self.kind == "choices":
            if not isinstance(v, list) or not v or any(p not in self.choices for p in v):
                raise ConfigError(f"{name}: expected a non-empty list drawn from {self.choices}, got {v!r}")
            return tuple(v)
        is_num = isinstance(v, (int, float)) and not isinstance(v, bool)
        if self.kind == "int":
            if not isinstance(v, int) or isinstance(v, bool) or not (self.lo <= v <= self.hi):
                raise ConfigError(f"{name}: expected an integer in [{self.lo:g}, {self.hi:g}]{self.what}, got {v!r}")
            return int(v)
        ok = is_num and self.lo <= v and (v < self.hi if self.open_hi else v <= self.hi)
        if not ok:
            op = "<" if self.open_hi else "<="
            raise ConfigError(f"{name}: expected {self.lo:g} <= {self.what or 'value'} {op} {self.hi:g}, got {v!r}")
        return float(v)


KEYS: dict[str, Key] = {
    "duration": Key("number", 0.5, 600, what="seconds"),
    "speed": Key("range", 0.05, 5.0),
    "incidence_deg": Key("range", 0.0, 85.0),
    "parts": Key("choices", choices=PARTS),
    "friction": Key("range", 0.0, 2.0),
    "timeconst": Key("range", 0.002, 0.1),
    "dampratio": Key("range", 0.1, 5.0),
    "box_height": Key("number", 0.01, 0.25, what="m (below the wheel axle)", open_hi=True),
    "corridor_width": Key("number", 1.0, 20, what="m (wider than the vehicle)"),
    "direction": Key("choices", choices=("forward", "backward")),
    "maze_seed": Key("int", 0, 2**31 - 1),
}


def scenario_from_dict(d: dict[str, Any], source: str = "<dict>") -> Scenario:
    """A scenario from a ``[scenario]`` table.

    Args:
        d: the ``[scenario]`` table: ``family`` and any of ``KEYS``.
        source: where it came from, for the messages.

    Returns:
        The ``Scenario``.

    Raises:
        ConfigError: an unknown key or family, or an invalid value (names ``scenario.KEY``).
    """
    allowed = ["family", *KEYS]
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ConfigError(f"scenario.{unknown[0]}: unknown key in {source}; expected one of {sorted(allowed)}")
    fam = d.get("family", "wall")
    if fam not in REGISTRY:
        raise ConfigError(f"scenario.family: unknown scenario {fam!r}; expected one of {', '.join(REGISTRY)}")
    kw: dict[str, Any] = {"family": fam}
    for k, spec in KEYS.items():
        if k in d:
            kw[k] = spec.parse(k, d[k])
    return Scenario(**kw)


def get_scenario(name_or_file: str | None) -> Scenario:
    """A family name (``wall``, ``free-flight``, ...) or a TOML file with a [scenario] table.

    Args:
        name_or_file: a family name, a TOML file, or None (``wall``).

    Returns:
        The ``Scenario``.

    Raises:
        ConfigError: see ``load_scenario``.
    """
    return load_scenario(name_or_file)[0]


def load_scenario(name_or_file: str | None) -> tuple[Scenario, dict]:
    """(Scenario, the file's ``[sensors]`` table or {}) from a family name or a TOML file.
    A file may hold only the tables ``scenario`` and ``sensors``.

    Args:
        name_or_file: a family name, a TOML file, or None (``wall``).

    Returns:
        (``Scenario``, the ``[sensors]`` table or {}).

    Raises:
        ConfigError: no such file, not TOML, an unknown family (field "scenario"), or an
            invalid table.
    """
    if name_or_file is None:
        return Scenario("wall"), {}
    if name_or_file in REGISTRY:
        return Scenario(name_or_file), {}
    p = Path(name_or_file)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"no such file {name_or_file!r}", field="scenario")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p} is not valid TOML ({e})", field="scenario") from None
        if "scenario" not in data or not isinstance(data["scenario"], dict):
            raise ConfigError(f"scenario: {p} has no [scenario] table")
        extra = sorted(set(data) - {"scenario", "sensors"})
        if extra:
            raise ConfigError(f"{extra[0]}: unknown table in {p}; expected [scenario] and optionally [sensors]")
        sensors = data.get("sensors", {})
        if not isinstance(sensors, dict):
            raise ConfigError(f"sensors: expected a table in {p}")
        return scenario_from_dict(data["scenario"], source=str(p)), sensors
    raise ConfigError(f"unknown scenario {name_or_file!r}; expected one of {', '.join(REGISTRY)} or a .toml file",
                      field="scenario")
