"""Collision detection (8), event logic, and scoring against ground truth.

Observers + detector composed over a batch (``run_estimators``,
``default_settings``, ``EstimatorConfig``...) live in ``cio_jax.pipeline``.

Public API (signatures in docs/observers.md)::

    score(outputs, truth, dt, *, early=0.05, late=0.3) -> dict
    episode_counts(outputs, truth, dt, ..., windows=None) -> dict of (E,) counts and sums (mergeable)
    count_windows(truth, dt, ...) -> CountWindows (the truth half, shared by several estimates)
    inputs_from_log(log, vehicle=None) -> (EstimatorInputs, dt)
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
from cio_jax.detection._log import inputs_from_log, log_sample_time
from cio_jax.detection._score import CountWindows, count_windows, episode_counts, merge_gaps, per_event_hits, score
from cio_jax.observers._run import EstimatorInputs

__all__ = [
    "TERMS", "CountWindows", "DetectorConfig", "DetectorOutput", "DetectorParams", "DetectorState",
    "EstimatorInputs", "detector_init", "detector_params", "detector_step", "evaluation_function",
    "count_windows", "episode_counts", "merge_gaps", "inputs_from_log", "log_sample_time", "per_event_hits", "score",
]
