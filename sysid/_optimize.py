"""Thrust fit, the optimiser: compiled optax L-BFGS chunks and the reweighting rounds."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cio_jax.sysid._model import _loss_terms, _n_residuals, _theta, residuals
from cio_jax.sysid._prepare import _dilate, _window_mask
from cio_jax.sysid._stats import SIGMA_FLOOR_F, SIGMA_FLOOR_M, _robust_sigma
from cio_jax.sysid._types import FitOptions, Prepared, SysidError


class OptState(NamedTuple):
    u: jnp.ndarray
    opt: Any
    it: jnp.ndarray
    value: jnp.ndarray
    gnorm: jnp.ndarray
    dvalue: jnp.ndarray      # |loss decrease| of the last iteration (inf before the first)


@functools.lru_cache(maxsize=32)
def make_fitter(inputs: str, opts: FitOptions):
    """The compiled functions of one static configuration.

    Cached: fitting another log of the same shapes reuses the compiled code, and
    every traced quantity (data, weights, masks, vehicle parameters) is an
    argument.  Only ``opts.compile_key()`` (fit_cq, motor_lag, window, force_only,
    accel_bias, com_offset, bias_fixed, hold_core) reaches the compiled code.

    Args:
        inputs: ``"speed"`` or ``"pwm"``.
        opts: the fit's options.

    Returns:
        The ``Fitter`` (jitted init, run_chunk, hessian, residuals, jacobian).
    """
    opts = opts.compile_key()
    solver = optax.lbfgs()

    def objective(u, data, p, scale):
        return _loss_terms(_theta(u, scale, opts, inputs), data, p, inputs, opts) / _n_residuals(data, opts)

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
        h = jax.hessian(lambda v: _loss_terms(_theta(v, scale, opts, inputs), data, p, inputs, opts))(u)
        jac = jax.jacfwd(lambda v: _theta(v, scale, opts, inputs))(u)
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



def run_rounds(prep: Prepared, fitter: Fitter, u, scale, opts: FitOptions, progress=None):
    """Iteratively reweighted rounds of compiled L-BFGS.  Between rounds the residual
    scales are re-estimated and force outliers (a contact the log does not flag) are
    excluded with a guard interval.  Returns (u, data, r_f, r_m, iterations, history,
    converged)."""
    data, p = prep.data, prep.params
    kopts = opts.compile_key()
    r_f0, r_m0 = (np.asarray(x) for x in fitter.residuals(_theta(u, scale, kopts, prep.inputs), data, p))
    data = data._replace(sig_f=jnp.asarray(_robust_sigma(r_f0, np.asarray(data.mask_f), SIGMA_FLOOR_F)),
                         sig_m=jnp.asarray(_robust_sigma(r_m0, np.asarray(data.mask_m), SIGMA_FLOOR_M)))
    dt_med = float(np.median(np.asarray(data.dt)))
    guard = int(round(opts.guard_s / dt_med))
    done, iters, history = 0, [], []
    converged = False
    for rnd in range(opts.rounds):
        st = fitter.init(u, data, p, scale)
        n_it = 0
        while n_it < opts.max_iter:
            st = fitter.run_chunk(st, data, p, scale, jnp.asarray(min(opts.chunk, opts.max_iter - n_it), jnp.int32),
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
        th = _theta(u, scale, kopts, prep.inputs)
        r_f, r_m = (np.asarray(x) for x in fitter.residuals(th, data, p))
        if rnd == opts.rounds - 1:
            break
        mf = np.asarray(data.mask_f).astype(bool)
        sig = _robust_sigma(r_f, mf, SIGMA_FLOOR_F)
        out = (np.abs(r_f) > opts.outlier_sigma * sig).any(-1)
        bad = _dilate(out, guard) | ~prep.base_mask
        mf_new = ~bad
        if not mf_new.any():
            raise SysidError("outlier detection removed every sample: the force residual is not "
                             "consistent with free flight anywhere (wrong units or vehicle?)")
        mm_new = _window_mask(mf_new, np.asarray(data.w_start), opts.window)
        sig_m = _robust_sigma(r_m, np.asarray(data.mask_m), SIGMA_FLOOR_M)
        data = data._replace(mask_f=jnp.asarray(mf_new, dtype=jnp.float64),
                             mask_m=jnp.asarray(mm_new, dtype=jnp.float64),
                             sig_f=jnp.asarray(sig), sig_m=jnp.asarray(sig_m))
    return u, data, r_f, r_m, iters, history, converged
