"""``cio demo``: the whole data flow on built-in defaults, in about a minute.

scenario (flying wall collisions) -> native MuJoCo -> IMU/encoder models -> force
observer (5a) -> detector (8, force term) -> metrics against MuJoCo's contact
forces -> HDF5 log.
"""

from __future__ import annotations

import time

from cio_jax.cli._common import enable_x64, print_json


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate flying wall collisions, detect them from the IMU, score, write a log")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", metavar="FILE", help="vehicle TOML (default: built-in Rollocopter)")
    p.add_argument("--threshold", type=float, default=None, metavar="N",
                   help="detection threshold on sqrt(W) [N] (default: the detector's default)")
    p.add_argument("--out", default="cio_demo.h5", metavar="FILE.h5", help="where to write the simulated log")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def demo(cfg, episodes: int, seed: int, out: str, threshold: float | None = None) -> dict:
    import jax
    import numpy as np

    from cio_jax import detection, pipeline
    from cio_jax.io import read_log
    from cio_jax.sim.api import simulate_to_file
    from cio_jax.sim.scenarios import Scenario

    t0 = time.perf_counter()
    scenario = Scenario("wall")
    sim = simulate_to_file(out, cfg, scenario, episodes, backend="native", seed=seed, chunk=min(episodes, 256))
    t_sim = time.perf_counter() - t0

    log = read_log(out)                       # the estimators see only what a logged flight has
    inputs, dt = detection.inputs_from_log(log)
    kw = {} if threshold is None else {"threshold_on": threshold}
    settings = pipeline.default_settings(cfg.params(), dt, **kw)
    config = pipeline.EstimatorConfig(detector=detection.DetectorConfig(terms=("force",)))
    run = jax.jit(pipeline.run_estimators, static_argnames="config")
    outputs = run(inputs, cfg.params(), settings, config=config)
    metrics = detection.score(outputs, log.truth, dt)
    t_all = time.perf_counter() - t0
    peak = np.linalg.norm(log.truth.contact_force, axis=-1).max(axis=1)
    return {
        "episodes": log.n_episodes, "samples_per_episode": log.n_steps, "sample_time_s": dt,
        "scenario": "wall (flying collisions, native MuJoCo)",
        "detector": {"terms": ["force"], "threshold_N": float(np.asarray(settings.detector.threshold_on))},
        "recall": metrics["recall"], "precision": metrics["precision"],
        "false_alarms_per_min": metrics["false_alarms_per_min"],
        "onset_latency_s": metrics["onset_latency_s"],
        "normal_angle_err_deg": metrics["normal_angle_err_deg"],
        "force_rmse_N": metrics["force_rmse"],
        "n_truth_events": metrics["n_truth"], "n_hits": metrics["n_hits"],
        "median_peak_contact_force_N": float(np.median(peak)),
        "log": sim["out"], "sim_time_s": t_sim, "total_time_s": t_all,
    }


def run(args) -> int:
    from cio_jax import model
    from cio_jax.errors import CLIError

    if args.episodes < 1:
        raise CLIError(f"--episodes: expected an integer >= 1, got {args.episodes}")
    enable_x64()
    cfg = model.load(args.config)
    r = demo(cfg, args.episodes, args.seed, args.out, args.threshold)
    if args.json:
        print_json(r)
        return 0
    fmt = lambda x, spec: "n/a" if x is None else format(x, spec)
    print(f"cio demo: {r['episodes']} flying wall collisions simulated with native MuJoCo "
          f"({r['samples_per_episode']} samples at {1 / r['sample_time_s']:.0f} Hz) in {r['sim_time_s']:.1f} s")
    print(f"  force observer (5a) + detector (8, force term, threshold {r['detector']['threshold_N']:.2f} N on sqrt(W)):")
    print(f"    recall    {fmt(r['recall'], '.3f')}  ({r['n_hits']} of {r['n_truth_events']} collisions)")
    print(f"    precision {fmt(r['precision'], '.3f')}   false alarms {fmt(r['false_alarms_per_min'], '.2f')} /min")
    print(f"    onset latency {fmt(r['onset_latency_s'], '.3f')} s   normal error {fmt(r['normal_angle_err_deg'], '.1f')} deg")
    print(f"    force RMSE during contact {fmt(r['force_rmse_N'], '.1f')} N "
          f"(median peak contact force {r['median_peak_contact_force_N']:.0f} N)")
    print(f"  log written to {r['log']}  (total {r['total_time_s']:.1f} s)")
    return 0
