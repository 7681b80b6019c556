"""False alarms of the collision detector in fast free flight, with and without drag.

Simulated Rollocopter flights with no collision (``free-flight``, its horizontal
velocity setpoint amplitudes scaled so that the vehicle flies at up to ~5 m/s), run
three ways through ``cio detect``'s pipeline (``pipeline.detect_log``):

  (i)   drag simulated, not subtracted (``DetectOptions(drag="off")``);
  (ii)  drag simulated, modelled drag subtracted with the true velocity (the default);
  (ii') as (ii) with a velocity that is off by a bias and noise (an estimator's);
  (iii) no drag simulated (``SimConfig(drag=False)``).

Every event is a false alarm (nothing to collide with).  Reported: events per minute
of flight, the fraction of samples in an event, and sqrt(W)'s 99th percentile and
maximum, with the default threshold rule and with the paper's fixed 2 N.

    python benchmarks/detect_drag.py [--episodes 8] [--duration 30] [--scale 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from cio_jax import model
from cio_jax.io import Reference
from cio_jax.pipeline.detect import DetectOptions, detect_log
from cio_jax.sim import Scenario, SimConfig, episode_keys, sample_episodes
from cio_jax.sim.api import generator_record
from cio_jax.sim.core import to_flightlog
from cio_jax.sim.native import NativeBackend
from cio_jax.sensors.models import SensorParams


def fast_batch(cfg, episodes: int, duration: float, scale: float, seed: int):
    sc = Scenario("free-flight", duration=duration)
    b = sample_episodes(sc, cfg, seed, 0, episodes)
    amp = b.sine_amp.copy()
    amp[:, :2] *= scale
    return sc, dataclasses.replace(b, sine_amp=amp)


def simulate(cfg, sc, b, st, seed):
    T = int(round(sc.duration / st.sample_time))
    rec = NativeBackend(cfg, sc, st, chunk=len(b)).run(b, T)
    gen = generator_record(sc, st, SensorParams.default(), "native", seed, len(b), cfg)
    return to_flightlog(rec, b, cfg, st, SensorParams.default(), episode_keys(seed, 0, len(b)), gen)


def summary(res, log, minutes):
    sw = np.asarray(res.out.sqrt_W)
    n_ev = len(res.events)
    return {"events": n_ev, "events_per_min": n_ev / minutes,
            "in_event_fraction": float(np.mean(np.asarray(res.out.in_event))),
            "sqrtW_p99_N": float(np.percentile(sw, 99)), "sqrtW_max_N": float(sw.max()),
            "threshold_N": res.threshold_on, "force_term": res.choice.reasons["force"]}


def with_velocity_error(log, bias, sigma, seed):
    """The log with its truth velocity stripped and a perturbed body velocity as its reference."""
    rng = np.random.default_rng(seed)
    v = np.asarray(log.truth.velocity)
    v_err = v + bias + sigma * rng.standard_normal(v.shape)
    ref = Reference(source="estimate", label=f"truth + {bias} m/s bias + {sigma} m/s noise", velocity_body=v_err)
    truth = dataclasses.replace(log.truth, velocity=None)
    return dataclasses.replace(log, truth=truth, reference=ref)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--scale", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    cfg = model.default()
    sc, b = fast_batch(cfg, a.episodes, a.duration, a.scale, a.seed)
    t0 = time.perf_counter()
    log_d = simulate(cfg, sc, b, SimConfig(), a.seed)
    log_0 = simulate(cfg, sc, b, SimConfig(drag=False), a.seed)
    sim_s = time.perf_counter() - t0
    speed = np.linalg.norm(log_d.truth.velocity, axis=-1)
    assert not log_d.truth.in_collision.any() and not log_0.truth.in_collision.any()
    minutes = a.episodes * a.duration / 60.0
    rows = {}
    for thr in (None, 2.0):
        tag = "default threshold" if thr is None else f"threshold {thr:g} N"
        runs = {"(i) drag, not subtracted": (log_d, DetectOptions(threshold=thr, drag="off")),
                "(ii) drag, subtracted (true velocity)": (log_d, DetectOptions(threshold=thr)),
                "(ii') drag, subtracted (velocity +0.3 m/s bias, 0.2 m/s noise)":
                    (with_velocity_error(log_d, 0.3, 0.2, a.seed), DetectOptions(threshold=thr)),
                "(iii) no drag": (log_0, DetectOptions(threshold=thr))}
        rows[tag] = {k: summary(detect_log(lg, None, o), lg, minutes) for k, (lg, o) in runs.items()}
    out = {"episodes": a.episodes, "duration_s": a.duration, "scale": a.scale, "minutes": minutes,
           "speed_mean_m_s": float(speed.mean()), "speed_p95_m_s": float(np.percentile(speed, 95)),
           "speed_max_m_s": float(speed.max()),
           "aero_force_max_N": float(np.linalg.norm(log_d.truth.aero_force, axis=-1).max()),
           "simulate_s": sim_s, "results": rows}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
