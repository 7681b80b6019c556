"""Sweep benchmark: the reference sweep -- 10^4 simulated wall collisions x 13
encoder resolutions (6..18 bits) x 5 wheel-torque observer gains, detection metrics and
the wheel-torque noise against the quantisation theory -- its time and peak memory,
and the speed-up of 2 local workers over 1 on the estimator part.

    python benchmarks/bench_sweep.py [--episodes 10000] [--chunk 256] [--repeats 1]
                                     [--workers 2] [--skip-full] [--one-process]

Steps (each in a fresh subprocess, so that peak RSS is its own):
  1. full: the sweep from scratch (simulation + estimators), ``--workers`` workers,
     keeping the simulated episodes (``episodes_dir``); wall time, peak RSS of the
     driver and of the largest worker;
  2. estimator part: the same sweep again on the kept episodes with 1 worker and with
     ``--workers`` workers, alternating, ``--repeats`` times; median wall times, their
     ratio, and the ratio of each repeat's pair (and the median of those).
Peak memory: of the driver, of the largest worker, and of all of them together (the
process tree's RSS summed, sampled every 0.5 s).  Prints JSON, with CPU seconds beside
wall seconds and the load average: on a shared machine the figures are only as good as
the share of the cores the benchmark got.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

CHILD = r"""
import json, resource, sys, time
from cio_jax._heap import peak_rss_mb
from cio_jax.sweeps import load_spec, spec_from_dict, run_sweep
import tomllib, dataclasses
a = json.loads(sys.argv[1])
d = tomllib.loads(open(a["spec"]).read())
d["episodes"], d["chunk"] = a["episodes"], a["chunk"]
spec = spec_from_dict(d)
if a.get("one_process"):   # one worker *process* (single-threaded, as each of N workers), not in-process
    from cio_jax.sweeps import executors
    executors.run_inline = lambda run_unit, spec, todo, ed: executors.run_processes(run_unit, spec, todo, 1, ed)
t = time.perf_counter()
r = run_sweep(spec, a["out"], workers=a["workers"], episodes_dir=a["episodes_dir"])
wall = time.perf_counter() - t
print(json.dumps({"wall_s": wall, "timing": r["timing"], "points": r["points"],
                  "peak_rss_driver_mb": peak_rss_mb(),   # its own (ru_maxrss carries the parent's across exec)
                  "row0": {k: v for k, v in r["rows"][0].items()}}))
"""


def _tree_rss_mb(pid: int) -> tuple[float, float]:
    """(sum of the RSS of a process and its descendants -- driver + workers --, the
    largest RSS of one descendant -- a worker) [MB]."""
    import psutil

    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.Error:
        return 0.0, 0.0
    tot, child = 0, 0
    for q in procs:
        try:
            rss = q.memory_info().rss
        except psutil.Error:
            continue
        tot += rss
        if q.pid != pid:
            child = max(child, rss)
    return tot / 2**20, child / 2**20


def _run(spec, out, episodes, chunk, workers, episodes_dir, cache_dir, one_process: bool = False) -> dict:
    arg = json.dumps({"spec": spec, "out": out, "episodes": episodes, "chunk": chunk, "workers": workers,
                      "episodes_dir": episodes_dir, "one_process": one_process})
    env = {**os.environ, "MUJOCO_GL": "disable", "CIO_JAX_CACHE": cache_dir}
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.Popen([sys.executable, "-c", CHILD, arg], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env)
    peak = [0.0, 0.0]
    done = threading.Event()

    def watch():
        while not done.is_set():
            tree, worker = _tree_rss_mb(p.pid)
            peak[0], peak[1] = max(peak[0], tree), max(peak[1], worker)
            done.wait(0.5)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    stdout, stderr = p.communicate()
    done.set()
    th.join()
    if p.returncode != 0:
        raise SystemExit(stderr[-3000:])
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = json.loads(stdout.strip().splitlines()[-1])
    r["peak_rss_tree_mb"] = peak[0]     # driver + workers together, sampled every 0.5 s
    r["peak_rss_worker_mb"] = peak[1]   # the largest single worker, sampled likewise
    r["cpu_s"] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)   # all its processes
    return r


def _pair_ratios(slow: list, fast: list) -> list:
    """Per repeat, the wall time of one arm over the other's (the arms alternate within a
    repeat, so each repeat is a pair)."""
    return [a["wall_s"] / b["wall_s"] for a, b in zip(slow, fast)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=os.path.join(os.path.dirname(__file__), "..", "sweeps", "reference.toml"))
    ap.add_argument("--episodes", type=int, default=10000)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--skip-full", action="store_true", help="only the estimator part (episodes simulated first)")
    ap.add_argument("--one-process", action="store_true",
                    help="also time 1 worker *process* (single-threaded like each of the N workers) on the estimator "
                         "part: the like-for-like scaling figure beside the in-process 1-worker baseline")
    a = ap.parse_args()
    res = {"machine": {"cpus": os.cpu_count(), "load_average_start": os.getloadavg()},
           "episodes": a.episodes, "chunk": a.chunk}
    with tempfile.TemporaryDirectory() as d:
        eps = os.path.join(d, "episodes")
        # the full run starts with an empty compilation cache (cold: every worker compiles);
        # the estimator runs find it filled by the full run (as a second sweep would)
        cache = os.path.join(d, "xla_cache")
        t0 = time.perf_counter()
        full = _run(a.spec, os.path.join(d, "full"), a.episodes, a.chunk, 1 if a.skip_full else a.workers, eps,
                    cache)
        full["bench_wall_s"] = time.perf_counter() - t0
        res["full" if not a.skip_full else "simulate_first"] = full
        print(json.dumps(full), file=sys.stderr, flush=True)
        one, one_p, many = [], [], []
        arms = [(1, False, one), (a.workers, False, many)]
        if a.one_process:
            arms.insert(1, (1, True, one_p))
        for r in range(a.repeats):
            for w, proc, acc in arms:
                x = _run(a.spec, os.path.join(d, f"est_{w}{'p' if proc else ''}_{r}"), a.episodes, a.chunk, w, eps,
                         cache, one_process=proc)
                acc.append(x)
                print(json.dumps({"workers": w, "one_process": proc, "wall_s": x["wall_s"], "cpu_s": x["cpu_s"],
                                  "estimators_s": x["timing"]["estimators_s"], "load": os.getloadavg()}),
                      file=sys.stderr, flush=True)
        t1 = float(np.median([x["wall_s"] for x in one]))
        tn = float(np.median([x["wall_s"] for x in many]))
        if one_p:
            t1p = float(np.median([x["wall_s"] for x in one_p]))
            pairs_p = _pair_ratios(one_p, many)
            res["estimator_part_one_process"] = {
                "workers_1_process_wall_s": [x["wall_s"] for x in one_p], "median_1_process_s": t1p,
                "speedup_vs_1_process": t1p / tn,
                "speedup_vs_1_process_per_repeat": pairs_p,
                "speedup_vs_1_process_median_of_pairs": float(np.median(pairs_p)),
                "same_table": all(x["row0"] == one[0]["row0"] for x in one_p)}
        res["estimator_part"] = {
            "workers_1_wall_s": [x["wall_s"] for x in one], f"workers_{a.workers}_wall_s": [x["wall_s"] for x in many],
            "workers_1_cpu_s": [x["cpu_s"] for x in one], f"workers_{a.workers}_cpu_s": [x["cpu_s"] for x in many],
            "median_1_s": t1, f"median_{a.workers}_s": tn, "speedup": t1 / tn,
            # the arms alternate within a repeat, so each repeat is a pair run minutes apart:
            # on a machine whose speed drifts, the median of the pairs' ratios is the steadier figure
            "speedup_per_repeat": _pair_ratios(one, many),
            "speedup_median_of_pairs": float(np.median(_pair_ratios(one, many))),
            "peak_rss_1_mb": max(x["peak_rss_driver_mb"] for x in one),
            f"peak_rss_{a.workers}_driver_mb": max(x["peak_rss_driver_mb"] for x in many),
            # (sampled: RUSAGE_CHILDREN's ru_maxrss starts at the driver's own peak, which a
            # spawned child inherits across exec, so it overstated the workers)
            f"peak_rss_{a.workers}_worker_mb": max(x["peak_rss_worker_mb"] for x in many),
            f"peak_rss_tree_{a.workers}_mb": max(x["peak_rss_tree_mb"] for x in many),
            "same_table": all(x["row0"] == one[0]["row0"] for x in one + many)}
    res["machine"]["load_average_end"] = os.getloadavg()
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
