"""The pipeline layer: stages composed end to end (docs/architecture.md).

``detect``   episodes → observers (5a–5c, 7a–7c) → detector (8) → events, scores (``DetectResult``)
``detect_log`` a flight log → the same, with the terms, gate and threshold chosen from the log
``demo``     simulate wall collisions → detect → score → an HDF5 log
``evaluate_log`` log → events → CIO and IMU-only filters (``evaluate_ins``: the strapdown INS
from the alignment, the default; ``evaluate_ekf``: the robot_localization family) → scores
(``compare``) → ``EvaluateResult``

Used by the CLI (``cio detect``, ``cio evaluate``, ``cio demo``) and by the sweeps.
"""

from cio_jax.pipeline.estimators import (
    EstimatorConfig,
    EstimatorOutputs,
    EstimatorParams,
    EstimatorState,
    estimator_params,
    make_estimator,
    run_estimators,
)
from cio_jax.pipeline.detect import DetectOptions, detect, detect_log
from cio_jax.pipeline.demo import DEMO_SCENARIO, demo
from cio_jax.pipeline.results import MAX_EVENTS_LISTED
from cio_jax.pipeline.compare import (
    ACCEL_BIAS_PRIOR_STD,
    GYRO_BIAS_PRIOR_STD,
    STARTS,
    FilterPair,
    FilterRuns,
    ScoreTarget,
    run_cio_and_imu,
    score,
    score_target,
)
from cio_jax.pipeline.drag import (DRAG_CONTACT_MARGIN_S, DRAG_OPTIONS, DragSetup, drag_metrics, drag_setup,
                                  drag_setup_arrays)
from cio_jax.pipeline.events import (
    EVENT_SOURCES,
    EventChoice,
    check_delay,
    choose_events,
    delay_events,
    detector_events,
    events_from_truth,
    log_events,
)
from cio_jax.pipeline.evaluate import ESTIMATORS, EvaluateOptions, evaluate_log
from cio_jax.pipeline.evaluate_ekf import (
    EKF_PRESETS,
    EkfPreset,
    ekf_preset,
    evaluate_ekf_log,
    evaluation_config,
    initial_state,
)
from cio_jax.pipeline.evaluate_setup import FilterOptions, default_start, evaluate_filter, tuned_ins_config
from cio_jax.pipeline.evaluate_ins import (
    DEFAULT_AID_RATE_HZ,
    evaluate_ins_log,
    imu_limits,
    jit_ins_runner,
    resolve_aid,
    tilt_errors,
    truth_start,
)
from cio_jax.metrics import plot_evaluation
from cio_jax.pipeline.results import DetectResult, EvaluateResult, event_list
from cio_jax.pipeline.report import evaluation_text

__all__ = [
    "DetectResult", "EvaluateResult", "EVENT_SOURCES", "EstimatorConfig", "detect", "event_list",
    "EstimatorOutputs", "EstimatorParams", "EstimatorState",
    "estimator_params", "delay_events", "detector_events", "evaluate_log", "evaluation_config", "events_from_truth",
    "initial_state", "log_events", "make_estimator", "plot_evaluation",
    "run_estimators", "evaluate_ins_log", "truth_start", "evaluate_ekf_log", "ESTIMATORS", "STARTS",
]
__all__ += ["EKF_PRESETS", "EkfPreset", "ekf_preset"]
__all__ += ["DEMO_SCENARIO", "DetectOptions", "MAX_EVENTS_LISTED", "demo", "detect_log"]
__all__ += ["ACCEL_BIAS_PRIOR_STD", "GYRO_BIAS_PRIOR_STD", "FilterPair", "ScoreTarget", "run_cio_and_imu", "score",
            "score_target", "EventChoice", "check_delay", "choose_events", "EvaluateOptions", "DEFAULT_AID_RATE_HZ",
            "imu_limits", "jit_ins_runner", "resolve_aid", "tilt_errors", "FilterOptions", "default_start",
            "evaluate_filter", "tuned_ins_config"]
__all__ += ["evaluation_text"]
__all__ += ["DRAG_CONTACT_MARGIN_S", "DRAG_OPTIONS", "DragSetup", "FilterRuns", "drag_metrics", "drag_setup",
            "drag_setup_arrays"]
