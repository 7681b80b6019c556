"""The one progress report of every subcommand that can run longer than ~10 s."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

#: seconds between the plain progress lines when stderr is not a terminal
#: (``CIO_PROGRESS_INTERVAL`` overrides: tests use a short one)
PROGRESS_INTERVAL_S = 10.0


class _Bar:
    """What ``progress`` yields: a tqdm bar on a terminal, plain lines otherwise (or
    nothing); it remembers the count, total, description and postfix for the lines."""

    def __init__(self, bar, total: int = 0, desc: str = "", unit: str = ""):
        self._bar = bar
        self.n, self.total, self.desc, self.unit = 0, total, desc, unit
        self.postfix: dict = {}

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)

    def set(self, n: int, desc: str | None = None, total: int | None = None, **postfix) -> None:
        self.n = n
        if desc:
            self.desc = desc
        if total is not None:
            self.total = total
        if postfix:
            self.postfix = dict(postfix)
        if self._bar is not None:
            if desc:
                self._bar.set_description(desc)
            if total is not None and total != self._bar.total:
                self._bar.total = total
            self._bar.n = n
            if postfix:
                self._bar.set_postfix(**postfix)
            self._bar.refresh()

    def postfix_set(self, **postfix) -> None:
        """Replace the postfix (e.g. tune's losses) without moving the count."""
        self.postfix = dict(postfix)
        if self._bar is not None:
            self._bar.set_postfix(**postfix)

    def line(self, elapsed: float) -> str:
        count = f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        return f"{self.desc}: {count.strip()}, {elapsed:.0f} s elapsed{extra}"


@contextlib.contextmanager
def progress(total: int, desc: str, args=None, unit: str = "ep", eta: str = "tqdm"):
    """The one progress report: on a terminal a tqdm bar on stderr; otherwise (a script,
    a pipe, a log file) one plain line on stderr every ``PROGRESS_INTERVAL_S`` (10 s),
    e.g. "tune: 40/200 step, 31 s elapsed, loss -1.23", from a timer thread, so a long
    compile or a slow step is reported too; nothing when the command ends sooner.
    Silenced by --quiet, --json (whose output a script reads, possibly with stderr
    merged) and ``CIO_PROGRESS=0``.

    Args:
        total: the count at the end (0: unknown).
        desc: the description ("tune").
        args: the parsed arguments (their ``quiet`` and ``json``).
        unit: the unit of the count.
        eta: "tqdm" (tqdm's own remaining-time estimate) or "postfix" (the caller
            knows better, e.g. resumed sweep units finish instantly, and passes
            ``ETA=...`` to ``set``).

    Returns:
        A context manager yielding an object with ``update(n)``,
        ``set(n, desc=None, total=None, **postfix)`` and ``postfix_set(**postfix)``.
    """
    quiet = bool(getattr(args, "quiet", False)) or bool(getattr(args, "json", False))
    enabled = not quiet and os.environ.get("CIO_PROGRESS", "1") != "0"
    tty = sys.stderr.isatty()
    bar = None
    if enabled and tty:
        from tqdm import tqdm

        fmt = None
        if eta == "postfix":
            fmt = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} " + unit + " [{elapsed} elapsed{postfix}]"
        bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, bar_format=fmt)
    state = _Bar(bar, total, desc, unit)
    stop = threading.Event()
    thread = None
    if enabled and not tty:
        try:
            interval = float(os.environ.get("CIO_PROGRESS_INTERVAL", PROGRESS_INTERVAL_S))
        except ValueError:
            interval = PROGRESS_INTERVAL_S
        interval = interval if interval > 0 else PROGRESS_INTERVAL_S
        t0 = time.monotonic()
        err = sys.stderr

        def beat():
            while not stop.wait(interval):
                try:
                    print(state.line(time.monotonic() - t0), file=err, flush=True)
                except (OSError, ValueError):   # stderr closed: stop reporting, never fail the command
                    return

        thread = threading.Thread(target=beat, name="cio-progress", daemon=True)
        thread.start()
    try:
        yield state
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=1.0)
        if bar is not None:
            bar.close()
