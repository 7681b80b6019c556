"""The README's Python example runs as written (its one ```python block)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_readme_has_one_python_example():
    blocks = _python_blocks()
    assert len(blocks) == 1, f"expected one ```python block in README.md, found {len(blocks)}"
    assert "simulate" in blocks[0] and "detect_log" in blocks[0] and "evaluate_log" in blocks[0]


def test_readme_example_runs(capsys):
    code = _python_blocks()[0]
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, str(README) + " (python block)", "exec"), namespace)
    out = capsys.readouterr().out
    assert re.search(r"recall [01]\.\d\d, precision [01]\.\d\d, \d+ events", out), out
    m = re.search(r"velocity RMSE: CIO (\d+\.\d+) m/s, IMU only (\d+\.\d+) m/s", out)
    assert m, out
    assert len(namespace["detection"].events) >= 1     # four wall hits: the detector sees them
    assert float(m.group(1)) < float(m.group(2))       # the collisions help (the point of CIO)
