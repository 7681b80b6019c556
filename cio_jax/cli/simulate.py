"""``cio simulate``: simulate a batch of episodes into a flight log."""

from __future__ import annotations

import time

from cio_jax.cli._common import enable_x64, print_json, progress_bar
from cio_jax.sim.scenarios import FAMILIES


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate episodes (MuJoCo) into an HDF5 flight log",
        description="Scenario families: " + ", ".join(FAMILIES) + " (default: wall = flying wall collisions), "
                    "or a TOML file with a [scenario] table (see docs/simulation.md).")
    p.add_argument("--scenario", default="wall", metavar="NAME|FILE",
                   help="one of: " + ", ".join(FAMILIES) + "; or a scenario .toml file")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", metavar="FILE", help="vehicle TOML (default: built-in Rollocopter)")
    p.add_argument("--chunk", type=int, default=256, help="episodes simulated (and written) per chunk")
    p.add_argument("--encoder-bits", type=int, default=None,
                   help="encoder resolution R (2^R counts/rev; default 12, or the scenario file's [sensors])")
    p.add_argument("--out", required=True, metavar="FILE.h5")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from cio_jax import model
    from cio_jax.errors import CLIError
    from cio_jax.sensors.models import sensors_from_dict
    from cio_jax.sim.api import simulate_to_file
    from cio_jax.sim.core import SimSettings
    from cio_jax.sim.scenarios import load_scenario

    if args.episodes < 1:
        raise CLIError(f"--episodes: expected an integer >= 1, got {args.episodes}")
    if args.chunk < 1:
        raise CLIError(f"--chunk: expected an integer >= 1, got {args.chunk}")
    enable_x64()
    cfg = model.load(args.config)
    scenario, sensors = load_scenario(args.scenario)
    if args.encoder_bits is not None:
        sensors = {**sensors, "encoder_bits": args.encoder_bits}
    spec, sensor_params = sensors_from_dict(sensors, source=args.scenario)
    settings = SimSettings(sensors=spec)
    update, close = progress_bar(args.episodes, f"simulate {scenario.family}", not args.json and args.episodes > args.chunk)
    t0 = time.perf_counter()
    try:
        summary = simulate_to_file(args.out, cfg, scenario, args.episodes, backend=args.backend, seed=args.seed,
                                   settings=settings, sensor_params=sensor_params,
                                   chunk=min(args.chunk, args.episodes), progress=update)
    finally:
        close()
    summary["wall_time_s"] = time.perf_counter() - t0
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {summary['episodes']} episodes x {summary['steps_per_episode']} samples "
              f"({summary['scenario']}, {summary['backend']}, seed {summary['seed']}) to {summary['out']} "
              f"in {summary['wall_time_s']:.1f} s; {summary['episodes_with_collision']} episodes collided, "
              f"peak contact force {summary['peak_contact_force_N']:.0f} N")
    return 0
