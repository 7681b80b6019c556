"""``cio detect LOG.h5 [--json] [--plot DIR]``: observers (5a-5c, 7a-7c) and the
collision detector (8) on any log in the schema (logged or simulated); metrics
against the truth when the log has ``/truth/in_collision``.  The work is
``cio_jax.pipeline.detect_log``; this module parses and renders."""

from __future__ import annotations

from pathlib import Path

import jax

from cio_jax import detection, metrics, pipeline
from cio_jax.cli._common import check_rotors, check_time, load_vehicle, print_json, read_log_selected
from cio_jax.cli._options import (add_episodes, add_precision, apply_precision, add_plot, add_quiet, add_vehicle, check_less,
                                  check_time_constant, input_file, nonneg_float, positive_float, progress)


def register(sub) -> None:
    p = sub.add_parser("detect", help="run the force/moment/wheel-torque observers and the collision detector on a log")
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (schema cio_jax.flightlog, docs/schema.md)")
    p.add_argument("--json", action="store_true", help="machine-readable output (metrics as top-level keys; undefined: null)")
    add_plot(p, "write Fig. 7-style plots to DIR (created with its parents): per episode the whole log (the "
                "terms used, sqrt(W), gated spans, events) and each event zoomed")
    add_vehicle(p, "vehicle TOML or built-in name (crazyflie21, px4_450, rollocopter; default: the log's vehicle_toml, "
                "else the built-in Rollocopter); --config is an alias")
    p.add_argument("--threshold", type=positive_float, default=None, help="detection threshold on sqrt(W) [N] (default: "
                   "max(3 x the log's noise floor, 0.05 x weight), reported; docs/real-logs.md)")
    p.add_argument("--threshold-off", type=positive_float, default=None,
                   help="hysteresis release threshold [N], below the threshold (default 0.7 x threshold)")
    p.add_argument("--min-duration", type=nonneg_float, default=0.02, help="minimum event duration before it is declared [s] (default 0.02)")
    p.add_argument("--terms", default="auto", help="what the detector uses: auto (default: every term of W (8) the log's "
                   "contents allow; when the thrust model does not fit the log (noise floor or hover thrust residual > 25 %% "
                   "of m g, or rotor data slower than 15 Hz) the lateral force and the high-g rule instead, stated), full "
                   "(every term, never the fallback), lateral (the lateral force alone: no thrust map), or a "
                   "comma-separated list of force,lateral,moment,wheel,highg (docs/observers.md)")
    p.add_argument("--baselines", action="store_true", help="also run the flight stacks' crash detectors (high-g, "
                   "ArduCopter crash check, Crazyflie supervisor) and compare (docs/real-logs.md)")
    p.add_argument("--wheel-weight", type=positive_float, default=1.0, metavar="X", help="multiply the wheel-torque weight "
                   "w_we = 1/r^2 of W by X (its noise floor is far below the IMU terms'; docs/observers.md, Results)")
    p.add_argument("--wheel-form", choices=("momentum", "direct"), default="momentum", help="wheel-torque estimate used in W")
    p.add_argument("--highpass", type=positive_float, default=None, metavar="TAU", help="high-pass the IMU-based estimates "
                   "with time constant TAU [s] (paper section 4.1: removes IMU offsets)")
    p.add_argument("--tau", type=positive_float, default=0.1, help="pseudo-differentiator time constant [s] (default 0.1)")
    add_episodes(p)
    add_precision(p, what="the observers and the detector")
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    dtype = apply_precision(args)
    opts = pipeline.DetectOptions(terms=args.terms, threshold=args.threshold, threshold_off=args.threshold_off,
                                  min_duration=args.min_duration, wheel_weight=args.wheel_weight,
                                  wheel_form=args.wheel_form, highpass=args.highpass, tau=args.tau, dtype=dtype,
                                  baselines=args.baselines)
    if args.threshold is not None:
        check_less("--threshold-off", args.threshold_off, "--threshold", args.threshold)
    path = Path(args.log)
    with progress(3, "detect", args, unit="stage") as bar:
        log = read_log_selected(path, args.episodes)
        cfg, vehicle_src = load_vehicle(args.vehicle, log, args, "cio detect")
        check_rotors(cfg, log)
        check_time(log, "cio detect")
        bar.update(1)
        dt = detection.log_sample_time(log)
        check_time_constant("--tau", args.tau, dt, "the log's sample time")
        check_time_constant("--highpass", args.highpass, dt, "the log's sample time")
        res = pipeline.detect_log(log, cfg, opts, vehicle_src=vehicle_src,
                                  runner=jax.jit(pipeline.run_estimators, static_argnames="config"))
        bar.update(2)
        report = {"file": str(path), **res.to_dict()}
        if args.plot:
            report["plots"] = [str(f) for f in metrics.plot_detection(res, Path(args.plot), truth=log.truth)]
        if args.json:
            print_json(report)
        else:
            render(res, report, path, args.terms, pipeline.MAX_EVENTS_LISTED)
    return 0


def render(res, report: dict, path, terms: str, max_listed: int) -> None:
    """The text report of a ``DetectResult`` (``report``: its JSON, with the plots)."""
    fmt = lambda v, f: "n/a" if v is None else f.format(v)
    mode, th, m, events, dt = res.mode, res.threshold, res.scores, res.events, res.dt
    print(f"{path}: {res.n_episodes} episode(s) x {res.n_steps} samples, T_s = {dt * 1e3:.3g} ms, vehicle: {res.vehicle_src}")
    print(f"  thrust model: {res.thrust_check.detail}")
    if res.fallback is not None:
        print("  WARNING: fallback to the terms that do not need the thrust map (lateral force, high-g rule); "
              "--terms full keeps the thrust-map terms")
    if res.thrust_warning is not None:
        print(f"  WARNING: {res.thrust_warning}")
    how = "chosen from the log's contents" if terms == "auto" else f"--terms {terms}"
    print(f"  W terms {','.join(res.terms)} ({how}" + ("; fallback" if res.fallback else "") + "):")
    for line in res.choice.describe():
        print(f"    {line}")
    print(f"    high-g: {res.high_g['reason']}")
    print(f"  flight mode {mode.source}: {mode.detail}; on the ground {100 * mode.landed_fraction:.1f} % of samples")
    spans = report["gated_spans"]
    if spans:
        shown = ", ".join(f"{s['start_s']:.2f}-{s['end_s']:.2f} s {s['why'].split(' (')[0]}" for s in spans[:4])
        print(f"  gated: {len(spans)} span(s){' (--json lists them)' if len(spans) > 4 else ''}: {shown}"
              + (" ..." if len(spans) > 4 else ""))
    fl = "n/a" if th.floor is None else f"{th.floor:.4g} N"
    print(f"  threshold {res.threshold_on:.4g} N on sqrt(W) ({res.chosen_by}; noise floor {fl}) "
          f"(off {res.threshold_off:.4g} N), min duration {res.options.min_duration:g} s")
    print(f"  {len(events)} event(s) detected")
    for ev in events[:20]:
        n = ev["normal"]
        print(f"    ep {ev['episode']:4d}  t = {ev['onset_s']:8.3f} .. {ev['offset_s']:8.3f} s  "
              f"peak sqrt(W) {ev['peak_sqrt_W_N']:7.2f} N  normal ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f})  "
              f"by {ev['rule']}" + (f"  ({ev['phase']})" if ev["phase"] != "flight" else ""))
    if len(events) > 20:
        print(f"    ... ({len(events) - 20} more; --json lists up to {max_listed})")
    if m is None:
        print("  no /truth/in_collision in the log: no metrics")
    else:
        print(f"  against truth ({m['n_truth']} contact events; hit = first detection from "
              f"{m['early_s']:g} s before onset to {m['late_s']:g} s after the end):")
        print(f"    recall {fmt(m['recall'], '{:.3f}')}  precision {fmt(m['precision'], '{:.3f}')}  "
              f"false alarms {fmt(m['false_alarms_per_min'], '{:.2f}')}/min")
        print(f"    onset latency {fmt(m['onset_latency_s'], '{:.3f}')} s  normal error "
              f"{fmt(m['normal_angle_err_deg'], '{:.1f}')} deg  force RMSE {fmt(m['force_rmse'], '{:.2f}')} N  "
              f"moment RMSE {fmt(m['moment_rmse'], '{:.3f}')} N m (during contact, raw truth)")
        print(f"    impulse error {fmt(m['impulse_rel_err_median'], '{:.1%}')} median per event; force "
              f"direction error {fmt(m['force_dir_err_deg'], '{:.1f}')} deg (vs the true force; friction puts "
              f"it {fmt(m['friction_angle_deg'], '{:.1f}')} deg off the normal); force RMSE "
              f"{fmt(m['force_rmse_filtered'], '{:.2f}')} N vs truth filtered at the observer's bandwidth")
    if res.baselines is not None:
        minutes = res.n_episodes * res.n_steps * dt / 60.0
        print("  baselines (flight stacks' crash rules, gated off on the ground like ours; docs/real-logs.md):")
        print(f"    {'detector':24s} {'events':>6s} {'/min':>6s}"
              + (f" {'recall':>7s} {'precision':>9s} {'FA/min':>7s} {'latency s':>9s}" if m is not None else ""))
        rows = [{"name": "cio (this detector)", "n_events": len(events), "events_per_min": len(events) / minutes,
                 **({k: m[k] for k in ("recall", "precision", "false_alarms_per_min", "onset_latency_s")}
                    if m is not None else {})}] + res.baselines
        for r in rows:
            line = f"    {r['name']:24s} {r['n_events']:6d} {r['events_per_min']:6.2f}"
            if m is not None:
                line += (f" {fmt(r.get('recall'), '{:.3f}'):>7s} {fmt(r.get('precision'), '{:.3f}'):>9s} "
                         f"{fmt(r.get('false_alarms_per_min'), '{:.2f}'):>7s} {fmt(r.get('onset_latency_s'), '{:.3f}'):>9s}")
            print(line)
    if "plots" in report:
        print(f"  plots: {', '.join(report['plots'])}")
