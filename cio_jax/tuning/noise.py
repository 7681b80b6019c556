"""IMU noise from a static segment: Allan deviation (``allantools``) and the
random-walk coefficients read off it, turned into the EKF's R and Q.

For a rate signal y (gyro, rad/s; accelerometer, m/s²) sampled at f_s = 1/dt,
the overlapping Allan deviation σ(τ) (IEEE Std 952 / 1293) has, on log–log axes:

* slope −½: white noise, σ(τ) = N/√τ.  N is the angle random walk (gyro,
  rad/s/√Hz = rad/√s) or velocity random walk (accelerometer, m/s/√s).  Read off
  as the median of σ(τ)√τ over the octave taus whose local slope is within
  ±0.15 of −½ (at least the two shortest taus if none).
* the minimum: bias instability B = σ_min / 0.664 (flicker floor, at τ_B).
* slope +½: rate random walk K, σ(τ) = K √(τ/3) (rad/s/√s, m/s²/√s): the
  median of σ(τ)√(3/τ) over taus after the minimum with local slope within
  ±0.15 of +½; ``None`` if the segment is too short to show it.

Into the filter (robot_localization's model has no bias state: ω and a are
states driven by Q):

* R_gyro = N_g² / dt, R_accel = N_a² / dt (per-sample variance of white noise of
  density N at the sample rate);
* Q_rate, Q_accel (the rate/acceleration states' process-noise rates) at least
  K² — the sensor's own bias wander, which the rate state must absorb.  Without a
  resolved K, the random walk that meets the bias-instability floor at τ_B,
  K_B = B·0.664·√(3/τ_B), is used, flagged ``"from": "bias_instability"``.
  These are lower bounds: the vehicle's own motion needs more, which ``cio tune``
  finds.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from cio_jax.files import save_figure
from cio_jax.tuning.data import TuningError


def _slopes(taus, adev):
    lt, la = np.log(taus), np.log(adev)
    s = np.gradient(la, lt) if len(taus) > 1 else np.zeros_like(lt)
    return s


def allan_channel(y, rate: float) -> dict[str, Any]:
    """Allan analysis of one channel.

    Args:
        y: 1-D rate samples (non-finite ones dropped).
        rate: the sample rate [Hz].

    Returns:
        JSON-able: the Allan curve (``taus``, ``adev``, ``adev_err``), the white-noise
        density ``white``, ``bias_instability`` at ``tau_bias_instability``,
        ``rate_random_walk`` (None if not resolved) and the samples' statistics.

    Raises:
        TuningError: fewer than 16 finite samples, or fewer than 2 Allan taus.
    """
    import allantools

    y = np.asarray(y, float)
    y = y[np.isfinite(y)]
    if y.size < 16:
        raise TuningError(f"the segment has {y.size} finite samples; the Allan deviation needs >= 16", field="static")
    taus, adev, aerr, n = allantools.oadev(y, rate=rate, data_type="freq", taus="octave")
    ok = np.isfinite(adev) & (adev > 0)
    taus, adev, aerr = taus[ok], adev[ok], aerr[ok]
    if taus.size < 2:
        raise TuningError("the segment is too short or constant (fewer than 2 Allan taus)", field="static")
    s = _slopes(taus, adev)
    imin = int(np.argmin(adev))
    white = np.nonzero((np.abs(s + 0.5) < 0.15) & (np.arange(taus.size) <= max(imin, 1)))[0]
    if white.size == 0:
        white = np.arange(min(2, taus.size))
    N = float(np.median(adev[white] * np.sqrt(taus[white])))
    B = float(adev[imin] / 0.664)
    tau_B = float(taus[imin])
    rrw = np.nonzero((np.abs(s - 0.5) < 0.15) & (np.arange(taus.size) > imin))[0]
    K = float(np.median(adev[rrw] * np.sqrt(3.0 / taus[rrw]))) if rrw.size else None
    return {"taus": taus.tolist(), "adev": adev.tolist(), "adev_err": aerr.tolist(),
            "white": N, "white_taus": taus[white].tolist(), "bias_instability": B, "tau_bias_instability": tau_B,
            "rate_random_walk": K, "rrw_taus": taus[rrw].tolist(),
            "std": float(np.std(y)), "mean": float(np.mean(y)), "n_samples": int(y.size)}


#: a segment is called static when, in every ``STILL_WINDOW_S`` window, the IMU turned by
#: less than ``STILL_ROTATION_DEG`` (the gyro integrated with the segment's mean, the
#: bias, removed) and the accelerometer axes' window means spread (rms over the
#: windows) by less than ``STILL_ACCEL_M_S2`` -- or, for a noisier sensor, less than
#: ``STILL_NOISE_SIGMAS`` times what its own white noise (from sample-to-sample
#: differences, which slow motion barely moves) gives over a window.  A consumer MEMS
#: IMU (0.3 deg/sqrt(h), 0.1 m/s/sqrt(h)) is two orders of magnitude below the fixed
#: limits, which also leave room for a warm-up bias drift of ~1 deg/s and ~0.1 m/s^2
#: across the segment; a vehicle being carried, rocked or flown is far above.
#: Vibration from spinning rotors averages out within a window and passes.
STILL_WINDOW_S, STILL_ROTATION_DEG, STILL_ACCEL_M_S2, STILL_NOISE_SIGMAS = 1.0, 1.0, 0.1, 6.0


def stillness(time, gyro, accel) -> dict[str, Any]:
    """Whether the IMU was motionless over ``time`` (T,), ``gyro``/``accel`` (T, 3):
    the segment is cut into windows of about ``STILL_WINDOW_S`` covering all of it (at
    least two); reported are the largest rotation within a window [deg] (gyro minus its
    segment mean, integrated), the largest rms spread of an accelerometer axis's window
    means [m/s²], the limits they are held to, and ``static`` (both under).  The Allan
    figures of a segment that is not static measure the motion, not the sensor.

    Args:
        time: (T,) seconds.
        gyro: (T, 3) rad/s.
        accel: (T, 3) m/s².

    Returns:
        JSON-able: ``window_s``, ``windows``, ``max_rotation_deg``,
        ``accel_window_mean_spread_m_s2``, ``static``, ``thresholds``.

    Raises:
        TuningError: fewer than 4 samples, wrong shapes, non-finite samples, or no
            positive sample interval.
    """
    t = np.asarray(time, float)
    g = np.asarray(gyro, float)
    a = np.asarray(accel, float)
    if t.ndim != 1 or t.size < 4 or g.shape != (t.size, 3) or a.shape != (t.size, 3):
        raise TuningError(f"the stillness check needs >= 4 samples of time (T,), gyro and accel (T, 3); "
                          f"got time {t.shape}, gyro {g.shape}, accel {a.shape}", field="static")
    for name, x in (("time", t), ("gyro", g), ("accel", a)):
        bad = int(np.sum(~np.isfinite(x)))
        if bad:
            raise TuningError(f"{bad} non-finite value(s) in the static segment", field=name)
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise TuningError("the static segment has no positive sample interval", field="time")
    T = t.size
    n = min(T, max(2, int(round(STILL_WINDOW_S / dt))))
    windows = np.array_split(np.arange(T), max(2, int(round(T / n))))
    white = lambda x: np.std(np.diff(x, axis=0), axis=0) / np.sqrt(2.0)  # noqa: E731  per-sample sigma
    g0 = g - g.mean(axis=0)
    rot = 0.0
    for w in windows:
        ang = np.cumsum(g0[w], axis=0) * dt
        rot = max(rot, float(np.max(np.linalg.norm(ang - ang[0], axis=1))))
    rot = float(np.degrees(rot))
    nw = max(len(w) for w in windows)
    rot_lim = max(STILL_ROTATION_DEG, float(np.degrees(STILL_NOISE_SIGMAS * np.linalg.norm(white(g)) * dt * np.sqrt(nw))))
    am = np.array([a[w].mean(axis=0) for w in windows])
    spread = float(np.max(np.std(am, axis=0)))
    acc_lim = max(STILL_ACCEL_M_S2, float(STILL_NOISE_SIGMAS * np.max(white(a)) / np.sqrt(min(len(w) for w in windows))))
    return {"window_s": nw * dt, "windows": len(windows), "max_rotation_deg": rot,
            "accel_window_mean_spread_m_s2": spread, "static": bool(rot < rot_lim and spread < acc_lim),
            "thresholds": {"rotation_deg": rot_lim, "accel_m_s2": acc_lim}}


def allan_noise(time, gyro, accel, *, start: float, end: float) -> dict[str, Any]:
    """Allan analysis of the static segment ``start ≤ t < end`` (seconds, on the
    log's own time axis) of one episode: ``time`` (T,), ``gyro``/``accel`` (T, 3).
    Returns a JSON-able dict: per channel ("gyro_x" … "accel_z") the Allan curve
    and coefficients; ``"ekf"``: R_gyro, R_accel (3 variances), Q_rate, Q_accel
    (3 rates, lower bounds) for ``cio tune --init``; ``"stillness"``: whether the
    segment was motionless (``stillness``; computed, not enforced: the caller warns).

    Args:
        time: (T,) seconds.
        gyro: (T, 3) rad/s.
        accel: (T, 3) m/s².
        start: the segment's start [s].
        end: its end [s] (excluded).

    Returns:
        The analysis (above).

    Raises:
        TuningError: a bad or too short segment (field ``static``), or bad samples.
    """
    t = np.asarray(time, float)
    if not (np.isfinite(start) and np.isfinite(end) and end > start):
        raise TuningError(f"expected START:END with END > START (seconds), got {start}:{end}", field="static")
    sel = (t >= start) & (t < end)
    if sel.sum() < 16:
        raise TuningError(f"selects {int(sel.sum())} samples of a log spanning [{t[0]:g}, {t[-1]:g}] s; need >= 16",
                          field="static", value=f"{start:g}:{end:g}")
    dts = np.diff(t[sel])
    dt = float(np.median(dts))
    if not dt > 0:
        raise TuningError("the static segment has no positive sample interval", field="time")
    if np.max(np.abs(dts - dt)) > 0.1 * dt:
        irregular = True
    else:
        irregular = False
    rate = 1.0 / dt
    ts = t[sel]
    # what was analysed: the samples' own span, which is narrower than the request when
    # the request reaches past the log (``segment`` keeps what was asked for)
    used = [float(ts[0]), float(ts[-1] + dt)]
    out: dict[str, Any] = {"segment": [float(start), float(end)], "segment_used": used,
                           "segment_clipped": bool(start < t[0] - 0.5 * dt or end > t[-1] + 1.5 * dt),
                           "dt": dt, "rate_hz": rate,
                           "irregular_sampling": irregular, "channels": {}}
    g, a = np.asarray(gyro, float)[sel], np.asarray(accel, float)[sel]
    out["stillness"] = stillness(t[sel], g, a)   # first: it also rejects non-finite samples, naming the field
    for name, arr in (("gyro", g), ("accel", a)):
        for i, ax in enumerate("xyz"):
            out["channels"][f"{name}_{ax}"] = allan_channel(arr[:, i], rate)
    ch = out["channels"]

    def q_of(name):
        vals, src = [], []
        for ax in "xyz":
            c = ch[f"{name}_{ax}"]
            if c["rate_random_walk"] is not None:
                vals.append(c["rate_random_walk"] ** 2)
                src.append("rate_random_walk")
            else:
                kb = c["bias_instability"] * 0.664 * np.sqrt(3.0 / c["tau_bias_instability"])
                vals.append(float(kb ** 2))
                src.append("bias_instability")
        return vals, src

    qr, sr = q_of("gyro")
    qa, sa = q_of("accel")
    out["ekf"] = {
        "R_gyro": [ch[f"gyro_{ax}"]["white"] ** 2 / dt for ax in "xyz"],
        "R_accel": [ch[f"accel_{ax}"]["white"] ** 2 / dt for ax in "xyz"],
        "Q_rate": qr, "Q_rate_from": sr, "Q_accel": qa, "Q_accel_from": sa,
    }
    out["summary"] = {
        "angle_random_walk_rad_per_sqrt_s": [ch[f"gyro_{ax}"]["white"] for ax in "xyz"],
        "velocity_random_walk_m_per_s_per_sqrt_s": [ch[f"accel_{ax}"]["white"] for ax in "xyz"],
        "gyro_bias_instability_rad_per_s": [ch[f"gyro_{ax}"]["bias_instability"] for ax in "xyz"],
        "accel_bias_instability_m_per_s2": [ch[f"accel_{ax}"]["bias_instability"] for ax in "xyz"],
        "gyro_rate_random_walk": [ch[f"gyro_{ax}"]["rate_random_walk"] for ax in "xyz"],
        "accel_rate_random_walk": [ch[f"accel_{ax}"]["rate_random_walk"] for ax in "xyz"],
    }
    return out


def plot_allan(result: dict, outdir, *, prefix: str = "") -> list[str]:
    """Allan deviation of the six channels with the fitted −½ (white) and +½
    (rate random walk) lines and the bias-instability floor.

    Args:
        result: ``allan_noise``'s analysis.
        outdir: the directory (created).
        prefix: the file name's prefix.

    Returns:
        The paths written.
    """

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, name, unit in ((axs[0], "gyro", "rad/s"), (axs[1], "accel", "m/s²")):
        for i, a in enumerate("xyz"):
            c = result["channels"][f"{name}_{a}"]
            t = np.asarray(c["taus"])
            ax.loglog(t, c["adev"], f"C{i}o-", ms=3, label=f"{name} {a}")
            ax.loglog(t, c["white"] / np.sqrt(t), f"C{i}:", lw=0.8)
            ax.axhline(c["bias_instability"] * 0.664, color=f"C{i}", lw=0.5, ls="--")
            if c["rate_random_walk"] is not None:
                ax.loglog(t, c["rate_random_walk"] * np.sqrt(t / 3.0), f"C{i}-.", lw=0.8)
        ax.set_xlabel("τ [s]")
        ax.set_ylabel(f"Allan deviation [{unit}]")
        ax.set_title(f"{name}: dotted N/√τ, dashed 0.664·B, dash-dot K√(τ/3)", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    p = os.path.join(outdir, f"{prefix}allan.png")
    save_figure(fig, p, dpi=110)
    return [p]


def noise_log(log, *, episode: int = 0, start: float, end: float, source: str | None = None) -> dict[str, Any]:
    """``allan_noise`` of one episode of a flight log (``cio noise``).

    Args:
        log: a ``FlightLog``.
        episode: which episode.
        start: the static segment's start [s, the log's time axis].
        end: its end [s].
        source: the log's path, recorded as ``log``.

    Returns:
        ``allan_noise``'s analysis with ``log`` and ``episode`` added.

    Raises:
        TuningError: an episode out of range, or ``allan_noise``'s errors.
    """
    if not 0 <= episode < log.n_episodes:
        raise TuningError(f"expected 0 <= I < {log.n_episodes}, got {episode}", field="episode")
    e = episode
    res = allan_noise(np.asarray(log.time)[e], np.asarray(log.gyro)[e], np.asarray(log.accel)[e], start=start, end=end)
    res["log"] = source
    res["episode"] = e
    return res
