"""An evaluation as text: the table of CIO against IMU only that ``cio evaluate`` prints.

``evaluation_text`` formats an ``EvaluateResult``'s metrics: the header (episodes, events,
contact model, what it is scored against), the estimator and its start, the table of velocity
RMSE, drift, NEES and tilt (with the truth-start figures beside when present), the per-mode
rows, the footnotes of undefined cells and the NEES 95 % bounds.
"""

from __future__ import annotations

from cio_jax.jsonio import undefined_reason
from cio_jax.pipeline.results import EvaluateResult

_W = 40   # width of the label column

#: the table's rows: (label, metric key; ``{vs}`` becomes " vs reference" on a reference)
_ROWS = (("velocity RMSE{vs} [m/s]", "vel_rmse"), ("  within 1 s after collisions", "vel_rmse_after_collision"),
         ("  last 10 % of the run", "vel_rmse_final"), ("drift rate{vs} [m/s per s]", "vel_drift_rate"),
         ("velocity NEES (mean, 3 dof)", "vel_nees_mean"), ("  fraction inside 95 % bounds", "vel_nees_inside"),
         ("tilt error RMS [deg]", "tilt_rms_deg"))
_REASONS = {"vel_rmse_after_collision": "no collision updates"}


def _on(flag) -> str:
    return "on" if flag else "off"


def _estimator_line(m: dict) -> str:
    wheel = "on (CIO only)" if m["wheel_odometry"] else "off"
    if m["estimator"] == "ins":
        aid = m["attitude_aid"]
        aid_s = "none" if aid == "none" else f"{aid} at {m['attitude_aid_rate_hz']:g} Hz"
        return (f"estimator: strapdown INS (error-state EKF, IMU as the input, biases estimated), attitude aid "
                f"{aid_s}, ground constraint {_on(m['ground_constraint'])}, wheel odometry {wheel}")
    rate = m.get("attitude_rate_hz")
    att_s = "not fused" if not m["attitude_fused"] else "fused every sample" if rate is None else f"an aid at {rate:g} Hz"
    pq = m.get("process_noise_measured")
    q_s = "" if pq is None else (" (Q rate " + "/".join(f"{v:.2g}" for v in pq["q_rate"]) + ", accel "
                                 + "/".join(f"{v:.2g}" for v in pq["q_accel"]) + " from the IMU)")
    return (f"estimator: robot_localization-family EKF, preset {m['preset']}{q_s}, motion {m['motion']}, AHRS "
            f"attitude {att_s}, bias states {_on(m['bias_states'])}, ground constraint "
            f"{_on(m['ground_constraint'])}, wheel odometry {wheel}")


class _Cells:
    """Table cells: a number, or ``n/a [k]`` with its reason listed once below the table as
    footnote k (a reason never runs into the next column)."""

    def __init__(self) -> None:
        self.footnotes: list[str] = []

    def __call__(self, v, why: str) -> str:
        note = undefined_reason(v, why)
        if note is None:
            return format(v, "10.4f")
        if note not in self.footnotes:
            self.footnotes.append(note)
        return f"n/a [{self.footnotes.index(note) + 1}]"


def _drag_lines(m: dict, vs: str, cell) -> list[str]:
    """The drag-aided estimators (IMU + drag, CIO + drag) beside the table, when they ran."""
    d = m.get("drag")
    if not d:
        return []
    if d.get("model") == "off":
        return [f"rotor-drag aid: off ({d.get('reason', '')})"]
    mu = d.get("mu_mean")
    lines = [f"rotor-drag aid: {'still air' if d['model'] == 'still-air' else 'wind states'}, mu {mu:.3g} 1/s from {d['mu_source']}" + (
             f" x {d['mu_scale']:g}" if d.get("mu_scale", 1.0) != 1.0 else "")
             + f", on {100 * d['free_flight_fraction']:.0f} % of the samples (free flight)"
             + (", thrust axis ({:+.4g}, {:+.4g})".format(*d["thrust_axis"]) if d.get("thrust_axis") else ""),
             f"{'':{_W}s}{'IMU+drag':>10s}{'CIO+drag':>10s}"]
    for label, key in (("velocity RMSE{vs} [m/s]", "vel_rmse"), ("  last 10 % of the run", "vel_rmse_final"),
                       ("velocity NEES (mean, 3 dof)", "vel_nees_mean")):
        if f"{key}_drag" in m:
            lines.append(f"{label.format(vs=vs):{_W}s}{cell(m.get(f'{key}_drag'), 'undefined'):>10s}"
                         f"{cell(m.get(f'{key}_cio_drag'), 'undefined'):>10s}")
    return lines


def evaluation_text(result: EvaluateResult, log_name: str, *, events_option: str = "auto",
                    wheelless: bool = False) -> str:
    """The evaluation as the text table ``cio evaluate`` prints: CIO against IMU only.

    Args:
        result: the ``EvaluateResult`` (its ``metrics``).
        log_name: the log's name on the first line (the path as given).
        events_option: the requested event source (``auto`` adds the line saying why the
            detector could not run, when it could not).
        wheelless: the log's vehicle has no wheels (its rolling mode is named "on the ground").

    Returns:
        The lines, joined by newlines (no trailing newline).
    """
    m = result.metrics
    out = [f"{log_name}: {m['n_episodes']} episodes x {m['n_steps']} samples, events from {m['events']}, "
           f"contact model {m['contact_model']}, {m['n_collision_updates_cio']} collision updates"]
    if events_option == "auto" and m.get("events_reason", "").startswith("auto: the detector cannot"):
        out.append(f"events: {m['events_reason']}")
    ref = "reference_source" in m
    if ref:
        out.append(f"scored against the reference: {m['reference_source']} (not ground truth), velocity in the "
                   f"{m['reference_frame']} frame, components {', '.join(m['reference_components'])}; "
                   f"{m['n_scored_samples']} samples with a reference")
    vs = " vs reference" if ref else ""
    out += [_estimator_line(m), f"start: {m['initial_state']}"]
    note = (m.get("alignment") or {}).get("message") or m.get("alignment_message")
    if note:
        out.append(str(note))
    ts = m.get("truth_start")
    if ts is not None:
        out += [f"{'':{_W}s}{'aligned start (default)':>20s}{'truth start (study)':>21s}",
                f"{'':{_W}s}{'CIO':>10s}{'IMU only':>10s} {'CIO':>10s}{'IMU only':>10s}"]
    else:
        out.append(f"{'':{_W}s}{'CIO':>10s}{'IMU only':>10s}")
    cell = _Cells()

    def row(label: str, get, why: str) -> str:
        # get(metrics dict, "cio" | "imu"): the value of one column pair
        text = f"{label:{_W}s}{cell(get(m, 'cio'), why):>10s}{cell(get(m, 'imu'), why):>10s}"
        return text if ts is None else text + f" {cell(get(ts, 'cio'), why):>10s}{cell(get(ts, 'imu'), why):>10s}"

    for label, key in _ROWS:
        if f"{key}_cio" in m:
            out.append(row(label.format(vs=vs), lambda d, t, k=key: d.get(f"{k}_{t}"),
                           _REASONS.get(key, "undefined")))
    for mode in ("flying", "rolling"):
        if mode in m:
            name = "on the ground" if mode == "rolling" and wheelless else mode
            out.append(row(name + " velocity RMSE" + vs, lambda d, t, md=mode: d.get(md, {}).get(f"vel_rmse_{t}"),
                           "no samples"))
    out += _drag_lines(m, vs, cell)
    out += [f"  [{i}] n/a ({note})" for i, note in enumerate(cell.footnotes, 1)]
    if ref:
        out.append("  (no NEES against a reference: it is not ground truth)")
    if "vel_nees_bounds" in m:
        lo, hi = m["vel_nees_bounds"]
        out.append(f"NEES 95 % bounds for the average of {m['n_episodes']} episodes: [{lo:.3f}, {hi:.3f}]")
    out += [f"wrote {p}" for p in m.get("plots", [])]
    return "\n".join(out)


__all__ = ["evaluation_text"]
