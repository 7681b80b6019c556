"""``run_estimators``: all observers + the detector over a batch of episodes.

The entry points for ``cio detect``, ``cio demo`` and the EKF::

    run_estimators(inputs: EstimatorInputs, params: VehicleParams,
                   settings: EstimatorSettings, config: EstimatorConfig = EstimatorConfig())
        -> EstimatorOutputs   # f_hat (E,T,3), m_hat (E,T,3), mw_hat (E,T,2), W (E,T), ...

Not jitted here (CONVENTIONS.md): callers jit once with ``config`` static, e.g.
``jax.jit(run_estimators, static_argnames="config")``; ``settings`` and ``params``
are traced, so new gains or thresholds reuse the compiled function.

``detect_log(log, vehicle=None, options=DetectOptions()) -> LogDetection`` is the
whole of ``cio detect`` on a FlightLog (terms from the log's contents, flight mode and
gate, thrust-model check and fallback, threshold, the high-g rule, events, scores);
``cio evaluate --events detector`` takes its events from it too.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.detection import DetectorConfig, DetectorParams, DetectorState, detector_params, detector_step
from cio_jax.model import VehicleParams, input_wrench
from cio_jax.observers import (
    EstimatorInputs,
    Observer,
    ObserverConfig,
    ObserverOutput,
    ObserverParams,
    ObserverSample,
    ObserverState,
    make_observer,
    observer_params,
    start_increment,
)


class EstimatorSettings(NamedTuple):
    observer: ObserverParams   # gains, time constants, T_s (its ``vehicle`` is replaced by ``params``)
    detector: DetectorParams   # weights, thresholds, minimum duration


def default_settings(vehicle: VehicleParams, dt=0.01, *, threshold_on=2.0, threshold_off=None,
                     min_duration=0.02, **observer_kw) -> EstimatorSettings:
    return EstimatorSettings(observer_params(vehicle, dt, **observer_kw),
                             detector_params(vehicle, threshold_on, threshold_off, min_duration))


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    observer: ObserverConfig = ObserverConfig()
    detector: DetectorConfig = DetectorConfig()


class EstimatorOutputs(NamedTuple):
    f_hat: jnp.ndarray       # (E, T, 3) body: (5a) flying, (7a, 7b) rolling
    m_hat: jnp.ndarray       # (E, T, 3) body: (5b) flying, (7c) rolling
    mw_hat: jnp.ndarray      # (E, T, 2) (5c)
    W: jnp.ndarray           # (E, T) [N^2] (8)
    sqrt_W: jnp.ndarray      # (E, T) [N]
    in_event: jnp.ndarray    # (E, T) bool
    onset: jnp.ndarray       # (E, T) bool
    offset: jnp.ndarray      # (E, T) bool
    normal_hat: jnp.ndarray  # (E, T, 3) unit while in an event, else 0
    observers: ObserverOutput  # every observer's output, (E, T, ...)


class EstimatorState(NamedTuple):
    observer: ObserverState
    detector: DetectorState


def make_estimator(config: EstimatorConfig = EstimatorConfig()) -> Observer:
    """Observers + detector as one ``(init, step)``; ``params`` is ``EstimatorSettings``
    (with the vehicle inside ``settings.observer.vehicle``)."""
    obs = make_observer(config.observer)
    terms = config.detector.terms

    def init(sample, settings: EstimatorSettings):
        dtype = sample.accel.dtype
        return EstimatorState(obs.init(sample, settings.observer),
                              DetectorState(jnp.asarray(False), jnp.zeros((), dtype), jnp.asarray(False)))

    def step(s: EstimatorState, sample, settings: EstimatorSettings):
        so, o = obs.step(s.observer, sample, settings.observer)
        sd, d = detector_step(s.detector, o.f_hat, o.m_hat, o.mw_hat, settings.detector, settings.observer.dt, terms)
        return EstimatorState(so, sd), (o, d)

    return Observer(init, step)


def run_estimators(inputs: EstimatorInputs, params: VehicleParams, settings: EstimatorSettings,
                   config: EstimatorConfig = EstimatorConfig()) -> EstimatorOutputs:
    """Run every observer and the detector over E episodes of T samples.

    ``inputs`` arrays are (E, T, ...); ``params`` the vehicle (it replaces
    ``settings.observer.vehicle``).  Float dtype follows ``inputs.accel``.
    """
    settings = settings._replace(observer=settings.observer._replace(vehicle=params))
    est = make_estimator(config)
    dtype = inputs.accel.dtype
    scale = jnp.asarray(2.0 * math.pi, dtype) / jnp.asarray(inputs.counts_per_rev, dtype)

    def sample_of(raw, c_prev):
        # Encoder increments from the integer counts (exact), rotor wrench (1-2): formed
        # inside the scan so that no (E, T, ...) intermediate is materialised.
        accel, gyro, counts, n, mode = raw
        dtheta = (counts - c_prev).astype(dtype) * scale
        f_in, m_in = input_wrench(params, n.astype(dtype))
        return ObserverSample(accel, gyro, dtheta, f_in, m_in, mode.astype(jnp.int32))

    def episode(raw):
        first = jax.tree_util.tree_map(lambda x: x[0], raw)
        d0 = start_increment(raw[2], inputs.counts_per_rev, dtype, raw[1][:, 1], settings.observer.dt)  # logged rate
        s0 = sample_of(first, first[2])._replace(dtheta=d0)
        carry0 = (est.init(s0, settings), first[2], jnp.asarray(True))

        def body(carry, x):
            c, c_prev, is_first = carry
            s = sample_of(x, c_prev)
            c, y = est.step(c, s._replace(dtheta=jnp.where(is_first, d0, s.dtheta)), settings)
            return (c, x[2], jnp.asarray(False)), y

        _, (o, d) = jax.lax.scan(body, carry0, raw)
        return o, d

    raw = (inputs.accel, inputs.gyro, jnp.asarray(inputs.counts), inputs.rotor_speed, jnp.asarray(inputs.mode))
    o, d = jax.vmap(episode)(raw)
    return EstimatorOutputs(o.f_hat, o.m_hat, o.mw_hat, d.W, d.sqrt_W, d.in_event, d.onset, d.offset,
                            d.normal_hat, o)


def detect(inputs: EstimatorInputs, vehicle: VehicleParams, settings: EstimatorSettings,
           config: EstimatorConfig = EstimatorConfig(), *, dt: float, truth=None, t0=None,
           runner=None):
    """Observers → detector → events (and scores against ``truth`` when given) as a
    ``DetectResult``.  ``runner`` defaults to ``run_estimators``; entry points pass
    ``jax.jit(run_estimators, static_argnames="config")``."""
    import numpy as np

    from cio_jax.detection import score
    from cio_jax.pipeline.results import DetectResult, event_list

    out = jax.device_get((runner or run_estimators)(inputs, vehicle, settings, config=config))
    scores = None
    has = truth.get("in_collision") if isinstance(truth, dict) else getattr(truth, "in_collision", None)
    if has is not None:
        scores = score(out, truth, dt, bandwidth=float(np.asarray(settings.observer.k_force)))
    det = settings.detector
    summary = {"terms": list(config.detector.terms),
               "threshold_N": float(np.asarray(det.threshold_on)),
               "threshold_off_N": float(np.asarray(det.threshold_off)),
               "min_duration_s": float(np.asarray(det.min_duration)),
               "weights": np.asarray(det.weights).tolist(),
               "wheel_form": config.observer.wheel_form, "highpass": config.observer.highpass,
               "tau_pd_s": float(np.asarray(settings.observer.tau_pd))}
    E, T = np.asarray(out.onset).shape
    return DetectResult(E, T, float(dt), summary, event_list(out, dt, t0), scores, out)


# --------------------------------------------------------------------------- a log, end to end

MAX_SPANS_LISTED = 200


@dataclasses.dataclass(frozen=True)
class DetectOptions:
    """What ``cio detect`` takes on its command line (``detect_log``).

    ``terms``: ``"auto"``, ``"full"``, ``"lateral"`` or a comma-separated list of
    force, lateral, moment, wheel, highg (``cio_jax.detection._terms.parse_terms``);
    ``threshold``/``threshold_off`` [N] on sqrt(W) (default: the log's rule,
    ``_threshold.auto_threshold``); ``high_g_at_ground_edges``: the high-g rule stays on
    where W is gated at the ground's edges - while W settles after each take-off and
    as long again after W's gate opens, and in the first 0.25 s of each touchdown
    (default on)."""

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


@dataclasses.dataclass
class LogDetection:
    """``detect_log``'s result: the gated outputs, events, the choices and their reasons."""

    out: EstimatorOutputs           # in_event/onset/offset/normal_hat after the gate and the high-g rule
    events: list                    # event_list(...) with each event's "rule"
    dt: float
    t0: object                      # (E,) start time of each episode
    time: object                    # (E, T)
    cfg: object                     # the VehicleConfig
    vehicle_src: str
    choice: object                  # TermChoice of the final run
    mode: object                    # FlightMode
    threshold: object               # Threshold (the rule's figure)
    threshold_on: float
    threshold_off: float
    chosen_by: str
    settings: EstimatorSettings
    thrust_check: object            # ThrustCheck (of the thrust-map run; not checked without rotor data)
    fallback: str | None            # why the lateral fallback ran, None if it did not
    thrust_warning: str | None      # terms forced on a log whose thrust model does not fit (else None)
    terms_request: str
    high_g: dict                    # the high-g rule: where it ran, its threshold, samples
    w_event: object                 # (E, T) bool: W's own events
    hg_event: object                # (E, T) bool: the high-g rule's events
    metrics: dict | None
    rolling: bool
    options: DetectOptions
    accel: object = None            # (E, T, 3) the log's specific force (plots)

    @property
    def terms(self) -> tuple:
        return self.choice.terms

    def gated_spans(self, limit: int = MAX_SPANS_LISTED) -> list[dict]:
        """Spans where W may not declare events: on the ground, settling after take-off
        (the high-g rule stays on there), rotor data missing."""
        spans = []
        settling = self.mode.settling if self.mode.settling is not None else np.zeros_like(self.mode.landed)
        hg = " (high-g rule on)" if self.options.high_g_at_ground_edges and not self.rolling else ""
        td = self.mode.touchdown if self.mode.touchdown is not None else np.zeros_like(self.mode.landed)
        masks = [("on the ground", self.mode.landed & ~td), ("touchdown" + hg, td),
                 ("settling after take-off" + hg, settling)]
        if self.choice.rotor_source != "none" and not self.choice.lateral_force_only:
            masks.append(("no rotor data", ~np.asarray(self.choice.rotor_valid, bool) & ~self.mode.landed))
        t = np.asarray(self.time)
        for why, m in masks:
            for e, a, b in _runs(np.asarray(m, bool)):
                spans.append({"episode": e, "start_s": float(t[e, a]),
                              "end_s": float(t[e, b - 1] + self.dt), "why": why})
        spans.sort(key=lambda s: (s["episode"], s["start_s"]))
        return spans[:limit]

    def report(self) -> dict:
        """The JSON report ``cio detect --json`` prints (without file and plots)."""
        import numpy as np

        det = self.settings.detector
        spans = self.gated_spans(limit=10**9)
        terms_used = {t: self.choice.reasons[t] for t in ("force", "moment", "wheel")}
        terms_used["high_g"] = self.high_g["reason"]
        rep = {
            "n_episodes": int(np.asarray(self.time).shape[0]), "n_steps": int(np.asarray(self.time).shape[1]),
            "sample_time_s": self.dt, "vehicle": self.vehicle_src,
            "terms_request": self.terms_request,
            "terms_used": terms_used,
            "thrust_model": self.thrust_check.as_dict(),
            "fallback": self.fallback,
            "thrust_model_warning": self.thrust_warning,
            "flight_mode": self.mode.as_dict(),
            "threshold": {**self.threshold.as_dict(), "used_N": self.threshold_on, "chosen_by": self.chosen_by},
            "settings": {"terms": list(self.terms), "high_g_rule": self.high_g["where"],
                         "threshold_N": self.threshold_on, "threshold_off_N": self.threshold_off,
                         "min_duration_s": self.options.min_duration, "wheel_form": self.options.wheel_form,
                         "weights": np.asarray(det.weights).tolist(),
                         "highpass_tau_s": self.options.highpass, "tau_pd_s": self.options.tau,
                         "float": str(np.asarray(self.out.sqrt_W).dtype)},
            "high_g": {k: v for k, v in self.high_g.items() if k != "reason"},
            "gated_spans": spans[:MAX_SPANS_LISTED],
            "gated_spans_truncated": len(spans) > MAX_SPANS_LISTED,
            "n_events": len(self.events),
            "events": self.events[:MAX_EVENTS_LISTED],
            "events_truncated": len(self.events) > MAX_EVENTS_LISTED,
            "truth": self.metrics is not None,
        }
        if self.metrics is not None:
            rep.update(self.metrics)
        return rep


MAX_EVENTS_LISTED = 200


def _runs(mask):
    """(episode, start, end) of each run of True in an (E, T) mask (end exclusive)."""
    import numpy as np

    out = []
    for e in range(mask.shape[0]):
        d = np.diff(np.concatenate([[0], mask[e].astype(np.int8), [0]]))
        for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            out.append((e, int(a), int(b)))
    return out


def _vehicle_config(vehicle, log):
    from cio_jax import model

    if vehicle is None:
        if getattr(log, "vehicle_toml", None):
            cfg = log.vehicle()
            return cfg, f"{cfg.name} (stored in the log)"
        return model.default(), "built-in rollocopter"
    if isinstance(vehicle, (str,)) or hasattr(vehicle, "__fspath__"):
        return model.load(vehicle), str(vehicle)
    if not hasattr(vehicle, "params") or not hasattr(vehicle, "has_wheels"):
        from cio_jax.errors import ConfigError

        raise ConfigError(f"vehicle: expected a VehicleConfig, a built-in name or a TOML path, got "
                          f"{type(vehicle).__name__}")
    return vehicle, getattr(vehicle, "name", "vehicle")


def detect_log(log, vehicle=None, options: DetectOptions = DetectOptions(), *, vehicle_src: str | None = None,
               settings: EstimatorSettings | None = None, runner=None) -> LogDetection:
    """``cio detect`` as a function: on any FlightLog the schema accepts (a Rollocopter
    log with encoders, a PX4/Betaflight/Crazyflie log with rotor PWM or speeds, or an
    IMU alone), choose the terms of W (8) from the log's contents, decide the flight
    mode (``_mode``), run the observers and W, check the thrust model against the
    log (``_model_check``) and, with ``terms="auto"``, fall back to the lateral force
    and the high-g rule when it does not fit; threshold (``_threshold``), gate, the
    high-g rule through the post-take-off settling, events, and scores when the log
    has ``/truth/in_collision``.

    ``vehicle``: a VehicleConfig, a built-in name or TOML path, or None (the log's
    vehicle_toml, else the built-in Rollocopter).  ``settings``: observer gains and
    detector parameters to use instead of ``default_settings`` (its thresholds are
    then used as given).  ``runner`` defaults to ``run_estimators``; entry points pass
    ``jax.jit(run_estimators, static_argnames="config")`` (one compile per log shape:
    the lateral fallback reuses it).  Raises ``CioError`` subclasses naming the field."""
    import numpy as np

    from cio_jax import detection
    from cio_jax.detection import (ModeRules, auto_threshold, check_thrust_model, flight_mode, flying_samples,
                                   gated_events, log_inputs, parse_terms, rolling_semantics, rotor_speeds)
    from cio_jax.detection.baselines import high_g as high_g_rule
    from cio_jax.errors import ConfigError
    from cio_jax.pipeline.results import event_list

    o = options
    import math

    for name, v, lo in (("threshold", o.threshold, "positive"), ("threshold_off", o.threshold_off, "positive"),
                        ("min_duration", o.min_duration, "nonneg"), ("wheel_weight", o.wheel_weight, "positive"),
                        ("highpass", o.highpass, "positive"), ("tau", o.tau, "positive"),
                        ("high_g_threshold", o.high_g_threshold, "positive"), ("high_g_hold_s", o.high_g_hold_s, "nonneg")):
        if v is None and name in ("threshold", "threshold_off", "highpass"):
            continue
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 if lo == "positive" else v >= 0)
        if not ok:
            raise ConfigError(f"{name}: expected a finite {'positive' if lo == 'positive' else 'non-negative'} number, "
                              f"got {v!r}")
    if o.wheel_form not in ("momentum", "direct"):
        raise ConfigError(f"wheel_form: expected 'momentum' or 'direct', got {o.wheel_form!r}")
    req = parse_terms(o.terms)
    cfg, src = _vehicle_config(vehicle, log)
    vehicle_src = vehicle_src or src
    for name, x in (("/imu/accel", log.accel), ("/imu/gyro", log.gyro)):
        if x is None:
            from cio_jax.errors import SchemaError

            raise SchemaError(f"{name}: missing from the log (needed by the observers)")
    dt = detection.log_sample_time(log)
    dtype = o.dtype or jnp.result_type(float)
    vp = cfg.params() if dtype == jnp.float64 else type(cfg.params()).from_config(cfg, dtype=jnp.float32)
    rolling, _ = rolling_semantics(log, cfg)
    fixed = settings is not None
    if settings is None:
        settings = default_settings(vp, dt, threshold_on=o.threshold or 1.0, threshold_off=o.threshold_off,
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

    def one(lateral_reason, thrust_fits=True):
        inputs, choice = log_inputs(log, cfg, vehicle_src, dtype=dtype, requested_terms=req.w_terms,
                                    lateral=lateral_reason, rolling=rolling)
        n = None if choice.rotor_source == "none" or choice.lateral_force_only else np.asarray(inputs.rotor_speed)
        mode = flight_mode(log, cfg, n_map, dt, rolling=rolling, thrust_fits=thrust_fits)
        out = jax.device_get(run(inputs, vp, settings, config=config))
        W = np.asarray(detection.evaluation_function(out.f_hat, out.m_hat, out.mw_hat, weights, choice.terms))
        out = out._replace(W=W.astype(np.asarray(out.W).dtype), sqrt_W=np.sqrt(W).astype(np.asarray(out.W).dtype))
        sw = np.asarray(out.sqrt_W)
        if not np.isfinite(sw).all():
            e, k = np.argwhere(~np.isfinite(sw))[0]
            raise ConfigError(f"sqrt(W): not finite at episode {e}, sample {k} (the observers' estimates; check the "
                              "log's IMU and rotor data and the vehicle config)")
        gate = mode.gate & choice.rotor_valid
        th = auto_threshold(sw, gate, dt, cfg.weight)
        return inputs, choice, n, mode, out, gate, th

    lateral_req = "--terms lateral: the thrust map not used" if req.lateral else None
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
        from cio_jax.model.rotors import GRAVITY

        mg = cfg.total_mass * GRAVITY
        fl = "" if th.floor is None else f", noise floor {th.floor:.3g} N = {100 * th.floor / mg:.0f} % of m g"
        thrust_warning = (f"--terms {req.text}: the thrust-map terms kept on a log whose thrust model does not fit "
                          f"(--terms auto would fall back to the lateral force and the high-g rule); with this map "
                          f"the detector sees the vehicle on the ground in {100 * mode.landed_fraction:.0f} % of "
                          f"samples (W off there){fl}: impacts may be missed or read as landed")
    det = settings.detector
    if o.threshold is not None:
        th_on, chosen_by = float(o.threshold), "--threshold"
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
        raise ConfigError(f"threshold_off: expected <= the threshold ({th_on:g} N), got {th_off:g}")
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
        for e, a, b in _runs(np.asarray(mode.settling, bool)):
            after[e, b:b + k] = True
        edges = mode.settling | (after & ~mode.landed) | mode.touchdown
    hg_gate = (~mode.landed | edges) if whole else edges
    if rolling:
        hg_gate = np.zeros_like(mode.landed)
    hg = high_g_rule(log.accel, dt, threshold=o.high_g_threshold, hold_s=o.high_g_hold_s, gate=hg_gate)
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
        metrics = detection.score(out, truth, dt, bandwidth=float(np.asarray(settings.observer.k_force)))
    return LogDetection(out, events, dt, t0, t, cfg, vehicle_src, choice, mode, th, th_on, th_off, chosen_by,
                        settings, check, fallback, thrust_warning, req.text if isinstance(req.text, str) else str(req.text),
                        hg_info, w_ine, hg_ine, metrics, rolling, o, np.asarray(log.accel, np.float64))
