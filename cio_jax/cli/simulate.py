"""``cio simulate``: simulate a batch of episodes into a flight log."""

from __future__ import annotations

import time

from cio_jax import model
from cio_jax.cli._common import enable_x64, print_json
from cio_jax.cli._options import (H5_SUFFIXES, LIMITS, add_force, add_json, add_quiet, add_vehicle, check_budget,
                                  check_disk, count, estimate_log_bytes, name_or_file, output_file, progress, seed)
from cio_jax.errors import CLIError
from cio_jax.sensors import sensors_from_dict
from cio_jax.sim import SimConfig, simulate_to_file
from cio_jax.sim import n_steps_for
from cio_jax.sim.scenarios import FAMILIES, load_scenario


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate episodes (MuJoCo) into an HDF5 flight log",
        description="Scenario families: " + ", ".join(FAMILIES) + " (default: wall = flying wall collisions), "
                    "or a TOML file with a [scenario] table (see docs/simulation.md).")
    p.add_argument("--scenario", default="wall", metavar="NAME|FILE", type=name_or_file,
                   help="one of: " + ", ".join(FAMILIES) + "; or a scenario .toml file")
    p.add_argument("--episodes", type=count(1), default=64, help="episodes to simulate")
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed (0 .. 2^32-1)")
    add_vehicle(p)
    p.add_argument("--chunk", type=count(1), default=256, help="episodes simulated (and written) per chunk")
    p.add_argument("--encoder-bits", type=count(1, 32), default=None,
                   help="encoder resolution R (2^R counts/rev; default 12, or the scenario file's [sensors])")
    p.add_argument("--out", required=True, metavar="FILE.h5", type=output_file(*H5_SUFFIXES))
    add_json(p)
    add_quiet(p)
    add_force(p, f"more than {LIMITS['episodes']:.0e} episodes or chunks beyond half the available RAM")
    p.set_defaults(func=run)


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
    settings = SimConfig(sensors=spec)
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
