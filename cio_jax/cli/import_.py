"""``cio import ulog|rosbag|csv INPUT --out LOG.h5``: convert a logged flight into the
flight-log schema (docs/schema.md) following a mapping config (docs/sysid.md)."""

from __future__ import annotations

from pathlib import Path

from cio_jax.cli._common import print_json
from cio_jax.cli._options import (H5_SUFFIXES, LIMITS, add_force, add_quiet, input_file, name_or_file, output_file,
                                  count, positive_float, progress, text_file, vehicle_file)

DEFAULT_MAPPINGS = {"ulog": "px4_ulog", "rosbag": "ros_imu", "csv": "flight_csv", "blackbox": "betaflight_blackbox"}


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
    import argparse

    from cio_jax.cli._options import InputPath

    if not Path(text).exists():
        raise argparse.ArgumentTypeError(f"no such file or directory {text!r}")
    return InputPath(text)


def _mapping(args):
    import dataclasses

    from cio_jax.errors import CLIError
    from cio_jax.io import builtin_mapping, load_mapping

    m = args.mapping
    path = Path(m)
    if not path.is_file():
        if "/" in m or m.endswith(".toml"):
            raise CLIError(f"--mapping: no such file {m!r}")
        path = builtin_mapping(m)
    mp = load_mapping(path, format=args.format)
    if args.vehicle:
        from cio_jax.model import load

        mp = dataclasses.replace(mp, vehicle_toml=load(None if args.vehicle == "builtin" else args.vehicle).to_toml())
    if mp.vehicle_toml and mp.streams.get("rotor_pwm") is not None:
        from cio_jax.model import loads

        n_map, n_veh = len(mp.streams["rotor_pwm"].fields), loads(mp.vehicle_toml).n_rotors
        if n_map != n_veh:
            raise CLIError(f"--vehicle: the vehicle has {n_veh} rotors but the mapping reads {n_map} PWM outputs "
                           f"(streams.rotor_pwm.fields); give a mapping with {n_veh} outputs")
    if args.rate is not None:
        if args.rate > LIMITS["rate_hz"] and not args.force:
            raise CLIError(f"--rate: {args.rate:g} Hz is above {LIMITS['rate_hz']:g} Hz, faster than any IMU "
                           "logs (or --force)")
        mp = dataclasses.replace(mp, rate_hz=float(args.rate))
    return mp


def run(args) -> int:
    import json

    import numpy as np

    from cio_jax.io import import_blackbox, import_csv, import_rosbag, import_ulog, write_log

    import warnings

    mp = _mapping(args)
    if args.format == "ulog":
        from cio_jax.io._integrity import ulog_truncation

        msg = ulog_truncation(args.input)
        if msg:
            warnings.warn(msg)
    with progress(2, f"import {args.format}", args, unit="stage") as bar:
        if args.format == "blackbox":
            log = import_blackbox(args.input, mp, log_index=args.log_index)
        else:
            fn = {"ulog": import_ulog, "rosbag": import_rosbag, "csv": import_csv}[args.format]
            log = fn(args.input, mp)
        bar.update(1)
        out = write_log(args.out, log)
        bar.update(1)
    dt = np.diff(log.time[0])
    summary = {
        "out": str(out), "source": log.source, "samples": log.n_steps,
        "duration_s": float(log.time[0, -1] - log.time[0, 0]), "rate_hz": float(1.0 / np.median(dt)),
        "fields": [f for f in ("attitude", "encoder_counts", "rotor_speed", "rotor_pwm")
                   if getattr(log, f) is not None] + ([f"reference ({log.reference.describe()})"]
                                                      if log.reference is not None else []),
        "vehicle": "unknown" if not log.vehicle_toml else log.vehicle().name,
        "streams": json.loads(log.generator_json)["streams"],
        "time_origin_s": json.loads(log.generator_json).get("time_origin_s"),
    }
    summary["lost"] = summary["streams"].get("lost", [])
    gen = json.loads(log.generator_json)
    if "frames" in gen:
        summary["frames"] = gen["frames"]
        summary["flight_modes"] = gen.get("flight_modes")
    if args.json:
        print_json(summary)
    else:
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
    return 0
