"""SYNTHETIC FREE-FLIGHT LOGS WITH KNOWN COEFFICIENTS -- a stand-in for testing.

This is *not* the simulator (cio_jax.sim): it integrates only the rotational
dynamics of the model (``cio_jax.model.accelerations``: body rates and passive
wheels, RK4, no controller, no position/attitude) under open-loop rotor-speed
excitation, and reads an ideal IMU (white noise) and quantised wheel encoders.
That is all that thrust identification sees of a free flight: the accelerometer
reads the specific force (f_in + f_e)/m_t whatever the attitude.  Swap it for the
simulator's free-flight scenario once that exists.

Excitation: for each rotor, n_i^2(t) = n_h^2 (1 + sum_k A_ik sin(2 pi f_k t + phi_ik))
(zero-mean moments: the body rates stay bounded).  Optional first-order motor lag
(the logged input is the command), PWM logging through the vehicle's PWM map, and
short external force pulses ("collisions", flagged in /truth/in_collision).
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.geometry import hover_speed
from cio_jax.io import FlightLog, Truth
from cio_jax.model import VehicleConfig, accelerations, mixer_matrix


def _inverse_pwm(cfg: VehicleConfig, thrust: np.ndarray) -> np.ndarray:
    """PWM [us] giving ``thrust`` per rotor on the rising branch of the vehicle's quadratic."""
    a, b, c = cfg.pwm.a, cfg.pwm.b, cfg.pwm.c
    disc = np.maximum(b * b - 4 * a * (c - thrust), 0.0)
    return (-b + np.sqrt(disc)) / (2 * a)


@functools.lru_cache(maxsize=8)
def _compiled(T: int, h: float, substeps: int, lag: bool):
    """The integrator for one static configuration, compiled once (a test/benchmark
    driver, not a library hot path); vehicle parameters and excitation are traced."""

    def u_cmd(n_h2, t, a, f, ph):                                  # (R,) commanded n^2
        return n_h2 * (1.0 + jnp.sum(a * jnp.sin(2 * jnp.pi * f * t + ph), axis=-1))

    def ext(t, t0, dur, fv, pv):
        on = ((t >= t0) & (t < t0 + dur)).astype(fv.dtype)          # (C,)
        fe = jnp.sum(on[:, None] * fv, axis=0)
        me = jnp.sum(on[:, None] * jnp.cross(pv, fv), axis=0)
        return fe, me, jnp.any(on > 0)

    def run(p, n_h2, tau, ep_all, x0_all):
        W = mixer_matrix(p)

        def deriv(x, t, ep):
            gam, om, th, y = x
            u = u_cmd(n_h2, t, *ep[:3])
            n2 = y if lag else u
            wr = W @ n2
            fe, me, _ = ext(t, *ep[3:])
            acc = accelerations(p, jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.zeros(3), gam, om, wr[:3], wr[3:],
                                fe, me, jnp.zeros(2))
            dy = (u - y) / tau if lag else jnp.zeros_like(y)
            # a vehicle without wheels (spin inertia 0) has no wheel state: its rate stays 0 (not 0/0)
            wdot = jnp.where(p.wheel_spin_inertia > 0, acc.wheel, jnp.zeros_like(acc.wheel))
            return (acc.angular, wdot, om, dy)

        def rk4(x, t, ep):
            hs = h / substeps

            def sub(i, x):
                ts = t + i * hs
                add = lambda x, k, c: jax.tree.map(lambda a, b: a + c * b, x, k)
                k1 = deriv(x, ts, ep)
                k2 = deriv(add(x, k1, hs / 2), ts + hs / 2, ep)
                k3 = deriv(add(x, k2, hs / 2), ts + hs / 2, ep)
                k4 = deriv(add(x, k3, hs), ts + hs, ep)
                return jax.tree.map(lambda a, b1, b2, b3, b4: a + hs / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
                                    x, k1, k2, k3, k4)

            return jax.lax.fori_loop(0, substeps, sub, x)

        def episode(ep, x0):
            def step(x, t):
                gam, om, th, y = x
                u = u_cmd(n_h2, t, *ep[:3])
                n2 = y if lag else u
                wr = W @ n2
                fe, me, coll = ext(t, *ep[3:])
                out = dict(gyro=gam, wheel_rate=om, wheel_angle=th, spec=(wr[:3] + fe) / p.total_mass,
                           cmd=u, f_e=fe, m_e=me, coll=coll)
                return rk4(x, t, ep), out

            return jax.lax.scan(step, x0, jnp.arange(T) * h)[1]

        return jax.vmap(episode)(ep_all, x0_all)

    return jax.jit(run)


def simulate_free_flight(cfg: VehicleConfig, *, duration_s: float = 30.0, rate_hz: float = 100.0,
                         n_episodes: int = 1, accel_noise: float = 0.05, gyro_noise: float = 0.005,
                         amplitude: float = 0.25, n_sines: int = 4, freq_hz: tuple = (0.2, 4.0),
                         motor_tau: float | None = None, log_pwm: bool = False, log_speed: bool = True,
                         encoder_cpr: int | None = 4096, collisions: int = 0, collision_force: float = 15.0,
                         substeps: int = 4, seed: int = 0, accel_bias=None, com_offset=None) -> FlightLog:
    """SYNTHETIC free-flight log(s) of ``cfg`` (true C_T, C_Q, tau are the config's).

    Args:
        cfg: the vehicle.
        duration_s, rate_hz, n_episodes: the log's size.
        accel_noise, gyro_noise: the IMU's white noise σ.
        amplitude, n_sines, freq_hz: the excitation (sums of sines on the rotor inputs).
        motor_tau: a first-order motor lag [s], or None.
        log_pwm, log_speed: which rotor data the log carries.
        encoder_cpr: encoder counts per revolution, or None (no encoders).
        collisions: force pulses per episode (0.05-0.2 s, ``collision_force`` N, at a
            wheel rim), marked in ``truth.in_collision``.
        collision_force: their force [N].
        substeps: integration substeps per sample.
        seed: the random seed.
        accel_bias: (3,) or (E, 3) [m/s^2] added to the accelerometer (constant per episode).
        com_offset: (2,) [m] (x, y): the true centre of mass relative to the rotor
            table's origin (the log's vehicle config does not know it).

    Returns:
        A validated ``FlightLog``.
    """
    rng = np.random.default_rng(seed)
    E, R = n_episodes, cfg.n_rotors
    T = int(round(duration_s * rate_hz)) + 1
    h = 1.0 / rate_hz
    p = cfg.params()
    if com_offset is not None:
        c = np.array([com_offset[0], com_offset[1], 0.0])
        p = p._replace(rotor_pos=p.rotor_pos - jnp.asarray(c)[None, :])
    n_h2 = hover_speed(cfg.total_mass, cfg.c_t, R) ** 2
    amp = rng.uniform(0.5, 1.0, (E, R, n_sines)) * amplitude / np.sqrt(n_sines)
    freq = rng.uniform(*freq_hz, (E, 1, n_sines))
    phase = rng.uniform(0, 2 * np.pi, (E, R, n_sines))
    # collisions: start, duration, force vector (body), contact point (body)
    C = max(collisions, 4)  # fixed minimum: fewer shapes to compile; unused pulses are inert
    c_t0 = np.sort(rng.uniform(0.1 * duration_s, 0.9 * duration_s, (E, C)), axis=1)
    c_dur = rng.uniform(0.05, 0.2, (E, C))
    c_dir = rng.normal(size=(E, C, 3))
    c_f = collision_force * c_dir / np.linalg.norm(c_dir, axis=-1, keepdims=True)
    side = np.where(rng.uniform(size=(E, C)) > 0.5, 1.0, -1.0)
    c_p = np.stack([cfg.wheel_radius * np.ones((E, C)), side * cfg.half_shaft, np.zeros((E, C))], -1)
    unused = np.arange(C)[None, :] >= collisions                  # inert: zero force, after the end
    c_f = np.where(unused[..., None], 0.0, c_f)
    c_t0 = np.where(unused, 2.0 * duration_s + 1.0, c_t0)
    ep = tuple(jnp.asarray(x) for x in (amp, freq, phase, c_t0, c_dur, c_f, c_p))
    om0 = jnp.asarray(rng.uniform(-20, 20, (E, 2)) * (1.0 if cfg.has_wheels else 0.0))
    x0 = (jnp.asarray(rng.normal(0, 0.1, (E, 3))), om0, jnp.zeros((E, 2)),
          jnp.full((E, R), n_h2) * (1.0 + jnp.sum(jnp.asarray(amp) * jnp.sin(jnp.asarray(phase)), -1)))
    run = _compiled(T, h, substeps, motor_tau is not None)
    out = run(p, jnp.asarray(n_h2), jnp.asarray(motor_tau if motor_tau is not None else 1.0), ep, x0)
    out = {k: np.asarray(v) for k, v in out.items()}
    t = np.broadcast_to(np.arange(T) * h, (E, T)).copy()
    accel = out["spec"] + rng.normal(0, accel_noise, (E, T, 3))
    if accel_bias is not None:
        accel = accel + np.broadcast_to(np.asarray(accel_bias, float), (E, 3))[:, None, :]
    gyro = out["gyro"] + rng.normal(0, gyro_noise, (E, T, 3))
    kw = dict(time=t, accel=accel, gyro=gyro, mode=np.zeros((E, T), np.int8))
    cmd = out["cmd"]
    if log_speed:
        kw["rotor_speed"] = np.sqrt(np.maximum(cmd, 0.0))
    if log_pwm:
        kw["rotor_pwm"] = _inverse_pwm(cfg, cfg.c_t * cmd)
    if encoder_cpr:
        kw["encoder_counts"] = np.floor(out["wheel_angle"] * encoder_cpr / (2 * np.pi)).astype(np.int64)
        kw["counts_per_rev"] = int(encoder_cpr)
    fe = out["f_e"]
    nrm = np.linalg.norm(fe, axis=-1, keepdims=True)
    normal = np.where(nrm > 0, fe / np.where(nrm > 0, nrm, 1.0), 0.0)
    truth = Truth(angular_velocity=out["gyro"], wheel_rate=out["wheel_rate"], wheel_angle=out["wheel_angle"],
                  contact_force=fe, contact_moment=out["m_e"], in_collision=out["coll"].astype(bool),
                  normal=normal, floor_contact=np.zeros((E, T), bool))
    gen = {"generator": "cio_jax.sysid.simulate_free_flight (synthetic, rotational dynamics only)",
           "duration_s": duration_s, "rate_hz": rate_hz, "accel_noise": accel_noise, "gyro_noise": gyro_noise,
           "amplitude": amplitude, "motor_tau": motor_tau, "collisions": collisions, "seed": seed,
           "accel_bias": None if accel_bias is None else np.asarray(accel_bias, float).tolist(),
           "com_offset": None if com_offset is None else list(com_offset),
           "true": {"C_T": cfg.c_t, "C_Q": cfg.c_q}}
    return FlightLog(**kw, truth=truth, vehicle_toml=cfg.to_toml(), generator_json=json.dumps(gen), source="sim")
