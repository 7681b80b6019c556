"""Collision detection (8), event logic, and scoring against ground truth.

Public API (signatures in docs/observers.md)::

    run_estimators(inputs, params, settings, config=EstimatorConfig()) -> EstimatorOutputs
    default_settings(vehicle, dt=0.01, ...) -> EstimatorSettings
    score(outputs, truth, dt, *, early=0.05, late=0.3) -> dict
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
from cio_jax.detection._run import (
    EstimatorConfig,
    EstimatorOutputs,
    EstimatorSettings,
    EstimatorState,
    default_settings,
    make_estimator,
    run_estimators,
)
from cio_jax.detection._score import per_event_hits, score
from cio_jax.observers._run import EstimatorInputs

__all__ = [
    "TERMS", "DetectorConfig", "DetectorOutput", "DetectorParams", "DetectorState", "EstimatorConfig",
    "EstimatorInputs", "EstimatorOutputs", "EstimatorSettings", "EstimatorState", "default_settings",
    "detector_init", "detector_params", "detector_step", "evaluation_function", "inputs_from_log",
    "log_sample_time", "make_estimator", "per_event_hits", "run_estimators", "score",
]
