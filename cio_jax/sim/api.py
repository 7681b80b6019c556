"""One interface over both backends: scenario -> simulator -> sensors -> FlightLog.

``simulate(...)`` yields FlightLog chunks (episodes on the leading axis), so a
caller can stream 1e4–1e5 episodes to HDF5 with bounded memory
(``simulate_to_file``).  Seeds: episode i of the stream ``seed`` is row i mod B of
the block of B = ``SAMPLE_BLOCK`` episodes sampled with ``SeedSequence([seed, i // B])``,
and its sensor noise uses the key ``fold_in(PRNGKey(seed), i)``: an episode's data
depend on (seed, i) only -- not on the chunk size, the episode count or the backend
(``--episodes 2`` gives the first two episodes of ``--episodes 4``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Iterator

import numpy as np

from cio_jax._heap import trim_heap
from cio_jax.errors import ConfigError
from cio_jax.io import LogWriter
from cio_jax.sensors.models import SensorParams
from cio_jax.sim.core import SimConfig, episode_keys, recording_truth, to_flightlog, true_signals
from cio_jax.sim.native import NativeBackend
from cio_jax.sim.scenarios import FAMILIES, Scenario

BACKENDS = ("native", "mjx")
SAMPLE_BLOCK = 64   # episodes per scenario-sampling block (fixed: part of the seeding contract)


def sample_episodes(scenario: Scenario, cfg, seed: int, start: int, stop: int):
    """Episodes [start, stop) of the stream ``seed`` (an ``EpisodeBatch``); episode i is
    row i mod B of block i // B, sampled with ``SeedSequence([seed, i // B])``.

    Args:
        scenario: the scenario.
        cfg: the vehicle.
        seed: the stream's seed.
        start, stop: the episodes [start, stop).

    Returns:
        The ``EpisodeBatch`` of those episodes.
    """
    B = SAMPLE_BLOCK
    b0, b1 = start // B, (stop - 1) // B
    blocks = [scenario.sample(int(np.random.SeedSequence([seed, b]).generate_state(1)[0]), B, cfg)
              for b in range(b0, b1 + 1)]
    first = blocks[0]
    if len(blocks) > 1:
        first = type(first)(**{f.name: np.concatenate([getattr(b, f.name) for b in blocks])
                               for f in dataclasses.fields(first)})
    return first.select(slice(start - b0 * B, stop - b0 * B))


def make_backend(name: str, cfg, scenario: Scenario, settings: SimConfig, chunk: int,
                 nthread: int | None = None):
    """A simulator backend.

    Args:
        name: "native" (MuJoCo, ``NativeBackend``) or "mjx" (``MjxBackend``; imports MJX).
        cfg: the vehicle.
        scenario: the scenario.
        settings: physics step, substeps and sensors.
        chunk: the batch size the backend is compiled for.
        nthread: native only: MuJoCo threads (default: the CPUs, at most 8).

    Returns:
        The backend (``run(batch, n_steps) -> Recording``).

    Raises:
        ConfigError: an unknown backend (field "backend").
    """
    if name == "native":
        return NativeBackend(cfg, scenario, settings, chunk=chunk, nthread=nthread)
    if name == "mjx":
        from cio_jax.sim.mjx_backend import MjxBackend

        return MjxBackend(cfg, scenario, settings, chunk=chunk)
    raise ConfigError(f"expected one of {BACKENDS}, got {name!r}", field="backend")


def n_steps_for(scenario: Scenario, settings: SimConfig) -> int:
    """Samples per episode.

    Args:
        scenario: the scenario (its duration).
        settings: the simulation settings (its sample time).

    Returns:
        The control steps (samples) of one episode.
    """
    return int(round(scenario.duration / settings.sample_time))


def generator_record(scenario: Scenario, settings: SimConfig, sensor_params: SensorParams, backend: str,
                     seed: int, chunk: int, cfg=None) -> dict:
    """The log's generator record (JSON-able).  With a vehicle that has a ``[drag]``
    table, ``settings`` also records whether drag was simulated and the wind (a
    vehicle without one: the record of before drag was modelled)."""
    sp = {k: float(np.asarray(v)) for k, v in sensor_params._asdict().items()}
    st = {"timestep": settings.timestep, "substeps": settings.substeps,
          "sensors": dataclasses.asdict(settings.sensors)}
    if cfg is not None and cfg.has_drag:
        st.update(drag=bool(settings.drag), wind=[float(w) for w in settings.wind])
    return {"generator": "cio_jax.sim", "backend": backend, "seed": seed, "chunk": chunk,
            "scenario": dataclasses.asdict(scenario), "settings": st, "sensor_params": sp}


def simulate(cfg, scenario: Scenario, episodes: int, *, backend: str = "native", seed: int = 0,
             settings: SimConfig = SimConfig(), sensor_params: SensorParams | None = None,
             chunk: int = 256, progress=None) -> Iterator:
    """Yield FlightLog chunks of at most ``chunk`` episodes.

    Args:
        cfg: the vehicle.
        scenario: the scenario.
        episodes: episodes to simulate (>= 1).
        backend: "native" or "mjx".
        seed: the stream's seed (episode i depends on (seed, i) only).
        settings: physics step, substeps and sensors.
        sensor_params: the sensor models' parameters (default ``SensorParams.default()``).
        chunk: episodes per chunk.
        progress: ``progress(n)`` after each chunk of n episodes, or None.

    Returns:
        An iterator of ``FlightLog`` chunks.

    Raises:
        ConfigError: an invalid episode count (field "episodes"), scenario or backend.
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"expected an integer >= 1, got {episodes!r}", field="episodes")
    if scenario.family not in FAMILIES:
        raise ConfigError(f"unknown {scenario.family!r}", field="scenario")
    settings.sensors.check()
    sp = sensor_params if sensor_params is not None else SensorParams.default()
    be = make_backend(backend, cfg, scenario, settings, chunk)
    T = n_steps_for(scenario, settings)
    gen = generator_record(scenario, settings, sp, backend, seed, chunk, cfg)
    n_chunks = math.ceil(episodes / chunk)
    for c in range(n_chunks):
        a, b = c * chunk, min(episodes, (c + 1) * chunk)
        batch = sample_episodes(scenario, cfg, seed, a, b)
        rec = be.run(batch, T)
        log = to_flightlog(rec, batch, cfg, settings, sp, episode_keys(seed, a, b), gen, pad_to=chunk)
        del rec   # streaming memory: no chunk's recording or log outlives its turn
        n = b - a
        if progress is not None:
            progress(n)
        yield log
        del log
        trim_heap()   # hand the chunk's freed arrays back to the OS (cio_jax._heap: RSS stays flat)


def simulate_truth(cfg, scenario: Scenario, seed: int, start: int, stop: int, *, backend="native",
                   settings: SimConfig = SimConfig(), backend_obj=None, pad_to: int | None = None,
                   pipeline: bool = True):
    """Episodes [start, stop) of the stream ``seed`` without the sensor models:
    ``(time (T,), Truth, TrueSignals)`` (numpy).  Re-run the sensors on the recorded
    truth with ``cio_jax.sim.core.episode_sensors`` (keys ``episode_keys(seed, start,
    stop)``), as ``simulate`` does: same seed, same episodes, same readings.
    ``backend_obj``: a backend made by ``make_backend`` to reuse (its model pool).
    ``pipeline`` (native): overlap two groups' physics and control on two threads
    (``NativeBackend.run``).  The controller is then jitted at another batch size, so
    the two modes agree to rounding, not bit for bit: a sweep keeps the default.

    Args:
        cfg: the vehicle.
        scenario: the scenario.
        seed: the stream's seed.
        start, stop: the episodes [start, stop).
        backend: "native" or "mjx" (when ``backend_obj`` is None).
        settings: physics step, substeps and sensors.
        backend_obj: a backend to reuse, or None.
        pad_to: pad the batch to this many episodes for the jitted truth pass, or None.
        pipeline: native: overlap two groups' physics and control.

    Returns:
        (time (T,), ``Truth``, ``TrueSignals``), numpy.
    """
    be = backend_obj or make_backend(backend, cfg, scenario, settings, stop - start)
    batch = sample_episodes(scenario, cfg, seed, start, stop)
    kw = {} if pipeline or getattr(be, "name", "") != "native" else {"pipeline": False}
    rec = be.run(batch, n_steps_for(scenario, settings), **kw)
    truth = recording_truth(rec, batch, pad_to)
    return rec.time, truth, true_signals(rec, batch, truth)


def simulate_to_file(path, cfg, scenario: Scenario, episodes: int, progress=None, **kw) -> dict:
    """Stream a simulation into one HDF5 log.

    Args:
        path: the HDF5 file to write.
        cfg: the vehicle.
        scenario: the scenario.
        episodes: episodes to simulate.
        progress: ``progress(n)`` after each chunk of n episodes, or None.
        **kw: ``simulate``'s keywords (backend, seed, settings, sensor_params, chunk).

    Returns:
        A summary dict: out, episodes, steps per episode, sample time, episodes with a
        collision, peak contact force, scenario, backend, seed.
    """
    n_coll = 0
    n_ep = 0
    peak_force = 0.0
    n_steps = sample_time = None
    with LogWriter(path) as w:
        for log in simulate(cfg, scenario, episodes, progress=progress, **kw):
            w.append(log)
            tr = log.truth
            n_coll += int(np.sum(np.any(tr.in_collision, axis=1)))
            n_ep += log.n_episodes
            peak_force = max(peak_force, float(np.max(np.linalg.norm(tr.contact_force, axis=-1))))
            n_steps, sample_time = log.n_steps, float(log.time[0, 1] - log.time[0, 0])
            del log, tr   # not held while the next chunk is simulated
    return {"out": str(path), "episodes": n_ep, "steps_per_episode": n_steps,
            "sample_time_s": sample_time,
            "episodes_with_collision": n_coll, "peak_contact_force_N": peak_force,
            "scenario": scenario.family, "backend": kw.get("backend", "native"), "seed": kw.get("seed", 0)}


def generator_json(gen: dict) -> str:
    return json.dumps(gen)
