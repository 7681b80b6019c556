"""Check the import layers and the public-API rule.

    python tools/lint_imports.py

1. import-linter's contracts in ``pyproject.toml`` (``[tool.importlinter]``): the
   layers of docs/architecture.md and no import cycle inside a package.
2. No module imports another package's private module (a name after the package
   that starts with ``_``): across packages, only the public names of a package's
   ``__init__`` are used.

``sysid/`` and ``sweeps/`` install as ``cio_jax.sysid`` and ``cio_jax.sweeps``; the
check lays the sources out as installed in a temporary folder and reads them there
(nothing is imported or run).  Exit status 0 when every rule holds, 1 otherwise.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYOUT = {"cio_jax": "cio_jax", "sysid": "cio_jax/sysid", "sweeps": "cio_jax/sweeps"}


def lay_out(dest: Path) -> None:
    """Copy the package sources into ``dest`` as they are installed."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for src, dst in LAYOUT.items():
        shutil.copytree(REPO / src, dest / dst, ignore=ignore, dirs_exist_ok=True)


def private_imports(graph) -> list[str]:
    """``importer -> imported`` for every import of another package's private module."""
    bad = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            a, b = importer.split("."), imported.split(".")
            if len(a) < 2 or len(b) < 3 or a[1] == b[1]:
                continue
            if any(part.startswith("_") for part in b[2:]):
                bad.append(f"{importer} -> {imported}")
    return bad


def main() -> int:
    import grimp
    from importlinter.cli import lint_imports

    with tempfile.TemporaryDirectory() as tmp:
        lay_out(Path(tmp))
        sys.path.insert(0, tmp)
        rc = lint_imports(config_filename=str(REPO / "pyproject.toml"), cache_dir=None)
        bad = private_imports(grimp.build_graph("cio_jax", cache_dir=None))
    for line in bad:
        print(f"private module imported from another package: {line}")
    if not bad:
        print("No package imports another package's private module.")
    return 1 if (rc or bad) else 0


if __name__ == "__main__":
    sys.exit(main())
