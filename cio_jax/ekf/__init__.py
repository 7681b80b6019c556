"""robot_localization's 15-state EKF and the CIO collision pseudo-measurements
(paper §3.1, eq. (14), (15)).  See docs/ekf.md.

Public API::

    EkfConfig, EkfParams, EkfState, EkfInputs, EkfOutputs, UpdateInfo
    make_ekf(config) -> (init, step)        step(state, inputs, params) -> (state, outputs)
    run_filter(config, params, inputs, x0, P0) -> (final state, outputs over time)
    default_params(dtype, ...), ros_default_Q(dtype), imu_only(config)
    make_inputs(time, gyro, accel, attitude=None, collision=None, normal=None, dtype=None)
    kalman_update(x, P, innovation, H, R, mask, gate_sigmas, angle_rows=())
    transition(x, dt), transition_jacobian(x, dt), predict_cov(P, x, dt, Q)
    rot_from_rpy, rpy_from_quat, quat_from_rpy, gravity_body, wrap_angle
    simulate_model, simulate_bouncing, bouncing_log   model-matched synthetic data (labelled)
    run_batch(config, params, inputs, x0, P0)   E episodes, episode-minor fast path
    ros_yaml(params, P0=None, layout=), params_from_ros_yaml(text)   robot_localization YAML
    wheel_speed, wheel_speed_std             rolling wheel odometry from the encoders
    normal_velocity_stats                    what σ_n should be (truth at the update times)
    bias_Q, MOTION_MODELS, N_STATE_BIAS, STATE_NAMES_BIAS

The strapdown INS (error-state EKF, docs/ekf.md "The strapdown INS")::

    InsConfig, InsParams, InsState, InsInputs, InsOutputs, default_ins_params, ins_imu_only
    make_ins(config) -> (init, step); run_ins (one episode, scan), run_ins_batch (episode-minor)
    make_ins_inputs, decimate_aid
    InsConfig(drag="still-air"): the rotor-drag measurement; drag_mu_input, drag_body_per_mass,
    drag_prediction, DRAG_MODES, DRAG_GATE, DRAG_MODEL_STD; simulate_drag_flight (synthetic)
    AlignConfig, Alignment, align, align_log, still_samples, ekf_initial_state   start-up alignment

The measured evaluation preset of the robot_localization family (docs/ekf.md)::

    measured_q(time, gyro, accel, sensor_params) -> MeasuredQ   Q on rate/acceleration from the IMU
    measured_params(time, gyro, accel, dtype, ...)               its 21-state EkfParams

Evaluation on logs (events_from_truth, delay_events, detector_events, initial_state,
score, evaluate_log, evaluation_config: the filter ``cio evaluate`` runs) lives in
``cio_jax.pipeline``.
"""

from cio_jax.ekf._align import AlignConfig, Alignment, align, align_log, ekf_initial_state, still_samples
from cio_jax.ekf._config import (
    CONTACT_MODES, ROS_GRAVITY, EkfConfig, EkfInputs, EkfOutputs, EkfParams, EkfState, NodeCarry, bias_Q,
    default_params, imu_only, make_inputs, node_carry, ros_default_Q,
)
from cio_jax.ekf._contact_stats import normal_velocity_stats
from cio_jax.ekf._drag import drag_body_per_mass, drag_mu_input, drag_prediction
from cio_jax.ekf._filter import make_ekf, run_batch, run_filter
from cio_jax.ekf._ins import make_ins, run_ins, run_ins_batch
from cio_jax.ekf._ins_types import (
    AID_MODES, AID_RATE_HZ, DRAG_GATE, DRAG_MODEL_STD, DRAG_MODES, INS_NORMAL_MEAN, WIND_PRIOR_STD, WIND_RW, INS_QUAT, INS_VEL, InsConfig, InsInputs, InsOutputs, InsParams, InsState,
    decimate_aid, default_ins_params, ins_imu_only, make_ins_inputs,
)
from cio_jax.ekf._model import (
    ATT, MOTION_MODELS, N_STATE, N_STATE_BIAS, ROS_DEFAULT_Q_DIAG, STATE_NAMES, STATE_NAMES_BIAS, VEL, gravity_body,
    predict_cov, rot_from_rpy, transition, transition_jacobian, wrap_angle,
)
from cio_jax.ekf._node import node_schedule, with_node_schedule
from cio_jax.ekf._preset import (
    AHRS_AID_RATE_HZ, AHRS_AID_TILT_STD, AHRS_AID_YAW_STD, MeasuredQ, measured_params, measured_q,
)
from cio_jax.ekf._rosyaml import RosExport, params_from_ros_yaml, ros_export, ros_yaml
from cio_jax.ekf._synthetic import (bouncing_log, drag_flight_log, simulate_bouncing, simulate_drag_flight,
                                    simulate_model)
from cio_jax.ekf._update import UpdateInfo, kalman_update
from cio_jax.ekf._wheel import dilate_mask, wheel_speed, wheel_speed_std
from cio_jax.geometry import GRAVITY, quat_from_rpy, rpy_from_quat

__all__ = [
    "AID_MODES", "AID_RATE_HZ", "INS_NORMAL_MEAN", "INS_QUAT", "INS_VEL",
    "CONTACT_MODES", "EkfConfig", "EkfInputs", "EkfOutputs", "EkfParams", "EkfState", "UpdateInfo",
    "default_params", "imu_only", "make_ekf", "make_inputs", "ros_default_Q", "run_filter",
    "ATT", "VEL", "GRAVITY", "N_STATE", "ROS_DEFAULT_Q_DIAG", "STATE_NAMES", "gravity_body", "predict_cov",
    "quat_from_rpy", "rot_from_rpy", "rpy_from_quat", "transition", "transition_jacobian",
    "wrap_angle", "kalman_update", "simulate_bouncing", "simulate_model", "bouncing_log",
    "run_batch", "ros_yaml", "params_from_ros_yaml",
    "wheel_speed", "wheel_speed_std", "dilate_mask", "normal_velocity_stats", "bias_Q", "MOTION_MODELS",
    "N_STATE_BIAS", "STATE_NAMES_BIAS",
    "InsConfig", "InsInputs", "InsOutputs", "InsParams", "InsState", "decimate_aid", "default_ins_params",
    "ins_imu_only", "make_ins", "make_ins_inputs", "run_ins", "run_ins_batch",
    "AlignConfig", "Alignment", "align", "align_log", "ekf_initial_state", "still_samples",
    "NodeCarry", "ROS_GRAVITY", "node_carry", "node_schedule", "with_node_schedule", "ros_export", "RosExport",
    "DRAG_GATE", "DRAG_MODEL_STD", "DRAG_MODES", "WIND_PRIOR_STD", "WIND_RW", "drag_body_per_mass", "drag_mu_input", "drag_prediction",
    "simulate_drag_flight", "drag_flight_log",
    "AHRS_AID_RATE_HZ", "AHRS_AID_TILT_STD", "AHRS_AID_YAW_STD", "MeasuredQ", "measured_params", "measured_q",
]
