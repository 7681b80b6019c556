"""Thrust-stand fits: PWM -> thrust and rotor speed -> thrust.

For the Crazyflie 2.1 stand sweeps (docs/sysid.md, "Real data: Crazyflie 2.1 thrust stand";
columns ``weight[g], pwm, vbat[V], rpm1..rpm4, v[V], i[A], p[W]``; MIT licence):
the load cell reads the whole vehicle's thrust as a mass in grams, the four motors
run at the same ``pwm`` command (the Crazyflie's 16-bit motor command 0..65535, not
microseconds), and ``rpm1..4`` are the measured motor speeds.

- tare: the median load-cell reading at pwm = 0 with all rpm = 0 is subtracted;
- steady samples only: pwm unchanged for the last ``settle`` samples, every rpm > 0
  (the stand's load cell and speed readings lag each step);
- PWM map, per rotor: T_i = a pwm^2 + b pwm + c, with T_i = thrust / n_rotors;
- speed map: thrust = C_T sum_i n_i^2, n_i = rpm_i / 60 [rev/s] (through the origin).

Both are linear least squares; each is solved in closed form and, as a check, by
optax L-BFGS on the normalised problem (they agree to ~1e-9 relative).  Standard
errors: s^2 (X^T X)^-1 with s^2 = RSS / (N - p).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cio_jax.io import read_csv_columns
from cio_jax.sysid._ident import RHO_COLLINEAR, information
from cio_jax.sysid._types import SysidError

G_TO_N = 9.81e-3


def read_thrust_stand(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a thrust-stand CSV.

    Args:
        path: the CSV.

    Returns:
        Column name -> values (``cio_jax.io.read_csv_columns``).
    """
    return read_csv_columns(path)


@dataclasses.dataclass
class LinearFit:
    names: tuple[str, ...]
    values: np.ndarray
    stderr: np.ndarray
    rms: float
    n: int
    gd_values: np.ndarray
    gd_max_rel_diff: float
    residuals: np.ndarray = dataclasses.field(repr=False)
    x: np.ndarray = dataclasses.field(repr=False)
    y: np.ndarray = dataclasses.field(repr=False)
    identifiability: dict = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"parameters": {k: {"value": float(v), "stderr": float(s)}
                               for k, v, s in zip(self.names, self.values, self.stderr)},
                "residual_rms_N": self.rms, "n_samples": self.n, "optax_max_rel_diff": self.gd_max_rel_diff,
                "identifiability": self.identifiability}


@dataclasses.dataclass
class StandFit:
    """The two fits of one thrust-stand file (``fit_thrust_stand``); ``as_dict`` is its JSON report."""

    source: str
    tare_g: float
    pwm: LinearFit
    speed: LinearFit
    n_rotors: int

    def as_dict(self) -> dict:
        return {"source": self.source, "tare_g": self.tare_g, "n_rotors": self.n_rotors,
                "pwm_to_thrust_per_rotor": {"model": "T_i = a pwm^2 + b pwm + c [N], pwm in the log's units",
                                            **self.pwm.as_dict()},
                "speed_to_thrust": {"model": "thrust = C_T sum_i n_i^2, n in rev/s", **self.speed.as_dict()}}


@functools.lru_cache(maxsize=8)
def _lbfgs_quadratic(k: int, iters: int = 200):
    """Compiled L-BFGS for min 0.5 u^T A u - b^T u (k parameters): one compile per k."""
    solver = optax.lbfgs()

    def run(A, b):
        f = lambda u: 0.5 * u @ A @ u - b @ u
        vg = optax.value_and_grad_from_state(f)

        def body(c):
            u, st, i, _ = c
            v, g = vg(u, state=st)
            upd, st = solver.update(g, st, u, value=v, grad=g, value_fn=f)
            u = optax.apply_updates(u, upd)
            return u, st, i + 1, optax.tree.norm(optax.tree.get(st, "grad"))

        u0 = jnp.zeros(k)
        c = (u0, solver.init(u0), jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf))
        return jax.lax.while_loop(lambda c: (c[2] < iters) & (c[3] > 1e-14), body, c)[0]

    return jax.jit(run)


def _optax_lstsq(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """min 0.5 |X theta - y|^2 / N by optax L-BFGS on the column-normalised problem
    (the same loss up to a constant, written through the normal equations so that
    the compiled loop depends only on the number of parameters)."""
    s = np.sqrt(np.mean(X**2, axis=0))
    s = np.where(s > 0, s, 1.0)
    ys = float(np.sqrt(np.mean(y**2)) or 1.0)
    Xn, yn = X / s, y / ys
    A = Xn.T @ Xn / len(y)
    b = Xn.T @ yn / len(y)
    u = _lbfgs_quadratic(X.shape[1])(jnp.asarray(A), jnp.asarray(b))
    return np.asarray(u) / s * ys


def linear_fit(names: Sequence[str], X: np.ndarray, y: np.ndarray, basis: np.ndarray | None = None) -> LinearFit:
    """Least squares y = X theta; ``basis``: the same model in a better-conditioned basis
    (the PWM quadratic centred on the levels flown), for the identifiability report."""
    n, k = X.shape
    if n <= k:
        raise SysidError(f"{n} usable samples for {k} parameters {list(names)}")
    th, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ th
    s2 = float(r @ r) / (n - k)
    cov = s2 * np.linalg.inv(X.T @ X)
    gd = _optax_lstsq(X, y)
    rel = float(np.max(np.abs(gd - th) / np.abs(th)))
    return LinearFit(tuple(names), th, np.sqrt(np.diag(cov)), float(np.sqrt(np.mean(r**2))), n, gd, rel,
                     r, X, y, _identifiability(names, X if basis is None else basis))


def _identifiability(names, X: np.ndarray) -> dict:
    """Condition number of the unit-diagonal information X^T X and the largest parameter
    correlation (the same rule as the flight fit: |rho| > 0.999 is not separable)."""
    info = information(X.T @ X)
    c = np.asarray(info["corr"])
    out = {"condition_number": info["condition_number"]}
    if len(names) > 1:
        a = np.where(np.eye(len(names), dtype=bool), -1.0, np.abs(np.nan_to_num(c, nan=1.0)))
        i, j = np.unravel_index(np.argmax(a), a.shape)
        out["max_abs_corr"] = {"pair": [names[i], names[j]], "rho": float(c[i, j])}
        out["separable"] = bool(np.isfinite(c[i, j]) and abs(c[i, j]) <= RHO_COLLINEAR)
    return out


def fit_thrust_stand(path: str | Path, *, settle: int = 3, n_rotors: int = 4, weight_column: str = "weight[g]",
                     pwm_column: str = "pwm", rpm_columns: Sequence[str] | None = None) -> StandFit:
    """PWM -> thrust and speed -> thrust maps of a thrust-stand CSV (module doc).

    Args:
        path: the CSV.
        settle: samples a PWM level must hold before use.
        n_rotors: motors on the stand.
        weight_column, pwm_column: the load cell [g] and command columns.
        rpm_columns: the motor speed columns [rpm]; default ``rpm1`` .. ``rpm<n_rotors>``.

    Returns:
        The ``StandFit``.

    Raises:
        SysidError: a column is missing, no tare samples, too few steady samples or
            PWM levels, or levels that cannot separate the quadratic's terms.
    """
    cols = read_thrust_stand(path)
    rpm_columns = list(rpm_columns or [f"rpm{i + 1}" for i in range(n_rotors)])
    for c in [weight_column, pwm_column, *rpm_columns]:
        if c not in cols:
            raise SysidError(f"{path}: column {c!r} missing; columns: {list(cols)}")
    w, pwm = cols[weight_column], cols[pwm_column]
    rpm = np.stack([cols[c] for c in rpm_columns], -1)
    off = (pwm == 0) & (rpm == 0).all(-1)
    if not off.any():
        raise SysidError(f"{path}: no samples with {pwm_column} = 0 and all rpm = 0 to tare the load cell")
    tare = float(np.median(w[off]))
    thrust = (w - tare) * G_TO_N                                   # total [N]
    steady = np.ones(len(pwm), bool)
    for k in range(1, settle + 1):
        steady[k:] &= pwm[k:] == pwm[:-k]
    steady[:settle] = False
    use = steady & (pwm > 0) & (rpm > 0).all(-1)
    if use.sum() < 5:
        raise SysidError(f"{path}: only {int(use.sum())} steady samples with the motors running")
    p = pwm[use]
    levels = np.unique(p)
    if levels.size < 3:
        shown = ", ".join(f"{x:g}" for x in levels)
        raise SysidError(f"{path}: column {pwm_column!r} has {levels.size} steady level{'s' if levels.size > 1 else ''} "
                         f"with the motors running ({shown}); {'one level' if levels.size == 1 else 'two levels'} cannot "
                         "fit a curve: the PWM -> thrust quadratic needs at least 3 levels (a sweep)")
    t_rot = thrust[use] / n_rotors
    xc = (p - np.median(p)) / max(0.5 * float(np.ptp(p)), 1e-12)      # the levels' own basis
    fit_pwm = linear_fit(("a", "b", "c"), np.stack([p**2, p, np.ones_like(p)], -1), t_rot,
                         basis=np.stack([xc**2, xc, np.ones_like(xc)], -1))
    if not fit_pwm.identifiability.get("separable", True):
        mc = fit_pwm.identifiability["max_abs_corr"]
        raise SysidError(f"{path}: the PWM levels ({levels.size}, {levels.min():g} .. {levels.max():g}) cannot "
                         f"separate {mc['pair'][0]} from {mc['pair'][1]} of the quadratic (rho = {mc['rho']:+.5f}); "
                         "sweep a wider PWM range")
    n2 = np.sum((rpm[use] / 60.0) ** 2, axis=-1)
    fit_speed = linear_fit(("C_T",), n2[:, None], thrust[use])
    return StandFit(str(path), tare, fit_pwm, fit_speed, n_rotors)
