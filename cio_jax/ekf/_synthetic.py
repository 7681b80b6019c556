"""Synthetic data for the EKF — clearly labelled **model-matched** test data, not
simulator output.

* ``simulate_model``: integrates robot_localization's own 15-state model with
  process noise w ~ N(0, dt·Q) and emits IMU readings from it (gyro = ω + noise,
  accel = a − Rᵀg + noise, optional AHRS quaternion).  The EKF's assumptions hold
  exactly (up to linearisation): use it for NEES/NIS consistency.
* ``simulate_drag_flight``: a multirotor's free flight with rotor and body drag
  in the INS's own strapdown model (the drag measurement's test data).
* ``simulate_bouncing``: a "billiard" between walls, flying (3-D box, floor and
  ceiling are walls) or rolling (planar, level attitude).  The body follows the
  same kinematics (so IMU-only drift comes only from sensor noise, optional
  accelerometer bias and attitude error), a velocity controller tracks a reference
  velocity that reflects at every wall hit (paper eq. 16), and at a hit the normal
  component of the velocity is removed over one sample (an inelastic impact; the
  accelerometer sees Δv/dt, which saturates it when ``accel_limit`` is small).
  Truth normals (body frame, from the wall into the robot) and in-collision flags
  come with it.

Both are pure JAX (``lax.scan`` over time, ``vmap`` over episodes via
``jax.random.split``); they return dicts of arrays with a leading episode axis.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.io import FlightLog, Truth
from cio_jax.model import hover_mu, load as load_vehicle
from cio_jax.ekf._drag import drag_body_per_mass, drag_prediction
from cio_jax.ekf._ins_model import propagate_nominal, qrot
from cio_jax.ekf._model import (
    ACC, ATT, N_STATE, RATE, VEL, gravity_body, quat_from_rpy, rot_from_rpy,
    trailing_batch, transition, wrap_angle,
)


def _imu(key, x, gyro_std, accel_std, attitude_std, accel_bias):
    k1, k2, k3 = jax.random.split(key, 3)
    dtype = x.dtype
    gyro = x[RATE] + gyro_std * jax.random.normal(k1, (3,), dtype)
    accel = x[ACC] - gravity_body(x[ATT]) + accel_bias + accel_std * jax.random.normal(k2, (3,), dtype)
    rpy_m = x[ATT] + attitude_std * jax.random.normal(k3, (3,), dtype)
    return gyro, accel, quat_from_rpy(rpy_m)


def simulate_model(key, n_steps: int, n_episodes: int, *, dt=0.01, Q, x0, P0,
                   gyro_std=0.01, accel_std=0.1, attitude_std=0.01, dtype=jnp.float64):
    """Model-matched episodes: x_0 ~ N(x0, P0), x_{k+1} = f(x_k, dt) + w_k.

    Args:
        key: a JAX PRNG key.
        n_steps, n_episodes: T and E.
        dt: the step [s].
        Q: (15, 15) process-noise rate of w_k (covariance dt Q).
        x0, P0: the initial mean (15,) and covariance (15, 15).
        gyro_std, accel_std, attitude_std: the IMU's and the AHRS's σ.
        dtype: the array dtype.

    Returns:
        A dict: ``time`` (E, T), ``gyro``, ``accel`` (E, T, 3), ``attitude``
        (E, T, 4) and ``state`` (E, T, 15), the true state.
    """
    Q = jnp.asarray(Q, dtype)
    x0 = jnp.asarray(x0, dtype)
    L0 = jnp.linalg.cholesky(jnp.asarray(P0, dtype) + 1e-15 * jnp.eye(N_STATE, dtype=dtype))
    Lq = jnp.linalg.cholesky(dt * Q + 1e-15 * jnp.eye(N_STATE, dtype=dtype))
    zero_bias = jnp.zeros(3, dtype)

    def episode(k):
        k0, kr = jax.random.split(k)
        xa = x0 + L0 @ jax.random.normal(k0, (N_STATE,), dtype)
        xa = xa.at[ATT].set(wrap_angle(xa[ATT]))

        def body(x, kk):
            kw, km = jax.random.split(kk)
            g, a, q = _imu(km, x, gyro_std, accel_std, attitude_std, zero_bias)
            xn = transition(x, jnp.asarray(dt, dtype)) + Lq @ jax.random.normal(kw, (N_STATE,), dtype)
            xn = xn.at[ATT].set(wrap_angle(xn[ATT]))
            return xn, (x, g, a, q)

        _, (xs, g, a, q) = jax.lax.scan(body, xa, jax.random.split(kr, n_steps))
        return xs, g, a, q

    xs, g, a, q = jax.vmap(episode)(jax.random.split(key, n_episodes))
    time = jnp.broadcast_to(jnp.arange(n_steps, dtype=dtype) * dt, (n_episodes, n_steps))
    return {"time": time, "gyro": g, "accel": a, "attitude": q, "state": xs}


def simulate_bouncing(key, n_steps: int, n_episodes: int, *, mode: str = "flying", dt=0.01,
                      box=(4.0, 3.0, 2.0), speed=1.0, gain=1.5, accel_noise=0.3,
                      restitution=0.0, gyro_std=0.005, accel_std=0.05, attitude_std=0.01,
                      accel_bias_std=0.0, dtype=jnp.float64):
    """Billiard episodes between the walls of a box centred at the origin.

    Args:
        key: a JAX PRNG key.
        n_steps, n_episodes: T and E.
        mode: ``"flying"`` (also floor and ceiling) or ``"rolling"``.
        dt: the step [s].
        box: the box's half-sizes [m].
        speed, gain, accel_noise: the cruise speed [m/s], its controller's gain and
            the random acceleration [m/s²].
        restitution: the walls' coefficient of restitution.
        gyro_std, accel_std, attitude_std: the IMU's and the AHRS's σ.
        (further keywords: see the signature.)

    Returns:
        A dict: time, gyro, accel, attitude (AHRS), state (E, T, 15), position,
        velocity (body), quat, in_collision (E, T) bool, normal (E, T, 3) body,
        mode (E, T) int8 (0 flying, 1 rolling).
    """
    if mode not in ("flying", "rolling"):
        raise ValueError(f"mode: expected 'flying' or 'rolling', got {mode!r}")
    flying = mode == "flying"
    half = jnp.asarray(box, dtype)
    dtj = jnp.asarray(dt, dtype)
    walls = np.concatenate([np.eye(3), -np.eye(3)])  # inward normals of the 6 walls
    if not flying:
        walls = walls[[0, 1, 3, 4]]
    walls = jnp.asarray(walls, dtype)

    def episode(k):
        ks = jax.random.split(k, 8)
        # smooth body rates: sums of two sinusoids per axis (flying), yaw only (rolling)
        amp = jnp.asarray([0.4, 0.4, 0.5] if flying else [0.0, 0.0, 0.5], dtype)
        f1 = jax.random.uniform(ks[0], (3,), dtype, 0.1, 0.5)
        ph = jax.random.uniform(ks[1], (3,), dtype, 0.0, 2 * np.pi)
        p0 = jax.random.uniform(ks[2], (3,), dtype, -0.6, 0.6) * half
        d0 = jax.random.normal(ks[3], (3,), dtype)
        if not flying:
            p0 = p0.at[2].set(0.0)
            d0 = d0.at[2].set(0.0)
        vref0 = speed * d0 / jnp.linalg.norm(d0)
        bias = accel_bias_std * jax.random.normal(ks[4], (3,), dtype)
        rpy0 = jnp.zeros(3, dtype).at[2].set(jax.random.uniform(ks[5], (), dtype, -np.pi, np.pi))
        v0 = rot_from_rpy(rpy0).T @ vref0

        def body(carry, inp):
            p, rpy, v, vref, a_ou = carry
            kk, t = inp
            ka, km = jax.random.split(kk)
            w = amp * jnp.sin(2 * np.pi * f1 * t + ph)
            # flying: keep roll/pitch bounded by a restoring term
            w = w - (jnp.concatenate([rpy[:2], jnp.zeros(1, dtype)]) * 0.8 if flying else 0.0)
            R = rot_from_rpy(rpy)
            v_w = R @ v
            # wall contact: beyond a wall and moving into it
            dist = half[None, :] * jnp.ones((walls.shape[0], 1), dtype)
            depth = jnp.sum(walls * p[None, :], axis=1) + jnp.sum(jnp.abs(walls) * dist, axis=1)
            into = walls @ v_w
            hits = (depth <= 0.0) & (into < 0.0)
            hit = jnp.any(hits)
            n_w = jnp.where(hits[:, None], walls, 0.0).sum(axis=0)
            n_w = jnp.where(hit, n_w / jnp.maximum(jnp.linalg.norm(n_w), 1e-12), 0.0)
            n_b = R.T @ n_w
            # per wall hit: the reference velocity reflects (eq. 16) and keeps an
            # outward component; the normal velocity is removed over one sample
            v_new = v
            for i in range(walls.shape[0]):
                n_i = walls[i]
                n_bi = R.T @ n_i
                vn = vref @ n_i
                vref_i = vref - 2.0 * jnp.minimum(vn, 0.0) * n_i
                vref_i = vref_i + jnp.maximum(0.3 * speed - vref_i @ n_i, 0.0) * n_i
                vref = jnp.where(hits[i], vref_i, vref)
                v_new = jnp.where(hits[i], v_new - (1.0 + restitution) * jnp.minimum(v_new @ n_bi, 0.0) * n_bi, v_new)
            a_ou = a_ou + (-a_ou * 0.5 * dtj) + accel_noise * jnp.sqrt(dtj) * jax.random.normal(ka, (3,), dtype)
            a_cmd = gain * (R.T @ vref - v) + (a_ou if flying else a_ou * jnp.asarray([1.0, 0.3, 0.0], dtype))
            if not flying:
                a_cmd = a_cmd.at[2].set(-v[2] / dt)
            a = a_cmd + (v_new - v) / dtj
            x = jnp.concatenate([p, rpy, v, w, a])
            g, acc, q = _imu(km, x, gyro_std, accel_std, attitude_std, bias)
            xn = transition(x, dtj)
            carry = (xn[0:3], xn[ATT], xn[VEL], vref, a_ou)
            return carry, (x, g, acc, q, hit, n_b)

        times = jnp.arange(n_steps, dtype=dtype) * dtj
        carry0 = (p0, rpy0, v0, vref0, jnp.zeros(3, dtype))
        _, out = jax.lax.scan(body, carry0, (jax.random.split(ks[6], n_steps), times))
        return out

    xs, g, a, q, hit, nb = jax.vmap(episode)(jax.random.split(key, n_episodes))
    time = jnp.broadcast_to(jnp.arange(n_steps, dtype=dtype) * dt, (n_episodes, n_steps))
    return {
        "time": time, "gyro": g, "accel": a, "attitude": q, "state": xs,
        "position": xs[..., 0:3], "velocity": xs[..., VEL], "quat": quat_from_rpy(xs[..., ATT]),
        "angular_velocity": xs[..., RATE], "in_collision": hit, "normal": nb,
        "mode": jnp.full((n_episodes, n_steps), 0 if flying else 1, jnp.int8),
    }


__all__ = ["simulate_model", "simulate_bouncing", "bouncing_log", "simulate_drag_flight", "drag_flight_log"]


def bouncing_log(key, n_episodes: int, n_steps: int, *, modes=("flying", "rolling"), with_attitude=False,
                 **kwargs):
    """A FlightLog of ``simulate_bouncing`` episodes: labelled model-matched
    synthetic data for tests and demos (float64, with truth).

    Args:
        key: a JAX PRNG key.
        n_episodes, n_steps: E (split evenly over ``modes``) and T.
        modes: the modes of ``simulate_bouncing``.
        with_attitude: keep the AHRS quaternion as /imu/attitude.
        **kwargs: passed to ``simulate_bouncing``.

    Returns:
        The ``cio_jax.io.FlightLog`` (``source="synthetic"``).
    """
    keys = jax.random.split(key, len(modes))
    parts = []
    counts = [n_episodes // len(modes) + (1 if i < n_episodes % len(modes) else 0) for i in range(len(modes))]
    for k, m, n in zip(keys, modes, counts):
        if n:
            parts.append(simulate_bouncing(k, n_steps, n, mode=m, dtype=jnp.float64, **kwargs))
    cat = {name: np.concatenate([np.asarray(p[name]) for p in parts]) for name in parts[0]}
    truth = Truth(position=cat["position"], velocity=cat["velocity"], quat=cat["quat"],
                  angular_velocity=cat["angular_velocity"], in_collision=cat["in_collision"].astype(bool),
                  normal=cat["normal"])
    return FlightLog(time=cat["time"], accel=cat["accel"], gyro=cat["gyro"], mode=cat["mode"].astype(np.int8),
                     attitude=cat["attitude"] if with_attitude else None, truth=truth,
                     generator_json=json.dumps({"generator": "cio_jax.ekf.simulate_bouncing",
                                                "modes": list(modes), **{k: v for k, v in kwargs.items()
                                                                         if isinstance(v, (int, float, str))}}),
                     source="synthetic")


@trailing_batch
def simulate_drag_flight(key, n_steps: int, n_episodes: int, *, dt=0.01, mu=0.12, drag_body=(0.0, 0.0),
                         v_ref=(1.5, -0.8, 0.0), v_change_s=None, v_max=2.0, accel_std=0.02, gyro_std=1e-3,
                         accel_bias=(0.0, 0.0, 0.0), k_vel=1.0, k_att=8.0, wind=(0.0, 0.0), thrust_axis=(0.0, 0.0)):
    """Model-matched free flight of a multirotor with rotor and body drag, for the INS
    (labelled synthetic data, not the simulator).

    The truth follows the strapdown INS's own nominal step (``_ins_model.propagate_nominal``)
    driven by the true IMU; the true specific force is the drag of the body velocity on
    body x, y (``_drag.drag_prediction``: −μ v_b − c|v_b| v_b at the sample's start) plus
    the thrust on body z; a velocity controller (gain ``k_vel``) tilts the body (rate
    ``k_att`` times the attitude error, yaw held at 0) so that thrust and drag track
    ``v_ref`` (world frame).  The episodes start at ``v_ref`` in trim.

    Args:
        key: a JAX PRNG key.
        n_steps, n_episodes: T and E.
        dt: the IMU step [s].
        mu: the rotor-drag coefficient [1/s].
        drag_body: body drag per unit mass on x, y [1/m].
        v_ref: (3,) the world velocity reference [m/s].
        v_change_s: draw a new random reference (uniform in ±``v_max`` horizontally, 0
            vertically) every this many seconds, or None (constant ``v_ref``).
        v_max: the random reference's bound [m/s].
        accel_std, gyro_std: the IMU's white noise per sample [m/s², rad/s].
        accel_bias: (3,) the accelerometer's constant bias [m/s²].
        k_vel, k_att: controller gains [1/s].
        wind: (2,) a constant horizontal wind, world frame [m/s]: the drag is of v − w.
        thrust_axis: (2,) the thrust axis's body x, y components per unit z (a tilted
            thrust axis, the vehicle's ``[drag] thrust_axis``): the true specific force
            gains thrust_axis × thrust on body x, y (the controller does not know it; its
            velocity loop takes up the push).  (0, 0): exactly the data without it.

    Returns:
        A dict of numpy arrays: ``time`` (E, T), ``gyro``, ``accel`` (E, T, 3), ``state``
        (E, T, 16) the INS's nominal state (p, v world, q, b_a, b_g), ``v_body`` (E, T, 3).
    """
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    E = n_episodes
    g = 9.81
    c = jnp.asarray(drag_body, dtype)
    w_air = jnp.reshape(jnp.asarray([wind[0], wind[1], 0.0], dtype), (3, 1))
    ba = jnp.reshape(jnp.asarray(accel_bias, dtype), (3, 1))
    tilted = any(float(a) != 0.0 for a in thrust_axis)
    alpha = jnp.reshape(jnp.asarray(thrust_axis, dtype), (2, 1))
    kr, kn = jax.random.split(key)
    n_seg = 1 if v_change_s is None else int(np.ceil(n_steps * dt / v_change_s)) + 1
    refs = jax.random.uniform(kr, (n_seg, 3, E), dtype, -v_max, v_max).at[:, 2].set(0.0)
    refs = refs.at[0].set(jnp.broadcast_to(jnp.asarray(v_ref, dtype)[:, None], (3, E)))
    seg_len = n_steps if v_change_s is None else max(1, int(round(v_change_s / dt)))

    def trim_quat(F_w):
        b3 = F_w / jnp.linalg.norm(F_w, axis=0)
        b2 = jnp.cross(b3, jnp.array([1.0, 0.0, 0.0], dtype)[:, None], axis=0)
        b2 = b2 / jnp.linalg.norm(b2, axis=0)
        b1 = jnp.cross(b2, b3, axis=0)
        return jnp.stack([b1, b2, b3], axis=1)        # (3, 3, E) columns b1 b2 b3

    def specific(x, v_r):
        R = qrot(x[6:10])
        vb = jnp.einsum("jie,je->ie", R, x[3:6] - w_air)
        h, _ = drag_prediction(vb, jnp.full((E,), mu, dtype), c)
        d_b = jnp.concatenate([h, jnp.zeros((1, E), dtype)])
        F_w = k_vel * (v_r - x[3:6]) + jnp.array([0.0, 0.0, g], dtype)[:, None] - jnp.einsum("ije,je->ie", R, d_b)
        R_des = trim_quat(F_w)
        thrust = jnp.sum(F_w * R[:, 2], axis=0)
        M = jnp.einsum("jie,jke->ike", R, R_des)       # Rᵀ R_des
        err = 0.5 * jnp.stack([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
        f = d_b.at[2].set(thrust)
        if tilted:
            f = f.at[:2].add(alpha * thrust)
        return f, k_att * err

    # trim start: attitude that balances drag at v_ref (a few fixed-point passes)
    v0 = refs[0]
    q = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], dtype)[:, None], (4, E))
    x = jnp.concatenate([jnp.zeros((3, E), dtype), v0, q, jnp.zeros((6, E), dtype)])
    for _ in range(30):
        R = qrot(x[6:10])
        vb = jnp.einsum("jie,je->ie", R, v0 - w_air)
        h, _ = drag_prediction(vb, jnp.full((E,), mu, dtype), c)
        F_w = jnp.array([0.0, 0.0, g], dtype)[:, None] - jnp.einsum("ije,je->ie", R, jnp.concatenate(
            [h, jnp.zeros((1, E), dtype)]))
        Rd = trim_quat(F_w)
        w = jnp.sqrt(jnp.maximum(1.0 + Rd[0, 0] + Rd[1, 1] + Rd[2, 2], 1e-12)) / 2
        qd = jnp.stack([w, (Rd[2, 1] - Rd[1, 2]) / (4 * w), (Rd[0, 2] - Rd[2, 0]) / (4 * w),
                        (Rd[1, 0] - Rd[0, 1]) / (4 * w)])
        x = x.at[6:10].set(qd)
    noise = jax.random.normal(kn, (n_steps, 6, E), dtype)

    def body(x, k):
        seg = jnp.minimum(k // seg_len, n_seg - 1)
        f, w = specific(x, refs[seg])
        gyro = w
        xn = propagate_nominal(x, gyro, f, jnp.asarray(dt, dtype))
        meas_g = gyro + gyro_std * noise[k, :3]
        meas_a = f + ba + accel_std * noise[k, 3:]
        return xn, (xn, meas_g, meas_a)

    _, (xs, gm, am) = jax.lax.scan(body, x, jnp.arange(n_steps))
    # sample k: the interval (t_{k-1}, t_k]; sample 0 is the start (dt = 0 there)
    xs = jnp.concatenate([x[None], xs[:-1]])
    gm = jnp.concatenate([gm[:1], gm[:-1]])
    am = jnp.concatenate([am[:1], am[:-1]])
    mv = lambda a: np.moveaxis(np.asarray(a), -1, 0)  # noqa: E731   (T, n, E) -> (E, T, n)
    st = mv(xs)
    R = np.asarray(qrot(jnp.moveaxis(xs[:, 6:10], 1, 0)))      # (3, 3, T, E)
    vb = np.einsum("jite,tje->eti", R, np.asarray(xs[:, 3:6]))
    time = np.broadcast_to(np.arange(n_steps) * dt, (E, n_steps)).copy()
    return {"time": time, "gyro": mv(gm), "accel": mv(am), "state": st, "v_body": vb}


def drag_flight_log(key, n_episodes: int, n_steps: int, *, vehicle: str = "px4_450", **kwargs):
    """A FlightLog of ``simulate_drag_flight`` episodes with a shipped vehicle's drag model
    (its hover μ and body drag per unit mass; ``vehicle_toml`` set, no rotor speeds):
    labelled model-matched synthetic data for tests of the drag-aided evaluation.

    Args:
        key: a JAX PRNG key.
        n_episodes, n_steps: E and T.
        vehicle: a built-in vehicle config name.
        **kwargs: passed to ``simulate_drag_flight`` (not ``mu``, ``drag_body``).

    Returns:
        The ``cio_jax.io.FlightLog`` (``source="synthetic"``, ``/mode`` 0, float64).
    """
    cfg = load_vehicle(vehicle)
    vp = cfg.params()
    d = simulate_drag_flight(key, n_steps, n_episodes, mu=float(hover_mu(vp)), drag_body=drag_body_per_mass(vp),
                             **kwargs)
    st = d["state"]
    E, T = d["time"].shape
    truth = Truth(position=st[..., 0:3], velocity=d["v_body"], quat=st[..., 6:10],
                  angular_velocity=d["gyro"], in_collision=np.zeros((E, T), bool), normal=np.zeros((E, T, 3)))
    return FlightLog(time=d["time"], accel=d["accel"], gyro=d["gyro"], mode=np.zeros((E, T), np.int8), truth=truth,
                     vehicle_toml=cfg.to_toml(),
                     generator_json=json.dumps({"generator": "cio_jax.ekf.simulate_drag_flight", "vehicle": vehicle,
                                                **{k: v for k, v in kwargs.items()
                                                   if isinstance(v, (int, float, str))}}),
                     source="synthetic")
