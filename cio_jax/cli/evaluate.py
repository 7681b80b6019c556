"""``cio evaluate``: check the options against the log, run ``cio_jax.pipeline.evaluate_filter``,
render (``evaluation_text`` or JSON).
The parser is ``cio_jax.cli.args.evaluate``."""

from __future__ import annotations

import dataclasses
import sys

from cio_jax.cli._common import check_rotors, check_time, load_vehicle, print_json, read_log_selected
from cio_jax.cli._inputs import json_object
from cio_jax.cli._options import apply_precision, progress
from cio_jax.cli._phrases import flags_in_doc
from cio_jax.errors import CLIError
from cio_jax.pipeline import (EvaluateOptions, EvaluateResult, FilterOptions, check_delay, default_start,
                              evaluate_filter, evaluation_text, score_target, tuned_ins_config)
from cio_jax.tuning import load_ins_params, load_params


def _load_tuned(path, base):
    """``cio tune``'s parameters over ``base`` plus the provenance's ``export`` record (empty if none)."""
    params, P0, cfg = load_params(path, base=base)
    return params, P0, cfg or {}, json_object(path).get("export") or {}


def run(args) -> int:
    """``cio evaluate``: check the options against the log, evaluate (``evaluate_filter``), render.

    Args:
        args: the parsed arguments.

    Returns:
        The exit status (0).
    """
    dtype = apply_precision(args)
    log = read_log_selected(args.log, args.episodes)
    check_time(log, "cio evaluate")
    check_delay(log, args.delay)
    target = score_target(log)   # what it scores against: a one-line error before anything compiles
    filt = FilterOptions(estimator=args.estimator, preset=args.preset, attitude=args.attitude, motion=args.motion,
                         contact=args.contact, bias=bool(args.bias), ground=args.ground == "on", wheel=args.wheel,
                         normal_std=args.normal_std, accel_limit=args.accel_limit, gyro_limit=args.gyro_limit,
                         aid=args.aid, aid_rate_hz=args.aid_rate,
                         tuned_ekf=(lambda base: _load_tuned(args.params, base)) if args.params else None)
    start = default_start(filt, args.start)   # --params (EKF) scores from the truth start, as it was tuned
    if start == "truth" and target.kind != "truth" and args.estimator == "ins":
        raise CLIError("--start truth: the log has no truth (/truth/position, velocity, quat); the default "
                       "--start align needs none")
    if args.vehicle:
        cfg, _ = load_vehicle(args.vehicle, log, args, "cio evaluate")
        check_rotors(cfg, log)
        log = log.replace(vehicle_toml=cfg.to_toml())
    elif log.vehicle_toml:
        check_rotors(log.vehicle(), log, "/@vehicle_toml")
    for flag, given, have in (("--attitude on", args.attitude == "on", log.attitude),
                              (f"--aid {args.aid}", args.aid not in (None, "none"), log.attitude),
                              ("--wheel", args.wheel, log.encoder_counts)):
        if given and have is None:
            raise CLIError(f"{flag}: the log has no {'/encoder/counts' if flag == '--wheel' else '/imu/attitude'}")
    if args.params and args.estimator == "ins":
        params, doc = load_ins_params(args.params, dtype=dtype)
        cfg = tuned_ins_config(doc)
        for key, now in (("ground", args.ground == "on"), ("wheel", bool(args.wheel))):
            if key in cfg and bool(cfg[key]) != now:
                print(f"cio evaluate: notice: --params {args.params} was tuned with {key} "
                      f"{'on' if cfg[key] else 'off'}, this run has it {'on' if now else 'off'}", file=sys.stderr)
        filt = dataclasses.replace(filt, tuned_ekf=None, tuned_ins=(params, doc))
    runs = 2 if start == "align" and target.kind == "truth" else 1
    with progress(runs, "evaluate (compiles first)", args, unit="run") as bar:
        res = evaluate_filter(log, filt, EvaluateOptions(start=start, events=args.events, when=args.when,
                                                         delay_s=args.delay, drag=args.drag, drag_mu=args.drag_mu,
                                                         drag_mu_scale=args.drag_mu_scale), dtype=dtype, plot_dir=args.plot)
        bar.update(runs)
    res.metrics.update(flags_in_doc(res.metrics, "evaluate"))   # the options its notes name, as flags
    render(res, args, log)
    return 0


def render(res: EvaluateResult, args, log) -> None:
    """Print the result: its JSON (``--json``) or ``evaluation_text``'s table of CIO against IMU only (on a
    wheelless vehicle /mode 1 is "on the ground")."""
    if args.json:
        print_json(res, reasons=res.NULL_REASONS)
    else:
        wheelless = bool(log.vehicle_toml) and not log.vehicle().has_wheels
        print(evaluation_text(res, args.log, events_option=args.events, wheelless=wheelless))


__all__ = ["register"]
