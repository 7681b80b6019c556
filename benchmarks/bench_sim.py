"""Simulation benchmark.

Measures, in one run on this machine:
  * native backend: episodes/s and physics steps/s on N flying-collision episodes,
    controller + mission + sensors + truth + FlightLog assembly included;
  * raw ``mujoco.rollout`` of the same episodes open-loop: the same models, initial
    states and the per-step controls our run produced (so the same contacts), in one
    call; the ratio native / raw (goal >= 0.8);
  * MJX backend: compile time and steps/s (smaller batch and horizon on CPU: see --mjx-*);
  * peak memory (RSS) while streaming --stream episodes to HDF5.

Usage: python benchmarks/bench_sim.py [--episodes 1024] [--repeats 3] [--mjx-episodes 64]
       [--mjx-steps 100] [--stream 10000] [--skip-mjx] [--skip-stream]
       python benchmarks/bench_sim.py --sizes 256,512,1024 --repeats 3   (the ratio study:
       each size with and without the two pipelined groups; wall and CPU time)
Prints JSON.  Medians over repeats; ours and raw alternate within each repeat.  CPU
time (all threads of the process) is reported beside wall time: on a loaded shared
machine the wall ratio measures the scheduler's share per thread as much as our code.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np


def bench_native(n_ep: int, repeats: int, pipeline: bool = True) -> dict:
    import jax
    import mujoco
    from mujoco import rollout

    from cio_jax import model
    from cio_jax.sensors.models import SensorParams
    from cio_jax.sim.core import SimConfig, to_flightlog
    from cio_jax.sim import NativeBackend
    from cio_jax.sim.scenarios import Scenario

    cfg = model.default()
    sc = Scenario("wall")
    settings = SimConfig()
    T = int(round(sc.duration / settings.sample_time))
    be = NativeBackend(cfg, sc, settings, chunk=n_ep)
    batch = sc.sample(0, n_ep, cfg)
    # compile the controller at the batch size this mode runs it at (without the pipeline: the
    # whole batch, with it: half; warming up only the pipelined size put the unpipelined
    # compile into its first timed repeat: a ratio of 0.50)
    be.run(batch.select(slice(0, 8)), 3, pipeline=pipeline)
    # ... and to_flightlog's jitted passes (truth, sensors) at this batch size and horizon,
    # on a dummy recording: otherwise the first timed run of every batch size includes
    # their compile (it did: 0.31 at 256 episodes in a 1-repeat run
    # against 0.78 for the next, compiled, run of the same size)
    from cio_jax.sim.core import SENSOR_DIM, Recording

    m = be.model
    q0 = np.zeros((n_ep, T, m.nq))
    q0[..., 3] = 1.0
    dummy = Recording((np.arange(T) + 1) * settings.sample_time, q0, np.zeros((n_ep, T, m.nv)),
                      np.zeros((n_ep, T, SENSOR_DIM)), np.full((n_ep, T, m.nu), 80.0))
    to_flightlog(dummy, batch, cfg, settings, SensorParams.default(), jax.random.PRNGKey(0), {})
    ours, raw, ours_cpu, raw_cpu = [], [], [], []
    steps = n_ep * T * settings.substeps
    for r in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        rec = be.run(batch, T, record_ctrl=True, pipeline=pipeline)
        log = to_flightlog(rec, batch, cfg, settings, SensorParams.default(), jax.random.PRNGKey(r), {})
        ours.append(time.perf_counter() - t0)
        ours_cpu.append(time.process_time() - c0)
        n_coll = int(np.any(log.truth.in_collision, axis=1).sum())
        models = be.pool.episode_models(batch)
        st0 = be.initial_state(batch)
        ctrl = be.last_ctrl
        datas = [mujoco.MjData(be.model) for _ in range(be.nthread)]
        t0, c0 = time.perf_counter(), time.process_time()
        rollout.rollout(models, datas, st0, ctrl, persistent_pool=True)
        raw.append(time.perf_counter() - t0)
        raw_cpu.append(time.process_time() - c0)
    t_o, t_r = float(np.median(ours)), float(np.median(raw))
    c_o, c_r = float(np.median(ours_cpu)), float(np.median(raw_cpu))
    return {"episodes": n_ep, "samples_per_episode": T, "physics_steps": steps, "threads": be.nthread,
            "episodes_with_collision": n_coll,
            "native_s": t_o, "native_episodes_per_s": n_ep / t_o, "native_steps_per_s": steps / t_o,
            "raw_rollout_s": t_r, "raw_rollout_steps_per_s": steps / t_r,
            "ratio_native_over_raw": t_r / t_o, "native_runs_s": ours, "raw_runs_s": raw,
            "pipeline": pipeline, "native_cpu_s": c_o, "raw_cpu_s": c_r,
            "cpu_ratio_native_over_raw": c_r / c_o,
            "ratio_per_repeat": [b / a for a, b in zip(ours, raw)],
            "load_average": os.getloadavg()}


def bench_mjx(n_ep: int, n_steps: int, repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from cio_jax import model
    from cio_jax.sim.mjx_backend import MjxBackend
    from cio_jax.sim.scenarios import Scenario

    cfg = model.default()
    sc = Scenario("wall")
    be = MjxBackend(cfg, sc)
    t0 = time.perf_counter()
    be.run(sc.sample(0, n_ep, cfg), n_steps)
    t_first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        b = sc.sample(r + 1, n_ep, cfg)
        t0 = time.perf_counter()
        be.run(b, n_steps)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    steps = n_ep * n_steps * be.settings.substeps
    return {"episodes": n_ep, "samples_per_episode": n_steps, "physics_steps": steps, "dtype": "float64",
            "compile_plus_first_run_s": t_first, "compile_s_estimate": t_first - t,
            "run_s": t, "episodes_per_s": n_ep / t, "steps_per_s": steps / t, "compiles": be.compiles,
            "device": str(jax.devices()[0])}


def bench_stream(n_ep: int) -> dict:
    """Run in a subprocess so that its peak RSS is its own."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "stream.h5")
        code = (
            "import time, json\n"
            "from cio_jax._heap import peak_rss_mb\n"
            "from cio_jax import model\n"
            "from cio_jax.sim.api import simulate_to_file\n"
            "from cio_jax.sim.scenarios import Scenario\n"
            "t=time.perf_counter()\n"
            f"s = simulate_to_file({out!r}, model.default(), Scenario('wall'), {n_ep}, chunk=256)\n"
            "s['wall_s']=time.perf_counter()-t\n"
            # the child's own peak (ru_maxrss would start at this parent's ~1.2 GB)
            "s['peak_rss_mb']=peak_rss_mb()\n"
            "print(json.dumps(s))\n")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        s = json.loads(r.stdout.strip().splitlines()[-1])
        s["file_mb"] = os.path.getsize(out) / 2**20
        return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--sizes", type=str, default=None,
                    help="comma-separated batch sizes for the ratio study (each with and without the pipeline)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mjx-episodes", type=int, default=64)
    ap.add_argument("--mjx-steps", type=int, default=100)
    ap.add_argument("--stream", type=int, default=10000)
    ap.add_argument("--skip-mjx", action="store_true")
    ap.add_argument("--skip-stream", action="store_true")
    a = ap.parse_args()
    res = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}}
    if a.sizes:
        res["ratio_study"] = []
        for n in (int(x) for x in a.sizes.split(",")):
            for pipe in (True, False):
                r = bench_native(n, a.repeats, pipeline=pipe)
                r = {k: v for k, v in r.items() if k not in ("native_runs_s", "raw_runs_s")}
                res["ratio_study"].append(r)
                print(json.dumps(r), file=sys.stderr, flush=True)
        print(json.dumps(res, indent=2))
        return
    res["native"] = bench_native(a.episodes, a.repeats)
    print(json.dumps(res["native"]), file=sys.stderr)
    if not a.skip_mjx:
        res["mjx"] = bench_mjx(a.mjx_episodes, a.mjx_steps, a.repeats)
        print(json.dumps(res["mjx"]), file=sys.stderr)
    if not a.skip_stream:
        res["stream"] = bench_stream(a.stream)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
