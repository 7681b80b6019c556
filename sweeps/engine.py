"""The sweep driver: plan → work units (run by an executor, saved by the store) →
merged metrics with standard errors (docs/sweeps.md).

Cheap by construction: a work unit is (simulation group, chunk of episodes); it
simulates its episodes once (or reads them from ``episodes_dir``) and evaluates
*every* point of its group on them (``cio_jax.sweeps.units``).

Exact: episode i of every point is episode i of the stream ``spec.seed`` (scenario
sample and sensor-noise key depend on (seed, i) only: common random numbers across
points); a unit's result is a set of sums and counts per point, merged by summation
in unit order, so the table does not depend on the number of workers, the
scheduler, or interruptions (``--resume``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from cio_jax.sim import SimConfig
from cio_jax.sweeps import executors
from cio_jax.sweeps.executors import ExecutorError
from cio_jax.sweeps.plan import make_plan, sweep_vehicle
from cio_jax.sweeps.results import finalize, merge, write_results
from cio_jax.sweeps.spec import SweepSpec
from cio_jax.sweeps.store import Store, atomic_write_text
from cio_jax.sweeps.units import run_unit


def run_sweep(spec: SweepSpec, out, *, resume: bool = False, workers: int = 1, scheduler=None,
              episodes_dir=None, progress=None) -> dict[str, Any]:
    """Run (or resume) a sweep into ``out``; returns a summary with the table rows.

    ``workers``: 1 runs the units in this process, N > 1 in N local worker processes;
    ``scheduler``: a Dask scheduler address or client (then ``workers`` is ignored).
    ``progress(done, total, elapsed_s, eta_s)`` is called after every unit.

    Args:
        spec: the sweep spec (``load_spec``, ``spec_from_dict``).
        out: the output directory (new, or a sweep to resume).
        resume: continue the sweep in ``out`` (its finished units are kept).
        workers: local worker processes (1: in this process).
        scheduler: a Dask scheduler address or ``distributed.Client`` / ``LocalCluster``.
        episodes_dir: a directory to keep simulated episodes in and reuse them from.
        progress: ``progress(done, total, elapsed_s, eta_s)`` or None.

    Returns:
        A dict: ``name``, ``out``, ``csv``, ``json``, ``points``, ``episodes_per_point``,
        ``rows`` (the table) and ``timing``.

    Raises:
        ExecutorError: ``workers`` is not an integer >= 1, or the executor fails.
        StoreError: ``out`` cannot be used.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ExecutorError(f"expected an integer >= 1, got {workers!r}", field="workers")
    plan = make_plan(spec)
    store = Store(out, spec, plan.units, resume=resume)
    results, todo = [], []
    for u in plan.units:
        r = store.load(u.id) if resume else None
        if r is None:
            todo.append(u)
        else:
            results.append(r)
    total_units = len(plan.units)
    t0, start = time.perf_counter(), time.time()
    if scheduler is not None:
        it = executors.run_dask(run_unit, spec, todo, scheduler, episodes_dir)
        how = f"dask {scheduler if isinstance(scheduler, str) else type(scheduler).__name__}"
    elif workers > 1 and len(todo) > 1:
        it = executors.run_processes(run_unit, spec, todo, workers, episodes_dir)
        how = f"{workers} local worker processes"
    else:
        it = executors.run_inline(run_unit, spec, todo, episodes_dir)
        how = "in process"
    ran = 0
    if progress is not None:
        progress(len(results), total_units, 0.0, None)
    for r in it:
        store.save(r)
        results.append(r)
        ran += 1
        el = time.perf_counter() - t0
        if progress is not None:
            progress(len(results), total_units, el, el / ran * (len(todo) - ran))
    wall = time.perf_counter() - t0
    total = merge(plan, results)
    rows = finalize(spec, plan, total, SimConfig().sample_time, sweep_vehicle(spec))
    csv_path, json_path = write_results(store.root, spec, plan, rows)
    timing = {"wall_s": wall, "executor": how, "units_total": total_units, "units_run": ran,
              "units_resumed": total_units - len(todo),
              "sim_s": float(sum(r["sim_s"] for r in results if r["unit"]["id"] in {u.id for u in todo})),
              "estimators_s": float(sum(r["estimators_s"] for r in results
                                        if r["unit"]["id"] in {u.id for u in todo})),
              "worker_pids": sorted({int(r["pid"]) for r in results if r.get("pid") is not None}),
              # this run's units in the order they finished: when each began and ended
              # (seconds from the sweep's start, wall clock of the machine that ran it)
              "units": [{"id": r["unit"]["id"], "pid": r.get("pid"), "sim_s": r["sim_s"],
                         "estimators_s": r["estimators_s"],
                         "began_s": None if r.get("began") is None else r["began"] - start,
                         "ended_s": None if r.get("ended") is None else r["ended"] - start}
                        for r in results[len(results) - ran:]]}
    atomic_write_text(Path(store.root) / "timing.json", json.dumps(timing, indent=1) + "\n")
    return {"name": spec.name, "out": str(store.root), "csv": csv_path, "json": json_path, "points": len(rows),
            "episodes_per_point": spec.episodes, "rows": rows, "timing": timing}
