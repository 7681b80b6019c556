"""``cio sysid thrust`` (``cio_jax.sysid.fit_thrust``; the drag fit too where the log has a
velocity reference) and ``cio sysid stand`` (``fit_thrust_stand``): run the fit, write the
fitted vehicle, render.  ``cio sysid drag`` is ``cio_jax.cli.sysid_drag``.
The parser is ``cio_jax.cli.args.sysid``."""

from __future__ import annotations

import sys
from pathlib import Path

from cio_jax import sysid
from cio_jax.cli._common import check_time, enable_x64, print_json, read_log_selected
from cio_jax.cli._options import check_output, progress, write_text_atomic
from cio_jax.cli.sysid_drag import drag_report, given_vehicle
from cio_jax.errors import CLIError


def run_thrust(args) -> int:
    enable_x64()
    log = read_log_selected(args.log, args.episodes)
    cfg = given_vehicle(args, log)
    check_time(log, "cio sysid thrust")
    # FitOptions checks the combinations (--force-only with --com-offset)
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
    drag, drag_text = (None, "") if args.no_drag else drag_report(log, fit.vehicle, args.plot)
    if drag is not None:  # where the log has a velocity reference (sysid.has_velocity)
        report["drag"] = drag
    text = sysid.format_thrust_fit(fit, report) + (f"\n{drag_text}" if drag_text else "")
    print_json(report) if args.json else print(text)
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
