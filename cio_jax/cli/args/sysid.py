"""``cio sysid thrust LOG.h5``: fit C_T, C_Q (and optionally the motor lag or the PWM map)
from free flight; ``cio sysid drag LOG.h5``: rotor drag mu and body C_d A from a log with a
velocity reference; ``cio sysid stand CSV``: thrust-stand PWM/RPM -> thrust maps."""

from __future__ import annotations

from cio_jax.cli._adders import add_episodes, add_plot, add_quiet, add_vehicle
from cio_jax.cli._counts import count
from cio_jax.cli._inputs import input_file, text_file
from cio_jax.cli._outputs import output_file
from cio_jax.cli._parser import Command


_H = {  # help of the thrust fit's flags
    "inputs": "rotor inputs to fit from (default: speed if logged, else PWM)",
    "motor-lag": "also fit a first-order motor time constant", "no-cq": "hold C_Q at the vehicle's value",
    "force-only": "fit the force balance alone (no moment windows; C_Q held): C_T when the moment model is in "
                  "doubt (CoM offset, unequal motors)",
    "no-accel-bias": "do not fit a per-episode accelerometer bias (default: fitted where the data separate it "
                     "from the thrust, else held at 0 and reported)",
    "fit-accel-bias": "fit the accelerometer bias on every axis even where the data cannot separate it from the "
                      "thrust (the status then says unidentifiable)",
    "ct-from": "rows that determine C_T: auto (default: the force rows, and the moment rows too only when their "
               "balance agrees with the force rows'), force, or joint (all rows)",
    "allow-unidentifiable": "write the fitted config even when the status is unidentifiable (default: exit 2 "
                            "naming the pair)",
    "com-offset": "also fit the centre of mass's (x, y) offset from the rotor table's origin",
    "hac-lags": "Newey-West lags for the robust errors (default: from the residuals' autocorrelation)",
    "no-truth-mask": "do not use /truth contact flags to exclude samples (rely on the outlier detector)",
    "vehicle-out": "where to write the fitted vehicle config (default: LOG.fitted.toml beside the log)",
    "no-drag": "leave the drag fit out of the report (default: fitted when the log has a velocity reference)",
    "velocity": "velocity to fit the drag against: auto (default: /truth/velocity if logged, else /reference), "
                "truth or reference",
    "body": "body C_d A on x, y: auto (default: fitted where the data separate it from the rotor drag), fit or hold",
    "wind": "also fit a constant horizontal wind per episode (default: still air)",
    "reference-delay": "the reference velocity lags the IMU by S seconds (a GPS receiver's: ~0.1-0.2; default 0)",
    "no-rotor-gate": "gate free flight by the log's flight mode alone (rotor data the vehicle's map does not fit)",
    "thrust-axis": "the thrust axis's x, y offset from the IMU's z (in flight the accelerometer's x, y read it times "
                   "f_z): auto (default: fitted where the rest on the ground or the thrust's variation separates it "
                   "from the bias, else held at the vehicle's), fit or hold",
    "drag-vehicle-out": "write the vehicle config with the fitted [drag] table (rotor, body_cda, thrust_axis) to "
                        "FILE, for cio evaluate --vehicle FILE (default: not written)",
}


def register(sub) -> None:
    p = sub.add_parser("sysid", help="system identification: thrust/torque coefficients from logs",
                       description="System identification; see docs/sysid.md.")
    what = p.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    q = what.add_parser("thrust", help="fit C_T, C_Q (or the PWM -> thrust map) from the free-flight part of a log")
    q.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
    add_vehicle(q, "vehicle config (default: the one stored in the log); --config is an alias")
    q.add_argument("--inputs", choices=("auto", "speed", "pwm"), default="auto", help=_H["inputs"])
    for flag in ("motor-lag", "no-cq", "force-only"):
        q.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    bias = q.add_mutually_exclusive_group()
    for flag in ("no-accel-bias", "fit-accel-bias"):
        bias.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    q.add_argument("--ct-from", choices=("auto", "force", "joint"), default="auto", help=_H["ct-from"])
    for flag in ("allow-unidentifiable", "com-offset"):
        q.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    q.add_argument("--hac-lags", type=count(0), default=None, metavar="N", help=_H["hac-lags"])
    q.add_argument("--window", type=count(2), default=10, metavar="N", help="samples per moment window (default 10)")
    add_episodes(q, "use only these episodes: N, A:B, A:, :B or i,j,k (default: all)")
    q.add_argument("--no-truth-mask", action="store_true", help=_H["no-truth-mask"])
    q.add_argument("--vehicle-out", metavar="FILE", type=output_file(".toml"), help=_H["vehicle-out"])
    q.add_argument("--no-drag", action="store_true", help=_H["no-drag"])
    q.add_argument("--json", action="store_true", help="print the report as JSON")
    add_plot(q, "write residual plots (PNG) into DIR")
    add_quiet(q)
    q.set_defaults(func=Command("sysid", "run_thrust"))
    d = what.add_parser("drag", help="fit the rotor drag mu (EKF2_MCOEF) and body C_d A from a log with a velocity")
    d.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
    add_vehicle(d, "vehicle config (default: the one stored in the log); --config is an alias")
    d.add_argument("--velocity", choices=("auto", "truth", "reference"), default="auto", help=_H["velocity"])
    d.add_argument("--body", choices=("auto", "fit", "hold"), default="auto", help=_H["body"])
    d.add_argument("--reference-delay", type=float, default=0.0, metavar="S", help=_H["reference-delay"])
    d.add_argument("--thrust-axis", choices=("auto", "fit", "hold"), default="auto", help=_H["thrust-axis"])
    d.add_argument("--vehicle-out", metavar="FILE", type=output_file(".toml"), help=_H["drag-vehicle-out"])
    for flag in ("wind", "no-rotor-gate", "no-truth-mask"):
        d.add_argument(f"--{flag}", action="store_true", help=_H[flag])
    add_episodes(d, "use only these episodes: N, A:B, A:, :B or i,j,k (default: all)")
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    add_plot(d, "write fit plots (PNG) into DIR")
    add_quiet(d)
    d.set_defaults(func=Command("sysid_drag", "run"))
    s = what.add_parser("stand", help="fit PWM -> thrust and RPM -> thrust maps of thrust-stand CSV data")
    s.add_argument("csv", nargs="+", metavar="CSV", type=text_file, help="thrust-stand CSV (columns weight[g], pwm, rpm1..rpm4, ...)")
    s.add_argument("--rotors", type=count(1, 64), default=4, help="motors on the stand (default 4)")
    s.add_argument("--settle", type=count(1), default=3, help="samples a PWM level must hold before use (default 3)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    add_plot(s, "write fit plots (PNG) into DIR")
    add_quiet(s)
    s.set_defaults(func=Command("sysid", "run_stand"))
