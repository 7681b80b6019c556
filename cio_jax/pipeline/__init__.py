"""The pipeline layer: stages composed end to end (docs/architecture.md).

``detect``   episodes → observers (5a–5c, 7a–7c) → detector (8) → events, scores (``DetectResult``)
``detect_log`` a flight log → the same, with the terms, gate and threshold chosen from the log
``demo``     simulate wall collisions → detect → score → an HDF5 log
``evaluate`` log → CIO and IMU-only EKFs → scores
``evaluate_ins`` log → alignment → CIO and IMU-only strapdown INS → the same scores

Used by the CLI (``cio detect``, ``cio evaluate``, ``cio demo``) and by the sweeps.
"""

from cio_jax.pipeline.estimators import (
    EstimatorConfig,
    EstimatorOutputs,
    EstimatorSettings,
    EstimatorState,
    default_settings,
    make_estimator,
    run_estimators,
)
from cio_jax.pipeline.detect import DetectOptions, detect, detect_log
from cio_jax.pipeline.demo import DEMO_SCENARIO, demo
from cio_jax.pipeline.results import MAX_EVENTS_LISTED
from cio_jax.pipeline.evaluate import (
    EKF_PRESETS,
    ESTIMATORS,
    EVENT_SOURCES,
    EkfPreset,
    STARTS,
    delay_events,
    detector_events,
    evaluate,
    ekf_preset,
    evaluate_ekf_log,
    evaluate_log,
    evaluation_config,
    events_from_truth,
    initial_state,
    log_events,
    metrics_json,
)
from cio_jax.pipeline.evaluate_ins import evaluate_ins_log, truth_start
from cio_jax.metrics import plot_evaluation
from cio_jax.pipeline.results import DetectResult, EvaluateResult, event_list

__all__ = [
    "DetectResult", "EvaluateResult", "EVENT_SOURCES", "EstimatorConfig", "detect", "evaluate", "event_list",
    "EstimatorOutputs", "EstimatorSettings", "EstimatorState",
    "default_settings", "delay_events", "detector_events", "evaluate_log", "evaluation_config", "events_from_truth",
    "initial_state", "log_events", "make_estimator", "metrics_json", "plot_evaluation",
    "run_estimators", "evaluate_ins_log", "truth_start", "evaluate_ekf_log", "ESTIMATORS", "STARTS",
]
__all__ += ["EKF_PRESETS", "EkfPreset", "ekf_preset"]
__all__ += ["DEMO_SCENARIO", "DetectOptions", "MAX_EVENTS_LISTED", "demo", "detect_log"]
