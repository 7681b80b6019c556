"""``cio encoder``: the encoder-resolution rule (paper (10), made exact).

    cio encoder --ts 0.01 --tau 0.1 --signal 0.05 [--inertia 0.00975]
                [--estimator direct|momentum] [--gain 10] [--json] [--plot FILE.png]

Prints, for each formula (exact Lyapunov theory, the paper's (27), the paper's (10)
as printed), the least encoder resolution R such that 3 sigma of the wheel-torque
estimate stays below the signal S: real-valued and the integer to buy.  ``--plot``
draws the torque noise (3 sigma) against R: theory lines and Monte-Carlo points
(a wheel whose error is white, and a real wheel at ``--mc-speed``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

from cio_jax.cli._options import (LIMITS, PlotDir, add_force, add_quiet, check_budget, check_time_constant, count,
                                  nonneg_float, plot_target, positive_float, print_json, progress, seed)
from cio_jax.errors import CLIError
from cio_jax.model import default
from cio_jax.quantization import MAX_BITS, encoder_report, plot_encoder_noise

LIMITS.setdefault("mc_samples", 10**9)  # encoder Monte Carlo: points x episodes x steps


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "encoder",
        help="required encoder resolution for wheel-torque detection (paper (10), exact)",
        description=__doc__.split("\n")[0] + "  See docs/quantization.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--ts", type=positive_float, required=True, metavar="S", help="sampling period T_s [s]")
    p.add_argument("--tau", type=positive_float, required=True, metavar="S",
                   help="pseudo-differentiator time constant tau [s]")
    p.add_argument("--signal", type=positive_float, required=True, metavar="NM",
                   help="detection signal S [N m]; the rule is n_sigma * sigma <= S")
    p.add_argument("--inertia", type=positive_float, default=None, metavar="KGM2",
                   help="wheel spin inertia J [kg m^2] (default: the vehicle config's, Table 1)")
    p.add_argument("--estimator", choices=("direct", "momentum"), default="direct",
                   help="direct: J x two pseudo-differentiators; momentum: observer (5c) on J w")
    p.add_argument("--gain", type=positive_float, default=None, metavar="PER_S",
                   help="K_we of the momentum observer [1/s] (default: the vehicle config's)")
    p.add_argument("--form", choices=("paper", "unit"), default="paper",
                   help="discretisation: paper = (25b) as printed; unit = unit ramp gain "
                        "(cio_jax.observers' default pd_form)")
    p.add_argument("--n-sigma", type=positive_float, default=3.0, help="multiple of sigma kept below S")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--plot", metavar="DIR|FILE.png", default=None, type=plot_target,
                   help="draw 3 sigma of the torque noise against R (theory lines, Monte-Carlo points) into "
                        "DIR/encoder_noise.png, or into FILE (.png, .pdf, .svg)")
    p.add_argument("--bits-range", type=count(1, 32), nargs=2, default=(4, 14), metavar=("MIN", "MAX"),
                   help="R range of the plot")
    p.add_argument("--mc-speed", type=nonneg_float, default=None, metavar="RAD_S",
                   help="wheel rate of the 'real wheel' Monte-Carlo points (default: 1 m/s ground speed)")
    p.add_argument("--mc-episodes", type=count(2), default=8, help="Monte-Carlo episodes per point")
    p.add_argument("--mc-steps", type=count(100), default=3000, help="Monte-Carlo samples per episode")
    p.add_argument("--no-mc", action="store_true", help="plot theory lines only")
    p.add_argument("--seed", type=seed, default=0, help="Monte-Carlo PRNG seed (0 .. 2^32-1)")
    add_quiet(p)
    add_force(p, f"Monte Carlo beyond {LIMITS['mc_samples']:.0e} samples or half the available RAM")
    p.set_defaults(func=run)


def _validate(args) -> None:
    """What the argument types cannot check alone: the plot's range and its budget."""
    lo, hi = args.bits_range
    if not (1 <= lo < hi <= 32):
        raise CLIError(f"--bits-range: expected 1 <= MIN < MAX <= 32, got {lo} {hi}")
    check_time_constant("--tau / --ts", args.tau, args.ts, "--ts")
    if args.plot and not args.no_mc:
        points = hi - lo + 1
        n = points * args.mc_episodes * args.mc_steps
        if n > LIMITS["mc_samples"] and not args.force:
            raise CLIError(f"--mc-steps / --mc-episodes: the Monte Carlo would run {n:.3g} samples "
                           f"({points} points x {args.mc_episodes} episodes x {args.mc_steps} steps), beyond the "
                           f"bound of {LIMITS['mc_samples']:.0e} (ask for less, or --force)")
        # two runs, a few float64 arrays per (point, episode, step) while vmapped
        check_budget(2 * 4 * 8 * n, "the Monte Carlo", args, "--mc-steps")


def _plot_file(target) -> str:
    """``--plot``: a directory gets encoder_noise.png inside; a file name is used as is."""
    if isinstance(target, PlotDir):
        Path(target).mkdir(parents=True, exist_ok=True)
        return str(Path(target) / "encoder_noise.png")
    return str(target)


def run(args) -> int:
    _validate(args)
    cfg = default()
    with jax.enable_x64(True):  # quantisation variances need float64; scoped, not global
        report = encoder_report(args.ts, args.tau, args.signal,
                                args.inertia if args.inertia is not None else cfg.wheel_spin_inertia,
                                estimator=args.estimator, n_sigma=args.n_sigma, form=args.form,
                                gain=args.gain if args.gain is not None else cfg.wheel_torque_gain)
        out = report.to_dict()
        if args.plot:
            speed = None if args.no_mc else args.mc_speed if args.mc_speed is not None else 1.0 / cfg.wheel_radius
            with progress(1, "encoder Monte Carlo (compiles first)", args, unit="plot") as bar:
                info = plot_encoder_noise(report, _plot_file(args.plot), tuple(args.bits_range), mc_speed=speed,
                                          mc_episodes=args.mc_episodes, mc_steps=args.mc_steps, seed=args.seed)
                out["plot"] = {"file": _plot_file(args.plot), **info}
                bar.update(1)
    if args.json:
        print_json(out)
    else:
        print(render(out))
        if args.plot:
            print(f"\nplot written to {out['plot']['file']}")
    return 0


def render(out: dict) -> str:
    """The report as the table ``cio encoder`` prints."""
    i = out["inputs"]
    head = (f"encoder resolution for {i['estimator']} wheel-torque estimation: T_s = {i['ts']} s, "
            f"tau = {i['tau']} s, S = {i['signal']} N m, J = {i['inertia']} kg m^2"
            + (f", K_we = {i['gain']} 1/s" if i["gain"] is not None else "")
            + f"; rule {i['n_sigma']:g} sigma <= S; {i['form']} form of (25)")
    lines = [head, "",
             f"{'formula':<50} {'R (real)':>9} {'R':>4} {'q max [rad]':>12} {'exact ' + format(i['n_sigma'], 'g') + 'σ at R [N m]':>20}"]
    for row in out["results"].values():
        if row.get("note"):
            shown = "< 1" if row["bits_real"] < 1 else f"> {MAX_BITS}"
            lines.append(f"{row['label']:<50} {shown:>9} {row['bits'] or 'n/a':>4}  ({row['note']})")
            continue
        if row["bits"] is None:
            lines.append(f"{row['label']:<50} {'n/a':>9}  (paper (10) hard-codes 3 sigma)")
            continue
        lines.append(f"{row['label']:<50} {row['bits_real']:9.4f} {row['bits']:4d} "
                     f"{row['q_max']:12.5f} {row['exact_n_sigma_at_bits']:20.5f}")
    lines += ["",
              f"exact / white-input variance of the cascade: {out['exact_over_white_variance']:.5f}",
              f"ramp (derivative) gain of the discrete cascade: {out['ramp_gain']:.5f} (1 in continuous time)",
              f"dR/dtau = {out['sensitivity']['dbits_dtau']:.4g} bit/s, "
              f"dR/dT_s = {out['sensitivity']['dbits_dts']:.4g} bit/s (exact theory)"]
    return "\n".join(lines)
