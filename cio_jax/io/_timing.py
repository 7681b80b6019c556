"""The one rule on a log's sample times, used by every consumer (detect, evaluate,
sysid, ...): one sample time T_s per file.  Every interval of ``/time`` must be within
``DT_TOLERANCE`` (5 %) of the median interval; a hole (a dropped second of data) or
jitter beyond that is refused, naming the episode and sample, because the observers'
discretisation, the EKF's propagation and the fits' windows all assume one T_s.
Importers resample onto a uniform grid (``rate_hz``) and refuse source gaps longer
than ``max_gap_s`` (docs/real-logs.md), so imported logs pass this rule."""

from __future__ import annotations

import numpy as np

from cio_jax.errors import SchemaError

DT_TOLERANCE = 0.05


def sample_time(log, purpose: str = "this command") -> float:
    """T_s of ``log`` (median interval); ``SchemaError`` naming /time otherwise."""
    t = np.asarray(log.time, np.float64)
    if t.ndim != 2 or t.shape[-1] < 2:
        raise SchemaError(f"/time: {purpose} needs at least 2 samples per episode, got shape {t.shape}")
    d = np.diff(t, axis=-1)
    dt = float(np.median(d))
    if not (np.isfinite(dt) and dt > 0):
        raise SchemaError(f"/time: median sample interval {dt!r} s is not a positive number")
    dev = np.abs(d - dt)
    if float(dev.max()) > DT_TOLERANCE * dt:
        e, k = np.unravel_index(int(np.argmax(dev)), d.shape)
        kind = "a hole" if d[e, k] > dt else "an interval"
        raise SchemaError(f"/time: {kind} of {d[e, k]:.6g} s in episode {e} after sample {k} "
                          f"(t = {t[e, k]:.6g} s; median T_s = {dt:.6g} s, tolerance {DT_TOLERANCE:.0%}); "
                          f"{purpose} needs one sample time (re-import with a fixed rate_hz, or cut the log)")
    return dt
