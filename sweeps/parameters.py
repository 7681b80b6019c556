"""What a sweep can vary and measure: every ``stage.parameter`` name (``PARAMETERS``:
stage, type, traced or static, range) and every metric (``METRICS``: unit, meaning),
and the check of one parameter value (``check_value``).  docs/sweeps.md lists them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from cio_jax.errors import CioError
from cio_jax.sim import SimConfig


class SpecError(CioError):
    """A sweep spec is invalid (the message names the key)."""


@dataclasses.dataclass(frozen=True)
class Param:
    """One sweepable parameter: its stage, kind, whether it is traced, and its range."""

    stage: str      # scenario | sensors | observer | detector
    kind: str       # float | int | bool | str | range | list
    traced: bool    # True: stacked and vmapped; False: a static group (or a simulation group)
    doc: str
    choices: tuple = ()
    lo: float = -math.inf
    hi: float = math.inf


_SENSOR_FLOATS = {
    "accel_density": "accelerometer white noise [m/s^2/sqrt(Hz)]",
    "accel_bias_rw": "accelerometer bias random walk [m/s^3/sqrt(Hz)]",
    "accel_bias0": "accelerometer initial bias sigma [m/s^2]",
    "accel_range": "accelerometer saturation [m/s^2]",
    "gyro_density": "gyro white noise [rad/s/sqrt(Hz)]",
    "gyro_bias_rw": "gyro bias random walk [rad/s^2/sqrt(Hz)]",
    "gyro_bias0": "gyro initial bias sigma [rad/s]",
    "gyro_range": "gyro saturation [rad/s]",
    "rotor_speed_sigma": "rotor-speed reading noise [rev/s]",
}

PARAMETERS: dict[str, Param] = {
    # scenario: each distinct value set is its own simulation group
    "scenario.family": Param("scenario", "str", False, "scenario family"),
    "scenario.duration": Param("scenario", "float", False, "episode length [s]", lo=0.5, hi=600),
    "scenario.speed": Param("scenario", "range", False, "approach speed range [m/s]"),
    "scenario.incidence_deg": Param("scenario", "range", False, "incidence angle range [deg]"),
    "scenario.friction": Param("scenario", "range", False, "friction coefficient range"),
    "scenario.timeconst": Param("scenario", "range", False, "contact solref time constant range [s]"),
    "scenario.dampratio": Param("scenario", "range", False, "contact solref damping ratio range"),
    "scenario.parts": Param("scenario", "list", False, "which parts of the vehicle hit the wall"),
    "scenario.direction": Param("scenario", "list", False, "rolling directions"),
    "scenario.box_height": Param("scenario", "float", False, "box height [m]"),
    "scenario.corridor_width": Param("scenario", "float", False, "corridor width [m]"),
    "scenario.wind_speed": Param("scenario", "float", False, "a constant wind along world x [m/s] (the "
                                 "simulator's SimConfig.wind; it acts through the vehicle's [drag])", lo=0.0, hi=20.0),
    # sensors: re-run on the recorded truth (no re-simulation); traced
    "sensors.encoder_bits": Param("sensors", "int", True, "encoder resolution R [bits]", lo=1, hi=30),
    **{f"sensors.{k}": Param("sensors", "float", True, v, lo=0.0) for k, v in _SENSOR_FLOATS.items()},
    # observers (5a-5c, 7a-7c): traced gains and time constants; static forms
    "observer.k_force": Param("observer", "float", True, "K_f [1/s] (5a)", lo=0.0),
    "observer.k_moment": Param("observer", "float", True, "K_M [1/s] (5b)", lo=0.0),
    "observer.k_wheel": Param("observer", "float", True, "K_we [1/s] (5c)", lo=0.0),
    "observer.k_roll": Param("observer", "float", True, "K_fx = K_fy = K_Mz [1/s] (7a-7c)", lo=0.0),
    "observer.tau_pd": Param("observer", "float", True, "pseudo-differentiator tau [s]", lo=0.0),
    "observer.tau_hp": Param("observer", "float", True, "IMU high-pass time constant [s]", lo=0.0),
    "observer.tau_pitch": Param("observer", "float", True, "rolling-frame pitch filter [s]", lo=0.0),
    "observer.wheel_form": Param("observer", "str", False, "wheel-torque estimate reported",
                                 choices=("momentum", "direct")),
    "observer.pd_form": Param("observer", "str", False, "pseudo-differentiator form", choices=("unit", "paper")),
    "observer.highpass": Param("observer", "bool", False, "high-pass the IMU-based estimates"),
    # detector (8): traced weights, thresholds, minimum duration; static terms
    "detector.threshold_on": Param("detector", "float", True, "threshold on sqrt(W) [N]", lo=0.0),
    "detector.threshold_off": Param("detector", "float", True, "release threshold [N] (default 0.7 x on)",
                                    lo=0.0),
    "detector.min_duration": Param("detector", "float", True, "minimum event duration [s]", lo=0.0),
    "detector.w_force": Param("detector", "float", True, "weight w_f", lo=0.0),
    "detector.w_moment": Param("detector", "float", True, "weight w_M [1/m^2]", lo=0.0),
    "detector.w_wheel": Param("detector", "float", True, "weight w_we [1/m^2]", lo=0.0),
    "detector.wheel_weight_scale": Param("detector", "float", True, "factor on the default w_we", lo=0.0),
    "detector.terms": Param("detector", "list", False, "terms of W", choices=("force", "moment", "wheel")),
    # the velocity estimator of the vel_rmse metrics, fed with the detector's events: the
    # strapdown INS (default) or the EKF (robot_localization's 15 states + the CIO update)
    "ekf.estimator": Param("ekf", "str", False, "velocity estimator (ins: strapdown INS; ekf: 15-state EKF)",
                           choices=("ins", "ekf")),
    "ekf.start": Param("ekf", "str", False, "INS start (truth, default: the truth at the first sample; align: start-up alignment)",
                       choices=("align", "truth")),
    "ekf.contact": Param("ekf", "str", False, "EKF only: CIO pseudo-measurement", choices=("parallel", "normal")),
    "ekf.gyro_std": Param("ekf", "float", True, "EKF only: gyro measurement sigma [rad/s]", lo=0.0),
    "ekf.accel_std": Param("ekf", "float", True, "EKF only: accelerometer measurement sigma [m/s^2]", lo=0.0),
    "ekf.contact_std": Param("ekf", "float", True, "EKF only: parallel-update sigma [m/s]", lo=0.0),
    "ekf.normal_std": Param("ekf", "float", True, "sigma_n of the normal update [m/s]", lo=0.0),
    "ekf.drag_mu_scale": Param("ekf", "float", True, "INS only: factor on the drag-aided estimators' mu (the "
                               "estimator's, not the simulator's; 1)", lo=0.0, hi=10.0),
}

STAGES = ("scenario", "sensors", "observer", "detector", "ekf")
#: the ``scenario.*`` parameters that are simulator settings (``SimConfig``), not scenario fields
SIM_SETTINGS = ("wind_speed",)


def sim_config(scen: dict):
    """The simulator settings of a simulation group: ``SimConfig()`` with the group's
    ``scenario.wind_speed`` as a constant world-x wind.

    Args:
        scen: the group's scenario parameters (``Plan.sim_groups``).

    Returns:
        A ``cio_jax.sim.SimConfig``.
    """
    w = float(scen.get("wind_speed", 0.0) or 0.0)
    return SimConfig() if w == 0.0 else SimConfig(wind=(w, 0.0, 0.0))

# metric -> (unit, description); every one is reported with its Monte-Carlo standard error
METRICS: dict[str, tuple[str, str]] = {
    "recall": ("", "hits / truth events"),
    "precision": ("", "hits / detections"),
    "false_alarms_per_min": ("1/min", "false alarms per logged minute"),
    "onset_latency_s": ("s", "declared onset - truth onset, mean over hits"),
    "normal_angle_err_deg": ("deg", "angle of the estimated normal to the true wall normal, mean over hits; "
                                    "it includes the friction angle of the true force (~20 deg on the wall "
                                    "scenarios): read the estimator against force_dir_err_deg"),
    "impulse_err_Ns": ("N s", "|impulse of f^ - true impulse| over the event window, mean over hits"),
    "force_dir_err_deg": ("deg", "angle between the estimated and the true impulse vectors (the true contact "
                                 "force's direction, friction included), mean over hits"),
    "force_rmse_N": ("N", "RMS of |f^ - f| over contact samples (sample by sample: mostly the observer's "
                          "bandwidth against a 20 ms impact; the impulse and direction errors are the estimator's)"),
    "wheel_torque_noise_Nm": ("N m", "RMS of the wheel-torque estimate away from contacts (both wheels)"),
    "wheel_torque_noise_theory_Nm": ("N m", "quantisation theory (Lyapunov, exact) for the point's encoder, "
                                            "tau, T_s, K_we and forms"),
    "wheel_torque_noise_over_theory": ("", "measured / theory"),
}
EKF_METRICS = {
    "vel_rmse_cio_m_s": ("m/s", "CIO (ekf.estimator, default the INS; detector events) velocity error, "
                                "RMS of |v^ - v| over samples"),
    "vel_rmse_imu_m_s": ("m/s", "IMU-only (the same estimator) velocity error, RMS of |v^ - v| over samples"),
    "vel_rmse_drag_m_s": ("m/s", "drag-aided IMU-only INS (IMU + rotor drag, no contact) velocity error, RMS of "
                                 "|v^ - v| over samples"),
    "vel_rmse_cio_drag_m_s": ("m/s", "CIO + rotor drag (the INS; detector events) velocity error, RMS of |v^ - v| "
                                     "over samples"),
}
#: the metrics of the drag-aided INS runs (two more filters per point and chunk)
DRAG_METRICS = ("vel_rmse_drag_m_s", "vel_rmse_cio_drag_m_s")
ESTIMATOR_DTYPES = ("float32", "float64")   # of the observers and the detector
DEFAULT_METRICS = tuple(METRICS)   # the EKF metrics are opt-in (two filters per point and chunk)
METRICS.update(EKF_METRICS)

def check_value(key: str, name: str, v: Any) -> Any:
    """Validate one parameter value.

    Args:
        key: where the value was given (``axes.observer.k_wheel[2]``), for the error.
        name: the parameter (a key of ``PARAMETERS``).
        v: the value.

    Returns:
        The value normalised (float, int, bool, str, a (min, max) tuple, a tuple of strings).

    Raises:
        SpecError: the value does not fit the parameter's kind, choices or range.
    """
    p = PARAMETERS[name]
    if p.kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SpecError(f"{key}: expected a finite number, got {v!r}")
        if not (p.lo <= v <= p.hi):
            raise SpecError(f"{key}: expected a value in [{p.lo}, {p.hi}], got {v!r}")
        return float(v)
    if p.kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise SpecError(f"{key}: expected an integer, got {v!r}")
        if not (p.lo <= v <= p.hi):
            raise SpecError(f"{key}: expected an integer in [{p.lo:g}, {p.hi:g}], got {v!r}")
        return int(v)
    if p.kind == "bool":
        if not isinstance(v, bool):
            raise SpecError(f"{key}: expected true or false, got {v!r}")
        return v
    if p.kind == "str":
        if not isinstance(v, str) or (p.choices and v not in p.choices):
            raise SpecError(f"{key}: expected one of {list(p.choices) or 'a string'}, got {v!r}")
        return v
    if p.kind == "range":
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise SpecError(f"{key}: expected [min, max], got {v!r}")
        return (float(v[0]), float(v[1]))
    if p.kind == "list":
        if isinstance(v, str):
            v = [s.strip() for s in v.split(",") if s.strip()]
        if not isinstance(v, (list, tuple)) or not v or not all(isinstance(x, str) for x in v):
            raise SpecError(f"{key}: expected a non-empty list of strings, got {v!r}")
        if p.choices and any(x not in p.choices for x in v):
            raise SpecError(f"{key}: expected a subset of {list(p.choices)}, got {list(v)!r}")
        return tuple(v)
    raise AssertionError(p.kind)


