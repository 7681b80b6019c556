"""``cio demo``: the whole data flow on built-in defaults, in about a minute.

scenario (flying wall collisions) -> native MuJoCo -> IMU/encoder models -> force
observer (5a) -> detector (8, force term) -> metrics against MuJoCo's contact
forces -> HDF5 log.
"""

from __future__ import annotations

import time

from cio_jax.cli._common import print_json
from cio_jax.cli._options import (H5_SUFFIXES, LIMITS, add_force, add_json, add_precision, apply_precision, add_quiet, add_vehicle, count, fmt_metric,
                                  output_file, positive_float, progress, seed)


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate flying wall collisions, detect them from the IMU, score, write a log")
    p.add_argument("--episodes", type=count(1), default=64, help="episodes to simulate")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed (0 .. 2^32-1)")
    add_vehicle(p)
    p.add_argument("--threshold", type=positive_float, default=None, metavar="N",
                   help="detection threshold on sqrt(W) [N] (default: the detector's default)")
    p.add_argument("--out", default="cio_demo.h5", metavar="FILE.h5", type=output_file(*H5_SUFFIXES),
                   help="where to write the simulated log")
    add_json(p)
    add_quiet(p)
    add_precision(p, what="the observers and the detector (the simulation always runs in float64)")
    add_force(p, f"more than {LIMITS['episodes']:.0e} episodes")
    p.set_defaults(func=run)


def demo(cfg, episodes: int, seed: int, out: str, threshold: float | None = None, progress=None) -> dict:
    import jax
    import numpy as np

    from cio_jax import detection, pipeline
    from cio_jax.io import read_log
    from cio_jax.sim.api import simulate_to_file
    from cio_jax.sim.scenarios import Scenario

    t0 = time.perf_counter()
    scenario = Scenario("wall")
    with jax.enable_x64(True):  # the simulated log does not depend on the estimators' precision
        sim = simulate_to_file(out, cfg, scenario, episodes, backend="native", seed=seed, chunk=min(episodes, 256),
                               progress=progress)
    t_sim = time.perf_counter() - t0

    log = read_log(out)                       # the estimators see only what a logged flight has
    vp = type(cfg.params()).from_config(cfg, dtype=jax.numpy.zeros(()).dtype)
    inputs, dt = detection.inputs_from_log(log, vp)
    kw = {} if threshold is None else {"threshold_on": threshold}
    settings = pipeline.default_settings(vp, dt, **kw)
    config = pipeline.EstimatorConfig(detector=detection.DetectorConfig(terms=("force",)))
    run = jax.jit(pipeline.run_estimators, static_argnames="config")
    det = pipeline.detect(inputs, vp, settings, config, dt=dt, truth=log.truth, runner=run)
    metrics = det.scores
    k_f = float(np.asarray(settings.observer.k_force))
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
        "observer_bandwidth_per_s": k_f,
        "force_rmse_filtered_N": metrics["force_rmse_filtered"],
        "impulse_rel_err_median": metrics["impulse_rel_err_median"],
        "impulse_rel_err_mean": metrics["impulse_rel_err_mean"],
        "impulse_true_median_Ns": metrics["impulse_true_median_Ns"],
        "force_dir_err_deg": metrics["force_dir_err_deg"],
        "force_dir_err_median_deg": metrics["force_dir_err_median_deg"],
        "friction_angle_deg": metrics["friction_angle_deg"],
        "n_truth_events": metrics["n_truth"], "n_hits": metrics["n_hits"],
        "median_peak_contact_force_N": float(np.median(peak)),
        "log": sim["out"], "sim_time_s": t_sim, "total_time_s": t_all,
        "float": str(np.asarray(det.outputs.sqrt_W).dtype),
    }


def run(args) -> int:
    from cio_jax import model
    from cio_jax.cli.simulate import check_request
    from cio_jax.sim.api import n_steps_for
    from cio_jax.sim.core import SimSettings
    from cio_jax.sim.scenarios import Scenario

    apply_precision(args)
    cfg = model.load(None if args.vehicle == "builtin" else args.vehicle)
    args.chunk = args.episodes  # the demo reads the whole log back: budget all of it
    check_request(args, n_steps_for(Scenario("wall"), SimSettings()), cfg.n_rotors)
    with progress(args.episodes, "demo: simulate", args) as bar:
        r = demo(cfg, args.episodes, args.seed, args.out, args.threshold, progress=bar.update)
    if args.json:
        print_json(r)
        return 0
    fmt = lambda x, spec: fmt_metric(x, spec, "no events")
    print(f"cio demo: {r['episodes']} flying wall collisions simulated with native MuJoCo "
          f"({r['samples_per_episode']} samples at {1 / r['sample_time_s']:.0f} Hz) in {r['sim_time_s']:.1f} s")
    print(f"  force observer (5a) + detector (8, force term, threshold {r['detector']['threshold_N']:.2f} N on sqrt(W)):")
    print(f"    recall    {fmt(r['recall'], '.3f')}  ({r['n_hits']} of {r['n_truth_events']} collisions)")
    print(f"    precision {fmt(r['precision'], '.3f')}   false alarms {fmt(r['false_alarms_per_min'], '.2f')} /min")
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"
    print(f"    onset latency {fmt(r['onset_latency_s'], '.3f')} s")
    print(f"    impulse per collision: error {pct(r['impulse_rel_err_median'])} median, "
          f"{pct(r['impulse_rel_err_mean'])} mean (estimated vs true integral of f dt; "
          f"median true impulse {fmt(r['impulse_true_median_Ns'], '.2f')} N s)")
    print(f"    force direction error {fmt(r['force_dir_err_deg'], '.1f')} deg mean, "
          f"{fmt(r['force_dir_err_median_deg'], '.1f')} median (against the true contact force)")
    print(f"    wall-normal error {fmt(r['normal_angle_err_deg'], '.1f')} deg: the true force itself is "
          f"{fmt(r['friction_angle_deg'], '.1f')} deg off the normal (friction, median)")
    print(f"    force RMSE during contact {fmt(r['force_rmse_filtered_N'], '.1f')} N against the truth filtered at "
          f"the observer's bandwidth K = {r['observer_bandwidth_per_s']:g} /s "
          f"({fmt(r['force_rmse_N'], '.1f')} N against the raw truth, median peak {r['median_peak_contact_force_N']:.0f} N: "
          f"a {1e3 / r['observer_bandwidth_per_s']:.0f} ms filter cannot follow a ms impact)")
    print(f"  log written to {r['log']}  (total {r['total_time_s']:.1f} s)")
    return 0
