"""Typed results of the pipeline (their JSON goes through ``cio_jax.jsonio``)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from cio_jax.jsonio import to_json


MAX_EVENTS_LISTED = 200   # events in a log's report (``DetectResult.to_dict``)
MAX_SPANS_LISTED = 200    # gated spans in a log's report


def event_list(outputs, dt: float, t0=None) -> list[dict[str, Any]]:
    """The declared events of detector outputs.

    Args:
        outputs: ``EstimatorOutputs`` (or anything with ``onset``, ``offset`` (E, T)
            bool, ``sqrt_W`` (E, T) and ``normal_hat`` (E, T, 3)).
        dt: sample time [s].
        t0: (E,) start time of each episode [s] (default 0).

    Returns:
        One dict per event, in episode then time order: ``episode``, ``onset_s``,
        ``offset_s``, ``peak_sqrt_W_N`` and ``normal`` (the estimated normal at the
        peak, body frame).
    """
    onset = np.asarray(outputs.onset, bool)
    offset = np.asarray(outputs.offset, bool)
    sw = np.asarray(outputs.sqrt_W)
    nrm = np.asarray(outputs.normal_hat)
    t0 = np.zeros(onset.shape[0]) if t0 is None else np.asarray(t0, float)
    events = []
    for e, k in zip(*np.nonzero(onset)):
        later = np.nonzero(offset[e, k + 1:])[0]
        end = k + 1 + later[0] if later.size else onset.shape[1]
        peak = k + int(np.argmax(sw[e, k:end]))
        events.append({"episode": int(e), "onset_s": float(t0[e] + k * dt), "offset_s": float(t0[e] + end * dt),
                       "peak_sqrt_W_N": float(sw[e, peak]), "normal": nrm[e, peak].tolist()})
    return events


def true_runs(mask) -> list[tuple[int, int, int]]:
    """The runs of True in an (E, T) mask.

    Args:
        mask: (E, T) bool.

    Returns:
        (episode, start, end) per run, end exclusive.
    """
    out = []
    for e in range(mask.shape[0]):
        d = np.diff(np.concatenate([[0], mask[e].astype(np.int8), [0]]))
        for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            out.append((e, int(a), int(b)))
    return out


@dataclasses.dataclass(frozen=True)
class DetectResult:
    """Observers -> detector -> events, and scores against the truth when there is one.

    ``pipeline.detect`` (episodes) fills the first block; ``pipeline.detect_log`` (a
    flight log) also the choices it made and their reasons (None otherwise).

    ``out``: the ``EstimatorOutputs`` (E, T, ...) (arrays, left out of the JSON); for
    a log, ``in_event``/``onset``/``offset``/``normal_hat`` after the gate and the
    high-g rule.  ``events``: ``event_list(out)`` (for a log with each event's
    ``rule`` and ``phase``).  ``scores``: ``cio_jax.detection.score`` against the
    truth, or None.  ``settings``/``config``: what ran (``EstimatorParams`` with the
    thresholds used, ``EstimatorConfig``).
    """

    out: Any = dataclasses.field(repr=False, compare=False)
    events: list[dict[str, Any]]
    dt: float
    scores: dict[str, Any] | None
    settings: Any = dataclasses.field(repr=False, compare=False)
    config: Any = None
    t0: Any = dataclasses.field(default=None, repr=False, compare=False)   # (E,) start time of each episode
    # --- the log workflow (``detect_log``) only
    time: Any = dataclasses.field(default=None, repr=False, compare=False)   # (E, T)
    vehicle: Any = None              # the VehicleConfig
    vehicle_src: str | None = None
    choice: Any = dataclasses.field(default=None, compare=False)   # TermChoice of the final run
    mode: Any = dataclasses.field(default=None, repr=False, compare=False)   # FlightMode
    threshold: Any = None            # Threshold (the rule's figure)
    threshold_on: float | None = None
    threshold_off: float | None = None
    chosen_by: str | None = None
    thrust_check: Any = None         # ThrustCheck (of the thrust-map run; not checked without rotor data)
    fallback: str | None = None      # why the lateral fallback ran, None if it did not
    thrust_warning: str | None = None  # terms forced on a log whose thrust model does not fit (else None)
    terms_request: str | None = None
    high_g: dict | None = None       # the high-g rule: where it ran, its threshold, samples
    w_event: Any = dataclasses.field(default=None, repr=False, compare=False)    # (E, T) bool: W's own events
    hg_event: Any = dataclasses.field(default=None, repr=False, compare=False)   # (E, T) bool: the high-g rule's
    rolling: bool = False
    options: Any = None              # DetectOptions
    accel: Any = dataclasses.field(default=None, repr=False, compare=False)      # (E, T, 3) specific force (plots)
    baselines: list | None = None    # the flight stacks' crash detectors (``DetectOptions.baselines``)

    @property
    def n_episodes(self) -> int:
        return int(np.shape(self.out.onset)[0])

    @property
    def n_steps(self) -> int:
        return int(np.shape(self.out.onset)[1])

    @property
    def terms(self) -> tuple:
        """The terms of W that ran."""
        return self.choice.terms if self.choice is not None else tuple(self.config.detector.terms)

    def gated_spans(self, limit: int = MAX_SPANS_LISTED) -> list[dict]:
        """Spans of a log where W may not declare events.

        Args:
            limit: at most this many spans.

        Returns:
            ``{"episode", "start_s", "end_s", "why"}`` per span, in time order: on the
            ground, touchdown, settling after take-off (the high-g rule stays on there),
            rotor data missing.  Empty for a ``detect`` result.
        """
        if self.mode is None:
            return []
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
            for e, a, b in true_runs(np.asarray(m, bool)):
                spans.append({"episode": e, "start_s": float(t[e, a]),
                              "end_s": float(t[e, b - 1] + self.dt), "why": why})
        spans.sort(key=lambda s: (s["episode"], s["start_s"]))
        return spans[:limit]

    def _settings_summary(self) -> dict[str, Any]:
        det = self.settings.detector
        return {"terms": list(self.config.detector.terms),
                "threshold_N": float(np.asarray(det.threshold_on)),
                "threshold_off_N": float(np.asarray(det.threshold_off)),
                "min_duration_s": float(np.asarray(det.min_duration)),
                "weights": np.asarray(det.weights).tolist(),
                "wheel_form": self.config.observer.wheel_form, "highpass": self.config.observer.highpass,
                "tau_pd_s": float(np.asarray(self.settings.observer.tau_pd))}

    def to_dict(self, max_events: int | None = None) -> dict[str, Any]:
        """The JSON-able report (``cio detect --json`` prints a log's, with the file and plots).

        Args:
            max_events: list at most this many events (default: all of a ``detect``
                result, ``MAX_EVENTS_LISTED`` of a log's).

        Returns:
            Episodes, samples, sample time, the settings, the events, and the scores as
            top-level keys; for a log also the terms used and why, the thrust-model
            check, the flight mode, the threshold and how it was chosen, the high-g
            rule, the gated spans and the baselines.
        """
        if self.mode is None:
            ev = self.events if max_events is None else self.events[:max_events]
            d = {"n_episodes": self.n_episodes, "n_steps": self.n_steps, "sample_time_s": self.dt,
                 "settings": self._settings_summary(), "n_events": len(self.events), "events": ev,
                 "events_truncated": len(ev) < len(self.events), "truth": self.scores is not None}
            if self.scores is not None:
                d.update(self.scores)
            return d
        max_events = MAX_EVENTS_LISTED if max_events is None else max_events
        det = self.settings.detector
        spans = self.gated_spans(limit=10**9)
        terms_used = {t: self.choice.reasons[t] for t in ("force", "moment", "wheel")}
        terms_used["high_g"] = self.high_g["reason"]
        o = self.options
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
                         "min_duration_s": o.min_duration, "wheel_form": o.wheel_form,
                         "weights": np.asarray(det.weights).tolist(),
                         "highpass_tau_s": o.highpass, "tau_pd_s": o.tau,
                         "float": str(np.asarray(self.out.sqrt_W).dtype)},
            "high_g": {k: v for k, v in self.high_g.items() if k != "reason"},
            "gated_spans": spans[:MAX_SPANS_LISTED],
            "gated_spans_truncated": len(spans) > MAX_SPANS_LISTED,
            "n_events": len(self.events),
            "events": self.events[:max_events],
            "events_truncated": len(self.events) > max_events,
            "truth": self.scores is not None,
        }
        if self.scores is not None:
            rep.update(self.scores)
        if self.baselines is not None:
            rep["baselines"] = self.baselines
        return rep

    def to_json(self, indent: int | None = 2) -> str:
        """``to_dict()`` as JSON (undefined numbers: null).

        Args:
            indent: JSON indentation.

        Returns:
            The JSON text.
        """
        return to_json(self, indent)


@dataclasses.dataclass(frozen=True)
class EvaluateResult:
    """What ``pipeline.evaluate_log`` returns (and ``evaluate_ekf_log``,
    ``evaluate_ins_log``, ``compare.score``).

    Attributes:
        metrics: the JSON-able numbers (``compare.score``: CIO and IMU-only velocity
            RMSE, drift, NEES/NIS; plus what was run).
        curves: arrays for ``cio_jax.metrics.plot_evaluation`` (left out of the JSON).
    """

    metrics: dict[str, Any]
    curves: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False, compare=False)

    #: why a metric is undefined (``null`` in the JSON), by key
    NULL_REASONS = {"vel_rmse_after_collision_cio": "no collision updates",
                    "vel_rmse_after_collision_imu": "no collision updates",
                    "vel_rmse_after_collision_ratio_cio_over_imu": "no collision updates"}

    def to_dict(self) -> dict[str, Any]:
        """The metrics as a dict.

        Returns:
            A shallow copy of ``metrics``.
        """
        return dict(self.metrics)

    def to_json(self, indent: int | None = 2) -> str:
        """The metrics as JSON through ``cio_jax.jsonio`` (undefined numbers ``null``,
        each explained under ``null_reasons``).

        Args:
            indent: JSON indentation (``None``: one line).

        Returns:
            The JSON text (``cio evaluate --json`` prints it).
        """
        return to_json(self, indent, reasons=dict(self.NULL_REASONS))

    def as_plot_input(self) -> dict[str, Any]:
        """The ``{"metrics", "curves"}`` dict ``cio_jax.metrics.plot_evaluation`` reads.

        Returns:
            ``{"metrics": metrics, "curves": curves}``.
        """
        return {"metrics": self.metrics, "curves": self.curves}
