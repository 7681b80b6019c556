"""``pipeline.evaluation_text``: the table ``cio evaluate`` prints, on small hand-made results
(no filter run): the header, the estimator line, the rows, the per-mode rows, the footnotes of
undefined cells, the truth-start columns and the reference lines."""

from __future__ import annotations

import math

from cio_jax.jsonio import Undefined
from cio_jax.pipeline import EvaluateResult, evaluation_text


def _ins_metrics(**kw):
    m = {"n_episodes": 2, "n_steps": 400, "events": "truth", "contact_model": "normal",
         "n_collision_updates_cio": 7, "estimator": "ins", "attitude_aid": "none", "ground_constraint": True,
         "wheel_odometry": False, "initial_state": "the truth at the first sample",
         "vel_rmse_cio": 0.1, "vel_rmse_imu": 0.25,
         "vel_rmse_after_collision_cio": None, "vel_rmse_after_collision_imu": None,
         "vel_drift_rate_cio": -0.0067, "vel_drift_rate_imu": math.nan,
         "tilt_rms_deg_cio": Undefined("no attitude"), "tilt_rms_deg_imu": None,
         "rolling": {"vel_rmse_cio": 0.2, "vel_rmse_imu": None},
         "vel_nees_bounds": [0.619, 7.225], "plots": ["out/drift.png"]}
    m.update(kw)
    return m


def test_ins_table_rows_footnotes_and_bounds():
    text = evaluation_text(EvaluateResult(_ins_metrics()), "log.h5", events_option="truth", wheelless=True)
    assert text.split("\n") == [
        "log.h5: 2 episodes x 400 samples, events from truth, contact model normal, 7 collision updates",
        "estimator: strapdown INS (error-state EKF, IMU as the input, biases estimated), attitude aid none, "
        "ground constraint on, wheel odometry off",
        "start: the truth at the first sample",
        " " * 40 + "       CIO  IMU only",
        "velocity RMSE [m/s]                         0.1000    0.2500",
        "  within 1 s after collisions              n/a [1]   n/a [1]",
        "drift rate [m/s per s]                     -0.0067   n/a [2]",
        "tilt error RMS [deg]                       n/a [3]   n/a [2]",
        "on the ground velocity RMSE                 0.2000   n/a [4]",
        "  [1] n/a (no collision updates)",
        "  [2] n/a (undefined)",
        "  [3] n/a (no attitude)",
        "  [4] n/a (no samples)",
        "NEES 95 % bounds for the average of 2 episodes: [0.619, 7.225]",
        "wrote out/drift.png",
    ]
    # a vehicle with wheels keeps the mode's name; no trailing newline
    text = evaluation_text(EvaluateResult(_ins_metrics()), "log.h5", events_option="truth", wheelless=False)
    assert "\nrolling velocity RMSE " in text and not text.endswith("\n")


def test_truth_start_columns_share_footnotes():
    ts = {"vel_rmse_cio": 0.05, "vel_rmse_imu": None}
    m = _ins_metrics(truth_start=ts, vel_drift_rate_imu=0.3, tilt_rms_deg_cio=0.4, tilt_rms_deg_imu=1.5, rolling={"vel_rmse_cio": 0.2,
                                                                                               "vel_rmse_imu": 0.3})
    lines = evaluation_text(EvaluateResult(m), "x.h5", events_option="none").split("\n")
    assert lines[3] == " " * 40 + "aligned start (default)  truth start (study)"
    assert lines[4] == " " * 40 + "       CIO  IMU only        CIO  IMU only"
    assert lines[5] == "velocity RMSE [m/s]                         0.1000    0.2500     0.0500   n/a [1]"
    assert lines[6] == "  within 1 s after collisions              n/a [2]   n/a [2]    n/a [2]   n/a [2]"
    assert "  [1] n/a (undefined)" in lines and "  [2] n/a (no collision updates)" in lines
    # the mode row reads the truth start's own per-mode numbers (absent here: no samples)
    assert "rolling velocity RMSE                       0.2000    0.3000    n/a [3]   n/a [3]" in lines


def test_ekf_against_a_reference_and_the_auto_events_reason():
    m = _ins_metrics(estimator="ekf", preset="measured", motion="rigid", attitude_fused=True, attitude_rate_hz=1.0,
                     process_noise_measured={"q_rate": [0.01, 0.02, 0.03], "q_accel": [1.0, 2.0, 3.0]},
                     bias_states=True, reference_source="GPS receiver", reference_frame="world",
                     reference_components=["x", "y"], n_scored_samples=1300,
                     events="none", events_reason="auto: the detector cannot run (no rotor data)",
                     alignment={"message": "alignment: levelled from the first 0.2 s"})
    del m["vel_nees_bounds"], m["plots"]
    lines = evaluation_text(EvaluateResult(m), "px4.h5", events_option="auto").split("\n")
    assert lines[1] == "events: auto: the detector cannot run (no rotor data)"
    assert lines[2] == ("scored against the reference: GPS receiver (not ground truth), velocity in the world "
                        "frame, components x, y; 1300 samples with a reference")
    assert lines[3] == ("estimator: robot_localization-family EKF, preset measured (Q rate 0.01/0.02/0.03, accel "
                        "1/2/3 from the IMU), motion rigid, AHRS attitude an aid at 1 Hz, bias states on, ground "
                        "constraint on, wheel odometry off")
    assert lines[5] == "alignment: levelled from the first 0.2 s"
    assert lines[7].startswith("velocity RMSE vs reference [m/s]     ")
    assert lines[-1] == "  (no NEES against a reference: it is not ground truth)"
    # the reason line is only for --events auto
    assert "\nevents: " not in evaluation_text(EvaluateResult(m), "px4.h5", events_option="detector")
