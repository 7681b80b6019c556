"""What kind of file is this?  One clear error when a log is given to the wrong importer.

``sniff(path)`` reads the first bytes and returns one of ``"ulog"`` (PX4 ULog magic
``ULog\\x01\\x12\\x35``), ``"blackbox"`` (Betaflight/Cleanflight/INAV: a text header
starting ``H Product:Blackbox``), ``"rosbag1"`` (``#ROSBAG V2.0``), ``"rosbag2"`` (a
directory with ``metadata.yaml`` or an ``.mcap``/``.db3`` file), ``"hdf5"`` (the HDF5
signature), ``"text"`` (decodes as UTF-8: CSV candidates), ``"binary"`` or ``"empty"``.
``expect(path, importer)`` raises ``LogImportError`` naming the file, what it looks
like, what the importer expected and the command to use.  ``open_source`` is the
opening every importer shares: the mapping parsed, the source found and sniffed.
"""

from __future__ import annotations

from pathlib import Path

from cio_jax.errors import LogImportError
from cio_jax.io._mapping import ImportMapping, builtin_mapping, load_mapping

KIND_NAMES = {
    "ulog": "a PX4 ULog file", "blackbox": "a Betaflight/Cleanflight blackbox log", "rosbag1": "a ROS 1 bag",
    "rosbag2": "a ROS 2 bag", "hdf5": "an HDF5 file", "text": "a text file", "binary": "a binary file",
    "empty": "an empty file", "directory": "a directory",
}
# importer -> (accepted kinds, what it expects)
ACCEPTS = {
    "csv": (("text",), "a CSV text file with a header row"),
    "ulog": (("ulog",), "a PX4 ULog file (.ulg)"),
    "rosbag": (("rosbag1", "rosbag2"), "a ROS 1 .bag or a ROS 2 bag directory / .mcap / .db3"),
    "blackbox": (("blackbox",), "a Betaflight/Cleanflight blackbox log (.BBL/.BFL)"),
}
# kind -> the importer that reads it
IMPORTER = {"ulog": "cio import ulog", "blackbox": "cio import blackbox", "rosbag1": "cio import rosbag",
            "rosbag2": "cio import rosbag", "text": "cio import csv"}
# kind -> what to run instead, in ``expect``'s error
COMMAND = {**IMPORTER, "text": "cio import csv` if it is a CSV file`",
           "hdf5": "cio detect / cio evaluate (already a flight log?)"}


def sniff(path: str | Path) -> str:
    """What kind of file this is, from its first bytes.

    Args:
        path: a file or a directory.

    Returns:
        One of "ulog", "blackbox", "rosbag1", "rosbag2", "hdf5", "text", "binary",
        "empty" or "directory".
    """
    p = Path(path)
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3")):
            return "rosbag2"
        return "directory"
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if not head:
        return "empty"
    if head.startswith(b"ULog\x01\x12\x35"):
        return "ulog"
    if head.startswith(b"H Product:Blackbox"):
        return "blackbox"
    if head.startswith(b"#ROSBAG V2.0"):
        return "rosbag1"
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    if head.startswith(b"\x89MCAP") or p.suffix.lower() in (".mcap", ".db3") and head.startswith((b"\x89MCAP", b"SQLite format 3")):
        return "rosbag2"
    if b"\x00" in head:
        return "binary"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 4:     # not just a multi-byte character cut at the 4 kB boundary
            return "binary"
    return "text"


def expect(path: str | Path, importer: str) -> str:
    """Check that an importer can read a file.

    Args:
        path: the source.
        importer: "csv", "ulog", "rosbag" or "blackbox".

    Returns:
        The sniffed kind.

    Raises:
        LogImportError: no such file, or another kind of file (names what it looks
            like and the command that reads it).
    """
    p = Path(path)
    if not p.exists():
        raise LogImportError(f"{p}: no such file or directory")
    kind = sniff(p)
    ok, want = ACCEPTS[importer]
    if kind not in ok:
        hint = f"; use `{COMMAND[kind]}`" if kind in COMMAND else ""
        raise LogImportError(f"{p}: this is {KIND_NAMES[kind]}, not {want}{hint}".replace("``", ""))
    return kind


def open_source(path: str | Path, mapping: ImportMapping | str | Path | None, importer: str,
                default_mapping: str | None = None) -> tuple[Path, ImportMapping]:
    """The opening every importer shares: the mapping parsed, the source checked.

    Args:
        path: the source log (a file; a ROS 2 bag may be a directory).
        mapping: an ``ImportMapping``, the path of a mapping TOML, or None for
            ``default_mapping`` (a built-in mapping name).
        importer: "ulog", "blackbox", "rosbag" or "csv" (the mapping's format).
        default_mapping: the built-in mapping used when ``mapping`` is None.

    Returns:
        ``(path, mapping)``: the source as a ``Path`` and the parsed mapping.

    Raises:
        ConfigError: the mapping is invalid (names the key).
        LogImportError: the source is not the kind of file the importer reads.
        FileNotFoundError: no such source.
    """
    if mapping is None:
        mapping = builtin_mapping(default_mapping)
    if not isinstance(mapping, ImportMapping):
        mapping = load_mapping(mapping, format=importer)
    p = Path(path)
    if importer == "rosbag":
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or directory")
    elif not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    expect(p, importer)
    return p, mapping
