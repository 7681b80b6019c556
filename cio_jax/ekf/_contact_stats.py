"""What σ_n of the 1-D collision update should be: the true normal velocity at the
update times, measured on simulator logs (docs/ekf.md).

The update says N̂ᵀv = μ_n + ε with ε ~ N(0, σ_n²) at every flagged sample.  On a
log with truth, u = N̂ᵀv_true at those samples (N̂ the normal the filter is given,
e.g. the detector's force direction) *is* ε + μ_n.  Its samples are not
independent: one event gives ~30 consecutive updates (the detector's event plus
the ``when="after"`` shift) whose errors are the same rebound or retreat.  With
within-event correlation ρ (the share of the variance of u explained by the
event's mean) and N updates per event, N updates that the filter takes as
independent carry N/σ² of information where the truth carries
N/(σ²(1 + (N − 1)ρ)).  So the per-sample variance that keeps the filter honest is

    σ_n² = rms(u)² · (1 + (N̄ − 1) ρ)

(rms about zero, since the filter's μ_n is 0 by default: a mean rebound is part of
the error).  ``normal_velocity_stats`` returns these numbers; the default
``NORMAL_STD`` in ``_filter`` comes from them (docs/ekf.md has the table and the
command).
"""

from __future__ import annotations

import numpy as np


def _runs(mask_1d):
    """(start, stop) of each run of True."""
    m = np.concatenate([[False], np.asarray(mask_1d, bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def normal_velocity_stats(collision, normal, velocity) -> dict:
    """Statistics of u = N̂ᵀv_true over the flagged samples (what σ_n should be).

    Args:
        collision: (E, T) bool, the flagged samples.
        normal: (E, T, 3) the normals the filter is given, body frame.
        velocity: (E, T, 3) the true body velocity.

    Returns:
        A dict: per-sample mean/std/rms, events (runs of consecutive flags), mean
        run length N̄, within-event correlation ρ, the inflation 1 + (N̄ − 1)ρ, the
        honest per-sample σ_n and the once-per-event figures (the first flagged
        sample of each run: ``rms_first``).
    """
    c = np.asarray(collision, bool)
    n = np.asarray(normal, float)
    v = np.asarray(velocity, float)
    nn = np.linalg.norm(n, axis=-1)
    runs, firsts = [], []
    for e in range(c.shape[0]):
        for a, b in _runs(c[e] & (nn[e] > 1e-6)):
            u = np.sum(n[e, a:b] / nn[e, a:b, None] * v[e, a:b], axis=-1)
            runs.append(u)
            firsts.append(u[0])
    if not runs:
        return {"n_updates": 0, "n_events": 0}
    u = np.concatenate(runs)
    within = float(np.mean(np.concatenate([r - r.mean() for r in runs]) ** 2))
    total = float(np.var(u))
    rho = float(np.clip(1.0 - within / total, 0.0, 1.0)) if total > 0 else 1.0
    nbar = float(np.mean([len(r) for r in runs]))
    rms = float(np.sqrt(np.mean(u**2)))
    infl = 1.0 + (nbar - 1.0) * rho
    return {"n_updates": int(u.size), "n_events": len(runs), "mean": float(u.mean()), "std": float(u.std()),
            "rms": rms, "p5": float(np.percentile(u, 5)), "p95": float(np.percentile(u, 95)),
            "updates_per_event": nbar, "rho_within_event": rho, "inflation": infl,
            "sigma_n_per_sample": float(rms * np.sqrt(infl)),
            "rms_first": float(np.sqrt(np.mean(np.square(firsts))))}
