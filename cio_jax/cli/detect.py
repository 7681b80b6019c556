"""``cio detect LOG.h5 [--json] [--plot DIR]``: observers (5a-5c, 7a-7c) and the
collision detector (8) on any log in the schema (logged or simulated); metrics
against the truth when the log has ``/truth/in_collision``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.cli._common import check_finite, check_rotors, check_time, enable_x64, load_vehicle, print_json, read_log_selected
from cio_jax.cli._options import (add_episodes, add_precision, apply_precision, add_plot, add_quiet, add_vehicle, check_less, input_file, nonneg_float,
                                  positive_float, progress)
from cio_jax.errors import CLIError
from cio_jax.files import save_figure

MAX_EVENTS_LISTED = 200


def register(sub) -> None:
    p = sub.add_parser("detect", help="run the force/moment/wheel-torque observers and the collision detector on a log")
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (schema cio_jax.flightlog, docs/schema.md)")
    p.add_argument("--json", action="store_true", help="machine-readable output (metrics as top-level keys; undefined: null)")
    add_plot(p, "write Fig. 7-style plots (estimates, sqrt(W), events) to DIR")
    add_vehicle(p, "vehicle TOML or built-in name (crazyflie21, px4_450, rollocopter; default: the log's vehicle_toml, "
                "else the built-in Rollocopter); --config is an alias")
    p.add_argument("--threshold", type=positive_float, default=None,
                   help="detection threshold on sqrt(W) [N] (default: max(3 x the log's noise floor, 0.05 x weight), "
                        "reported; docs/real-logs.md)")
    p.add_argument("--threshold-off", type=positive_float, default=None,
                   help="hysteresis release threshold [N], below the threshold (default 0.7 x threshold)")
    p.add_argument("--min-duration", type=nonneg_float, default=0.02, help="minimum event duration before it is declared [s] (default 0.02)")
    p.add_argument("--terms", default="auto", help="terms of W (8): comma-separated subset of force,moment,wheel "
                                                   "(default auto: every term the log's contents allow, stated)")
    p.add_argument("--baselines", action="store_true",
                   help="also run the flight stacks' crash detectors (high-g, ArduCopter crash check, Crazyflie "
                        "supervisor) and compare (docs/real-logs.md)")
    p.add_argument("--wheel-weight", type=positive_float, default=1.0, metavar="X",
                   help="multiply the wheel-torque weight w_we = 1/r^2 of W by X (its noise floor is far below the IMU terms'; "
                        "docs/observers.md, Results)")
    p.add_argument("--wheel-form", choices=("momentum", "direct"), default="momentum", help="wheel-torque estimate used in W")
    p.add_argument("--highpass", type=positive_float, default=None, metavar="TAU",
                   help="high-pass the IMU-based estimates with time constant TAU [s] (paper section 4.1: removes IMU offsets)")
    p.add_argument("--tau", type=positive_float, default=0.1, help="pseudo-differentiator time constant [s] (default 0.1)")
    add_episodes(p)
    add_precision(p, what="the observers and the detector")
    add_quiet(p)
    p.set_defaults(func=run)


def _vehicle(args, log):
    return load_vehicle(args.vehicle, log, args, "cio detect")


def run(args) -> int:
    from cio_jax import detection

    apply_precision(args)
    requested = None
    if args.terms != "auto":
        requested = tuple(t.strip() for t in args.terms.split(",") if t.strip())
        bad = [t for t in requested if t not in detection.TERMS]
        if bad or not requested:
            raise CLIError(f"--terms: expected 'auto' or a comma-separated subset of {','.join(detection.TERMS)}, "
                           f"got {args.terms!r}")
    if args.threshold is not None:
        check_less("--threshold-off", args.threshold_off, "--threshold", args.threshold)
    path = Path(args.log)
    with progress(3, "detect", args, unit="stage") as bar:
        return _run(args, path, requested, bar)


def _run(args, path, requested, bar) -> int:
    import jax
    import jax.numpy as jnp

    from cio_jax import detection, pipeline

    log = read_log_selected(path, args.episodes)
    cfg, vehicle_src = _vehicle(args, log)
    check_rotors(cfg, log)
    check_time(log, "cio detect")
    bar.update(1)
    dtype = jnp.float32 if args.precision == "float32" else jnp.float64
    vp = cfg.params() if dtype == jnp.float64 else type(cfg.params()).from_config(cfg, dtype=jnp.float32)
    from cio_jax.detection._mode import flight_mode
    from cio_jax.detection._terms import log_inputs
    from cio_jax.detection._threshold import apply_gate, auto_threshold

    inputs, choice = log_inputs(log, cfg, vehicle_src, dtype=dtype, requested_terms=requested)
    terms = choice.terms
    dt = detection.log_sample_time(log)
    from cio_jax.cli._options import check_time_constant

    check_time_constant("--tau", args.tau, dt, "the log's sample time")
    check_time_constant("--highpass", args.highpass, dt, "the log's sample time")
    mode = flight_mode(log, cfg, None if choice.rotor_source == "none" else np.asarray(inputs.rotor_speed), dt)
    gate = mode.gate & choice.rotor_valid

    settings = pipeline.default_settings(
        vp, dt, threshold_on=args.threshold or 1.0, threshold_off=args.threshold_off, min_duration=args.min_duration,
        tau_pd=args.tau, tau_hp=args.highpass if args.highpass else 1.0)
    from cio_jax.observers import ObserverConfig

    w = settings.detector.weights * jnp.asarray([1.0, 1.0, args.wheel_weight], dtype)
    settings = settings._replace(detector=settings.detector._replace(weights=w))

    config = pipeline.EstimatorConfig(
        observer=ObserverConfig(wheel_form=args.wheel_form, highpass=args.highpass is not None),
        detector=detection.DetectorConfig(terms=terms))
    out = jax.jit(pipeline.run_estimators, static_argnames="config")(inputs, vp, settings, config=config)
    out = jax.device_get(out)
    bar.update(2)
    check_finite("sqrt(W)", out.sqrt_W, "the observers' estimates")
    th = auto_threshold(np.asarray(out.sqrt_W), gate, dt, cfg.weight)
    th_on = args.threshold if args.threshold is not None else th.on
    th_off = args.threshold_off if args.threshold_off is not None else 0.7 * th_on
    if args.threshold_off is not None and args.threshold_off > th_on:
        raise CLIError(f"--threshold-off: expected <= the threshold ({th_on:g} N), got {args.threshold_off:g}")
    settings = settings._replace(detector=settings.detector._replace(
        threshold_on=jnp.asarray(th_on, dtype), threshold_off=jnp.asarray(th_off, dtype)))
    out = apply_gate(out, gate, th_on, th_off, args.min_duration, dt)

    t0 = np.asarray(log.time)[:, 0]
    events = pipeline.event_list(out, dt, t0)
    truth = log.truth
    metrics = None
    if truth is not None and truth.in_collision is not None:
        metrics = detection.score(out, truth, dt, bandwidth=float(np.asarray(settings.observer.k_force)))

    report = {
        "file": str(path), "n_episodes": log.n_episodes, "n_steps": log.n_steps, "sample_time_s": dt,
        "vehicle": vehicle_src,
        "terms_used": {t: choice.reasons[t] for t in ("force", "moment", "wheel")},
        "flight_mode": mode.as_dict(),
        "threshold": {**th.as_dict(), "used_N": th_on,
                      "chosen_by": "--threshold" if args.threshold is not None else "default rule: " + th.rule},
        "settings": {"terms": list(terms), "threshold_N": th_on,
                     "threshold_off_N": float(np.asarray(settings.detector.threshold_off)),
                     "min_duration_s": args.min_duration, "wheel_form": args.wheel_form,
                     "weights": np.asarray(settings.detector.weights).tolist(),
                     "highpass_tau_s": args.highpass, "tau_pd_s": args.tau,
                     "float": str(np.asarray(out.sqrt_W).dtype)},
        "n_events": len(events),
        "events": events[:MAX_EVENTS_LISTED],
        "events_truncated": len(events) > MAX_EVENTS_LISTED,
        "truth": metrics is not None,
    }
    if metrics is not None:
        report.update(metrics)
    if args.baselines:
        from cio_jax.detection.baselines import run_baselines, summarize

        report["baselines"] = [summarize(b, dt, truth, t0) for b in run_baselines(log, gate=mode.gate)]
    if args.plot:
        files = plot_outputs(Path(args.plot), log, out, dt, settings, terms)
        report["plots"] = [str(f) for f in files]

    if args.json:
        print_json(report)
        return 0
    print(f"{path}: {log.n_episodes} episode(s) x {log.n_steps} samples, T_s = {dt * 1e3:.3g} ms, vehicle: {vehicle_src}")
    print(f"  W terms {','.join(terms)} (chosen from the log's contents):")
    for line in choice.describe():
        print(f"    {line}")
    print(f"  flight mode {mode.source}: {mode.detail}; on the ground {100 * mode.landed_fraction:.1f} % of samples")
    fl = "n/a" if th.floor is None else f"{th.floor:.4g} N"
    print(f"  threshold {th_on:.4g} N on sqrt(W) ({report['threshold']['chosen_by']}; noise floor {fl}) "
          f"(off {th_off:.4g} N), min duration {args.min_duration:g} s")
    print(f"  {len(events)} event(s) detected")
    for ev in events[:20]:
        n = ev["normal"]
        print(f"    ep {ev['episode']:4d}  t = {ev['onset_s']:8.3f} .. {ev['offset_s']:8.3f} s  "
              f"peak sqrt(W) {ev['peak_sqrt_W_N']:7.2f} N  normal ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f})")
    if len(events) > 20:
        print(f"    ... ({len(events) - 20} more; --json lists up to {MAX_EVENTS_LISTED})")
    if metrics is None:
        print("  no /truth/in_collision in the log: no metrics")
    else:
        fmt = lambda v, f: "n/a" if v is None else f.format(v)
        print(f"  against truth ({metrics['n_truth']} contact events; hit = first detection from "
              f"{metrics['early_s']:g} s before onset to {metrics['late_s']:g} s after the end):")
        print(f"    recall {fmt(metrics['recall'], '{:.3f}')}  precision {fmt(metrics['precision'], '{:.3f}')}  "
              f"false alarms {fmt(metrics['false_alarms_per_min'], '{:.2f}')}/min")
        print(f"    onset latency {fmt(metrics['onset_latency_s'], '{:.3f}')} s  normal error "
              f"{fmt(metrics['normal_angle_err_deg'], '{:.1f}')} deg  force RMSE {fmt(metrics['force_rmse'], '{:.2f}')} N  "
              f"moment RMSE {fmt(metrics['moment_rmse'], '{:.3f}')} N m (during contact, raw truth)")
        print(f"    impulse error {fmt(metrics['impulse_rel_err_median'], '{:.1%}')} median per event; force "
              f"direction error {fmt(metrics['force_dir_err_deg'], '{:.1f}')} deg (vs the true force; friction puts "
              f"it {fmt(metrics['friction_angle_deg'], '{:.1f}')} deg off the normal); force RMSE "
              f"{fmt(metrics['force_rmse_filtered'], '{:.2f}')} N vs truth filtered at the observer's bandwidth")
    if args.baselines:
        minutes = log.n_episodes * log.n_steps * dt / 60.0
        print("  baselines (flight stacks' crash rules, gated off on the ground like ours; docs/real-logs.md):")
        hdr = f"    {'detector':24s} {'events':>6s} {'/min':>6s}"
        if metrics is not None:
            hdr += f" {'recall':>7s} {'precision':>9s} {'FA/min':>7s} {'latency s':>9s}"
        print(hdr)
        rows = [{"name": "cio (this detector)", "n_events": len(events), "events_per_min": len(events) / minutes,
                 **({k: metrics[k] for k in ("recall", "precision", "false_alarms_per_min", "onset_latency_s")}
                    if metrics is not None else {})}] + report["baselines"]
        fmt = lambda v, f: "n/a" if v is None else f.format(v)
        for r in rows:
            line = f"    {r['name']:24s} {r['n_events']:6d} {r['events_per_min']:6.2f}"
            if metrics is not None:
                line += (f" {fmt(r.get('recall'), '{:.3f}'):>7s} {fmt(r.get('precision'), '{:.3f}'):>9s} "
                         f"{fmt(r.get('false_alarms_per_min'), '{:.2f}'):>7s} {fmt(r.get('onset_latency_s'), '{:.3f}'):>9s}")
            print(line)
    if args.plot:
        print(f"  plots: {', '.join(report['plots'])}")
    return 0


def plot_outputs(outdir: Path, log, out, dt, settings, terms, max_episodes: int = 4) -> list[Path]:
    """Fig. 7-style figure per episode: f^, M^, M^_w, sqrt(W) with the threshold and
    the detected (red) and true (grey) contact intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    files = []
    t_all = np.asarray(log.time)
    truth = log.truth
    th = float(np.asarray(settings.detector.threshold_on))
    for e in range(min(log.n_episodes, max_episodes)):
        t = t_all[e]
        fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
        f = np.asarray(out.f_hat[e]); m = np.asarray(out.m_hat[e]); mw = np.asarray(out.mw_hat[e])
        for i, c in enumerate("xyz"):
            ax[0].plot(t, f[:, i], label=f"$\\hat f_{c}$")
            ax[1].plot(t, m[:, i], label=f"$\\hat M_{c}$")
        if truth is not None and truth.contact_force is not None:
            ax[0].plot(t, np.linalg.norm(truth.contact_force[e], axis=-1), "k:", lw=1, label="|f| truth")
        ax[2].plot(t, mw[:, 0], label="$\\hat M_{w,l}$")
        ax[2].plot(t, mw[:, 1], label="$\\hat M_{w,r}$")
        ax[3].plot(t, np.asarray(out.sqrt_W[e]), "k", lw=1, label="$\\sqrt{W}$")
        ax[3].axhline(th, color="r", ls="--", lw=1, label=f"threshold {th:g} N")
        ine = np.asarray(out.in_event[e])
        for a in ax:
            a.fill_between(t, 0, 1, where=ine, color="r", alpha=0.15, transform=a.get_xaxis_transform(), lw=0)
            if truth is not None and truth.in_collision is not None:
                a.fill_between(t, 0, 1, where=np.asarray(truth.in_collision[e], bool), color="k", alpha=0.12,
                               transform=a.get_xaxis_transform(), lw=0)
            a.legend(loc="upper right", fontsize=7, ncol=4)
            a.grid(alpha=0.3)
        ax[0].set_ylabel("force [N]"); ax[1].set_ylabel("moment [N m]")
        ax[2].set_ylabel("wheel torque [N m]"); ax[3].set_ylabel("sqrt(W) [N]"); ax[3].set_xlabel("t [s]")
        ax[0].set_title(f"episode {e}: estimates (red: detected events, grey: true contact); W terms {','.join(terms)}")
        fig.tight_layout()
        p = outdir / f"detect_ep{e:03d}.png"
        save_figure(fig, p, dpi=90)
        files.append(p)
    return files
