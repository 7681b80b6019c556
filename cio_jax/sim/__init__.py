"""Simulation: scenarios -> MuJoCo (native or MJX) -> sensors -> FlightLog.

Public API::

    simulate(cfg, scenario, episodes, *, backend="native", seed=0, settings=SimConfig(),
             sensor_params=None, chunk=256, progress=None) -> iterator of FlightLog chunks
    simulate_to_file(path, cfg, scenario, episodes, **same) -> summary dict
    simulate_truth(cfg, scenario, seed, start, stop, ...) -> (time, Truth, TrueSignals)
    sample_episodes(scenario, cfg, seed, start, stop), episode_keys(seed, start, stop),
    episode_sensors(keys, spec, params, dt, ...)   an episode depends on (seed, index) only
    episode_encoder_counts(keys, wheel_angle, counts_per_rev)   its encoder readings alone
    Scenario(family, ...), get_scenario(name_or_file), load_scenario(...), FAMILIES, PARTS
    SimConfig(timestep=0.002, substeps=5, sensors=SensorConfig())
    make_backend(name, cfg, scenario, settings, chunk, nthread=None) -> NativeBackend | MjxBackend
    NativeBackend, MjxBackend (cio_jax.sim.mjx_backend; imports MJX)
    MujocoPool(cfg, template, timestep, nthread)   a scenario's MuJoCo model pool for mujoco.rollout

See docs/simulation.md.
"""

from cio_jax.sim.api import (BACKENDS, make_backend, n_steps_for, sample_episodes, simulate, simulate_to_file,
                             simulate_truth)
from cio_jax.sim.core import (SENSOR_DIM, SimConfig, TrueSignals, episode_encoder_counts, episode_keys,
                              episode_sensors, to_flightlog, truth_arrays)
from cio_jax.sim.native import MujocoPool, NativeBackend
from cio_jax.sim.scenarios import (FAMILIES, PARTS, EpisodeBatch, Scenario, get_scenario, load_scenario,
                                   scenario_from_dict)
from cio_jax.sim.scenarios.mazes import WALL_THICK, sample_mazes

__all__ = ["BACKENDS", "FAMILIES", "PARTS", "EpisodeBatch", "MujocoPool", "NativeBackend", "Scenario", "SimConfig",
           "get_scenario", "load_scenario", "make_backend", "simulate", "simulate_to_file", "to_flightlog",
           "TrueSignals", "episode_encoder_counts", "episode_keys", "episode_sensors", "sample_episodes",
           "simulate_truth"]
__all__ += ["SENSOR_DIM", "WALL_THICK", "n_steps_for", "sample_mazes", "scenario_from_dict", "truth_arrays"]
