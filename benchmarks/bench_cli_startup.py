"""How fast ``cio`` answers when it has no work to do: ``cio --help``, ``cio X --help``,
a wrong option and a missing input file, each against ``python -c "import jax"`` (what
every command paid before it checked its arguments) in the same run.

    python benchmarks/bench_cli_startup.py [--repeats 7]

Each case is a fresh process (``python -m cio_jax.cli ...``), timed from start to exit
(wall clock); the cases take turns within a repeat, so that a change in the machine's
load hits them alike.  Prints the median, min and max per case, the ratio of the medians
to the baseline's, each case's exit status, and the load average before and after.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

CASES = (
    ("python -c 'import jax' (baseline)", ["-c", "import jax"], 0),
    ("cio --help", ["-m", "cio_jax.cli", "--help"], 0),
    ("cio tune --help", ["-m", "cio_jax.cli", "tune", "--help"], 0),
    ("cio tune LOG.h5 --bogus (wrong option)", ["-m", "cio_jax.cli", "tune", "LOG.h5", "--bogus"], 2),
    ("cio detect nope.h5 (missing file)", ["-m", "cio_jax.cli", "detect", "nope.h5"], 2),
)


def time_once(args: list[str], cwd: str) -> tuple[float, int]:
    """Wall seconds of one fresh ``python ARGS`` process, and its exit status."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, *args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, p.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="runs of each case (the median is reported; >= 5)")
    a = ap.parse_args()
    load0 = os.getloadavg()
    times: dict[str, list[float]] = {name: [] for name, _, _ in CASES}
    codes: dict[str, set[int]] = {name: set() for name, _, _ in CASES}
    with tempfile.TemporaryDirectory() as d:
        open(os.path.join(d, "LOG.h5"), "wb").close()
        for name, args, _ in CASES:   # one warm-up run each (file-system caches), not counted
            time_once(args, d)
        for _ in range(a.repeats):
            for name, args, _ in CASES:
                t, rc = time_once(args, d)
                times[name].append(t)
                codes[name].add(rc)
    load1 = os.getloadavg()
    base = statistics.median(times[CASES[0][0]])
    print(f"{sys.executable}; {a.repeats} runs each; load average {load0[0]:.1f} before, {load1[0]:.1f} after "
          f"({os.cpu_count()} cores)")
    print(f"| case | exit | median [s] | min [s] | max [s] | / import jax |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, _, want in CASES:
        ts = times[name]
        rc = ",".join(str(c) for c in sorted(codes[name]))
        flag = "" if codes[name] == {want} else f" (expected {want})"
        print(f"| {name} | {rc}{flag} | {statistics.median(ts):.3f} | {min(ts):.3f} | {max(ts):.3f} | "
              f"{statistics.median(ts) / base:.2f} |")


if __name__ == "__main__":
    main()
