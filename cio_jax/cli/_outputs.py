"""Option kinds for what a command writes, and the check that no output is an input.

    output_file(*suffixes)   -> a type giving OutputPath (a str): not a directory, its
                                directory exists and is writable; suffix checked if given
    check_output(text, *suffixes, flag)   the same check for a path computed at run time
    plot_dir                 -> PlotDir (a str): a directory (created later) whose parent is writable
    plot_target              -> PlotDir or OutputPath: a directory, or an image file .png/.pdf/.svg
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cio_jax.cli._numbers import OptionTypeError
from cio_jax.errors import CLIError

PLOT_SUFFIXES = (".png", ".pdf", ".svg")
H5_SUFFIXES = (".h5", ".hdf5", ".hdf")
_IMAGE_LIKE = PLOT_SUFFIXES + (".jpg", ".jpeg", ".gif", ".tif", ".tiff", ".bmp", ".eps", ".ps", ".webp")


class OutputPath(str):
    """A file the command writes (atomically: a hidden temporary beside it, then a rename)."""


class PlotDir(str):
    """A directory the command writes figures into (created when missing)."""


def _writable_dir(d: Path, text, what: str) -> None:
    if not d.exists():
        raise OptionTypeError(f"{text!r}: directory {str(d)!r} does not exist")
    if not d.is_dir():
        raise OptionTypeError(f"{text!r}: {str(d)!r} is not a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise OptionTypeError(f"{text!r}: permission denied: cannot write {what} in {str(d)!r}")


def output_file(*suffixes: str):
    """An option kind for a file the command writes.

    Args:
        *suffixes: the accepted endings (e.g. ".h5"), if any.

    Returns:
        The argparse type, giving an ``OutputPath``.
    """

    def parse(text) -> OutputPath:
        if not str(text).strip():
            raise OptionTypeError("expected a file name, got ''")
        p = Path(text)
        if p.is_dir():
            raise OptionTypeError(f"{str(text)!r} is a directory, expected a file name")
        if p.exists() and not p.is_file():
            raise OptionTypeError(f"{str(text)!r} exists and is not a regular file")
        if suffixes and p.suffix.lower() not in suffixes:
            raise OptionTypeError(f"{str(text)!r}: expected a file name ending in {' or '.join(suffixes)}")
        _writable_dir(p.parent if str(p.parent) else Path("."), text, "the file")
        return OutputPath(text)

    parse.__name__ = "output file"
    return parse


def check_output(text, *suffixes: str, flag: str = "--out") -> OutputPath:
    """``output_file``'s check for a path computed at run time (a default).

    Args:
        text: the path.
        *suffixes: the accepted endings, if any.
        flag: the option named in the error.

    Returns:
        The path as an ``OutputPath``.

    Raises:
        CLIError: the path cannot be written.
    """
    try:
        return output_file(*suffixes)(text)
    except argparse.ArgumentTypeError as e:
        raise CLIError(f"{flag}: {e}") from None


def plot_dir(text) -> PlotDir:
    """A directory for the figures (created later, with its parents) whose parent is writable."""
    p = Path(text)
    if p.exists():
        if not p.is_dir():
            raise OptionTypeError(f"{str(text)!r} is a file, expected a directory for the figures")
        _writable_dir(p, text, "figures")
        return PlotDir(text)
    if p.suffix.lower() in _IMAGE_LIKE:
        raise OptionTypeError(f"{str(text)!r} looks like a file name; --plot takes a directory (figures are named inside it)")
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
        raise OptionTypeError(f"{str(text)!r}: unsupported plot format {suf!r}; expected a directory or a file "
                              f"ending in {', '.join(PLOT_SUFFIXES)}")
    return output_file(*PLOT_SUFFIXES)(text)
