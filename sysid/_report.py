"""Text reports and residual plots for the sysid fits (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.files import save_figure
from cio_jax.sysid._types import SysidError

UNITS = {"C_T": "N/(rev/s)^2", "C_Q": "N m/(rev/s)^2", "tau": "s", "pwm_a": "N/us^2", "pwm_b": "N/us",
         "pwm_c": "N", "pwm_alpha": "N", "pwm_beta": "N", "pwm_gamma": "N", "com_x": "m", "com_y": "m"}


def check_finite(fit) -> None:
    """A fit whose parameters or residuals are not finite is an error, never a result
    (a NaN cell in a CSV, values beyond the sensors' range).

    Args:
        fit: a ``ThrustFit`` or a ``StandFit``.

    Raises:
        SysidError: a value or residual of the fit is not finite (names it).
    """
    d = fit.to_dict() if hasattr(fit, "to_dict") else fit.as_dict()
    vals = {}

    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                key = f"{path}.{k}" if path else str(k)
                if k == "value" or str(k).startswith(("residual", "rms")):
                    vals[key] = v
                walk(v, key)

    walk(d, "")
    for name, v in vals.items():
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue
        if a.size and not np.isfinite(a).all():
            src = getattr(fit, "source", None)
            raise SysidError(f"{src + ': ' if src else ''}the fit gives a non-finite {name} "
                             f"({a.ravel()[~np.isfinite(a.ravel())][0]}); check the data (NaN cells, values beyond "
                             "the sensors' range) and the vehicle config")


def fitted_vehicle_text(fit, source: str) -> str:
    """The fitted vehicle config as ``cio sysid thrust`` writes it: a provenance line,
    one ``# WARNING:`` line per warning of the fit, then the TOML.

    Args:
        fit: a ``ThrustFit``.
        source: the log the fit came from (named in the first line).

    Returns:
        The text of the ``.toml`` file.
    """
    note = "".join(f"# WARNING: {w}\n" for w in fit.warnings)
    return "# Fitted by `cio sysid thrust` from " + str(source) + "\n" + note + fit.vehicle.to_toml()


def format_thrust_fit(fit, report: dict | None = None) -> str:
    """The text report of ``cio sysid thrust``.

    Args:
        fit: a ``ThrustFit``.
        report: the JSON report (``fit.to_dict()``) with the CLI's additions
            (``vehicle_out``, ``plots``), named at the end when given.

    Returns:
        The report, one line per item, without a trailing newline.
    """
    status = getattr(fit, "status", "converged" if fit.converged else "not-converged")
    word = {"converged": "converged (identified, plausible)", "not-converged": "NOT CONVERGED",
            "unidentifiable": "UNIDENTIFIABLE", "implausible": "IMPLAUSIBLE",
            "misfit": "MISFIT (moment model)"}.get(status, status)
    lines = [f"thrust fit ({fit.inputs} inputs), {sum(fit.iterations)} L-BFGS iterations in "
             f"{len(fit.iterations)} rounds, status: {word}"]
    for r in getattr(fit, "status_reasons", []) if status != "converged" else []:
        lines.append(f"  status reason: {r}")
    ct_from = getattr(fit, "diagnostics", {}).get("ct_from")
    if ct_from:
        what = "C_T" if fit.inputs == "speed" else "the PWM map"
        lines.append(f"  {what} from the {ct_from}")
    for k, v in fit.values.items():
        se = fit.stderr.get(k, float("nan"))
        rel = abs(se / v) * 100 if v else float("nan")
        rob = fit.stderr_robust.get(k)
        lags = getattr(fit, "diagnostics", {}).get("hac_lags")
        if rob is not None:   # the sandwich (HAC) error carries correlated misfit; the larger one is quoted
            big = max(se, rob)
            rel = abs(big / v) * 100 if v else float("nan")
            lines.append(f"  {k:10s} = {v:+.6e} +- {big:.2e} {UNITS.get(k, '')}  ({rel:.2g} %; HAC ({lags} lags) "
                         f"+- {rob:.2e}, white-noise Hessian +- {se:.2e})")
        else:
            lines.append(f"  {k:10s} = {v:+.6e} +- {se:.2e} {UNITS.get(k, '')}  ({rel:.2g} %)")
    if len(fit.names) > 1:
        note = " (Hessian; PWM terms in x = (pwm - 1500)/500)" if fit.inputs == "pwm" else " (Hessian)"
        lines.append("  correlation" + note + ": " + "  ".join(f"{n}" for n in fit.names))
        for n, row in zip(fit.names, np.asarray(fit.corr)):
            lines.append(f"    {n:10s} " + " ".join(f"{x:+.3f}" for x in row))
    idf = getattr(fit, "identifiability", {}) or {}
    if idf:
        mc = idf.get("max_abs_corr")
        txt = f"  identifiability: condition number {idf.get('condition_number', float('nan')):.3g} (unit-diagonal " \
              "information)"
        if mc:
            txt += f", largest |rho| {abs(mc['rho']):.4f} ({mc['pair'][0]}, {mc['pair'][1]})"
        lines.append(txt)
        for f in idf.get("fixed", []):
            lines.append(f"    {f['parameter']} held at {f['held_at_m_s2']:g} m/s^2: not separable from "
                         f"{[n for n in f['pair'] if not n.startswith('bias_')][0]} (rho = {f['rho']:+.5f}, "
                         f"{f['rule']}); {f['frees_it']} fits it")
        for pr in idf.get("unidentified_pairs", []):
            rho = "n/a" if pr["rho"] is None else f"{pr['rho']:+.5f}"
            lines.append(f"    NOT SEPARABLE: {pr['pair'][0]} and {pr['pair'][1]} (rho = {rho}, {pr['rule']})")
    hov = getattr(fit, "diagnostics", {}).get("hover") or {}
    if "C_T_hover" in hov:
        lines.append(f"  hover check (independent of the fit): m g / mean(sum n^2) = {hov['C_T_hover']:.6e} over "
                     f"{hov['hover_samples']} hover samples; fitted C_T is {100 * hov['C_T_rel_to_hover']:+.2f} % from "
                     f"it; hover speed logged {hov['logged_hover_speed_rev_s']:.1f} rev/s, from the fitted C_T "
                     f"{hov['fitted_hover_speed_rev_s']:.1f} rev/s; sum n^2 varies by {100 * hov['sum_n2_cv']:.2g} % (std/mean)")
    elif "thrust_rel_to_weight" in hov:
        lines.append(f"  hover check: the fitted PWM map gives {hov['mean_thrust_N']:.4g} N over "
                     f"{hov['hover_samples']} hover samples, m g = {hov['weight_N']:.4g} N "
                     f"({100 * hov['thrust_rel_to_weight']:+.2f} %); thrust varies by {100 * hov['thrust_cv']:.2g} %")
    pl = getattr(fit, "plausibility", {}) or {}
    if pl:
        parts = []
        if "accel_bias" in pl:
            parts.append(f"|accel bias| {pl['accel_bias']['max_abs_m_s2']:.3g} <= {pl['accel_bias']['bound_m_s2']:g} m/s^2 "
                         f"{'ok' if pl['accel_bias']['ok'] else 'FAILS'}")
        if "thrust_to_weight" in pl:
            t = pl["thrust_to_weight"]
            parts.append(f"T/W {t['value']:.3g} in [{t['range'][0]:g}, {t['range'][1]:g}] {'ok' if t['ok'] else 'FAILS'}")
        if "hover" in pl:
            h = pl["hover"]
            rel = h.get("C_T_rel_to_hover", h.get("thrust_rel_to_weight"))
            parts.append(f"hover {100 * rel:+.2f} % within {100 * h['bound']:g} % {'ok' if h['ok'] else 'FAILS'}")
        lines.append("  plausibility: " + "; ".join(parts))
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
                         + " m/s^2 (fitted, HAC errors; its uncertainty is in C_T's)")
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
    """Write the residual plots of a thrust fit (PNG): ``force_residual.png``,
    ``residual_hist.png`` and, when the fit has its plot data, ``thrust_balance.png``.

    Args:
        fit: a ``ThrustFit``.
        outdir: the folder (created when missing).

    Returns:
        The paths written.
    """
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
    bias = (getattr(fit, "accel_bias", None) or [None])[0]
    btxt = ""
    if bias is not None:
        bz = dict(zip(bias["axes"], bias["value_m_s2"]))
        btxt = "; fitted accel bias removed: " + ", ".join(f"b_{a} = {v:+.3g} m/s^2" for a, v in bz.items())
        for i, ax in enumerate(axs):
            b = bz.get("xyz"[i])
            if b:   # what the residual would be with the written config alone (no bias state)
                ax.axhline(-fit.vehicle.total_mass * b, color="r", lw=0.8, ls="--",
                           label=f"-m b_{'xyz'[i]}: the residual without the bias")
                ax.legend(loc="upper right", fontsize=7)
    axs[0].set_title(f"force residual m_t (a - b) - f_in in free flight (episode 0; gaps: excluded){btxt}",
                     fontsize=8)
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
    pd = getattr(fit, "plot_data", None) or {}
    if pd:
        files.append(_plot_thrust_balance(plt, fit, pd, outdir))
    return files


def _plot_thrust_balance(plt, fit, pd, outdir: Path) -> str:
    """m a_z (raw accelerometer) against sum n^2 (or the map's thrust) with the fitted line,
    the line the written config alone gives (no bias) and the hover consistency line:
    a C_T that is far off is a line far from the data, whatever the residuals say."""
    m = fit.mask_f
    x, y = pd["x"][m], pd["m_az"][m]
    fig, ax = plt.subplots(figsize=(8, 5))
    k = max(1, x.size // 20000)
    ax.plot(x[::k], y[::k], ".", ms=1.5, alpha=0.4, label="free-flight samples")
    xs = np.linspace(0.0, float(np.max(x)) * 1.05, 50)
    wt = fit.vehicle.total_mass * 9.81
    if fit.inputs == "speed":
        ct = fit.values["C_T"]
        bz = 0.0
        for b in (fit.accel_bias or [])[:1]:
            bz = dict(zip(b["axes"], b["value_m_s2"])).get("z", 0.0)
        ax.plot(xs, ct * xs + fit.vehicle.total_mass * bz, "-", lw=1.2,
                label=f"fit: C_T x + m b_z (C_T = {ct:.4g}, b_z = {bz:+.3g} m/s^2)")
        ax.plot(xs, ct * xs, "--", lw=1.2, label="written config: C_T x (no bias)")
        hov = fit.diagnostics.get("hover", {})
        if "C_T_hover" in hov:
            ax.plot(xs, hov["C_T_hover"] * xs, ":", color="k", lw=1.2,
                    label=f"hover consistency m g / mean(sum n^2) = {hov['C_T_hover']:.4g} "
                          f"(fit {100 * hov['C_T_rel_to_hover']:+.1f} %)")
    else:
        R = fit.vehicle.n_rotors
        pm = fit.vehicle.pwm
        lo, hi = np.percentile(x, [0.5, 99.5])
        xs = np.linspace(max(pm.pwm_min, lo - (hi - lo)), min(pm.pwm_max, hi + (hi - lo)), 100)
        ax.plot(xs, R * (pm.a * xs**2 + pm.b * xs + pm.c), "-", lw=1.2,
                label="fitted map: n_rotors x T(pwm), all rotors at that PWM")
        a0, b0, c0 = pd["prior_pwm"]
        ax.plot(xs, R * (a0 * xs**2 + b0 * xs + c0), ":", color="k", lw=1.0, label="the config's map before the fit")
    ax.axhline(wt, color="grey", lw=0.6, label="m g")
    lo, hi = np.percentile(x, [0.5, 99.5])
    pad = 0.5 * (hi - lo) + 1e-12
    ax.set_xlim(max(0.0, lo - pad), hi + pad)
    ylo, yhi = np.percentile(y, [0.5, 99.5])
    ypad = 0.5 * (yhi - ylo) + 0.05 * wt
    ax.set_ylim(min(ylo, 0.5 * wt) - ypad, max(yhi, 1.2 * wt) + ypad)
    ax.set_xlabel(pd["x_label"])
    ax.set_ylabel("m a_z [N] (raw accelerometer)")
    ax.set_title(f"thrust balance, status: {getattr(fit, 'status', '?')}", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    f = outdir / "thrust_balance.png"
    save_figure(fig, f, dpi=110)
    return str(f)


def format_stand_fit(sf) -> str:
    """The text report of one ``cio sysid stand`` fit.

    Args:
        sf: a ``StandFit``.

    Returns:
        The report, without a trailing newline.
    """
    p, s = sf.pwm, sf.speed
    lines = [f"thrust stand {sf.source}: tare {sf.tare_g:+.3f} g, {sf.n_rotors} rotors"]
    lines.append(f"  PWM -> thrust per rotor, T = a pwm^2 + b pwm + c  ({p.n} steady samples):")
    for k, v, e in zip(p.names, p.values, p.stderr):
        lines.append(f"    {k} = {v:+.6e} +- {e:.2e}")
    lines.append(f"    residual RMS {p.rms * 1e3:.3f} mN per rotor; optax vs closed form: {p.gd_max_rel_diff:.1e}")
    idf = getattr(p, "identifiability", None) or {}
    if "max_abs_corr" in idf:
        mc = idf["max_abs_corr"]
        lines.append(f"    identifiability (basis centred on the levels): condition number {idf['condition_number']:.3g}, "
                     f"largest |rho| {abs(mc['rho']):.4f} ({mc['pair'][0]}, {mc['pair'][1]})")
    lines.append(f"  speed -> thrust, thrust = C_T sum n_i^2 (n in rev/s)  ({s.n} samples):")
    lines.append(f"    C_T = {s.values[0]:.6e} +- {s.stderr[0]:.2e} N/(rev/s)^2")
    lines.append(f"    residual RMS {s.rms * 1e3:.3f} mN total; optax vs closed form: {s.gd_max_rel_diff:.1e}")
    return "\n".join(lines)


def plot_stand_fit(sf, outdir: Path) -> list[str]:
    """Write the fit plot of a thrust-stand file (``stand_<stem>.png``).

    Args:
        sf: a ``StandFit``.
        outdir: the folder (created when missing).

    Returns:
        The paths written (one).
    """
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
