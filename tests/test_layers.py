"""The import layers and the public-API rule hold (tools/lint_imports.py)."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_import_layers_and_no_private_imports_across_packages():
    r = subprocess.run([sys.executable, str(REPO / "tools" / "lint_imports.py")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_the_private_import_rule_can_fail(tmp_path):
    sys.path.insert(0, str(REPO / "tools"))
    try:
        import lint_imports
    finally:
        sys.path.pop(0)

    class G:
        modules = {"cio_jax.a.x", "cio_jax.b._y", "cio_jax.b", "cio_jax.a._z"}

        def find_modules_directly_imported_by(self, m):
            return {"cio_jax.a.x": {"cio_jax.b._y", "cio_jax.b", "cio_jax.a._z"}}.get(m, set())

    assert lint_imports.private_imports(G()) == ["cio_jax.a.x -> cio_jax.b._y"]


def test_the_unexported_name_count_sees_a_name_the_package_does_not_export(tmp_path):
    sys.path.insert(0, str(REPO / "tools"))
    try:
        import lint_imports
    finally:
        sys.path.pop(0)
    pkg = tmp_path / "cio_jax"
    for d, init in (("a", ""), ("b", "from cio_jax.b.mod import shown\nLIMIT = 1\n")):
        (pkg / d).mkdir(parents=True)
        (pkg / d / "__init__.py").write_text(init)
    (pkg / "__init__.py").write_text("")
    (pkg / "b" / "mod.py").write_text("shown = hidden = 1\n")
    (pkg / "a" / "x.py").write_text("from cio_jax.b import shown, LIMIT, mod\nfrom cio_jax.b.mod import shown, hidden\n"
                                    "from cio_jax.a.x import y\n")
    assert lint_imports.unexported_imports(tmp_path) == ["cio_jax.a.x: from cio_jax.b.mod import hidden"]
