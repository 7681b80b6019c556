"""The one rule on holes in a log's ``/time``, used by every consumer (detect,
evaluate, sysid, ...) and matching the importers' default ``max_gap_s``: an interval
longer than ``MAX_GAP_S`` (0.5 s) between two samples of an episode is a hole (data
were lost), and no command bridges it: it is refused, naming the episode, the sample
and the time.  Importers refuse the same gaps in their source streams before
resampling (docs/real-logs.md).

Consumers that need one sample time in addition (the observers of ``cio detect``,
the motor-lag fit) check uniformity themselves (``detection.log_sample_time``: every
interval within 5 % of the median); ``check_holes`` returns the median.
"""

from __future__ import annotations

import numpy as np

from cio_jax.errors import SchemaError
from cio_jax.io._schema import get_field

MAX_GAP_S = 0.5


def check_holes(log, purpose: str = "this command", max_gap_s: float = MAX_GAP_S) -> float:
    """Refuse a hole in ``/time``: an interval longer than ``max_gap_s`` in an episode.

    Args:
        log: the log (``log.time`` (E, T)).
        purpose: the consumer, named in the error.
        max_gap_s: the longest interval that is not a hole [s].

    Returns:
        The median sample interval [s].

    Raises:
        SchemaError: fewer than 2 samples, a non-positive median interval, or a hole
            (names the episode, the sample and the time).
    """
    t = np.asarray(log.time, np.float64)
    if t.ndim != 2 or t.shape[-1] < 2:
        raise SchemaError(f"/time: {purpose} needs at least 2 samples per episode, got shape {t.shape}")
    d = np.diff(t, axis=-1)
    dt = float(np.median(d))
    if not (np.isfinite(dt) and dt > 0):
        raise SchemaError(f"/time: median sample interval {dt!r} s is not a positive number")
    if float(d.max()) > max_gap_s:
        e, k = np.unravel_index(int(np.argmax(d)), d.shape)
        raise SchemaError(f"/time: a hole of {d[e, k]:.6g} s in episode {e} after sample {k} (t = {t[e, k]:.6g} s; "
                          f"median T_s = {dt:.6g} s); {purpose} does not bridge gaps longer than {max_gap_s:g} s "
                          "(the importers' max_gap_s): cut the log at the hole")
    return dt



# Magnitudes beyond any sensor's range: finite, but not a measurement (a unit error,
# a corrupt file, or a sentinel such as 1e200).  The limits are far above every
# real sensor (accelerometers saturate at <= 400 g ~ 4e3 m/s^2, gyros at <= 70 rad/s),
# so a legitimate log never trips them.
PLAUSIBLE = {
    "/imu/accel": (1e5, "m/s^2"),
    "/imu/gyro": (1e4, "rad/s"),
    "/rotor/speed": (1e5, "rev/s"),
    "/rotor/pwm": (1e6, "us"),
    "/time": (1e11, "s"),
}


def check_plausible(log) -> None:
    """Refuse a value beyond any sensor's range (``PLAUSIBLE``).

    Args:
        log: the log.

    Raises:
        SchemaError: names the field, the episode and the sample.
    """
    for path, (lim, unit) in PLAUSIBLE.items():
        try:
            x = get_field(log, path)
        except (KeyError, AttributeError):
            continue
        if x is None:
            continue
        a = np.abs(np.asarray(x, np.float64))
        if a.size and float(a.max()) > lim:
            idx = tuple(int(i) for i in np.unravel_index(int(np.argmax(a)), a.shape))
            raise SchemaError(f"{path}: value {float(np.asarray(x)[idx])!r} {unit} at index {list(idx)} is beyond any "
                              f"sensor's range (|x| <= {lim:g} {unit}); check the units or the file")
