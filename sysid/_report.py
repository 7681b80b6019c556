"""Text reports and residual plots for the sysid fits (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.files import save_figure

UNITS = {"C_T": "N/(rev/s)^2", "C_Q": "N m/(rev/s)^2", "tau": "s", "pwm_a": "N/us^2", "pwm_b": "N/us",
         "pwm_c": "N", "pwm_alpha": "N", "pwm_beta": "N", "pwm_gamma": "N", "com_x": "m", "com_y": "m"}


def format_thrust_fit(fit, report: dict | None = None) -> str:
    lines = [f"thrust fit ({fit.inputs} inputs), {sum(fit.iterations)} L-BFGS iterations in "
             f"{len(fit.iterations)} rounds, {'converged' if fit.converged else 'NOT converged'}"]
    for k, v in fit.values.items():
        se = fit.stderr.get(k, float("nan"))
        rel = abs(se / v) * 100 if v else float("nan")
        rob = fit.stderr_robust.get(k)
        lags = getattr(fit, "diagnostics", {}).get("hac_lags")
        extra = f", HAC ({lags} lags) +- {rob:.2e}" if rob is not None else ""
        lines.append(f"  {k:10s} = {v:+.6e} +- {se:.2e} {UNITS.get(k, '')}  ({rel:.2g} %{extra})")
    if len(fit.names) > 1:
        lines.append("  correlation: " + "  ".join(f"{n}" for n in fit.names))
        for n, row in zip(fit.names, np.asarray(fit.corr)):
            lines.append(f"    {n:10s} " + " ".join(f"{x:+.3f}" for x in row))
    r = fit.residuals
    lines.append("  force residual m_t a - f_in (the force observer in free flight): RMS x/y/z = "
                 + " / ".join(f"{x:.4g}" for x in r["force_rms_N"]) + " N, mean = "
                 + " / ".join(f"{x:+.3g}" for x in r["force_mean_N"]) + " N")
    if r.get("moment_rms_Nm"):
        lines.append(f"  moment residual over {r['window_s']:.3g} s windows: RMS x/y/z = "
                     + " / ".join(f"{x:.4g}" for x in r["moment_rms_Nm"]) + " N m (window mean)")
    if fit.closed_form:
        cf = fit.closed_form
        lines.append(f"  closed-form least squares: max relative difference {cf['max_rel_diff']:.2e} "
                     f"({cf['max_diff_in_stderr']:.2e} standard errors)")
    if getattr(fit, "accel_bias", None):
        for b in fit.accel_bias:
            lines.append(f"  accelerometer bias, episode {b['episode']} ({'/'.join(b['axes'])}): "
                         + " / ".join(f"{v:+.4f} +- {e:.4f}" for v, e in zip(b["value_m_s2"], b["stderr_m_s2"]))
                         + " m/s^2 (fitted; its uncertainty is in C_T's)")
    bal = getattr(fit, "diagnostics", {}).get("balance") or {}
    if "k_force" in bal and "k_moment" in bal:
        lines.append(f"  thrust scale from the force balance {bal['k_force']:.4f} +- {bal['k_force_se']:.4f}, from the "
                     f"roll/pitch moment balance {bal['k_moment']:.4f} +- {bal['k_moment_se']:.4f}")
    s = fit.samples
    lines.append("  samples: " + ", ".join(f"{k} {v}" for k, v in s.items()))
    for w in getattr(fit, "warnings", []):
        lines.append(f"  WARNING: {w}")
    written = getattr(fit, "written", None)
    if written is not None:
        lines.append("  written to the vehicle config: " + (", ".join(k for k in written if k in
                                                                       ("C_T", "C_Q", "tau", "pwm_a", "pwm_b", "pwm_c"))
                                                             or "nothing"))
    if report and "vehicle_out" in report:
        lines.append(f"  fitted vehicle config: {report['vehicle_out']}")
    for p in (report or {}).get("plots", []):
        lines.append(f"  plot: {p}")
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_thrust_fit(fit, outdir: Path) -> list[str]:
    plt = _plt()
    outdir.mkdir(parents=True, exist_ok=True)
    files = []
    t = fit.time
    e = 0
    fig, axs = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for i, ax in enumerate(axs):
        r = np.where(fit.mask_f[e], fit.r_f[e, :, i], np.nan)
        ax.plot(t[e] - t[e, 0], r, lw=0.5)
        ax.set_ylabel(f"r_f,{'xyz'[i]} [N]")
    axs[0].set_title("force residual m_t a - f_in in free flight (episode 0; gaps: excluded)")
    axs[-1].set_xlabel("t [s]")
    f = outdir / "force_residual.png"
    fig.tight_layout()
    save_figure(fig, f, dpi=110)
    files.append(str(f))
    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    rf = fit.r_f[fit.mask_f]
    for i in range(3):
        axs[0].hist(rf[:, i], bins=80, histtype="step", label="xyz"[i], density=True)
    axs[0].set_xlabel("force residual [N]")
    axs[0].legend()
    if fit.mask_m.any():
        rm = fit.r_m[fit.mask_m]
        for i in range(3):
            axs[1].hist(rm[:, i], bins=80, histtype="step", label="xyz"[i], density=True)
    axs[1].set_xlabel(f"moment-balance residual per {fit.residuals['window_s']:.3g} s window [N m s]")
    axs[1].legend()
    fig.tight_layout()
    f = outdir / "residual_hist.png"
    save_figure(fig, f, dpi=110)
    files.append(str(f))
    return files


def format_stand_fit(sf) -> str:
    p, s = sf.pwm, sf.speed
    lines = [f"thrust stand {sf.source}: tare {sf.tare_g:+.3f} g, {sf.n_rotors} rotors"]
    lines.append(f"  PWM -> thrust per rotor, T = a pwm^2 + b pwm + c  ({p.n} steady samples):")
    for k, v, e in zip(p.names, p.values, p.stderr):
        lines.append(f"    {k} = {v:+.6e} +- {e:.2e}")
    lines.append(f"    residual RMS {p.rms * 1e3:.3f} mN per rotor; optax vs closed form: {p.gd_max_rel_diff:.1e}")
    lines.append(f"  speed -> thrust, thrust = C_T sum n_i^2 (n in rev/s)  ({s.n} samples):")
    lines.append(f"    C_T = {s.values[0]:.6e} +- {s.stderr[0]:.2e} N/(rev/s)^2")
    lines.append(f"    residual RMS {s.rms * 1e3:.3f} mN total; optax vs closed form: {s.gd_max_rel_diff:.1e}")
    return "\n".join(lines)


def plot_stand_fit(sf, outdir: Path) -> list[str]:
    plt = _plt()
    outdir.mkdir(parents=True, exist_ok=True)
    stem = Path(sf.source).stem
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    p = sf.pwm
    x = p.x[:, 1]
    o = np.argsort(x)
    axs[0].plot(x, p.y * 1e3, ".", ms=2, label="steady samples")
    axs[0].plot(x[o], (p.x @ p.values)[o] * 1e3, "-", label="quadratic fit")
    axs[0].set_xlabel("pwm command")
    axs[0].set_ylabel("thrust per rotor [mN]")
    axs[0].legend()
    s = sf.speed
    n2 = s.x[:, 0]
    o = np.argsort(n2)
    axs[1].plot(n2, s.y * 1e3, ".", ms=2, label="steady samples")
    axs[1].plot(n2[o], (s.x @ s.values)[o] * 1e3, "-", label="C_T sum n^2")
    axs[1].set_xlabel("sum n_i^2 [(rev/s)^2]")
    axs[1].set_ylabel("thrust [mN]")
    axs[1].legend()
    fig.suptitle(f"{stem}: RMS {p.rms * 1e3:.2f} mN/rotor (PWM), {s.rms * 1e3:.2f} mN (speed)")
    fig.tight_layout()
    f = outdir / f"stand_{stem}.png"
    save_figure(fig, f, dpi=110)
    return [str(f)]
