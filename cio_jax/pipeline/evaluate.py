"""The evaluation workflow: CIO against the same estimator on the IMU alone, on
every episode of a FlightLog, scored against its truth or, on a logged flight
without truth, against its reference trajectory (``/reference``: motion capture or
the flight stack's own estimate; scores are then labelled "vs reference (source)").

``evaluate_log(log, options) -> EvaluateResult`` runs the strapdown INS
(``evaluate_ins``, the default) or the robot_localization-family filter
(``evaluate_ekf``); the collision input comes from ``events``, the scores from
``compare.score``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from cio_jax.ekf import EkfConfig, EkfParams, InsConfig, InsParams
from cio_jax.errors import CioError, SchemaError
from cio_jax.pipeline.compare import STARTS, score_target, target_metrics
from cio_jax.pipeline.evaluate_ekf import evaluate_ekf_log
from cio_jax.pipeline.evaluate_ins import (DEFAULT_AID_RATE_HZ, evaluate_ins_log, evaluate_ins_reference,
                                           resolve_aid)
from cio_jax.pipeline.events import check_delay, choose_events, delay_events
from cio_jax.pipeline.results import EvaluateResult

#: the estimators of ``evaluate_log`` (the first is the default)
ESTIMATORS = ("ins", "ekf")


@dataclasses.dataclass(frozen=True)
class EvaluateOptions:
    """What ``evaluate_log`` runs (every field has a default: ``EvaluateOptions()``
    is ``cio evaluate LOG``'s library form).

    Attributes:
        estimator: ``"ins"`` (the strapdown error-state INS, ``evaluate_ins_log``;
            ``config`` an ``InsConfig``, ``params`` ``InsParams``, ``runner`` like
            ``run_ins_batch``) or ``"ekf"`` (the robot_localization-family filter,
            ``evaluate_ekf_log``; ``EkfConfig``, ``EkfParams``, ``run_batch``).
            ``None``: ``"ekf"`` when ``config`` is an ``EkfConfig`` or ``params``
            ``EkfParams``, else ``"ins"``.
        start: ``"align"`` (the IMU-only start-up alignment, no truth used; the
            default of both estimators) or ``"truth"`` (the truth, or the reference,
            at the first sample: a study protocol).  ``None``: ``"align"``.
        events: the collision source (``EVENT_SOURCES``, ``choose_events``).
        when: which samples of a contact get the update (``events_from_truth``).
        delay_s: shift the collision updates this many seconds later.
        after_s: the window [s] after a collision update of the "after collision" RMSE.
        config: the filter's configuration (``None``: the estimator's default).
        params: the filter's parameters (``None``: the estimator's default).
        runner: ``runner(config, params, inputs, x0, P0) -> outputs`` (entry points
            pass a jitted one).
        dtype: the float type of the runs (default: JAX's default float).
        event_data: ``log_events(..., return_in_event=True)`` of an earlier call,
            reused (the detector is the slow part).
        aid: the INS's AHRS attitude aid (``evaluate_ins_log``; ``None``: auto).
        aid_rate_hz: the INS aid's rate [Hz] (``None``: ``DEFAULT_AID_RATE_HZ``).
        truth_start_beside: with ``start="align"`` on a log with truth, also run the
            truth start and put its figures under ``metrics["truth_start"]``.
        sensor_params: the IMU's ``SensorParams`` (the INS's noise, the alignment).
        preset: the EKF's evaluation preset (``ekf_preset``: "measured", the
            default, or "ahrs").
        attitude_rate_hz: the EKF's AHRS fusion rate [Hz] (``evaluate_ekf_log``).
        drag: the INS's drag-aided estimators (``DRAG_OPTIONS``; ``None``: "auto", on
            where the log's vehicle config has a drag model): IMU + drag and CIO + drag,
            reported beside IMU-only and CIO (docs/ekf.md, "Rotor drag as a velocity aid").
        drag_mu: a fitted μ [1/s] for the drag model instead of the vehicle config's.
        drag_mu_scale: a factor on the drag model's μ (1; a study of a wrong μ).
    """

    estimator: str | None = None
    start: str | None = None
    events: str = "auto"
    when: str = "after"
    delay_s: float = 0.0
    after_s: float = 1.0
    config: Any = None
    params: Any = None
    runner: Any = None
    dtype: Any = None
    event_data: Any = None
    aid: str | None = None
    aid_rate_hz: float | None = None
    truth_start_beside: bool = True
    sensor_params: Any = None
    preset: str | None = None
    attitude_rate_hz: float | None = None
    drag: str | None = None
    drag_mu: float | None = None
    drag_mu_scale: float = 1.0


#: the figures of the truth-start run reported beside the aligned start (``metrics["truth_start"]``)
_BESIDE_PREFIXES = ("vel_rmse", "vel_nees", "vel_drift", "vel_world", "tilt_rms", "heading_rms", "ok_fraction")


def _has_truth(log) -> bool:
    tr = log.truth
    return tr is not None and all(getattr(tr, k) is not None for k in ("position", "velocity", "quat"))


def evaluate_log(log, options: EvaluateOptions | None = None, **kw) -> EvaluateResult:
    """What ``cio evaluate`` runs: CIO against the same estimator on the IMU alone, on
    every episode of a FlightLog, scored against its truth or, without truth, its
    ``/reference`` (``score_target``).

    Args:
        log: the FlightLog.
        options: what to run (``EvaluateOptions``; default ``EvaluateOptions()``).
        **kw: fields of ``EvaluateOptions`` that replace those of ``options``
            (``evaluate_log(log, estimator="ekf", events="none")``).

    Returns:
        ``EvaluateResult``: ``metrics`` (``score``'s numbers, plus what was run:
        ``estimator``, ``start``, ``events``, ``scored_against``, ...) and ``curves``.

    Raises:
        CioError: an option out of its choices, or options of the other estimator
            (the field names the option).
        SchemaError: the log lacks what the run needs (truth or a reference, an
            attitude for an aid, collision truth for ``events="truth"``).
    """
    o = dataclasses.replace(options or EvaluateOptions(), **kw)
    estimator, start, events, config, params, runner = o.estimator, o.start, o.events, o.config, o.params, o.runner
    after_s, when, delay_s, dtype, event_data, aid = o.after_s, o.when, o.delay_s, o.dtype, o.event_data, o.aid
    aid_rate_hz, sensor_params, preset, attitude_rate_hz = o.aid_rate_hz, o.sensor_params, o.preset, o.attitude_rate_hz
    truth_start_beside = o.truth_start_beside
    if estimator is None:
        estimator = "ekf" if isinstance(config, EkfConfig) or isinstance(params, EkfParams) else "ins"
    if estimator not in ESTIMATORS:
        raise CioError(f"expected one of {ESTIMATORS}, got {estimator!r}", field="estimator")
    start = start or "align"
    if start not in STARTS:
        raise CioError(f"expected one of {STARTS}, got {start!r}", field="start")
    if estimator != "ekf" and (preset is not None or attitude_rate_hz is not None):
        raise CioError("apply to estimator='ekf' only (the INS's AHRS option is aid, aid_rate_hz)",
                       field="preset, attitude_rate_hz")
    if estimator == "ekf":
        if o.drag not in (None, "auto", "off") or o.drag_mu is not None or o.drag_mu_scale != 1.0:
            raise CioError("apply to estimator='ins' only (the drag measurement is the strapdown INS's)",
                           field="drag, drag_mu, drag_mu_scale")
        if aid is not None or aid_rate_hz is not None:
            raise CioError("apply to estimator='ins' only (the EKF fuses the AHRS through "
                           "evaluation_config(attitude=...))", field="aid, aid_rate_hz")
        if config is not None and not isinstance(config, EkfConfig):
            raise CioError(f"expected an EkfConfig for estimator='ekf', got {type(config).__name__}",
                           field="config")
        both = truth_start_beside and start == "align" and _has_truth(log)
        reason = None
        if both and event_data is None:   # the detector runs once for both starts
            score_target(log)
            ch = choose_events(log, events, when=when)
            event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
        ekw = dict(events=events, config=config, params=params, runner=runner, after_s=after_s, when=when,
                   delay_s=delay_s, dtype=dtype, event_data=event_data, preset=preset,
                   attitude_rate_hz=attitude_rate_hz)
        res = evaluate_ekf_log(log, start=start, **ekw)
        if reason is not None:
            res.metrics["events_reason"] = reason
        return _with_beside(res, evaluate_ekf_log(log, start="truth", **ekw) if both else None)

    if config is not None and not isinstance(config, InsConfig):
        raise CioError(f"expected an InsConfig for estimator='ins', got {type(config).__name__} "
                       "(an EkfConfig is for estimator='ekf')", field="config")
    if params is not None and not isinstance(params, InsParams):
        raise CioError(f"expected InsParams for estimator='ins', got {type(params).__name__} "
                       "(EkfParams, e.g. from cio tune, are for estimator='ekf')", field="params")
    aid = resolve_aid(log, aid) if config is None else config.aid
    aid_rate_hz = DEFAULT_AID_RATE_HZ if aid_rate_hz is None else aid_rate_hz
    target = score_target(log)
    n_delay = check_delay(log, delay_s)
    reason = "given"
    if event_data is None:
        ch = choose_events(log, events, when=when)
        event_data, reason = (ch.collision, ch.normal, ch.source, ch.in_event), ch.reason
    collision, normal, used, in_event = event_data
    if n_delay:
        collision, normal = delay_events(collision, normal, n_delay)
    ev = (collision, normal, used, in_event)
    dkw = dict(drag=o.drag, drag_mu=o.drag_mu, drag_mu_scale=o.drag_mu_scale)
    if config is None:   # zero-velocity updates compiled in for both starts (a truth start has no rest flags)
        config = InsConfig(contact="normal", ground=True, aid=aid, zupt=True)
    if target.kind == "reference":
        if start == "truth":
            raise SchemaError("/truth/position, /truth/velocity, /truth/quat: missing from the log (needed for "
                              "start='truth'; the default start='align' needs no truth)")
        res = evaluate_ins_reference(log, target, event_data=ev, aid=aid, aid_rate_hz=aid_rate_hz, config=config,
                                     params=params, runner=runner, after_s=after_s, dtype=dtype,
                                     sensor_params=sensor_params, **dkw)
        res.curves["truth_label"] = f"{target.label} ({target.frame} frame)"
        beside = None
    else:
        ikw = dict(events=events, aid=aid, aid_rate_hz=aid_rate_hz, config=config, params=params, runner=runner,
                   after_s=after_s, when=when, dtype=dtype, event_data=ev, sensor_params=sensor_params)
        res = evaluate_ins_log(log, start=start, **ikw, **dkw)
        # the truth start beside without the drag-aided runs (its table has CIO and IMU only)
        beside = (evaluate_ins_log(log, start="truth", **ikw, drag="off") if truth_start_beside and start == "align"
                  else None)
    m = res.metrics
    m["events_reason"] = reason
    m["scored_against"] = target.label
    al = m.get("alignment")
    m["initial_state"] = ("the truth at the first sample (pose, velocity), biases 0 with their priors"
                          if start == "truth" else "the start-up alignment (IMU only; yaw "
                          + ("from the AHRS)" if al and al["heading"] == "ahrs" else "0: no heading reference)"))
    target_metrics(m, log, target, delay_s)
    m["contact_model"] = config.contact
    return _with_beside(res, beside)


def _with_beside(res: EvaluateResult, beside: EvaluateResult | None) -> EvaluateResult:
    """Put the truth-start figures of ``beside`` under ``metrics["truth_start"]``."""
    if beside is None:
        return res
    bm = beside.metrics
    sub = {k: v for k, v in bm.items() if k.startswith(_BESIDE_PREFIXES)}
    for mode in ("flying", "rolling"):
        if mode in bm:
            sub[mode] = bm[mode]
    sub["n_collision_updates_cio"] = bm["n_collision_updates_cio"]
    res.metrics["truth_start"] = sub
    return res
