"""SYNTHETIC DRAG LOGS WITH KNOWN COEFFICIENTS -- a stand-in for testing, not the simulator.

The log is built from the drag model directly (``model.drag_specific_force``): a chosen
world velocity (sines about an optional cruise velocity), a chosen attitude (small
roll/pitch sines, a slow yaw sweep: the body axes see the velocity from every side),
rotor speeds about hover, and the accelerometer reads thrust along the rotor axes plus
the drag at the truth's body velocity, with white noise and an optional constant bias.
The trajectory is not integrated from these forces: a drag fit uses the velocity and the
specific force, never their consistency.  Optionally a GPS-like world-frame reference
velocity with white noise.
"""

from __future__ import annotations

import json

import numpy as np

from cio_jax.geometry import hover_speed, quat_from_rpy, quat_to_rot
from cio_jax.io import FlightLog, Reference, Truth
from cio_jax.model import GRAVITY, VehicleConfig, drag_specific_force


def _sines(rng, t, amp, f_lo, f_hi, k=3):
    f = rng.uniform(f_lo, f_hi, k)
    ph = rng.uniform(0.0, 2.0 * np.pi, k)
    return (amp / k) * np.sum(np.sin(2.0 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)


def _body_rates(Rm: np.ndarray, h: float) -> np.ndarray:
    """omega_body = vee(R^T dR/dt) by central differences: (T, 3, 3) -> (T, 3)."""
    dR = np.gradient(Rm, h, axis=0)
    W = np.einsum("tji,tjk->tik", Rm, dR)
    return np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)


def simulate_drag_flight(cfg: VehicleConfig, *, duration_s: float = 60.0, rate_hz: float = 100.0,
                         speed: float = 5.0, cruise=(0.0, 0.0), n_episodes: int = 1, accel_noise: float = 0.3,
                         gyro_noise: float = 0.01, accel_bias=(0.0, 0.0), rotor_variation: float = 0.05,
                         reference_noise: float | None = None, reference_delay_s: float = 0.0,
                         wind=(0.0, 0.0), thrust_axis=(0.0, 0.0), rest_s: float = 0.0, rest_tilt: float = 0.02,
                         seed: int = 0) -> FlightLog:
    """A synthetic log of horizontal flight with the vehicle's drag (``cfg``'s ``[drag]``).

    Args:
        cfg: the vehicle; its ``drag_rotor`` and ``drag_body_cda`` are the truth.
        duration_s: length of each episode [s].
        rate_hz: sample rate [Hz].
        speed: amplitude of the horizontal velocity excursions per world axis [m/s]
            (three sines, 0.03-0.2 Hz; their sum peaks at most at ``speed``).
        cruise: (2,) a constant horizontal world velocity added [m/s].
        n_episodes: episodes (independent draws).
        accel_noise: white accelerometer noise per sample [m/s^2].
        gyro_noise: white gyro noise per sample [rad/s].
        accel_bias: (2,) constant x-y accelerometer bias [m/s^2].
        rotor_variation: relative amplitude of the rotor speeds' variation about hover.
        reference_noise: None, or the white noise [m/s] of a GPS-like world-frame
            reference velocity stored in ``/reference`` (source ``"gps"``).
        reference_delay_s: the reference lags the truth by this [s] (invalid before it).
        wind: (2,) a constant horizontal wind in the world frame [m/s]: the drag sees
            v - wind, the truth and the reference keep the ground velocity.
        thrust_axis: (2,) the thrust axis's body x, y components per unit z: the
            accelerometer's x, y gain thrust_axis × its z in flight (a tilted thrust axis).
        rest_s: a rest on the ground before each episode's flight [s] (``/mode`` 1, rotors
            stopped, velocity 0, a fixed attitude of about ``rest_tilt`` rad roll and
            pitch: the accelerometer reads the gravity of that attitude plus the bias).
        rest_tilt: the rest attitude's roll/pitch scale [rad].
        seed: the random seed.

    Returns:
        A ``FlightLog`` with truth (body velocity, attitude, rates) and the vehicle.
    """
    rng = np.random.default_rng(seed)
    E, T = n_episodes, int(round(duration_s * rate_hz)) + 1
    h = 1.0 / rate_hz
    t = np.arange(T) * h
    n_rest = int(round(rest_s * rate_hz))
    p = cfg.params()
    R_ = cfg.n_rotors
    n_h = float(hover_speed(cfg.total_mass, cfg.c_t, float(np.sum(np.asarray(p.rotor_axis)[:, 2]))))
    out = {k: [] for k in ("vw", "vb", "q", "w", "n", "a")}
    for _ in range(E):
        vw = np.stack([cruise[0] + _sines(rng, t, speed, 0.03, 0.2), cruise[1] + _sines(rng, t, speed, 0.03, 0.2),
                       _sines(rng, t, 0.1 * speed, 0.05, 0.3)], axis=-1)
        rpy = np.stack([_sines(rng, t, 0.1, 0.1, 0.5), _sines(rng, t, 0.1, 0.1, 0.5),
                        rng.uniform(-np.pi, np.pi) + _sines(rng, t, 2.0 * np.pi, 0.01, 0.03)], axis=-1)
        q = quat_from_rpy(rpy)
        Rm = quat_to_rot(q)
        vb = np.einsum("tji,tj->ti", Rm, vw)
        v_air = np.einsum("tji,tj->ti", Rm, vw - np.array([wind[0], wind[1], 0.0]))
        w = _body_rates(Rm, h)
        n = n_h * (1.0 + np.stack([_sines(rng, t, rotor_variation, 0.5, 3.0) for _ in range(R_)], axis=-1))
        a = np.asarray(drag_specific_force(p, n, v_air, w))
        a = a + float(cfg.c_t) * np.einsum("tr,ri->ti", n**2, np.asarray(p.rotor_axis)) / cfg.total_mass
        a[:, :2] += np.asarray(thrust_axis, float) * a[:, 2:3]
        a[:, :2] += np.asarray(accel_bias, float)
        if n_rest:                                         # the rest: still, rotors stopped, gravity only
            q0 = quat_from_rpy(np.array([rng.uniform(-rest_tilt, rest_tilt), rng.uniform(-rest_tilt, rest_tilt),
                                         rpy[0, 2]]))
            R0 = quat_to_rot(q0)
            a0 = np.broadcast_to(R0[2] * GRAVITY, (n_rest, 3)).copy()
            a0[:, :2] += np.asarray(accel_bias, float)
            z = np.zeros((n_rest, 3))
            vw, vb, q = np.concatenate([z, vw]), np.concatenate([z, vb]), np.concatenate([np.broadcast_to(q0, (n_rest, 4)), q])
            w, n, a = np.concatenate([z, w]), np.concatenate([np.zeros((n_rest, R_)), n]), np.concatenate([a0, a])
        for k, x in zip(out, (vw, vb, q, w, n, a)):
            out[k].append(x)
    o = {k: np.stack(x) for k, x in out.items()}
    T = T + n_rest
    t = np.arange(T) * h
    mode = np.zeros((E, T), np.int8)
    mode[:, :n_rest] = 1
    accel = o["a"] + rng.normal(0.0, accel_noise, (E, T, 3))
    gyro = o["w"] + rng.normal(0.0, gyro_noise, (E, T, 3))
    truth = Truth(velocity=o["vb"], quat=o["q"], angular_velocity=o["w"], in_collision=np.zeros((E, T), bool),
                  floor_contact=mode == 1)
    ref = None
    if reference_noise is not None:
        lagged = np.stack([np.stack([np.interp(t - reference_delay_s, t, o["vw"][e, :, k]) for k in range(3)], -1)
                           for e in range(E)])
        valid = np.broadcast_to((t >= reference_delay_s)[None, :, None], (E, T, 3)).copy()
        vref = lagged + rng.normal(0.0, reference_noise, (E, T, 3))
        ref = Reference(source="gps", label="synthetic GPS velocity", velocity=np.where(valid, vref, np.nan),
                        velocity_valid=valid)
    gen = {"generator": "cio_jax.sysid.simulate_drag_flight (synthetic, drag model only)", "duration_s": duration_s,
           "rate_hz": rate_hz, "speed": speed, "cruise": list(cruise), "accel_noise": accel_noise, "seed": seed,
           "reference_noise": reference_noise, "reference_delay_s": reference_delay_s, "wind": list(wind),
           "thrust_axis": list(thrust_axis), "rest_s": rest_s,
           "true": {"drag_rotor": cfg.drag_rotor, "drag_body_cda": list(cfg.drag_body_cda),
                    "mu_hover": cfg.drag_rotor * R_ * n_h / cfg.total_mass}}
    return FlightLog(time=np.broadcast_to(t, (E, T)).copy(), accel=accel, gyro=gyro, mode=mode,
                     attitude=o["q"], rotor_speed=o["n"], truth=truth, reference=ref, vehicle_toml=cfg.to_toml(),
                     generator_json=json.dumps(gen), source="sim")
