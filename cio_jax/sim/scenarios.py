"""Scenario families: parameterised, randomised per seed, selectable by name or file.

A scenario turns (seed, n) into an ``EpisodeBatch``: per-episode obstacle poses,
contact properties, initial state and the mission (velocity-setpoint program).
The obstacle *template* (which geoms exist) is fixed per family, so one compiled
model serves the whole batch; poses and contact properties are per-episode data.

Families (``FAMILIES``):

* ``wall`` (default): fly into a plane at 0.2–3 m/s, incidence 0–70 deg, hitting
  the wheel's front, upper, lower or side (paper Table 2), or the floor or ceiling;
* ``rolling-wall``, ``rolling-box``: roll into a wall or a 15 cm box hit by both
  wheels (paper Table 3 and section 4.2), forwards or backwards;
* ``free-flight``: rich manoeuvres (sums of sinusoids, yaw) with no contact, for
  system identification;
* ``corridor``: fly down a corridor of two parallel walls, bouncing off them;
* ``maze``: bounce through a field of box pillars;
* ``table2``, ``table3``: one long flight (100 s) / roll (85 s) in a walled room with
  collisions at the times and on the wheel parts of the paper's Tables 2 and 3
  (``SCHEDULES``), including the paper's 53 s case as a slow, small contact.

Every plane and box collides with the capsule tyres in both backends.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from cio_jax import geometry
from cio_jax.errors import ConfigError
from cio_jax.model.mjcf import N_SEGMENTS, TYRE_RADIUS, Box, Plane, tyre_polygon_radius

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
    duration: float | None = None   # [s]; None: the family's default (4 s; table2 100 s, table3 85 s)
    speed: tuple[float, float] = (0.2, 3.0)
    incidence_deg: tuple[float, float] = (0.0, 70.0)
    parts: tuple[str, ...] = ("front", "upper", "lower", "side")
    friction: tuple[float, float] = (0.3, 0.9)
    timeconst: tuple[float, float] = (0.01, 0.04)
    dampratio: tuple[float, float] = (0.7, 1.5)
    box_height: float = 0.15
    corridor_width: float = 2.0
    direction: tuple[str, ...] = ("forward", "backward")

    def __post_init__(self):
        if self.duration is None:
            object.__setattr__(self, "duration", {"table2": 100.0, "table3": 85.0}.get(self.family, 4.0))

    @property
    def mission(self) -> int:
        return {"free-flight": MISSION_FREE, "corridor": MISSION_BOUNCE, "maze": MISSION_BOUNCE,
                "table2": MISSION_SCHEDULE, "table3": MISSION_SCHEDULE}.get(self.family, MISSION_APPROACH)

    def template(self) -> tuple[Plane | Box, ...]:
        """The obstacle geoms (their poses here are placeholders; per-episode poses
        come from ``sample``)."""
        floor = Plane("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), "floor")
        far = (0.0, 0.0, -FAR)
        if self.family == "wall":
            return (floor, Plane("wall", (FAR, 0, 0), (-1, 0, 0)), Plane("ceiling", (0, 0, FAR), (0, 0, -1), "ceiling"))
        if self.family == "rolling-wall":
            return (floor, Plane("wall", (FAR, 0, 0), (-1, 0, 0)))
        if self.family == "rolling-box":
            return (floor, Box("box", far, (0.3, 1.0, self.box_height / 2)))
        if self.family == "free-flight":
            return (floor,)
        if self.family == "corridor":
            return (floor, Plane("wall_l", (0, FAR, 0), (0, -1, 0)), Plane("wall_r", (0, -FAR, 0), (0, 1, 0)))
        if self.family == "maze":
            return (floor,) + tuple(Box(f"pillar{i}", far, (0.25, 0.25, 2.0)) for i in range(_MAZE_PILLARS))
        if self.family in ("table2", "table3"):
            return (floor,) + tuple(Box(f"room{i}", far, (_HALF_THICK, 2 * ROOM, 3.0)) for i in range(4))
        raise ConfigError(f"scenario.family: unknown {self.family!r}; expected one of {FAMILIES}")

    # -- sampling -------------------------------------------------------------
    def sample(self, seed: int, n: int, cfg) -> EpisodeBatch:
        if n < 1:
            raise ConfigError(f"episodes: expected >= 1, got {n}")
        rng = np.random.default_rng(seed)
        return _SAMPLERS[self.family](self, rng, n, cfg)


_MAZE_PILLARS = 6
FAMILIES = ("wall", "rolling-wall", "rolling-box", "free-flight", "corridor", "maze", "table2", "table3")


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


def _sample_wall(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    part = rng.choice(np.array([PARTS.index(p) for p in sc.parts]), n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(*sc.speed, n)
    inc = np.deg2rad(rng.uniform(*sc.incidence_deg, n)) * rng.choice([-1.0, 1.0], n)
    e = math.sqrt(0.5)
    nb = {"front": (-1, 0, 0), "upper": (-e, 0, -e), "lower": (-e, 0, e), "side": (0, -1, 0),
          "floor": (0, 0, 1), "ceiling": (0, 0, -1)}
    n_body = np.array([nb[PARTS[k]] for k in part], dtype=float)
    n_world = _rotz(yaw, n_body)
    # incidence: rotate -n about a horizontal axis perpendicular to n (z for floor/ceiling normals)
    axis = np.cross(n_world, np.array([0.0, 0.0, 1.0]))
    flat = np.linalg.norm(axis, axis=-1) < 1e-9
    axis[flat] = _rotz(yaw[flat], np.tile([0.0, 1.0, 0.0], (int(flat.sum()), 1)))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(flat[:, None], axis, np.array([0.0, 0.0, 1.0]))  # vertical walls: tilt in the horizontal plane
    d = _rodrigues(-n_world, axis, inc)
    base = np.maximum(0.15, 1.5 * speed)  # distance flown along d before contact
    # start high enough that a downward approach (lower-part walls) meets the wall, not the floor
    h0 = np.where(part == PARTS.index("ceiling"), 1.2, np.maximum(1.6, 1.0 + base * np.maximum(-d[:, 2], 0.0)))
    p0 = np.stack([np.zeros(n), np.zeros(n), h0], axis=-1)
    sup = _support(cfg, -n_body)
    gap = base * np.cos(inc)  # distance along the normal to cover
    pos = np.tile(np.array(sc.template()[1].point, dtype=float), (n, 3, 1))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, 3, 1))
    pos[:, 0] = 0.0
    quat[:, 0] = (1, 0, 0, 0)
    # wall plane through p0 - n (sup + gap); the ceiling stays far unless hit
    is_ceiling = part == PARTS.index("ceiling")
    is_floor = part == PARTS.index("floor")
    wall_pt = p0 - n_world * (sup + gap)[:, None]
    wall = ~(is_ceiling | is_floor)
    pos[:, 1] = np.where(wall[:, None], wall_pt, np.array([FAR, 0, 0]))
    quat[:, 1] = np.where(wall[:, None], _quat_z_to(n_world), _quat_z_to(np.tile([-1.0, 0, 0], (n, 1))))
    ceil_pt = p0 + np.array([0, 0, 1.0]) * (sup + gap)[:, None]
    pos[:, 2] = np.where(is_ceiling[:, None], ceil_pt, np.array([0, 0, FAR]))
    quat[:, 2] = _quat_z_to(np.tile([0, 0, -1.0], (n, 1)))
    # floor hits: lower the vehicle's start so that the floor is gap away
    p0 = np.where(is_floor[:, None], np.stack([np.zeros(n), np.zeros(n), sup + gap], -1), p0)
    c["part"] = part.astype(np.int64)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=yaw,
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)


def _rodrigues(v: np.ndarray, k: np.ndarray, ang: np.ndarray) -> np.ndarray:
    ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
    return v * ca + np.cross(k, v) * sa + k * np.sum(k * v, -1, keepdims=True) * (1 - ca)


def _sample_rolling(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(max(sc.speed[0], 0.2), min(sc.speed[1], 1.5), n)
    backward = rng.choice(np.array([d == "backward" for d in sc.direction]), n)
    sgn = np.where(backward, -1.0, 1.0)
    fwd = _rotz(yaw, np.tile([1.0, 0, 0], (n, 1)))
    d = fwd * sgn[:, None]
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, cfg.wheel_radius)], -1)
    gap = np.maximum(0.3, 2.0 * speed)
    K = len(sc.template()) - 1
    pos = np.zeros((n, K + 1, 3))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K + 1, 1))
    if sc.family == "rolling-wall":
        pt = p0 + d * (cfg.wheel_radius + gap)[:, None]
        pt[:, 2] = 0.0
        pos[:, 1] = pt
        quat[:, 1] = _quat_z_to(-d)
    else:  # box: near face at distance gap from the wheel's front, both wheels hit its top edge
        depth = 0.3
        ctr = p0 + d * (math.sqrt(max(cfg.wheel_radius**2 - (cfg.wheel_radius - sc.box_height) ** 2, 0.0)) + gap + depth)[:, None]
        ctr[:, 2] = sc.box_height / 2
        pos[:, 1] = ctr
        quat[:, 1] = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], -1)
    c["part"] = np.where(backward, -2, -1).astype(np.int64)
    c["retreat_speed"] = np.full(n, 0.3)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=yaw, rolling=np.ones(n),
                        approach_dir=d, approach_speed=speed, **c)


def _sample_free(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    M = c["sine_amp"].shape[-1]
    amp = rng.uniform(0.2, 1.0, (n, 4, M)) * np.array([1.0, 1.0, 0.5, 0.8])[None, :, None]
    c["sine_amp"] = amp
    c["sine_freq"] = rng.uniform(0.5, 4.0, (n, 4, M))
    c["sine_phase"] = rng.uniform(0, 2 * np.pi, (n, 4, M))
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 20.0)], -1)
    return EpisodeBatch(obstacle_pos=np.zeros((n, 1, 3)), obstacle_quat=np.tile([1.0, 0, 0, 0], (n, 1, 1)),
                        init_pos=p0, init_yaw=rng.uniform(-np.pi, np.pi, n), rolling=np.zeros(n),
                        approach_dir=np.tile([1.0, 0, 0], (n, 1)), approach_speed=np.zeros(n), **c)


def _sample_corridor(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    w = sc.corridor_width
    speed = rng.uniform(*sc.speed, n)
    inc = np.deg2rad(rng.uniform(max(sc.incidence_deg[0], 10.0), min(sc.incidence_deg[1], 60.0), n))
    sgn = rng.choice([-1.0, 1.0], n)
    d = np.stack([np.cos(inc), sgn * np.sin(inc), np.zeros(n)], -1)
    pos = np.zeros((n, 3, 3))
    pos[:, 1] = (0, w / 2, 0)
    pos[:, 2] = (0, -w / 2, 0)
    quat = np.zeros((n, 3, 4))
    quat[:, 0] = (1, 0, 0, 0)
    quat[:, 1] = _quat_z_to(np.tile([0, -1.0, 0], (n, 1)))
    quat[:, 2] = _quat_z_to(np.tile([0, 1.0, 0], (n, 1)))
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 1.5)], -1)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=np.zeros(n),
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)


def _sample_maze(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    K = _MAZE_PILLARS
    ang = rng.uniform(0, 2 * np.pi, (n, K))
    rad = rng.uniform(1.2, 2.5, (n, K))
    pos = np.zeros((n, K + 1, 3))
    pos[:, 1:, 0] = rad * np.cos(ang)
    pos[:, 1:, 1] = rad * np.sin(ang)
    pos[:, 1:, 2] = 2.0
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K + 1, 1))
    yaw = rng.uniform(-np.pi, np.pi, (n, K))
    quat[:, 1:] = np.stack([np.cos(yaw / 2), np.zeros((n, K)), np.zeros((n, K)), np.sin(yaw / 2)], -1)
    speed = rng.uniform(*sc.speed, n)
    th = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.cos(th), np.sin(th), np.zeros(n)], -1)
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 1.5)], -1)
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=rng.uniform(-np.pi, np.pi, n),
                        rolling=np.zeros(n), approach_dir=d, approach_speed=speed, **c)


def _qmul(p, q):
    return tuple(float(c) for c in geometry.quat_mul(p, q))


_qrot = geometry.quat_rotate


_HALF_THICK = 0.1


def room_walls(rolling: bool) -> list[tuple[tuple, tuple]]:
    """Poses (centre, quat) of the four room boxes, template indices 1..4 (box local x
    is the thickness axis): +x vertical wall; +y overhang leaning 45 deg into the room
    (its face looks down: upper-part hits); -x ramp leaning 45 deg out (its face looks
    up: lower-part hits); -y vertical wall.  Rolling: vertical walls at +-x only."""
    c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)
    r2 = math.sqrt(0.5)
    yaw90 = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    if rolling:
        return [((ROOM_ROLL + _HALF_THICK, 0.0, 2.0), (1.0, 0, 0, 0)), ((0.0, FAR, 0.0), yaw90),
                ((-ROOM_ROLL - _HALF_THICK, 0.0, 2.0), (1.0, 0, 0, 0)), ((0.0, -FAR, 0.0), yaw90)]
    # the tilted faces cross the room's edge (|x|, |y| = ROOM) at the flight height 1.6 m
    h = 1.6
    over_n = np.array([0.0, -r2, -r2])
    ramp_n = np.array([r2, 0.0, r2])
    over_c = tuple(np.array([0.0, ROOM, h]) - _HALF_THICK * over_n)
    ramp_c = tuple(np.array([-ROOM, 0.0, h]) - _HALF_THICK * ramp_n)
    return [((ROOM + _HALF_THICK, 0.0, 2.0), (1.0, 0, 0, 0)),
            (over_c, _qmul((c, s, 0.0, 0.0), yaw90)),
            (ramp_c, (c, 0.0, -s, 0.0)),
            ((0.0, -ROOM - _HALF_THICK, 2.0), yaw90)]


def _inner_face(centre, quat):
    """(unit normal into the room, a point of the inner face) of a room box."""
    a = _qrot(quat, (1.0, 0.0, 0.0))
    n = a if np.dot(a, -np.asarray(centre)) > 0 else -a
    return n, np.asarray(centre) + _HALF_THICK * n


# part -> (approach direction (world), yaw during the approach, room wall index)
_SCHEDULE_PARTS = {
    "front": ((1.0, 0.0, 0.0), 0.0, 0),
    "front-left": ((1.0, 0.0, 0.0), -math.pi / 4, 0),
    "upper": ((0.0, 1.0, 0.0), math.pi / 2, 1),
    "lower": ((-1.0, 0.0, 0.0), math.pi, 2),
    "back": ((-1.0, 0.0, 0.0), 0.0, 2),
}


def _sample_schedule(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    """The paper's schedules (SCHEDULES); seeds vary the contact properties and jitter
    the approach start times by +-0.2 s."""
    c = _common(sc, rng, n)
    rolling = sc.family == "table3"
    h = cfg.wheel_radius + 0.002 if rolling else 1.6
    walls = room_walls(rolling)
    for j, (t_hit, part, speed) in enumerate(SCHEDULES[sc.family]):
        d, yaw, wi = _SCHEDULE_PARTS[part]
        d = np.asarray(d)
        nrm, face = _inner_face(*walls[wi])
        x0 = np.array([0.0, 0.0, h])
        dist0 = float(np.dot(nrm, x0 - face))                 # centre-to-face distance at x0
        n_body = _rotz(np.array([-yaw]), (-nrm)[None])[0]      # towards the wall, body frame
        sup = float(_support(cfg, n_body))
        # path covered at speed before contact (rolling: short, Table 3 has hits 2 s apart)
        gap = 0.5 if rolling else (max(0.6, 1.2 * speed) if speed >= 0.5 else 0.25)
        cosang = float(-np.dot(d, nrm))
        lam = (dist0 - sup - gap * cosang) / cosang
        stage = x0 + lam * d
        jitter = rng.uniform(-0.2, 0.2, n)
        c["sched_start"][:, j] = t_hit - gap / speed - 0.8 + jitter
        c["sched_dir"][:, j] = d
        c["sched_speed"][:, j] = speed
        c["sched_yaw"][:, j] = yaw
        c["sched_stage"][:, j] = stage
    K = len(sc.template())
    pos = np.zeros((n, K, 3))
    quat = np.tile(np.array([1.0, 0, 0, 0]), (n, K, 1))
    for i, (p, q) in enumerate(walls):
        pos[:, i + 1] = p
        quat[:, i + 1] = q
    J = len(SCHEDULES[sc.family])
    c["sched_stage"][:, J:] = c["sched_stage"][:, J - 1:J]   # after the last event: stay there
    c["sched_yaw"][:, J:] = c["sched_yaw"][:, J - 1:J]
    c["retreat_speed"] = np.full(n, 0.3 if rolling else 0.5)
    c["t_go"] = np.zeros(n)
    p0 = np.tile(c["sched_stage"][0, 0], (n, 1))
    return EpisodeBatch(obstacle_pos=pos, obstacle_quat=quat, init_pos=p0, init_yaw=c["sched_yaw"][:, 0].copy(),
                        rolling=np.full(n, 1.0 if rolling else 0.0), approach_dir=np.tile([1.0, 0, 0], (n, 1)),
                        approach_speed=np.zeros(n), **c)


_SAMPLERS = {"wall": _sample_wall, "rolling-wall": _sample_rolling, "rolling-box": _sample_rolling,
             "free-flight": _sample_free, "corridor": _sample_corridor, "maze": _sample_maze,
             "table2": _sample_schedule, "table3": _sample_schedule}


def _range(key: str, v: Any, lo: float, hi: float) -> tuple[float, float]:
    if (not isinstance(v, (list, tuple)) or len(v) != 2 or
            not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise ConfigError(f"{key}: expected [min, max], got {v!r}")
    a, b = float(v[0]), float(v[1])
    if not (lo <= a <= b <= hi):
        raise ConfigError(f"{key}: expected {lo} <= min <= max <= {hi}, got {v!r}")
    return (a, b)


_KEYS = {
    "family": None, "duration": None, "speed": (0.05, 5.0), "incidence_deg": (0.0, 85.0), "parts": None,
    "friction": (0.0, 2.0), "timeconst": (0.002, 0.1), "dampratio": (0.1, 5.0), "box_height": None,
    "corridor_width": None, "direction": None,
}


def scenario_from_dict(d: dict[str, Any], source: str = "<dict>") -> Scenario:
    unknown = sorted(set(d) - set(_KEYS))
    if unknown:
        raise ConfigError(f"scenario.{unknown[0]}: unknown key in {source}; expected one of {sorted(_KEYS)}")
    fam = d.get("family", "wall")
    if fam not in FAMILIES:
        raise ConfigError(f"scenario.family: unknown scenario {fam!r}; expected one of {', '.join(FAMILIES)}")
    kw: dict[str, Any] = {"family": fam}
    for k, bounds in _KEYS.items():
        if k == "family" or k not in d:
            continue
        v = d[k]
        if bounds is not None:
            kw[k] = _range(f"scenario.{k}", v, *bounds)
        elif k == "parts":
            if not isinstance(v, list) or not v or any(p not in PARTS for p in v):
                raise ConfigError(f"scenario.parts: expected a non-empty list drawn from {PARTS}, got {v!r}")
            kw[k] = tuple(v)
        elif k == "direction":
            if not isinstance(v, list) or not v or any(p not in ("forward", "backward") for p in v):
                raise ConfigError(f"scenario.direction: expected a non-empty list of 'forward'/'backward', got {v!r}")
            kw[k] = tuple(v)
        elif k == "duration":
            if not isinstance(v, (int, float)) or not (0.5 <= v <= 600):
                raise ConfigError(f"scenario.duration: expected 0.5 <= seconds <= 600, got {v!r}")
            kw[k] = float(v)
        elif k == "box_height":
            if not isinstance(v, (int, float)) or not (0.01 <= v < 0.25):
                raise ConfigError(f"scenario.box_height: expected 0.01 <= m < 0.25 (below the wheel axle), got {v!r}")
            kw[k] = float(v)
        elif k == "corridor_width":
            if not isinstance(v, (int, float)) or not (1.0 <= v <= 20):
                raise ConfigError(f"scenario.corridor_width: expected 1 <= m <= 20 (wider than the vehicle), got {v!r}")
            kw[k] = float(v)
    return Scenario(**kw)


def get_scenario(name_or_file: str | None) -> Scenario:
    """A family name (``wall``, ``free-flight``, ...) or a TOML file with a [scenario] table."""
    return load_scenario(name_or_file)[0]


def load_scenario(name_or_file: str | None) -> tuple[Scenario, dict]:
    """(Scenario, the file's ``[sensors]`` table or {}) from a family name or a TOML file.
    A file may hold only the tables ``scenario`` and ``sensors``."""
    if name_or_file is None:
        return Scenario("wall"), {}
    if name_or_file in FAMILIES:
        return Scenario(name_or_file), {}
    p = Path(name_or_file)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"--scenario: no such file {name_or_file!r}")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"--scenario: {p} is not valid TOML ({e})") from None
        if "scenario" not in data or not isinstance(data["scenario"], dict):
            raise ConfigError(f"scenario: {p} has no [scenario] table")
        extra = sorted(set(data) - {"scenario", "sensors"})
        if extra:
            raise ConfigError(f"{extra[0]}: unknown table in {p}; expected [scenario] and optionally [sensors]")
        sensors = data.get("sensors", {})
        if not isinstance(sensors, dict):
            raise ConfigError(f"sensors: expected a table in {p}")
        return scenario_from_dict(data["scenario"], source=str(p)), sensors
    raise ConfigError(f"--scenario: unknown scenario {name_or_file!r}; expected one of {', '.join(FAMILIES)} or a .toml file")
