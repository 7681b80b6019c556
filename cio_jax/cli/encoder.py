"""``cio encoder``: run ``cio_jax.quantization.encoder_report`` (and its plot) and render the table.
The parser is ``cio_jax.cli.args.encoder``."""

from __future__ import annotations

from pathlib import Path

import jax

from cio_jax.cli._options import PlotDir, print_json, progress
from cio_jax.model import default
from cio_jax.quantization import MAX_BITS, encoder_report, plot_encoder_noise


def _plot_file(target) -> str:
    """``--plot``: a directory gets encoder_noise.png inside; a file name is used as is."""
    if isinstance(target, PlotDir):
        Path(target).mkdir(parents=True, exist_ok=True)
        return str(Path(target) / "encoder_noise.png")
    return str(target)


def run(args) -> int:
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
