"""Figures of a detection (``cio_jax.pipeline.detect_log``), for ``cio detect --plot``.

Per episode (at most ``max_episodes``):

* ``detect_epNNN.png``: the whole log, one panel per quantity the detector used -
  the force estimate f^ (x, y only when the force is lateral), the moment estimate
  M^ (only when the moment term ran), the wheel torques (only with the wheel term),
  sqrt(W) with its threshold, and | |a| - g | with the high-g threshold where that
  rule ran; shaded: on the ground (brown), W gated while it settles after take-off
  (yellow), the start of each touchdown (orange), detected events (red), true contact
  (grey, only when the log has truth);
* ``detect_epNNN_events.png``: one zoomed panel per event (up to ``max_zoom``), a
  window of at least 1 s around it, so that a 50 ms impact is visible on a long log.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cio_jax.files import save_figure
from cio_jax.geometry import GRAVITY

_LANDED = dict(color="#8c564b", alpha=0.18)
_SETTLE = dict(color="#e6b800", alpha=0.28)
_TOUCH = dict(color="#17becf", alpha=0.25)


def _shade(ax, t, mask, style):
    if mask is not None and np.any(mask):
        ax.fill_between(t, 0, 1, where=np.asarray(mask, bool), transform=ax.get_xaxis_transform(), lw=0,
                        step="post", **style)


def _events(ax, t, ine):
    """Each event as a red outlined span with a line at its onset (visible at any zoom)."""
    if not np.any(ine):
        return
    d = np.diff(np.concatenate([[0], ine.astype(np.int8), [0]]))
    dt = t[1] - t[0] if len(t) > 1 else 0.0
    for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
        ax.axvspan(t[a], t[b - 1] + dt, facecolor=(1, 0, 0, 0.18), edgecolor="r", lw=0.8)
        ax.axvline(t[a], color="r", lw=0.8)


def _truth(ax, t, tru):
    if tru is not None and np.any(tru):
        ax.fill_between(t, 0, 0.07, where=tru, transform=ax.get_xaxis_transform(), lw=0, step="post",
                        color="k", alpha=0.6)


def _legend_text(res, has_truth):
    parts = ["red: detected events (line at onset)"]
    if np.any(res.mode.landed):
        parts.append("brown: on the ground (W off)")
    if res.mode.settling is not None and np.any(res.mode.settling):
        parts.append("yellow: settling after take-off (W off" + (", high-g on)" if res.options.high_g_at_ground_edges else ")"))
    if res.mode.touchdown is not None and np.any(res.mode.touchdown):
        parts.append("cyan: touchdown (W off" + (", high-g on)" if res.options.high_g_at_ground_edges else ")"))
    if has_truth:
        parts.append("black bar at the bottom: true contact")
    return "; ".join(parts)


def plot_detection(res, outdir, *, truth=None, max_episodes: int = 4, max_zoom: int = 8) -> list[Path]:
    """Write the figures of a detection (module doc).

    Args:
        res: the ``cio_jax.pipeline.DetectResult`` of ``detect_log``.
        outdir: the folder (created with its parents).
        truth: the log's ``Truth``, to shade the true contacts (or None).
        max_episodes: plot at most this many episodes.
        max_zoom: zoom on at most this many events per episode.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    out = res.out
    terms = res.terms
    lateral = res.choice.lateral_force_only
    has_truth = truth is not None and getattr(truth, "in_collision", None) is not None
    hg_used = res.high_g["where"] not in ("off", "off (rolling mode)")
    t_all = np.asarray(res.time)
    accel = None
    files = []
    for e in range(min(t_all.shape[0], max_episodes)):
        t = t_all[e]
        f = np.asarray(out.f_hat[e])
        sw = np.asarray(out.sqrt_W[e])
        ine = np.asarray(out.in_event[e], bool)
        touch = None if res.mode.touchdown is None else np.asarray(res.mode.touchdown[e], bool)
        landed = np.asarray(res.mode.landed[e], bool) & (True if touch is None else ~touch)
        settle = None if res.mode.settling is None else np.asarray(res.mode.settling[e], bool)
        tru = np.asarray(truth.in_collision[e], bool) if has_truth else None
        accel = res_accel(res, e)
        panels = ["force"]
        if "moment" in terms:
            panels.append("moment")
        if "wheel" in terms:
            panels.append("wheel")
        panels.append("sqrtW")
        if hg_used:
            panels.append("highg")

        def draw(ax, name, sl, legend=True):
            tt = t[sl]
            if name == "force":
                comps = "xy" if lateral else "xyz"
                for i, c in enumerate(comps):
                    ax.plot(tt, f[sl, i], lw=0.8, label=f"$\\hat f_{c}$")
                if truth is not None and getattr(truth, "contact_force", None) is not None:
                    ax.plot(tt, np.linalg.norm(np.asarray(truth.contact_force[e])[sl], axis=-1), "k:", lw=1,
                            label="|f| truth")
                ax.set_ylabel("force [N]" + (" (lateral)" if lateral else ""))
            elif name == "moment":
                m = np.asarray(out.m_hat[e])
                for i, c in enumerate("xyz"):
                    ax.plot(tt, m[sl, i], lw=0.8, label=f"$\\hat M_{c}$")
                ax.set_ylabel("moment [N m]")
            elif name == "wheel":
                mw = np.asarray(out.mw_hat[e])
                ax.plot(tt, mw[sl, 0], lw=0.8, label="$\\hat M_{w,l}$")
                ax.plot(tt, mw[sl, 1], lw=0.8, label="$\\hat M_{w,r}$")
                ax.set_ylabel("wheel torque [N m]")
            elif name == "sqrtW":
                ax.plot(tt, sw[sl], "k", lw=0.8, label="$\\sqrt{W}$")
                ax.axhline(res.threshold_on, color="r", ls="--", lw=1, label=f"threshold {res.threshold_on:.3g} N")
                ax.set_ylabel("sqrt(W) [N]")
            elif name == "highg":
                ax.plot(tt, accel[sl], color="tab:purple", lw=0.8, label="| |a| - g |")
                ax.axhline(res.high_g["threshold_m_s2"], color="r", ls="--", lw=1,
                           label=f"high-g {res.high_g['threshold_m_s2'] / GRAVITY:.3g} g ({res.high_g['where']})")
                ax.set_ylabel("|a|-g [m/s$^2$]")
            _shade(ax, tt, landed[sl], _LANDED)
            if settle is not None:
                _shade(ax, tt, settle[sl], _SETTLE)
            if touch is not None:
                _shade(ax, tt, touch[sl], _TOUCH)
            _events(ax, tt, ine[sl])
            if tru is not None:
                _truth(ax, tt, tru[sl])
            if legend:
                ax.legend(loc="upper right", fontsize=7 if sl == slice(None) else 6, ncol=4 if sl == slice(None) else 1)
            ax.grid(alpha=0.3)

        fig, ax = plt.subplots(len(panels), 1, figsize=(11, 1.9 * len(panels) + 1.2), sharex=True, squeeze=False)
        ax = ax[:, 0]
        for a, name in zip(ax, panels):
            draw(a, name, slice(None))
        ax[-1].set_xlabel("t [s]")
        n_ev = int(np.asarray(out.onset[e]).sum())
        import textwrap

        ax[0].set_title(f"episode {e}: {n_ev} event(s); W terms {','.join(terms)}"
                        + (" (fallback: thrust model does not fit)" if res.fallback else "") + "\n"
                        + textwrap.fill(_legend_text(res, has_truth), 150), fontsize=9)
        fig.tight_layout()
        p = outdir / f"detect_ep{e:03d}.png"
        save_figure(fig, p, dpi=90)
        files.append(p)

        evs = [ev for ev in res.events if ev["episode"] == e][:max_zoom]
        if not evs:
            continue
        zp = [pn for pn in panels if pn in ("force", "sqrtW", "highg")]
        fig, ax = plt.subplots(len(zp), len(evs), figsize=(max(7.0, 3.6 * len(evs)), 2.2 * len(zp) + 1.3),
                               squeeze=False)
        dt = res.dt
        for j, ev in enumerate(evs):
            a0 = int(round((ev["onset_s"] - t[0]) / dt))
            b0 = int(round((ev["offset_s"] - t[0]) / dt))
            half = max(0.5, 2.0 * (b0 - a0) * dt)
            lo = max(0, a0 - int(half / dt))
            hi = min(len(t), b0 + int(half / dt) + 1)
            for i, name in enumerate(zp):
                draw(ax[i, j], name, slice(lo, hi), legend=j == 0)
                if j > 0:
                    ax[i, j].set_ylabel("")
            ax[0, j].set_title(f"event {j + 1}: {ev['onset_s']:.3f}-{ev['offset_s']:.3f} s "
                               f"({1e3 * (ev['offset_s'] - ev['onset_s']):.0f} ms, {ev['rule']})", fontsize=8)
            ax[-1, j].set_xlabel("t [s]")
        import textwrap

        fig.suptitle(textwrap.fill(f"episode {e}: each event zoomed; {_legend_text(res, has_truth)}", 110), fontsize=8)
        fig.tight_layout()
        p = outdir / f"detect_ep{e:03d}_events.png"
        save_figure(fig, p, dpi=90)
        files.append(p)
    return files


def res_accel(res, e):
    """| |a| - g | of episode e (the high-g rule's quantity), from the result's log accel."""
    a = np.asarray(res.accel[e], np.float64)
    return np.abs(np.linalg.norm(a, axis=-1) - GRAVITY)
