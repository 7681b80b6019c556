"""Synthetic sensor signals from the model's own equations (3a-4b, 6).

Not a simulator (``cio_jax.sim`` is, with MuJoCo contacts): a light generator for
observer tests and for studies that need exact, controllable external wrenches.
It integrates ``cio_jax.model.accelerations`` with RK4 (``substeps`` per sensor
sample), applies *prescribed* contact forces on the wheel rims, closes a simple
hover controller on the true state, and samples an IMU at the CoM (specific force,
gyro; optional bias and white noise) and quantized encoders (``counts_per_rev``).

Everything is JAX and vmappable over contacts, keys and parameters.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.geometry import GRAVITY, quat_mul, quat_to_rot
from cio_jax.model import (VehicleParams, accelerations, allocate, hover_speed, input_wrench, system_inertia,
                           wheel_centres, wheel_contact_wrench)
from cio_jax.observers._filters import safe_unit
from cio_jax.observers._run import EstimatorInputs
from cio_jax.sensors import interval_mean_imu


class Contacts(NamedTuple):
    """C prescribed contacts.  Each pushes with per-wheel forces ``force`` (C, 2, 3)
    (body frame, at the plateau) applied at ``point`` (C, 2, 3) (body frame, from the
    CoM; on the rim for a physical contact), from ``onset`` for ``duration`` seconds,
    with raised-cosine edges of ``ramp`` seconds (0: a step).  ``normal`` (C, 3) is
    the truth normal (obstacle towards the vehicle)."""

    onset: jnp.ndarray
    duration: jnp.ndarray
    ramp: jnp.ndarray
    force: jnp.ndarray
    point: jnp.ndarray
    normal: jnp.ndarray


def make_contacts(onset, duration, force, point, ramp=0.0, normal=None) -> Contacts:
    """``Contacts`` from arrays, broadcast to C contacts.

    Args:
        onset: (C,) start times [s].
        duration: (C,) durations [s].
        force: per-wheel plateau forces (C, 2, 3), body frame [N].
        point: application points (C, 2, 3), body frame from the CoM [m].
        ramp: raised-cosine edge length [s] (0: a step).
        normal: (C, 3) truth normals (default the direction of the total force).

    Returns:
        ``Contacts``.
    """
    onset = jnp.atleast_1d(jnp.asarray(onset, dtype=float))
    c = onset.shape[0]
    f = jnp.broadcast_to(jnp.asarray(force, dtype=float), (c, 2, 3))
    p = jnp.broadcast_to(jnp.asarray(point, dtype=float), (c, 2, 3))
    n = safe_unit(jnp.sum(f, axis=1)) if normal is None else jnp.broadcast_to(jnp.asarray(normal, dtype=float), (c, 3))
    dur = jnp.broadcast_to(jnp.asarray(duration, dtype=float), (c,))
    rmp = jnp.broadcast_to(jnp.asarray(ramp, dtype=float), (c,))
    return Contacts(onset, dur, rmp, f, p, n)


def rim_point(vehicle: VehicleParams, wheel: int, angle):
    """Body-frame point on a wheel's rim.

    Args:
        vehicle: the vehicle.
        wheel: 0 (left) or 1 (right).
        angle: from +x towards +z [rad].

    Returns:
        The point (3,) from the CoM.
    """
    c = wheel_centres(vehicle)[wheel]
    r = vehicle.wheel_radius
    return c + jnp.stack([r * jnp.cos(angle), jnp.zeros_like(angle), r * jnp.sin(angle)])


def contact_amplitude(t, contacts: Contacts):
    """Each contact's amplitude at time ``t``: raised-cosine edges, plateau, zero outside.

    Args:
        t: time [s].
        contacts: ``Contacts``.

    Returns:
        (C,) in [0, 1].
    """
    x = t - contacts.onset
    rmp = contacts.ramp
    safe = jnp.where(rmp > 0, rmp, 1.0)
    up = jnp.where(rmp > 0, jnp.clip(x / safe, 0.0, 1.0), (x >= 0).astype(x.dtype))
    down = jnp.where(rmp > 0, jnp.clip((contacts.duration - x) / safe, 0.0, 1.0), (x < contacts.duration).astype(x.dtype))
    s = jnp.minimum(up, down)
    return 0.5 - 0.5 * jnp.cos(jnp.pi * s)


class ContactTruth(NamedTuple):
    """The true external wrench of the contacts at one instant (body frame)."""
    force: jnp.ndarray         # (3,) total external force, body
    moment: jnp.ndarray        # (3,) about the CoM
    wheel_torque: jnp.ndarray  # (2,) about each axle (4b)
    wheel_force: jnp.ndarray   # (2, 3)
    in_collision: jnp.ndarray  # ()
    normal: jnp.ndarray        # (3,)


def contact_truth(vehicle: VehicleParams, t, contacts: Contacts) -> ContactTruth:
    """The true wrench of the contacts at time ``t``.

    Args:
        vehicle: the vehicle.
        t: time [s].
        contacts: ``Contacts``.

    Returns:
        ``ContactTruth``.
    """
    amp = contact_amplitude(t, contacts)
    fw = amp[:, None, None] * contacts.force                       # (C, 2, 3)
    # vmap: the model's wheel_contact_wrench broadcasts (2, 3) centres against (..., 2, 3)
    # points, which rank_promotion='raise' rejects for extra leading axes.
    w = jax.vmap(lambda f, p: wheel_contact_wrench(vehicle, f, p))(fw, contacts.point)
    active = amp > 0
    normal = safe_unit(jnp.sum(jnp.where(active[:, None], contacts.normal, 0.0), axis=0))
    return ContactTruth(jnp.sum(w.force, 0), jnp.sum(w.moment, 0), jnp.sum(w.wheel_torque, 0),
                        jnp.sum(fw, 0), jnp.any(active), normal)


class SensorNoise(NamedTuple):
    """IMU noise of the synthetic episodes: white standard deviations and constant biases."""
    accel_std: jnp.ndarray = 0.0    # white, per sample [m/s^2]
    gyro_std: jnp.ndarray = 0.0     # [rad/s]
    accel_bias: jnp.ndarray = 0.0   # (3,) or scalar [m/s^2]
    gyro_bias: jnp.ndarray = 0.0    # [rad/s]


class FlyingState(NamedTuple):
    """The synthetic flying vehicle's state: position, attitude, body velocity and rates, wheels, rotors."""
    pos: jnp.ndarray
    quat: jnp.ndarray
    vel: jnp.ndarray    # body
    gyro: jnp.ndarray
    theta: jnp.ndarray  # (2,) wheel angle relative to the body
    omega: jnp.ndarray  # (2,) wheel rate relative to the body
    rotor: jnp.ndarray | None = None  # (n_rotors,) rotor speeds [rev/s] (first-order motor lag)


def _derivs(vp, x: FlyingState, n_cmd, t, contacts, wheel_torque_ext):
    n = x.rotor
    f_in, m_in = input_wrench(vp, n)
    ct = contact_truth(vp, t, contacts)
    acc = accelerations(vp, x.quat, x.vel, x.gyro, x.omega, f_in, m_in, ct.force, ct.moment,
                        ct.wheel_torque + wheel_torque_ext)
    R = quat_to_rot(x.quat)
    ndot = (n_cmd - n) / vp.motor_time_constant
    return FlyingState(R @ x.vel, 0.5 * quat_mul(x.quat, jnp.concatenate([jnp.zeros_like(x.gyro[:1]), x.gyro])), acc.linear, acc.angular, x.omega, acc.wheel,
                       ndot), acc


def _rk4(vp, x, n, t, h, contacts, wt):
    add = lambda a, b, s: jax.tree_util.tree_map(lambda u, v: u + s * v, a, b)
    k1, _ = _derivs(vp, x, n, t, contacts, wt)
    k2, _ = _derivs(vp, add(x, k1, h / 2), n, t + h / 2, contacts, wt)
    k3, _ = _derivs(vp, add(x, k2, h / 2), n, t + h / 2, contacts, wt)
    k4, _ = _derivs(vp, add(x, k3, h), n, t + h, contacts, wt)
    y = jax.tree_util.tree_map(lambda a, b, c, d, e: a + h / 6 * (b + 2 * c + 2 * d + e), x, k1, k2, k3, k4)
    return y._replace(quat=y.quat / jnp.linalg.norm(y.quat))


def hover_control(vp: VehicleParams, x: FlyingState, pos_ref):
    """Rotor speeds of a simple position/attitude PD about hover (truth feedback).

    Args:
        vp: the vehicle.
        x: the ``FlyingState``.
        pos_ref: the position to hold (3,) [m].

    Returns:
        Rotor speeds (n_rotors,) [rev/s].
    """
    R = quat_to_rot(x.quat)
    v_w = R @ x.vel
    kp = jnp.array([1.0, 1.0, 4.0], dtype=x.vel.dtype)
    kv = jnp.array([2.0, 2.0, 4.0], dtype=x.vel.dtype)
    g = jnp.array([0.0, 0.0, GRAVITY], dtype=x.vel.dtype)
    f_w = vp.total_mass * (g - kp * (x.pos - pos_ref) - kv * v_w)
    zb = R[:, 2]
    zd = safe_unit(f_w)
    e_b = R.T @ jnp.cross(zb, zd)
    isys = jnp.diagonal(system_inertia(vp))
    m = isys * (40.0 * e_b - 12.0 * x.gyro)
    w4 = jnp.concatenate([jnp.dot(f_w, zb)[None], m])
    return allocate(vp, w4).speed


def simulate_flying(vehicle: VehicleParams, contacts: Contacts, n_steps: int, dt=0.01, *, substeps: int = 5,
                    control: bool = True, noise: SensorNoise = SensorNoise(), key=None,
                    counts_per_rev=4096, wheel_torque_ext=None, x0: FlyingState | None = None,
                    sampling: str = "point"):
    """One flying episode of ``n_steps`` sensor samples (static).

    The controller's command is held over each sample interval; the rotors follow it
    with the vehicle's first-order motor lag, so rotor speeds (logged at the samples)
    and the input wrench are continuous in time, as on the real vehicle.

    Args:
        vehicle: the vehicle.
        contacts: ``Contacts``.
        n_steps: samples (static).
        dt: sample time [s].
        substeps: RK4 steps per sample.
        control: hover controller on (False: the rotors hold the hover speed).
        noise: ``SensorNoise``.
        key: PRNG key of the noise.
        counts_per_rev: encoder resolution.
        wheel_torque_ext: an extra constant torque (2,) on each wheel (e.g. a motor),
            not a contact.
        x0: the initial ``FlyingState`` (default at rest, hovering).
        sampling: the IMU reports the instantaneous value at each sample (``"point"``,
            the default here: observer tests compare with the contact truth at the same
            instants) or its mean over the sample interval (``"integrate"``, the default
            of the simulator's sensor suite; ``cio_jax.sensors.interval_mean_imu``).

    Returns:
        ``(inputs, truth)``: ``EstimatorInputs`` with leading axis T (add an episode
        axis with ``[None]``) and ``ContactTruth`` (T, ...).
    """
    vp = vehicle
    dtype = jnp.asarray(vp.total_mass).dtype
    dt = jnp.asarray(dt, dtype)
    if key is None:
        key = jax.random.PRNGKey(0)
    wt = jnp.zeros(2, dtype) if wheel_torque_ext is None else jnp.asarray(wheel_torque_ext, dtype)
    n_hover = jnp.full(vp.rotor_pos.shape[:1], hover_speed(vp), dtype)
    if x0 is None:
        x0 = FlyingState(jnp.zeros(3, dtype), jnp.array([1.0, 0, 0, 0], dtype), jnp.zeros(3, dtype),
                         jnp.zeros(3, dtype), jnp.zeros(2, dtype), jnp.zeros(2, dtype))
    if x0.rotor is None:
        x0 = x0._replace(rotor=n_hover)
    pos_ref = x0.pos
    cpr = jnp.asarray(counts_per_rev, dtype)
    abias = jnp.broadcast_to(jnp.asarray(noise.accel_bias, dtype), (3,))
    gbias = jnp.broadcast_to(jnp.asarray(noise.gyro_bias, dtype), (3,))

    def sample_step(x, inp):
        k, kk = inp
        t = k * dt
        n = hover_control(vp, x, pos_ref) if control else n_hover
        _, acc = _derivs(vp, x, n, t, contacts, wt)
        n_now = x.rotor
        ka, kg = jax.random.split(kk)
        na = abias + noise.accel_std * jax.random.normal(ka, (3,), dtype)
        ng = gbias + noise.gyro_std * jax.random.normal(kg, (3,), dtype)
        counts = jnp.round(x.theta * cpr / (2 * math.pi)).astype(jnp.int32)
        truth = contact_truth(vp, t, contacts)
        h = dt / substeps
        kin = (acc.specific_force, x.gyro, x.quat, quat_to_rot(x.quat) @ x.vel)

        def sub(j, y):
            return _rk4(vp, y, n, t + j * h, h, contacts, wt)

        x = jax.lax.fori_loop(0, substeps, sub, x)
        return x, (kin, na, ng, counts, n_now, truth, t)

    keys = jax.random.split(key, n_steps)
    _, (kin, na, ng, counts, n, truth, t) = jax.lax.scan(sample_step, x0, (jnp.arange(n_steps, dtype=dtype), keys))
    accel, gyro, quat, vel_w = kin
    if sampling == "integrate":
        a_m, g_m = interval_mean_imu(dt, quat[None], vel_w[None], accel[None], gyro[None])
        accel, gyro = a_m[0], g_m[0]
    elif sampling != "point":
        raise ValueError(f"sampling: expected 'integrate' or 'point', got {sampling!r}")
    accel, gyro = accel + na, gyro + ng
    inputs = EstimatorInputs(accel, gyro, counts, cpr, n, jnp.zeros(n_steps, jnp.int32))
    return inputs, truth


class RollingTruth(NamedTuple):
    """The true collision wrench and rolling state of a synthetic rolling episode."""
    force: jnp.ndarray    # (3,) collision force, body frame
    moment: jnp.ndarray   # (3,) collision moment about the CoM, body
    force_roll: jnp.ndarray  # (3,) what (7a-7c) estimate, rolling frame: (f_cx', f_y' (ground + collision), 0)
    moment_roll: jnp.ndarray  # (3,) (0, 0, M_cz')
    in_collision: jnp.ndarray
    v_x: jnp.ndarray
    gamma_z: jnp.ndarray


def simulate_rolling(vehicle: VehicleParams, contacts: Contacts, n_steps: int, dt=0.01, *, pitch=0.05,
                     rotor_speed=None, v0=0.5, gz0=0.0, substeps: int = 10, counts_per_rev=4096,
                     noise: SensorNoise = SensorNoise(), key=None):
    """Rolling on flat ground without slip (6), body pitched by a constant ``pitch``
    about the axle.  Contacts act at hub height (no wheel torque); their forces are
    given in the *rolling* frame (``contacts.force``).  The passive wheels make the
    ground supply -J Omega_i'/r per wheel, so the motion obeys
    (m_t + 2J/r^2) v_x' = f_in,x' + f_c,x',  (I_z' + 2 J L^2/r^2) gamma_z' = M_in,z' + M_c,z',
    and the ground supplies the lateral (centripetal) force.

    Args:
        vehicle: the vehicle.
        contacts: ``Contacts`` (forces in the rolling frame).
        n_steps: samples (static).
        dt: sample time [s].
        pitch: the body's constant pitch [rad].
        rotor_speed: rotor speeds (n_rotors,) [rev/s] (default 0.6 x hover).
        v0: initial forward speed [m/s].
        gz0: initial yaw rate [rad/s].
        substeps: integration steps per sample.
        counts_per_rev: encoder resolution.
        noise: ``SensorNoise``.
        key: PRNG key of the noise.

    Returns:
        ``(inputs, truth)``: ``EstimatorInputs`` (T, ...) and ``RollingTruth`` (T, ...).
    """
    vp = vehicle
    dtype = jnp.asarray(vp.total_mass).dtype
    dt = jnp.asarray(dt, dtype)
    if key is None:
        key = jax.random.PRNGKey(0)
    nrot = vp.rotor_pos.shape[0]
    n = jnp.full((nrot,), 0.6 * hover_speed(vp), dtype) if rotor_speed is None else jnp.asarray(rotor_speed, dtype)
    f_in_b, m_in_b = input_wrench(vp, n)
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    R = jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype)   # rolling-from-body
    f_in, m_in = R @ f_in_b, R @ m_in_b
    r, L, j = vp.wheel_radius, vp.half_shaft, vp.wheel_spin_inertia
    isys = jnp.diagonal(system_inertia(vp))
    m_eq = vp.total_mass + 2 * j / r**2
    i_eq = s * s * isys[0] + c * c * isys[2] + 2 * j * L**2 / r**2
    cent = wheel_centres(vp)

    def coll(t):
        amp = contact_amplitude(t, contacts)
        fw = jnp.sum(amp[:, None, None] * contacts.force, axis=0)          # (2, 3) rolling frame
        f = jnp.sum(fw, 0)
        mz = jnp.sum(cent[:, 0] * fw[:, 1] - cent[:, 1] * fw[:, 0])
        return f, mz, jnp.any(amp > 0)

    def deriv(y, t):
        vx, gz, th = y
        f, mz, _ = coll(t)
        vd = (f_in[0] + f[0]) / m_eq
        gd = (m_in[2] + mz) / i_eq
        om = jnp.stack([(vx - L * gz) / r, (vx + L * gz) / r])
        return (vd, gd, om)

    def rk4(y, t, h):
        add = lambda a, b, k: jax.tree_util.tree_map(lambda u, v: u + k * v, a, b)
        k1 = deriv(y, t)
        k2 = deriv(add(y, k1, h / 2), t + h / 2)
        k3 = deriv(add(y, k2, h / 2), t + h / 2)
        k4 = deriv(add(y, k3, h), t + h)
        return jax.tree_util.tree_map(lambda a, b, cc, d, e: a + h / 6 * (b + 2 * cc + 2 * d + e), y, k1, k2, k3, k4)

    cpr = jnp.asarray(counts_per_rev, dtype)
    abias = jnp.broadcast_to(jnp.asarray(noise.accel_bias, dtype), (3,))

    def step(y, inp):
        k, kk = inp
        t = k * dt
        vx, gz, th = y
        f, mz, inc = coll(t)
        vd, gd, _ = deriv(y, t)
        sf_roll = jnp.stack([vd, vx * gz, jnp.asarray(GRAVITY, dtype)])
        ka, kg = jax.random.split(kk)
        accel = R.T @ sf_roll + abias + noise.accel_std * jax.random.normal(ka, (3,), dtype)
        gyro = R.T @ jnp.stack([0.0 * gz, 0.0 * gz, gz]) + noise.gyro_std * jax.random.normal(kg, (3,), dtype)
        counts = jnp.round(th * cpr / (2 * math.pi)).astype(jnp.int32)
        fy_total = vp.total_mass * vx * gz - f_in[1]
        z = jnp.zeros_like(vx)
        truth = RollingTruth(R.T @ f, R.T @ jnp.stack([z, z, mz]), jnp.stack([f[0], fy_total, z]),
                             jnp.stack([z, z, mz]), inc, vx, gz)
        h = dt / substeps
        y = jax.lax.fori_loop(0, substeps, lambda i, yy: rk4(yy, t + i * h, h), y)
        return y, (accel, gyro, counts, truth)

    y0 = (jnp.asarray(v0, dtype), jnp.asarray(gz0, dtype), jnp.zeros(2, dtype))
    keys = jax.random.split(key, n_steps)
    _, (accel, gyro, counts, truth) = jax.lax.scan(step, y0, (jnp.arange(n_steps, dtype=dtype), keys))
    inputs = EstimatorInputs(accel, gyro, counts, cpr, jnp.broadcast_to(n, (n_steps, nrot)),
                             jnp.ones(n_steps, jnp.int32))
    return inputs, truth
