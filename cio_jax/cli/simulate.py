"""``cio simulate``: simulate a batch of episodes into a flight log (``cio_jax.sim.simulate_to_file``).
The parser is ``cio_jax.cli.args.simulate``."""

from __future__ import annotations

import time

import numpy as np

from cio_jax import model
from cio_jax.cli._common import enable_x64, print_json
from cio_jax.cli._options import LIMITS, check_budget, check_disk, progress
from cio_jax.errors import CLIError
from cio_jax.io import ALL_FIELDS
from cio_jax.sensors import sensors_from_dict
from cio_jax.sim import SimConfig, simulate_to_file
from cio_jax.sim import n_steps_for
from cio_jax.sim.scenarios import load_scenario


def estimate_log_bytes(n_episodes: int, n_steps: int, n_rotors: int = 8) -> int:
    """The bytes of a flight log with every schema field present (an upper bound).

    Args:
        n_episodes: episodes in the log.
        n_steps: samples per episode.
        n_rotors: rotors of the vehicle (the size of the ``R`` axes).

    Returns:
        The size in bytes, in memory or on disk.
    """
    per_step = 0
    for f in ALL_FIELDS:
        inner = 1
        for s in f.shape[2:]:
            inner *= n_rotors if s == "R" else (int(s) if isinstance(s, int) or str(s).isdigit() else 1)
        per_step += inner * np.dtype(f.dtype).itemsize
    return int(n_episodes) * int(n_steps) * per_step


def check_request(args, n_steps: int, n_rotors: int, what: str = "simulate") -> None:
    """Refuse a simulation whose output cannot fit on disk or whose chunk cannot fit in
    memory (estimated before anything runs)."""
    if args.episodes > LIMITS["episodes"] and not args.force:
        raise CLIError(f"--episodes: {args.episodes} episodes is beyond the bound of {LIMITS['episodes']:.0e} "
                       "per command (split the sweep, or --force)")
    chunk = min(args.chunk, args.episodes)
    # a chunk lives a few times over (simulator records, sensor models, the log)
    check_budget(4 * estimate_log_bytes(chunk, n_steps, n_rotors), f"a chunk of {chunk} episodes x {n_steps} "
                 "samples", args, "--chunk")
    check_disk(args.out, estimate_log_bytes(args.episodes, n_steps, n_rotors),
               f"{args.episodes} episodes x {n_steps} samples")


def run(args) -> int:
    enable_x64()
    cfg = model.load(None if args.vehicle == "builtin" else args.vehicle)
    scenario, sensors = load_scenario(args.scenario)
    if args.encoder_bits is not None:
        sensors = {**sensors, "encoder_bits": args.encoder_bits}
    spec, sensor_params = sensors_from_dict(sensors, source=args.scenario)
    settings = SimConfig(sensors=spec, drag=args.drag, wind=args.wind or (0.0, 0.0, 0.0))
    check_request(args, n_steps_for(scenario, settings), cfg.n_rotors)
    t0 = time.perf_counter()
    with progress(args.episodes, f"simulate {scenario.family}", args) as bar:
        summary = simulate_to_file(args.out, cfg, scenario, args.episodes, backend=args.backend, seed=args.seed,
                                   settings=settings, sensor_params=sensor_params,
                                   chunk=min(args.chunk, args.episodes), progress=bar.update)
    summary["wall_time_s"] = time.perf_counter() - t0
    if args.json:
        print_json(summary)
    else:
        render(summary)
    return 0


def render(summary: dict) -> None:
    """One line: what was written where."""
    print(f"wrote {summary['episodes']} episodes x {summary['steps_per_episode']} samples "
          f"({summary['scenario']}, {summary['backend']}, seed {summary['seed']}) to {summary['out']} "
          f"in {summary['wall_time_s']:.1f} s; {summary['episodes_with_collision']} episodes collided, "
          f"peak contact force {summary['peak_contact_force_N']:.0f} N")
