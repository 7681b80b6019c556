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
import json
import math

from cio_jax.cli._options import (LIMITS, add_force, add_quiet, check_budget, count, nonneg_float, plot_target,
                                  positive_float, print_json, progress, seed)
from cio_jax.errors import CLIError

LIMITS.setdefault("mc_samples", 10**9)  # encoder Monte Carlo: points x episodes x steps
MAX_BITS = 64

_LABELS = {
    "direct": {
        "exact": "exact (Lyapunov, 2-state cascade)",
        "paper27": "paper (27) (first stage treated as white)",
        "paper10": "paper (10) as printed",
    },
    "momentum": {
        "exact": "exact (Lyapunov, pseudo-diff. -> observer (5c))",
        "paper27": "paper's method (stages treated as white)",
        "paper10": "paper (10) as printed (direct estimator only)",
    },
}


def _positive(flag: str, v):
    if v is None:
        return v
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise CLIError(f"{flag}: expected a finite number > 0, got {v!r}")
    return float(v)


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


def _validate(args):
    _positive("--ts", args.ts)
    _positive("--tau", args.tau)
    _positive("--signal", args.signal)
    _positive("--inertia", args.inertia)
    _positive("--gain", args.gain)
    _positive("--n-sigma", args.n_sigma)
    if args.mc_speed is not None and not (math.isfinite(args.mc_speed) and args.mc_speed >= 0):
        raise CLIError(f"--mc-speed: expected a finite number >= 0, got {args.mc_speed!r}")
    lo, hi = args.bits_range
    if not (1 <= lo < hi <= 32):
        raise CLIError(f"--bits-range: expected 1 <= MIN < MAX <= 32, got {lo} {hi}")
    if args.mc_episodes < 2:
        raise CLIError(f"--mc-episodes: expected >= 2, got {args.mc_episodes}")
    if args.mc_steps < 100:
        raise CLIError(f"--mc-steps: expected >= 100, got {args.mc_steps}")
    from cio_jax.cli._options import check_time_constant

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


def compute(args) -> dict:
    """The numbers ``run`` prints (also used by tests)."""
    import cio_jax.quantization as Q
    from cio_jax.model import default

    cfg = default()
    J = args.inertia if args.inertia is not None else cfg.wheel_spin_inertia
    K = args.gain if args.gain is not None else cfg.wheel_torque_gain
    gain = K if args.estimator == "momentum" else None
    out = {
        "inputs": {"ts": args.ts, "tau": args.tau, "signal": args.signal, "inertia": J,
                   "estimator": args.estimator, "gain": gain, "n_sigma": args.n_sigma,
                   "form": args.form},
        "results": {},
    }
    for f in Q.FORMULAS:
        if f == "paper10" and args.n_sigma != 3.0:
            r = None  # (10) hard-codes 3 sigma
        else:
            r = float(Q.required_bits(args.signal, args.tau, args.ts, J, args.estimator, gain, f,
                                      args.n_sigma, args.form))
            if not math.isfinite(r):
                raise CLIError(f"--signal / --tau / --ts: the {f} formula gives a non-finite resolution ({r}); "
                               "the inputs are outside its range")
        row = {"label": _LABELS[args.estimator][f], "bits_real": r}
        if r is not None and r < 1:
            # any encoder meets the rule: the real-valued R is no resolution to buy
            row.update(bits=1, q_max=None, q_at_bits=float(Q.quantization_step(1)), exact_n_sigma_at_bits=None,
                       note="any encoder meets the rule (R < 1)")
        elif r is not None and r > MAX_BITS:
            row.update(bits=None, q_max=None, q_at_bits=None, exact_n_sigma_at_bits=None,
                       note=f"no encoder up to {MAX_BITS} bits meets the rule")
        elif r is not None:
            n = int(Q.integer_bits(r))
            sig = float(Q.torque_noise_std(n, args.tau, args.ts, J, args.estimator, gain, "exact",
                                           args.form))
            row.update(bits=n, q_max=float(2 * math.pi * 2.0 ** (-r)),
                       q_at_bits=float(Q.quantization_step(n)),
                       exact_n_sigma_at_bits=args.n_sigma * sig)
        else:
            row.update(bits=None, q_max=None, q_at_bits=None, exact_n_sigma_at_bits=None)
        out["results"][f] = row
    t1, t2 = Q.stage_time_constants(args.tau, args.estimator, gain)
    out["exact_over_white_variance"] = float(Q.cascade_ratio(t1, t2, args.ts))
    out["ramp_gain"] = (1.0 if args.form == "unit" else
                        float(Q.derivative_gain(t1, args.ts) * Q.derivative_gain(t2, args.ts)))
    sens = Q.noise_sensitivity(8.0, args.signal, args.tau, args.ts, J, args.estimator, gain, args.form)
    out["sensitivity"] = {"dbits_dtau": float(sens.dbits_dtau), "dbits_dts": float(sens.dbits_dts)}
    return out


def _table(out: dict) -> str:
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


def _plot(args, out: dict) -> dict:
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    import cio_jax.quantization as Q
    from cio_jax.model import default

    i = out["inputs"]
    J, gain, est, ns = i["inertia"], i["gain"], i["estimator"], i["n_sigma"]
    lo, hi = args.bits_range
    bits = np.linspace(lo, hi, 200)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for f, style in (("exact", "-"), ("paper27", "--"), ("paper10", ":")):
        s = np.sqrt(np.asarray(Q.torque_noise_gain(args.tau, args.ts, J, est, gain, f, args.form))
                    * np.asarray(Q.quantization_variance(jnp.asarray(bits))))
        ax.semilogy(bits, ns * s, style, label=out["results"][f]["label"])
    ax.axhline(args.signal, color="k", lw=0.8, label=f"S = {args.signal} N m")
    info = {}
    if not args.no_mc:
        mc = jax.jit(Q.monte_carlo, static_argnames=("estimator", "n_episodes", "n_steps", "n_burn", "form"))
        rb = jnp.arange(lo, hi + 1, dtype=float)
        t1, t2 = Q.stage_time_constants(args.tau, est, gain)
        n_burn = int(30 * max(float(t1), float(t2)) / args.ts) + 10
        speed = args.mc_speed if args.mc_speed is not None else 1.0 / default().wheel_radius
        key = jax.random.PRNGKey(args.seed)
        kw = dict(inertia=J, estimator=est, gain=gain, n_episodes=args.mc_episodes,
                  n_steps=args.mc_steps, n_burn=n_burn, form=args.form)
        white = mc(key, rb, args.tau, args.ts, Q.white_motion(10.0), **kw)
        c = Q.counts_per_sample(speed, rb, args.ts)
        real = mc(jax.random.fold_in(key, 1), rb, args.tau, args.ts, Q.smooth_motion(c, 0.2, 1.0), **kw)
        sw = ns * np.sqrt(np.asarray(white.torque_var.mean(-1)))
        sr = ns * np.sqrt(np.asarray(real.torque_var.mean(-1)))
        ax.semilogy(np.asarray(rb), sw, "o", mfc="none", label="Monte Carlo, white error")
        ax.semilogy(np.asarray(rb), sr, "x",
                    label=f"Monte Carlo, wheel at {speed:.3g} rad/s (±20 % at 1 Hz)")
        info = {"mc_bits": np.asarray(rb).tolist(), "mc_white_n_sigma": sw.tolist(),
                "mc_wheel_n_sigma": sr.tolist(), "mc_wheel_counts_per_sample": np.asarray(c).tolist(),
                "mc_speed": speed}
    ax.set_xlabel("encoder resolution R [bit]")
    ax.set_ylabel(f"{ns:g} σ of wheel-torque noise [N m]")
    ax.set_title(f"{est}: T_s = {args.ts} s, τ = {args.tau} s, J = {J} kg m²", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    from cio_jax.files import save_figure

    save_figure(fig, _plot_file(args.plot), dpi=120)
    return info


def _plot_file(target) -> str:
    """``--plot``: a directory gets encoder_noise.png inside; a file name is used as is."""
    from pathlib import Path

    from cio_jax.cli._options import PlotDir

    if isinstance(target, PlotDir):
        Path(target).mkdir(parents=True, exist_ok=True)
        return str(Path(target) / "encoder_noise.png")
    return str(target)


def run(args) -> int:
    import jax

    _validate(args)
    with jax.enable_x64(True):  # quantisation variances need float64; scoped, not global
        out = compute(args)
        if args.plot:
            with progress(1, "encoder Monte Carlo (compiles first)", args, unit="plot") as bar:
                out["plot"] = {"file": _plot_file(args.plot), **_plot(args, out)}
                bar.update(1)
    if args.json:
        print_json(out)
    else:
        print(_table(out))
        if args.plot:
            print(f"\nplot written to {out['plot']['file']}")
    return 0
