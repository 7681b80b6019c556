"""A synthetic flight log of an ordinary multirotor (no wheels, no encoders), with truth.

For tests and the baseline comparison: what a PX4/Crazyflie log holds (IMU, rotor
speeds or PWM, attitude) around a known schedule, from the translational dynamics of
the vehicle model (docs/simulation.md) with a level attitude (the contact wrench acts through the CoM, so the
attitude stays level and the body frame is the world frame):

* on the ground (``t < takeoff_s`` and ``t >= land_s``): rotors at ``idle`` x hover
  speed, the ground carries the rest: the accelerometer reads (0, 0, g);
* take-off: thrust ramps to ``climb`` x m g over ``ramp_s``, then hover;
* in the air: thrust = m g (rotor-speed noise ``speed_noise`` relative), specific
  force a = (f_in + f_e) / m, plus white accelerometer / gyro noise;
* impacts: (onset [s], force (3,) [N] peak, duration [s]) half-sine contact forces,
  marked in ``truth.in_collision`` and ``truth.contact_force``;
* landing: thrust ramps down to idle over ``ramp_s`` before ``land_s``.

Everything is float64 numpy (host data); ``seed`` fixes the noise.
"""

from __future__ import annotations

import json

import numpy as np

from cio_jax.geometry import GRAVITY
from cio_jax.io import FlightLog, Truth


def multirotor_flight(cfg, *, duration=12.0, dt=0.004, takeoff_s=2.0, land_s=10.0, ramp_s=0.5, climb=1.1,
                      idle=0.1, impacts=((6.0, (1.0, 0.0, 0.0), 0.05),), accel_noise=0.15, gyro_noise=0.01,
                      speed_noise=0.005, pwm=False, seed=0) -> FlightLog:
    """A one-episode synthetic multirotor log (module doc).

    Args:
        cfg: the VehicleConfig (no wheels).
        duration: the log's length [s].
        dt: sample time [s].
        takeoff_s: when the thrust ramp starts [s].
        land_s: when the vehicle is back on the ground [s].
        ramp_s: length of the thrust ramps [s].
        climb: the climb thrust as a fraction of m g.
        idle: the rotor speed on the ground as a fraction of the hover speed.
        impacts: ((onset [s], peak force (3,) [N], duration [s]), ...): half-sine contact
            forces through the CoM.
        accel_noise: accelerometer white noise [m/s^2].
        gyro_noise: gyro white noise [rad/s].
        speed_noise: relative rotor-speed noise.
        pwm: log the rotors as PWM (the vehicle's map inverted) instead of speeds.
        seed: PRNG seed.

    Returns:
        The ``FlightLog`` with truth (in_collision, contact force, normal).
    """
    rng = np.random.default_rng(seed)
    T = int(round(duration / dt))
    t = np.arange(T) * dt
    m, R = cfg.total_mass, cfg.n_rotors
    mg = m * GRAVITY
    # total thrust schedule (fraction of m g)
    frac = np.full(T, idle**2)
    up = (t >= takeoff_s) & (t < takeoff_s + ramp_s)
    frac[up] = idle**2 + (climb - idle**2) * (t[up] - takeoff_s) / ramp_s
    fly = (t >= takeoff_s + ramp_s) & (t < land_s - ramp_s)
    frac[fly] = 1.0
    frac[(t >= takeoff_s + ramp_s) & (t < takeoff_s + 2 * ramp_s)] = climb   # climb, then hover
    down = (t >= land_s - ramp_s) & (t < land_s)
    frac[down] = 1.0 - (1.0 - idle**2) * (t[down] - (land_s - ramp_s)) / ramp_s
    lift = takeoff_s + ramp_s * (1.0 - idle**2) / (climb - idle**2)   # thrust reaches m g
    airborne = (t >= lift) & (t < land_s)
    n_hover = np.sqrt(mg / (R * cfg.c_t))
    n = n_hover * np.sqrt(frac)[:, None] * (1.0 + speed_noise * rng.standard_normal((T, R)))
    n = np.maximum(n, 0.0)
    thrust = cfg.c_t * np.sum(n**2, axis=-1)
    fe = np.zeros((T, 3))
    contact = np.zeros(T, bool)
    for onset, force, dur in impacts:
        k = (t >= onset) & (t < onset + dur)
        fe[k] += np.asarray(force, float) * np.sin(np.pi * (t[k] - onset) / dur)[:, None]
        contact |= k
    accel = np.zeros((T, 3))
    accel[:, :2] = fe[:, :2] / m
    accel[:, 2] = np.where(airborne, (thrust + fe[:, 2]) / m, GRAVITY)
    # on the ground a lateral push is carried by friction, not felt: keep it airborne-only
    accel[~airborne, :2] = 0.0
    accel += accel_noise * rng.standard_normal((T, 3))
    gyro = gyro_noise * rng.standard_normal((T, 3))
    E = lambda x: np.asarray(x)[None]
    kw = dict(time=E(t), accel=E(accel), gyro=E(gyro), mode=E((~airborne).astype(np.int8)),
              attitude=E(np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))))
    if pwm:
        # invert the vehicle's PWM map per rotor: T_i = a p^2 + b p + c
        p = cfg.pwm
        ti = cfg.c_t * n**2
        disc = np.maximum(p.b**2 - 4 * p.a * (p.c - ti), 0.0)
        x = (-p.b + np.sqrt(disc)) / (2 * p.a) if p.a != 0 else (ti - p.c) / p.b
        kw["rotor_pwm"] = E(np.clip(x, p.pwm_min, p.pwm_max))
    else:
        kw["rotor_speed"] = E(n)
    truth = Truth(contact_force=E(fe), in_collision=E(contact), floor_contact=E(~airborne))
    gen = {"generator": "cio_jax.detection.multirotor_synthetic", "vehicle": cfg.name, "impacts": [
        {"onset_s": o, "force_N": list(f), "duration_s": d} for o, f, d in impacts],
           "takeoff_s": takeoff_s, "land_s": land_s, "accel_noise": accel_noise, "seed": seed}
    return FlightLog(**kw, truth=truth, vehicle_toml=cfg.to_toml(), generator_json=json.dumps(gen), source="sim")
