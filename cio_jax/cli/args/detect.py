"""``cio detect LOG.h5 [--json] [--plot DIR]``: observers (5a-5c, 7a-7c) and the
collision detector (8) on any log in the schema (logged or simulated); metrics
against the truth when the log has ``/truth/in_collision``.  The work is
``cio_jax.pipeline.detect_log``; this module parses and renders."""

from __future__ import annotations

from cio_jax.cli._adders import add_episodes, add_plot, add_precision, add_quiet, add_vehicle
from cio_jax.cli._drag_args import add_drag
from cio_jax.cli._inputs import input_file
from cio_jax.cli._numbers import nonneg_float, positive_float
from cio_jax.cli._parser import Command


def register(sub) -> None:
    p = sub.add_parser("detect", help="run the force/moment/wheel-torque observers and the collision detector on a log")
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (schema cio_jax.flightlog, docs/schema.md)")
    p.add_argument("--json", action="store_true", help="machine-readable output (metrics as top-level keys; undefined: null)")
    add_plot(p, "write Fig. 7-style plots to DIR (created with its parents): per episode the whole log (the "
                "terms used, sqrt(W), gated spans, events) and each event zoomed")
    add_vehicle(p, "vehicle TOML or built-in name (crazyflie21, px4_450, rollocopter; default: the log's vehicle_toml, "
                "else the built-in Rollocopter); --config is an alias")
    p.add_argument("--threshold", type=positive_float, default=None, help="detection threshold on sqrt(W) [N] (default: "
                   "max(3 x the log's noise floor, 0.05 x weight), reported; docs/real-logs.md)")
    p.add_argument("--threshold-off", type=positive_float, default=None,
                   help="hysteresis release threshold [N], below the threshold (default 0.7 x threshold)")
    p.add_argument("--min-duration", type=nonneg_float, default=0.02, help="minimum event duration before it is declared [s] (default 0.02)")
    p.add_argument("--terms", default="auto", help="what the detector uses: auto (default: every term of W (8) the log's "
                   "contents allow; when the thrust model does not fit the log (noise floor or hover thrust residual > 25 %% "
                   "of m g, or rotor data slower than 15 Hz) the lateral force and the high-g rule instead, stated), full "
                   "(every term, never the fallback), lateral (the lateral force alone: no thrust map), or a "
                   "comma-separated list of force,lateral,moment,wheel,highg (docs/observers.md)")
    p.add_argument("--baselines", action="store_true", help="also run the flight stacks' crash detectors (high-g, "
                   "ArduCopter crash check, Crazyflie supervisor) and compare (docs/real-logs.md)")
    p.add_argument("--wheel-weight", type=positive_float, default=1.0, metavar="X", help="multiply the wheel-torque weight "
                   "w_we = 1/r^2 of W by X (its noise floor is far below the IMU terms'; docs/observers.md, Results)")
    p.add_argument("--wheel-form", choices=("momentum", "direct"), default="momentum", help="wheel-torque estimate used in W")
    p.add_argument("--highpass", type=positive_float, default=None, metavar="TAU", help="high-pass the IMU-based estimates "
                   "with time constant TAU [s] (paper section 4.1: removes IMU offsets)")
    p.add_argument("--tau", type=positive_float, default=0.1, help="pseudo-differentiator time constant [s] (default 0.1)")
    add_drag(p, ("auto", "off"), "auto: subtract the vehicle's modelled aerodynamic drag from the force estimate; "
             "off: do not")
    add_episodes(p)
    add_precision(p, what="the observers and the detector")
    add_quiet(p)
    p.set_defaults(func=Command("detect"))
