"""Collision detection (8), event logic, and scoring against ground truth.

Observers + detector composed over a batch (``run_estimators``,
``estimator_params``, ``EstimatorConfig``...) live in ``cio_jax.pipeline``.

Public API (signatures in docs/observers.md)::

    score(outputs, truth, dt, *, early=0.05, late=0.3) -> dict
    episode_counts(outputs, truth, dt, ..., windows=None) -> dict of (E,) counts and sums (mergeable)
    count_windows(truth, dt, ...) -> CountWindows (the truth half, shared by several estimates)
    inputs_from_log(log, vehicle=None) -> (EstimatorInputs, dt)
    drag_velocity(log, cfg) -> (body velocity or None, why)   the velocity the drag model uses
    flight_mode, rolling_semantics, ModeRules        flight mode, ground gates (multirotor logs)
    check_thrust_model, flying_samples               does the thrust map fit the log?
    log_inputs, parse_terms, rotor_speeds            which terms of W the log supports
    auto_threshold, gated_events                     the threshold from the noise floor, gated events
"""

from cio_jax.detection._detector import (
    TERMS,
    DetectorConfig,
    DetectorOutput,
    DetectorParams,
    DetectorState,
    detector_init,
    detector_params,
    detector_step,
    evaluation_function,
)
from cio_jax.detection._log import drag_velocity, inputs_from_log, log_sample_time
from cio_jax.detection._mode import ModeRules, flight_mode, rolling_semantics
from cio_jax.detection._model_check import check_thrust_model, flying_samples
from cio_jax.detection._terms import log_inputs, parse_terms, rotor_speeds
from cio_jax.detection._threshold import auto_threshold, gated_events
from cio_jax.detection._score import CountWindows, count_windows, episode_counts, merge_gaps, per_event_hits, score

__all__ = [
    "TERMS", "CountWindows", "DetectorConfig", "DetectorOutput", "DetectorParams", "DetectorState",
    "detector_init", "detector_params", "detector_step", "evaluation_function",
    "count_windows", "drag_velocity", "episode_counts", "merge_gaps", "inputs_from_log", "log_sample_time",
    "per_event_hits", "score",
    # multirotor logs (docs/real-logs.md): flight mode and gates, the thrust-model check, terms, thresholds
    "ModeRules", "flight_mode", "rolling_semantics", "check_thrust_model", "flying_samples", "log_inputs",
    "parse_terms", "rotor_speeds", "auto_threshold", "gated_events",
]
