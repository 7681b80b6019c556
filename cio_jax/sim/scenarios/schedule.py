"""Families ``table2`` and ``table3``: one long flight (100 s) / roll (85 s) in a
walled room with collisions at the times and on the wheel parts of the paper's
Tables 2 and 3 (``SCHEDULES``)."""

from __future__ import annotations

import math

import numpy as np

from cio_jax.model import Box
from cio_jax.sim.scenarios._base import (
    FAR, MISSION_SCHEDULE, ROOM, ROOM_ROLL, SCHEDULES, EpisodeBatch, Family, Scenario, _common, _qmul, _qrot,
    _rotz, _support, floor_plane, register,
)


def template(sc: Scenario):
    return (floor_plane(),) + tuple(Box(f"room{i}", (0.0, 0.0, -FAR), (_HALF_THICK, 2 * ROOM, 3.0)) for i in range(4))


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



register(Family("table2", template, _sample_schedule, MISSION_SCHEDULE, 100.0,
                ("friction", "timeconst", "dampratio", "duration"), "the paper's Table 2 flight"))
register(Family("table3", template, _sample_schedule, MISSION_SCHEDULE, 85.0,
                ("friction", "timeconst", "dampratio", "duration"), "the paper's Table 3 roll"))
