"""``cio sysid thrust LOG.h5``: fit C_T, C_Q (and optionally the motor lag or the PWM map)
from free flight; ``cio sysid stand CSV``: thrust-stand PWM/RPM -> thrust maps."""

from __future__ import annotations

import sys
from pathlib import Path

from cio_jax.cli._common import check_rotors, check_time, enable_x64, print_json, read_log_selected
from cio_jax.cli._options import (add_episodes, add_plot, add_quiet, add_vehicle, check_output, count, input_file,
                                  output_file, progress, text_file, write_text_atomic)
from cio_jax.errors import CLIError

# The library (and with it jax) is imported when a command runs, not when ``cio``
# builds its parser: every subcommand module is imported for that.

_H = {  # help of the thrust fit's flags
    "inputs": "rotor inputs to fit from (default: speed if logged, else PWM)",
    "motor-lag": "also fit a first-order motor time constant", "no-cq": "hold C_Q at the vehicle's value",
    "force-only": "fit the force balance alone (no moment windows; C_Q held): C_T when the moment model is in "
                  "doubt (CoM offset, unequal motors)",
    "no-accel-bias": "do not fit a per-episode accelerometer bias (default: fitted where the data separate it "
                     "from the thrust, else held at 0 and reported)",
    "fit-accel-bias": "fit the accelerometer bias on every axis even where the data cannot separate it from the "
                      "thrust (the status then says unidentifiable)",
    "ct-from": "rows that determine C_T: auto (default: the force rows, and the moment rows too only when their "
               "balance agrees with the force rows'), force, or joint (all rows)",
    "allow-unidentifiable": "write the fitted config even when the status is unidentifiable (default: exit 2 "
                            "naming the pair)",
    "com-offset": "also fit the centre of mass's (x, y) offset from the rotor table's origin",
    "hac-lags": "Newey-West lags for the robust errors (default: from the residuals' autocorrelation)",
    "no-truth-mask": "do not use /truth contact flags to exclude samples (rely on the outlier detector)",
    "vehicle-out": "where to write the fitted vehicle config (default: LOG.fitted.toml beside the log)",
}


def register(sub) -> None:
    p = sub.add_parser("sysid", help="system identification: thrust/torque coefficients from logs",
                       description="System identification; see docs/sysid.md.")
    what = p.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    q = what.add_parser("thrust", help="fit C_T, C_Q (or the PWM -> thrust map) from the free-flight part of a log")
    q.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
    add_vehicle(q, "vehicle config (default: the one stored in the log); --config is an alias")
    q.add_argument("--inputs", choices=("auto", "speed", "pwm"), default="auto", help=_H["inputs"])
    for flag in ("motor-lag", "no-cq", "force-only"):
        q.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    bias = q.add_mutually_exclusive_group()
    for flag in ("no-accel-bias", "fit-accel-bias"):
        bias.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    q.add_argument("--ct-from", choices=("auto", "force", "joint"), default="auto", help=_H["ct-from"])
    for flag in ("allow-unidentifiable", "com-offset"):
        q.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    q.add_argument("--hac-lags", type=count(0), default=None, metavar="N", help=_H["hac-lags"])
    q.add_argument("--window", type=count(2), default=10, metavar="N", help="samples per moment window (default 10)")
    add_episodes(q, "use only these episodes: N, A:B, A:, :B or i,j,k (default: all)")
    q.add_argument("--no-truth-mask", action="store_true", help=_H["no-truth-mask"])
    q.add_argument("--vehicle-out", metavar="FILE", type=output_file(".toml"), help=_H["vehicle-out"])
    q.add_argument("--json", action="store_true", help="print the report as JSON")
    add_plot(q, "write residual plots (PNG) into DIR")
    add_quiet(q)
    q.set_defaults(func=run_thrust)
    s = what.add_parser("stand", help="fit PWM -> thrust and RPM -> thrust maps of thrust-stand CSV data")
    s.add_argument("csv", nargs="+", metavar="CSV", type=text_file, help="thrust-stand CSV (columns weight[g], pwm, rpm1..rpm4, ...)")
    s.add_argument("--rotors", type=count(1, 64), default=4, help="motors on the stand (default 4)")
    s.add_argument("--settle", type=count(1), default=3, help="samples a PWM level must hold before use (default 3)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    add_plot(s, "write fit plots (PNG) into DIR")
    add_quiet(s)
    s.set_defaults(func=run_stand)


def run_thrust(args) -> int:
    enable_x64()
    from cio_jax import sysid
    from cio_jax.model import load

    log = read_log_selected(args.log, args.episodes)
    cfg = load(None if args.vehicle == "builtin" else args.vehicle) if args.vehicle else None
    if cfg is not None:
        check_rotors(cfg, log)
    elif log.vehicle_toml:
        check_rotors(log.vehicle(), log, "/@vehicle_toml")
    check_time(log, "cio sysid thrust")
    if args.force_only and args.com_offset:
        raise CLIError("--com-offset: the CoM offset is seen only by the moment balance; not with --force-only")
    opts = sysid.FitOptions(inputs=args.inputs, fit_cq=not args.no_cq, motor_lag=args.motor_lag, window=args.window,
                            use_truth=not args.no_truth_mask, force_only=args.force_only,
                            accel_bias=not args.no_accel_bias, bias_auto=not args.fit_accel_bias,
                            com_offset=args.com_offset, hac_lags=args.hac_lags, ct_from=args.ct_from)
    out = Path(args.vehicle_out) if args.vehicle_out else Path(args.log).with_suffix(".fitted.toml")
    if not args.vehicle_out:  # the default output: checked before the fit, like --vehicle-out
        check_output(str(out), ".toml", flag="--vehicle-out (default: beside the log)")
    if cfg is None and not log.vehicle_toml:
        raise CLIError("/@vehicle_toml: the log has no vehicle config and none was given; thrust fitting "
                       "needs the mass, inertia and rotor layout (--vehicle FILE)")
    with progress(opts.rounds, "sysid thrust (first round compiles)", args, unit="round") as bar:
        def on_round(rounds_done, n_rounds, iterations, loss):
            bar.set(rounds_done, "sysid thrust", total=n_rounds, iterations=iterations, loss=f"{loss:.4g}")

        fit = sysid.fit_thrust(log, cfg, opts, progress=on_round)
    sysid.check_finite(fit)
    if fit.status == "unidentifiable" and not args.allow_unidentifiable:
        raise CLIError(f"{args.log}: " + "; ".join(fit.status_reasons) + "; " + _frees(fit)
                       + " (nothing written; --allow-unidentifiable writes the fit anyway)")
    write_text_atomic(out, sysid.fitted_vehicle_text(fit, args.log), "--vehicle-out")
    for w in fit.warnings:
        print(f"cio sysid thrust: warning: {w}", file=sys.stderr)
    report = {**fit.to_dict(), "vehicle_out": str(out)}
    if args.plot:
        report["plots"] = sysid.plot_thrust_fit(fit, Path(args.plot))
    print_json(report) if args.json else print(sysid.format_thrust_fit(fit, report))
    return 0


def _frees(fit) -> str:
    """What to do about the unidentified pairs, by option name."""
    names = {n for p in fit.identifiability.get("unidentified_pairs", []) for n in p["pair"]}
    if any(n.startswith("bias_") for n in names):
        return "drop --fit-accel-bias (the default holds such a bias at 0) or give a flight with more thrust variation"
    if names & {"pwm_alpha", "pwm_beta", "pwm_gamma"}:
        return ("the PWM range flown is too narrow for a quadratic map: fit the map on a thrust stand (cio sysid stand) "
                "or log rotor speeds (--inputs speed)")
    if "C_Q" in names or "com_x" in names or "com_y" in names:
        return "--no-cq or drop --com-offset, or give a flight with more yaw / roll-pitch excitation"
    return "give a flight with more excitation"


def run_stand(args) -> int:
    enable_x64()
    from cio_jax import sysid

    fits = [sysid.fit_thrust_stand(c, settle=args.settle, n_rotors=args.rotors) for c in args.csv]
    for f in fits:
        sysid.check_finite(f)
    report = {"fits": [f.as_dict() for f in fits]}
    if args.plot:
        report["plots"] = sum((sysid.plot_stand_fit(f, Path(args.plot)) for f in fits), [])
    if args.json:
        print_json(report)
        return 0
    print("\n".join([sysid.format_stand_fit(f) for f in fits] + [f"plot: {p}" for p in report.get("plots", [])]))
    return 0
