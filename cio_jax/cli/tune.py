"""``cio tune``: run ``cio_jax.tuning.tune_log``, write its outputs (``write_outputs``), render.
The parser is ``cio_jax.cli.args.tune``."""

from __future__ import annotations

import dataclasses
import sys

from cio_jax.cli._common import read_log_selected
from cio_jax.cli._fields import value_error
from cio_jax.cli._options import apply_precision, print_json, progress
from cio_jax.cli._phrases import flags_in_doc
from cio_jax.cli._tune_render import render
from cio_jax.ekf import EkfConfig
from cio_jax.errors import CLIError
from cio_jax.tuning import TuneOptions, TuningError, tune_log, write_outputs


def run(args) -> int:
    dtype = apply_precision(args)
    log = read_log_selected(args.log, args.episodes)   # the shared selection syntax (docs/cli.md)
    opts = TuneOptions(
        estimator=args.estimator, loss=args.loss, tune=args.tune, q_form=args.q_form, r_form=args.r_form,
        validation=args.validation, steps=args.steps, batch=args.batch, lr=args.lr, optimizer=args.optimizer,
        polish=args.polish, gradient=args.gradient, eval_every=args.eval_every, patience=args.patience, segment=args.segment,
        seed=args.seed, init=args.init, contact=args.contact, attitude=args.attitude, ekf=ekf_overrides(args.ekf),
        aid=args.aid, aid_rate=args.aid_rate, ground=args.ground, wheel=args.wheel, hold=not args.no_hold,
        events=args.events, window=args.window, dtype=dtype, out=args.out, layout=args.layout,
        source=str(args.log), episodes=None if args.episodes is None else args.episodes.text)
    try:
        report = tune_log(log, opts, progress=lambda total, desc: progress(total, desc, args, unit="step"))
    except TuningError as e:
        raise value_error(e, "tune") from None
    for w in report.warnings:
        print(f"cio tune: warning: {w}", file=sys.stderr)
    files = write_outputs(report, plot=args.plot)
    if args.json:
        print_json(flags_in_doc({**report.summary, "files": files}, "tune"))   # the options its notes name, as flags
        return 0
    render(report, files)
    return 0


def _coerce(key: str, text: str, default):
    if isinstance(default, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise CLIError(f"--ekf {key}: expected true or false, got {text!r}")
    for typ in (int, float):
        if isinstance(default, typ):
            try:
                return typ(text)
            except ValueError:
                raise CLIError(f"--ekf {key}: expected {typ.__name__}, got {text!r}") from None
    return text


#: the static EkfConfig fields ``--ekf KEY=VALUE`` may set
EKF_OPTIONS = tuple(f.name for f in dataclasses.fields(EkfConfig))


def ekf_overrides(pairs) -> dict:
    """``KEY=VALUE`` strings → ``EkfConfig`` fields (types from the defaults), in order."""
    defaults = EkfConfig()
    out: dict = {}
    for item in pairs:
        if "=" not in item:
            raise CLIError(f"--ekf: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip().replace("-", "_")
        if k not in EKF_OPTIONS:
            raise CLIError(f"--ekf {k}: not an EkfConfig option (expected one of {', '.join(EKF_OPTIONS)})")
        out.pop(k, None)
        out[k] = _coerce(k, v.strip(), getattr(defaults, k))
    return out


__all__ = ["register"]
