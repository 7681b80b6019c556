"""Sweep results on disk: atomic work-unit files and a manifest.

Layout of ``--out DIR``::

    DIR/manifest.json      spec (as run), its digest, the unit list
    DIR/units/<id>.npz     one finished unit: per-point sums and counts (atomic)
    DIR/results.csv        the merged table (one row per point; written at the end)
    DIR/results.json       the same with the spec
    DIR/timing.json        wall time, per-unit times, workers (varies run to run)

A unit file appears only complete (written to a temporary file in the same
directory, flushed, fsynced, then renamed), so a sweep killed at any moment --
SIGKILL included -- leaves either the finished unit or nothing; ``--resume`` runs
the units without a file.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cio_jax.errors import CioError
from cio_jax.files import write_bytes_atomic

# 2: the units' sums gained force_dir_err_deg; a format-1 directory cannot be resumed
MANIFEST_VERSION = 2


class StoreError(CioError):
    """The output directory cannot be used (``field`` "out"; the detail names the path and why)."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """The package's one atomic writer (``cio_jax.files``), with fsync of file and directory.

    Args:
        path: the file to write.
        data: its contents.
    """
    write_bytes_atomic(path, data, fsync=True)


def atomic_write_text(path, text: str) -> None:
    """``atomic_write_bytes`` of UTF-8 text.

    Args:
        path: the file to write.
        text: its contents.
    """
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path, **arrays) -> None:
    """``numpy.savez`` of ``arrays``, written atomically.

    Args:
        path: the ``.npz`` file to write.
        **arrays: the arrays by name.
    """
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


class Store:
    """The output directory of one sweep."""

    def __init__(self, out: str | os.PathLike, spec, units, *, resume: bool):
        self.root = Path(out)
        self.units_dir = self.root / "units"
        man = self.root / "manifest.json"
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(f"{out}: exists and is not a directory", field="out")
        if man.is_file():
            try:
                old = json.loads(man.read_text())
            except (OSError, ValueError):
                raise StoreError(f"{out}: manifest.json is unreadable; use a new directory", field="out") from None
            if not resume:
                raise StoreError(f"{out}: holds a sweep already; pass resume=True to continue it "
                                 "or choose a new directory", field="out")
            if old.get("version") != MANIFEST_VERSION:
                fmt = "an unversioned format" if old.get("version") is None else f"format {old.get('version')}"
                raise StoreError(f"{out}: was written by another cio_jax version ({fmt}, this one "
                                 f"writes format {MANIFEST_VERSION}: the metrics differ); use a new directory", field="out")
            if old.get("spec_digest") != spec.digest():
                raise StoreError(f"{out}: holds a different sweep (spec digest {old.get('spec_digest')} "
                                 f"!= {spec.digest()}); use a new directory", field="out")
        elif self.root.is_dir() and any(self.root.iterdir()) and not resume:
            raise StoreError(f"{out}: directory is not empty and holds no sweep; choose a new directory", field="out")
        try:
            self.units_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"{out}: cannot create ({e.strerror})", field="out") from None
        if not os.access(self.root, os.W_OK):
            raise StoreError(f"{out}: not writable", field="out")
        for stale in self.units_dir.glob(".*.tmp"):   # a write interrupted by a kill
            stale.unlink(missing_ok=True)
        if not man.is_file():
            atomic_write_text(man, json.dumps({"version": MANIFEST_VERSION, "spec_digest": spec.digest(),
                                               "spec": spec.to_dict(),
                                               "units": [u._asdict() for u in units]}, indent=1, default=str))

    def unit_path(self, uid: str) -> Path:
        return self.units_dir / f"{uid}.npz"

    def load(self, uid: str) -> dict[str, Any] | None:
        p = self.unit_path(uid)
        if not p.is_file():
            return None
        try:
            z = np.load(p, allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            return {"unit": meta["unit"], "point_ids": z["point_ids"], "sums": z["sums"],
                    "sim_s": meta["sim_s"], "estimators_s": meta["estimators_s"], "pid": meta.get("pid")}
        except Exception:  # a file that is not a complete unit (cannot happen with atomic writes)
            return None

    def save(self, r: dict[str, Any]) -> None:
        meta = {"unit": r["unit"], "sim_s": r["sim_s"], "estimators_s": r["estimators_s"], "pid": r.get("pid")}
        atomic_savez(self.unit_path(r["unit"]["id"]), point_ids=r["point_ids"], sums=r["sums"],
                     meta=np.asarray(json.dumps(meta)))
