"""The observers and the detector composed over a batch of episodes.

    run_estimators(inputs: EstimatorInputs, params: VehicleParams,
                   settings: EstimatorParams, config: EstimatorConfig = EstimatorConfig())
        -> EstimatorOutputs   # f_hat (E,T,3), m_hat (E,T,3), mw_hat (E,T,2), W (E,T), ...

Not jitted here: callers jit once with ``config`` static, e.g.
``jax.jit(run_estimators, static_argnames="config")``; ``settings`` and ``params``
are traced, so new gains or thresholds reuse the compiled function.  ``make_estimator``
is the same composition as one ``(init, step)`` pair (the closed loop runs it online).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.detection import DetectorConfig, DetectorParams, DetectorState, detector_params, detector_step
from cio_jax.model import VehicleParams
from cio_jax.observers import (
    EstimatorInputs,
    Observer,
    ObserverConfig,
    ObserverOutput,
    ObserverParams,
    ObserverSample,
    ObserverState,
    known_wrench,
    make_observer,
    observer_params,
    start_increment,
)


class EstimatorParams(NamedTuple):
    """The traced parameters of the observers and the detector (new values reuse a compile)."""

    observer: ObserverParams   # gains, time constants, T_s (its ``vehicle`` is replaced by ``params``)
    detector: DetectorParams   # weights, thresholds, minimum duration


def estimator_params(vehicle: VehicleParams, dt=0.01, *, threshold_on=2.0, threshold_off=None,
                     min_duration=0.02, **observer_kw) -> EstimatorParams:
    """The observers' and the detector's default parameters for a vehicle.

    Args:
        vehicle: the vehicle's traced parameters (their dtype is the settings' dtype).
        dt: sample time T_s [s].
        threshold_on: detection threshold on sqrt(W) [N].
        threshold_off: release threshold [N] (default 0.7 x ``threshold_on``).
        min_duration: minimum event duration [s].
        **observer_kw: gains and time constants of ``cio_jax.observers.observer_params``.

    Returns:
        ``EstimatorParams``.
    """
    return EstimatorParams(observer_params(vehicle, dt, **observer_kw),
                             detector_params(vehicle, threshold_on, threshold_off, min_duration))


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """The static choices of the observers and the detector (a new value compiles anew)."""

    observer: ObserverConfig = ObserverConfig()
    detector: DetectorConfig = DetectorConfig()


class EstimatorOutputs(NamedTuple):
    """What ``run_estimators`` returns, per episode and sample."""

    f_hat: jnp.ndarray       # (E, T, 3) body: (5a) flying, (7a, 7b) rolling
    m_hat: jnp.ndarray       # (E, T, 3) body: (5b) flying, (7c) rolling
    mw_hat: jnp.ndarray      # (E, T, 2) (5c)
    W: jnp.ndarray           # (E, T) [N^2] (8)
    sqrt_W: jnp.ndarray      # (E, T) [N]
    in_event: jnp.ndarray    # (E, T) bool
    onset: jnp.ndarray       # (E, T) bool
    offset: jnp.ndarray      # (E, T) bool
    normal_hat: jnp.ndarray  # (E, T, 3) unit while in an event, else 0
    observers: ObserverOutput  # every observer's output, (E, T, ...)


class EstimatorState(NamedTuple):
    """The carry of ``make_estimator``'s step."""

    observer: ObserverState
    detector: DetectorState


def make_estimator(config: EstimatorConfig = EstimatorConfig()) -> Observer:
    """Observers + detector as one ``(init, step)`` pair.

    Args:
        config: the static choices (observers' forms, the detector's terms).

    Returns:
        ``Observer(init, step)``: ``init(sample, settings)``, ``step(state, sample,
        settings) -> (state, (ObserverOutput, DetectorOutput))``, with ``settings`` an
        ``EstimatorParams`` (the vehicle inside ``settings.observer.vehicle``).
    """
    obs = make_observer(config.observer)
    terms = config.detector.terms

    def init(sample, settings: EstimatorParams):
        dtype = sample.accel.dtype
        return EstimatorState(obs.init(sample, settings.observer),
                              DetectorState(jnp.asarray(False), jnp.zeros((), dtype), jnp.asarray(False)))

    def step(s: EstimatorState, sample, settings: EstimatorParams):
        so, o = obs.step(s.observer, sample, settings.observer)
        sd, d = detector_step(s.detector, o.f_hat, o.m_hat, o.mw_hat, settings.detector, settings.observer.dt, terms)
        return EstimatorState(so, sd), (o, d)

    return Observer(init, step)


def run_estimators(inputs: EstimatorInputs, params: VehicleParams, settings: EstimatorParams,
                   config: EstimatorConfig = EstimatorConfig()) -> EstimatorOutputs:
    """Run every observer and the detector over E episodes of T samples.

    Not jitted here: callers jit once with ``config`` static, e.g.
    ``jax.jit(run_estimators, static_argnames="config")``.

    Args:
        inputs: the sensor data, arrays (E, T, ...); the float dtype follows ``inputs.accel``.
        params: the vehicle (it replaces ``settings.observer.vehicle``).
        settings: gains, time constants, thresholds (traced).
        config: the static choices.

    Returns:
        ``EstimatorOutputs`` (E, T, ...).
    """
    settings = settings._replace(observer=settings.observer._replace(vehicle=params))
    est = make_estimator(config)
    dtype = inputs.accel.dtype
    scale = jnp.asarray(2.0 * math.pi, dtype) / jnp.asarray(inputs.counts_per_rev, dtype)

    def sample_of(raw, c_prev):
        # Encoder increments from the integer counts (exact), rotor wrench (1-2) and, with
        # a velocity, the modelled drag (known_wrench): formed inside the scan so that no
        # (E, T, ...) intermediate is materialised.
        accel, gyro, counts, n, mode = raw[:5]
        v = raw[5].astype(dtype) if len(raw) > 5 else None
        dtheta = (counts - c_prev).astype(dtype) * scale
        f_in, m_in = known_wrench(params, n.astype(dtype), v, gyro)
        return ObserverSample(accel, gyro, dtheta, f_in, m_in, mode.astype(jnp.int32))

    def episode(raw):
        first = jax.tree_util.tree_map(lambda x: x[0], raw)
        d0 = start_increment(raw[2], inputs.counts_per_rev, dtype, raw[1][:, 1], settings.observer.dt)  # logged rate
        s0 = sample_of(first, first[2])._replace(dtheta=d0)
        carry0 = (est.init(s0, settings), first[2], jnp.asarray(True))

        def body(carry, x):
            c, c_prev, is_first = carry
            s = sample_of(x, c_prev)
            c, y = est.step(c, s._replace(dtheta=jnp.where(is_first, d0, s.dtheta)), settings)
            return (c, x[2], jnp.asarray(False)), y

        _, (o, d) = jax.lax.scan(body, carry0, raw)
        return o, d

    raw = (inputs.accel, inputs.gyro, jnp.asarray(inputs.counts), inputs.rotor_speed, jnp.asarray(inputs.mode))
    if inputs.velocity is not None:
        raw += (jnp.asarray(inputs.velocity),)
    o, d = jax.vmap(episode)(raw)
    return EstimatorOutputs(o.f_hat, o.m_hat, o.mw_hat, d.W, d.sqrt_W, d.in_event, d.onset, d.offset,
                            d.normal_hat, o)
