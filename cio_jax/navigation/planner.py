"""The reactive bouncing planner of the paper (§3.2): reflection (16), cone
projection (17), periodic touchdowns, floor/ceiling bounces, and the rolling-mode
back-up / turn / go manoeuvre with the 90° turn on a front collision.

Written as ``make_planner(config) -> (init, step)`` with the pure step::

    step(state: PlannerState, est: Estimates, ev: Events, params: PlannerParams)
        -> (PlannerState, Reference)

branchless (masks, no ``lax.cond``), one episode per call: ``jax.vmap`` it over
episodes.  Nothing is jitted here.

Frames.  The paper computes everything in the body frame.  Here the planner works in
the *heading frame* of the estimate: collision normals come in rotated to the world
by the **estimated** attitude, and the velocity reference goes out in the same frame
to a controller that also uses the estimated attitude.  A yaw error therefore
rotates normals, forward axis and reference together and cancels, which is the point
of the paper's body-frame formulation; a frozen yaw (the flight controller holds
yaw) makes the two identical.

Flying (``PlannerConfig.mode == "flying"``):

* the planner keeps a forward axis f (horizontal unit vector; initially the maze's
  start heading) and a reference direction d;
* a wall collision (|N_h| ≥ ``wall_min``) with estimated normal N: if it is a *front*
  collision (the angle between −N_h and f below ``front_angle``) the forward axis
  turns by ±90°, to the side that points more along ``goal_dir`` (the paper's
  "turn 90 deg and go along the wall"; ties: the wall tangent of the estimated
  normal); then d = the projection of N_h onto the cone
  of half angle ``cone_half_angle`` about f (17): N_h itself when inside the cone,
  else the cone edge nearest to it.  (16), v_pre − 2 (v_pre·N)/(N·N) N, is
  ``reflect``; the flying planner uses (17), as the paper does after showing (16)'s
  weaknesses (it needs an accurate v_pre and is undefined head-on);
* vertical: a touchdown (descent at ``descend_speed``) is commanded every
  ``touchdown_period`` seconds (measured between commands; ``inf`` disables); a floor
  collision (N_z ≥ ``floor_min``) starts a climb at ``climb_speed`` for ``climb_time``
  (the bounce off the ground) — during a descent any ongoing floor contact does
  (``Events.active``), and a descent longer than ``descend_timeout`` climbs anyway —
  and a ceiling collision (N_z ≤ −``floor_min``) starts a descent;
* collisions closer than ``refractory`` seconds to the previous one are ignored (one
  physical impact gives one detector event, but a bounce can re-trigger);
* a detector event that is still on ``reassert`` seconds after the last collision
  acted on counts as a new collision with its current normal: a robot pressed
  against a wall stays in one event and would otherwise never turn (an event that
  began as a touchdown and went on into the wall ahead).  Acting twice on the same
  normal changes nothing (the turn and the projection are idempotent).

Rolling (``mode == "rolling"``): go straight along the reference heading at
``roll_speed``; on a wall collision (i) back up at ``backup_speed`` for
``backup_time``, (ii) turn in place to the heading of the reflected velocity (16)
(on a front collision: to the heading 90° from the current one, towards
``goal_dir``) — the turn ends when the estimated yaw is within ``turn_tolerance`` or
after ``turn_timeout`` — and (iii) go.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.errors import ConfigError

MODES = ("flying", "rolling")

# vertical phases (flying)
CRUISE, DESCEND, CLIMB = 0, 1, 2
# rolling phases
GO, BACK, TURN = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    mode: str = "flying"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"planner.mode: expected one of {MODES}, got {self.mode!r}")


class PlannerParams(NamedTuple):
    """Traced planner parameters (arrays; sweeping one never recompiles)."""

    speed: jnp.ndarray            # cruise speed [m/s]
    cone_half_angle: jnp.ndarray  # [rad] (17)
    front_angle: jnp.ndarray      # [rad] a wall hit within this angle of -f is a front collision
    wall_min: jnp.ndarray         # |N_h| at least this: a wall
    floor_min: jnp.ndarray        # N_z at least this: floor (at most minus: ceiling)
    touchdown_period: jnp.ndarray  # [s] between commanded touchdowns (inf: none)
    descend_speed: jnp.ndarray    # [m/s]
    climb_speed: jnp.ndarray      # [m/s]
    climb_time: jnp.ndarray       # [s]
    descend_timeout: jnp.ndarray  # [s] a descent longer than this climbs (no floor found)
    refractory: jnp.ndarray       # [s]
    goal_dir: jnp.ndarray         # (2,) world horizontal unit vector: breaks front-collision ties
    roll_speed: jnp.ndarray       # [m/s]
    backup_speed: jnp.ndarray     # [m/s]
    backup_time: jnp.ndarray      # [s]
    turn_tolerance: jnp.ndarray   # [rad]
    turn_timeout: jnp.ndarray     # [s]
    reassert: jnp.ndarray         # [s] a detector event that lasts this long is acted on again


def planner_params(*, speed=0.8, cone_half_angle_deg=25.0, front_angle_deg=50.0, wall_min=0.7, floor_min=0.7,
                   touchdown_period=2.0, descend_speed=0.5, climb_speed=0.6, climb_time=0.8, descend_timeout=4.0,
                   refractory=0.3,
                   goal_dir=(1.0, 0.0), roll_speed=0.6, backup_speed=0.3, backup_time=1.0,
                   turn_tolerance_deg=5.0, turn_timeout=4.0, reassert=0.5, dtype=None) -> PlannerParams:
    """Defaults: 0.8 m/s, a 25° cone, a touchdown every 2 s (paper §3.2).

    Args:
        speed: cruise speed [m/s]; the other keywords are the planner's angles [deg],
            speeds [m/s] and times [s] (fields of ``PlannerParams``).
        dtype: the arrays' dtype, or None for JAX's default.

    Returns:
        The ``PlannerParams`` (traced).
    """
    for name, v in (("speed", speed), ("descend_speed", descend_speed), ("climb_speed", climb_speed),
                    ("touchdown_period", touchdown_period), ("roll_speed", roll_speed), ("reassert", reassert)):
        if not (isinstance(v, (int, float)) and v > 0):
            raise ConfigError(f"planner.{name}: expected a number > 0, got {v!r}")
    if not (0.0 < cone_half_angle_deg < 90.0):
        raise ConfigError(f"planner.cone_half_angle_deg: expected 0 < deg < 90, got {cone_half_angle_deg!r}")
    g = jnp.asarray(goal_dir, dtype=float)
    if g.shape != (2,) or not bool(jnp.linalg.norm(g) > 0):
        raise ConfigError(f"planner.goal_dir: expected a non-zero (x, y) vector, got {goal_dir!r}")
    f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))  # noqa: E731
    return PlannerParams(
        speed=f(speed), cone_half_angle=f(math.radians(cone_half_angle_deg)),
        front_angle=f(math.radians(front_angle_deg)), wall_min=f(wall_min), floor_min=f(floor_min),
        touchdown_period=f(touchdown_period), descend_speed=f(descend_speed), climb_speed=f(climb_speed),
        climb_time=f(climb_time), descend_timeout=f(descend_timeout), refractory=f(refractory), goal_dir=f(g / jnp.linalg.norm(g)),
        roll_speed=f(roll_speed), backup_speed=f(backup_speed), backup_time=f(backup_time),
        turn_tolerance=f(math.radians(turn_tolerance_deg)), turn_timeout=f(turn_timeout), reassert=f(reassert))


class PlannerState(NamedTuple):
    forward: jnp.ndarray    # (2,) cone axis f (world horizontal unit)
    direction: jnp.ndarray  # (2,) current horizontal reference direction d
    vphase: jnp.ndarray     # () int: CRUISE / DESCEND / CLIMB (flying); GO / BACK / TURN (rolling)
    t_phase: jnp.ndarray    # () start of the current phase [s]
    t_touch: jnp.ndarray    # () time the last touchdown was commanded [s]
    t_coll: jnp.ndarray     # () time of the last accepted collision [s]
    heading: jnp.ndarray    # () rolling: reference heading [rad]; flying: the yaw to hold
    n_walls: jnp.ndarray    # () accepted wall collisions
    n_front: jnp.ndarray    # () of which front collisions (90° turns)


class Estimates(NamedTuple):
    """What the planner knows (from the estimator under test)."""

    time: jnp.ndarray      # () [s]
    velocity: jnp.ndarray  # (3,) estimated velocity, world (heading) frame [m/s]
    yaw: jnp.ndarray       # () estimated yaw [rad]


class Events(NamedTuple):
    onset: jnp.ndarray     # () bool: a collision was detected at this sample
    normal: jnp.ndarray    # (3,) its normal, world (heading) frame, from the wall into the robot
    active: jnp.ndarray | None = None  # () bool: in a collision now (None: = onset); ends a descent
    #                                   on a floor contact that began earlier (landing on a slope of
    #                                   contact, resting on the floor)


class Reference(NamedTuple):
    velocity: jnp.ndarray  # (3,) velocity reference, world (heading) frame [m/s]
    yaw: jnp.ndarray       # () yaw reference [rad]


# --------------------------------------------------------------------------- geometry

def reflect(v, n):
    """Eq. (16): v − 2 (v·N)/(N·N) N (N need not be unit).

    Args:
        v: (..., d) velocity.
        n: (..., d) surface normal.

    Returns:
        The reflected velocity.
    """
    nn = jnp.sum(n * n, axis=-1, keepdims=True)
    return v - 2.0 * jnp.sum(v * n, axis=-1, keepdims=True) / jnp.where(nn > 0, nn, 1.0) * n


def _rot2(v, ang):
    c, s = jnp.cos(ang), jnp.sin(ang)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def cone_project(n, f, half_angle):
    """Eq. (17) in the horizontal plane: ψ = ∠(f, n) clipped to ±half_angle, and the
    result R(ψ) f — ``n`` itself (normalised) when it lies inside the cone about the
    unit axis ``f``, else the cone edge nearest to it.  Exactly opposite (ψ = π) goes
    to the +half_angle edge: callers turn f first on a front collision.

    Args:
        n: (2,) direction to project.
        f: (2,) unit cone axis.
        half_angle: the cone's half angle [rad].

    Returns:
        (2,) the projected unit direction.
    """
    psi = jnp.arctan2(f[..., 0] * n[..., 1] - f[..., 1] * n[..., 0], jnp.sum(f * n, axis=-1))
    return _rot2(f, jnp.clip(psi, -half_angle, half_angle))


def _unit2(v):
    n = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))
    return v / jnp.where(n > 1e-9, n, 1.0)


def _turn_towards(f, nh, goal):
    """The wall tangent (±90° from the normal) that points more along ``goal``; ties
    (goal along the normal) go to the left of f."""
    t1 = jnp.stack([-nh[1], nh[0]])
    s = jnp.sum(t1 * goal)
    left = jnp.stack([-f[1], f[0]])
    s = jnp.where(jnp.abs(s) > 1e-6, s, jnp.sum(t1 * left))
    return jnp.where(s >= 0, t1, -t1)


def _turn_90(f, nh, goal):
    """The paper's front-collision turn: f rotated by ±90°, to the side that points
    more along ``goal`` (ties: the side of the wall tangent ``_turn_towards``).  On
    the grid of f whatever the error of the estimated normal (a corner hit's normal
    can be 30° off)."""
    cand = jnp.stack([-f[1], f[0]])
    s = jnp.sum(cand * goal)
    s = jnp.where(jnp.abs(s) > 1e-6, s, jnp.sum(cand * _turn_towards(f, nh, goal)))
    return jnp.where(s >= 0, cand, -cand)


def _wrap(a):
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


# --------------------------------------------------------------------------- planner

def make_planner(config: PlannerConfig = PlannerConfig()):
    """``(init, step)`` for a static ``config`` (see the module doc).

    Args:
        config: the planner's static configuration (mode).

    Returns:
        ``(init, step)``: ``init(forward, yaw, side, params) -> PlannerState`` and
        ``step(state, Estimates, Events, params) -> (state, Reference)``.
    """
    if not isinstance(config, PlannerConfig):
        raise ConfigError(f"planner config: expected a PlannerConfig, got {type(config).__name__}")
    rolling = config.mode == "rolling"

    def init(forward, yaw, side, params: PlannerParams, t0=0.0) -> PlannerState:
        """``forward``: (2,) start heading of the maze (world); ``yaw``: the yaw to
        hold (flying) / the start heading (rolling); ``side`` ±1: which cone edge the
        first leg takes (flying)."""
        dtype = params.speed.dtype
        f = _unit2(jnp.asarray(forward, dtype))
        d = _rot2(f, jnp.asarray(side, dtype) * params.cone_half_angle) if not rolling else f
        t0 = jnp.asarray(t0, dtype)
        z = jnp.zeros((), jnp.int32)
        return PlannerState(f, d, z, t0, t0, t0 - 1e3, jnp.asarray(yaw, dtype), z, z)

    def wall_event(s: PlannerState, ev: Events, params: PlannerParams):
        n = ev.normal
        nh_len = jnp.sqrt(jnp.sum(n[:2] ** 2))
        nh = n[:2] / jnp.where(nh_len > 1e-9, nh_len, 1.0)
        fresh = ev.onset & (nh_len >= params.wall_min)
        return fresh, nh

    def step_flying(s: PlannerState, est: Estimates, ev: Events, params: PlannerParams):
        t = est.time
        active = ev.onset if ev.active is None else ev.active
        # an onset, or a detector event still going on ``reassert`` after the last
        # collision acted on (pressed against a wall, the detector never re-triggers)
        ok = (ev.onset | (active & (t - s.t_coll >= params.reassert))) & (t - s.t_coll >= params.refractory)
        fresh, nh = wall_event(s, ev._replace(onset=ok), params)
        front = fresh & (-jnp.sum(nh * s.forward) > jnp.cos(params.front_angle))
        f_new = jnp.where(front, _turn_90(s.forward, nh, params.goal_dir), s.forward)
        d_new = jnp.where(fresh, cone_project(nh, f_new, params.cone_half_angle), s.direction)
        nz = ev.normal[2]
        vp, tp, tt = s.vphase, s.t_phase, s.t_touch
        # a floor contact ends a descent whether or not it just began; a descent that
        # finds no floor within descend_timeout climbs anyway
        landed = (vp == DESCEND) & ((active & (nz >= params.floor_min)) | (t - tp >= params.descend_timeout))
        floor = (ok & (nz >= params.floor_min)) | landed
        ceiling = ok & (nz <= -params.floor_min)
        # vertical state machine
        climb_done = (vp == CLIMB) & (t - tp >= params.climb_time)
        vp = jnp.where(climb_done, CRUISE, vp)
        due = (t - tt >= params.touchdown_period) & (vp != DESCEND)
        vp = jnp.where(due, DESCEND, vp)
        tt = jnp.where(due, t, tt)
        tp = jnp.where(due | climb_done, t, tp)
        vp = jnp.where(floor, CLIMB, jnp.where(ceiling, DESCEND, vp))
        tp = jnp.where(floor | ceiling, t, tp)
        vz = jnp.where(vp == DESCEND, -params.descend_speed, jnp.where(vp == CLIMB, params.climb_speed, 0.0))
        t_coll = jnp.where(ok, t, s.t_coll)
        ns = s._replace(forward=f_new, direction=d_new, vphase=vp.astype(jnp.int32), t_phase=tp, t_touch=tt,
                        t_coll=t_coll, n_walls=s.n_walls + fresh, n_front=s.n_front + front)
        v = jnp.concatenate([params.speed * d_new, vz[None]])
        return ns, Reference(v, s.heading)

    def step_rolling(s: PlannerState, est: Estimates, ev: Events, params: PlannerParams):
        t = est.time
        active = ev.onset if ev.active is None else ev.active
        ok = ((ev.onset | (active & (t - s.t_coll >= params.reassert))) & (t - s.t_coll >= params.refractory)
              & (s.vphase == GO))
        fresh, nh = wall_event(s, ev._replace(onset=ok), params)
        h = jnp.stack([jnp.cos(s.heading), jnp.sin(s.heading)])
        front = fresh & (-jnp.sum(nh * h) > jnp.cos(params.front_angle))
        refl = reflect(h, nh)                                              # (16)
        turn90 = _turn_90(h, nh, params.goal_dir)
        target = jnp.where(front, turn90, refl)
        heading_new = jnp.where(fresh, jnp.arctan2(target[1], target[0]), s.heading)
        vp, tp = s.vphase, s.t_phase
        vp = jnp.where(fresh, BACK, vp)
        tp = jnp.where(fresh, t, tp)
        back_done = (vp == BACK) & (t - tp >= params.backup_time)
        vp = jnp.where(back_done, TURN, vp)
        tp = jnp.where(back_done, t, tp)
        aligned = jnp.abs(_wrap(est.yaw - heading_new)) <= params.turn_tolerance
        turn_done = (vp == TURN) & (aligned | (t - tp >= params.turn_timeout))
        vp = jnp.where(turn_done, GO, vp)
        tp = jnp.where(turn_done, t, tp)
        # backing up: along the old heading (the wheels cannot move sideways)
        old = jnp.stack([jnp.cos(s.heading), jnp.sin(s.heading)])
        back_dir = jnp.where(fresh, h, jnp.where(vp == BACK, s.direction, old))
        v_h = jnp.where(vp == GO, params.roll_speed * jnp.stack([jnp.cos(heading_new), jnp.sin(heading_new)]),
                        jnp.where(vp == BACK, -params.backup_speed * back_dir, jnp.zeros(2, h.dtype)))
        yaw_ref = jnp.where(vp == BACK, jnp.arctan2(back_dir[1], back_dir[0]), heading_new)
        ns = s._replace(direction=jnp.where(vp == BACK, back_dir, jnp.stack([jnp.cos(heading_new), jnp.sin(heading_new)])),
                        vphase=vp.astype(jnp.int32), t_phase=tp, t_coll=jnp.where(ok, t, s.t_coll),
                        heading=heading_new, n_walls=s.n_walls + fresh, n_front=s.n_front + front)
        return ns, Reference(jnp.concatenate([v_h, jnp.zeros(1, h.dtype)]), yaw_ref)

    return init, (step_rolling if rolling else step_flying)
