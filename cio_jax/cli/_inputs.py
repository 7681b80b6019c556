"""Option kinds for the files a command reads: an existing, readable regular file
(``input_file``), UTF-8 text (``text_file``), a built-in name or a file
(``name_or_file``, ``vehicle_file``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from cio_jax.cli._names import BUILTIN
from cio_jax.cli._numbers import OptionTypeError
from cio_jax.errors import CLIError


class InputPath(str):
    """A path the command reads (``check_paths`` keeps outputs off it)."""


def input_file(text) -> InputPath:
    """An existing, readable regular file."""
    p = Path(text)
    if not p.exists():
        raise OptionTypeError(f"no such file {str(text)!r}")
    if p.is_dir():
        raise OptionTypeError(f"{str(text)!r} is a directory, expected a file")
    if not p.is_file():
        raise OptionTypeError(f"{str(text)!r} is not a regular file")
    if not os.access(p, os.R_OK):
        raise OptionTypeError(f"{str(text)!r}: permission denied")
    return InputPath(text)


def check_utf8(path, what: str = "file") -> None:
    """Refuse a file that is not UTF-8 text (a BOM is fine).

    Args:
        path: the file.
        what: what the file is ("TOML file"), for the message.

    Raises:
        CLIError: naming the file, and the first bad byte's line.
    """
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
    """As ``input_file``, and valid UTF-8 text (TOML, CSV)."""
    p = input_file(text)
    try:
        check_utf8(p)
    except CLIError as e:
        raise OptionTypeError(str(e)) from None
    return p


def name_or_file(text):
    """A built-in name, or (when it exists or ends in .toml) a UTF-8 text file."""
    if Path(text).exists() or str(text).endswith(".toml"):
        return text_file(text)
    return str(text)


def vehicle_file(text) -> InputPath | str:
    """``--vehicle``: a UTF-8 TOML file, the word ``builtin`` (the Rollocopter), or the
    name of a shipped config (``cio_jax.model.BUILTIN``: rollocopter, crazyflie21,
    px4_450) when no file of that name exists."""
    if text == "builtin":
        return "builtin"
    if text in BUILTIN and not Path(text).exists():
        return text
    return text_file(text)


def json_object(path) -> dict:
    """The JSON object in ``path``, or {} (the loaders name what is wrong with the file)."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}
