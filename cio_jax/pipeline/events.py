"""The collision input of the evaluation filters.

``collision (E, T) bool`` — apply the pseudo-measurement at this sample — and
``normal (E, T, 3)`` (body frame, from the wall into the robot).  Two sources:

* truth (``events_from_truth``): from ``/truth/in_collision`` and
  ``/truth/normal``.  Default ``when="after"``: every sample that follows an
  in-contact sample, with that sample's normal — the impact has been integrated
  (or skipped, if it saturated the accelerometer), so the velocity's normal
  component should now be ~0.  ``"end"``: only the sample after each contact
  interval; ``"onset"``: the first in-contact sample.
* the detector (``detector_events``: ``cio_jax.pipeline.detect_log``): its
  in-event flags and force-direction normals, through the same ``when`` rule
  (``delay_events`` shifts bare onset flags, e.g. from another detector).

``choose_events`` picks the source for a log (``EVENT_SOURCES``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cio_jax.errors import CioError, SchemaError
from cio_jax.pipeline.detect import DetectOptions, detect_log

EVENT_SOURCES = ("auto", "truth", "detector", "none")


def events_from_truth(in_collision, normal, when: str = "after"):
    """Collision flags and normals for the filter from truth (numpy, (..., T)).

    Args:
        in_collision: (..., T) in-contact flags.
        normal: (..., T, 3) contact normals (body frame, from the wall into the robot).
        when: ``"after"`` (every sample that follows an in-contact sample, with that
            sample's normal), ``"end"`` (the sample after each contact interval) or
            ``"onset"`` (the first in-contact sample).

    Returns:
        ``(collision, normal)``: (..., T) bool flags and (..., T, 3) normals.

    Raises:
        CioError: ``field="when"`` for another rule.
    """
    c = np.asarray(in_collision, bool)
    n = np.asarray(normal, float)
    prev = np.zeros_like(c)
    prev[..., 1:] = c[..., :-1]
    n_prev = np.zeros_like(n)
    n_prev[..., 1:, :] = n[..., :-1, :]
    if when == "after":
        return prev, n_prev
    if when == "end":
        return prev & ~c, n_prev
    if when == "onset":
        return c & ~prev, n
    raise CioError(f"must be 'after', 'end' or 'onset', got {when!r}", field="when")


def delay_events(collision, normal, n: int):
    """Shift flags and normals ``n`` samples later along the time axis.

    Args:
        collision: (..., T) flags.
        normal: (..., T, 3) normals.
        n: the shift in samples, ``>= 0``.

    Returns:
        ``(collision, normal)`` shifted (the first ``n`` samples without updates).

    Raises:
        CioError: ``field="n"`` when ``n < 0``.
    """
    if n < 0:
        raise CioError(f"must be >= 0, got {n}", field="n")
    c = np.asarray(collision, bool)
    v = np.asarray(normal, float)
    if n == 0:
        return c, v
    c2 = np.zeros_like(c)
    v2 = np.zeros_like(v)
    c2[..., n:] = c[..., :-n]
    v2[..., n:, :] = v[..., :-n, :]
    return c2, v2


def check_delay(log, delay_s: float) -> int:
    """The collision-update delay in samples.

    Args:
        log: the FlightLog (its time axis).
        delay_s: the delay [s].

    Returns:
        The delay in samples (0 for no delay).

    Raises:
        CioError: ``field="delay_s"`` if it is negative or not shorter than the log
            (every update would fall off its end: CIO would equal IMU-only).
    """
    if not (np.isfinite(delay_s) and delay_s >= 0):
        raise CioError(f"expected a number of seconds >= 0, got {delay_s!r}", field="delay_s")
    if not delay_s:
        return 0
    t = np.asarray(log.time, float)
    dt = float(np.median(np.diff(t, axis=-1)))
    span = float(np.min(t[:, -1] - t[:, 0]))
    n = int(round(delay_s / dt))
    if n >= t.shape[-1] - 1 or delay_s >= span:
        raise CioError(f"{delay_s:g} s is not shorter than the log ({span:.4g} s per episode): every "
                       "collision update would fall after its end (CIO would equal IMU-only); give a delay of "
                       "a fraction of a second", field="delay_s")
    return n


def detector_events(log, *, when: str = "after", vehicle=None, settings=None, return_in_event=False):
    """Collision flags and normals from the project's detector on a FlightLog, the
    same workflow as ``cio detect`` (``cio_jax.pipeline.detect.detect_log``: terms of
    W (8) from the log's contents, flight mode and gate, thrust-model check and
    fallback, threshold, the high-g rule): its in-event flags and force-direction
    normals (the external force pushes the robot away from the wall, i.e. from the
    wall into the robot), turned into update times like ``events_from_truth``.
    Runs on every log ``cio detect`` accepts (a Rollocopter log with encoders, a
    multirotor log with rotor PWM or speeds, an IMU alone).

    Args:
        log: the FlightLog.
        when: the update rule of ``events_from_truth``.
        vehicle: a VehicleConfig, built-in name or TOML path (default: the log's
            vehicle_toml, else the built-in Rollocopter).
        settings: ``EstimatorParams`` used as given instead of the log's default
            rule, or ``None``.
        return_in_event: also return the raw (E, T) in-event flags.

    Returns:
        ``(collision, normal)``, or ``(collision, normal, in_event)``.

    Raises:
        SchemaError: the log lacks what the detector needs.
    """
    res = detect_log(log, vehicle, DetectOptions(), settings=settings)
    ine = np.asarray(res.out.in_event, bool)
    c, n = events_from_truth(ine, np.asarray(res.out.normal_hat), when)
    if return_in_event:
        return c, n, ine
    return c, n


class EventChoice(NamedTuple):
    """The collision input chosen for a log: flags (E, T), normals (E, T, 3), the
    source used ("detector", "truth" or "none"), the raw in-event / in-collision
    flags (E, T) and, for ``auto``, why that source was chosen."""

    collision: np.ndarray
    normal: np.ndarray
    source: str
    in_event: np.ndarray
    reason: str


def _has_collision_truth(log) -> bool:
    tr = log.truth
    return tr is not None and tr.in_collision is not None and tr.normal is not None


def choose_events(log, source: str = "auto", *, when: str = "after") -> EventChoice:
    """Collision input for a FlightLog.  ``source``: "detector" (``detector_events``),
    "truth" (/truth/in_collision and /truth/normal), "none" (no collision updates:
    CIO then equals the IMU-only filter), or "auto": the detector when the log has
    what the detector needs (it is tried; a ``SchemaError`` naming a missing field
    means it cannot run), else truth when the log has collision truth, else none.

    Args:
        log: the FlightLog.
        source: one of ``EVENT_SOURCES``.
        when: the update rule of ``events_from_truth``.

    Returns:
        ``EventChoice``: flags, normals, the source used, the raw flags, the reason.

    Raises:
        CioError: ``field="events"`` for another source.
        SchemaError: ``"truth"`` on a log without collision truth; ``"detector"`` on
            a log the detector cannot run on.
    """
    if source not in EVENT_SOURCES:
        raise CioError(f"expected one of {EVENT_SOURCES}, got {source!r}", field="events")
    E, T = np.shape(log.time)
    reason = f"events={source!r}"
    if source == "auto":
        try:
            c, n, ev = detector_events(log, when=when, return_in_event=True)
            return EventChoice(c, n, "detector", ev, "auto: the log has what the detector needs")
        except SchemaError as e:
            why = str(e)
        source = "truth" if _has_collision_truth(log) else "none"
        reason = (f"auto: the detector cannot run on this log ({why}); "
                  + ("collision truth used" if source == "truth" else "no collision truth either: no collision updates"))
    if source == "detector":
        c, n, ev = detector_events(log, when=when, return_in_event=True)
        return EventChoice(c, n, "detector", ev, reason)
    if source == "none":
        return EventChoice(np.zeros((E, T), bool), np.zeros((E, T, 3)), "none", np.zeros((E, T), bool), reason)
    if not _has_collision_truth(log):
        raise SchemaError("/truth/in_collision, /truth/normal: missing from the log "
                          "(needed for events='truth'; events='detector' or none run without them)")
    truth = log.truth
    c, n = events_from_truth(truth.in_collision, truth.normal, when)
    return EventChoice(c, n, "truth", np.asarray(truth.in_collision, bool), reason)


def log_events(log, source: str = "auto", *, when: str = "after", return_in_event=False):
    """(collision, normal, source_used) for a FlightLog (``choose_events``: "truth",
    "detector", "none" or "auto" = the detector when the log has what it needs, else
    truth when present, else none).

    Args:
        log: the FlightLog.
        source: one of ``EVENT_SOURCES``.
        when: the update rule of ``events_from_truth``.
        return_in_event: also the raw (E, T) in-event/in-collision flags
            (wheel-odometry gating).

    Returns:
        ``(collision, normal, source_used)``, or with ``in_event`` appended.

    Raises:
        CioError, SchemaError: as ``choose_events``.
    """
    ch = choose_events(log, source, when=when)
    return (ch.collision, ch.normal, ch.source, ch.in_event) if return_in_event else \
        (ch.collision, ch.normal, ch.source)
