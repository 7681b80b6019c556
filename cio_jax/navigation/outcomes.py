"""Outcomes of closed-loop runs: success, crash, time to goal, collisions per
minute, velocity and position error over time and their boundedness; plots
(top-down trajectories over the maze like the paper's Fig. 12/15, error over time)
and a short GIF of one episode.

Definitions (``Limits``; all judged on the **true** state):

* success: the goal cell is reached within the time limit, before any crash;
* crash: the tilt exceeds ``max_tilt_deg``; or a collision starts with a normal
  speed above ``max_impact_speed`` (the true velocity one sample before the contact
  onset, along the true contact normal); or the robot leaves the maze (outside
  every path cell grown by ``leave_margin``).  A crash ends the episode;
* an episode ends at success, crash or the time limit; every error statistic is
  taken over each episode's own samples up to its end;
* velocity error: |v̂ − v| in the world frame (the velocity the controller used);
  position error: |p̂ − p| of the EKF's position (dead-reckoned: no estimator here
  observes position);
* collisions per minute: contacts (walls, floor, ceiling) that start after at least
  ``merge_s`` (0.2 s) without contact, per minute of the episode;
* bounded: the RMS velocity error over the last quarter of an episode is at most
  ``bound_ratio`` (1.5) times that over its first quarter.

A run with a pre-mission rest (``LoopResult.k_start`` samples before take-off, the
INS's alignment) is scored from take-off: the rest counts in no statistic, and the
time to goal is measured from take-off.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.files import save_figure, save_gif
from cio_jax.sim import WALL_THICK


@dataclasses.dataclass(frozen=True)
class Limits:
    max_tilt_deg: float = 60.0
    max_impact_speed: float = 2.0   # [m/s] normal speed at impact
    leave_margin: float = 0.3       # [m]
    bound_ratio: float = 1.5
    merge_s: float = 0.2            # contacts closer than this count as one collision

    def __post_init__(self):
        for k in ("max_tilt_deg", "max_impact_speed", "leave_margin", "bound_ratio", "merge_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ConfigError(f"limits.{k}: expected a finite number > 0, got {v!r}")


def _first(mask: np.ndarray) -> np.ndarray:
    """(E,) index of the first True along axis 1, or T where none."""
    T = mask.shape[1]
    any_ = mask.any(axis=1)
    return np.where(any_, np.argmax(mask, axis=1), T)


def episode_outcomes(res, limits: Limits = Limits()) -> dict:
    """Per-episode outcome arrays (E,) and per-sample error curves (E, T).

    Args:
        res: the ``LoopResult``.
        limits: the crash and success rules.

    Returns:
        A dict of arrays: success, crash and its reason, time to goal, velocity and
        position errors.
    """
    r = res.records
    k0 = int(getattr(res, "k_start", 0) or 0)
    t = np.asarray(res.time) - k0 * res.sample_time   # time since take-off
    E, T = r.position.shape[:2]
    pos = r.position
    in_goal = np.stack([lay.in_goal(pos[e]) for e, lay in enumerate(res.layouts)])
    inside = np.stack([lay.inside(pos[e], limits.leave_margin) for e, lay in enumerate(res.layouts)])
    coll = r.in_collision.astype(bool)
    prev = np.zeros_like(coll)
    prev[:, 1:] = coll[:, :-1]
    onset = coll & ~prev
    # a collision: contact after at least ``merge_s`` without (a bouncing contact chatters)
    gap = max(1, int(round(limits.merge_s / res.sample_time)))
    recent = np.zeros_like(coll)
    for j in range(1, gap + 1):
        recent[:, j:] |= coll[:, :-j]
    collision_start = coll & ~recent
    v_before = np.concatenate([r.vel_true[:, :1], r.vel_true[:, :-1]], axis=1)
    impact = np.abs(np.sum(v_before * r.normal_true, axis=-1)) * onset
    k_goal = _first(in_goal)
    k_tilt = _first(r.tilt > math.radians(limits.max_tilt_deg))
    k_impact = _first(impact > limits.max_impact_speed)
    k_left = _first(~inside)
    k_crash = np.minimum(np.minimum(k_tilt, k_impact), k_left)
    success = (k_goal < T) & (k_goal < k_crash)
    crash = (k_crash < T) & ~success
    k_end = np.minimum(np.minimum(k_goal, k_crash) + 1, T)
    reason = np.where(~crash, "", np.where(k_crash == k_tilt, "tilt", np.where(k_crash == k_impact, "impact", "left")))
    active = (np.arange(T)[None, :] < k_end[:, None]) & (np.arange(T)[None, :] >= k0)
    vel_err = np.linalg.norm(r.vel_est - r.vel_true, axis=-1)
    pos_err = np.linalg.norm(r.x_ekf[..., :3] - pos, axis=-1)
    dur = np.maximum(k_end - k0, 1) * res.sample_time
    n_coll = np.sum(collision_start & active, axis=1)
    first_q = np.zeros(E)
    last_q = np.zeros(E)
    for e in range(E):
        n = int(k_end[e])
        q = max(1, (n - k0) // 4)
        first_q[e] = math.sqrt(float(np.mean(vel_err[e, k0:k0 + q] ** 2)))
        last_q[e] = math.sqrt(float(np.mean(vel_err[e, n - q:n] ** 2)))
    return dict(success=success, crash=crash, crash_reason=reason, t_goal=np.where(success, t[np.minimum(k_goal, T - 1)], np.nan),
                k_end=k_end, duration_s=dur, collisions=n_coll, collisions_per_min=n_coll / dur * 60.0,
                peak_impact_speed=np.max(impact * active, axis=1), vel_err=vel_err, pos_err=pos_err, active=active,
                vel_rmse=np.sqrt(np.sum(vel_err**2 * active, 1) / np.maximum(active.sum(1), 1)),
                vel_err_first_quarter=first_q, vel_err_last_quarter=last_q)


def _rms(x, m):
    n = m.sum()
    return float(math.sqrt(np.sum(x**2 * m) / n)) if n else float("nan")


def summary(res, out: dict | None = None, limits: Limits = Limits()) -> dict:
    """JSON-able aggregate: success_rate, crash_rate, time_to_goal_median_s, vel_rmse, ...

    Args:
        res: the ``LoopResult``.
        out: its ``episode_outcomes`` (computed when None).
        limits: the crash and success rules.

    Returns:
        The summary dict.
    """
    o = out if out is not None else episode_outcomes(res, limits)
    E = len(o["success"])
    tg = o["t_goal"][o["success"]]
    fq, lq = o["vel_err_first_quarter"], o["vel_err_last_quarter"]
    fq_all = float(np.sqrt(np.mean(fq**2)))
    lq_all = float(np.sqrt(np.mean(lq**2)))
    reasons = {k: int(np.sum(o["crash_reason"] == k)) for k in ("tilt", "impact", "left")}
    k0 = int(getattr(res, "k_start", 0) or 0)
    flown = float((len(res.time) - k0) * res.sample_time)   # after take-off
    f = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
    return {
        "estimator": res.estimator, "episodes": E, "time_limit_s": float(res.time[-1] + res.sample_time)
        - k0 * res.sample_time if len(res.time) else 0.0, "simulated_s": float(len(res.time) * res.sample_time),
        "rest_s": k0 * res.sample_time,
        "success_rate": float(np.mean(o["success"])), "crash_rate": float(np.mean(o["crash"])),
        "timeout_rate": float(np.mean(~o["success"] & ~o["crash"])), "crash_reasons": reasons,
        "time_to_goal_median_s": f(np.median(tg)) if tg.size else None,
        "collisions_per_min": float(np.mean(o["collisions_per_min"])),
        "peak_impact_speed_mps": float(np.max(o["peak_impact_speed"])),
        "vel_rmse": _rms(o["vel_err"], o["active"]), "pos_rmse": _rms(o["pos_err"], o["active"]),
        "vel_err_first_quarter": fq_all, "vel_err_last_quarter": lq_all,
        "vel_err_quarter_ratio": f(lq_all / fq_all) if fq_all > 0 else None,
        "bounded_fraction": float(np.mean(lq <= limits.bound_ratio * np.maximum(fq, 1e-12))),
        "success_rate_by_time": {f"{tt:g}": float(np.mean(o["success"] & (o["t_goal"] <= tt)))
                                 for tt in np.arange(15.0, flown + 1e-9, 15.0)},
        "limits": dataclasses.asdict(limits),
    }


# --------------------------------------------------------------------------- plots

def _maze_axes(ax, layout):
    from matplotlib.patches import Rectangle

    c = layout.cell
    for (x, y) in layout.centers:
        ax.add_patch(Rectangle((x - c / 2, y - c / 2), c, c, color="0.93", zorder=0))
    gx, gy = layout.goal
    ax.add_patch(Rectangle((gx - c / 2, gy - c / 2), c, c, color="#cfe8cf", zorder=0, label="goal"))
    sx, sy = layout.centers[0]
    ax.add_patch(Rectangle((sx - c / 2, sy - c / 2), c, c, color="#e6e0f5", zorder=0, label="start"))

    for (x, y), yaw in layout.walls():
        L = c + WALL_THICK
        w, h = (WALL_THICK, L) if abs(math.sin(yaw)) > 0.5 else (L, WALL_THICK)
        ax.add_patch(Rectangle((x - w / 2, y - h / 2), w, h, color="0.35", zorder=1))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_trajectories(results: dict, outdir: str, *, max_episodes: int = 16, prefix: str = "") -> list[str]:
    """Top-down trajectories over the maze (cf. paper Fig. 12/15): one panel per
    estimator in ``results`` ({name: (LoopResult, outcomes)}), true path coloured by
    outcome, dots at detected collisions.

    Args:
        results: {estimator name: (LoopResult, outcomes)}.
        outdir: the directory to write into (created).
        max_episodes: episodes drawn per panel.
        prefix: file-name prefix.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    names = list(results)
    fig, axs = plt.subplots(1, len(names), figsize=(6 * len(names), 5.5), squeeze=False)
    for ax, name in zip(axs[0], names):
        res, o = results[name]
        _maze_axes(ax, res.layouts[0])
        for e in range(min(max_episodes, len(o["success"]))):
            n = int(o["k_end"][e])
            p = res.records.position[e, :n]
            col = "C2" if o["success"][e] else ("C3" if o["crash"][e] else "C1")
            ax.plot(p[:, 0], p[:, 1], color=col, lw=0.8, alpha=0.8, zorder=2)
            on = np.nonzero(res.records.onset[e, :n])[0]
            ax.plot(p[on, 0], p[on, 1], ".", color="k", ms=2.5, zorder=3)
            if o["crash"][e]:
                ax.plot(p[-1, 0], p[-1, 1], "x", color="C3", ms=7, zorder=4)
        s = summary(res, o)
        ax.set_title(f"{name}: success {100 * s['success_rate']:.0f} %, crash {100 * s['crash_rate']:.0f} %\n"
                     f"green success, red crash (x), orange timeout; dots: detected collisions", fontsize=9)
    p = os.path.join(outdir, f"{prefix}trajectories.png")
    fig.tight_layout()
    save_figure(fig, p, dpi=110)
    return [p]


def plot_errors(results: dict, outdir: str, *, prefix: str = "") -> list[str]:
    """Velocity and position error over time (RMS over the episodes still running).

    Args:
        results: {estimator name: (LoopResult, outcomes)}.
        outdir: the directory to write into (created).
        prefix: file-name prefix.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, name in enumerate(results):
        res, o = results[name]
        m = o["active"]
        n = np.maximum(m.sum(0), 1)
        for ax, key in zip(axs, ("vel_err", "pos_err")):
            curve = np.sqrt(np.sum(o[key] ** 2 * m, 0) / n)
            curve = np.where(m.sum(0) > 0, curve, np.nan)
            ax.plot(res.time, curve, color=f"C{i}", label=name)
    axs[0].set_ylabel("velocity error RMS [m/s]")
    axs[1].set_ylabel("position error RMS [m]")
    axs[1].set_xlabel("time [s]")
    axs[0].legend()
    axs[0].set_title("Estimation error in the loop (RMS over running episodes)")
    p = os.path.join(outdir, f"{prefix}errors.png")
    fig.tight_layout()
    save_figure(fig, p, dpi=110)
    return [p]


def animate_episode(res, o, outdir: str, episode: int = 0, *, fps: int = 10, max_frames: int = 120,
                    prefix: str = "") -> str:
    """A short top-down GIF of one episode (true position, estimated velocity arrow,
    detected collisions).

    Args:
        res: the ``LoopResult``.
        o: its outcomes.
        outdir: the directory to write into (created).
        episode: which episode.
        fps: frames per second.
        max_frames: frames at most (the episode is subsampled).
        prefix: file-name prefix.

    Returns:
        The path of the GIF.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    n = int(o["k_end"][episode])
    r = res.records
    idx = np.unique(np.linspace(0, n - 1, min(max_frames, n)).astype(int))
    frames = []
    fig, ax = plt.subplots(figsize=(6, 5))
    for k in idx:
        ax.clear()
        _maze_axes(ax, res.layouts[episode])
        p = r.position[episode, :k + 1]
        ax.plot(p[:, 0], p[:, 1], "C0", lw=1)
        on = np.nonzero(r.onset[episode, :k + 1])[0]
        ax.plot(p[on, 0], p[on, 1], ".k", ms=3)
        x, y = p[-1, :2]
        ax.plot(x, y, "o", color="C3", ms=6)
        ve = r.vel_est[episode, k, :2]
        vt = r.vel_true[episode, k, :2]
        ax.arrow(x, y, vt[0], vt[1], color="k", width=0.03, length_includes_head=True)
        ax.arrow(x, y, ve[0], ve[1], color="C1", width=0.02, length_includes_head=True)
        ax.set_title(f"{res.estimator}, episode {episode}, t = {res.time[k]:.1f} s "
                     f"(black: true v, orange: estimated v)", fontsize=9)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    path = os.path.join(outdir, f"{prefix}episode{episode}_{res.estimator}.gif")
    save_gif(path, frames, duration=1.0 / fps, loop=0)
    return path


class StopTracker:
    """``stop_when`` for ``ClosedLoop.run``: True once every episode has reached the
    goal or crashed (the same rules as ``episode_outcomes``)."""

    def __init__(self, layouts, limits: Limits = Limits()):
        self.layouts, self.limits = layouts, limits
        E = len(layouts)
        self.done = np.zeros(E, bool)
        self.prev_coll = np.zeros(E, bool)
        self.prev_v = None

    def __call__(self, rec, k: int) -> bool:
        lim = self.limits
        pos = rec.position
        goal = np.array([lay.in_goal(pos[e]) for e, lay in enumerate(self.layouts)])
        inside = np.array([lay.inside(pos[e], lim.leave_margin) for e, lay in enumerate(self.layouts)])
        coll = rec.in_collision.astype(bool)
        onset = coll & ~self.prev_coll
        v_prev = self.prev_v if self.prev_v is not None else rec.vel_true
        impact = np.abs(np.sum(v_prev * rec.normal_true, -1)) * onset
        self.done |= goal | ~inside | (rec.tilt > math.radians(lim.max_tilt_deg)) | (impact > lim.max_impact_speed)
        self.prev_coll, self.prev_v = coll, rec.vel_true
        return bool(self.done.all())
