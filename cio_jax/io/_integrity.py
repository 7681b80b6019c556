"""File-integrity checks for importers: a truncated ULog is imported, with a warning.

A ULog file is a 16-byte header followed by messages, each a 3-byte header
(``uint16`` payload size, ``uint8`` type) and its payload (PX4 ULog format spec).
A file cut short (a crash, a copy interrupted, a full SD card) ends inside a
message; pyulog then silently stops at the last complete message.
"""

from __future__ import annotations

import struct
from pathlib import Path

from cio_jax.errors import LogImportError
from cio_jax.files import available_memory, human_bytes

ULOG_MAGIC = b"ULog\x01\x12\x35"


def ulog_truncation(path) -> str | None:
    """Whether a ULog file ends inside a message (truncated).

    Args:
        path: the file.

    Returns:
        A one-line description if it is truncated, else None (also for a file that is
        not a ULog: the importer reports those).
    """
    data = Path(path).read_bytes()
    if not data.startswith(ULOG_MAGIC) or len(data) < 16:
        return None
    pos, n = 16, len(data)
    count = 0
    while pos + 3 <= n:
        size, _ = struct.unpack_from("<HB", data, pos)
        end = pos + 3 + size
        if end > n:
            return (f"{path}: truncated ULog: the file ends inside message {count} at byte {pos} of {n} "
                    f"(a {size}-byte message needs {end - n} more); imported the data up to the cut")
        pos = end
        count += 1
    if pos != n:
        return f"{path}: truncated ULog: {n - pos} stray byte(s) after the last complete message"
    return None


def check_grid_size(n_samples: int, n_columns: int, rate_hz: float, where: str) -> None:
    """Refuse a resampling grid whose arrays would not fit in half the available RAM,
    before allocating it (``rate_hz = 1e9`` over a 6 s log: 6e9 samples).

    Args:
        n_samples: output samples.
        n_columns: output columns over every stream.
        rate_hz: the output rate (named in the error).
        where: the source, prefixed to the error.

    Raises:
        LogImportError: the grid is too large.
    """
    nbytes = float(n_samples) * (n_columns + 1) * 8 * 3  # output + interpolation temporaries
    cap = 0.5 * available_memory()
    if nbytes > cap:
        raise LogImportError(f"{where}: rate_hz = {rate_hz:g} Hz gives {float(n_samples):.3g} output samples, "
                             f"about {human_bytes(nbytes)} of memory (more than {human_bytes(cap)}, half the available RAM); "
                             "choose a lower rate")
