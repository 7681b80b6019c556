"""Thresholds that scale with the vehicle and the log, and the gated event logic.

The paper's 2 N threshold on sqrt(W) is 5 % of the Rollocopter's weight; it is six
times a Crazyflie's weight and a fraction of a 450-class quadrotor's.  The default
here is

    threshold_on = max(k_noise x floor, weight_fraction x m_t g)

* ``floor``: the log's measured noise floor of sqrt(W) in quiet segments - the
  95th percentile of sqrt(W) within each ``window_s`` window of gated-on (flying)
  samples, and of those the ``quiet_quantile`` quantile (the quietest windows, so
  that collisions and manoeuvres do not raise it);
* ``k_noise`` = 3: a margin over the quiet 95th percentile;
* ``weight_fraction`` = 0.05: the paper's ratio (2 N / 39.6 N), a lower bound for
  logs quieter than their model error.

``--threshold`` replaces it; either way the floor is reported.

``gated_events`` is the detector's event logic (hysteresis, minimum duration; see
``_detector``) with an extra gate: where the gate is off (on the ground, settling after
take-off, rotor data missing) the raw state is off, and after the gate opens an event
needs sqrt(W) to have been at or below the release threshold first (a fresh crossing:
what the observers still hold from the gated span is not a new event).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class ThresholdRule:
    k_noise: float = 3.0
    weight_fraction: float = 0.05
    window_s: float = 0.5
    quiet_quantile: float = 0.25


@dataclasses.dataclass(frozen=True)
class Threshold:
    on: float
    floor: float | None     # [N], None when no quiet flying segment exists
    rule: str               # how ``on`` was chosen
    n_windows: int

    def as_dict(self) -> dict:
        return {"threshold_N": self.on, "noise_floor_N": self.floor, "rule": self.rule, "quiet_windows": self.n_windows}


def noise_floor(sqrt_w: np.ndarray, gate: np.ndarray, dt: float, rule: ThresholdRule = ThresholdRule()):
    """(floor [N] or None, number of windows used)."""
    w = max(2, int(round(rule.window_s / dt)))
    q95 = []
    for e in range(sqrt_w.shape[0]):
        for a in range(0, sqrt_w.shape[1] - w + 1, w):
            if gate[e, a:a + w].all():
                q95.append(np.percentile(sqrt_w[e, a:a + w], 95))
    if not q95:
        return None, 0
    return float(np.quantile(q95, rule.quiet_quantile)), len(q95)


def auto_threshold(sqrt_w, gate, dt, weight: float, rule: ThresholdRule = ThresholdRule()) -> Threshold:
    """The default threshold on sqrt(W) from the log's noise floor and the weight (module doc).

    Args:
        sqrt_w: sqrt(W) (E, T) [N].
        gate: (E, T) where the detector may declare events (the floor is measured there).
        dt: sample time [s].
        weight: the vehicle's weight m_t g [N].
        rule: ``ThresholdRule``.

    Returns:
        ``Threshold``: the value, the floor (None without a quiet window), the rule used.
    """
    floor, nw = noise_floor(np.asarray(sqrt_w), np.asarray(gate, bool), dt, rule)
    lo = rule.weight_fraction * weight
    if floor is None:
        return Threshold(lo, None, f"{rule.weight_fraction:g} x weight (no quiet flying window to measure a floor)", 0)
    if rule.k_noise * floor >= lo:
        return Threshold(rule.k_noise * floor, floor,
                         f"{rule.k_noise:g} x noise floor ({floor:.4g} N) > {rule.weight_fraction:g} x weight", nw)
    return Threshold(lo, floor, f"{rule.weight_fraction:g} x weight ({weight:.4g} N) > {rule.k_noise:g} x noise floor "
                                f"({floor:.4g} N)", nw)


def _events_episode(sw, gate, on, off, min_dur, dt):
    def step(c, x):
        raw_prev, run, ine_prev, armed_prev = c
        s, g = x
        # armed: sqrt(W) has been at or below the release threshold since the gate
        # opened, so that what the observers still hold from a gated span (the ground
        # reaction, an impact the high-g rule took) is not a new event
        raw = jnp.where(raw_prev, s > off, armed_prev & (s > on)) & g
        armed = g & (armed_prev | (s <= off))
        run = jnp.where(raw, run + dt, jnp.zeros_like(run))
        ine = raw & (run >= min_dur - 0.5 * dt)
        return (raw, run, ine, armed), (ine, ine & ~ine_prev, ~ine & ine_prev)

    c0 = (jnp.asarray(False), jnp.zeros((), sw.dtype), jnp.asarray(False), jnp.asarray(False))
    _, out = jax.lax.scan(step, c0, (sw, gate))
    return out


_events = jax.jit(jax.vmap(_events_episode, in_axes=(0, 0, None, None, None, None)))


def gated_events(sqrt_w, gate, on, off, min_duration, dt):
    """The detector's event logic (hysteresis, minimum duration) with a gate (module doc).

    Args:
        sqrt_w: sqrt(W) (E, T) [N].
        gate: (E, T) bool, where events may be declared.
        on: detection threshold [N].
        off: release threshold [N].
        min_duration: minimum event duration [s].
        dt: sample time [s].

    Returns:
        (in_event, onset, offset), each (E, T) bool.
    """
    sw = jnp.asarray(sqrt_w)
    f = lambda x: jnp.asarray(x, sw.dtype)
    ine, ons, offs = _events(sw, jnp.asarray(gate, bool), f(on), f(off), f(min_duration), f(dt))
    return np.asarray(ine), np.asarray(ons), np.asarray(offs)


def apply_gate(out, sqrt_w_gate, on, off, min_duration, dt):
    """``EstimatorOutputs`` with in_event/onset/offset/normal_hat recomputed under a gate."""
    ine, ons, offs = gated_events(out.sqrt_W, sqrt_w_gate, on, off, min_duration, dt)
    f = np.asarray(out.f_hat)
    nrm = np.where(ine[..., None], f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-300), 0.0)
    return out._replace(in_event=ine, onset=ons, offset=offs, normal_hat=nrm)
