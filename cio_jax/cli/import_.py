"""``cio import ulog|rosbag|csv|blackbox INPUT --out LOG.h5``: convert a logged flight
into the flight-log schema (docs/schema.md) following a mapping config (docs/sysid.md)."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from cio_jax.cli._common import print_json
from cio_jax.cli._options import (H5_SUFFIXES, LIMITS, InputPath, add_force, add_quiet, count, input_file,
                                  name_or_file, output_file, positive_float, progress, vehicle_file)
from cio_jax.errors import CLIError
from cio_jax.io import DEFAULT_MAPPINGS, import_log, import_mapping, import_summary, ulog_truncation, write_log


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
        q.set_defaults(func=run)


def _path_in(text):
    """A ROS 2 bag is a directory: accept an existing file or directory."""
    if not Path(text).exists():
        raise argparse.ArgumentTypeError(f"no such file or directory {text!r}")
    return InputPath(text)


def run(args) -> int:
    mp = import_mapping(args.format, args.mapping, vehicle=args.vehicle, rate_hz=args.rate)
    if args.rate is not None and args.rate > LIMITS["rate_hz"] and not args.force:
        raise CLIError(f"--rate: {args.rate:g} Hz is above {LIMITS['rate_hz']:g} Hz, faster than any IMU "
                       "logs (or --force)")
    if args.format == "ulog":
        msg = ulog_truncation(args.input)
        if msg:
            warnings.warn(msg)
    with progress(2, f"import {args.format}", args, unit="stage") as bar:
        log = import_log(args.format, args.input, mp, log_index=getattr(args, "log_index", 1))
        bar.update(1)
        out = write_log(args.out, log)
        bar.update(1)
    summary = import_summary(log, out)
    if args.json:
        print_json(summary)
    else:
        render(summary)
    return 0


def render(summary: dict) -> None:
    """The import summary as ``cio import`` prints it."""
    print(f"wrote {summary['out']}: {summary['samples']} samples, {summary['duration_s']:.2f} s at "
          f"{summary['rate_hz']:.1f} Hz; fields: imu accel, gyro, mode"
          + "".join(f", {f}" for f in summary["fields"]) + f"; vehicle: {summary['vehicle']}")
    for name, s in summary["streams"].items():
        if name == "lost":
            continue
        if isinstance(s, dict):
            print(f"  {name:12s} <- {s['source']}: {s['n_samples']} samples, {s['median_rate_hz']:.1f} Hz, "
                  f"max gap {s['max_gap_s']:.3f} s")
        else:
            print(f"  {name:12s}: {s}")
    if summary["time_origin_s"] is not None:
        print(f"  times are seconds since the log start ({summary['time_origin_s']:.6f} s on the source clock)")
    fr = summary.get("frames")
    if fr:
        print(f"  frames: {fr['frames']} decoded, {fr['dropped_before_first_I_frame']} before the first I frame "
              f"dropped, {fr['dropped_time_not_increasing']} with non-increasing time dropped")
        if fr.get("truncated"):
            print(f"  the file ends mid-frame: {fr['truncated']}")
    if summary["lost"]:
        print(f"  {len(summary['lost'])} stream(s) do not cover the IMU span or are partly invalid "
              "(kept the IMU span):")
        for m in summary["lost"]:
            print(f"    {m}")
    else:
        print("  every stream covers the IMU span")
