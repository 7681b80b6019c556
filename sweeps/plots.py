"""Figures of a sweep table (rows of ``run_sweep``): heatmaps over two axes, the
wheel-torque noise against the quantisation theory, Pareto fronts (onset latency vs
false alarms) and ROC-style threshold curves (recall vs false alarms)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cio_jax.files import save_figure


def _numeric_axes(spec, rows):
    out = []
    for a in spec.axes:
        vals = {r[a.name] for r in rows}
        if len(vals) > 1 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out.append(a.name)
    return out


def _val(v):
    return np.nan if v is None else float(v)


def pareto_front(x, y) -> np.ndarray:
    """Indices of the points not dominated in (minimise x, minimise y).

    Args:
        x, y: the two objectives, one value per point (NaN: never on the front).

    Returns:
        The indices of the front, in increasing x.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    idx = np.nonzero(ok)[0]
    front = []
    for i in idx:
        dominated = np.any(ok & (x <= x[i]) & (y <= y[i]) & ((x < x[i]) | (y < y[i])))
        if not dominated:
            front.append(i)
    return np.asarray(sorted(front, key=lambda i: x[i]), int)


def plot_sweep(spec, rows: list[dict[str, Any]], outdir) -> list[str]:
    """Heatmaps, theory plots, Pareto fronts and threshold curves of a sweep table.

    Args:
        spec: the sweep spec (its axes and metrics).
        rows: the table (``run_sweep(...)["rows"]``).
        outdir: the directory to write the PNG files into (created).

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    num = _numeric_axes(spec, rows)
    mets = set(spec.metrics)

    def save(fig, name):
        p = outdir / name
        fig.tight_layout()
        save_figure(fig, p, dpi=100)
        paths.append(str(p))

    # heatmaps over the first two numeric axes (other axes averaged)
    if len(num) >= 2:
        ax0, ax1 = num[0], num[1]
        xs = sorted({r[ax0] for r in rows})
        ys = sorted({r[ax1] for r in rows})
        for m in [m for m in ("recall", "wheel_torque_noise_Nm", "false_alarms_per_min", "onset_latency_s")
                  if m in mets]:
            Z = np.full((len(ys), len(xs)), np.nan)
            for i, yv in enumerate(ys):
                for j, xv in enumerate(xs):
                    v = [_val(r[m]) for r in rows if r[ax0] == xv and r[ax1] == yv]
                    if v and np.isfinite(v).any():
                        Z[i, j] = np.nanmean(v)
            fig, ax = plt.subplots(figsize=(7, 4.5))
            data = np.log10(Z) if m == "wheel_torque_noise_Nm" else Z
            im = ax.imshow(data, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
            ax.set_xlabel(ax0)
            ax.set_ylabel(ax1)
            cb = fig.colorbar(im, ax=ax)
            cb.set_label(("log10 " if m == "wheel_torque_noise_Nm" else "") + m)
            for i in range(len(ys)):
                for j in range(len(xs)):
                    if np.isfinite(Z[i, j]):
                        ax.text(j, i, f"{Z[i, j]:.2g}", ha="center", va="center", fontsize=6, color="w")
            ax.set_title(f"{spec.name}: {m} ({spec.episodes} episodes per point)")
            save(fig, f"heatmap_{m}.png")
    # wheel-torque noise vs encoder bits with the theory
    if "sensors.encoder_bits" in num and "wheel_torque_noise_Nm" in mets:
        other = [a for a in num if a != "sensors.encoder_bits"][:1]
        fig, ax = plt.subplots(figsize=(7, 4.5))
        groups = sorted({r[other[0]] for r in rows}) if other else [None]
        for k, g in enumerate(groups):
            sel = sorted([r for r in rows if g is None or r[other[0]] == g], key=lambda r: r["sensors.encoder_bits"])
            b = [r["sensors.encoder_bits"] for r in sel]
            y = [_val(r["wheel_torque_noise_Nm"]) for r in sel]
            e = [_val(r["wheel_torque_noise_Nm_se"]) for r in sel]
            lab = "" if g is None else f"{other[0]} = {g:g}"
            ax.errorbar(b, y, yerr=e, fmt="o", color=f"C{k % 10}", ms=3, label=f"simulated {lab}")
            if "wheel_torque_noise_theory_Nm" in mets:
                ax.plot(b, [_val(r["wheel_torque_noise_theory_Nm"]) for r in sel], "--", color=f"C{k % 10}", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel("encoder resolution [bits]")
        ax.set_ylabel("wheel-torque noise [N m]")
        ax.set_title("wheel-torque noise (points ± MC s.e.) vs quantisation theory (dashed)")
        ax.legend(fontsize=7)
        save(fig, "torque_noise_vs_bits.png")
    # Pareto: latency vs false alarms
    if {"onset_latency_s", "false_alarms_per_min"} <= mets:
        x = np.array([_val(r["false_alarms_per_min"]) for r in rows])
        y = np.array([_val(r["onset_latency_s"]) for r in rows])
        if np.isfinite(x).any() and np.isfinite(y).any():
            fr = pareto_front(x, y)
            fig, ax = plt.subplots(figsize=(6.5, 4.5))
            ax.plot(x, y, "o", color="0.6", ms=3, label="points")
            if fr.size:
                ax.plot(x[fr], y[fr], "-o", color="C3", ms=4, label="Pareto front")
                for i in fr[:12]:
                    ax.annotate(str(rows[i]["point"]), (x[i], y[i]), fontsize=6)
            ax.set_xlabel("false alarms per minute")
            ax.set_ylabel("onset latency [s]")
            ax.set_title(f"{spec.name}: latency vs false alarms (labels: point id)")
            ax.legend(fontsize=7)
            save(fig, "pareto_latency_false_alarms.png")
    # ROC-style: recall vs false alarms along the threshold
    if "detector.threshold_on" in num and {"recall", "false_alarms_per_min"} <= mets:
        others = [a.name for a in spec.axes if a.name != "detector.threshold_on"]
        keyf = lambda r: tuple(r[o] for o in others)  # noqa: E731
        combos = sorted({keyf(r) for r in rows}, key=repr)[:8]
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        for k, cmb in enumerate(combos):
            sel = sorted([r for r in rows if keyf(r) == cmb], key=lambda r: r["detector.threshold_on"])
            ax.plot([_val(r["false_alarms_per_min"]) for r in sel], [_val(r["recall"]) for r in sel], "-o", ms=3,
                    color=f"C{k % 10}", label=", ".join(f"{o}={v}" for o, v in zip(others, cmb)) or "all")
        ax.set_xlabel("false alarms per minute")
        ax.set_ylabel("recall")
        ax.set_title("threshold curves (one point per detector.threshold_on)")
        ax.legend(fontsize=6)
        save(fig, "roc_threshold.png")
    return paths
