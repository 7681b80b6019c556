"""Figures of an evaluation result (``cio_jax.pipeline.evaluate_log``): the paper's
Fig. 10/11 (velocity estimates vs truth), Fig. 14 (error around collision updates),
velocity drift and NEES.  Plain numpy + matplotlib on the result's ``curves``."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from cio_jax.files import save_figure


def _save(fig, outdir, name):
    p = os.path.join(outdir, name)
    fig.tight_layout()
    save_figure(fig, p, dpi=110)
    return p


def plot_evaluation(result: dict[str, Any], outdir, *, prefix: str = "") -> list[str]:
    """Figures like the paper's Fig. 10/11 (velocity estimates vs truth, flying and
    rolling), Fig. 14 (error around collision updates), plus drift and NEES.

    Args:
        result: ``{"metrics": ..., "curves": ...}`` of an evaluation
            (``EvaluateResult.as_plot_input()``).
        outdir: the folder (created).
        prefix: prepended to each file name.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    c = result["curves"]
    t = c["time"]
    paths = []
    mode = c.get("mode")
    ep_mode = (np.round(np.mean(mode, axis=1)).astype(int) if mode is not None
               else np.zeros(c["truth_vel"].shape[0], int))
    for val, name, fig_no in ((0, "flying", 10), (1, "rolling", 11)):
        eps = np.nonzero(ep_mode == val)[0]
        if eps.size == 0:
            continue
        coll_counts = c["collision"][eps].sum(axis=1)
        e = int(eps[np.argmax(coll_counts)])
        fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        hits = t[c["collision"][e]]
        for i, lab in enumerate(("vx", "vy", "vz")):
            axs[i].plot(t, c["truth_vel"][e, :, i], "k", lw=1.5, label=c.get("truth_label", "truth"))
            axs[i].plot(t, c["vel_cio"][e, :, i], "C0", lw=1, label="CIO")
            axs[i].plot(t, c["vel_imu"][e, :, i], "C3", lw=1, ls="--", label="IMU only")
            for h in hits[:200]:
                axs[i].axvline(h, color="0.8", lw=0.5, zorder=0)
            axs[i].set_ylabel(f"{lab} [m/s]")
        axs[0].legend(loc="upper right", fontsize=8)
        axs[0].set_title(f"CIO EKF, {name} (episode {e}); grey: collision updates (cf. paper Fig. {fig_no})")
        axs[-1].set_xlabel("time [s]")
        paths.append(_save(fig, outdir, f"{prefix}fig{fig_no}_{name}_velocity.png"))
    # Fig. 14: error aligned on collision updates
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    pre, post = int(round(0.5 / dt)), int(round(2.0 / dt))
    segs = {"cio": [], "imu": []}
    E, T = c["collision"].shape
    for e_, k in zip(*np.nonzero(c["collision"])):
        if k - pre < 0 or k + post > T:
            continue
        if k > 0 and c["collision"][e_, k - 1]:
            continue  # first update of a run only
        for tag in segs:
            err = np.linalg.norm(c[f"vel_{tag}"][e_, k - pre:k + post] - c["truth_vel"][e_, k - pre:k + post], axis=-1)
            segs[tag].append(err)
    if segs["cio"]:
        fig, ax = plt.subplots(figsize=(7, 4))
        lag = (np.arange(-pre, post)) * dt
        for tag, col, lab in (("cio", "C0", "CIO"), ("imu", "C3", "IMU only")):
            s = np.array(segs[tag])
            ax.plot(lag, np.median(s, 0), col, label=f"{lab} (median)")
            ax.fill_between(lag, np.percentile(s, 25, 0), np.percentile(s, 75, 0), color=col, alpha=0.2)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel("time from collision update [s]")
        ax.set_ylabel("|v̂ − v| [m/s]")
        ax.set_title(f"Collision updates ({result['metrics'].get('contact_model', '')}), {len(segs['cio'])} events (cf. paper Fig. 14)")
        ax.legend()
        paths.append(_save(fig, outdir, f"{prefix}fig14_collision_update.png"))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, c["vel_err_cio"], "C0", label="CIO")
    ax.plot(t, c["vel_err_imu"], "C3", label="IMU only")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("velocity RMS error [m/s]")
    ax.set_title("Velocity drift over time (RMS over episodes)")
    ax.legend()
    paths.append(_save(fig, outdir, f"{prefix}drift.png"))
    if "vel_nees_cio" in c:
        lo, hi = result["metrics"]["vel_nees_bounds"]
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.semilogy(t, c["vel_nees_cio"], "C0", label="CIO")
        ax.semilogy(t, c["vel_nees_imu"], "C3", label="IMU only")
        ax.axhspan(lo, hi, color="0.85", label="95% χ² bounds")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("average velocity NEES (3 dof)")
        ax.legend()
        paths.append(_save(fig, outdir, f"{prefix}nees.png"))
    return paths
