"""Check the import layers and the public-API rule.

    python tools/lint_imports.py

1. import-linter's contracts in ``pyproject.toml`` (``[tool.importlinter]``): the
   layers of docs/architecture.md, and no import cycle between the modules of one
   package (``acyclic_siblings``; function-local imports count).
2. No module imports another package's private module (a name after the package
   that starts with ``_``): across packages, only the public names of a package's
   ``__init__`` are used.
3. No cross-package import of a name the target package's ``__init__`` does not
   export (``from cio_jax.b import X`` with no ``X`` in ``cio_jax/b/__init__.py``, or
   ``from cio_jax.b.mod import X``).

``sysid/`` and ``sweeps/`` install as ``cio_jax.sysid`` and ``cio_jax.sweeps``; the
check lays the sources out as installed in a temporary folder and reads them there
(nothing is imported or run).  Exit status 0 when all three rules hold, 1 otherwise.
"""

from __future__ import annotations

import ast
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYOUT = {"cio_jax": "cio_jax", "sysid": "cio_jax/sysid", "sweeps": "cio_jax/sweeps"}


def lay_out(dest: Path) -> None:
    """Copy the package sources into ``dest`` as they are installed.

    Args:
        dest: an empty folder; ``dest/cio_jax`` is the installed package afterwards.
    """
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for src, dst in LAYOUT.items():
        shutil.copytree(REPO / src, dest / dst, ignore=ignore, dirs_exist_ok=True)


def private_imports(graph) -> list[str]:
    """Every import of another package's private module.

    Args:
        graph: a grimp import graph of ``cio_jax``.

    Returns:
        ``importer -> imported`` lines, sorted.
    """
    bad = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            a, b = importer.split("."), imported.split(".")
            if len(a) < 2 or len(b) < 3 or a[1] == b[1]:
                continue
            if any(part.startswith("_") for part in b[2:]):
                bad.append(f"{importer} -> {imported}")
    return bad


def _bound_names(init: Path) -> set[str]:
    """The names a package's ``__init__.py`` binds at module level."""
    names = set()
    for node in ast.parse(init.read_text()).body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
    return names


def unexported_imports(root: Path) -> list[str]:
    """Cross-package imports of names the target package's ``__init__`` does not bind.

    Args:
        root: the folder holding the installed ``cio_jax`` package (``lay_out``).

    Returns:
        ``importer: from MODULE import NAME`` lines, sorted.
    """
    pkg = root / "cio_jax"
    exported = {d.name: _bound_names(d / "__init__.py") for d in pkg.iterdir() if (d / "__init__.py").exists()}
    out = []
    for f in sorted(pkg.rglob("*.py")):
        rel = f.relative_to(root).with_suffix("").parts
        importer = ".".join(rel[:-1] if rel[-1] == "__init__" else rel)
        own = rel[1] if len(rel) > 2 else None
        for node in ast.walk(ast.parse(f.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cio_jax.")):
                continue
            parts = node.module.split(".")
            target = parts[1]
            if target == own or target not in exported:
                continue
            for a in node.names:
                sub = pkg / target / f"{a.name}.py"
                is_module = len(parts) == 2 and (sub.exists() or (pkg / target / a.name / "__init__.py").exists())
                if is_module or (len(parts) == 2 and a.name in exported[target]):
                    continue
                if len(parts) > 2 and a.name in exported[target]:
                    continue  # the package exports it too: a longer path to a public name
                out.append(f"{importer}: from {node.module} import {a.name}")
    return sorted(set(out))


def main(argv: list[str] | None = None) -> int:
    """Run the checks.

    Args:
        argv: ignored (the command takes no options).

    Returns:
        0 when the contracts, the private-import rule and the exported-names rule hold, 1 otherwise.
    """
    import grimp
    from importlinter.cli import lint_imports

    argv = sys.argv[1:] if argv is None else argv
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        lay_out(Path(tmp))
        sys.path.insert(0, tmp)
        os.chdir(tmp)   # import-linter puts the working directory first on sys.path: the checkout's
        try:            # cio_jax (no sweeps/ or sysid/ inside) would shadow the laid-out one
            rc = lint_imports(config_filename=str(REPO / "pyproject.toml"), cache_dir=None)
            bad = private_imports(grimp.build_graph("cio_jax", cache_dir=None))
            unexported = unexported_imports(Path(tmp))
        finally:
            os.chdir(cwd)
    for line in bad:
        print(f"private module imported from another package: {line}")
    if not bad:
        print("No package imports another package's private module.")
    for line in unexported:
        print(f"name the target package does not export: {line}")
    if not unexported:
        print("Every cross-package import uses a name the target package exports.")
    return 1 if (rc or bad or unexported) else 0


if __name__ == "__main__":
    sys.exit(main())
