"""robot_localization's *node* mode (``EkfConfig(node=True)``): what ros_filter.cpp
does around ekf.cpp, checked against an event-driven numpy model of the node written
from its source (callbacks prepare each IMU message with ``getState()`` at arrival;
timer cycles pop the priority queue, predict and correct; ``FilterBase::
processMeasurement`` initialises from the first measurement; ``Ekf::correct`` skips
NaN components and floors variances at 1e-9), and against hand computations."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from cio_jax.cli import main
from cio_jax.ekf import (
    ROS_GRAVITY, EkfConfig, bouncing_log, default_params, make_inputs, node_schedule, params_from_ros_yaml, quat_from_rpy,
    ros_export, ros_yaml, run_batch, run_filter, simulate_bouncing, transition, transition_jacobian, with_node_schedule,
)
from cio_jax.errors import ConfigError
from cio_jax.io import write_log
from cio_jax.pipeline import initial_state
from cio_jax.tuning import data_from_simulation, loss_from_terms, node_data, run_terms

TOL_NODE = 1e-9        # the parity target (position, over the run), float64
TOL_ALG = 1e-12        # one step against a hand computation
ATT, RATE, ACC = slice(3, 6), slice(9, 12), slice(12, 15)
TICK_TOL = 1e-9


# --------------------------------------------------------------------------- the node, as an event model

def _rot(rpy):
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _rot_q(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rpy_q(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                     np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)),
                     np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


_transition = jax.jit(transition)
_jacobian = jax.jit(transition_jacobian)


def node_reference(time, gyro, accel, quat, x0, P0, p, *, use_attitude, frequency=0.0, ptct=False,
                   timeout=0.0, g=ROS_GRAVITY):
    """The node driven by one IMU topic (frame base_link): returns the state after
    each sample's last part is processed (and, at the end of a cycle, after its
    predict_to_current_time prediction)."""
    T = len(time)
    f = frequency or 1.0 / float(np.median(np.diff(time)))
    timeout = timeout or 1.0 / f
    Q = np.asarray(p.Q)
    R = {"pose": np.asarray(p.R_attitude), "twist": np.asarray(p.R_gyro), "accel": np.asarray(p.R_accel)}
    sl = {"pose": ATT, "twist": RATE, "accel": ACC}
    st = {"x": np.array(x0, float), "P": np.array(P0, float), "init": False, "last": None}
    queue, out = [], np.full((T, 15), np.nan)

    def predict(d):
        F = np.asarray(_jacobian(st["x"], d))
        st["P"] = F @ st["P"] @ F.T + d * Q
        st["x"] = np.asarray(_transition(st["x"], d))

    def correct(kind, z):
        idx = np.arange(15)[sl[kind]]
        ok = np.isfinite(z)
        if not ok.any():
            return
        idx, zz = idx[ok], z[ok]
        Rs = R[kind][np.ix_(ok, ok)].copy()
        d = np.abs(np.diag(Rs))
        Rs[np.diag_indices(len(d))] = np.where(d < 1e-9, 1e-9, d)
        H = np.zeros((len(idx), 15))
        H[np.arange(len(idx)), idx] = 1.0
        P = st["P"]
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rs)
        y = zz - st["x"][idx]
        if kind == "pose":
            y = _wrap(y)
        st["x"] = st["x"] + K @ y
        A = np.eye(15) - K @ H
        st["P"] = A @ P @ A.T + K @ Rs @ K.T
        st["x"][ATT] = _wrap(st["x"][ATT])

    def callback(k):
        has_q = bool(np.all(np.isfinite(quat[k])))
        ident = np.eye(3)   # base_link -> imu: the identity, applied as the node applies it
        if use_attitude and has_q:
            queue.append((time[k], k, "pose", _rpy_q(quat[k])))
        queue.append((time[k], k, "twist", ident @ gyro[k]))
        if has_q:
            grav = np.linalg.inv(_rot_q(quat[k])) @ np.array([0.0, 0.0, g])
        else:
            grav = np.linalg.inv(_rot(st["x"][ATT])) @ np.array([0.0, 0.0, g])
        queue.append((time[k], k, "accel", ident @ (accel[k] - grav)))

    def tick(Tj):
        predict_now = ptct
        if queue:
            for (t, k, kind, z) in queue:
                if not st["init"]:
                    st["x"][sl[kind]] = z
                    st["P"][sl[kind], sl[kind]] = R[kind]
                    st["init"] = True
                else:
                    if t - st["last"] > 0:
                        predict(t - st["last"])
                    correct(kind, z)
                st["last"] = t
                out[k] = st["x"]
            last_k = queue[-1][1]
            queue.clear()
        else:
            last_k = None
            if st["init"] and Tj - st["last"] >= timeout - TICK_TOL:
                predict_now = True
        if st["init"] and predict_now and Tj - st["last"] > TICK_TOL:   # a tick at a stamp: the same instant
            predict(Tj - st["last"])
            st["last"] = Tj
        if last_k is not None:
            out[last_k] = st["x"]

    k, j = 0, 0
    while k < T:
        Tj = time[0] + j / f
        while k < T and time[k] <= Tj + TICK_TOL:
            callback(k)
            k += 1
        tick(Tj)
        j += 1
    return out


def _episode(T=120, seed=0, attitude=True):
    d = simulate_bouncing(jax.random.PRNGKey(seed), T, 1)
    e = {k: np.array(d[k][0]) for k in ("time", "gyro", "accel", "attitude", "state")}
    if not attitude:
        e["attitude"] = np.full_like(e["attitude"], np.nan)
    return e


@functools.lru_cache(maxsize=None)
def _jitted(cfg):
    return jax.jit(lambda p, inp, x0, P0: run_filter(cfg, p, inp, x0, P0)[1])


def _run(cfg, e, p, x0=None, P0=None):
    """The filter over one episode ``e``, compiled once per configuration."""
    x0 = e["state"][0] if x0 is None else x0
    P0 = np.eye(15) * 1e-6 if P0 is None else P0
    cfg = dataclasses.replace(cfg, contact="none")
    inp = with_node_schedule(cfg, make_inputs(e["time"], e["gyro"], e["accel"], e["attitude"]))
    return _jitted(cfg)(p, inp, jnp.asarray(x0), jnp.asarray(P0))


# --------------------------------------------------------------------------- against the node model

@pytest.mark.parametrize("frequency,ptct,use_att,attitude", [
    (0.0, False, False, False),    # the IMU rate, in phase: one cycle per message, gravity from the previous posterior
    (30.0, False, False, False),   # the node's default timer: several messages per cycle, gravity up to 4 samples old
    (300.0, True, True, True),     # a timer faster than the IMU: predictions split at each tick; orientation fused
    (150.0, False, False, True),   # sensor_timeout predictions at empty ticks; orientation present, not fused
])
def test_node_mode_matches_the_node_event_model(frequency, ptct, use_att, attitude):
    e = _episode(attitude=attitude)
    # a NaN component in one gyro and one accelerometer sample; a variance under the floor
    e["gyro"][50, 1] = np.nan
    e["accel"][80, 2] = np.nan
    p = default_params(gyro_std=1e-6, accel_std=0.1)
    cfg = EkfConfig(node=True, use_attitude=use_att, node_frequency=frequency, node_predict_to_current_time=ptct)
    out = _run(cfg, e, p)
    ref = node_reference(e["time"], e["gyro"], e["accel"], e["attitude"], e["state"][0], np.eye(15) * 1e-6, p,
                         use_attitude=use_att, frequency=frequency, ptct=ptct)
    x = np.asarray(out.x)
    assert np.all(np.asarray(out.ok))
    np.testing.assert_allclose(x[:, :3], ref[:, :3], rtol=0, atol=TOL_NODE)
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-8)


def test_gravity_is_removed_with_the_previous_posterior_attitude():
    """At the IMU rate, in phase, sample k's accelerometer loses g·Rᵀe_z of the
    state after cycle k−1 (``getState()`` in the callback), not of the predicted one."""
    e = _episode(T=3, attitude=False)
    x0 = e["state"][0].copy()
    x0[3:5] = (0.2, -0.1)
    x0[9:12] = (0.5, -0.4, 0.3)      # rates that move the attitude between samples
    p = default_params()
    cfg = EkfConfig(node=True, contact="none")
    out = _run(cfg, e, p, x0=x0, P0=np.eye(15) * 1e-4)
    x_prev, P_prev = np.asarray(out.x[0]), np.asarray(out.P[0])
    dt = e["time"][1] - e["time"][0]
    # by hand: predict, gyro update, accelerometer update with the previous posterior's attitude
    F = np.asarray(transition_jacobian(jnp.asarray(x_prev), dt))
    P = F @ P_prev @ F.T + dt * np.asarray(p.Q)
    x = np.asarray(transition(jnp.asarray(x_prev), dt))
    for sl_, z, Rm in ((RATE, e["gyro"][1], np.asarray(p.R_gyro)),
                       (ACC, e["accel"][1] - np.linalg.inv(_rot(x_prev[ATT])) @ [0, 0, ROS_GRAVITY],
                        np.asarray(p.R_accel))):
        H = np.zeros((3, 15))
        H[:, sl_] = np.eye(3)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm)
        x = x + K @ (z - x[sl_])
        P = (np.eye(15) - K @ H) @ P @ (np.eye(15) - K @ H).T + K @ Rm @ K.T
    np.testing.assert_allclose(np.asarray(out.x[1]), x, rtol=0, atol=TOL_ALG)
    np.testing.assert_allclose(np.asarray(out.P[1]), P, rtol=0, atol=TOL_ALG)
    # the attitude after this sample's prediction would give another acceleration state
    x_pred_att = np.asarray(transition(jnp.asarray(x_prev), dt))[ATT]
    a_prev = e["accel"][1] - np.linalg.inv(_rot(x_prev[ATT])) @ [0, 0, ROS_GRAVITY]
    a_pred = e["accel"][1] - np.linalg.inv(_rot(x_pred_att)) @ [0, 0, ROS_GRAVITY]
    assert np.abs(a_prev - a_pred).max() > 1e-3


def _P0_open_acc():
    """P0 with an uninformed acceleration state (the first correction takes ~all of it)."""
    return jnp.diag(jnp.asarray([1e-6] * 12 + [1e2] * 3))


def test_message_quaternion_removes_gravity_even_when_not_fused():
    """Orientation in the message, not fused (imu0_config roll/pitch/yaw false):
    the node still removes gravity with the quaternion, not with its state."""
    T = 4
    time = np.arange(T) * 0.01
    gyro = np.zeros((T, 3))
    accel = np.tile([0.0, 0.0, ROS_GRAVITY], (T, 1))     # level, at rest
    level = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    x0 = np.zeros(15)
    x0[3] = 0.3                                            # the state believes it is rolled
    p = default_params()
    with_q = EkfConfig(node=True, contact="none")
    inp = make_inputs(time, gyro, accel, level)
    P0 = _P0_open_acc()
    _, out = run_filter(with_q, p, inp, jnp.asarray(x0), P0)
    assert np.abs(np.asarray(out.x[:, ACC])).max() < 1e-12       # gravity removed exactly (quaternion)
    inp_none = make_inputs(time, gyro, accel)                    # orientation_covariance[0] = -1
    _, out_none = run_filter(with_q, p, inp_none, jnp.asarray(x0), P0)
    a_state = accel[0] - np.linalg.inv(_rot(x0[ATT])) @ [0, 0, ROS_GRAVITY]   # (0, g sin r, g (1 - cos r))
    assert np.abs(np.asarray(out_none.x[0, 13])) > 0.5 * abs(a_state[1])


def test_gravity_constant_is_the_nodes_parameter():
    T = 3
    time = np.arange(T) * 0.01
    gyro = np.zeros((T, 3))
    level = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    p = default_params()
    for g in (ROS_GRAVITY, 9.81):
        accel = np.tile([0.0, 0.0, g], (T, 1))
        cfg = EkfConfig(node=True, contact="none", node_gravity=g)
        _, out = run_filter(cfg, p, make_inputs(time, gyro, accel, level), jnp.zeros(15), _P0_open_acc())
        assert np.abs(np.asarray(out.x[:, ACC])).max() < 1e-12
    # the node's default against a 9.81 accelerometer: the 3.35e-3 m/s² vertical bias
    accel = np.tile([0.0, 0.0, 9.81], (T, 1))
    _, out = run_filter(EkfConfig(node=True, contact="none"), p, make_inputs(time, gyro, accel, level),
                        jnp.zeros(15), _P0_open_acc())
    assert ROS_GRAVITY == 9.80665
    assert 0.5 * (9.81 - 9.80665) < float(out.x[-1, 14]) <= 9.81 - 9.80665 + 1e-12
    assert np.abs(np.asarray(out.x[-1, 12:14])).max() < 1e-12


def test_a_nan_component_drops_the_whole_vector():
    """The node's frame transform (a 3×3 product) turns one NaN into three; our
    motion='ros' filter (ekf.cpp fed directly) skips only the component."""
    e = _episode(T=20, attitude=False)
    e["gyro"][5, 0] = np.nan
    e["accel"][7, 1] = np.nan
    p = default_params()
    node = _run(EkfConfig(node=True), e, p)
    plain = _run(EkfConfig(), e, p)
    assert float(node.gyro.dof[5]) == 0 and float(plain.gyro.dof[5]) == 2
    assert float(node.accel.dof[7]) == 0 and float(plain.accel.dof[7]) == 2
    assert float(node.gyro.dof[6]) == 3 and float(node.accel.dof[6]) == 3


def test_variances_below_1e9_are_floored():
    """Ekf::correct: |σ²| below 1e-9 becomes 1e-9 (diagonal only).  The orientation
    is fused so that it, not the gyro, initialises the filter (the first message's
    covariance is copied as sent: checked in the initialisation test)."""
    e = _episode(T=30, attitude=True)
    off = 1e-13
    tiny = default_params()._replace(R_gyro=jnp.asarray([[1e-14, off, 0], [off, -1e-12, 0], [0, 0, 4e-9]]))
    floored = default_params()._replace(R_gyro=jnp.asarray([[1e-9, off, 0], [off, 1e-9, 0], [0, 0, 4e-9]]))
    cfg = EkfConfig(node=True, use_attitude=True)
    a, b = _run(cfg, e, tiny), _run(cfg, e, floored)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.P), np.asarray(b.P))
    plain_a, plain_b = _run(EkfConfig(use_attitude=True), e, tiny), _run(EkfConfig(use_attitude=True), e, floored)
    assert not np.all(np.isfinite(np.asarray(plain_a.x))) or \
        np.abs(np.asarray(plain_a.x) - np.asarray(plain_b.x)).max() > 1e-9


def test_first_message_initialises_state_and_covariance():
    """FilterBase::processMeasurement: the first measurement popped (the angular
    velocity, or the orientation when fused) is copied into x and its covariance
    block into P; the rest of the message then corrects at Δt = 0."""
    e = _episode(T=3, attitude=True)
    x0 = np.zeros(15)
    x0[9:12] = 7.0
    P0 = np.eye(15) * 2e-3
    R_g = np.array([[1e-4, 2e-5, 0.0], [2e-5, 3e-4, 0.0], [0.0, 0.0, 5e-4]])
    p = default_params()._replace(R_gyro=jnp.asarray(R_g))
    out = _run(EkfConfig(node=True), e, p, x0=x0, P0=P0)
    x, P = np.asarray(out.x[0]), np.asarray(out.P[0])
    np.testing.assert_array_equal(x[RATE], e["gyro"][0])
    np.testing.assert_array_equal(P[RATE, RATE], R_g)
    np.testing.assert_array_equal(x[:9], x0[:9])          # position, attitude, velocity: initial_state
    np.testing.assert_array_equal(P[:9, :9], P0[:9, :9])
    assert float(out.gyro.dof[0]) == 0 and float(out.accel.dof[0]) == 3   # the accelerometer corrects
    # orientation fused: it initialises (roll, pitch, yaw and R_attitude); the gyro corrects
    out = _run(EkfConfig(node=True, use_attitude=True), e, p, x0=x0, P0=P0)
    x, P = np.asarray(out.x[0]), np.asarray(out.P[0])
    np.testing.assert_allclose(x[ATT], _rpy_q(e["attitude"][0]), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(P[ATT, ATT], np.asarray(p.R_attitude))
    assert float(out.attitude.dof[0]) == 0 and float(out.gyro.dof[0]) == 3
    # the motion='ros' filter starts from x0, P0
    plain = _run(EkfConfig(), e, p, x0=x0, P0=P0)
    assert np.abs(np.asarray(plain.x[0, RATE]) - e["gyro"][0]).max() > 1.0


def test_timer_schedule_splits_predictions():
    t = np.arange(5) * 0.01
    s = node_schedule(t, 300.0, predict_to_current_time=True)
    np.testing.assert_allclose(s["node_pre"][1:], np.full((4, 2), 0.01 / 3), rtol=0, atol=1e-15)
    np.testing.assert_allclose(s["node_dt"][1:], 0.01 / 3, rtol=0, atol=1e-15)
    assert np.all(s["node_tick"]) and np.all(s["node_post"] == 0)
    # the node's default 30 Hz: 3-4 messages per cycle, one cycle end per group
    s30 = node_schedule(np.arange(12) * 0.01, 30.0)
    assert s30["node_tick"].astype(int).tolist() == [1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 1, 1]
    np.testing.assert_allclose(s30["node_dt"][1:], 0.01, rtol=0, atol=1e-15)
    # at the IMU rate in phase: one cycle per message (the same as node_frequency = 0)
    s100 = node_schedule(t, 100.0)
    assert s100["node_pre"].shape[-1] == 0 and np.all(s100["node_tick"])
    with pytest.raises(ConfigError, match="frequency"):
        node_schedule(t, 0.0)


def test_timer_splitting_equals_sub_predictions_and_the_in_phase_default():
    e = _episode(T=40, attitude=False)
    p = default_params()
    a = _run(EkfConfig(node=True), e, p)
    b = _run(EkfConfig(node=True, node_frequency=100.0), e, p)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), rtol=0, atol=1e-14)
    # 300 Hz with predict_to_current_time: three predictions of dt/3 per sample, the first two at
    # empty ticks (the second's state is what sample 1's callback sees), the third to its stamp
    c = _run(EkfConfig(node=True, node_frequency=300.0, node_predict_to_current_time=True), e, p)
    x, P = np.asarray(c.x[0]), np.asarray(c.P[0])
    for i in range(3):
        F = np.asarray(transition_jacobian(jnp.asarray(x), 0.01 / 3))
        P = F @ P @ F.T + 0.01 / 3 * np.asarray(p.Q)
        x = np.asarray(transition(jnp.asarray(x), 0.01 / 3))
        if i == 1:
            att_tick = x[ATT]
    z_acc = e["accel"][1] - np.linalg.inv(_rot(att_tick)) @ [0, 0, ROS_GRAVITY]
    for sl_, z, Rm in ((RATE, e["gyro"][1], np.asarray(p.R_gyro)), (ACC, z_acc, np.asarray(p.R_accel))):
        H = np.zeros((3, 15))
        H[:, sl_] = np.eye(3)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm)
        x = x + K @ (z - x[sl_])
        P = (np.eye(15) - K @ H) @ P @ (np.eye(15) - K @ H).T + K @ Rm @ K.T
    np.testing.assert_allclose(np.asarray(c.x[1]), x, rtol=0, atol=TOL_ALG)
    assert np.abs(np.asarray(c.x[-1, :3]) - np.asarray(a.x[-1, :3])).max() > 1e-9


def test_node_mode_config_errors_name_the_field():
    for kw, field in (({"motion": "rigid"}, "motion"), ({"bias": True}, "bias"),
                      ({"gravity_coupling": True}, "gravity_coupling"), ({"ground": True}, "ground")):
        with pytest.raises(ConfigError, match=f"EkfConfig.{field}"):
            run_filter(EkfConfig(node=True, **kw), default_params(), make_inputs(np.arange(2) * 0.01,
                       np.zeros((2, 3)), np.zeros((2, 3))), jnp.zeros(15), jnp.eye(15))
    with pytest.raises(ConfigError, match="EkfConfig.node_frequency"):
        run_filter(EkfConfig(node=True, node_frequency=-1.0), default_params(),
                   make_inputs(np.arange(2) * 0.01, np.zeros((2, 3)), np.zeros((2, 3))), jnp.zeros(15), jnp.eye(15))
    # under jit without the schedule: a clear error, not a silent default
    cfg = EkfConfig(node=True, node_frequency=50.0)
    inp = make_inputs(np.arange(3) * 0.01, np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="with_node_schedule"):
        jax.jit(lambda i: run_filter(cfg, default_params(), i, jnp.zeros(15), jnp.eye(15))[0].x)(inp)
    assert with_node_schedule(cfg, inp).node_dt.shape == (3,)


# --------------------------------------------------------------------------- the YAML export

_NODE_KEYS = ("imu0", "frequency", "sensor_timeout", "predict_to_current_time", "two_d_mode", "gravitational_acceleration",
              "imu0_config", "imu0_remove_gravitational_acceleration", "imu0_relative", "imu0_differential",
              "dynamic_process_noise_covariance", "use_control", "smooth_lagged_data", "process_noise_covariance",
              "initial_estimate_covariance", "initial_state")


@pytest.mark.parametrize("layout", ["ros2", "ros1"])
def test_yaml_writes_every_node_parameter_and_round_trips(layout):
    p = default_params(gate=4.0)
    cfg = EkfConfig(node=True, contact="none", use_attitude=True, node_frequency=200.0, node_sensor_timeout=0.02,
                    node_predict_to_current_time=True, node_gravity=9.8)
    x0 = np.arange(15) * 0.1
    ex = ros_export(p, np.eye(15) * 1e-6, config=cfg, layout=layout, x0=x0, orientation_in_messages=True)
    doc = yaml.safe_load(ex.text)
    node = doc["ekf_filter_node"]["ros__parameters"] if layout == "ros2" else doc
    for k in _NODE_KEYS:
        assert k in node, k
    assert node["gravitational_acceleration"] == 9.8 and node["frequency"] == 200.0
    assert node["sensor_timeout"] == 0.02 and node["predict_to_current_time"] is True
    assert node["imu0_config"] == [False] * 3 + [True] * 3 + [False] * 3 + [True] * 6
    assert ("ROS 2" if layout == "ros2" else "ROS 1") in ex.settings["target"]
    p2, P02, cfg2, x02 = params_from_ros_yaml(ex.text, config=True)
    assert cfg2 == cfg
    np.testing.assert_array_equal(np.asarray(p2.Q), np.asarray(p.Q))
    np.testing.assert_array_equal(x02, x0)
    # the in-phase default writes the IMU rate and 1/rate, and reads back as the same filter
    cfg0 = EkfConfig(node=True, contact="none")
    text = ros_yaml(p, np.eye(15) * 1e-6, config=cfg0, frequency=100.0, layout=layout)
    _, _, cfg_back, _ = params_from_ros_yaml(text, config=True)
    assert cfg_back.node_frequency == 100.0 and cfg_back.node_sensor_timeout == 0.01
    assert cfg_back.node_gravity == ROS_GRAVITY
    # the old three-item form is unchanged
    assert len(params_from_ros_yaml(text)) == 3


def test_yaml_round_trip_gives_the_same_node_estimate():
    e = _episode(T=60, attitude=False)
    p = default_params()
    cfg = EkfConfig(node=True, contact="none")
    text = ros_yaml(p, np.eye(15) * 1e-6, config=cfg, frequency=100.0, x0=e["state"][0])
    p2, P02, cfg2, x02 = params_from_ros_yaml(text, config=True)
    a = _run(cfg, e, p)
    b = _run(cfg2, e, p2, x0=x02, P0=np.asarray(P02))
    np.testing.assert_allclose(np.asarray(b.x[:, :3]), np.asarray(a.x[:, :3]), rtol=0, atol=1e-12)


def test_export_warns_where_the_node_cannot_reproduce_the_filter():
    p = default_params(gyro_limit=30.0)
    ex = ros_export(p, None, config=EkfConfig(use_attitude=False, contact="normal"), orientation_in_messages=True)
    w = " ".join(ex.warnings)
    assert "orientation_covariance[0] = -1" in w and "use_attitude=False" in w
    assert "node=False" in w and "collision" in w and "saturat" in w and "initial_state" in w
    for line in ex.warnings:
        assert f"# WARNING: {line}" in ex.text
    # the node mode tuned with orientation in the messages: reproducible, stated as a requirement
    ex = ros_export(default_params(), None, config=EkfConfig(node=True, contact="none"),
                    orientation_in_messages=True, x0=np.zeros(15))
    assert ex.warnings == ()
    assert "orientation_covariance[0] != -1" in ex.text
    # an old YAML without gravitational_acceleration is the node's default
    with pytest.raises(Exception, match="imu0_remove_gravitational_acceleration"):
        params_from_ros_yaml("process_noise_covariance: " + str([0.0] * 225), config=True)


# --------------------------------------------------------------------------- cio tune --out / cio evaluate --params

def test_cli_tune_exports_the_node_and_evaluate_scores_it(tmp_path, capsys):
    """`cio tune --out x.yaml` tunes the node mode and writes its parameters; `cio
    evaluate --params x.json` scores that node: its IMU-only column equals the node
    configured by the YAML (read back independently), on the same log."""
    import json

    log = bouncing_log(jax.random.PRNGKey(5), 3, 150, modes=("flying",), with_attitude=True)
    path = tmp_path / "log.h5"
    write_log(path, log)
    out = tmp_path / "tuned.yaml"
    assert main(["tune", str(path), "--steps", "2", "--eval-every", "1", "--segment", "50", "--quiet",
                 "--loss", "nll", "--out", str(out), "--layout", "ros1"]) == 0
    err = capsys.readouterr().err
    assert "initial_state" in err                    # the export's warnings reach stderr
    text = out.read_text()
    doc = yaml.safe_load(text)
    for k in _NODE_KEYS[:-1]:
        assert k in doc, k
    assert doc["gravitational_acceleration"] == ROS_GRAVITY and doc["frequency"] == 100.0
    prov = json.loads((tmp_path / "tuned.json").read_text())
    assert prov["config"]["node"] is True and prov["config"]["contact"] == "none"
    assert prov["export"]["ros"] == "ROS 1" and "noetic" in prov["export"]["target"]
    assert prov["export"]["orientation_in_messages"] is True
    assert main(["evaluate", str(path), "--params", str(tmp_path / "tuned.json"), "--events", "truth",
                 "--json", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["node_parity"] is True and m["motion"] == "ros"
    # the node the YAML configures, driven independently
    p2, P02, cfg2, _ = params_from_ros_yaml(text, config=True)
    tr = log.truth
    inp = make_inputs(log.time, log.gyro, log.accel, log.valid_data("attitude"))
    x0, _ = initial_state(tr.position[:, 0], tr.quat[:, 0], tr.velocity[:, 0], log.gyro[:, 0], log.accel[:, 0])
    P0 = jnp.broadcast_to(P02, (log.n_episodes, 15, 15))
    x = np.asarray(run_batch(cfg2, p2, inp, x0, P0).x)
    ev = x[..., 6:9] - np.asarray(tr.velocity)
    rmse = float(np.sqrt(np.mean(np.sum(ev ** 2, -1))))
    assert m["vel_rmse_imu"] == pytest.approx(rmse, rel=1e-9, abs=1e-12)


def test_node_mode_gradients_are_finite_through_the_tuning_scan():
    d = simulate_bouncing(jax.random.PRNGKey(2), 30, 2)
    d = {k: np.asarray(v) for k, v in d.items()}
    d["attitude"] = np.full_like(d["attitude"], np.nan)
    cfg = EkfConfig(node=True, contact="none", node_frequency=30.0)
    data = node_data(cfg, data_from_simulation(d, P0=np.eye(15) * 1e-4, with_attitude=False))
    assert data.inputs.node_tick is not None
    p = default_params()

    def loss(logv):
        q = p._replace(R_accel=jnp.diag(jnp.exp(logv[:3])), R_gyro=jnp.diag(jnp.exp(logv[3:])))
        return loss_from_terms("nll", run_terms(cfg, q, data), 0)

    v = jnp.log(jnp.asarray([1e-2] * 3 + [1e-4] * 3))
    val, g = jax.value_and_grad(loss)(v)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).min() > 0
