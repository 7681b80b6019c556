"""Steady-state output variance of a discrete SISO LTI system driven by white noise
(paper Appendix A.1, eqs. 18-22).

    x[k+1] = A x[k] + b xi[k],        e[k] = c x[k] + d xi[k]            (18)
    X = A X A^T + b V b^T                                                 (21)
    sigma^2 = c X c^T + V d^2                                             (22)

(22) also needs E{x[k] xi[k]} = 0, which holds because x[k] depends on xi[j<k] only
(19).  Everything here is plain jax.numpy, differentiable, with no jit and no global
flag: call it with float64 inputs (``jax_enable_x64`` or ``with jax.enable_x64(True):``)
-- variances at the LSB scale (q^2/12 ~ 1e-7 rad^2 at 12 bit) need it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax


class LTISystem(NamedTuple):
    """A discrete single-input single-output state-space model (18).

    ``A``: (n, n), ``b``: (n,), ``c``: (n,), ``d``: () -- all arrays (traced)."""

    A: jnp.ndarray
    b: jnp.ndarray
    c: jnp.ndarray
    d: jnp.ndarray


def series(first: LTISystem, second: LTISystem) -> LTISystem:
    """The series connection ``second(first(u))`` as one state-space model.

    State (x1, x2):  x1+ = A1 x1 + b1 u,  y1 = c1 x1 + d1 u,
                     x2+ = A2 x2 + b2 y1,  y = c2 x2 + d2 y1.

    Args:
        first: the system applied first.
        second: the system applied to its output.

    Returns:
        The combined ``LTISystem`` (state (x1, x2)).
    """
    A1, b1, c1, d1 = first
    A2, b2, c2, d2 = second
    n1, n2 = A1.shape[-1], A2.shape[-1]
    top = jnp.concatenate([A1, jnp.zeros((n1, n2), A1.dtype)], axis=1)
    bot = jnp.concatenate([jnp.outer(b2, c1), A2], axis=1)
    A = jnp.concatenate([top, bot], axis=0)
    b = jnp.concatenate([b1, b2 * d1])
    c = jnp.concatenate([d2 * c1, c2])
    d = d2 * d1
    return LTISystem(A, b, c, d)


def spectral_radius(A: jnp.ndarray) -> jnp.ndarray:
    """max |eig(A)|; the steady state (21) exists iff it is < 1.

    Args:
        A: state matrix (n, n).

    Returns:
        max |eig(A)| (a scalar array).
    """
    return jnp.max(jnp.abs(jnp.linalg.eigvals(A)))


def is_stable(sys: LTISystem) -> jnp.ndarray:
    """Status flag (bool array): the steady-state variance exists.  Not
    differentiable (eigvals); use it as a check, not inside a loss.

    Args:
        sys: the discrete system (``LTISystem``).

    Returns:
        A bool array: whether the steady-state variance exists.
    """
    return spectral_radius(sys.A) < 1.0


def solve_discrete_lyapunov(A: jnp.ndarray, Q: jnp.ndarray, method: str = "kron",
                            doubling_steps: int = 64) -> jnp.ndarray:
    """Solve X = A X A^T + Q for stable A.

    ``method="kron"``: the vec form (I - A (x) A) vec X = vec Q, one dense linear
    solve of size n^2 (exact, differentiable through ``jnp.linalg.solve``; for the
    n <= 4 systems of this package it is the cheapest and most accurate choice).
    ``method="doubling"``: X = sum_k A^k Q A^kT summed by squaring,
    X_{j+1} = X_j + A_j X_j A_j^T, A_{j+1} = A_j^2, a fixed ``doubling_steps`` times
    (covers 2^64 terms: any rho(A) < 1 - 1e-15); scales as n^3 per step.

    For unstable A the result is meaningless: check ``is_stable`` (a status flag,
    never a NaN that spreads).

    Args:
        A: state matrix (n, n).
        Q: input covariance (n, n).
        method: "kron" (one dense solve) or "doubling".
        doubling_steps: squarings of the doubling method.

    Returns:
        X (n, n).
    """
    n = A.shape[-1]
    Q = 0.5 * (Q + Q.T)
    if method == "kron":
        M = jnp.eye(n * n, dtype=A.dtype) - jnp.kron(A, A)
        X = jnp.linalg.solve(M, Q.reshape(n * n)).reshape(n, n)
    elif method == "doubling":
        def body(_, carry):
            X, Ak = carry
            return X + Ak @ X @ Ak.T, Ak @ Ak
        X, _ = lax.fori_loop(0, doubling_steps, body, (Q, A))
    else:
        raise ValueError(f"method: expected 'kron' or 'doubling', got {method!r}")
    return 0.5 * (X + X.T)


def steady_state_covariance(sys: LTISystem, V, method: str = "kron") -> jnp.ndarray:
    """X of (21) for white input of variance V.

    Args:
        sys: the discrete system (``LTISystem``).
        V: variance of the white input.
        method: "kron" (one dense solve) or "doubling".

    Returns:
        X (n, n).
    """
    V = jnp.asarray(V, sys.A.dtype)
    return solve_discrete_lyapunov(sys.A, V * jnp.outer(sys.b, sys.b), method=method)


def output_variance(sys: LTISystem, V, method: str = "kron") -> jnp.ndarray:
    """sigma^2 = c X c^T + V d^2 (22) for white input of variance V.

    Args:
        sys: the discrete system (``LTISystem``).
        V: variance of the white input.
        method: "kron" (one dense solve) or "doubling".

    Returns:
        sigma^2 of the output.
    """
    V = jnp.asarray(V, sys.A.dtype)
    X = steady_state_covariance(sys, V, method=method)
    return sys.c @ X @ sys.c + V * sys.d**2


def noise_gain(sys: LTISystem, method: str = "kron") -> jnp.ndarray:
    """Output variance per unit white-input variance = sum_k h[k]^2 (the squared
    H2 norm of the impulse response).

    Args:
        sys: the discrete system (``LTISystem``).
        method: "kron" (one dense solve) or "doubling".

    Returns:
        sum_k h[k]^2 (output variance per unit input variance).
    """
    return output_variance(sys, 1.0, method=method)


def impulse_response(sys: LTISystem, length: int) -> jnp.ndarray:
    """h[0] = d, h[k] = c A^(k-1) b, k = 1..length-1 (``length`` static).

    Args:
        sys: the discrete system (``LTISystem``).
        length: impulse-response length (static).

    Returns:
        h (length,).
    """
    def step(x, _):
        return sys.A @ x, sys.c @ x
    _, tail = lax.scan(step, sys.b, None, length=length - 1)
    return jnp.concatenate([sys.d[None], tail])


__all__ = [
    "LTISystem",
    "series",
    "spectral_radius",
    "is_stable",
    "solve_discrete_lyapunov",
    "steady_state_covariance",
    "output_variance",
    "noise_gain",
    "impulse_response",
]
