"""``cio detect``: run ``cio_jax.pipeline.detect_log`` on a log and render the detection.
The parser is ``cio_jax.cli.args.detect``."""

from __future__ import annotations

from pathlib import Path

import jax

from cio_jax import detection, metrics, pipeline
from cio_jax.cli._common import check_rotors, check_time, load_vehicle, print_json, read_log_selected
from cio_jax.cli._options import apply_precision, check_time_constant, progress
from cio_jax.cli._phrases import flags_in, flags_in_doc


def run(args) -> int:
    dtype = apply_precision(args)
    opts = pipeline.DetectOptions(terms=args.terms, threshold=args.threshold, threshold_off=args.threshold_off,
                                  min_duration=args.min_duration, wheel_weight=args.wheel_weight,
                                  wheel_form=args.wheel_form, highpass=args.highpass, tau=args.tau, dtype=dtype,
                                  baselines=args.baselines, drag=args.drag)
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
        report = flags_in_doc({"file": str(path), **res.to_dict()}, "detect")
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
    flagged = lambda text: flags_in(text, "detect")  # noqa: E731  (the options the library names, as flags)
    print(f"  thrust model: {res.thrust_check.detail}")
    if res.fallback is not None:
        print("  WARNING: fallback to the terms that do not need the thrust map (lateral force, high-g rule); "
              "--terms full keeps the thrust-map terms")
    if res.thrust_warning is not None:
        print(f"  WARNING: {flagged(res.thrust_warning)}")
    how = "chosen from the log's contents" if terms == "auto" else f"--terms {terms}"
    print(f"  W terms {','.join(res.terms)} ({how}" + ("; fallback" if res.fallback else "") + "):")
    for line in res.choice.describe():
        print(f"    {flagged(line)}")
    print(f"    high-g: {res.high_g['reason']}")
    print(f"  flight mode {mode.source}: {mode.detail}; on the ground {100 * mode.landed_fraction:.1f} % of samples")
    spans = report["gated_spans"]
    if spans:
        shown = ", ".join(f"{s['start_s']:.2f}-{s['end_s']:.2f} s {s['why'].split(' (')[0]}" for s in spans[:4])
        print(f"  gated: {len(spans)} span(s){' (--json lists them)' if len(spans) > 4 else ''}: {shown}"
              + (" ..." if len(spans) > 4 else ""))
    fl = "n/a" if th.floor is None else f"{th.floor:.4g} N"
    print(f"  threshold {res.threshold_on:.4g} N on sqrt(W) ({flagged(res.chosen_by)}; noise floor {fl}) "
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
