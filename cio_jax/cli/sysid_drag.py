"""``cio sysid drag`` (``cio_jax.sysid.fit_drag``): the rotor drag mu and body C_d A from a
log with a velocity reference; and ``drag_report``, the drag part of ``cio sysid thrust``'s
report.  The parser is ``cio_jax.cli.args.sysid``; the library names its options by keyword
(``rotor_gate=False``), printed here as flags (``cio_jax.cli._phrases``)."""

from __future__ import annotations

import sys
from pathlib import Path

from cio_jax import sysid
from cio_jax.cli._common import check_rotors, check_time, enable_x64, print_json, read_log_selected
from cio_jax.cli._options import write_text_atomic
from cio_jax.cli._phrases import flags_in, flags_in_doc
from cio_jax.errors import CLIError, CioError
from cio_jax.model import load


def given_vehicle(args, log):
    """The ``--vehicle`` config checked against the log's rotors, or None (then the log's
    own config, if it has one, is checked)."""
    cfg = load(None if args.vehicle == "builtin" else args.vehicle) if args.vehicle else None
    if cfg is not None:
        check_rotors(cfg, log)
    elif log.vehicle_toml:
        check_rotors(log.vehicle(), log, "/@vehicle_toml")
    return cfg


def run(args) -> int:
    enable_x64()
    log = read_log_selected(args.log, args.episodes)
    cfg = given_vehicle(args, log)
    if cfg is None and not log.vehicle_toml:
        raise CLIError("/@vehicle_toml: the log has no vehicle config and none was given; drag fitting needs the "
                       "mass and rotor layout (--vehicle FILE)")
    check_time(log, "cio sysid drag")
    opts = sysid.DragOptions(velocity=args.velocity, body=args.body, wind=args.wind,
                             reference_delay_s=args.reference_delay, rotor_gate=not args.no_rotor_gate,
                             use_truth=not args.no_truth_mask, thrust_axis=args.thrust_axis)
    fit = sysid.fit_drag(log, cfg, opts)
    if args.vehicle_out:      # the fitted [drag] for cio evaluate --vehicle (an unidentifiable fit: nothing)
        if fit.status == "unidentifiable":
            raise CLIError(f"{args.log}: " + flags_in("; ".join(fit.status_reasons), "sysid")
                           + " (--vehicle-out: nothing written)")
        note = "".join(f"# WARNING: {flags_in(w, 'sysid')}\n" for w in fit.warnings)
        write_text_atomic(Path(args.vehicle_out), f"# Fitted by `cio sysid drag` from {args.log}\n{note}"
                          + fit.vehicle.to_toml(), "--vehicle-out")
    for w in fit.warnings:
        print("cio sysid drag: warning: " + flags_in(w, "sysid"), file=sys.stderr)
    report = flags_in_doc(fit.to_dict(), "sysid")
    if args.vehicle_out:
        report["vehicle_out"] = str(args.vehicle_out)
    if args.plot:
        report["plots"] = sysid.plot_drag_fit(fit, Path(args.plot))
    print_json(report) if args.json else print(render(fit, report))
    return 0


def render(fit, report: dict) -> str:
    """The text report (the library's, with its options named as flags)."""
    return flags_in(sysid.format_drag_fit(fit, report), "sysid")


def drag_report(log, cfg, plot_dir=None) -> tuple[dict | None, str]:
    """The drag fit for ``cio sysid thrust``'s report where the log allows it.

    Args:
        log: the flight log.
        cfg: the vehicle (the thrust fit's, so the hover speed is the fitted one).
        plot_dir: a directory for the drag plots, or None.

    Returns:
        ``(report, text)``: ``(None, "")`` without a velocity reference; a fit the data
        refuse is ``{"error": ...}`` and one line (the thrust fit stands).
    """
    if not sysid.has_velocity(log):
        return None, ""
    try:
        fit = sysid.fit_drag(log, cfg)
    except CioError as e:
        line = flags_in(str(e), "sysid")
        return {"error": line}, f"drag fit: not fitted: {line}"
    report = flags_in_doc(fit.to_dict(), "sysid")
    if plot_dir:
        report["plots"] = sysid.plot_drag_fit(fit, Path(plot_dir))
    return report, render(fit, report)
