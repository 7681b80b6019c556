"""SIGINT and SIGTERM in the ``cio`` process: every cleanup runs, one line, exit 130 / 143.

SIGTERM raises ``Terminated`` in the main thread (as SIGINT raises KeyboardInterrupt),
so every ``with`` block and ``finally`` runs and temporaries are removed.  A watchdog
thread covers a main thread stuck in a long native call (``sigterm_watchdog``), and a
signal whose exception lands in a callback that Python ignores is delivered again
(``Signals``).
"""

from __future__ import annotations

import _thread
import os
import signal
import sys
import threading
import time

from cio_jax.cli._watchdog import SIGTERM_GRACE_S, TERM_HANDLED, sigterm_watchdog

__all__ = ["SIGTERM_GRACE_S", "TERM_HANDLED", "Terminated", "Signals", "signal_exit", "sigterm_watchdog"]


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM (like KeyboardInterrupt for SIGINT), so that
    every ``with`` block and ``finally`` runs and temporaries are removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


class Signals:
    """The process's signal handling for one ``main`` call: ``install()`` then ``restore()``.

    In the main thread: SIGTERM raises ``Terminated``, SIGXFSZ (over a file-size limit)
    is ignored, so the write fails with EFBIG (an error) instead of a core dump; the
    watchdog runs for a program run (``argv`` None).  In every thread: a ``Terminated``
    or KeyboardInterrupt raised inside a callback whose exceptions Python ignores (a gc
    callback of XLA) prints no "Exception ignored" traceback and is delivered again.
    """

    def __init__(self, argv):
        self.argv = argv
        self.in_main = threading.current_thread() is threading.main_thread()
        self.old_term = self.old_xfsz = None
        self.old_unraisable = sys.unraisablehook

    def install(self) -> None:
        """Install the handlers (first in ``main``: a SIGTERM while the subcommands import is one line too)."""
        if self.in_main:
            self.old_term = signal.signal(signal.SIGTERM, _on_sigterm)
            if self.argv is None:
                sigterm_watchdog()
            if hasattr(signal, "SIGXFSZ"):
                self.old_xfsz = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        self.old_unraisable = sys.unraisablehook
        sys.unraisablehook = self._unraisable

    def _unraisable(self, u):
        if isinstance(u.exc_value, (Terminated, KeyboardInterrupt)):
            sig = signal.SIGTERM if isinstance(u.exc_value, Terminated) else signal.SIGINT

            started = threading.Event()

            def again():  # from another thread, once this hook and the callback have returned:
                started.wait(1.0)  # the main thread raises it at its next bytecode (never inside
                time.sleep(0.05)   # this hook, which would print "Exception ignored")
                _thread.interrupt_main(sig)

            threading.Thread(target=again, daemon=True).start()
            started.set()
            return
        self.old_unraisable(u)

    def restore(self) -> None:
        """Put back the handlers found by ``install``."""
        sys.unraisablehook = self.old_unraisable
        if self.in_main:
            signal.signal(signal.SIGTERM, self.old_term if self.old_term is not None else signal.SIG_DFL)
            if self.old_xfsz is not None:
                signal.signal(signal.SIGXFSZ, self.old_xfsz)


def signal_exit(code: int, argv) -> int:
    """The exit after a signal, once every cleanup has run (temporaries removed).

    Run as a program (``argv`` None), end the process now: native libraries interrupted
    mid-call (MuJoCo's thread pool, XLA) can crash the interpreter's teardown, which
    would turn 143 into a segfault.

    Args:
        code: 130 (SIGINT) or 143 (SIGTERM).
        argv: ``main``'s argv (None for a program run).

    Returns:
        ``code``, when called in-process (tests).
    """
    if argv is not None:
        return code
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
