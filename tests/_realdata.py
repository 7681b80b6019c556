"""Where the real third-party logs are (../shared/data/real beside the repository).

Small files whose licences allow it are also copied into tests/data/real/ (with their
LICENSE files), so the tests that need only those never skip.  Search order for a file:
``$CIO_REAL_DATA``, tests/data/real, ``<repo>/../shared/data/real``, then the same
beside the main checkout of a git worktree (``git rev-parse --git-common-dir``).  A test
skips only when the file is in none of them.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _roots() -> list[Path]:
    roots = []
    if os.environ.get("CIO_REAL_DATA"):
        roots.append(Path(os.environ["CIO_REAL_DATA"]))
    roots.append(REPO / "tests" / "data" / "real")
    roots.append(REPO.parent / "shared" / "data" / "real")
    try:
        common = subprocess.run(["git", "rev-parse", "--path-format=absolute", "--git-common-dir"], cwd=REPO,
                                capture_output=True, text=True, timeout=10).stdout.strip()
        if common:
            main = Path(common).parent
            roots.append(main.parent / "shared" / "data" / "real")
    except (OSError, subprocess.SubprocessError):
        pass
    return roots


def find(rel: str) -> Path | None:
    """The first existing ``ROOT/rel`` (e.g. ``"px4-ulog-samples/sample.ulg"``), else None."""
    for r in _roots():
        p = r / rel
        if p.exists():
            return p
    return None


def real(rel: str) -> Path:
    """Like ``find`` but skips the calling test when the file is genuinely absent."""
    p = find(rel)
    if p is None:
        pytest.skip(f"real data file {rel!r} not found in {[str(r) for r in _roots()]}")
    return p
