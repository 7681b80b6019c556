"""Every script in benchmarks/ at least compiles (they run outside the suite, so a
syntax error in one — an unterminated docstring once stopped bench_tune.py — would
otherwise go unseen until someone measures), and each says how to run it."""

import ast
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(BENCH.glob("*.py"))


def test_there_are_benchmark_scripts():
    assert len(SCRIPTS) >= 10


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_benchmark_script_compiles_and_has_a_docstring(path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    compile(tree, str(path), "exec")
    doc = ast.get_docstring(tree)
    assert doc and doc.strip(), f"{path.name}: no module docstring (what it measures, how to run it)"
