"""Benchmark: observers (5a-5c, 7a-7c) + detector (8), steps per second.

``cio_jax.pipeline.run_estimators`` (every observer, both wheel-torque forms, the
rolling observers and the detector with all three terms of W) on a batch of
episodes x steps of synthetic hover-like sensor data (random noise around hover,
integer encoder counts, half the episodes flying, half rolling), float32 (x64 off),
jitted once; time = median of repeats after a compile/warm-up call, inputs already
on the device; steps/s = episodes x steps / time.  Goal: >= 5e6 steps/s at
4096 x 1000 on the 2-core development CPU.

Variants (``--variants``): ``full`` (default settings), ``force`` (W with the force
term only), ``vmap_time`` (the same computation with time as the scanned leading
axis: ``vmap`` over episodes inside each step, the layout ``run_estimators`` uses).

Usage: python benchmarks/bench_observers.py [--batch 4096] [--steps 1000] [--repeats 5]
Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax import detection, pipeline
from cio_jax.model import default, hover_speed
from cio_jax.observers import EstimatorInputs


def make_inputs(batch: int, steps: int, seed: int = 0):
    cfg = default()
    vp = type(cfg.params()).from_config(cfg, dtype=jnp.float32)
    rng = np.random.default_rng(seed)
    accel = rng.normal(0.0, 0.3, (batch, steps, 3)).astype(np.float32)
    accel[..., 2] += 9.81
    gyro = rng.normal(0.0, 0.02, (batch, steps, 3)).astype(np.float32)
    rate = rng.uniform(-20, 20, (batch, 1, 2))
    counts = np.floor(np.cumsum(np.broadcast_to(rate, (batch, steps, 2)) * 0.01, axis=1) * 4096 / (2 * np.pi))
    n = float(hover_speed(vp)) + rng.normal(0, 1.0, (batch, steps, cfg.n_rotors))
    mode = np.zeros((batch, steps), np.int32)
    mode[batch // 2:] = 1
    inp = EstimatorInputs(jnp.asarray(accel), jnp.asarray(gyro), jnp.asarray(counts.astype(np.int32)),
                          jnp.asarray(4096.0, jnp.float32), jnp.asarray(n.astype(np.float32)), jnp.asarray(mode))
    return vp, inp


def bench(fn, args, repeats):
    """(median wall s, wall times, median process-CPU s).  The CPU time tells a busy
    shared machine (wall >> CPU / threads) from a slow program."""
    out = fn(*args)
    jax.block_until_ready(out)
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), times, statistics.median(cpu)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variants", default="full,force")
    args = ap.parse_args()

    vp, inp = make_inputs(args.batch, args.steps)
    st = pipeline.estimator_params(vp, 0.01)
    res = {"batch": args.batch, "steps": args.steps, "dtype": "float32", "repeats": args.repeats,
           "jax": jax.__version__, "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
           "machine": platform.machine(), "results": {}}
    for name in args.variants.split(","):
        if name == "full":
            cfgs = pipeline.EstimatorConfig()
        elif name == "force":
            cfgs = pipeline.EstimatorConfig(detector=detection.DetectorConfig(terms=("force",)))
        else:
            raise SystemExit(f"unknown variant {name!r}")
        # Return only what a consumer needs from the hot loop (W, events, estimates).
        fn = jax.jit(lambda i, p, s, c=cfgs: (lambda o: (o.f_hat, o.m_hat, o.mw_hat, o.sqrt_W, o.in_event,
                                                         o.onset, o.normal_hat))(
            pipeline.run_estimators(i, p, s, c)))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(inp, vp, st))
        compile_s = time.perf_counter() - t0
        med, times, cpu = bench(fn, (inp, vp, st), args.repeats)
        res["results"][name] = {"median_s": med, "times_s": times, "compile_plus_first_s": compile_s,
                                "steps_per_s": args.batch * args.steps / med,
                                "best_steps_per_s": args.batch * args.steps / min(times),
                                "median_process_cpu_s": cpu,
                                "steps_per_cpu_s": args.batch * args.steps / cpu}
    res["load_average_after"] = os.getloadavg()
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
