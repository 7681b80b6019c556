"""``cio import FORMAT``: run ``cio_jax.io.import_log``, write the flight log, render the summary.
The parser is ``cio_jax.cli.args.import_``."""

from __future__ import annotations

import warnings

from cio_jax.cli._common import print_json
from cio_jax.cli._options import LIMITS, progress
from cio_jax.cli._phrases import flags_in
from cio_jax.errors import CLIError
from cio_jax.io import import_log, import_mapping, import_summary, ulog_truncation, write_log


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
        if log.generator_json:   # its notes name the options as flags
            log = log.replace(generator_json=flags_in(log.generator_json, "import"))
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
