"""The text report and residual plots of a drag fit (matplotlib imported when plotting)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.files import save_figure
from cio_jax.sysid._report import _plt

_WORD = {"converged": "converged (identified, plausible)", "unidentifiable": "UNIDENTIFIABLE",
         "implausible": "IMPLAUSIBLE"}


def format_drag_fit(fit, report: dict | None = None) -> str:
    """The text report of a drag fit.

    Args:
        fit: a ``DragFit``.
        report: the JSON report with a caller's additions (``plots``), named at the end.

    Returns:
        The report, one line per item, without a trailing newline.
    """
    lines = [f"drag fit, status: {_WORD.get(fit.status, fit.status)}"]
    lines += [f"  status reason: {r}" for r in fit.status_reasons]
    air = "a constant wind fitted per episode" if fit.wind is not None else "still air assumed"
    lines.append(f"  velocity: {fit.velocity_source}; rotor speeds: {fit.rotor_source}; {air}")
    rel = 100 * fit.mu_se / abs(fit.mu) if fit.mu else float("nan")
    lines.append(f"  mu (hover) = {fit.mu:.4g} +- {fit.mu_se:.2g} 1/s ({rel:.0f} %; PX4 EKF2_MCOEF); at the logged "
                 f"rotor speeds {fit.mu_logged:.4g} 1/s")
    if fit.mu_body_zero is not None:
        lines.append(f"  with the body drag held at the vehicle's value; with no body drag mu would be "
                     f"{fit.mu_body_zero:.4g} 1/s ({100 * (fit.mu_body_zero / fit.mu - 1):+.1f} %: the held prior's "
                     "weight on mu, not in its error bar)")
    lines.append(f"  k_r = {fit.k_r:.4g} +- {fit.k_r_se:.2g} N s/m per rev/s per rotor "
                 f"(HAC {fit.stderr_robust.get('k_r', float('nan')):.2g}, "
                 f"white-noise {fit.identifiability['stderr_white'].get('k_r', float('nan')):.2g}; {fit.hac_lags} lags)")
    m = fit.vehicle.total_mass
    for a, axis in enumerate("xy"):
        if fit.cda[a] is not None:
            bc = m / fit.cda[a] if fit.cda[a] > 0 else float("inf")
            lines.append(f"  C_d A {axis} = {fit.cda[a]:.4g} +- {fit.cda_se[a]:.2g} m^2 (ballistic coefficient "
                         f"m/C_dA = {bc:.3g} kg/m^2, PX4 EKF2_BCOEF_{axis.upper()}); rho(k_r, body {axis}) = "
                         f"{fit.rho_rotor_body.get(axis, float('nan')):+.4f}")
        else:
            h = fit.cda_held.get(axis, {})
            lines.append(f"  C_d A {axis} held at {h.get('cda_m2', float('nan')):.4g} m^2 (the vehicle's): "
                         f"{h.get('reason', '')}")
    for a, axis in enumerate("xy"):
        if fit.thrust_axis[a] is not None:
            al, se = fit.thrust_axis[a], fit.thrust_axis_se[a]
            lines.append(f"  thrust axis {axis} = {al:+.4g} +- {se:.2g} ({np.degrees(np.arctan(al)):+.2f} deg off the "
                         f"IMU's z; {al * 9.81:+.3g} m/s^2 at hover)")
        elif axis in fit.thrust_axis_held:
            h = fit.thrust_axis_held[axis]
            lines.append(f"  thrust axis {axis} held at {h['value']:+.4g} (the vehicle's): {h['reason']}")
    for b in fit.bias or []:
        if b["held"]:
            lines.append(f"  {b['parameter']} held at 0 m/s^2")
        else:
            lines.append(f"  {b['parameter']} = {b['value_m_s2']:+.3g} +- {b['stderr_m_s2']:.2g} m/s^2")
    for w in fit.wind or []:
        lines.append(f"  wind (episode {w['episode']}, world x, y) = ({w['value_m_s'][0]:+.3g}, {w['value_m_s'][1]:+.3g})"
                     f" +- ({w['stderr_m_s'][0]:.2g}, {w['stderr_m_s'][1]:.2g}) m/s")
    ident = fit.identifiability
    lines.append(f"  identifiability: condition number {ident['condition_number']:.3g} (unit-diagonal information); "
                 + ("; ".join(f"{p['pair'][0]}, {p['pair'][1]}: rho {p['rho']}" for p in ident["unidentified_pairs"])
                    or "no collinear pair"))
    lines.append(f"  residual RMS (the drag measurement noise, vibration included): x {fit.noise[0]:.3g}, "
                 f"y {fit.noise[1]:.3g} m/s^2 (variance {np.mean(np.square(fit.noise)):.3g} (m/s^2)^2; "
                 "PX4 EKF2_DRAG_NOISE)")
    sp = fit.speed
    lines.append(f"  horizontal speed: RMS {sp['rms']:.3g}, 95 % {sp['p95']:.3g}, largest {sp['max']:.3g} m/s")
    s = fit.samples
    excl = ", ".join(f"{k}: {v}" for k, v in s.items()
                     if k not in ("used", "total", "free flight", "used (before outlier rounds)") and v)
    lines.append(f"  samples: {s['used']} used of {s['total']}" + (f" (excluded: {excl}, and a guard around them)"
                                                                    if excl else ""))
    lines += [f"  warning: {w}" for w in fit.warnings]
    if (report or {}).get("vehicle_out"):
        lines.append(f"  vehicle config with the fitted [drag] written to {report['vehicle_out']}")
    lines += [f"  plot: {p}" for p in (report or {}).get("plots", [])]
    return "\n".join(lines)


def plot_drag_fit(fit, outdir: Path) -> list[str]:
    """Write the plots of a drag fit (PNG): ``drag_residual.png`` (residual against time,
    per body axis) and ``drag_balance.png`` (measured against modelled drag specific force).

    Args:
        fit: a ``DragFit``.
        outdir: the folder (created when missing).

    Returns:
        The paths written.
    """
    plt = _plt()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    pd = fit.plot_data
    t, e = pd["time"], 0
    files = []
    fig, axs = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for a, ax in enumerate(axs):
        ax.plot(t[e] - t[e, 0], pd["residual"][e, :, a], lw=0.5)
        ax.set_ylabel(f"r_{'xy'[a]} [m/s^2]")
        ax.axhline(0.0, color="k", lw=0.5)
    axs[0].set_title(f"drag residual a_xy - model (episode 0; gaps: excluded); RMS x {fit.noise[0]:.3g}, "
                     f"y {fit.noise[1]:.3g} m/s^2; mu = {fit.mu:.3g} +- {fit.mu_se:.2g} 1/s ({fit.status})", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.tight_layout()
    f = outdir / "drag_residual.png"
    save_figure(fig, f, dpi=110)
    files.append(str(f))
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
    m = pd["mask"]
    for a, ax in enumerate(axs):
        v, y, yp = pd["v_xy"][..., a][m], pd["a_xy"][..., a][m], pd["pred_xy"][..., a][m]
        step = max(1, v.size // 4000)
        ax.plot(v[::step], y[::step], ".", ms=1.5, alpha=0.4, label="measured (thrust removed)")
        o = np.argsort(v[::step])
        ax.plot(v[::step][o], yp[::step][o], ".", ms=1.5, color="r", label="fitted model")
        ax.set_xlabel(f"body velocity v_{'xy'[a]} [m/s]")
        ax.set_ylabel(f"a_{'xy'[a]} [m/s^2]")
        ax.legend(fontsize=7)
    fig.suptitle("drag specific force against body velocity (used samples)", fontsize=9)
    fig.tight_layout()
    f = outdir / "drag_balance.png"
    save_figure(fig, f, dpi=110)
    files.append(str(f))
    plt.close("all")
    return files
