"""Scoring detections against ground truth (numpy, vectorized over episodes).

Matching rule (docs/observers.md, "Scoring"):

1. A *truth event* is a maximal run of ``truth.in_collision`` samples, after gaps of
   at most ``merge_gap`` seconds (default 0.1 s) between runs are filled (a contact
   that flickers is one collision); its onset is the first sample, its end the last.
2. Each truth event owns a window from ``early`` seconds before its onset to
   ``late`` seconds after its end.  Windows never overlap: where two would, the
   samples belong to the *later* event's pre-onset part (an event is owned by
   the contact that is about to happen, not the one that has ended).
3. A *detection* is a rising edge of ``in_event`` (the declared onset).  It is a
   *hit* if its onset lies in a truth window and it is the first detection in
   that window; later detections in the same window are *duplicates*;
   detections outside every window are *false alarms*.
4. recall = hits / truth events; precision = hits / detections (duplicates and
   false alarms both count against it); false alarms per minute = false alarms /
   total logged minutes.
5. onset latency = declared onset of the hit - truth onset [s] (mean; median too).
6. normal-angle error, per hit: the angle between the estimated normal, the
   direction of the sum of f^ over the window's in-event samples, and the truth
   normal, the direction of the sum of ``truth.normal`` (or of the truth contact
   force if no normal is logged) over the event's contact samples [deg].
7. force / moment RMSE: sqrt(mean |f^ - f|^2) over all samples in contact
   (``in_collision`` as logged, gaps not filled), in N and N m, body frame.  Against
   the raw truth this mostly measures the observer's bandwidth (a first-order filter
   at K = 10 /s cannot follow a 20 ms impact), so with ``bandwidth`` = K the score
   also gives ``force_rmse_filtered``: against the truth passed through the same
   exact-ZOH first-order filter (what a perfect observer of that bandwidth reads).
8. impulse per hit event (``impulse_*``): estimated sum(f^) T_s over the event's
   window, plus the filter's tail f^[end]/K beyond it when ``bandwidth`` is given,
   against the true impulse sum(f) T_s over the same window; the truth is
   ``contact_force_mean`` (the interval mean, so the sum is the exact integral of f
   whatever the sampling) when logged, else ``contact_force``.  Reported: median and
   mean relative magnitude error |J^ - J| / |J| and the median |J|.
9. directions per hit event: ``force_dir_err_deg`` is the angle between the
   estimated impulse and the *true contact-force* impulse (what the observer
   measures); ``normal_angle_err_deg`` (6) compares with the wall normal, which
   differs from the force by friction: ``friction_angle_deg`` is the angle between
   the true force impulse and the true normal (median over events), stated so that
   the wall-normal error can be read against it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

BIG = np.iinfo(np.int64).max // 4


def _get(obj, name):
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(name)
    return getattr(obj, name, None)


def _windows(c: np.ndarray, early: int, late: int):
    """Window id (E, T) of each sample (-1 outside), truth onsets (E, T), event ids."""
    E, T = c.shape
    idx = np.broadcast_to(np.arange(T), (E, T))
    prev = np.concatenate([np.zeros((E, 1), bool), c[:, :-1]], axis=1)
    t_on = c & ~prev
    ev = np.cumsum(t_on, axis=1) - 1                                   # latest started event
    next_on = np.minimum.accumulate(np.where(t_on, idx, BIG)[:, ::-1], axis=1)[:, ::-1]
    last_c = np.maximum.accumulate(np.where(c, idx, -BIG), axis=1)
    pre = (next_on < BIG) & (next_on - idx <= early)
    id_pre = np.take_along_axis(ev, np.minimum(next_on, T - 1), axis=1)
    post = (last_c >= 0) & (idx - last_c <= late)
    wid = np.where(pre, id_pre, np.where(post, ev, -1))
    return wid, t_on


def merge_gaps(c: np.ndarray, gap: int) -> np.ndarray:
    """Fill gaps of at most ``gap`` samples between contact runs: a contact that
    flickers (MuJoCo bouncing on a wall) is one collision.

    Args:
        c: contact flags (E, T) bool.
        gap: the longest gap filled [samples].

    Returns:
        The merged flags (E, T).
    """
    if gap <= 0:
        return c
    E, T = c.shape
    idx = np.broadcast_to(np.arange(T), (E, T))
    last_c = np.maximum.accumulate(np.where(c, idx, -BIG), axis=1)
    next_c = np.minimum.accumulate(np.where(c, idx, BIG)[:, ::-1], axis=1)[:, ::-1]
    fill = (last_c >= 0) & (next_c < BIG) & (next_c - last_c - 1 <= gap)
    return c | fill


def _stat(x, fn):
    return None if x.size == 0 else float(fn(x))


def _angle_deg(a, b):
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    ok = (na > 0) & (nb > 0)
    cosang = np.sum(a[ok] * b[ok], axis=-1) / (na[ok] * nb[ok])
    return np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))


def filter_like_observer(x, bandwidth, dt):
    """The exact-ZOH first-order low-pass of the observers (pole exp(-K T_s)) along
    axis 1 of (E, T, ...) from zero: what a perfect observer of bandwidth K reads."""
    from scipy.signal import lfilter

    a = np.exp(-float(bandwidth) * dt)
    return lfilter([1.0 - a], [1.0, -a], np.asarray(x, np.float64), axis=1)



def _event_truth_sums(truth, c, gid, N):
    """Per true event (N, 3): the sum of the true normal (else contact force) over its
    contact samples, or None when neither is logged (``_event_normal_angles``'s ``tru``)."""
    tn = _get(truth, "normal")
    src = tn if tn is not None else _get(truth, "contact_force")
    if src is None or not N:
        return None
    src = np.asarray(src, np.float64).reshape(c.shape + (3,))
    tru = np.zeros((N, 3))
    sel_t = c & (gid >= 0)
    np.add.at(tru, gid[sel_t], src[sel_t])
    return tru


def _event_normal_angles(est, tru, hit):
    """Per true event (N,): the angle [deg] between the summed estimated force over
    its detection (``est`` (N, 3)) and the summed true normal, else contact force, over
    the contact (``tru``: ``_event_truth_sums``, None when neither is logged), and where
    it is defined (a hit with both sums non-zero); 0 elsewhere."""
    N = len(hit)
    if tru is None:
        return np.zeros(N), np.zeros(N, bool)
    ne, nt = np.linalg.norm(est, axis=1), np.linalg.norm(tru, axis=1)
    ok = hit & (ne > 0) & (nt > 0)
    cosang = np.sum(est * tru, axis=1) / np.where(ok, ne * nt, 1.0)
    ang = np.where(ok, np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))), 0.0)
    return ang, ok


def score(outputs, truth, dt, *, early=0.05, late=0.3, merge_gap=0.1, bandwidth=None) -> dict:
    """Detection and estimation metrics of detector outputs against the truth.

    Args:
        outputs: ``EstimatorOutputs`` (E, T, ...) (or anything with ``onset``,
            ``in_event`` and, for the estimation metrics, ``f_hat``, ``m_hat``,
            ``normal_hat``).
        truth: any object or dict with ``in_collision`` (E, T) and optionally
            ``contact_force``, ``contact_moment``, ``normal`` (e.g. ``cio_jax.io.Truth``).
        dt: sample time [s].
        early: a detection up to this long before the onset counts [s].
        late: ... and up to this long after the end [s].
        merge_gap: contact runs closer than this are one event [s].
        bandwidth: the force observer's K [1/s]; adds force_rmse_filtered.

    Returns:
        A dict: recall, precision, false_alarms_per_min, onset_latency_s,
        onset_latency_median_s, normal_angle_err_deg, normal_angle_err_median_deg,
        force_rmse, moment_rmse, n_truth, n_detected, n_hits, n_duplicates,
        n_false_alarms, minutes, early_s, late_s; impulse_rel_err_median,
        impulse_rel_err_mean, impulse_true_median_Ns, force_dir_err_deg,
        force_dir_err_median_deg, friction_angle_deg, and with ``bandwidth``
        force_rmse_filtered.  Undefined values are ``None``.
    """
    c = _get(truth, "in_collision")
    if c is None:
        raise ValueError("score: truth.in_collision is required")
    c = np.asarray(c, bool)
    if c.ndim == 1:
        c = c[None]
    dt = float(dt)
    on = np.asarray(outputs.onset, bool).reshape(c.shape)
    ine = np.asarray(outputs.in_event, bool).reshape(c.shape)
    f_hat = np.asarray(outputs.f_hat, np.float64).reshape(c.shape + (3,))
    E, T = c.shape
    c_raw = c
    c = merge_gaps(c, int(round(merge_gap / dt)))
    e_steps, l_steps = int(round(early / dt)), int(round(late / dt))
    wid, t_on = _windows(c, e_steps, l_steps)

    n_ev = t_on.sum(axis=1)
    offs = np.concatenate([[0], np.cumsum(n_ev)[:-1]])
    gid = np.where(wid >= 0, wid + offs[:, None], -1)
    N = int(n_ev.sum())
    idx = np.broadcast_to(np.arange(T), (E, T))

    in_win = on & (gid >= 0)
    first = np.full(N, BIG, np.int64)
    np.minimum.at(first, gid[in_win], idx[in_win])
    hit = first < BIG
    n_hits = int(hit.sum())
    n_det = int(on.sum())
    n_in_win = int(in_win.sum())
    n_fa = n_det - n_in_win
    n_dup = n_in_win - n_hits
    minutes = E * T * dt / 60.0

    on_idx = np.nonzero(t_on)[1]                                        # row-major = gid order
    lat = (first[hit] - on_idx[hit]) * dt

    # normals
    tru_dir = _event_truth_sums(truth, c, gid, N)
    est_in = np.zeros((N, 3))
    sel = ine & (gid >= 0)
    np.add.at(est_in, gid[sel], f_hat[sel])
    ang_all, ok = _event_normal_angles(est_in, tru_dir, hit)
    ang = ang_all[ok]

    # impulses and force directions per hit event (items 8, 9 of the rule)
    imp_rel, dir_err, fric = np.zeros(0), np.zeros(0), np.zeros(0)
    j_true_med = None
    f_src = _get(truth, "contact_force_mean")
    if f_src is None:
        f_src = _get(truth, "contact_force")
    if N and f_src is not None:
        f_tr = np.asarray(f_src, np.float64).reshape(c.shape + (3,))
        win = gid >= 0
        j_est = np.zeros((N, 3))
        j_tru = np.zeros((N, 3))
        np.add.at(j_est, gid[win], f_hat[win] * dt)
        np.add.at(j_tru, gid[win], f_tr[win] * dt)
        if bandwidth is not None:                       # the filter's tail beyond each window
            last = np.full(N, -1, np.int64)
            np.maximum.at(last, gid[win], (idx + T * np.arange(E)[:, None])[win])
            j_est += f_hat.reshape(E * T, 3)[last] / float(bandwidth)
        nt = np.linalg.norm(j_tru, axis=1)
        ok = hit & (nt > 0)
        imp_rel = np.linalg.norm(j_est[ok] - j_tru[ok], axis=1) / nt[ok]
        j_true_med = _stat(nt[ok], np.median)
        dir_err = _angle_deg(j_est[ok], j_tru[ok])
        if _get(truth, "normal") is not None:    # then tru_dir is the summed true normal
            fric = _angle_deg(j_tru[ok], tru_dir[ok])

    f_filt = None
    if bandwidth is not None and f_src is not None and c_raw.any():
        ref = filter_like_observer(np.asarray(f_src, np.float64).reshape(c.shape + (3,)), bandwidth, dt)
        d = f_hat[c_raw] - ref[c_raw]
        f_filt = float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))

    def rmse(name, est):
        tr = _get(truth, name)
        if tr is None or not c.any():
            return None
        tr = np.asarray(tr, np.float64).reshape(c.shape + (-1,))
        est = np.asarray(est, np.float64).reshape(tr.shape)
        d = est[c_raw] - tr[c_raw]
        return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))

    return {
        "recall": None if N == 0 else n_hits / N,
        "precision": None if n_det == 0 else n_hits / n_det,
        "false_alarms_per_min": n_fa / minutes if minutes > 0 else None,
        "onset_latency_s": _stat(lat, np.mean),
        "onset_latency_median_s": _stat(lat, np.median),
        "normal_angle_err_deg": _stat(ang, np.mean),
        "normal_angle_err_median_deg": _stat(ang, np.median),
        "force_rmse": rmse("contact_force", outputs.f_hat),
        "moment_rmse": rmse("contact_moment", outputs.m_hat),
        "force_rmse_filtered": f_filt,
        "impulse_rel_err_median": _stat(imp_rel, np.median),
        "impulse_rel_err_mean": _stat(imp_rel, np.mean),
        "impulse_true_median_Ns": j_true_med,
        "force_dir_err_deg": _stat(dir_err, np.mean),
        "force_dir_err_median_deg": _stat(dir_err, np.median),
        "friction_angle_deg": _stat(fric, np.median),
        "n_truth": N,
        "n_detected": n_det,
        "n_hits": n_hits,
        "n_duplicates": n_dup,
        "n_false_alarms": n_fa,
        "minutes": minutes,
        "early_s": early,
        "late_s": late,
        "merge_gap_s": merge_gap,
    }


def per_event_hits(outputs, truth, dt, *, early=0.05, late=0.3, merge_gap=0.1):
    """Which truth events the detector hit (same matching rule as ``score``).

    Args:
        outputs: detector outputs with ``onset`` (E, T).
        truth: object or dict with ``in_collision`` (E, T).
        dt: sample time [s].
        early: a detection up to this long before the onset counts [s].
        late: ... and up to this long after the end [s].
        merge_gap: contact runs closer than this are one event [s].

    Returns:
        (hit (N,) bool, truth onset sample (N,), episode (N,)) per truth event.
    """
    c = np.asarray(_get(truth, "in_collision"), bool)
    if c.ndim == 1:
        c = c[None]
    c = merge_gaps(c, int(round(merge_gap / dt)))
    on = np.asarray(outputs.onset, bool).reshape(c.shape)
    wid, t_on = _windows(c, int(round(early / dt)), int(round(late / dt)))
    n_ev = t_on.sum(axis=1)
    offs = np.concatenate([[0], np.cumsum(n_ev)[:-1]])
    gid = np.where(wid >= 0, wid + offs[:, None], -1)
    N = int(n_ev.sum())
    cnt = np.bincount(gid[on & (gid >= 0)], minlength=N)
    ep, t = np.nonzero(t_on)
    return cnt > 0, t, ep



class CountWindows(NamedTuple):
    """The truth half of ``episode_counts``: what depends on the truth and the
    scoring windows only, formed once and shared by every estimate scored against the
    same episodes (a sweep scores tens of points on each chunk)."""

    shape: tuple            # (E, T)
    dt: float
    c_raw: np.ndarray       # (E, T) in_collision as logged
    gid: np.ndarray         # (E, T) event id of each sample's window (-1 outside), numbered over the batch
    n_ev: np.ndarray        # (E,) true events per episode
    ev_ep: np.ndarray       # (N,) episode of each event
    on_idx: np.ndarray      # (N,) sample index of each event's onset
    tru_dir: np.ndarray | None   # (N, 3) summed true normal (else force) per event; None: not logged
    cf: np.ndarray | None        # (E, T, 3) true contact force; None: not logged
    tru_imp: np.ndarray | None   # (N, 3) summed true contact force per event
    c_flat: np.ndarray      # (M,) flat (E*T) indices of the logged contact samples
    c_ep: np.ndarray        # (M,) their episodes


def count_windows(truth, dt, *, early=0.05, late=0.3, merge_gap=0.1) -> CountWindows:
    """The truth half of ``episode_counts`` for these episodes and scoring windows:
    pass it as ``windows=`` to score several estimates of the same episodes (the
    counts are the same, bit for bit, as without it).

    Args:
        truth: object or dict with ``in_collision`` (E, T) (and ``contact_force``,
            ``normal`` when present).
        dt: sample time [s].
        early: a detection up to this long before the onset counts [s].
        late: ... and up to this long after the end [s].
        merge_gap: contact runs closer than this are one event [s].

    Returns:
        ``CountWindows``.
    """
    c = np.asarray(_get(truth, "in_collision"), bool)
    if c.ndim == 1:
        c = c[None]
    dt = float(dt)
    E, T = c.shape
    c_raw = c
    c = merge_gaps(c, int(round(merge_gap / dt)))
    wid, t_on = _windows(c, int(round(early / dt)), int(round(late / dt)))
    n_ev = t_on.sum(axis=1)
    offs = np.concatenate([[0], np.cumsum(n_ev)[:-1]])
    gid = np.where(wid >= 0, wid + offs[:, None], -1)
    N = int(n_ev.sum())
    sel_c = c & (gid >= 0)
    cf = _get(truth, "contact_force")
    tru_imp = None
    if cf is not None:
        cf = np.asarray(cf, np.float64).reshape(c.shape + (3,))
        tru_imp = np.zeros((N, 3))
        if N:
            np.add.at(tru_imp, gid[sel_c], cf[sel_c])
    c_flat = np.flatnonzero(c_raw)
    return CountWindows((E, T), dt, c_raw, gid, n_ev, np.repeat(np.arange(E), n_ev), np.nonzero(t_on)[1],
                        _event_truth_sums(truth, c, gid, N), cf, tru_imp, c_flat, c_flat // T)


def episode_counts(outputs, truth, dt, *, early=0.05, late=0.3, merge_gap=0.1, windows: CountWindows | None = None
                   ) -> dict:
    """The counts and sums behind ``score``, per episode ((E,) float64 arrays), so that
    batches of episodes merge exactly (sum them) and Monte-Carlo standard errors can
    be formed (episodes are the independent units).  Same matching rule as ``score``.

    Args:
        outputs: ``EstimatorOutputs`` (E, T, ...).
        truth: object or dict with ``in_collision`` (E, T) and optionally
            ``contact_force``, ``normal``.
        dt: sample time [s].
        early: a detection up to this long before the onset counts [s].
        late: ... and up to this long after the end [s].
        merge_gap: contact runs closer than this are one event [s].
        windows: ``count_windows(truth, dt, ...)`` formed once for several estimates of
            the same episodes (then ``truth`` and the window arguments are not read again).

    Returns:
        A dict of (E,) arrays: n_truth, n_hits, n_detected, n_false_alarms, minutes,
        latency_sum [s] (over hits), angle_sum [deg] and n_angle (hits with an estimated
        and a true direction), impulse_err_sum [N s] and n_impulse (hits; |sum of f^ dt
        over the window's in-event samples - sum of the true contact force dt over its
        contact samples|), force_dir_sum [deg] and n_force_dir (hits: the angle between
        those two impulse vectors, i.e. the direction error against the true contact
        force, friction included), and force_sq_sum / n_contact (|f^ - f|^2 over contact
        samples, for the force RMSE).
    """
    w = windows if windows is not None else count_windows(truth, dt, early=early, late=late, merge_gap=merge_gap)
    E, T = w.shape
    dt = w.dt
    gid, ev_ep = w.gid, w.ev_ep
    N = len(ev_ep)
    on = np.asarray(outputs.onset, bool).reshape(w.shape)
    ine = np.asarray(outputs.in_event, bool).reshape(w.shape)
    f_hat = np.asarray(outputs.f_hat).reshape(w.shape + (3,))
    idx = np.broadcast_to(np.arange(T), (E, T))
    in_win = on & (gid >= 0)
    first = np.full(N, BIG, np.int64)
    np.minimum.at(first, gid[in_win], idx[in_win])
    hit = first < BIG
    per = lambda x: np.bincount(ev_ep, weights=x, minlength=E).astype(np.float64)  # noqa: E731
    out = {"n_truth": w.n_ev.astype(np.float64), "n_hits": per(hit.astype(float)),
           "n_detected": on.sum(axis=1).astype(np.float64),
           "n_false_alarms": (on.sum(axis=1) - in_win.sum(axis=1)).astype(np.float64),
           "minutes": np.full(E, T * dt / 60.0),
           "latency_sum": per(np.where(hit, (first - w.on_idx) * dt, 0.0))}
    # the estimated force summed over each window's in-event samples (N, 3), in sample
    # order (bincount accumulates in input order, as np.add.at did); only the selected
    # samples are read and made float64
    sel = ine & (gid >= 0)
    g, fs = gid[sel], np.asarray(f_hat[sel], np.float64)
    est = np.stack([np.bincount(g, weights=fs[:, j], minlength=N) for j in range(3)], axis=1)
    ang, ok = _event_normal_angles(est, w.tru_dir, hit)
    out["angle_sum"], out["n_angle"] = per(ang), per(ok.astype(float))
    imp = np.zeros(N)
    if w.cf is not None and N:
        tru_i = w.tru_imp
        imp = np.where(hit, np.linalg.norm((est - tru_i) * dt, axis=1), 0.0)
        # the direction of the estimated impulse against the true one (the contact force's
        # own direction, friction included), per hit with both non-zero
        dir_ok = hit & (np.linalg.norm(est, axis=1) > 0) & (np.linalg.norm(tru_i, axis=1) > 0)
        dir_err = np.zeros(N)
        dir_err[dir_ok] = _angle_deg(est[dir_ok], tru_i[dir_ok])
        # |f^ - f|^2 over the logged contact samples only (a few per cent of the samples)
        d = np.asarray(f_hat.reshape(E * T, 3)[w.c_flat], np.float64) - w.cf.reshape(E * T, 3)[w.c_flat]
        out["force_sq_sum"] = np.bincount(w.c_ep, weights=np.sum(d * d, axis=1), minlength=E).astype(np.float64)
        out["n_contact"] = w.c_raw.sum(axis=1).astype(np.float64)
    else:
        dir_err, dir_ok = np.zeros(N), np.zeros(N, bool)
    out["impulse_err_sum"] = per(imp)
    out["n_impulse"] = per(hit.astype(float) if w.cf is not None else np.zeros(N))
    out["force_dir_sum"], out["n_force_dir"] = per(dir_err), per(dir_ok.astype(float))
    return out
