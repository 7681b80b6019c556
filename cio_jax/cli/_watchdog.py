"""The SIGTERM watchdog of a ``cio`` program run: a main thread stuck in a long native
call (an XLA compile) cannot run the Python handler, so a helper thread cleans up,
prints the one line and exits for it (``cio_jax.cli._signals`` installs it)."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

from cio_jax.files import remove_live_temporaries

#: seconds the main thread gets to act on SIGTERM before the watchdog exits for it
SIGTERM_GRACE_S = 10.0
#: set once the main thread is handling SIGINT / SIGTERM (the watchdog then leaves it alone)
TERM_HANDLED = threading.Event()


def sigterm_watchdog() -> None:
    """Start the watchdog (program runs only).

    A Python signal handler (``Terminated`` in the main thread, so every cleanup runs)
    runs only when the main thread returns to the interpreter; inside a long native call
    (an XLA compile under load: minutes) it waits.  The C-level handler also writes the
    signal number to a wakeup pipe (``signal.set_wakeup_fd``, whichever thread -- a BLAS
    or XLA pool thread -- took the signal); a helper thread reads it, and if the main
    thread has not handled the signal after ``SIGTERM_GRACE_S``, removes every live
    temporary (``cio_jax.files``; an existing output was never touched), prints the one
    line and exits 143 (SIGINT the same way: 130).
    """
    try:
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (OSError, ValueError, AttributeError):
        return

    def waiter():
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            if signal.SIGTERM in data or signal.SIGINT in data:
                sig = signal.SIGTERM if signal.SIGTERM in data else signal.SIGINT
                break
        t0 = time.monotonic()
        while time.monotonic() - t0 < SIGTERM_GRACE_S:
            if TERM_HANDLED.wait(0.2):
                return  # the main thread is cleaning up and will exit 143 itself
        remove_live_temporaries()
        cmd = sys.argv[1] if len(sys.argv) > 1 and not sys.argv[1].startswith("-") else ""
        try:
            what = "terminated (SIGTERM)" if sig == signal.SIGTERM else "interrupted (SIGINT)"
            sys.stderr.write(f"cio{' ' + cmd if cmd else ''}: {what}; no partial output was left\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os._exit(143 if sig == signal.SIGTERM else 130)

    threading.Thread(target=waiter, name="cio-sigterm", daemon=True).start()
