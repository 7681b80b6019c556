"""CSV importer: one file, one header row, a time column and a column map.

All streams share the file's time column (``[csv] time``, ``time_scale``); a
stream's ``fields`` are column names.  Empty cells are errors naming the column
(a reference stream's missing samples: write ``nan``, or a 0 in its ``valid`` column).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from cio_jax.errors import LogImportError
from cio_jax.io._mapping import ImportMapping
from cio_jax.io._resample import RawStream, build_log
from cio_jax.io._sniff import expect, open_source
from cio_jax.model import read_text


def read_csv_columns(path: str | Path, delimiter: str = ",") -> dict[str, np.ndarray]:
    """Columns of a CSV file with a header row, as float64.

    Args:
        path: the CSV file (UTF-8; a BOM is fine).
        delimiter: the column separator.

    Returns:
        Column name -> values (float64, one per data row; blank rows skipped).

    Raises:
        LogImportError: not a CSV text file, an empty file, duplicate column names, or
            a cell that is not a number (names the column and row).
        FileNotFoundError: no such file.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    expect(p, "csv")
    # UTF-8 (a BOM, as Excel writes, is fine), else one line
    rows = list(csv.reader(io.StringIO(read_text(p, "CSV file"), newline=""), delimiter=delimiter))
    if not rows:
        raise LogImportError(f"{p}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    body = [r for r in rows[1:] if r and any(c.strip() for c in r)]
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise LogImportError(f"{p}: duplicate column name(s) {dup}")
    out = {}
    for j, h in enumerate(header):
        col = np.empty(len(body))
        for i, r in enumerate(body):
            try:
                col[i] = float(r[j])
            except (IndexError, ValueError):
                cell = r[j] if j < len(r) else "<missing>"
                raise LogImportError(f"{p}: column {h!r}, row {i + 2}: not a number ({cell!r})") from None
        out[h] = col
    return out


def import_csv(path: str | Path, mapping: ImportMapping | str | Path):
    """Read a CSV flight log (one header row, a time column) into a one-episode ``FlightLog``.

    Args:
        path: the source log.
        mapping: an ``ImportMapping`` or the path of a mapping TOML (docs/sysid.md).

    Returns:
        The validated one-episode ``FlightLog`` (times in seconds).

    Raises:
        ConfigError: an invalid mapping (names the key).
        LogImportError: the source is not a CSV text file, or a mapped column is missing or
            cannot be resampled (names it).
        FileNotFoundError: no such source.
    """
    p, mapping = open_source(path, mapping, "csv")
    cols = read_csv_columns(p, mapping.csv.get("delimiter", ","))
    tname = mapping.csv["time"]
    if tname not in cols:
        raise LogImportError(f"{p}: no time column {tname!r} ([csv] time); columns: {list(cols)}")
    t = cols[tname] * float(mapping.csv.get("time_scale", 1.0))
    raw = {}
    for name, sm in mapping.streams.items():
        missing = [f for f in sm.fields if f not in cols]
        if missing:
            raise LogImportError(f"{p}: column {missing[0]!r} (stream {name}) not in the file; columns: {list(cols)}")
        flags = None
        if sm.valid:
            missing = [f for f in sm.valid if f not in cols]
            if missing:
                raise LogImportError(f"{p}: validity column {missing[0]!r} (stream {name}.valid) not in the file; "
                                     f"columns: {list(cols)}")
            flags = np.stack([cols[f] != 0 for f in sm.valid], -1)
        raw[name] = RawStream(name, f"{p.name}: columns {list(sm.fields)}", t, np.stack([cols[f] for f in sm.fields], -1),
                              flags)
    return build_log(mapping, raw, input_path=str(p))
