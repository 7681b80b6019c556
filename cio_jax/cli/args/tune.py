"""``cio tune``: tune the EKF's noise covariances by gradient descent, export them.

    cio tune LOG.h5 [--loss nll|truth-nll|mse|nees|nis] [--tune Q,R_accel,...]
             [--validation 0.2] [--steps N] [--init noise.json] [--out tuned.yaml]
             [--layout ros2|ros1] [--json] [--plot DIR]

Backpropagates through the EKF (``cio_jax.tuning``) with optax and keeps the
parameters with the best held-out validation loss.  ``--loss nll`` (default)
needs no truth (innovation likelihood); ``truth-nll``, ``mse``, ``nees`` need
/truth.  ``--out X.yaml`` writes robot_localization parameters (ROS 2 or ROS 1
layout) and ``X.json`` beside it: every tuned value, the loss, the split, the
data's hash, the package versions and the node version targeted; ``cio evaluate
LOG.h5 --params X.json`` reads it.  With ``--out`` the tuned filter is
robot_localization's node (``EkfConfig(node=True)``: what the node does with the
YAML; ``--ekf node=false`` for the plain filter) without collision updates
(the node has no input for them) unless ``--contact`` is given; the export's
warnings (where the node cannot reproduce the tuned filter) go to stderr.  Runs in float64 unless ``--float32``.  See docs/tuning.md.

``--estimator ins``: the strapdown INS of ``cio evaluate`` instead (its IMU noise
densities and bias random walks, the σ of its collision, ground, wheel and aid
updates, in log space), with the identifiability rule at the solution (parameters the
data cannot inform or separate held at their defaults, a status word), exported with
``--out X.json`` as our JSON for ``cio evaluate --estimator ins --params X.json``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cio_jax.cli._adders import add_episodes, add_precision
from cio_jax.cli._counts import seed
from cio_jax.cli._inputs import input_file
from cio_jax.cli._numbers import positive_float
from cio_jax.cli._outputs import output_file, plot_dir
from cio_jax.cli._parser import Command
from cio_jax.cli._tune_args import ONLY, add_estimator_options
from cio_jax.errors import CLIError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="tune Q, R and collision noise by gradient descent; export robot_localization YAML",
        description=__doc__.split("\n")[0] + "  See docs/tuning.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("log", metavar="LOG.h5", type=input_file, help="flight log (cio_jax.flightlog schema)")
    add_estimator_options(p)
    add_episodes(p, "episodes of the log to tune on (then split into training / validation): N, A:B, A:, :B or "
                    "i,j,k (default: all)")
    p.add_argument("--window", type=positive_float, default=None, metavar="SECONDS",
                   help="cut every episode into consecutive windows of this length, each an episode of its own "
                        "(the remainder dropped), so that one long flight gives training and validation episodes "
                        "(default: off)")
    p.add_argument("--seed", type=seed, default=0, help="split and minibatch seed")
    add_precision(p, what="the filter and its gradients")
    p.add_argument("--out", metavar="tuned.yaml", type=output_file(".yaml", ".yml", ".json"), default=None,
                   help="ekf: write robot_localization YAML here and the provenance JSON beside it (.json); "
                        "ins: write the tuned INS parameters with their provenance here (.json)")
    p.add_argument("--layout", choices=("ros2", "ros1"), default=None, help="ekf: YAML layout (default ros2)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress report (a bar on a terminal, else a line every 10 s)")
    p.add_argument("--plot", metavar="DIR", type=plot_dir, default=None, help="write the train/validation curves into DIR")
    p.set_defaults(func=Command("tune", check=check))


def check(args) -> None:
    """The flag combinations (the values are the library's to check)."""
    for dest, flag, owner, why in ONLY:
        if getattr(args, dest) is not None and args.estimator != owner:
            raise CLIError(f"{flag}: applies to --estimator {owner} only ({why}); drop it or add --estimator {owner}")
    if args.estimator == "ins":
        if args.ekf:
            raise CLIError("--ekf: applies to --estimator ekf only (the INS's options are --aid, --aid-rate, "
                           "--ground, --wheel); drop it")
        if args.polish:
            raise CLIError("--polish: applies to --estimator ekf only; use --optimizer lbfgs for the INS")
        if args.out and not args.out.endswith(".json"):
            raise CLIError(f"--out: expected a .json path with --estimator ins (the INS's parameters with their "
                           f"provenance, docs/tuning.md), got {args.out!r}")
        if args.out and Path(args.out).resolve() == Path(args.log).resolve():
            raise CLIError("--out: would overwrite the input LOG.h5; choose another --out name")
        return
    if args.out and not args.out.endswith((".yaml", ".yml")):
        raise CLIError(f"--out: expected a .yaml path (the .json is written beside it; a .json --out is the "
                       f"INS's export, --estimator ins), got {args.out!r}")
    if args.out:  # the provenance .json beside --out must not be one of the inputs
        jp = Path(os.path.splitext(args.out)[0] + ".json").resolve()
        for flag, v in (("LOG.h5", args.log), ("--init", args.init)):
            if v and Path(v).resolve() == jp:
                raise CLIError(f"--out: its provenance file {str(jp)!r} would overwrite the input {flag}; "
                               "choose another --out name")
