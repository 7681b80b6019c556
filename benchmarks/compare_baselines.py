"""Ours vs the flight stacks' crash rules, on synthetic multirotor logs
with truth and on the real logs.  Prints the markdown tables of docs/real-logs.md.

    .venv/bin/python benchmarks/compare_baselines.py [--real-dir DIR]   (DIR: the real logs, docs/real-logs.md)

Synthetic: ``cio_jax.detection.multirotor_synthetic`` flights of the px4_450 and
crazyflie21 configs (ground, take-off, 8 s of hover, landing), one impact each at
t = 6 s, lateral, half-sine, in three strengths (gentle 0.3 m g / 50 ms, firm 1 m g /
30 ms, hard 4 m g / 20 ms), 4 seeds each, plus 4 quiet flights per vehicle.  Everything
runs through `cio detect --baselines --json` (default settings).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

STRENGTHS = {"gentle": (0.3, 0.05), "firm": (1.0, 0.03), "hard": (4.0, 0.02)}


def detect(path: Path, *extra) -> dict:
    out = subprocess.run([sys.executable, "-m", "cio_jax.cli", "detect", str(path), "--json", "--baselines", *extra],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def synthetic(tmp: Path) -> dict:
    from cio_jax import model
    from cio_jax.detection.multirotor_synthetic import multirotor_flight
    from cio_jax.io import concat, write_log

    rows = {}
    for name in ("px4_450", "crazyflie21"):
        cfg = model.load(name)
        for label, (k, dur) in {**STRENGTHS, "quiet": (0.0, 0.0)}.items():
            logs = []
            for seed in range(4):
                imp = () if label == "quiet" else ((6.0, (k * cfg.weight, 0.0, 0.0), dur),)
                logs.append(multirotor_flight(cfg, impacts=imp, seed=100 + seed, pwm=name == "px4_450"))
            logs = [lg.replace(generator_json=logs[0].generator_json) for lg in logs]
            path = write_log(tmp / f"{name}_{label}.h5", concat(logs))
            rows[(name, label)] = detect(path)
    return rows


def fmt(v, f="{:.2f}"):
    return "n/a" if v is None else f.format(v)


def table_synthetic(rows: dict) -> str:
    lines = ["| vehicle | impacts | detector | recall | precision | false alarms/min | onset latency [s] |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for (name, label), r in rows.items():
        ours = {"name": "cio (ours)", **{k: r.get(k) for k in ("recall", "precision", "false_alarms_per_min",
                                                              "onset_latency_s")}}
        for b in [ours] + r["baselines"]:
            lines.append(f"| {name} | {label} | {b['name']} | {fmt(b.get('recall'))} | {fmt(b.get('precision'))} | "
                         f"{fmt(b.get('false_alarms_per_min'))} | {fmt(b.get('onset_latency_s'), '{:.3f}')} |")
    return "\n".join(lines)


def real(tmp: Path, real_dir: Path) -> str:
    lines = ["| log | minutes | detector | events | events/min |", "| --- | --- | --- | --- | --- |"]
    cases = [("px4-ulog-samples/sample.ulg", "ulog", []), ("px4-ulog-samples/sample_log_small.ulg", "ulog", []),
             ("betaflight-blackbox/example_smooth_tune.BBL", "blackbox",
              ["--vehicle", str(Path(__file__).resolve().parents[1] / "docs" / "examples" / "cs110_dshot.toml")])]
    for rel, fmt_, veh in cases:
        src = real_dir / rel
        if not src.is_file():
            continue
        h5 = tmp / (src.name + ".h5")
        subprocess.run([sys.executable, "-m", "cio_jax.cli", "import", fmt_, str(src), "--out", str(h5), *veh],
                       capture_output=True, check=True)
        r = detect(h5)
        minutes = r["n_steps"] * r["sample_time_s"] / 60.0
        lines.append(f"| {src.name} | {minutes:.2f} | cio (ours) | {r['n_events']} | {r['n_events'] / minutes:.2f} |")
        for b in r["baselines"]:
            lines.append(f"| {src.name} | {minutes:.2f} | {b['name']} | {b['n_events']} | {b['events_per_min']:.2f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--real-dir", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print(table_synthetic(synthetic(tmp)))
        print()
        print(real(tmp, Path(a.real_dir)))


if __name__ == "__main__":
    main()
