"""The flight budget (the paper's future work, §5): how long can the robot fly on
its IMU before the velocity's 1-σ exceeds a bound — with no collisions, and with a
collision (a zero-normal-velocity update, the 1-D CIO update) every N seconds.

Model (one axis, at the sensor rate T_s; the error budget of a velocity filter fed
by the IMU of ``sensors.SensorParams``)::

    state x = (v, b): velocity and accelerometer bias on the axis
    predict  v ← v + T_s (a_meas − b),   b ← b
    F = [[1, −T_s], [0, 1]],  Q = diag(T_s² σ_w², σ_rw² T_s)
    σ_w² = density² / T_s  +  (g σ_θ)²   (white accelerometer noise at the sample rate,
                                          and gravity leaking through a white attitude
                                          error σ_θ of the AHRS on a horizontal axis;
                                          the vertical axis has no leak)
    P0 = diag(0, σ_b0²)                  (velocity known at the start, bias unknown)
    collision every N s: z = v + ε, ε ~ N(0, σ_n²): K = P Hᵀ / (P₀₀ + σ_n²), Joseph form

σ_v(t) = √P₀₀(t) is the covariance propagation of this filter; the budget is the
first t with σ_v(t) > bound (``None`` when it never happens within the horizon, e.g.
when collisions keep it bounded: then ``peak_sigma`` is the largest σ_v between
updates, reached just before each one).

``monte_carlo`` checks it: M independent runs of the *simulator's* IMU model
(``sensors.apply_sensors``: white noise, initial bias, bias random walk, AHRS noise)
at rest, the readings run through the same filter (gravity removed with the noisy
AHRS attitude), and the empirical standard deviation of the velocity estimate over
the runs (the truth is zero).  ``tests/test_navigation_budget.py`` asserts that the
two budgets agree within 10 %.
"""

from __future__ import annotations

import math
import tomllib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.sensors import SensorParams, SensorConfig, apply_sensors, sensors_from_dict

G = 9.81


class BudgetModel(NamedTuple):
    accel_density: float    # [m/s²/√Hz]
    accel_bias0: float      # [m/s²]
    accel_bias_rw: float    # [m/s³/√Hz]
    tilt_sigma: float       # [rad] white AHRS attitude error per axis (0: no leak)
    dt: float               # [s]
    var_normal: float       # σ_n² of the collision update [(m/s)²]

    @classmethod
    def from_sensors(cls, sp: SensorParams, dt: float = 0.01, normal_std: float = 0.05, axis: str = "horizontal"):
        if axis not in ("horizontal", "vertical"):
            raise ConfigError(f"budget axis: expected 'horizontal' or 'vertical', got {axis!r}")
        f = lambda x: float(np.asarray(x))  # noqa: E731
        return cls(f(sp.accel_density), f(sp.accel_bias0), f(sp.accel_bias_rw),
                   f(sp.ahrs_sigma) if axis == "horizontal" else 0.0, float(dt), float(normal_std) ** 2)


def _matrices(m: BudgetModel):
    dt = m.dt
    sw2 = m.accel_density**2 / dt + (G * m.tilt_sigma) ** 2
    F = np.array([[1.0, -dt], [0.0, 1.0]])
    Q = np.diag([dt * dt * sw2, m.accel_bias_rw**2 * dt])
    P0 = np.diag([0.0, m.accel_bias0**2])
    return F, Q, P0


def _update_mask(n_steps: int, dt: float, every: float | None):
    if every is None:
        return np.zeros(n_steps, bool)
    if not (every > 0):
        raise ConfigError(f"expected seconds > 0, got {every!r}", field="collision_every")
    k = max(1, int(round(every / dt)))
    m = np.zeros(n_steps, bool)
    m[k - 1::k] = True
    return m


def propagate(m: BudgetModel, horizon: float, collision_every: float | None = None, return_prior: bool = False):
    """(t (T,), σ_v (T,) after each step's update, gains K (T, 2)[, σ_v before the
    update]); x64 numerics.

    Args:
        m: the budget model.
        horizon: seconds.
        collision_every: seconds between collision updates, or None.
        return_prior: also return sigma_v before each update.

    Returns:
        (t, sigma_v, K) or (t, sigma_v, K, sigma_v before the update).
    """
    n = int(round(horizon / m.dt))
    if n < 1:
        raise ConfigError(f"expected at least one sample ({m.dt} s), got {horizon}", field="horizon")
    F, Q, P0 = _matrices(m)
    upd = _update_mask(n, m.dt, collision_every)
    with jax.enable_x64(True):
        Fj, Qj = jnp.asarray(F), jnp.asarray(Q)
        R = jnp.asarray(m.var_normal)

        def step(P, u):
            P = Fj @ P @ Fj.T + Qj
            prior = jnp.sqrt(P[0, 0])
            S = P[0, 0] + R
            K = P[:, 0] / S
            IKH = jnp.eye(2) - jnp.outer(K, jnp.array([1.0, 0.0]))
            Pu = IKH @ P @ IKH.T + R * jnp.outer(K, K)
            P = jnp.where(u, Pu, P)
            return P, (jnp.sqrt(P[0, 0]), jnp.where(u, K, 0.0), prior)

        _, (sig, K, prior) = jax.lax.scan(step, jnp.asarray(P0), jnp.asarray(upd))
        sig, K, prior = np.asarray(sig), np.asarray(K), np.asarray(prior)
    t = (np.arange(n) + 1) * m.dt
    if return_prior:
        return t, sig, K, prior
    return t, sig, K


def _first_above(t, sig, bound):
    above = np.nonzero(sig > bound)[0]
    return float(t[above[0]]) if above.size else None


def budget(m: BudgetModel, bound: float, *, collision_every: float | None = None, horizon: float = 3600.0) -> dict:
    """Time until σ_v exceeds ``bound`` [m/s] without and with collisions.

    Args:
        m: the budget model (``BudgetModel.from_sensors``).
        bound: the velocity 1-sigma bound [m/s].
        collision_every: seconds between collisions for the second budget, or None (no
            second budget).
        horizon: the longest time considered [s].

    Returns:
        A dict: ``no_collisions`` (the time the bound is exceeded, None: never within the
        horizon; sigma at the horizon) and, with ``collision_every``, ``with_collisions``
        (the time, the peak sigma between updates, whether it stays bounded).

    Raises:
        ConfigError: an invalid bound (field "bound"), collision period or horizon.
    """
    if not (bound > 0 and math.isfinite(bound)):
        raise ConfigError(f"expected a finite speed > 0 m/s, got {bound!r}", field="bound")
    t, s, _ = propagate(m, horizon, None)
    out = {"bound_mps": bound, "horizon_s": horizon, "no_collisions": {"time_s": _first_above(t, s, bound),
                                                                       "sigma_at_horizon_mps": float(s[-1])}}
    if collision_every is not None:
        t2, s2, _, pr = propagate(m, horizon, collision_every, return_prior=True)
        tail = pr[len(pr) // 2:]
        out["collision_every_s"] = collision_every
        out["with_collisions"] = {"time_s": _first_above(t2, pr, bound), "peak_sigma_mps": float(np.max(tail)),
                                  "bounded": bool(np.max(tail) <= bound)}
    return out


def monte_carlo(m: BudgetModel, sp: SensorParams, horizon: float, *, collision_every: float | None = None,
                runs: int = 2000, seed: int = 0, axis: int = 0, chunk: int = 500):
    """Empirical σ_v(t) (T,) of the filter on the simulator's IMU at rest (see the
    module doc); ``axis`` 0/1 horizontal, 2 vertical.

    Args:
        m: the budget model.
        sp: the IMU's sensor parameters.
        horizon: seconds.
        collision_every: seconds between collision updates, or None.
        runs: Monte-Carlo runs.
        seed: the noise seed.
        axis: 0/1 horizontal, 2 vertical.
        chunk: runs per batch (memory).

    Returns:
        (T,) the empirical standard deviation of the velocity estimate.
    """
    n = int(round(horizon / m.dt))
    _, _, K = propagate(m, horizon, collision_every)
    upd = _update_mask(n, m.dt, collision_every)
    spec = SensorConfig(ahrs=m.tilt_sigma > 0, sampling="point", ahrs_model="noise")  # noise sequences on known signals
    sumsq = np.zeros(n)
    done = 0
    with jax.enable_x64(True):
        sp64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), sp)

        @jax.jit
        def run(key, Kj, updj):
            E = chunk
            kn, ks = jax.random.split(key)
            accel_true = jnp.broadcast_to(jnp.array([0.0, 0.0, G]), (E, n, 3))
            quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (E, n, 4))
            so = apply_sensors(ks, spec, sp64, jnp.asarray(m.dt), accel_true, jnp.zeros((E, n, 3)),
                               jnp.zeros((E, n, 2)), jnp.zeros((E, n, 1)), quat=quat if spec.ahrs else None)
            a = so.accel
            if spec.ahrs:
                q = so.attitude
                w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
                # body-frame gravity from the AHRS attitude: R^T (0, 0, -g), third row of R
                gb = -G * jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
                a = a + gb
            else:
                a = a - jnp.array([0.0, 0.0, G])
            a = a[..., axis]                                   # (E, n)
            eps = jax.random.normal(kn, (E, n)) * jnp.sqrt(m.var_normal)

            def step(xh, inp):
                ak, Kk, uk, ek = inp
                v, b = xh
                v = v + m.dt * (ak - b)
                innov = (0.0 + ek) - v                          # z = v_true + eps, v_true = 0
                v2 = jnp.where(uk, v + Kk[0] * innov, v)
                b2 = jnp.where(uk, b + Kk[1] * innov, b)
                return (v2, b2), v2

            z0 = jnp.zeros(E)
            _, vs = jax.lax.scan(step, (z0, z0), (a.T, Kj, updj, eps.T))
            return jnp.sum(vs**2, axis=1)

        Kj, updj = jnp.asarray(K), jnp.asarray(upd)
        c = 0
        while done < runs:
            sumsq += np.asarray(run(jax.random.PRNGKey(seed * 1000 + c), Kj, updj))
            done += chunk
            c += 1
    return np.sqrt(sumsq / done)


def load_imu(path=None) -> tuple[SensorParams, str]:
    """The IMU noise of a TOML file (a ``[sensors]`` table or top-level keys), or the built-in one.

    Args:
        path: the TOML file, or None for the built-in consumer MEMS IMU.

    Returns:
        (``SensorParams``, a label naming the IMU).

    Raises:
        ConfigError: the file is not valid TOML (field "imu"), has no sensor keys, or a
            key is invalid.
    """
    if path is None:
        return SensorParams.default(), "built-in consumer MEMS IMU (ICM-20602 class)"
    with open(path, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path} is not valid TOML ({e})", field="imu") from None
    table = data.get("sensors", data)
    if not isinstance(table, dict):
        raise ConfigError(f"sensors: expected a table in {path}")
    table = {k: v for k, v in table.items() if k not in ("scenario",)}
    if not table:
        raise ConfigError(f"{path} has no sensor keys (an empty file?); see docs/navigation.md", field="imu")
    _, sp = sensors_from_dict(table, source=str(path))
    return sp, str(path)
