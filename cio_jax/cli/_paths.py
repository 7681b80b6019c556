"""``check_paths(args)``: no output of a command resolves to one of its inputs or to
another of its outputs (same path, symlink or hard link); ``cio_jax.cli.main`` runs it
for every subcommand, before the work."""

from __future__ import annotations

import os
from pathlib import Path

from cio_jax.cli._inputs import InputPath
from cio_jax.cli._outputs import OutputPath, PlotDir
from cio_jax.errors import CLIError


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
    symlinks included).  Run by ``cio_jax.cli.main`` for every subcommand.

    Args:
        args: the parsed arguments.

    Raises:
        CLIError: naming the two options.
    """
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
