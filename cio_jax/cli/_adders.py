"""The shared flags: the same flag means the same thing in every subcommand.

    add_vehicle(p, help=None)   --vehicle FILE (alias --config), dest "vehicle"
    add_json(p), add_quiet(p), add_force(p)
    add_plot(p, help=None)      --plot DIR
    add_precision(p)            --float32 / --float64 (dest "precision"); apply_precision(args) -> dtype
    add_episodes(p, help=None)  --episodes SEL (selection of a log's episodes)
"""

from __future__ import annotations

import sys
import warnings

from cio_jax.cli._episodes import episodes
from cio_jax.cli._inputs import vehicle_file
from cio_jax.cli._outputs import plot_dir

PRECISIONS = ("float64", "float32")


def add_vehicle(p, help: str | None = None) -> None:
    """``--vehicle FILE`` (alias ``--config``; dest ``vehicle``): a TOML file or a built-in name."""
    p.add_argument("--vehicle", "--config", dest="vehicle", type=vehicle_file, metavar="FILE", default=None,
                   help=help or "vehicle config TOML (default: the built-in Rollocopter); --config is an alias")


def add_json(p) -> None:
    """``--json``: the result as JSON on stdout."""
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout (undefined values: null)")


def add_quiet(p) -> None:
    """``--quiet`` / ``-q``: no progress bar and no notes."""
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar and no notes on stderr")


def add_force(p, what: str = "requests beyond the memory / size bounds (docs/cli.md)") -> None:
    """``--force``: allow ``what`` (a request beyond the bounds)."""
    p.add_argument("--force", action="store_true", help=f"allow {what}")


def add_plot(p, help: str | None = None) -> None:
    """``--plot DIR``: a directory for the figures."""
    p.add_argument("--plot", type=plot_dir, metavar="DIR", default=None,
                   help=help or "write figures (PNG) into DIR (created if missing)")


def add_episodes(p, help: str | None = None) -> None:
    """``--episodes SEL``: a selection of the log's episodes."""
    p.add_argument("--episodes", type=episodes, metavar="SEL", default=None,
                   help=help or "episodes of the log: N, A:B, A:, :B or i,j,k (default: all)")


def add_precision(p, default: str = "float64", what: str = "the JAX computation") -> None:
    """``--float32`` / ``--float64`` (dest ``precision``).

    Args:
        p: the subcommand's parser.
        default: "float64" or "float32".
        what: what runs in that precision, for the help (docs/cli.md lists the
            subcommands that have the flags and why the others do not).
    """
    g = p.add_mutually_exclusive_group()
    g.add_argument("--float32", dest="precision", action="store_const", const="float32",
                   help=f"run {what} in float32 (faster on GPUs, ~1e-6 relative rounding)"
                        + (" (default)" if default == "float32" else ""))
    g.add_argument("--float64", dest="precision", action="store_const", const="float64",
                   help=f"run {what} in float64" + (" (default)" if default == "float64" else ""))
    p.set_defaults(precision=default)


def apply_precision(args):
    """Set JAX's precision from ``args.precision`` (entry points own it; ``cio_jax.cli.main``
    restores the previous setting afterwards).

    Args:
        args: the parsed arguments.

    Returns:
        The float dtype to compute in (``jnp.float64`` or ``jnp.float32``).
    """
    import jax   # lazy: argument parsing does not load JAX
    import jax.numpy as jnp

    x64 = getattr(args, "precision", "float64") != "float32"
    jax.config.update("jax_enable_x64", x64)
    if not x64:  # library code that asks for float64 gets float32: that is the point of --float32
        warnings.filterwarnings("ignore", message="Explicitly requested dtype.*float64", category=UserWarning)
    return jnp.float64 if x64 else jnp.float32


def x64_state():
    """JAX's float64 switch, if JAX is loaded (a subcommand's --float32 must not leak
    into the next in-process call: ``cio_jax.cli.main`` restores it).

    Returns:
        True or False, or None when JAX is not loaded.
    """
    jax = sys.modules.get("jax")
    return None if jax is None else bool(jax.config.jax_enable_x64)


def restore_x64(before) -> None:
    """Put JAX's float64 switch back to ``before`` (from ``x64_state``; None: leave it)."""
    jax = sys.modules.get("jax")
    if jax is not None and before is not None and bool(jax.config.jax_enable_x64) != before:
        jax.config.update("jax_enable_x64", before)
