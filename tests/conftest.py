"""Strict test environment: float64 and no implicit rank promotion.

Set here, never at library import time.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
os.environ.setdefault("MUJOCO_GL", "disable")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import gc  # noqa: E402
import signal  # noqa: E402

import pytest  # noqa: E402

# A suite started as a background job of a non-interactive shell (`( cmd & )`, some CI
# runners) inherits SIGINT *ignored*, and so does every process it starts: the CLI's
# SIGINT tests would then time out or see a run complete, because Python leaves an
# ignored SIGINT ignored.  The signal tests are about what the CLI does when SIGINT
# arrives, so the suite restores the default disposition (inherited by the CLI
# subprocesses it spawns: Python then installs its KeyboardInterrupt handler).
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Every compiled XLA executable keeps its machine code in memory mappings of its own,
# and JAX keeps every executable it compiled (eager operations included) while its
# caches hold it.  One process running the whole suite accumulated about 60 000
# mappings, Linux's default limit is 65 530 (vm.max_map_count), and the next large
# compilation then failed inside LLVM ("Cannot allocate memory") and crashed the
# interpreter.  The suite therefore drops JAX's caches after every test module
# (module-scoped fixtures are torn down by then) and reports the peak number of
# mappings it saw.
_MAPS = {"peak": 0, "where": ""}


def _n_maps() -> int:
    try:
        with open(f"/proc/{os.getpid()}/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:   # not Linux
        return 0


@pytest.fixture(scope="module", autouse=True)
def _drop_compiled_executables(request):
    yield
    n = _n_maps()
    if n > _MAPS["peak"]:
        _MAPS.update(peak=n, where=request.module.__name__)
    jax.clear_caches()
    gc.collect()


#: test files that take minutes, started first so that two xdist workers
#: (``-n 2 --dist loadfile``, the README's command) finish together
SLOW_FIRST = ("test_tuning.py", "test_ekf_rigid.py", "test_sweep.py", "test_navigation_loop.py", "test_sim.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: file order kept


def pytest_sessionfinish(session):
    if hasattr(session.config, "workeroutput"):   # an xdist worker: hand the figure to the controller
        session.config.workeroutput["cio_peak_maps"] = (_MAPS["peak"], _MAPS["where"])


@pytest.hookimpl(optionalhook=True)   # xdist's hook
def pytest_testnodedown(node, error):
    peak, where = getattr(node, "workeroutput", {}).get("cio_peak_maps", (0, ""))
    if peak > _MAPS["peak"]:
        _MAPS.update(peak=peak, where=where)


def pytest_terminal_summary(terminalreporter):
    if _MAPS["peak"]:
        terminalreporter.write_line(f"peak memory mappings in one test process: {_MAPS['peak']} (after {_MAPS['where']}; "
                                    "Linux's default limit is 65530)")
