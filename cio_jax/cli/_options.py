"""The one CLI contract: option kinds, path checks, the JSON printer, progress bars.

Every ``cio`` subcommand builds its options from this module, so that a value is
validated once, the same way, before any work starts (docs/cli.md).  The API below
is kept small and stable; other subcommands may rely on it.

Option types (argparse ``type=``; a bad value is a one-line usage error, exit 2)::

    positive_float      finite number > 0            ("nan", "inf", "-1" refused)
    nonneg_float        finite number >= 0
    finite_float        any finite number
    probability         finite number in [0, 1]
    seed                integer in [0, 2**32 - 1]
    count(lo=1, hi=None)      -> a type: integer in [lo, hi]
    positive_upto(hi, why)    -> a type: finite number in (0, hi]
    episodes            -> EpisodeSelection: "N", "A:B", "A:", ":B" or "i,j,k" (indices >= 0)
    input_file          -> InputPath (a str): an existing, readable regular file
    text_file           -> InputPath: as input_file, and valid UTF-8 text (TOML, CSV)
    name_or_file        -> str or InputPath: a built-in name, or a text file (.toml)
    output_file(*suffixes)    -> a type giving OutputPath (a str): not a directory, its
                           directory exists and is writable; suffix checked if given
    check_output(text, *suffixes, flag)   the same check for a path computed at run time
    plot_dir            -> PlotDir (a str): a directory (created later) whose parent is writable
    plot_target         -> PlotDir or OutputPath: a directory, or an image file .png/.pdf/.svg

Adders (same flag, same meaning, in every subcommand)::

    add_vehicle(p, help=None)   --vehicle FILE (alias --config), dest "vehicle"
    add_json(p), add_quiet(p), add_force(p)
    add_plot(p, help=None)      --plot DIR
    add_precision(p)            --float32 / --float64 (dest "precision"); apply_precision(args) -> dtype
    add_episodes(p, help=None)  --episodes SEL (selection of a log's episodes)

Checks run for every subcommand by ``cio_jax.cli.main`` after parsing::

    check_paths(args)   no output (OutputPath / PlotDir) resolves to an input (InputPath)
                        or to another output

Helpers::

    write_text_atomic(path, text, flag)      atomic text write, umask permissions, one-line errors
    print_json(obj)                  the one JSON printer (NaN/inf -> null, numpy -> lists)
    progress(total, desc, args, unit="ep")   context manager; .update(n); .set(n, **postfix): a bar on a
                                     terminal, a plain line every 10 s otherwise
    fmt_metric(v, spec, reason="undefined")  "n/a (reason)" when v is None or not finite
    check_less(flag_a, a, flag_b, b)         CLIError unless a < b (cross-option rules)
    check_budget(nbytes, what, args, flag)   refuse an allocation beyond RAM (unless --force)
    check_disk(path, nbytes, what)           refuse a write beyond the free disk space
    estimate_log_bytes(episodes, steps, rotors)   bytes of a full flight log in memory/on disk
    LIMITS                           the sane bounds (dict; docs/cli.md)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from cio_jax.errors import CLIError

# Sane bounds on requests (refused beyond, unless --force where the help says so).
LIMITS = {
    "memory_fraction": 0.5,     # of the currently available RAM, for one allocation estimate
    "rate_hz": 1e5,             # import --rate: no IMU log is sampled faster than 100 kHz
    "episodes": 10**7,          # episodes one command simulates
    "seed_max": 2**32 - 1,      # numpy SeedSequence / JAX PRNGKey take 32-bit seeds losslessly
}

PLOT_SUFFIXES = (".png", ".pdf", ".svg")
_IMAGE_LIKE = PLOT_SUFFIXES + (".jpg", ".jpeg", ".gif", ".tif", ".tiff", ".bmp", ".eps", ".ps", ".webp")


# --------------------------------------------------------------------------- parser

class CioArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are ONE line on stderr and exit 2."""

    def error(self, message):  # noqa: D401  (argparse API)
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _TypeError(argparse.ArgumentTypeError):
    pass


def _bad(expected: str, text) -> _TypeError:
    return _TypeError(f"expected {expected}, got {text!r}")


# --------------------------------------------------------------------------- numbers

def _float(text) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise _bad("a number", text) from None
    return v


def finite_float(text) -> float:
    v = _float(text)
    if not math.isfinite(v):
        raise _bad("a finite number", text)
    return v


def positive_float(text) -> float:
    v = _float(text)
    if not (math.isfinite(v) and v > 0):
        raise _bad("a finite number > 0", text)
    return v


def positive_upto(hi: float, why: str = ""):
    """An argparse type: a finite number in (0, hi] (a physical or numerical bound:
    a standard deviation that is squared, a speed, an angle)."""
    want = f"a finite number in (0, {hi:g}]" + (f" ({why})" if why else "")

    def parse(text) -> float:
        v = _float(text)
        if not (math.isfinite(v) and 0 < v <= hi):
            raise _bad(want, text)
        return v

    parse.__name__ = "positive_upto"
    return parse


def nonneg_float(text) -> float:
    v = _float(text)
    if not (math.isfinite(v) and v >= 0):
        raise _bad("a finite number >= 0", text)
    return v


def probability(text) -> float:
    v = _float(text)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise _bad("a probability in [0, 1]", text)
    return v


def _int(text, expected: str) -> int:
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        pass
    try:  # "1e3" is a fine way to write 1000; "2.5" is not an integer
        v = float(s)
    except ValueError:
        raise _bad(expected, text) from None
    if not (math.isfinite(v) and v == int(v)):
        raise _bad(expected, text)
    return int(v)


def seed(text) -> int:
    want = f"an integer seed in [0, {LIMITS['seed_max']}]"
    v = _int(text, want)
    if not 0 <= v <= LIMITS["seed_max"]:
        raise _bad(want, text)
    return v


def count(lo: int = 1, hi: int | None = None):
    """An argparse type: an integer in [lo, hi]."""
    want = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def parse(text) -> int:
        v = _int(text, want)
        if v < lo or (hi is not None and v > hi):
            raise _bad(want, text)
        return v

    parse.__name__ = "count"
    return parse


# --------------------------------------------------------------------------- episodes

class EpisodeSelection:
    """A selection of a log's episodes: ``N`` (episode N), ``A:B`` (A..B-1; either end
    may be left out), or ``i,j,k``.  Indices are >= 0 and count from the file's first
    episode.  ``resolve(n)`` checks it against a file of n episodes."""

    def __init__(self, text: str, start=None, stop=None, items=None):
        self.text, self.start, self.stop, self.items = text, start, stop, items

    def __repr__(self):
        return f"EpisodeSelection({self.text!r})"

    def __str__(self):
        return self.text

    def as_read_arg(self):
        """What ``cio_jax.io.read_log(path, episodes=...)`` takes (before the size is known)."""
        return slice(self.start, self.stop) if self.items is None else list(self.items)

    def resolve(self, n: int, flag: str = "--episodes"):
        """A slice or list of indices valid for a file of ``n`` episodes (CLIError otherwise)."""
        if self.items is not None:
            bad = [i for i in self.items if i >= n]
            if bad:
                raise CLIError(f"{flag}: episode {bad[0]} out of range (the file has {n} episode(s): 0..{n - 1})")
            return list(self.items)
        start = self.start or 0
        stop = n if self.stop is None else self.stop
        if start >= n:
            raise CLIError(f"{flag}: {self.text!r} starts at episode {start}; the file has {n} episode(s): 0..{n - 1}")
        return slice(start, min(stop, n))


def episodes(text) -> EpisodeSelection:
    want = "an episode selection N, A:B, A:, :B or i,j,k (indices >= 0)"
    s = str(text).strip()
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 2:
                raise ValueError
            a = int(parts[0]) if parts[0].strip() else None
            b = int(parts[1]) if parts[1].strip() else None
            if (a is not None and a < 0) or (b is not None and b < 0):
                raise ValueError
            if b is not None and b <= (a or 0):
                raise _TypeError(f"expected a non-empty range A:B with A < B, got {text!r}")
            return EpisodeSelection(s, start=a, stop=b)
        items = [int(x) for x in s.split(",")]
        if not items or any(i < 0 for i in items):
            raise ValueError
        return EpisodeSelection(s, items=tuple(items))
    except ValueError:
        raise _bad(want, text) from None


# --------------------------------------------------------------------------- paths

class InputPath(str):
    """A path the command reads (``check_paths`` keeps outputs off it)."""


class OutputPath(str):
    """A file the command writes (atomically: a hidden temporary beside it, then a rename)."""


class PlotDir(str):
    """A directory the command writes figures into (created when missing)."""


def _writable_dir(d: Path, text, what: str) -> None:
    if not d.exists():
        raise _TypeError(f"{text!r}: directory {str(d)!r} does not exist")
    if not d.is_dir():
        raise _TypeError(f"{text!r}: {str(d)!r} is not a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise _TypeError(f"{text!r}: permission denied: cannot write {what} in {str(d)!r}")


def input_file(text) -> InputPath:
    p = Path(text)
    if not p.exists():
        raise _TypeError(f"no such file {str(text)!r}")
    if p.is_dir():
        raise _TypeError(f"{str(text)!r} is a directory, expected a file")
    if not p.is_file():
        raise _TypeError(f"{str(text)!r} is not a regular file")
    if not os.access(p, os.R_OK):
        raise _TypeError(f"{str(text)!r}: permission denied")
    return InputPath(text)


def check_utf8(path, what: str = "file") -> None:
    """CLIError naming the file if it is not UTF-8 text (a BOM is fine)."""
    data = Path(path).read_bytes()
    if b"\x00" in data[:8192]:
        raise CLIError(f"{path}: a binary file, expected a UTF-8 text {what}")
    try:
        data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise CLIError(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} on line {line}); "
                       f"save the {what} as UTF-8") from None


def text_file(text) -> InputPath:
    p = input_file(text)
    try:
        check_utf8(p)
    except CLIError as e:
        raise _TypeError(str(e)) from None
    return p


def name_or_file(text):
    """A built-in name, or (when it exists or ends in .toml) a UTF-8 text file."""
    if Path(text).exists() or str(text).endswith(".toml"):
        return text_file(text)
    return str(text)


def vehicle_file(text) -> InputPath | str:
    """``--vehicle``: a UTF-8 TOML file, the word ``builtin`` (the Rollocopter), or the
    name of a shipped config (``cio_jax.model.config.BUILTIN``: rollocopter,
    crazyflie21, px4_450) when no file of that name exists."""
    if text == "builtin":
        return "builtin"
    from cio_jax.model.config import BUILTIN

    if text in BUILTIN and not Path(text).exists():
        return text
    return text_file(text)


def output_file(*suffixes: str):
    """An argparse type for a file the command writes.  ``suffixes`` (e.g. ".h5"):
    the accepted endings, if any."""

    def parse(text) -> OutputPath:
        if not str(text).strip():
            raise _TypeError("expected a file name, got ''")
        p = Path(text)
        if p.is_dir():
            raise _TypeError(f"{str(text)!r} is a directory, expected a file name")
        if p.exists() and not p.is_file():
            raise _TypeError(f"{str(text)!r} exists and is not a regular file")
        if suffixes and p.suffix.lower() not in suffixes:
            raise _TypeError(f"{str(text)!r}: expected a file name ending in {' or '.join(suffixes)}")
        _writable_dir(p.parent if str(p.parent) else Path("."), text, "the file")
        return OutputPath(text)

    parse.__name__ = "output file"
    return parse


def check_output(text, *suffixes: str, flag: str = "--out") -> OutputPath:
    """``output_file`` for a path computed at run time (a default): CLIError naming ``flag``."""
    try:
        return output_file(*suffixes)(text)
    except argparse.ArgumentTypeError as e:
        raise CLIError(f"{flag}: {e}") from None


def plot_dir(text) -> PlotDir:
    p = Path(text)
    if p.exists():
        if not p.is_dir():
            raise _TypeError(f"{str(text)!r} is a file, expected a directory for the figures")
        _writable_dir(p, text, "figures")
        return PlotDir(text)
    if p.suffix.lower() in _IMAGE_LIKE:
        raise _TypeError(f"{str(text)!r} looks like a file name; --plot takes a directory (figures are named inside it)")
    parent = p.parent if str(p.parent) else Path(".")
    while not parent.exists() and parent != parent.parent:   # a/b with no a: created with its parents
        parent = parent.parent
    _writable_dir(parent, text, "the figure directory")
    return PlotDir(text)


def plot_target(text):
    """A figure directory, or one figure file ending in .png, .pdf or .svg."""
    p = Path(text)
    suf = p.suffix.lower()
    if p.is_dir() or not suf:
        return plot_dir(text)
    if suf not in PLOT_SUFFIXES:
        raise _TypeError(f"{str(text)!r}: unsupported plot format {suf!r}; expected a directory or a file "
                         f"ending in {', '.join(PLOT_SUFFIXES)}")
    return output_file(*PLOT_SUFFIXES)(text)


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _flag_values(args):
    for key, v in vars(args).items():
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(x, (InputPath, OutputPath, PlotDir)):
                positional = key in ("log", "input", "csv", "inputs", "logs")
                yield (key.upper() if positional else "--" + key.replace("_", "-")), x


def check_paths(args) -> None:
    """No output may resolve to an input, nor two outputs to one path (hard links and
    symlinks included).  Run by ``cio_jax.cli.main`` for every subcommand."""
    vals = list(_flag_values(args))
    ins = [(f, Path(v)) for f, v in vals if isinstance(v, InputPath)]
    outs = [(f, Path(v)) for f, v in vals if isinstance(v, (OutputPath, PlotDir))]
    for fo, o in outs:
        for fi, i in ins:
            if _same(o, i):
                raise CLIError(f"{fo}: {str(o)!r} is the input {str(i)!r} ({fi}); writing it would destroy the "
                               "input; choose another output path")
    for k, (fa, a) in enumerate(outs):
        for fb, b in outs[k + 1:]:
            if _same(a, b):
                raise CLIError(f"{fb}: {str(b)!r} is also the output of {fa}; choose distinct output paths")


# --------------------------------------------------------------------------- adders

def add_vehicle(p, help: str | None = None) -> None:
    p.add_argument("--vehicle", "--config", dest="vehicle", type=vehicle_file, metavar="FILE", default=None,
                   help=help or "vehicle config TOML (default: the built-in Rollocopter); --config is an alias")


def add_json(p) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout (undefined values: null)")


def add_quiet(p) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar and no notes on stderr")


def add_force(p, what: str = "requests beyond the memory / size bounds (docs/cli.md)") -> None:
    p.add_argument("--force", action="store_true", help=f"allow {what}")


H5_SUFFIXES = (".h5", ".hdf5", ".hdf")


def add_plot(p, help: str | None = None) -> None:
    p.add_argument("--plot", type=plot_dir, metavar="DIR", default=None,
                   help=help or "write figures (PNG) into DIR (created if missing)")


def add_episodes(p, help: str | None = None) -> None:
    p.add_argument("--episodes", type=episodes, metavar="SEL", default=None,
                   help=help or "episodes of the log: N, A:B, A:, :B or i,j,k (default: all)")


PRECISIONS = ("float64", "float32")


def add_precision(p, default: str = "float64", what: str = "the JAX computation") -> None:
    """``--float32`` / ``--float64`` (dest ``precision``): the precision of ``what``
    (docs/cli.md lists the subcommands that have it and why the others do not)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--float32", dest="precision", action="store_const", const="float32",
                   help=f"run {what} in float32 (faster on GPUs, ~1e-6 relative rounding)"
                        + (" (default)" if default == "float32" else ""))
    g.add_argument("--float64", dest="precision", action="store_const", const="float64",
                   help=f"run {what} in float64" + (" (default)" if default == "float64" else ""))
    p.set_defaults(precision=default)


def apply_precision(args):
    """Set JAX's precision from ``args.precision`` (entry points own it; ``cio_jax.cli.main``
    restores the previous setting afterwards) and return the float dtype to compute in."""
    import warnings

    import jax
    import jax.numpy as jnp

    x64 = getattr(args, "precision", "float64") != "float32"
    jax.config.update("jax_enable_x64", x64)
    if not x64:  # library code that asks for float64 gets float32: that is the point of --float32
        warnings.filterwarnings("ignore", message="Explicitly requested dtype.*float64", category=UserWarning)
    return jnp.float64 if x64 else jnp.float32


# --------------------------------------------------------------------------- output

def to_jsonable(x, undefined: dict | None = None):
    """The package's one encoder (``cio_jax.pipeline.results.to_jsonable``)."""
    from cio_jax.jsonio import to_jsonable as _enc

    return _enc(x, undefined)


def print_json(obj, reasons: dict | None = None) -> None:
    """The one JSON printer (every subcommand's ``--json``): indent 2, numpy scalars and
    arrays as numbers and lists, NaN/inf as ``null``, explained under ``null_reasons``
    (``{path: reason}``; ``reasons`` maps a key to a better reason than "not a number")."""
    from cio_jax.jsonio import to_json

    sys.stdout.write(to_json(obj, indent=2, reasons=dict(reasons or {})))
    sys.stdout.write("\n")
    sys.stdout.flush()


def fmt_metric(v, spec: str = ".4g", reason: str = "undefined") -> str:
    """Format a metric; None or non-finite -> 'n/a (reason)'."""
    from cio_jax.jsonio import Undefined

    if isinstance(v, Undefined):
        return f"n/a ({v.reason})"
    if v is None or (isinstance(v, (float, np.floating)) and not math.isfinite(float(v))):
        return f"n/a ({reason})"
    return format(v, spec)


TS_OVER_TAU = (1e-5, 20.0)   # a first-order discrete filter with T_s/tau outside degenerates


def check_time_constant(flag: str, tau: float | None, ts: float, ts_what: str = "the sample time") -> None:
    """The one rule for filter time constants (``--tau``, ``--highpass``): T_s/tau in
    [1e-5, 20]; beyond, the discrete filter degenerates (all-pass or frozen)."""
    if tau is None:
        return
    lo, hi = TS_OVER_TAU
    r = ts / tau
    if not lo <= r <= hi:
        raise CLIError(f"{flag}: T_s/tau = {r:.3g} ({ts_what} {ts:g} s, tau {tau:g} s) is outside [{lo:g}, {hi:g}] "
                       "(the discrete filter degenerates)")


def check_less(flag_a: str, a, flag_b: str, b) -> None:
    if a is not None and b is not None and not a < b:
        raise CLIError(f"{flag_a}: expected less than {flag_b} = {b:g}, got {a:g}")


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


#: seconds between the plain progress lines when stderr is not a terminal
#: (``CIO_PROGRESS_INTERVAL`` overrides: tests use a short one)
PROGRESS_INTERVAL_S = 10.0


@contextlib.contextmanager
def progress(total: int, desc: str, args=None, unit: str = "ep", eta: str = "tqdm"):
    """The one progress report (every subcommand that can run longer than ~10 s): on a
    terminal a tqdm bar on stderr; otherwise (a script, a pipe, a log file) one plain
    line on stderr every ``PROGRESS_INTERVAL_S`` (10 s), e.g. "tune: 40/200 step, 31 s
    elapsed, loss -1.23", from a timer thread, so a long compile or a slow step is
    reported too; nothing when the command ends sooner.  Silenced by --quiet, --json
    (whose output a script reads, possibly with stderr merged) and ``CIO_PROGRESS=0``.
    Yields an object with ``update(n)``, ``set(n, desc=None, total=None, **postfix)`` and
    ``postfix_set(**postfix)``.  ``eta="tqdm"``: tqdm's own remaining-time estimate;
    ``eta="postfix"``: the caller knows better (e.g. resumed sweep units finish
    instantly) and passes ``ETA=...`` to ``set``."""
    import threading
    import time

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


def note(args, msg: str) -> None:
    """A one-line note on stderr (silenced by --quiet)."""
    if not getattr(args, "quiet", False):
        print(msg, file=sys.stderr)


def write_text_atomic(path, text: str, flag: str = "--out") -> None:
    """Write a text file atomically through ``cio_jax.files`` (hidden temporary beside
    it, then a rename; umask permissions); an OS error is a one-line CLIError naming the flag."""
    from cio_jax.files import WriteError
    from cio_jax.files import write_text_atomic as _write

    try:
        _write(path, text)
    except WriteError as e:
        raise CLIError(f"{flag}: {e}") from None


# --------------------------------------------------------------------------- budgets

from cio_jax.files import available_memory, human_bytes as _human  # noqa: E402  (re-exported)


def check_budget(nbytes: float, what: str, args=None, flag: str | None = None) -> None:
    """Refuse an allocation estimated at ``nbytes`` beyond half the available RAM
    (``--force`` overrides where the subcommand has it)."""
    cap = LIMITS["memory_fraction"] * available_memory()
    if nbytes > cap and not getattr(args, "force", False):
        hint = " (or --force)" if args is not None and hasattr(args, "force") else ""
        raise CLIError(f"{flag + ': ' if flag else ''}{what} needs about {_human(nbytes)} of memory, more than "
                       f"{_human(cap)} (half the available RAM); ask for less{hint}")


def check_disk(path, nbytes: float, what: str, flag: str = "--out") -> None:
    """Refuse a write estimated at ``nbytes`` beyond the free space of ``path``'s file system."""
    d = Path(path).parent if str(Path(path).parent) else Path(".")
    try:
        st = os.statvfs(d)
    except OSError:
        return
    free = st.f_bavail * st.f_frsize
    if nbytes > free:
        raise CLIError(f"{flag}: {what} would write about {_human(nbytes)}; {str(d)!r} has {_human(free)} free")


def estimate_log_bytes(n_episodes: int, n_steps: int, n_rotors: int = 8) -> int:
    """Bytes of a flight log with every schema field present (an upper bound)."""
    from cio_jax.io import ALL_FIELDS

    per_step = 0
    for f in ALL_FIELDS:
        inner = 1
        for s in f.shape[2:]:
            inner *= n_rotors if s == "R" else (int(s) if isinstance(s, int) or str(s).isdigit() else 1)
        per_step += inner * np.dtype(f.dtype).itemsize
    return int(n_episodes) * int(n_steps) * per_step


__all__ = [
    "CioArgumentParser", "EpisodeSelection", "InputPath", "OutputPath", "PlotDir", "LIMITS",
    "positive_float", "positive_upto", "nonneg_float", "finite_float", "probability", "seed", "count", "episodes",
    "input_file", "text_file", "name_or_file", "vehicle_file", "output_file", "check_output", "plot_dir", "plot_target", "check_utf8",
    "check_paths", "add_vehicle", "add_json", "add_quiet", "add_force", "add_plot", "add_episodes",
    "to_jsonable", "print_json", "add_precision", "apply_precision", "PRECISIONS", "write_text_atomic", "H5_SUFFIXES", "fmt_metric", "check_less", "check_time_constant", "TS_OVER_TAU", "progress", "note",
    "available_memory", "check_budget", "check_disk", "estimate_log_bytes",
]
