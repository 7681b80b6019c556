"""Thrust fit, the model: parameter vector, residuals of the force and moment balances,
the loss, the fitted vehicle, and the closed-form check of the linear case."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np

from cio_jax.model import GRAVITY, PhysicsWarning, PwmMap, VehicleConfig, mixer_matrix, pwm_to_thrust
from cio_jax.sysid._prepare import _window_integral
from cio_jax.sysid._types import PWM_CENTER, PWM_HALF, FitData, FitOptions, Prepared

# Reference magnitudes of the nuisance parameters (u = theta / scale is O(1)).
BIAS_SCALE = 0.05     # accelerometer bias [m/s^2]
COM_SCALE = 0.01      # CoM offset [m]


def bias_axes(inputs: str, opts: FitOptions | None = None) -> tuple[int, ...]:
    """Axes of the per-episode accelerometer bias: with PWM inputs the PWM map's
    constant term (N_rotors x c along body z) cannot be told from a z bias; axes in
    ``opts.bias_fixed`` (the identifiability rule's) are held at 0."""
    ax = (0, 1, 2) if inputs == "speed" else (0, 1)
    fixed = opts.bias_fixed if opts is not None else ()
    return tuple(a for a in ax if a not in fixed)


def layout(inputs: str, opts: FitOptions, n_episodes: int = 1) -> dict[str, slice]:
    """Where each group of parameters sits in theta."""
    out, i = {}, 0

    def put(name, k):
        nonlocal i
        out[name] = slice(i, i + k)
        i += k

    put("core", 0 if opts.hold_core else (1 if inputs == "speed" else 3))
    if opts.fit_cq and not opts.force_only:
        put("C_Q", 1)
    if opts.motor_lag:
        put("tau", 1)
    if opts.com_offset:
        put("com", 2)
    if opts.accel_bias and bias_axes(inputs, opts):
        put("bias", n_episodes * len(bias_axes(inputs, opts)))
    out["n"] = slice(0, i)
    return out


def param_names(inputs: str, opts: FitOptions, n_episodes: int = 1) -> tuple[str, ...]:
    lay = layout(inputs, opts, n_episodes)
    names = () if opts.hold_core else (("C_T",) if inputs == "speed" else ("pwm_alpha", "pwm_beta", "pwm_gamma"))
    if "C_Q" in lay:
        names += ("C_Q",)
    if "tau" in lay:
        names += ("tau",)
    if "com" in lay:
        names += ("com_x", "com_y")
    if "bias" in lay:
        names += tuple(f"bias_{'xyz'[a]}[{e}]" for e in range(n_episodes) for a in bias_axes(inputs, opts))
    return names


def _scales(cfg: VehicleConfig, inputs: str, opts: FitOptions, n_episodes: int = 1) -> np.ndarray:
    """Reference magnitude of each parameter (u = theta / scale is O(1))."""
    lay = layout(inputs, opts, n_episodes)
    t_h = cfg.total_mass * GRAVITY / cfg.n_rotors
    s = [] if opts.hold_core else ([cfg.c_t] if inputs == "speed" else [t_h, t_h, t_h])
    if "C_Q" in lay:
        s.append(cfg.c_q)
    if "tau" in lay:
        s.append(cfg.motor_time_constant)
    if "com" in lay:
        s += [COM_SCALE, COM_SCALE]
    if "bias" in lay:
        s += [BIAS_SCALE] * (lay["bias"].stop - lay["bias"].start)
    return np.asarray(s, dtype=np.float64)


def pwm_coeffs_from_normalised(alpha, beta, gamma):
    """(a, b, c) of T = a pwm^2 + b pwm + c from T = alpha x^2 + beta x + gamma,
    x = (pwm - 1500)/500.

    Args:
        alpha, beta, gamma: the normalised coefficients [N].

    Returns:
        ``(a, b, c)`` in N/us^2, N/us, N.
    """
    c0, h = PWM_CENTER, PWM_HALF
    a = alpha / h**2
    b = beta / h - 2.0 * c0 * alpha / h**2
    c = alpha * c0**2 / h**2 - beta * c0 / h + gamma
    return a, b, c


def _theta(u: jnp.ndarray, scale: jnp.ndarray, opts: FitOptions, inputs: str = "speed") -> jnp.ndarray:
    th = u * scale
    if opts.motor_lag:  # tau = tau_ref * exp(u_tau): positive
        i = layout(inputs, opts)["tau"].start
        th = th.at[i].set(scale[i] * jnp.exp(u[i] - 1.0))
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


def _split_theta(th: jnp.ndarray, inputs: str, opts: FitOptions, p, n_episodes: int = 1) -> dict:
    lay = layout(inputs, opts, n_episodes)
    out = {}
    if opts.hold_core:
        out["c_t"] = p.c_t
        if inputs == "pwm":
            out["pwm_coeffs"] = p.pwm_coeffs
    elif inputs == "speed":
        out["c_t"] = th[0]
    else:
        out["c_t"] = p.c_t
        out["pwm_coeffs"] = jnp.stack(pwm_coeffs_from_normalised(th[0], th[1], th[2]))
    out["c_q"] = th[lay["C_Q"].start] if "C_Q" in lay else p.c_q
    if "tau" in lay:
        out["tau"] = th[lay["tau"].start]
    if "com" in lay:
        out["com"] = th[lay["com"]]
    if "bias" in lay:
        ax = bias_axes(inputs, opts)
        b = th[lay["bias"]].reshape(n_episodes, len(ax))
        out["bias"] = jnp.zeros((n_episodes, 3), th.dtype).at[:, jnp.asarray(ax)].set(b)
    return out


def residuals(th: jnp.ndarray, data: FitData, p, inputs: str, opts: FitOptions):
    """(r_f (E, T, 3) [N], r_m (E, W, 3) [N m s]) for physical parameters ``th``.

    r_f = m_t (a - b_e) - f_in (b_e: episode e's accelerometer bias, when fitted);
    with a CoM offset c = (c_x, c_y, 0) from the rotor table's origin the moment about
    the CoM is M_in - c x f_in."""
    E = data.accel.shape[0]
    parts = _split_theta(th, inputs, opts, p, E)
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
    if "com" in parts:
        c = jnp.concatenate([parts["com"], jnp.zeros((1,), th.dtype)])
        m_in = m_in - jnp.cross(jnp.broadcast_to(c, f_in.shape), f_in)
    acc = data.accel - parts["bias"][:, None, :] if "bias" in parts else data.accel
    r_f = p.total_mass * acc - f_in
    r_m = data.dH - _window_integral(m_in, data.dt, data.w_start, opts.window)
    return r_f, r_m


def _loss_terms(th, data, p, inputs, opts):
    """0.5 * weighted sum of squares (force samples and moment windows; the moment
    rows constrain C_T through the arms even when C_Q is held fixed)."""
    r_f, r_m = residuals(th, data, p, inputs, opts)
    lf = jnp.sum(data.mask_f[..., None] * (r_f / data.sig_f[None, None]) ** 2)
    if opts.force_only:
        return 0.5 * lf
    lm = jnp.sum(data.mask_m[..., None] * (r_m / data.sig_m[None, None]) ** 2)
    return 0.5 * (lf + lm)


def _n_residuals(data: FitData, opts: FitOptions | None = None) -> jnp.ndarray:
    if opts is not None and opts.force_only:
        return 3.0 * jnp.sum(data.mask_f)
    return 3.0 * (jnp.sum(data.mask_f) + jnp.sum(data.mask_m))


def _physical(th: np.ndarray, names, inputs) -> dict[str, float]:
    out = dict(zip(names, (float(x) for x in th)))
    if inputs == "pwm" and "pwm_alpha" in out:
        a, b, c = pwm_coeffs_from_normalised(out["pwm_alpha"], out["pwm_beta"], out["pwm_gamma"])
        out.update(pwm_a=float(a), pwm_b=float(b), pwm_c=float(c))
    return out


def fitted_vehicle(cfg: VehicleConfig, values: dict[str, float]) -> VehicleConfig:
    """The vehicle config with fitted coefficients (C_T, C_Q -> dimensionless C_p, C_q).

    Args:
        cfg: the vehicle config.
        values: what should be written (``C_T``, ``C_Q``, ``tau``, ``pwm_a/b/c``;
            ``fit_thrust`` leaves out a C_Q that is not positive or not identified).

    Returns:
        The updated ``VehicleConfig`` (``cfg`` when there is nothing to write).
    """
    ch = {}
    if "C_T" in values:
        ch["rotor_cp"] = values["C_T"] / (cfg.air_density * cfg.rotor_diameter**4)
    if "C_Q" in values:
        ch["rotor_cq"] = values["C_Q"] / (cfg.air_density * cfg.rotor_diameter**5)
    if "tau" in values:
        ch["motor_time_constant"] = values["tau"]
    if "pwm_a" in values:
        ch["pwm"] = PwmMap(values["pwm_a"], values["pwm_b"], values["pwm_c"], cfg.pwm.pwm_min, cfg.pwm.pwm_max)
    if not ch:
        return cfg
    with warnings.catch_warnings():
        # the fitted config's own checks (thrust-to-weight) are the fit's plausibility checks
        # (``_ident.plausibility``), reported as about the fitted config, not the log's
        warnings.simplefilter("ignore", PhysicsWarning)
        return cfg.replace(**ch)


def closed_form(prep: Prepared, opts: FitOptions) -> np.ndarray | None:
    """Weighted linear least squares (numpy) for the linear case: speed inputs, no
    lag, no CoM offset (bilinear in C_T and c).

    Features from the mixer at unit coefficients: f_in = C_T F, M_in = C_T A + C_Q B;
    a per-episode bias b_e enters the force rows as -m_t b_e.

    Args:
        prep: the prepared fit (its final weights and masks).
        opts: the fit's options.

    Returns:
        The parameter vector in the fit's layout, or None when the case is not linear.
    """
    if prep.inputs != "speed" or opts.motor_lag or opts.com_offset:
        return None
    hold = opts.hold_core
    d = prep.data
    p = prep.params
    fit_cq = opts.fit_cq and not opts.force_only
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
    E = acc.shape[0]
    m = prep.cfg.total_mass
    # force rows
    Ft = np.einsum("ij,etj->eti", Wt[:3], n2)[mf]                    # (N, 3)
    Fq = np.einsum("ij,etj->eti", Wq[:3], n2)[mf]
    y_f = (m * acc)[mf]
    if hold:                                  # C_T held at the config's: its rows move to the data side
        y_f = y_f - float(p.c_t) * Ft
    cols_f = ([] if hold else [Ft / sf]) + ([Fq / sf] if fit_cq else [])
    if opts.accel_bias:
        ep = np.broadcast_to(np.arange(E)[:, None], mf.shape)[mf]     # (N,) episode of each row
        for e in range(E):
            for a in bias_axes(prep.inputs, opts):
                col = np.zeros_like(Ft)
                col[ep == e, a] = -m
                cols_f.append(col / sf)
    if not cols_f:
        return np.zeros(0)
    X = np.stack([c.ravel() for c in cols_f], -1)
    y = (y_f / sf).ravel()
    if not opts.force_only:
        def wsum(x):
            return np.asarray(_window_integral(jnp.asarray(x), jnp.asarray(dt), jnp.asarray(starts), w))
        Mt = wsum(np.einsum("ij,etj->eti", Wt[3:], n2))[mm]
        Mq = wsum(np.einsum("ij,etj->eti", Wq[3:], n2))[mm]
        y_m = np.asarray(d.dH)[mm]
        if hold:
            y_m = y_m - float(p.c_t) * Mt
        cols_m = ([] if hold else [Mt / sm]) + ([Mq / sm] if fit_cq else [])
        cols_m += [np.zeros_like(Mt)] * (len(cols_f) - len(cols_m))
        X = np.concatenate([X, np.stack([c.ravel() for c in cols_m], -1)])
        y = np.concatenate([y, (y_m / sm).ravel()])
    th, *_ = np.linalg.lstsq(X, y, rcond=None)
    return th
