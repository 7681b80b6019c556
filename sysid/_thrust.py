"""Thrust and drag-torque identification from free-flight segments (issue 7).

Physics (SPEC section 3; all in the body frame, no contact in free flight):

- force:  m_t a = f_in + f_e with f_e = 0, f_in = C_T sum_i n_i^2 a_i (thrust axes a_i);
  the residual r_f = m_t a - f_in is what the force observer (5a) integrates: the fit
  makes the force observer read zero in free flight;
- moment, momentum form (the moment observer 5b with M_e = 0): over a window
  [t_s, t_e] of w samples,

      r_m = H(t_e) - H(t_s) + int (gamma x H) dt - int M_in dt = 0,

  H = I_sys gamma + J (w_l + w_r) e_y (``cio_jax.model.angular_momentum``),
  M_in = C_T sum (p_i x a_i) n_i^2 - C_Q sum s_i a_i n_i^2 (the mixer), integrals by
  the trapezoid rule.  The windows do not overlap; a window is used only if every
  sample in it is free flight.

Inputs are either measured rotor speeds (``inputs="speed"``: fit C_T, C_Q) or PWM
commands (``inputs="pwm"``: fit the per-rotor PWM -> thrust quadratic and C_Q; C_T
only scales speeds and is not identifiable from PWM, so it is held at the vehicle's
value and C_Q is effectively the ratio C_Q / C_T times it).  Optionally a first-order
motor lag tau between the logged input and the thrust (exact discretisation, applied
to n^2 or to the PWM thrust, by an associative scan).

The loss calls the model (``mixer_matrix``, ``pwm_to_thrust``, ``angular_momentum``)
with the candidate coefficients, and is minimised by optax L-BFGS (zoom line search)
inside ``lax.while_loop`` chunks: the optimiser loop is compiled, the Python loop
only advances a progress bar between chunks.  Weights are per-axis residual scales
re-estimated between rounds (iteratively reweighted least squares); samples whose
force residual is an outlier (a contact the log does not flag) are excluded with a
guard interval.  Standard errors come from the Hessian of the final weighted loss,
sigma^2 estimated from the residuals (sum of squares / (N - p)).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cio_jax.errors import CioError
from cio_jax.geometry import hover_speed
from cio_jax.io import FlightLog, require
from cio_jax.model import GRAVITY, PwmMap, VehicleConfig, angular_momentum, mixer_matrix, pwm_to_thrust


class SysidError(CioError):
    """The log cannot support the requested fit (names what is missing)."""


# PWM is normalised inside the fit, x = (pwm - PWM_CENTER) / PWM_HALF, for conditioning.
PWM_CENTER, PWM_HALF = 1500.0, 500.0


# --------------------------------------------------------------------------- options

@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Static fit settings (hashable: one compiled fitter per distinct value)."""

    inputs: str = "auto"            # "speed" | "pwm" | "auto" (speed if logged, else PWM)
    fit_cq: bool = True
    motor_lag: bool = False         # also fit a first-order motor time constant
    window: int = 10                # samples per moment window
    rounds: int = 3                 # reweighting / outlier rounds (>= 1)
    outlier_sigma: float = 5.0      # |r_f| > k sigma (robust) -> contact, excluded
    guard_s: float = 0.1            # exclusion guard around contacts / mode changes [s]
    min_input_frac: float = 0.2     # rotors below this fraction of hover (speed or thrust) -> not flying
    use_truth: bool = True          # exclude truth in_collision / floor_contact when present
    wheel_rate_span: int = 1        # encoder rate: central difference over +-span samples (wider: less
                                    # quantisation noise, more lag bias; 5 biases C_Q by ~0.1 %)
    max_iter: int = 300             # L-BFGS iterations per round
    chunk: int = 25                 # iterations per compiled chunk (progress granularity)
    gtol: float = 1e-9              # stop when |grad| (normalised loss) below this,
    ftol: float = 1e-15             # or when an iteration lowers the loss by less than ftol * loss

    def compile_key(self) -> "FitOptions":
        """The options the compiled functions depend on (others are host-side only)."""
        return FitOptions(fit_cq=self.fit_cq, motor_lag=self.motor_lag, window=self.window)

    def __post_init__(self):
        if self.inputs not in ("auto", "speed", "pwm"):
            raise SysidError(f"inputs: expected 'auto', 'speed' or 'pwm', got {self.inputs!r}")
        if self.window < 2:
            raise SysidError(f"window: expected >= 2 samples, got {self.window}")
        if self.rounds < 1:
            raise SysidError(f"rounds: expected >= 1, got {self.rounds}")


# --------------------------------------------------------------------------- data

class FitData(NamedTuple):
    """Arrays for the loss (a pytree; every field traced)."""

    accel: jnp.ndarray          # (E, T, 3) specific force
    inputs: jnp.ndarray         # (E, T, R) rotor speed [rev/s] or PWM [us]
    dt: jnp.ndarray             # (E, T) sample interval, dt[:, 0] = dt[:, 1]
    h: jnp.ndarray              # (E,) median sample interval (the motor-lag filter's step)
    mask_f: jnp.ndarray         # (E, T) float 0/1: free-flight samples
    dH: jnp.ndarray             # (E, W, 3) H(t_e) - H(t_s) + int gamma x H over each window
    mask_m: jnp.ndarray         # (E, W) float 0/1: windows entirely in free flight
    w_start: jnp.ndarray        # (W,) int window start indices
    sig_f: jnp.ndarray          # (3,) residual scales [N]
    sig_m: jnp.ndarray          # (3,) residual scales [N m s]


@dataclasses.dataclass
class Prepared:
    data: FitData
    inputs: str
    cfg: VehicleConfig
    params: Any
    flags: dict                 # counts of excluded samples by reason
    time: np.ndarray
    base_mask: np.ndarray       # (E, T) before outlier detection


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
    """(E, T) bool free-flight samples, and how many samples each rule removed."""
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


def prepare(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions()) -> Prepared:
    """Check the log and build the loss arrays (host side, once)."""
    require(log, "imu", purpose="thrust fitting")
    require(log, "rotor", purpose="thrust fitting")
    if cfg is None:
        if not log.vehicle_toml:
            raise SysidError("/@vehicle_toml: the log has no vehicle config and none was given; thrust fitting "
                             "needs the mass, inertia and rotor layout (--vehicle FILE)")
        cfg = log.vehicle()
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
        raise SysidError(f"no free-flight segment in the log ({flags['total']} samples; excluded: "
                         f"{reasons or 'none'}); thrust fitting needs flight without contact")
    p = cfg.params()
    dtn = np.diff(log.time, axis=1)
    dt = np.concatenate([dtn[:, :1], dtn], axis=1)
    starts = _windows(T, opts.window)
    w = opts.window
    dH = _momentum_windows(w)(p, jnp.asarray(log.gyro), jnp.asarray(_wheel_rate(log, opts.wheel_rate_span)),
                              jnp.asarray(dt), jnp.asarray(starts))
    mask_m = _window_mask(mask, starts, w)
    if opts.fit_cq and not mask_m.any():
        raise SysidError(f"no free-flight window of {w} samples ({w * float(np.median(dt)):.3g} s) for the moment "
                         "balance; C_Q needs longer free-flight segments (or fit_cq=False / --no-cq)")
    data = FitData(
        accel=jnp.asarray(log.accel), inputs=jnp.asarray(log.rotor_speed if inputs == "speed" else log.rotor_pwm),
        dt=jnp.asarray(dt), h=jnp.asarray(np.median(dt, axis=1)), mask_f=jnp.asarray(mask, dtype=jnp.float64), dH=dH,
        mask_m=jnp.asarray(mask_m, dtype=jnp.float64), w_start=jnp.asarray(starts),
        sig_f=jnp.ones(3), sig_m=jnp.ones(3))
    return Prepared(data, inputs, cfg, p, flags, log.time, mask)


# --------------------------------------------------------------------------- the model

def param_names(inputs: str, opts: FitOptions) -> tuple[str, ...]:
    names = ("C_T",) if inputs == "speed" else ("pwm_alpha", "pwm_beta", "pwm_gamma")
    if opts.fit_cq:
        names += ("C_Q",)
    if opts.motor_lag:
        names += ("tau",)
    return names


def _scales(cfg: VehicleConfig, inputs: str, opts: FitOptions) -> np.ndarray:
    """Reference magnitude of each parameter (u = theta / scale is O(1))."""
    t_h = cfg.total_mass * GRAVITY / cfg.n_rotors
    s = [cfg.c_t] if inputs == "speed" else [t_h, t_h, t_h]
    if opts.fit_cq:
        s.append(cfg.c_q)
    if opts.motor_lag:
        s.append(cfg.motor_time_constant)
    return np.asarray(s, dtype=np.float64)


def pwm_coeffs_from_normalised(alpha, beta, gamma):
    """(a, b, c) of T = a pwm^2 + b pwm + c from T = alpha x^2 + beta x + gamma, x = (pwm - 1500)/500."""
    c0, h = PWM_CENTER, PWM_HALF
    a = alpha / h**2
    b = beta / h - 2.0 * c0 * alpha / h**2
    c = alpha * c0**2 / h**2 - beta * c0 / h + gamma
    return a, b, c


def _theta(u: jnp.ndarray, scale: jnp.ndarray, opts: FitOptions) -> jnp.ndarray:
    th = u * scale
    if opts.motor_lag:  # tau = tau_ref * exp(u_tau): positive
        th = th.at[-1].set(scale[-1] * jnp.exp(u[-1] - 1.0))
    return th


def _lowpass(x: jnp.ndarray, h: jnp.ndarray, tau: jnp.ndarray) -> jnp.ndarray:
    """First-order lag tau x' = u - x along axis 1 of x (E, T, R), steady state at t_0.

    Exact for an input interpolated linearly between samples (first-order hold):
    x_k = a x_{k-1} + b0 u_k + b1 u_{k-1}, a = exp(-h/tau), b0 = 1 - tau (1 - a)/h,
    b1 = tau (1 - a)/h - a.  (A zero-order hold would add h/2 of lag to tau on
    smoothly varying commands.)  Uniform step h (E,) per episode.  Evaluated as a
    convolution with the impulse response (FFT): cheap to compile and to
    differentiate twice, O(T log T).
    """
    T = x.shape[1]
    k = jnp.arange(T, dtype=x.dtype)[None, :]                       # (1, T)
    hh = h[:, None]                                                 # (E, 1)
    a = jnp.exp(-hh / tau)
    g = tau * (1.0 - a) / hh
    b0, b1 = 1.0 - g, g - a
    c = a * b0 + b1
    resp = jnp.where(k == 0, b0, c * jnp.exp(-(k - 1.0) * hh / tau))  # (E, T) impulse response
    tail = c * jnp.exp(-k * hh / tau) / (1.0 - a)                   # response to the constant past u_0
    n = 2 * T
    conv = jnp.fft.irfft(jnp.fft.rfft(x, n=n, axis=1) * jnp.fft.rfft(resp, n=n, axis=1)[..., None], n=n, axis=1)
    return conv[:, :T] + tail[..., None] * x[:, :1]


def _split_theta(th: jnp.ndarray, inputs: str, opts: FitOptions, p) -> dict:
    i = 0
    out = {}
    if inputs == "speed":
        out["c_t"] = th[0]
        i = 1
    else:
        out["c_t"] = p.c_t
        out["pwm_coeffs"] = jnp.stack(pwm_coeffs_from_normalised(th[0], th[1], th[2]))
        i = 3
    out["c_q"] = th[i] if opts.fit_cq else p.c_q
    i += int(opts.fit_cq)
    if opts.motor_lag:
        out["tau"] = th[i]
    return out


def residuals(th: jnp.ndarray, data: FitData, p, inputs: str, opts: FitOptions):
    """(r_f (E, T, 3) [N], r_m (E, W, 3) [N m s]) for physical parameters ``th``."""
    parts = _split_theta(th, inputs, opts, p)
    q = p._replace(c_t=parts["c_t"], c_q=parts["c_q"],
                   **({"pwm_coeffs": parts["pwm_coeffs"]} if "pwm_coeffs" in parts else {}))
    if inputs == "speed":
        n2 = data.inputs**2
    else:
        n2 = pwm_to_thrust(q, data.inputs) / q.c_t                 # thrust per rotor as C_T n^2
    if opts.motor_lag:
        n2 = _lowpass(n2, data.h, parts["tau"])
    wrench = jnp.einsum("ij,etj->eti", mixer_matrix(q), n2)        # (E, T, 6): the model's mixer
    f_in, m_in = wrench[..., :3], wrench[..., 3:]
    r_f = p.total_mass * data.accel - f_in
    r_m = data.dH - _window_integral(m_in, data.dt, data.w_start, opts.window)
    return r_f, r_m


def _loss_terms(th, data, p, inputs, opts):
    """0.5 * weighted sum of squares (force samples and moment windows; the moment
    rows constrain C_T through the arms even when C_Q is held fixed)."""
    r_f, r_m = residuals(th, data, p, inputs, opts)
    lf = jnp.sum(data.mask_f[..., None] * (r_f / data.sig_f[None, None]) ** 2)
    lm = jnp.sum(data.mask_m[..., None] * (r_m / data.sig_m[None, None]) ** 2)
    return 0.5 * (lf + lm)


def _n_residuals(data: FitData) -> jnp.ndarray:
    return 3.0 * (jnp.sum(data.mask_f) + jnp.sum(data.mask_m))


class OptState(NamedTuple):
    u: jnp.ndarray
    opt: Any
    it: jnp.ndarray
    value: jnp.ndarray
    gnorm: jnp.ndarray
    dvalue: jnp.ndarray      # |loss decrease| of the last iteration (inf before the first)


@functools.lru_cache(maxsize=32)
def make_fitter(inputs: str, opts: FitOptions):
    """Compiled (init, run_chunk, hessian) for one static configuration.

    Cached: fitting another log of the same shapes reuses the compiled code, and
    every traced quantity (data, weights, masks, vehicle parameters) is an argument.
    ``opts`` should be ``FitOptions.compile_key()`` (only fit_cq, motor_lag and
    window reach the compiled code).
    """
    opts = opts.compile_key()
    solver = optax.lbfgs()

    def objective(u, data, p, scale):
        return _loss_terms(_theta(u, scale, opts), data, p, inputs, opts) / _n_residuals(data)

    def init(u, data, p, scale):
        f = lambda v: objective(v, data, p, scale)
        value, grad = jax.value_and_grad(f)(u)
        return OptState(u, solver.init(u), jnp.zeros((), jnp.int32), value, optax.tree.norm(grad),
                        jnp.asarray(jnp.inf, value.dtype))

    def run_chunk(st: OptState, data, p, scale, n_steps, gtol, ftol):
        f = lambda v: objective(v, data, p, scale)
        vg = optax.value_and_grad_from_state(f)

        def cond(c):
            st, i = c
            return ((i < n_steps) & (st.gnorm > gtol) & (st.dvalue > ftol * jnp.abs(st.value))
                    & jnp.isfinite(st.value))

        def body(c):
            st, i = c
            value, grad = vg(st.u, state=st.opt)
            upd, opt = solver.update(grad, st.opt, st.u, value=value, grad=grad, value_fn=f)
            u = optax.apply_updates(st.u, upd)
            value = optax.tree.get(opt, "value")
            g = optax.tree.get(opt, "grad")
            return OptState(u, opt, st.it + 1, value, optax.tree.norm(g), jnp.abs(st.value - value)), i + 1

        st, _ = jax.lax.while_loop(cond, body, (st, jnp.zeros((), jnp.int32)))
        return st

    def hessian(u, data, p, scale):
        """Hessian of the (unnormalised) loss in u, and d theta / d u (diagonal)."""
        h = jax.hessian(lambda v: _loss_terms(_theta(v, scale, opts), data, p, inputs, opts))(u)
        jac = jax.jacfwd(lambda v: _theta(v, scale, opts))(u)
        return h, jac

    def resid(th, data, p):
        return residuals(th, data, p, inputs, opts)

    return Fitter(jax.jit(init), jax.jit(run_chunk), jax.jit(hessian), jax.jit(resid),
                  jax.jit(jax.jacfwd(resid)))


class Fitter(NamedTuple):
    """The compiled functions of one static configuration (``make_fitter``)."""

    init: Callable
    run_chunk: Callable
    hessian: Callable
    residuals: Callable
    jacobian: Callable       # d(r_f, r_m)/d theta: (E, T, 3, P), (E, W, 3, P)


def _hac_meat(s: np.ndarray) -> np.ndarray:
    """sum_k s_k s_k^T + lag-1 cross terms along axis 1 of scores s (E, K, P)."""
    b = np.einsum("ekp,ekq->pq", s, s)
    c = np.einsum("ekp,ekq->pq", s[:, :-1], s[:, 1:])
    return b, c + c.T


def robust_covariance(cov: np.ndarray, jac, r_f, r_m, data: FitData) -> np.ndarray:
    """Sandwich covariance cov B cov with B the score covariance including lag-1
    correlations (truncated kernel; Newey-West weight 1/2 if that is not PSD).

    Consecutive moment windows share an end sample, so their residuals are
    negatively correlated; the white-noise Hessian alone overstates the C_Q variance.
    """
    J_f, J_m = (np.asarray(x) for x in jac)
    sf, sm = np.asarray(data.sig_f), np.asarray(data.sig_m)
    wf = np.asarray(data.mask_f)[..., None] / sf**2 * r_f                 # (E, T, 3)
    wm = np.asarray(data.mask_m)[..., None] / sm**2 * r_m
    s_f = np.einsum("etap,eta->etp", J_f, wf)
    s_m = np.einsum("ewap,ewa->ewp", J_m, wm)
    b0f, b1f = _hac_meat(s_f)
    b0m, b1m = _hac_meat(s_m)
    B = b0f + b0m + b1f + b1m
    if np.linalg.eigvalsh(0.5 * (B + B.T)).min() < 0:
        B = b0f + b0m + 0.5 * (b1f + b1m)
    return cov @ B @ cov


# --------------------------------------------------------------------------- results

@dataclasses.dataclass
class ThrustFit:
    inputs: str
    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]
    corr: np.ndarray
    residuals: dict[str, Any]
    samples: dict[str, int]
    closed_form: dict[str, Any] | None
    iterations: list[int]
    converged: bool
    loss_history: list[float]
    vehicle: VehicleConfig
    stderr_robust: dict = dataclasses.field(default_factory=dict)
    timing: dict = dataclasses.field(default_factory=dict)
    r_f: np.ndarray = dataclasses.field(repr=False, default=None)
    r_m: np.ndarray = dataclasses.field(repr=False, default=None)
    mask_f: np.ndarray = dataclasses.field(repr=False, default=None)
    mask_m: np.ndarray = dataclasses.field(repr=False, default=None)
    time: np.ndarray = dataclasses.field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {
            "inputs": self.inputs,
            "parameters": {k: {"value": self.values[k], "stderr": self.stderr[k],
                               **({"stderr_robust": self.stderr_robust[k]} if k in self.stderr_robust else {})}
                           for k in self.values},
            "correlation": {"names": list(self.names), "matrix": np.asarray(self.corr).tolist()},
            "residuals": self.residuals, "samples": self.samples, "closed_form": self.closed_form,
            "iterations": self.iterations, "converged": self.converged, "timing_s": self.timing,
        }

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)


# Floors of the residual scales (noise-free synthetic data would give 0): [N], [N m s].
SIGMA_FLOOR_F, SIGMA_FLOOR_M = 1e-6, 1e-8


def _robust_sigma(r: np.ndarray, m: np.ndarray, floor: float) -> np.ndarray:
    x = r[m.astype(bool)]
    if x.size == 0:
        return np.ones(r.shape[-1])
    s = 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)
    rms = np.sqrt(np.mean(x**2, axis=0))
    return np.maximum(np.maximum(s, 0.1 * rms), floor)


def _rms_sigma(r: np.ndarray, m: np.ndarray, dof_frac: float, floor: float) -> np.ndarray:
    x = r[m.astype(bool)]
    if x.size == 0:
        return np.ones(r.shape[-1])
    s = np.sqrt(np.sum(x**2, axis=0) / max(1.0, x.shape[0] * dof_frac))
    return np.maximum(s, floor)


def _physical(th: np.ndarray, names, inputs) -> dict[str, float]:
    out = dict(zip(names, (float(x) for x in th)))
    if inputs == "pwm":
        a, b, c = pwm_coeffs_from_normalised(out["pwm_alpha"], out["pwm_beta"], out["pwm_gamma"])
        out.update(pwm_a=float(a), pwm_b=float(b), pwm_c=float(c))
    return out


def fitted_vehicle(cfg: VehicleConfig, values: dict[str, float]) -> VehicleConfig:
    """The vehicle config with fitted coefficients (C_T, C_Q -> dimensionless C_p, C_q)."""
    ch = {}
    if "C_T" in values:
        ch["rotor_cp"] = values["C_T"] / (cfg.air_density * cfg.rotor_diameter**4)
    if "C_Q" in values:
        ch["rotor_cq"] = values["C_Q"] / (cfg.air_density * cfg.rotor_diameter**5)
    if "tau" in values:
        ch["motor_time_constant"] = values["tau"]
    if "pwm_a" in values:
        ch["pwm"] = PwmMap(values["pwm_a"], values["pwm_b"], values["pwm_c"], cfg.pwm.pwm_min, cfg.pwm.pwm_max)
    return cfg.replace(**ch) if ch else cfg


def closed_form(prep: Prepared, opts: FitOptions) -> np.ndarray | None:
    """Weighted linear least squares (numpy) for the linear case: speed inputs, no lag.

    Features from the mixer at unit coefficients: f_in = C_T F, M_in = C_T A + C_Q B.
    """
    if prep.inputs != "speed" or opts.motor_lag:
        return None
    d = prep.data
    p = prep.params
    one, zero = jnp.ones(()), jnp.zeros(())
    Wt = np.asarray(mixer_matrix(p._replace(c_t=one, c_q=zero)))     # per unit C_T
    Wq = np.asarray(mixer_matrix(p._replace(c_t=zero, c_q=one)))     # per unit C_Q
    n2 = np.asarray(d.inputs) ** 2
    dt = np.asarray(d.dt)
    starts, w = np.asarray(d.w_start), opts.window
    mf = np.asarray(d.mask_f).astype(bool)
    mm = np.asarray(d.mask_m).astype(bool)
    sf, sm = np.asarray(d.sig_f), np.asarray(d.sig_m)
    acc = np.asarray(d.accel)
    # force rows
    Ft = np.einsum("ij,etj->eti", Wt[:3], n2)[mf]                    # (N, 3)
    Fq = np.einsum("ij,etj->eti", Wq[:3], n2)[mf]
    y_f = (prep.cfg.total_mass * acc)[mf]
    # moment rows: int M_in over windows
    def wsum(x):
        return np.asarray(_window_integral(jnp.asarray(x), jnp.asarray(dt), jnp.asarray(starts), w))
    Mt = wsum(np.einsum("ij,etj->eti", Wt[3:], n2))[mm]
    Mq = wsum(np.einsum("ij,etj->eti", Wq[3:], n2))[mm]
    y_m = np.asarray(d.dH)[mm]
    cols_f = [Ft / sf] + ([Fq / sf] if opts.fit_cq else [])
    cols_m = [Mt / sm] + ([Mq / sm] if opts.fit_cq else [])
    X = np.concatenate([np.stack([c.ravel() for c in cols_f], -1), np.stack([c.ravel() for c in cols_m], -1)])
    y = np.concatenate([(y_f / sf).ravel(), (y_m / sm).ravel()])
    th, *_ = np.linalg.lstsq(X, y, rcond=None)
    return th


def fit_thrust(log: FlightLog, cfg: VehicleConfig | None = None, opts: FitOptions = FitOptions(),
               progress: Callable[[int, int, int, float], None] | None = None) -> ThrustFit:
    """Fit thrust/torque coefficients from the free-flight part of ``log``.

    ``progress(rounds_done, n_rounds, iterations, loss)`` is called between compiled
    chunks (the CLI drives a tqdm bar with it).
    """
    import time

    clock = time.perf_counter
    t_start = clock()
    prep = prepare(log, cfg, opts)
    t_prep = clock()
    cfg = prep.cfg
    inputs = prep.inputs
    names = param_names(inputs, opts)
    fitter = make_fitter(inputs, opts.compile_key())
    init, run_chunk, hess, resid = fitter.init, fitter.run_chunk, fitter.hessian, fitter.residuals
    scale = jnp.asarray(_scales(cfg, inputs, opts))
    u = jnp.ones(len(names))
    if inputs == "pwm":  # start from the vehicle's PWM map (in normalised form)
        pc = cfg.pwm
        x0 = np.array([-1.0, 0.0, 1.0])
        pw = PWM_CENTER + PWM_HALF * x0
        t0 = pc.a * pw**2 + pc.b * pw + pc.c
        abc = np.linalg.solve(np.stack([x0**2, x0, np.ones(3)], -1), t0)
        u = u.at[:3].set(jnp.asarray(abc) / scale[:3])
    if opts.motor_lag:
        u = u.at[-1].set(1.0)  # tau = tau_ref
    data = prep.data
    p = prep.params
    # initial weights: data scales
    r_f0, r_m0 = (np.asarray(x) for x in resid(_theta(u, scale, opts), data, p))
    data = data._replace(sig_f=jnp.asarray(_robust_sigma(r_f0, np.asarray(data.mask_f), SIGMA_FLOOR_F)),
                         sig_m=jnp.asarray(_robust_sigma(r_m0, np.asarray(data.mask_m), SIGMA_FLOOR_M)))
    dt_med = float(np.median(np.asarray(data.dt)))
    guard = int(round(opts.guard_s / dt_med))
    done, iters, history = 0, [], []
    converged = False
    mask_base = prep.base_mask
    for rnd in range(opts.rounds):
        st = init(u, data, p, scale)
        n_it = 0
        while n_it < opts.max_iter:
            st = run_chunk(st, data, p, scale, jnp.asarray(min(opts.chunk, opts.max_iter - n_it), jnp.int32),
                           jnp.asarray(opts.gtol), jnp.asarray(opts.ftol))
            k = int(st.it) - n_it
            n_it = int(st.it)
            done += k
            history.append(float(st.value))
            if progress is not None:
                progress(rnd, opts.rounds, done, float(st.value))
            if not np.isfinite(float(st.value)):
                raise SysidError(f"round {rnd}: the loss became non-finite; check the log's units "
                                 "(rotor speed in rev/s, accel in m/s^2)")
            stalled = float(st.dvalue) <= opts.ftol * abs(float(st.value))
            if float(st.gnorm) <= opts.gtol or stalled or k == 0:
                break
        converged = float(st.gnorm) <= opts.gtol or float(st.dvalue) <= opts.ftol * abs(float(st.value))
        iters.append(n_it)
        if progress is not None:
            progress(rnd + 1, opts.rounds, done, float(st.value))
        u = st.u
        th = _theta(u, scale, opts)
        r_f, r_m = (np.asarray(x) for x in resid(th, data, p))
        if rnd == opts.rounds - 1:
            break
        # reweight and exclude force outliers (contacts the log does not flag)
        mf = np.asarray(data.mask_f).astype(bool)
        sig = _robust_sigma(r_f, mf, SIGMA_FLOOR_F)
        out = (np.abs(r_f) > opts.outlier_sigma * sig).any(-1)
        bad = _dilate(out, guard) | ~mask_base
        mf_new = ~bad
        if not mf_new.any():
            raise SysidError("outlier detection removed every sample: the force residual is not "
                             "consistent with free flight anywhere (wrong units or vehicle?)")
        mm_new = _window_mask(mf_new, np.asarray(data.w_start), opts.window)
        sig_m = _robust_sigma(r_m, np.asarray(data.mask_m), SIGMA_FLOOR_M)
        data = data._replace(mask_f=jnp.asarray(mf_new, dtype=jnp.float64),
                             mask_m=jnp.asarray(mm_new, dtype=jnp.float64),
                             sig_f=jnp.asarray(sig), sig_m=jnp.asarray(sig_m))
    t_opt = clock()
    data_fit = data  # the weights of the final round (the closed-form check uses them)
    # final residual scales: sum of squares / (N - p), per axis
    mf, mm = np.asarray(data.mask_f).astype(bool), np.asarray(data.mask_m).astype(bool)
    n_f, n_m = int(mf.sum()), int(mm.sum())
    n_res = 3 * (n_f + n_m)
    dof = max(1e-9, 1.0 - len(names) / max(1, n_res))
    data = data._replace(sig_f=jnp.asarray(_rms_sigma(r_f, mf, dof, SIGMA_FLOOR_F)), sig_m=jnp.asarray(_rms_sigma(r_m, mm, dof, SIGMA_FLOOR_M)))
    th = np.asarray(th)
    Hu, jac = (np.asarray(x) for x in hess(u, data, p, scale))
    try:
        cov = jac @ np.linalg.inv(Hu) @ jac.T
    except np.linalg.LinAlgError:
        cov = np.full_like(Hu, np.nan)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    corr = cov / np.outer(se, se) if np.all(se > 0) else np.full_like(cov, np.nan)
    values = _physical(th, names, inputs)
    stderr = dict(zip(names, (float(s) for s in se)))
    cov_rob = robust_covariance(cov, fitter.jacobian(jnp.asarray(th), data, p), r_f, r_m, data)
    stderr_robust = dict(zip(names, (float(s) for s in np.sqrt(np.clip(np.diag(cov_rob), 0, None)))))
    if inputs == "pwm":  # propagate to (a, b, c): linear map of (alpha, beta, gamma)
        J = np.array([pwm_coeffs_from_normalised(*e) for e in np.eye(3)]).T  # (3 abc, 3 alpha beta gamma)
        cabc = J @ cov[:3, :3] @ J.T
        for k, s in zip(("pwm_a", "pwm_b", "pwm_c"), np.sqrt(np.clip(np.diag(cabc), 0, None))):
            stderr[k] = float(s)
    t_hess = clock()
    cf = None
    th_cf = closed_form(PreparedView(prep, data_fit), opts)
    if th_cf is not None:
        rel = np.abs(th - th_cf) / np.maximum(np.abs(th_cf), 1e-300)
        cf = {"values": dict(zip(names, (float(x) for x in th_cf))),
              "max_rel_diff": float(rel.max()),
              "max_diff_in_stderr": float(np.max(np.abs(th - th_cf) / np.where(se > 0, se, np.inf)))}
    res = {
        "force_rms_N": [float(x) for x in np.sqrt(np.mean(r_f[mf] ** 2, axis=0))],
        "force_mean_N": [float(x) for x in np.mean(r_f[mf], axis=0)],
        "moment_window_rms_Nms": [float(x) for x in np.sqrt(np.mean(r_m[mm] ** 2, axis=0))] if n_m else None,
        "moment_rms_Nm": ([float(x) for x in np.sqrt(np.mean(r_m[mm] ** 2, axis=0)) / (opts.window * dt_med)]
                          if n_m else None),
        "window_s": opts.window * dt_med,
    }
    t_end = clock()
    timing = {"prepare_s": t_prep - t_start, "optimise_s": t_opt - t_prep, "hessian_s": t_hess - t_opt,
              "closed_form_and_report_s": t_end - t_hess, "total_s": t_end - t_start}
    samples = dict(prep.flags)
    samples["used force samples"] = n_f
    samples["used moment windows"] = n_m
    samples["excluded as contact outliers"] = int((prep.base_mask & ~mf).sum())
    return ThrustFit(inputs, names, values, stderr, corr, res, samples, cf, iters, converged, history,
                     fitted_vehicle(cfg, values), stderr_robust=stderr_robust, timing=timing, r_f=r_f, r_m=r_m, mask_f=mf, mask_m=mm, time=prep.time)


class PreparedView:
    """A Prepared with the final data (weights, masks) swapped in."""

    def __init__(self, prep: Prepared, data: FitData):
        self.__dict__.update(prep.__dict__)
        self.data = data
