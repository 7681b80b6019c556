"""Export tuned covariances as robot_localization parameters (SPEC §1).

robot_localization reads ``process_noise_covariance`` and
``initial_estimate_covariance`` as row-major 15×15 lists (its ``ekf.yaml``), and
per-sensor thresholds ``imu0_*_rejection_threshold`` in sigmas.  Sensor noise
covariances are not parameters there (they come in each IMU message); we write
them, with the collision pseudo-measurement's noise, in a second section
``cio_sensor_covariances`` for the IMU driver (row-major 3×3 lists, the
``sensor_msgs/Imu`` fields' names).  Two layouts: ROS 2 (``node: ros__parameters:``)
and ROS 1 (parameters at the top level, loaded with ``rosparam`` into the node's
namespace).  Numbers are written with Python's shortest round-trip repr, so
``params_from_ros_yaml`` gives back the same filter bit for bit.
"""

from __future__ import annotations

import numpy as np

from cio_jax.ekf._filter import EkfParams

LAYOUTS = ("ros2", "ros1")
SENSOR_SECTION = "cio_sensor_covariances"
_GATES = (("imu0_twist_rejection_threshold", "gate_gyro"),
          ("imu0_linear_acceleration_rejection_threshold", "gate_accel"),
          ("imu0_pose_rejection_threshold", "gate_attitude"))


def _fmt(v) -> str:
    v = float(v)
    if np.isfinite(v):
        return repr(v)
    return ".inf" if v > 0 else ("-.inf" if v < 0 else ".nan")


def _matrix(name: str, M, indent: str) -> list[str]:
    M = np.asarray(M, dtype=float)
    rows = [", ".join(_fmt(v) for v in row) for row in M]
    out = [f"{indent}{name}: [{rows[0]},"]
    out += [f"{indent}{' ' * (len(name) + 3)}{r}," for r in rows[1:-1]]
    out.append(f"{indent}{' ' * (len(name) + 3)}{rows[-1]}]")
    return out


def _flat(name: str, M, indent: str) -> str:
    return f"{indent}{name}: [{', '.join(_fmt(v) for v in np.asarray(M, float).ravel())}]"


def ros_yaml(params: EkfParams, P0=None, *, node: str = "ekf_filter_node", frequency: float = 100.0,
             layout: str = "ros2", use_attitude: bool = False, header: str = "") -> str:
    """robot_localization YAML for ``params`` (and ``P0`` (15, 15) if given).

    ``layout``: ``"ros2"`` (``node: ros__parameters:``) or ``"ros1"`` (top-level
    keys).  ``use_attitude`` sets ``imu0_config``'s roll/pitch/yaw (the filter
    fuses the IMU's orientation); angular velocity and linear acceleration are
    always fused.  ``header``: comment lines to put first (provenance)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    if layout == "ros2":
        ind, top = "    ", [f"{node}:", "  ros__parameters:"]
    else:
        ind, top = "", []
    lines = [f"# {h}" for h in header.splitlines()] + top
    att = "true" if use_attitude else "false"
    imu_cfg = ["false"] * 3 + [att] * 3 + ["false"] * 3 + ["true"] * 6
    lines += [f"{ind}frequency: {frequency:g}", f"{ind}two_d_mode: false",
              f"{ind}imu0_config: [{', '.join(imu_cfg)}]",
              f"{ind}imu0_remove_gravitational_acceleration: true"]
    for key, field in _GATES:
        g = float(getattr(params, field))
        if np.isfinite(g):
            lines.append(f"{ind}{key}: {_fmt(g)}")
        else:
            lines.append(f"{ind}# {key}: not set (no gate, robot_localization's default)")
    # robot_localization has 15 states: a filter with bias states exports its 15×15 block
    lines += _matrix("process_noise_covariance", np.asarray(params.Q)[:15, :15], ind)
    if P0 is not None:
        lines += _matrix("initial_estimate_covariance", np.asarray(P0)[:15, :15], ind)
    # the IMU driver's covariances and the CIO collision noise
    lines.append("# For the IMU driver (sensor_msgs/Imu covariances, row-major) and the CIO collision "
                 "pseudo-measurement; not robot_localization parameters.")
    if layout == "ros2":
        lines += [f"{SENSOR_SECTION}:", "  ros__parameters:"]
        sind = "    "
    else:
        lines += [f"{SENSOR_SECTION}:"]
        sind = "  "
    for name, R in (("angular_velocity_covariance", params.R_gyro),
                    ("linear_acceleration_covariance", params.R_accel),
                    ("orientation_covariance", params.R_attitude),
                    ("collision_velocity_covariance", params.R_contact)):
        lines.append(_flat(name, R, sind))
    lines.append(f"{sind}collision_normal_variance: {_fmt(params.var_normal)}")
    lines.append(f"{sind}collision_rejection_threshold: {_fmt(params.gate_contact)}")
    lines.append(f"{sind}angular_velocity_saturation: {_fmt(params.gyro_limit)}")
    lines.append(f"{sind}linear_acceleration_saturation: {_fmt(params.accel_limit)}")
    return "\n".join(lines) + "\n"


def params_from_ros_yaml(text: str, base: EkfParams | None = None, *, node: str | None = None):
    """Parse ``ros_yaml``'s output (either layout) → ``(EkfParams, P0 or None,
    use_attitude)``.  Values absent from the YAML keep ``base``'s (default
    ``default_params()``).  Needs PyYAML."""
    import jax.numpy as jnp
    import yaml

    from cio_jax.ekf._filter import default_params
    from cio_jax.errors import CioError

    doc = yaml.safe_load(text)
    if not isinstance(doc, dict):
        raise CioError("ros yaml: expected a mapping at the top level")
    sens = doc.get(SENSOR_SECTION, {}) or {}
    sens = sens.get("ros__parameters", sens)
    if "process_noise_covariance" in doc:
        p = doc
    else:
        nodes = [k for k, v in doc.items() if isinstance(v, dict) and "ros__parameters" in v and k != SENSOR_SECTION]
        name = node or (nodes[0] if nodes else None)
        if name is None or name not in doc:
            raise CioError("ros yaml: no process_noise_covariance (neither ROS 1 top level nor a ROS 2 node)")
        p = doc[name]["ros__parameters"]
    base = base if base is not None else default_params()
    dtype = base.Q.dtype

    def mat(v, n, key):
        a = np.asarray(v, float)
        if a.size != n * n:
            raise CioError(f"ros yaml: {key}: expected {n * n} entries, got {a.size}")
        return jnp.asarray(a.reshape(n, n), dtype)

    upd = {"Q": mat(p["process_noise_covariance"], 15, "process_noise_covariance")}
    for key, field in _GATES:
        upd[field] = jnp.asarray(float(p.get(key, np.inf)), dtype)
    for name, field in (("angular_velocity_covariance", "R_gyro"), ("linear_acceleration_covariance", "R_accel"),
                        ("orientation_covariance", "R_attitude"), ("collision_velocity_covariance", "R_contact")):
        if name in sens:
            upd[field] = mat(sens[name], 3, name)
    for name, field in (("collision_normal_variance", "var_normal"), ("collision_rejection_threshold", "gate_contact"),
                        ("angular_velocity_saturation", "gyro_limit"),
                        ("linear_acceleration_saturation", "accel_limit")):
        if name in sens:
            upd[field] = jnp.asarray(float(sens[name]), dtype)
    P0 = p.get("initial_estimate_covariance")
    P0 = None if P0 is None else mat(P0, 15, "initial_estimate_covariance")
    cfg = p.get("imu0_config")
    use_att = bool(cfg[3]) if isinstance(cfg, list) and len(cfg) == 15 else False
    return base._replace(**upd), P0, use_att
