"""Thrust fit, preparation: free-flight masks, moment windows, the loss arrays (host side, once)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.geometry import hover_speed
from cio_jax.io import FlightLog, require
from cio_jax.model import GRAVITY, VehicleConfig, angular_momentum, pwm_to_thrust
from cio_jax.sysid._types import FitData, FitOptions, Prepared, SysidError

def _wheel_rate(log: FlightLog, span: int) -> np.ndarray:
    E, T = log.time.shape
    if log.encoder_counts is None:
        return np.zeros((E, T, 2))
    ang = log.encoder_counts.astype(np.float64) * (2.0 * np.pi / log.counts_per_rev)
    t = log.time
    h = max(1, min(span, (T - 1) // 2)) if T > 2 else 1
    lo = np.clip(np.arange(T) - h, 0, T - 1)
    hi = np.clip(np.arange(T) + h, 0, T - 1)
    return (ang[:, hi] - ang[:, lo]) / (t[:, hi] - t[:, lo])[..., None]


def _dilate(bad: np.ndarray, n: int) -> np.ndarray:
    """Grow True regions by n samples on each side along the last axis."""
    if n <= 0 or not bad.any():
        return bad
    c = np.cumsum(np.pad(bad.astype(np.int64), ((0, 0), (n + 1, n))), axis=-1)
    T = bad.shape[-1]
    return (c[:, 2 * n + 1:2 * n + 1 + T] - c[:, :T]) > 0


def free_flight_mask(log: FlightLog, cfg: VehicleConfig, inputs: str, opts: FitOptions) -> tuple[np.ndarray, dict]:
    """The free-flight samples of a log, and how many samples each rule removed.

    Args:
        log: the flight log.
        cfg: the vehicle (hover thrust for the idle rule).
        inputs: ``"speed"`` or ``"pwm"``.
        opts: the fit's options (guard, idle fraction, truth use).

    Returns:
        ``(mask, flags)``: (E, T) bool and rule -> samples removed.
    """
    E, T = log.time.shape
    dt = float(np.median(np.diff(log.time, axis=1))) if T > 1 else 0.01
    guard = int(round(opts.guard_s / dt)) if dt > 0 else 0
    flags = {"total": int(E * T)}
    not_free = log.mode != 0
    flags["rolling (mode = 1)"] = int(not_free.sum())
    if opts.use_truth and log.truth is not None:
        for name in ("in_collision", "floor_contact"):
            x = getattr(log.truth, name)
            if x is not None:
                flags[f"truth {name}"] = int(x.sum())
                not_free |= x
    p = cfg.params()
    if inputs == "speed":
        n_h = float(hover_speed(cfg.total_mass, cfg.c_t, cfg.n_rotors))
        idle = (log.rotor_speed < opts.min_input_frac * n_h).any(-1)
    else:
        thr = np.asarray(pwm_to_thrust(p, jnp.asarray(log.rotor_pwm)))
        t_h = cfg.total_mass * GRAVITY / cfg.n_rotors
        idle = (thr < opts.min_input_frac * t_h).any(-1)
    flags["rotors idle"] = int(idle.sum())
    not_free |= idle
    not_free = _dilate(not_free, guard)
    mask = ~not_free
    flags["free flight"] = int(mask.sum())
    return mask, flags


def _windows(T: int, w: int) -> np.ndarray:
    n = (T - 1) // w
    return np.arange(n) * w


def _window_mask(mask: np.ndarray, starts: np.ndarray, w: int) -> np.ndarray:
    c = np.concatenate([np.zeros((mask.shape[0], 1)), np.cumsum(~mask, axis=1)], axis=1)
    return (c[:, starts + w + 1] - c[:, starts]) == 0          # samples s..s+w all free


def _window_integral(x: jnp.ndarray, dt: jnp.ndarray, starts: jnp.ndarray, w: int) -> jnp.ndarray:
    """int over [t_s, t_{s+w}] of x (E, T, k) for each window start s; dt (E, T), dt[k] = t[k] - t[k-1].

    Composite Simpson for even w (error O(h^4): the trapezoid's O(h^2) error biases
    C_Q by ~0.3 % at 100 Hz on 4 Hz manoeuvres), trapezoid for odd w.  Simpson takes
    the window's mean step h = (t_e - t_s) / w.
    """
    idx = starts[:, None] + jnp.arange(w + 1)[None, :]             # (W, w+1)
    xs = x[:, idx]                                                  # (E, W, w+1, k)
    span = jnp.sum(dt[:, idx[:, 1:]], axis=-1)                     # (E, W) = t_e - t_s
    if w % 2 == 0:
        c = np.ones(w + 1)
        c[1:-1:2], c[2:-1:2] = 4.0, 2.0
        c = jnp.asarray(c / 3.0)
        return jnp.einsum("j,ewjk->ewk", c, xs) * (span / w)[..., None]
    inc = 0.5 * (xs[:, :, 1:] + xs[:, :, :-1]) * dt[:, idx[:, 1:]][..., None]
    return jnp.sum(inc, axis=2)


@functools.lru_cache(maxsize=8)
def _momentum_windows(w: int):
    """Compiled: H(t_e) - H(t_s) + int gamma x H dt over each window (theta-independent)."""

    def f(p, gyro, wheel_rate, dt, starts):
        H = angular_momentum(p, gyro, wheel_rate)
        return (H[:, starts + w] - H[:, starts]) + _window_integral(jnp.cross(gyro, H), dt, starts, w)

    return jax.jit(f)


def resolve_vehicle(log: FlightLog, cfg: VehicleConfig | None) -> VehicleConfig:
    """The vehicle a fit uses: ``cfg``, else the log's own (``/@vehicle_toml``).

    Args:
        log: the flight log.
        cfg: the vehicle config given by the caller, or None.

    Returns:
        ``cfg``, or the vehicle config stored in the log.

    Raises:
        SysidError: neither is there (field ``/@vehicle_toml``).
    """
    if cfg is not None:
        return cfg
    if not log.vehicle_toml:
        raise SysidError("the log has no vehicle config and none was given; thrust fitting needs the mass, inertia "
                         "and rotor layout (a vehicle config)", field="/@vehicle_toml")
    return log.vehicle()


def prepare(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions()) -> Prepared:
    """Check the log and build the loss arrays (host side, once).

    Args:
        log: the flight log.
        cfg: the vehicle config; default the one stored in the log.
        opts: the fit's options.

    Returns:
        The ``Prepared`` fit (arrays, vehicle, masks, exclusion counts).

    Raises:
        SysidError: no vehicle, rotor count mismatch, too few samples, no free flight.
        SchemaError: the log lacks a dataset the fit needs.
    """
    require(log, "imu", purpose="thrust fitting")
    require(log, "rotor", purpose="thrust fitting")
    cfg = resolve_vehicle(log, cfg)
    if log.n_rotors != cfg.n_rotors:
        raise SysidError(f"/rotor: the log has {log.n_rotors} rotor columns, the vehicle {cfg.name!r} "
                         f"has {cfg.n_rotors} rotors")
    inputs = opts.inputs
    if inputs == "auto":
        inputs = "speed" if log.rotor_speed is not None else "pwm"
    if inputs == "speed":
        require(log, "/rotor/speed", purpose="thrust fitting with inputs='speed'")
    else:
        require(log, "/rotor/pwm", purpose="thrust fitting with inputs='pwm'")
    E, T = log.time.shape
    if T < opts.window + 1:
        raise SysidError(f"/time: {T} samples per episode; at least window + 1 = {opts.window + 1} are needed")
    if opts.motor_lag:
        dtn = np.diff(log.time, axis=1)
        med = np.median(dtn, axis=1, keepdims=True)
        if (np.abs(dtn - med) > 0.01 * med).any():
            raise SysidError("/time: the motor-lag fit needs uniform sampling (steps within 1 %); "
                             "import with a fixed rate_hz")
    mask, flags = free_flight_mask(log, cfg, inputs, opts)
    if not mask.any():
        reasons = ", ".join(f"{k}: {v}" for k, v in flags.items() if k not in ("total", "free flight") and v)
        hint = ""
        if flags.get("rotors idle", 0) == flags["total"]:
            if inputs == "pwm":
                pw = np.asarray(log.rotor_pwm)
                hint = (f"; every sample has a rotor whose thrust by the [rotor.pwm] map of the vehicle "
                        f"{cfg.name!r} is below {100 * opts.min_input_frac:g} % of hover: the log's PWM spans {np.nanmin(pw):g} .. "
                        f"{np.nanmax(pw):g}, the map's pwm_min .. pwm_max {cfg.pwm.pwm_min:g} .. {cfg.pwm.pwm_max:g} "
                        "(is it this vehicle, in the log's PWM units?)")
            else:
                n_h = float(hover_speed(cfg.total_mass, cfg.c_t, cfg.n_rotors))
                hint = (f"; every sample has a rotor below {100 * opts.min_input_frac:g} % of the hover speed "
                        f"{n_h:.4g} rev/s of the vehicle {cfg.name!r} (largest logged "
                        f"{np.nanmax(log.rotor_speed):.4g}; rotor speeds must be in rev/s)")
        raise SysidError(f"no free-flight segment in the log ({flags['total']} samples; excluded: "
                         f"{reasons or 'none'}); thrust fitting needs flight without contact{hint}")
    p = cfg.params()
    dtn = np.diff(log.time, axis=1)
    dt = np.concatenate([dtn[:, :1], dtn], axis=1)
    starts = _windows(T, opts.window)
    w = opts.window
    dH = _momentum_windows(w)(p, jnp.asarray(log.gyro), jnp.asarray(_wheel_rate(log, opts.wheel_rate_span)),
                              jnp.asarray(dt), jnp.asarray(starts))
    mask_m = _window_mask(mask, starts, w)
    if opts.fits_cq and not mask_m.any():
        raise SysidError(f"no free-flight window of {w} samples ({w * float(np.median(dt)):.3g} s) for the moment "
                         "balance; C_Q needs longer free-flight segments (or fit_cq=False)")
    data = FitData(
        accel=jnp.asarray(log.accel), inputs=jnp.asarray(log.rotor_speed if inputs == "speed" else log.rotor_pwm),
        dt=jnp.asarray(dt), h=jnp.asarray(np.median(dt, axis=1)), mask_f=jnp.asarray(mask, dtype=jnp.float64), dH=dH,
        mask_m=jnp.asarray(mask_m, dtype=jnp.float64), w_start=jnp.asarray(starts),
        sig_f=jnp.ones(3), sig_m=jnp.ones(3))
    return Prepared(data, inputs, cfg, p, flags, log.time, mask)

