"""``cio demo``: run ``cio_jax.pipeline.demo`` and render its report.
The parser is ``cio_jax.cli.args.demo``."""

from __future__ import annotations

from cio_jax import model, pipeline, sim
from cio_jax.cli._common import print_json
from cio_jax.cli._options import apply_precision, fmt_metric, progress
from cio_jax.cli.simulate import check_request
from cio_jax.sim import n_steps_for


def run(args) -> int:
    apply_precision(args)
    cfg = model.load(None if args.vehicle == "builtin" else args.vehicle)
    args.chunk = args.episodes  # the demo reads the whole log back: budget all of it
    check_request(args, n_steps_for(sim.Scenario(pipeline.DEMO_SCENARIO), sim.SimConfig()), cfg.n_rotors)
    with progress(args.episodes, "demo: simulate", args) as bar:
        r = pipeline.demo(cfg, args.episodes, args.seed, args.out, args.threshold, progress=bar.update)
    if args.json:
        print_json(r)
    else:
        render(r)
    return 0


def render(r: dict) -> None:
    """The text report of ``cio_jax.pipeline.demo``'s result."""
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
