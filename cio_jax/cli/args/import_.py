"""``cio import ulog|rosbag|csv|blackbox INPUT --out LOG.h5``: convert a logged flight
into the flight-log schema (docs/schema.md) following a mapping config (docs/sysid.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cio_jax.cli._adders import add_force, add_quiet
from cio_jax.cli._counts import count
from cio_jax.cli._inputs import InputPath, input_file, name_or_file, vehicle_file
from cio_jax.cli._limits import LIMITS
from cio_jax.cli._names import DEFAULT_MAPPINGS
from cio_jax.cli._numbers import positive_float
from cio_jax.cli._outputs import H5_SUFFIXES, output_file
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser("import", help="import a PX4 ULog, Betaflight blackbox, ROS bag or CSV log into the HDF5 flight-log schema",
                       description="Import a logged flight into the cio_jax flight-log schema (HDF5). "
                                   "A mapping config (TOML) says which topic/column feeds which field, "
                                   "with units and axis maps; see docs/sysid.md.")
    fmts = p.add_subparsers(dest="format", metavar="FORMAT")
    fmts.required = True
    for fmt, what in (("ulog", "PX4 ULog file (.ulg)"), ("rosbag", "ROS 1 .bag or ROS 2 bag directory/.mcap"),
                      ("csv", "CSV file with a header row"),
                      ("blackbox", "Betaflight/Cleanflight blackbox log (.BBL, .BFL)")):
        q = fmts.add_parser(fmt, help=f"import a {what}")
        q.add_argument("input", metavar="INPUT", help=what,
                       type={"csv": input_file, "ulog": input_file}.get(fmt, _path_in))  # the importer names a wrong file type
        q.add_argument("--out", required=True, metavar="LOG.h5", help="output flight log (HDF5)",
                       type=output_file(*H5_SUFFIXES))
        q.add_argument("--mapping", metavar="TOML", default=DEFAULT_MAPPINGS[fmt], type=name_or_file,
                       help=f"mapping config: a file, or a built-in name in data/mappings/ "
                            f"(default: {DEFAULT_MAPPINGS[fmt]})")
        q.add_argument("--vehicle", "--config", dest="vehicle", metavar="FILE", type=vehicle_file,
                       help="vehicle config TOML to store with the log (overrides the mapping's 'vehicle'); "
                            "'builtin' for the Rollocopter, or a built-in name: crazyflie21, px4_450; "
                            "--config is an alias")
        q.add_argument("--rate", type=positive_float, metavar="HZ",
                       help="uniform output rate (default: the mapping's rate_hz, else the IMU's own rate; "
                            f"at most {LIMITS['rate_hz']:g} Hz without --force)")
        if fmt == "blackbox":
            q.add_argument("--log-index", type=count(1), default=1, metavar="N",
                           help="which log inside the file (1-based; a flash dump can hold several)")
        q.add_argument("--json", action="store_true", help="print a machine-readable summary")
        add_quiet(q)
        add_force(q, f"--rate above {LIMITS['rate_hz']:g} Hz")
        q.set_defaults(func=Command("import_"))


def _path_in(text):
    """A ROS 2 bag is a directory: accept an existing file or directory."""
    if not Path(text).exists():
        raise argparse.ArgumentTypeError(f"no such file or directory {text!r}")
    return InputPath(text)
