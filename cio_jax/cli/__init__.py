"""The ``cio`` command line.  Each subcommand lives in its own module here and
exposes ``register(subparsers)``, which adds its parser and sets ``func``.

Entry points own the global JAX settings (precision, platform): nothing is set at
import time of the library.

The contract every subcommand keeps (docs/cli.md): options are validated before any
work (``cio_jax.cli._options``); a user error is one line on stderr and exit 2;
SIGINT / SIGTERM remove any temporary, keep an existing output intact, print one
line and exit 130 / 143; an OS error during a write (disk full, permission) is one
line and exit 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import traceback

# Subcommand modules, in the order ``cio --help`` lists them (the data flow).
SUBCOMMANDS = (
    "vehicle",
    "simulate",
    "demo",
    "detect",
    "evaluate",
    "noise",
    "tune",
    "encoder",
    "import_",
    "sysid",
    "sweep",
    "navigate",
    "budget",
)


from cio_jax.errors import CioError, CLIError  # noqa: F401,E402  (re-exported for subcommands)
from cio_jax.cli._options import CioArgumentParser, check_paths  # noqa: E402


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM (like KeyboardInterrupt for SIGINT), so that
    every ``with`` block and ``finally`` runs and temporaries are removed."""


def _broken(name: str, err: BaseException):
    msg = f"subcommand {name.rstrip('_')!r} is unavailable: its module failed to import ({type(err).__name__}: {err})"

    def register(sub):
        p = sub.add_parser(name.rstrip("_"), help=f"(unavailable: {type(err).__name__}: {err})", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)

        def run(args):
            raise CLIError(msg)

        p.set_defaults(func=run)

    return register


def build_parser() -> argparse.ArgumentParser:
    parser = CioArgumentParser(
        prog="cio",
        description="Contact Inertial Odometry for the Rollocopter: simulate, estimate, evaluate, identify. "
                    "Command-line contract: docs/cli.md.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CioArgumentParser)
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"cio_jax.cli.{name}")
            register = mod.register
        except Exception as e:  # a broken subcommand is an error when used, never silently dropped
            register = _broken(name, e)
        register(sub)
    return parser


def _on_sigterm(signum, frame):
    raise Terminated()


#: seconds the main thread gets to act on SIGTERM before the watchdog exits for it
SIGTERM_GRACE_S = 10.0
_TERM_HANDLED = __import__("threading").Event()


def _sigterm_watchdog() -> None:
    """Program runs only.  A Python signal handler (``_on_sigterm``: ``Terminated`` in the
    main thread, so every cleanup runs) runs only when the main thread returns to the
    interpreter; inside a long native call (an XLA compile under load: minutes) it
    waits.  The C-level handler also writes the signal number to a wakeup pipe
    (``signal.set_wakeup_fd``, whichever thread -- a BLAS or XLA pool thread -- took the
    signal); a helper thread reads it, and if the main thread has not handled the signal
    after ``SIGTERM_GRACE_S``, removes every live temporary (``cio_jax.files``; an
    existing output was never touched), prints the one line and exits 143 (SIGINT the
    same way: 130)."""
    import threading
    import time

    from cio_jax.files import remove_live_temporaries  # now: the main thread may hold the import lock later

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
            if _TERM_HANDLED.wait(0.2):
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


def _one_line(e: BaseException) -> str:
    s = str(e).strip() or type(e).__name__
    return " ".join(s.split("\n")[0].split()) if "\n" in s else s


def _os_error(e: OSError) -> str:
    import errno

    what = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left on the device"
    elif e.errno == errno.EFBIG:
        what = "file too large for the file system or the process's file-size limit"
    name = e.filename if e.filename is not None else ""
    return f"{name}: {what}" if name else what


def main(argv: list[str] | None = None) -> int:
    in_main = _in_main_thread()
    old_term = old_xfsz = None
    if in_main:  # first: a SIGTERM while the subcommands import is one line too
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
        if argv is None:
            _sigterm_watchdog()
        if hasattr(signal, "SIGXFSZ"):  # over a file-size limit: EFBIG (an error), not a core dump
            old_xfsz = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    old_unraisable = sys.unraisablehook

    def unraisable(u):
        # the signal's exception raised inside a callback whose exceptions Python ignores
        # (a gc callback of XLA): no "Exception ignored" traceback; deliver it again, so
        # the main thread raises it at its next bytecode
        if isinstance(u.exc_value, (Terminated, KeyboardInterrupt)):
            import _thread
            import threading
            import time

            sig = signal.SIGTERM if isinstance(u.exc_value, Terminated) else signal.SIGINT

            def again():  # from another thread, once the callback has returned
                time.sleep(0.05)
                _thread.interrupt_main(sig)

            threading.Thread(target=again, daemon=True).start()
            return
        old_unraisable(u)

    sys.unraisablehook = unraisable

    def restore_signals():
        sys.unraisablehook = old_unraisable
        if in_main:
            signal.signal(signal.SIGTERM, old_term if old_term is not None else signal.SIG_DFL)
            if old_xfsz is not None:
                signal.signal(signal.SIGXFSZ, old_xfsz)

    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while the subcommands import: nothing started yet
        _TERM_HANDLED.set()
        restore_signals()
        print("cio: interrupted (SIGINT)", file=sys.stderr)
        return _signal_exit(130, argv)
    except Terminated:
        _TERM_HANDLED.set()
        restore_signals()
        print("cio: terminated (SIGTERM)", file=sys.stderr)
        return _signal_exit(143, argv)
    except SystemExit as e:  # usage errors return 2 (one line already printed); --help still exits
        restore_signals()
        if e.code in (0, None):
            raise
        return int(e.code) if isinstance(e.code, int) else 2
    prog = f"cio {args.command}"
    import warnings

    old_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {_one_line(message)}", file=sys.stderr)

    warnings.showwarning = show
    x64_before = _x64_state()
    filters_before = warnings.filters[:]
    try:
        if argv is None:   # the `cio` process itself: compiled functions persist across runs (cio_jax._jaxcache)
            from cio_jax import _jaxcache

            _jaxcache.enable()
        check_paths(args)
        rc = args.func(args)
    except CioError as e:
        from cio_jax.cli._fields import error_text

        print(f"{prog}: error: {_one_line(CioError(error_text(e, prog.split()[-1])))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _TERM_HANDLED.set()
        print(f"{prog}: interrupted (SIGINT); no partial output was left", file=sys.stderr)
        return _signal_exit(130, argv)
    except Terminated:
        _TERM_HANDLED.set()
        print(f"{prog}: terminated (SIGTERM); no partial output was left", file=sys.stderr)
        return _signal_exit(143, argv)
    except MemoryError:
        print(f"{prog}: error: out of memory; ask for less (docs/cli.md, 'Bounds')", file=sys.stderr)
        return 2
    except OverflowError as e:  # a value so large that the arithmetic on it overflows (e.g. a std of 1e300)
        print(f"{prog}: error: numerical overflow ({_one_line(e)}): an option or input value is too large",
              file=sys.stderr)
        return 2
    except UnicodeDecodeError as e:
        print(f"{prog}: error: an input is not UTF-8 text ({e.reason} at byte {e.start})", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `cio ... | head`: the reader left; not an error to report
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except OSError as e:
        print(f"{prog}: error: {_os_error(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug: one line by default, the traceback with CIO_TRACEBACK=1
        if os.environ.get("CIO_TRACEBACK"):
            raise
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno}" if tb else ""
        print(f"{prog}: internal error: {type(e).__name__}: {_one_line(e)}{where} "
              "(a bug; please report it; CIO_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = old_show
        _restore_x64(x64_before)
        warnings.filters[:] = filters_before
        restore_signals()
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
    return int(rc or 0)


def _signal_exit(code: int, argv) -> int:
    """After a signal, every cleanup has run (temporaries removed).  Run as a program
    (``argv`` None), end the process now: native libraries interrupted mid-call (MuJoCo's
    thread pool, XLA) can crash the interpreter's teardown, which would turn 143 into
    a segfault.  Called in-process (tests), return the code."""
    if argv is not None:
        return code
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def _x64_state():
    """JAX's float64 switch, if JAX is loaded (a subcommand's --float32 must not leak
    into the next in-process call)."""
    jax = sys.modules.get("jax")
    return None if jax is None else bool(jax.config.jax_enable_x64)


def _restore_x64(before) -> None:
    jax = sys.modules.get("jax")
    if jax is not None and before is not None and bool(jax.config.jax_enable_x64) != before:
        jax.config.update("jax_enable_x64", before)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
