"""The reactive planner (paper §3.2): (16), (17), touchdowns, rolling manoeuvre —
against hand-computed cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.errors import ConfigError
from cio_jax.navigation import (
    CLIMB, CRUISE, DESCEND, Estimates, Events, PlannerConfig, cone_project, make_planner, planner_params, reflect,
)

TOL = 1e-12


def test_reflection_16_hand_cases():
    # head-on: straight back; 45 deg onto a wall with normal +y... and a non-unit N
    np.testing.assert_allclose(reflect(jnp.array([1.0, 0, 0]), jnp.array([-1.0, 0, 0])), [-1, 0, 0], atol=TOL)
    v = jnp.array([1.0, -1.0, 0.0])
    np.testing.assert_allclose(reflect(v, jnp.array([0.0, 1.0, 0.0])), [1, 1, 0], atol=TOL)
    np.testing.assert_allclose(reflect(v, jnp.array([0.0, 3.0, 0.0])), [1, 1, 0], atol=TOL)  # (N.N) denominator
    # floor bounce
    np.testing.assert_allclose(reflect(jnp.array([0.3, 0.0, -0.5]), jnp.array([0.0, 0, 1.0])), [0.3, 0, 0.5], atol=TOL)
    # tangential velocity unchanged, speed preserved
    r = reflect(jnp.array([0.2, -0.7, 0.1]), jnp.array([0.6, 0.8, 0.0]))
    assert abs(float(jnp.linalg.norm(r)) - math.sqrt(0.54)) < 1e-12


def test_cone_projection_17_hand_cases():
    a = math.radians(30)
    f = jnp.array([1.0, 0.0])
    # normal perpendicular to the axis: the cone edge on its side
    np.testing.assert_allclose(cone_project(jnp.array([0.0, -1.0]), f, a), [math.cos(a), -math.sin(a)], atol=TOL)
    np.testing.assert_allclose(cone_project(jnp.array([0.0, 1.0]), f, a), [math.cos(a), math.sin(a)], atol=TOL)
    # inside the cone: the normal itself
    n = jnp.array([math.cos(math.radians(10)), math.sin(math.radians(10))])
    np.testing.assert_allclose(cone_project(n, f, a), n, atol=TOL)
    # axis along +y, normal at 225 deg = 135 deg counter-clockwise from the axis -> the +30 deg edge (towards -x)
    n = jnp.array([-1.0, -1.0]) / math.sqrt(2)
    np.testing.assert_allclose(cone_project(n, jnp.array([0.0, 1.0]), a), [-math.sin(a), math.cos(a)], atol=TOL)


def _run(step, s, params, times, onsets=None, normals=None, yaw=None):
    out = []
    for k, t in enumerate(times):
        on = bool(onsets[k]) if onsets is not None else False
        n = normals[k] if normals is not None else np.zeros(3)
        est = Estimates(jnp.asarray(t), jnp.zeros(3), jnp.asarray(0.0 if yaw is None else yaw[k]))
        s, ref = step(s, est, Events(jnp.asarray(on), jnp.asarray(n, float)), params)
        out.append((s, ref))
    return out


def test_touchdown_every_2s_and_floor_bounce():
    p = planner_params(touchdown_period=2.0, climb_time=0.8)
    init, step = make_planner()
    step = jax.jit(step)
    s = init(jnp.array([1.0, 0.0]), 0.0, 1.0, p)
    dt = 0.01
    times = np.arange(0, 10.0, dt)
    # the floor is touched 0.9 s after every descent starts
    res, cmd_times = [], []
    prev = CRUISE
    onsets = np.zeros(times.size, bool)
    normals = np.zeros((times.size, 3))
    for k, t in enumerate(times):
        est = Estimates(jnp.asarray(t), jnp.zeros(3), jnp.asarray(0.0))
        touch = bool(cmd_times) and abs(t - (cmd_times[-1] + 0.9)) < dt / 2
        s, ref = step(s, est, Events(jnp.asarray(bool(touch)), jnp.array([0.0, 0.0, 1.0])), p)
        vp = int(s.vphase)
        if vp == DESCEND and prev != DESCEND and not touch:
            cmd_times.append(t)
        if touch:
            assert vp == CLIMB and float(ref.velocity[2]) == pytest.approx(0.6), (t, cmd_times)
        if vp == DESCEND:
            assert float(ref.velocity[2]) == pytest.approx(-0.5)
        prev = vp
        res.append(vp)
    np.testing.assert_allclose(cmd_times, [2.0, 4.0, 6.0, 8.0], atol=dt / 2 + 1e-9)
    # after a climb of 0.8 s the planner cruises (vz = 0) until the next touchdown
    k = int(round((2.0 + 0.9 + 0.85) / dt))
    assert res[k] == CRUISE


def test_flying_side_and_front_collisions():
    a = math.radians(25)
    p = planner_params(cone_half_angle_deg=25, goal_dir=(1.0, 1.0), speed=1.0, touchdown_period=1e9)
    init, step = make_planner()
    s = init(jnp.array([1.0, 0.0]), 0.0, 1.0, p)          # first leg: +25 deg (towards +y)
    _, ref = step(s, Estimates(jnp.asarray(0.0), jnp.zeros(3), jnp.asarray(0.0)),
                  Events(jnp.asarray(False), jnp.zeros(3)), p)
    np.testing.assert_allclose(ref.velocity, [math.cos(a), math.sin(a), 0.0], atol=TOL)
    # side wall on the left (normal -y): bounce to the right cone edge, axis unchanged
    s, ref = step(s, Estimates(jnp.asarray(1.0), jnp.zeros(3), jnp.asarray(0.0)),
                  Events(jnp.asarray(True), jnp.array([0.0, -1.0, 0.0])), p)
    np.testing.assert_allclose(ref.velocity, [math.cos(a), -math.sin(a), 0.0], atol=TOL)
    np.testing.assert_allclose(s.forward, [1, 0], atol=TOL)
    assert int(s.n_front) == 0 and int(s.n_walls) == 1
    # a second event within the refractory time is ignored
    s2, ref2 = step(s, Estimates(jnp.asarray(1.1), jnp.zeros(3), jnp.asarray(0.0)),
                    Events(jnp.asarray(True), jnp.array([0.0, 1.0, 0.0])), p)
    np.testing.assert_allclose(ref2.velocity, ref.velocity, atol=TOL)
    # front wall (normal -x): turn 90 deg towards the goal (+y), lean away from the wall
    s, ref = step(s, Estimates(jnp.asarray(3.0), jnp.zeros(3), jnp.asarray(0.0)),
                  Events(jnp.asarray(True), jnp.array([-1.0, 0.0, 0.0])), p)
    np.testing.assert_allclose(s.forward, [0, 1], atol=TOL)
    np.testing.assert_allclose(ref.velocity, [-math.sin(a), math.cos(a), 0.0], atol=TOL)
    assert int(s.n_front) == 1
    # ceiling: descend
    s, ref = step(s, Estimates(jnp.asarray(5.0), jnp.zeros(3), jnp.asarray(0.0)),
                  Events(jnp.asarray(True), jnp.array([0.0, 0.0, -1.0])), p)
    assert int(s.vphase) == DESCEND and float(ref.velocity[2]) < 0


def test_long_event_is_acted_on_again_and_front_turn_stays_on_the_grid():
    """A touchdown event that goes on into the wall ahead (the detector never
    re-triggers while pressed on it): after ``reassert`` s the current normal counts."""
    a = math.radians(25)
    p = planner_params(cone_half_angle_deg=25, goal_dir=(1.0, 1.0), speed=1.0, touchdown_period=1e9, reassert=0.5)
    init, step = make_planner()
    s = init(jnp.array([1.0, 0.0]), 0.0, 1.0, p)
    est = lambda t: Estimates(jnp.asarray(t), jnp.zeros(3), jnp.asarray(0.0))  # noqa: E731
    # onset on the floor at t = 1
    s, ref = step(s, est(1.0), Events(jnp.asarray(True), jnp.array([0.0, 0.0, 1.0]), jnp.asarray(True)), p)
    assert int(s.vphase) == CLIMB and int(s.n_walls) == 0
    # the same event, now pushing on the wall ahead (normal -x, 30 deg off): nothing before 0.5 s ...
    n = jnp.array([-math.cos(math.radians(30)), -math.sin(math.radians(30)), 0.0])
    s, ref = step(s, est(1.4), Events(jnp.asarray(False), n, jnp.asarray(True)), p)
    np.testing.assert_allclose(s.forward, [1, 0], atol=TOL)
    # ... then a front collision: f turns exactly 90 deg (to +y, the goal side), not to the
    # tangent of the 30-deg-off normal
    s, ref = step(s, est(1.5), Events(jnp.asarray(False), n, jnp.asarray(True)), p)
    assert int(s.n_front) == 1
    np.testing.assert_allclose(s.forward, [0, 1], atol=TOL)
    # acting on the same normal again changes nothing
    s2, ref2 = step(s, est(2.0), Events(jnp.asarray(False), n, jnp.asarray(True)), p)
    np.testing.assert_allclose(s2.forward, s.forward, atol=TOL)
    np.testing.assert_allclose(ref2.velocity[:2], ref.velocity[:2], atol=TOL)
    # without the event going on, no re-trigger
    s3, _ = step(s, est(3.0), Events(jnp.asarray(False), n, jnp.asarray(False)), p)
    assert int(s3.n_walls) == int(s.n_walls)


def test_rolling_back_turn_go():
    p = planner_params(roll_speed=0.5, backup_speed=0.3, backup_time=1.0, goal_dir=(0.0, 1.0))
    init, step = make_planner(PlannerConfig("rolling"))
    step = jax.jit(step)
    s = init(jnp.array([1.0, 0.0]), 0.0, 1.0, p)
    est = lambda t, yaw=0.0: Estimates(jnp.asarray(t), jnp.zeros(3), jnp.asarray(yaw))  # noqa: E731
    none = Events(jnp.asarray(False), jnp.zeros(3))
    s, ref = step(s, est(0.0), none, p)
    np.testing.assert_allclose(ref.velocity, [0.5, 0, 0], atol=TOL)
    # oblique wall: normal at 135 deg -> back up, then turn to the reflected heading (16)
    n = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2)  # a 45 deg hit: not "front" with a 30 deg front angle
    p2 = p._replace(front_angle=jnp.asarray(math.radians(30)))
    s, ref = step(s, est(1.0), Events(jnp.asarray(True), jnp.asarray(n)), p2)
    np.testing.assert_allclose(ref.velocity, [-0.3, 0, 0], atol=TOL)      # (i) back up along the old heading
    assert float(s.heading) == pytest.approx(math.pi / 2)                 # reflect((1,0), n) = (0, 1)
    s, ref = step(s, est(2.05), none, p2)                                  # (ii) turning in place
    assert int(s.vphase) == 2 and float(jnp.linalg.norm(ref.velocity)) == 0.0
    assert float(ref.yaw) == pytest.approx(math.pi / 2)
    s, ref = step(s, est(2.5, yaw=math.pi / 2 - 0.01), none, p2)           # (iii) aligned: go
    np.testing.assert_allclose(ref.velocity, [0, 0.5, 0], atol=1e-12)
    # head-on wall while going +y: turn 90 deg (towards goal tie -> left of the heading: -x)
    s, ref = step(s, est(5.0, yaw=math.pi / 2), Events(jnp.asarray(True), jnp.array([0.0, -1.0, 0.0])), p2)
    assert int(s.n_front) == 1
    np.testing.assert_allclose([math.cos(float(s.heading)), math.sin(float(s.heading))], [-1, 0], atol=1e-12)


def test_batched_and_validation():
    p = planner_params()
    init, step = make_planner()
    E = 4
    s = jax.vmap(lambda sd: init(jnp.array([1.0, 0.0]), 0.0, sd, p))(jnp.array([1.0, -1.0, 1.0, -1.0]))
    est = Estimates(jnp.zeros(E), jnp.zeros((E, 3)), jnp.zeros(E))
    ev = Events(jnp.array([True, False, True, False]), jnp.tile(jnp.array([0.0, 1.0, 0.0]), (E, 1)))
    s2, ref = jax.vmap(step, in_axes=(0, 0, 0, None))(s, est, ev, p)
    assert ref.velocity.shape == (E, 3)
    np.testing.assert_allclose(ref.velocity[0], ref.velocity[2])
    with pytest.raises(ConfigError, match="planner.mode"):
        PlannerConfig("hover")
    with pytest.raises(ConfigError, match="cone_half_angle"):
        planner_params(cone_half_angle_deg=95)
