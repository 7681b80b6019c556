"""Export tuned covariances as robot_localization parameters (SPEC §1).

robot_localization reads ``process_noise_covariance`` and
``initial_estimate_covariance`` as row-major 15×15 lists (its ``ekf.yaml``), and
per-sensor thresholds ``imu0_*_rejection_threshold`` in sigmas.  Sensor noise
covariances are not parameters there (they come in each IMU message); we write
them as comments for the IMU driver.
"""

from __future__ import annotations

import numpy as np

from cio_jax.ekf._filter import EkfParams


def _matrix(name: str, M, indent: str) -> list[str]:
    M = np.asarray(M, dtype=float)
    rows = [", ".join(f"{v:.6g}" for v in row) for row in M]
    out = [f"{indent}{name}: [{rows[0]},"]
    out += [f"{indent}{' ' * (len(name) + 3)}{r}," for r in rows[1:-1]]
    out.append(f"{indent}{' ' * (len(name) + 3)}{rows[-1]}]")
    return out


def ros_yaml(params: EkfParams, P0=None, *, node: str = "ekf_filter_node", frequency: float = 100.0) -> str:
    """robot_localization YAML (ROS 2 ``ros__parameters`` layout) for ``params``."""
    ind = "    "
    lines = [f"{node}:", "  ros__parameters:", f"{ind}frequency: {frequency:g}", f"{ind}two_d_mode: false",
             f"{ind}imu0_remove_gravitational_acceleration: true"]
    for key, gate in (("imu0_twist_rejection_threshold", params.gate_gyro),
                      ("imu0_linear_acceleration_rejection_threshold", params.gate_accel),
                      ("imu0_pose_rejection_threshold", params.gate_attitude)):
        g = float(gate)
        if np.isfinite(g):
            lines.append(f"{ind}{key}: {g:g}")
    lines += _matrix("process_noise_covariance", params.Q, ind)
    if P0 is not None:
        lines += _matrix("initial_estimate_covariance", P0, ind)
    for name, R in (("angular_velocity_covariance", params.R_gyro),
                    ("linear_acceleration_covariance", params.R_accel),
                    ("orientation_covariance", params.R_attitude)):
        flat = ", ".join(f"{v:.6g}" for v in np.asarray(R, float).ravel())
        lines.append(f"{ind}# IMU message {name}: [{flat}]")
    lines.append(f"{ind}# CIO collision pseudo-measurement (not a robot_localization parameter): "
                 f"Sigma_eps diag [{', '.join(f'{v:.6g}' for v in np.diag(np.asarray(params.R_contact, float)))}],"
                 f" sigma_n^2 {float(params.var_normal):.6g}")
    return "\n".join(lines) + "\n"
