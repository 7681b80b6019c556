"""``cio sysid thrust LOG.h5``: fit C_T, C_Q (and optionally the motor lag or the PWM map)
from free flight; ``cio sysid stand CSV``: thrust-stand PWM/RPM -> thrust maps."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from cio_jax.cli._common import enable_x64, print_json


def register(sub) -> None:
    p = sub.add_parser("sysid", help="system identification: thrust/torque coefficients from logs",
                       description="System identification (issue 7); see docs/sysid.md.")
    what = p.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    q = what.add_parser("thrust", help="fit C_T, C_Q (or the PWM -> thrust map) from the free-flight part of a log")
    q.add_argument("log", metavar="LOG.h5", help="flight log (cio_jax.flightlog schema)")
    q.add_argument("--vehicle", metavar="FILE", help="vehicle config (default: the one stored in the log)")
    q.add_argument("--inputs", choices=("auto", "speed", "pwm"), default="auto",
                   help="rotor inputs to fit from (default: speed if logged, else PWM)")
    q.add_argument("--motor-lag", action="store_true", help="also fit a first-order motor time constant")
    q.add_argument("--no-cq", action="store_true", help="hold C_Q at the vehicle's value")
    q.add_argument("--force-only", action="store_true",
                   help="fit the force balance alone (no moment windows; C_Q held): C_T when the moment model is in "
                        "doubt (CoM offset, unequal motors)")
    q.add_argument("--no-accel-bias", action="store_true",
                   help="do not fit a per-episode accelerometer bias (default: fitted, and in C_T's uncertainty)")
    q.add_argument("--com-offset", action="store_true",
                   help="also fit the centre of mass's (x, y) offset from the rotor table's origin")
    q.add_argument("--hac-lags", type=int, default=None, metavar="N",
                   help="Newey-West lags for the robust errors (default: from the residuals' autocorrelation)")
    q.add_argument("--window", type=int, default=10, metavar="N", help="samples per moment window (default 10)")
    q.add_argument("--episodes", metavar="I:J", help="use only these episodes (python slice, e.g. 0:10)")
    q.add_argument("--no-truth-mask", action="store_true",
                   help="do not use /truth contact flags to exclude samples (rely on the outlier detector)")
    q.add_argument("--vehicle-out", metavar="FILE",
                   help="where to write the fitted vehicle config (default: LOG.fitted.toml beside the log)")
    q.add_argument("--json", action="store_true", help="print the report as JSON")
    q.add_argument("--plot", metavar="DIR", help="write residual plots (PNG) into DIR")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=run_thrust)
    s = what.add_parser("stand", help="fit PWM -> thrust and RPM -> thrust maps of thrust-stand CSV data")
    s.add_argument("csv", nargs="+", metavar="CSV", help="thrust-stand CSV (columns weight[g], pwm, rpm1..rpm4, ...)")
    s.add_argument("--rotors", type=int, default=4, help="motors on the stand (default 4)")
    s.add_argument("--settle", type=int, default=3, help="samples a PWM level must hold before use (default 3)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--plot", metavar="DIR", help="write fit plots (PNG) into DIR")
    s.set_defaults(func=run_stand)


def _slice(text):
    from cio_jax.errors import CLIError

    try:
        parts = [int(x) if x else None for x in text.split(":")]
        if len(parts) == 1:
            return slice(parts[0], parts[0] + 1)
        return slice(*parts)
    except (ValueError, TypeError):
        raise CLIError(f"--episodes: expected I or I:J (python slice), got {text!r}") from None


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run_thrust(args) -> int:
    enable_x64()
    from cio_jax.errors import CLIError
    from cio_jax.io import read_log
    from cio_jax.model import load
    from cio_jax.sysid import FitOptions, fit_thrust

    if args.window < 2:
        raise CLIError(f"--window: expected >= 2 samples, got {args.window}")
    log = read_log(args.log, episodes=_slice(args.episodes) if args.episodes else None)
    cfg = load(args.vehicle) if args.vehicle else None
    if args.force_only and args.com_offset:
        raise CLIError("--com-offset: the CoM offset is seen only by the moment balance; not with --force-only")
    if args.hac_lags is not None and args.hac_lags < 0:
        raise CLIError(f"--hac-lags: expected >= 0, got {args.hac_lags}")
    opts = FitOptions(inputs=args.inputs, fit_cq=not args.no_cq, motor_lag=args.motor_lag, window=args.window,
                      use_truth=not args.no_truth_mask, force_only=args.force_only,
                      accel_bias=not args.no_accel_bias, com_offset=args.com_offset, hac_lags=args.hac_lags)
    bar = None
    if not args.quiet:  # on stderr: --json output on stdout stays clean
        from tqdm import tqdm

        bar = tqdm(total=opts.rounds, desc="sysid thrust (first round compiles)", unit="round",
                   file=sys.stderr, leave=False)

    def progress(rounds_done, n_rounds, iterations, loss):
        if bar is not None:
            bar.set_description("sysid thrust")
            bar.n = rounds_done
            bar.set_postfix(iterations=iterations, loss=f"{loss:.4g}")
            bar.refresh()

    try:
        fit = fit_thrust(log, cfg, opts, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    out = Path(args.vehicle_out) if args.vehicle_out else Path(args.log).with_suffix(".fitted.toml")
    note = "".join(f"# WARNING: {w}\n" for w in fit.warnings)
    _atomic_text(out, "# Fitted by `cio sysid thrust` from " + str(args.log) + "\n" + note + fit.vehicle.to_toml())
    for w in fit.warnings:
        print(f"cio sysid thrust: warning: {w}", file=sys.stderr)
    report = fit.to_dict()
    report["vehicle_out"] = str(out)
    if args.plot:
        from cio_jax.sysid._report import plot_thrust_fit

        report["plots"] = plot_thrust_fit(fit, Path(args.plot))
    if args.json:
        print_json(report)
        return 0
    from cio_jax.sysid._report import format_thrust_fit

    print(format_thrust_fit(fit, report))
    return 0


def run_stand(args) -> int:
    enable_x64()
    from cio_jax.sysid import fit_thrust_stand

    fits = [fit_thrust_stand(c, settle=args.settle, n_rotors=args.rotors) for c in args.csv]
    report = {"fits": [f.as_dict() for f in fits]}
    if args.plot:
        from cio_jax.sysid._report import plot_stand_fit

        report["plots"] = sum((plot_stand_fit(f, Path(args.plot)) for f in fits), [])
    if args.json:
        print_json(report)
        return 0
    from cio_jax.sysid._report import format_stand_fit

    for f in fits:
        print(format_stand_fit(f))
    for p in report.get("plots", []):
        print(f"plot: {p}")
    return 0
