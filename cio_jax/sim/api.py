"""One interface over both backends: scenario -> simulator -> sensors -> FlightLog.

``simulate(...)`` yields FlightLog chunks (episodes on the leading axis), so a
caller can stream 1e4–1e5 episodes to HDF5 with bounded memory
(``simulate_to_file``).  Seeds: the scenario of chunk c is sampled with
``SeedSequence([seed, c])`` and its sensor noise with a key folded from the same
numbers, so results depend only on (seed, chunk size), not on the backend.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Iterator

import jax
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.sensors.models import SensorParams
from cio_jax.sim.core import SimSettings, to_flightlog
from cio_jax.sim.scenarios import FAMILIES, Scenario

BACKENDS = ("native", "mjx")


def make_backend(name: str, cfg, scenario: Scenario, settings: SimSettings, chunk: int):
    if name == "native":
        from cio_jax.sim.native import NativeBackend

        return NativeBackend(cfg, scenario, settings, chunk=chunk)
    if name == "mjx":
        from cio_jax.sim.mjx_backend import MjxBackend

        return MjxBackend(cfg, scenario, settings, chunk=chunk)
    raise ConfigError(f"--backend: expected one of {BACKENDS}, got {name!r}")


def n_steps_for(scenario: Scenario, settings: SimSettings) -> int:
    return int(round(scenario.duration / settings.sample_time))


def generator_record(scenario: Scenario, settings: SimSettings, sensor_params: SensorParams, backend: str,
                     seed: int, chunk: int) -> dict:
    sp = {k: float(np.asarray(v)) for k, v in sensor_params._asdict().items()}
    return {"generator": "cio_jax.sim", "backend": backend, "seed": seed, "chunk": chunk,
            "scenario": dataclasses.asdict(scenario),
            "settings": {"timestep": settings.timestep, "substeps": settings.substeps,
                         "sensors": settings.sensors._asdict()},
            "sensor_params": sp}


def simulate(cfg, scenario: Scenario, episodes: int, *, backend: str = "native", seed: int = 0,
             settings: SimSettings = SimSettings(), sensor_params: SensorParams | None = None,
             chunk: int = 256, progress=None) -> Iterator:
    """Yield FlightLog chunks of at most ``chunk`` episodes."""
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes: expected an integer >= 1, got {episodes!r}")
    if scenario.family not in FAMILIES:
        raise ConfigError(f"--scenario: unknown {scenario.family!r}")
    settings.sensors.check()
    sp = sensor_params if sensor_params is not None else SensorParams.default()
    be = make_backend(backend, cfg, scenario, settings, chunk)
    T = n_steps_for(scenario, settings)
    gen = generator_record(scenario, settings, sp, backend, seed, chunk)
    n_chunks = math.ceil(episodes / chunk)
    for c in range(n_chunks):
        n = min(chunk, episodes - c * chunk)
        child = int(np.random.SeedSequence([seed, c]).generate_state(1)[0])
        batch = scenario.sample(child, n, cfg)
        rec = be.run(batch, T)
        key = jax.random.fold_in(jax.random.PRNGKey(seed), c)
        log = to_flightlog(rec, batch, cfg, settings, sp, key, gen)
        if progress is not None:
            progress(n)
        yield log


def simulate_to_file(path, cfg, scenario: Scenario, episodes: int, progress=None, **kw) -> dict:
    """Stream a simulation into one HDF5 log.  Returns a summary dict."""
    from cio_jax.io import LogWriter

    n_coll = 0
    n_ep = 0
    peak_force = 0.0
    meta = None
    with LogWriter(path) as w:
        for log in simulate(cfg, scenario, episodes, progress=progress, **kw):
            w.append(log)
            tr = log.truth
            n_coll += int(np.sum(np.any(tr.in_collision, axis=1)))
            n_ep += log.n_episodes
            peak_force = max(peak_force, float(np.max(np.linalg.norm(tr.contact_force, axis=-1))))
            meta = log
    return {"out": str(path), "episodes": n_ep, "steps_per_episode": meta.n_steps,
            "sample_time_s": float(meta.time[0, 1] - meta.time[0, 0]),
            "episodes_with_collision": n_coll, "peak_contact_force_N": peak_force,
            "scenario": scenario.family, "backend": kw.get("backend", "native"), "seed": kw.get("seed", 0)}


def generator_json(gen: dict) -> str:
    return json.dumps(gen)
