"""Where work units run: in this process, in local worker processes, or on a Dask
distributed cluster (``--scheduler tcp://HOST:8786``).

Every executor is given the unit function (``run_unit(spec, unit, episodes_dir) ->
result``: ``cio_jax.sweeps.units.run_unit``) and yields unit results as they finish; the driver writes them (the
store) and merges them in unit order, so results do not depend on the executor.
Local workers are started with the ``spawn`` method (JAX is not fork-safe) and run
single-threaded XLA, BLAS/OpenMP and MuJoCo (``SINGLE_THREAD_ENV`` and
``start_single_threaded_jax``: two workers on two cores do not fight for them); compiled
functions persist in a compilation cache
(``cio_jax._jaxcache``: ``CIO_JAX_CACHE``, default ``~/.cache/cio_jax/jax``), so a worker
process compiles the point-batch function only when no earlier process has.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Iterable, Iterator

from cio_jax.errors import CioError


class ExecutorError(CioError):
    """The executor cannot run (``field``: the option)."""


SINGLE_THREAD_ENV = {
    # one core per worker process: XLA's Eigen pool off, and the BLAS/OpenMP pools of
    # NumPy/SciPy at one thread.  Set before JAX initialises its CPU backend (the
    # worker's first JAX computation), so they take effect.  These flags alone do NOT
    # make XLA single-threaded (measured with jaxlib 0.10: 1.9 cores busy on a jitted
    # loop with them set): its CPU client sizes its intra-op thread pool from
    # the CPU affinity mask, which ``start_single_threaded_jax`` narrows while the
    # backend starts.
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false",
    "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
}

#: the environment variable that gives a local worker process its MuJoCo threads
SIM_THREADS_ENV = "CIO_SWEEP_SIM_THREADS"
_BACKEND_CPUS: dict[str, int | None] = {"cpus": None}   # what this process's XLA backend saw (worker_settings)


def start_single_threaded_jax() -> int | None:
    """Start JAX's CPU backend with one intra-op thread, and leave the process free to
    run on every core.  XLA sizes its thread pools from the CPU affinity mask at
    client creation (``tsl::port::MaxParallelism``), and no flag of jaxlib 0.10 sets
    it: so the mask is narrowed to one core while the backend starts and restored
    after (the worker is not pinned; MuJoCo's threads, started later, see every core).
    Returns the number of CPUs the backend saw (None where affinity is not
    supported: macOS, Windows).  Call it before anything else uses JAX: once the
    backend is up its pools are sized, and this changes nothing."""
    import jax

    if not hasattr(os, "sched_setaffinity"):
        jax.numpy.zeros(1).block_until_ready()
        return None
    full = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(full)})
        jax.numpy.zeros(1).block_until_ready()   # the CPU client is created here
        seen = len(os.sched_getaffinity(0))
    finally:
        # sched_setaffinity(0) is the calling thread's: the threads XLA started meanwhile
        # inherited the narrow mask and keep it unless each is given the full one back
        # (without this, every worker's XLA thread sat on the same core)
        for tid in _thread_ids():
            try:
                os.sched_setaffinity(tid, full)
            except OSError:   # a thread that ended meanwhile
                pass
    _BACKEND_CPUS["cpus"] = seen
    return seen


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def thread_affinities() -> list[list[int]]:
    """The CPU affinity of every thread of this process (Linux; tests)."""
    out = []
    for tid in _thread_ids():
        try:
            out.append(sorted(os.sched_getaffinity(tid)))
        except OSError:
            pass
    return out


def _init_worker(threads: int) -> None:
    for k, v in SINGLE_THREAD_ENV.items():
        os.environ[k] = (os.environ.get(k, "") + " " + v).strip() if k == "XLA_FLAGS" else v
    os.environ[SIM_THREADS_ENV] = str(threads)
    os.environ.setdefault("MUJOCO_GL", "disable")
    from cio_jax import _jaxcache

    _jaxcache.enable()
    start_single_threaded_jax()


def worker_settings() -> dict[str, Any]:
    """What a worker process runs with (tests): its thread settings and XLA's view of them."""
    import time

    import jax

    jax.numpy.zeros(1).block_until_ready()   # the CPU backend is up

    @jax.jit
    def busy(x):   # large enough for XLA to split over its intra-op threads, if it has several
        for _ in range(4):
            x = jax.numpy.tanh(x @ x.T[:, :256] * 1e-3) + x * 0.5
        return x

    x = jax.numpy.ones((2048, 256))
    busy(x).block_until_ready()
    t, c = time.perf_counter(), time.process_time()
    for _ in range(5):
        busy(x).block_until_ready()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"pid": os.getpid(), **{k: os.environ.get(k) for k in (*SINGLE_THREAD_ENV, SIM_THREADS_ENV)},
            "jax_cache_dir": jax.config.jax_compilation_cache_dir, "backend_cpus": _BACKEND_CPUS["cpus"],
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "thread_affinities": thread_affinities() if hasattr(os, "sched_getaffinity") else None,
            "busy_wall_s": wall, "busy_cpu_s": cpu}


def run_inline(run_unit: Callable, spec, units: Iterable, episodes_dir=None) -> Iterator[dict[str, Any]]:
    """Run the units one after the other in this process.

    Args:
        run_unit: ``run_unit(spec, unit, episodes_dir) -> result``.
        spec: the sweep spec.
        units: the units to run.
        episodes_dir: passed to ``run_unit``.

    Returns:
        An iterator of the unit results, in order.
    """
    # no compilation cache here: it is a process-wide JAX setting, and this is the
    # caller's process (a notebook, the test session); worker processes turn it on
    for u in units:
        yield run_unit(spec, u, episodes_dir)


def worker_pool(workers: int):
    """The local worker processes (spawned, single-threaded XLA/BLAS, MuJoCo on
    cpu_count // workers threads, the compilation cache on).

    Args:
        workers: worker processes.

    Returns:
        A ``concurrent.futures.ProcessPoolExecutor``.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, (os.cpu_count() or 1) // workers)
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(threads,))


def run_processes(run_unit: Callable, spec, units: list, workers: int, episodes_dir=None) -> Iterator[dict[str, Any]]:
    """Run the units in ``workers`` local worker processes (``worker_pool``).

    Args:
        run_unit: ``run_unit(spec, unit, episodes_dir) -> result`` (a module-level
            function: it is pickled by reference).
        spec: the sweep spec.
        units: the units to run.
        workers: worker processes.
        episodes_dir: passed to ``run_unit``.

    Returns:
        An iterator of the unit results, in order of completion.

    Raises:
        ExecutorError: a worker process ended abruptly.
    """
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    with worker_pool(workers) as ex:
        pending = set()
        it = iter(units)
        # keep at most 2 units per worker in flight: results stream back in order of completion
        for u in it:
            pending.add(ex.submit(run_unit, spec, u, episodes_dir))
            if len(pending) >= 2 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                try:
                    r = f.result()
                except BrokenProcessPool:
                    raise ExecutorError(
                        "a worker process ended abruptly (killed, out of memory, or: "
                        "run_sweep(workers>1) was called from a script without an "
                        "'if __name__ == \"__main__\":' guard -- worker processes are spawned and "
                        "import the script again); the units finished so far are kept: run again "
                        "with --resume (resume=True)", field="workers") from None
                yield r
                nxt = next(it, None)
                if nxt is not None:
                    pending.add(ex.submit(run_unit, spec, nxt, episodes_dir))


def _dask_task(run_unit, spec, unit, episodes_dir):
    os.environ.setdefault("MUJOCO_GL", "disable")
    # no compilation cache: a Dask worker may be the caller's own process (an in-process
    # LocalCluster), and the cache is a process-wide JAX setting
    return run_unit(spec, unit, episodes_dir)


def run_dask(run_unit: Callable, spec, units: list, scheduler, episodes_dir=None) -> Iterator[dict[str, Any]]:
    """Run the units on a Dask distributed cluster.

    Args:
        run_unit: ``run_unit(spec, unit, episodes_dir) -> result``.
        spec: the sweep spec.
        units: the units to run.
        scheduler: an address (``tcp://HOST:8786``) or a ``distributed.Client`` /
            ``LocalCluster``.
        episodes_dir: passed to ``run_unit``.

    Returns:
        An iterator of the unit results, in order of completion.

    Raises:
        ExecutorError: dask.distributed is missing, or the scheduler cannot be reached.
    """
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ExecutorError("needs dask.distributed (pip install 'cio_jax[dask]')", field="scheduler") from None
    own = False
    if isinstance(scheduler, str):
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise ExecutorError(f"{scheduler}: cannot connect ({e})", field="scheduler") from None
        own = True
    elif hasattr(scheduler, "submit"):
        client = scheduler
    else:
        client = Client(scheduler)
        own = True
    try:
        futs = [client.submit(_dask_task, run_unit, spec, u, episodes_dir, pure=False, key=f"cio-sweep-{u.id}-{spec.digest()}")
                for u in units]
        for f in as_completed(futs):
            yield f.result()
    finally:
        if own:
            client.close()
