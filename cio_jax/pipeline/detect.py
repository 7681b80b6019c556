"""Detection end to end: on episodes (``detect``) and on a flight log (``detect_log``).

``detect(inputs, vehicle, settings, config)`` runs the observers (5a-5c, 7a-7c) and
the detector (8) over a batch of episodes and lists the events (and scores them
against the truth when given).  ``detect_log(log, vehicle=None, options=DetectOptions())``
is the whole of ``cio detect`` on a FlightLog: the terms of W from the log's contents,
flight mode and gate, thrust-model check and fallback, threshold, the high-g rule,
events, scores and (optionally) the flight stacks' crash detectors; ``cio evaluate
--events detector`` takes its events from it too.  Both return a ``DetectResult``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax import model
from cio_jax.detection import (
    DetectorConfig,
    ModeRules,
    auto_threshold,
    baselines,
    check_thrust_model,
    drag_velocity,
    evaluation_function,
    flight_mode,
    flying_samples,
    gated_events,
    log_inputs,
    log_sample_time,
    parse_terms,
    rolling_semantics,
    rotor_speeds,
    score,
)
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.geometry import GRAVITY
from cio_jax.model import VehicleParams
from cio_jax.observers import EstimatorInputs, ObserverConfig
from cio_jax.pipeline.estimators import (
    EstimatorConfig,
    EstimatorParams,
    estimator_params,
    run_estimators,
)
from cio_jax.pipeline.results import DetectResult, event_list, true_runs


def detect(inputs: EstimatorInputs, vehicle: VehicleParams, settings: EstimatorParams,
           config: EstimatorConfig = EstimatorConfig(), *, dt: float, truth=None, t0=None,
           runner=None) -> DetectResult:
    """Observers -> detector -> events on a batch of episodes.

    Args:
        inputs: the sensor data, arrays (E, T, ...).
        vehicle: the vehicle's traced parameters.
        settings: gains, time constants and thresholds.
        config: the static choices (observers' forms, the detector's terms).
        dt: sample time [s].
        truth: ``cio_jax.io.Truth`` or a dict with ``in_collision`` (E, T) (and the
            contact force, normal); the events are scored against it when given.
        t0: (E,) start time of each episode [s] (default 0).
        runner: the function that runs the estimators (default ``run_estimators``;
            entry points pass ``jax.jit(run_estimators, static_argnames="config")``).

    Returns:
        ``DetectResult`` with the outputs, events and scores (None without truth).
    """
    out = jax.device_get((runner or run_estimators)(inputs, vehicle, settings, config=config))
    scores = None
    has = truth.get("in_collision") if isinstance(truth, dict) else getattr(truth, "in_collision", None)
    if has is not None:
        scores = score(out, truth, dt, bandwidth=float(np.asarray(settings.observer.k_force)))
    return DetectResult(out, event_list(out, dt, t0), float(dt), scores, settings, config, t0)


# --------------------------------------------------------------------------- a log, end to end

_POSITIVE = ("threshold", "threshold_off", "wheel_weight", "highpass", "tau", "high_g_threshold")
_OPTIONAL = ("threshold", "threshold_off", "highpass")


@dataclasses.dataclass(frozen=True)
class DetectOptions:
    """The choices of ``detect_log`` (``cio detect``'s options), checked when made.

    Attributes:
        terms: ``"auto"``, ``"full"``, ``"lateral"`` or a comma-separated list of
            force, lateral, moment, wheel, highg (``cio_jax.detection.parse_terms``).
        threshold: detection threshold on sqrt(W) [N] (default: the log's rule,
            ``cio_jax.detection.auto_threshold``).
        threshold_off: release threshold [N] (default 0.7 x the threshold).
        min_duration: minimum event duration [s].
        wheel_weight: factor on the wheel-torque weight of W.
        wheel_form: ``"momentum"`` or ``"direct"`` wheel-torque estimate.
        highpass: high-pass time constant of the IMU-based estimates [s], or None.
        tau: pseudo-differentiator time constant [s].
        dtype: float dtype of the estimators (default: JAX's default float).
        high_g_at_ground_edges: the high-g rule stays on where W is gated at the
            ground's edges - while W settles after each take-off and as long again
            after W's gate opens, and in the first 0.25 s of each touchdown.
        high_g_threshold: the high-g rule's threshold on | |a| - g | [m/s^2].
        high_g_hold_s: how long the high-g rule holds an event [s].
        baselines: also run the flight stacks' crash detectors
            (``cio_jax.detection.baselines``) and summarise them.
        drag: ``"auto"``: subtract the vehicle's modelled aerodynamic drag from the
            force estimate before detection, with the log's velocity reference
            (``cio_jax.detection.drag_velocity``; none: not subtracted, said in the
            report); ``"off"``: never.

    Raises:
        ConfigError: (``field=`` the option) for a value out of its range.
    """

    terms: str = "auto"
    threshold: float | None = None
    threshold_off: float | None = None
    min_duration: float = 0.02
    wheel_weight: float = 1.0
    wheel_form: str = "momentum"
    highpass: float | None = None
    tau: float = 0.1
    dtype: object = None
    high_g_at_ground_edges: bool = True
    high_g_threshold: float = 2.0 * 9.80665   # [m/s^2] on | |a| - g |
    high_g_hold_s: float = 0.1
    baselines: bool = False
    drag: str = "auto"

    def __post_init__(self):
        for name in ("threshold", "threshold_off", "min_duration", "wheel_weight", "highpass", "tau",
                     "high_g_threshold", "high_g_hold_s"):
            v = getattr(self, name)
            if v is None and name in _OPTIONAL:
                continue
            positive = name in _POSITIVE
            ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                  and (v > 0 if positive else v >= 0))
            if not ok:
                raise ConfigError(f"expected a finite {'positive' if positive else 'non-negative'} number, "
                                  f"got {v!r}", field=name)
        if self.threshold is not None and self.threshold_off is not None and not self.threshold_off < self.threshold:
            raise ConfigError(f"expected less than the threshold = {self.threshold:g}, got {self.threshold_off:g}",
                              field="threshold_off")
        if self.drag not in ("auto", "off"):
            raise ConfigError(f"expected 'auto' or 'off', got {self.drag!r}", field="drag")
        if self.wheel_form not in ("momentum", "direct"):
            raise ConfigError(f"expected 'momentum' or 'direct', got {self.wheel_form!r}", field="wheel_form")
        parse_terms(self.terms)

    @property
    def term_request(self):
        """``cio_jax.detection.parse_terms(terms)``: what the detector is asked to use."""
        return parse_terms(self.terms)


def vehicle_config(vehicle, log) -> tuple:
    """The vehicle of a detection and how it was chosen.

    Args:
        vehicle: a VehicleConfig, a built-in name or TOML path, or None (the log's
            vehicle_toml, else the built-in Rollocopter).
        log: the FlightLog.

    Returns:
        (VehicleConfig, a label saying where it came from).

    Raises:
        ConfigError: (``field="vehicle"``) for anything else.
    """
    if vehicle is None:
        if getattr(log, "vehicle_toml", None):
            cfg = log.vehicle()
            return cfg, f"{cfg.name} (stored in the log)"
        return model.default(), "built-in rollocopter"
    if isinstance(vehicle, (str,)) or hasattr(vehicle, "__fspath__"):
        return model.load(vehicle), str(vehicle)
    if not hasattr(vehicle, "params") or not hasattr(vehicle, "has_wheels"):
        raise ConfigError(f"expected a VehicleConfig, a built-in name or a TOML path, got "
                          f"{type(vehicle).__name__}", field="vehicle")
    return vehicle, getattr(vehicle, "name", "vehicle")


def detect_log(log, vehicle=None, options: DetectOptions = DetectOptions(), *, vehicle_src: str | None = None,
               settings: EstimatorParams | None = None, runner=None) -> DetectResult:
    """``cio detect`` as a function, on any FlightLog the schema accepts.

    A Rollocopter log with encoders, a PX4/Betaflight/Crazyflie log with rotor PWM or
    speeds, or an IMU alone: choose the terms of W (8) from the log's contents, decide
    the flight mode (``cio_jax.detection.flight_mode``), run the observers and W, check
    the thrust model against the log (``check_thrust_model``) and, with
    ``terms="auto"``, fall back to the lateral force and the high-g rule when it does
    not fit; threshold (``auto_threshold``), gate, the high-g rule through the
    post-take-off settling, events, and scores when the log has ``/truth/in_collision``.

    Args:
        log: the ``cio_jax.io.FlightLog``.
        vehicle: a VehicleConfig, a built-in name or TOML path, or None (the log's
            vehicle_toml, else the built-in Rollocopter).
        options: ``DetectOptions``.
        vehicle_src: how the vehicle was chosen, for the report (default: said here).
        settings: observer gains and detector parameters to use instead of
            ``estimator_params`` (its thresholds are then used as given).
        runner: the function that runs the estimators (default ``run_estimators``;
            entry points pass ``jax.jit(run_estimators, static_argnames="config")``:
            one compile per log shape, which the lateral fallback reuses).

    Returns:
        ``DetectResult`` with the gated outputs, the events (each with its ``rule``
        and ``phase``), the choices and their reasons, and the scores.

    Raises:
        ConfigError: (``field=`` the option) for an option that cannot run: a release
            threshold above the threshold, a vehicle that is none.
        SchemaError: (``field=`` the dataset) for what the log lacks: the IMU, or the
            data a requested term needs.
    """
    o = options
    req = o.term_request
    cfg, src = vehicle_config(vehicle, log)
    vehicle_src = vehicle_src or src
    for name, x in (("/imu/accel", log.accel), ("/imu/gyro", log.gyro)):
        if x is None:
            raise SchemaError("missing from the log (needed by the observers)", field=name)
    dt = log_sample_time(log)
    dtype = o.dtype or jnp.result_type(float)
    vp = cfg.params() if dtype == jnp.float64 else type(cfg.params()).from_config(cfg, dtype=jnp.float32)
    rolling, _ = rolling_semantics(log, cfg)
    fixed = settings is not None
    if settings is None:
        settings = estimator_params(vp, dt, threshold_on=o.threshold or 1.0, threshold_off=o.threshold_off,
                                    min_duration=o.min_duration, tau_pd=o.tau, tau_hp=o.highpass if o.highpass else 1.0)
        w = settings.detector.weights * jnp.asarray([1.0, 1.0, o.wheel_weight], dtype)
        settings = settings._replace(detector=settings.detector._replace(weights=w))
    config = EstimatorConfig(observer=ObserverConfig(wheel_form=o.wheel_form, highpass=o.highpass is not None),
                             detector=DetectorConfig())   # W is formed below from the chosen terms
    run = runner or run_estimators
    weights = np.asarray(settings.detector.weights, np.float64)

    # rotor speeds as the thrust map gives them (None without rotor data): the flight
    # mode is inferred from them also when the force term runs lateral only
    n_map = None if rolling else rotor_speeds(log, cfg)[0]
    # the force estimate contains the aerodynamic drag: subtract the modelled drag where
    # the log has a velocity (docs/detection.md, "What the detector sees")
    v_drag, drag_note = drag_velocity(log, cfg) if o.drag == "auto" else (None, "drag not subtracted (drag off)")

    def one(lateral_reason, thrust_fits=True):
        inputs, choice = log_inputs(log, cfg, vehicle_src, dtype=dtype, requested_terms=req.w_terms,
                                    lateral=lateral_reason, rolling=rolling)
        if v_drag is not None:
            inputs = inputs._replace(velocity=jnp.asarray(v_drag, dtype))
        if cfg.has_drag and "force" in choice.terms:
            choice = dataclasses.replace(choice, reasons={**choice.reasons,
                                                          "force": f"{choice.reasons['force']}; {drag_note}"})
        n = None if choice.rotor_source == "none" or choice.lateral_force_only else np.asarray(inputs.rotor_speed)
        mode = flight_mode(log, cfg, n_map, dt, rolling=rolling, thrust_fits=thrust_fits)
        out = jax.device_get(run(inputs, vp, settings, config=config))
        W = np.asarray(evaluation_function(out.f_hat, out.m_hat, out.mw_hat, weights, choice.terms))
        out = out._replace(W=W.astype(np.asarray(out.W).dtype), sqrt_W=np.sqrt(W).astype(np.asarray(out.W).dtype))
        sw = np.asarray(out.sqrt_W)
        if not np.isfinite(sw).all():
            e, k = np.argwhere(~np.isfinite(sw))[0]
            raise ConfigError(f"sqrt(W): not finite at episode {e}, sample {k} (the observers' estimates; check the "
                              "log's IMU and rotor data and the vehicle config)")
        gate = mode.gate & choice.rotor_valid
        th = auto_threshold(sw, gate, dt, cfg.weight)
        return inputs, choice, n, mode, out, gate, th

    lateral_req = "terms='lateral': the thrust map not used" if req.lateral else None
    inputs, choice, n, mode, out, gate, th = one(lateral_req)
    if rolling:
        flying = gate & (np.asarray(log.mode) == 0)
    elif n is not None:
        flying = flying_samples(log, cfg, n, mode, choice.rotor_valid)
    else:
        flying = gate
    check = check_thrust_model(log, cfg, n, flying, th.floor,
                               valid=None if rolling or mode.source == "log" else choice.rotor_valid)
    fallback = None
    thrust_warning = None
    if req.kind == "auto" and check.fits is False:
        fallback = (check.detail + "; fell back to the terms that do not need the thrust map: the lateral force "
                    "and the high-g rule")
        inputs, choice, n, mode, out, gate, th = one("fallback: the thrust model does not fit this log", False)
    elif check.fits is False:
        # the user forced the thrust-map terms (--terms full, or a list with force/moment):
        # say what the detector sees with a map that does not fit
        mg = cfg.total_mass * GRAVITY
        fl = "" if th.floor is None else f", noise floor {th.floor:.3g} N = {100 * th.floor / mg:.0f} % of m g"
        thrust_warning = (f"terms={req.text!r}: the thrust-map terms kept on a log whose thrust model does not fit "
                          f"(terms='auto' would fall back to the lateral force and the high-g rule); with this map "
                          f"the detector sees the vehicle on the ground in {100 * mode.landed_fraction:.0f} % of "
                          f"samples (W off there){fl}: impacts may be missed or read as landed")
    det = settings.detector
    if o.threshold is not None:
        th_on, chosen_by = float(o.threshold), "options.threshold"
    elif fixed:
        th_on, chosen_by = float(np.asarray(det.threshold_on)), "the given settings"
    else:
        th_on, chosen_by = th.on, "default rule: " + th.rule
    if o.threshold_off is not None:
        th_off = float(o.threshold_off)
    elif fixed and o.threshold is None:
        th_off = float(np.asarray(det.threshold_off))
    else:
        th_off = 0.7 * th_on
    if th_off > th_on:
        raise ConfigError(f"expected <= the threshold ({th_on:g} N), got {th_off:g}", field="threshold_off")
    min_dur = float(np.asarray(det.min_duration)) if fixed else o.min_duration
    settings = settings._replace(detector=det._replace(threshold_on=jnp.asarray(th_on, dtype),
                                                       threshold_off=jnp.asarray(th_off, dtype)))
    w_ine, _, _ = gated_events(out.sqrt_W, gate, th_on, th_off, min_dur, dt)

    # the high-g rule: where W settles after take-off (always, unless switched off) and,
    # with the fallback or --terms ...,highg, over the whole flight (never on the ground)
    whole = fallback is not None or req.high_g
    edges = np.zeros_like(mode.landed)
    if o.high_g_at_ground_edges and mode.settling is not None:
        # settling, and as long again after W's gate opens (an impact that straddles the
        # opening leaves W above its threshold there: W needs a fresh crossing), and touchdowns
        k = max(1, int(round(mode.settle_s / dt)))
        after = np.zeros_like(mode.settling)
        for e, a, b in true_runs(np.asarray(mode.settling, bool)):
            after[e, b:b + k] = True
        edges = mode.settling | (after & ~mode.landed) | mode.touchdown
    hg_gate = (~mode.landed | edges) if whole else edges
    if rolling:
        hg_gate = np.zeros_like(mode.landed)
    hg = baselines.high_g(log.accel, dt, threshold=o.high_g_threshold, hold_s=o.high_g_hold_s, gate=hg_gate)
    hg_ine = np.asarray(hg.in_event, bool)
    where = ("off (rolling mode)" if rolling else "the whole flight" if whole
             else "take-off settling and touchdown" if o.high_g_at_ground_edges else "off")
    hg_info = {"where": where, "threshold_m_s2": o.high_g_threshold, "hold_s": o.high_g_hold_s,
               "rule": hg.rule, "samples_on": int(hg_ine.sum()),
               "reason": ("off: the log's /mode is rolling/flying (wheels and encoders): nothing is gated" if rolling else
                          f"used over {where} ({hg.rule}, held {o.high_g_hold_s:g} s; on the ground only in the "
                          f"first {ModeRules().touchdown_s:g} s of a touchdown)"
                          if where != "off" else "off")}

    ine = w_ine | hg_ine
    prev = np.concatenate([np.zeros_like(ine[:, :1]), ine[:, :-1]], axis=1)
    f = np.asarray(out.f_hat)
    nrm = np.where(ine[..., None], f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-300), 0.0)
    out = out._replace(in_event=ine, onset=ine & ~prev, offset=~ine & prev, normal_hat=nrm)

    t = np.asarray(log.time, np.float64)
    t0 = t[:, 0]
    events = event_list(out, dt, t0)
    for ev in events:
        e = ev["episode"]
        a = int(round((ev["onset_s"] - t0[e]) / dt))
        b = max(a + 1, int(round((ev["offset_s"] - t0[e]) / dt)))
        by = [r for r, m in (("W", w_ine), ("high-g", hg_ine)) if m[e, a:b].any()]
        ev["rule"] = "+".join(by)
        ev["phase"] = ("take-off settling" if mode.settling is not None and mode.settling[e, a] else
                       "touchdown" if mode.touchdown is not None and mode.touchdown[e, a] else "flight")
    metrics = None
    truth = log.truth
    if truth is not None and truth.in_collision is not None:
        metrics = score(out, truth, dt, bandwidth=float(np.asarray(settings.observer.k_force)))
    base = None
    if o.baselines:
        base = [baselines.summarize(b, dt, truth, t0) for b in baselines.run_baselines(log, gate=mode.gate)]
    return DetectResult(
        out, events, dt, metrics, settings, config, t0, time=t, vehicle=cfg, vehicle_src=vehicle_src, choice=choice,
        mode=mode, threshold=th, threshold_on=th_on, threshold_off=th_off, chosen_by=chosen_by, thrust_check=check,
        fallback=fallback, thrust_warning=thrust_warning,
        terms_request=req.text if isinstance(req.text, str) else str(req.text), high_g=hg_info, w_event=w_ine,
        hg_event=hg_ine, rolling=rolling, options=o, accel=np.asarray(log.accel, np.float64), baselines=base)
