"""Export tuned covariances as robot_localization parameters (docs/ekf.md, docs/tuning.md).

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

Every node parameter the estimate depends on is written (``ros_export``):
``frequency``, ``sensor_timeout``, ``predict_to_current_time``, ``two_d_mode``,
``gravitational_acceleration``, ``imu0_config`` (what was fused),
``imu0_remove_gravitational_acceleration``, ``imu0_relative``,
``imu0_differential``, ``dynamic_process_noise_covariance``, ``use_control``,
``smooth_lagged_data``.  Where the tuned filter cannot be reproduced by the node
(``EkfConfig.node`` off, collision updates, saturation limits, an orientation in
the messages that the tuned filter did not see, ...) the export says so, in a
comment and in ``RosExport.warnings`` (for the caller to show).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import CioError
from cio_jax.ekf._config import ROS_GRAVITY, EkfConfig, EkfParams, default_params
from cio_jax.ekf._model import GRAVITY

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


#: the node versions the two layouts target (robot_localization's branches, read for the node mode)
TARGETS = {"ros2": "robot_localization ROS 2 (ros2 / rolling branches): ekf_node, node: ros__parameters: keys",
           "ros1": "robot_localization ROS 1 (noetic-devel): ekf_localization_node, top-level rosparam keys"}


class RosExport(NamedTuple):
    """``ros_export``'s result: the YAML, the warnings (also in the YAML as
    comments) and the node parameters written (for provenance)."""

    text: str
    warnings: tuple
    settings: dict


def _b(v: bool) -> str:
    return "true" if v else "false"


def ros_export(params: EkfParams, P0=None, *, config: EkfConfig | None = None, node: str = "ekf_filter_node",
               frequency: float = 100.0, layout: str = "ros2", use_attitude: bool | None = None, header: str = "",
               orientation_in_messages: bool | None = None, x0=None) -> RosExport:
    """robot_localization YAML for ``params`` and the filter ``config`` they
    were tuned with.

    ``config.node`` (robot_localization's node mode) gives the node's timer, sensor
    timeout, ``predict_to_current_time`` and gravity; otherwise ``frequency`` and
    our filter's g are written, and a warning says that the node feeds its filter
    differently.

    Args:
        params: the tuned ``EkfParams``.
        P0: (15, 15) written as ``initial_estimate_covariance``, or None.
        config: the ``EkfConfig`` of the tuning, or None.
        node: the node's name.
        frequency: the IMU rate [Hz], the node's ``frequency`` when
            ``config.node_frequency`` is 0.
        layout: ``"ros2"`` or ``"ros1"``.
        use_attitude: ``imu0_config``'s roll/pitch/yaw (default
            ``config.use_attitude``); angular velocity and linear acceleration are
            always fused.
        header: comment lines to put first (provenance).
        orientation_in_messages: whether the tuning data's IMU messages carried an
            orientation (None: unknown): the node removes gravity with it whenever
            present.
        x0: (15,) written as ``initial_state``, or None.

    Returns:
        The ``RosExport``: the YAML text and the warnings about what the node does
        differently.

    Raises:
        ValueError: an unknown ``layout``.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    if config is not None and not isinstance(config, EkfConfig):
        raise ValueError(f"config: expected an EkfConfig, got {type(config).__name__}")
    if use_attitude is None:
        use_attitude = bool(config.use_attitude) if config is not None else False
    if not (np.isfinite(frequency) and frequency > 0):
        raise ValueError(f"frequency: expected a finite number > 0 Hz, got {frequency!r}")
    is_node = config is not None and config.node
    freq = float(config.node_frequency) if is_node and config.node_frequency > 0 else float(frequency)
    timeout = float(config.node_sensor_timeout) if is_node and config.node_sensor_timeout > 0 else 1.0 / freq
    ptct = bool(config.node_predict_to_current_time) if is_node else False
    grav = float(config.node_gravity) if is_node else GRAVITY
    warnings: list[str] = []
    notes: list[str] = []
    if config is None:
        notes.append("no filter configuration given: exported without checking that the node reproduces it")
    elif not is_node:
        warnings.append("tuned with EkfConfig(node=False): robot_localization's node feeds its filter differently "
                        "(gravity removed with the previous cycle's attitude or the message's quaternion, "
                        "whole-vector drops, variance floor 1e-9, first-message initialisation, timer); "
                        "tune with node=True for the filter that runs (docs/ekf.md)")
        if config.motion != "ros" or config.bias:
            warnings.append(f"the YAML is robot_localization's model; this filter was tuned with "
                            f"motion={config.motion!r}{', bias states' if config.bias else ''} (its 15x15 block "
                            "is exported)")
        if orientation_in_messages and not use_attitude:
            warnings.append("use_attitude=False with an IMU that publishes orientation: the node removes gravity "
                            "with the message's quaternion, the tuned filter with its own attitude; the node "
                            "reproduces it only if the driver sets orientation_covariance[0] = -1")
    if config is not None and config.contact != "none":
        warnings.append(f"the CIO collision update (contact={config.contact!r}) is not a robot_localization input: "
                        "the node runs the IMU-only filter (`cio evaluate --params`'s IMU-only column)")
    if config is not None and (config.wheel or config.ground):
        warnings.append("wheel odometry / the ground constraint are not robot_localization inputs: not exported")
    if np.isfinite(float(params.gyro_limit)) or np.isfinite(float(params.accel_limit)):
        warnings.append("saturation limits: robot_localization does not reject saturated samples; the IMU driver "
                        "must drop them (or publish NaN) for the node to match")
    if is_node:
        if orientation_in_messages and not use_attitude:
            notes.append("tuned with the IMU's orientation in every message (not fused): the node removes gravity "
                         "with it; the driver must publish it (orientation_covariance[0] != -1)")
        elif orientation_in_messages is False:
            notes.append("tuned without orientation in the messages: the driver must set "
                         "orientation_covariance[0] = -1 (else the node removes gravity with its quaternion)")
        if config.node_frequency == 0:
            notes.append("frequency = the IMU rate, timer ticks in phase with the messages (one cycle per message)")
        elif not ptct:
            notes.append("with frequency above the IMU rate and predict_to_current_time false, the predictions at "
                         "empty cycles depend on sensor_timeout against the node's clock jitter")
    if x0 is None:
        warnings.append("initial_state not written: the tuned filter started each episode at its own state; the "
                        "node starts at initial_state (default zeros): set it, or use set_pose, before comparing")
    notes.append("the IMU's frame_id must be base_link (identity transform), as tuned; imu0 is its topic "
                 "(imu/data here: rename to your driver's)")
    if layout == "ros2":
        ind, top = "    ", [f"{node}:", "  ros__parameters:"]
    else:
        ind, top = "", []
    lines = [f"# {h}" for h in header.splitlines()]
    lines.append(f"# target: {TARGETS[layout]}")
    lines += [f"# WARNING: {w}" for w in warnings] + [f"# note: {n}" for n in notes]
    lines += top
    imu_cfg = ["false"] * 3 + [_b(use_attitude)] * 3 + ["false"] * 3 + ["true"] * 6
    lines.append(f"{ind}imu0: imu/data")
    settings = {"frequency": freq, "sensor_timeout": timeout, "predict_to_current_time": ptct, "two_d_mode": False,
                "gravitational_acceleration": grav, "imu0_config": [v == "true" for v in imu_cfg],
                "imu0_remove_gravitational_acceleration": True, "imu0_relative": False, "imu0_differential": False,
                "dynamic_process_noise_covariance": False, "use_control": False, "smooth_lagged_data": False}
    for k, v in settings.items():
        if isinstance(v, bool):
            lines.append(f"{ind}{k}: {_b(v)}")
        elif isinstance(v, list):
            lines.append(f"{ind}{k}: [{', '.join(_b(b) for b in v)}]")
        else:
            lines.append(f"{ind}{k}: {_fmt(v)}")
    for key, field in _GATES:
        g = float(getattr(params, field))
        if np.isfinite(g):
            lines.append(f"{ind}{key}: {_fmt(g)}")
            settings[key] = g
        else:
            lines.append(f"{ind}# {key}: not set (no gate, robot_localization's default)")
    if x0 is not None:
        x0 = np.asarray(x0, float).ravel()[:15]
        lines.append(_flat("initial_state", x0, ind))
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
    settings["layout"] = layout
    settings["target"] = TARGETS[layout]
    return RosExport("\n".join(lines) + "\n", tuple(warnings), settings)


def ros_yaml(params: EkfParams, P0=None, *, node: str = "ekf_filter_node", frequency: float = 100.0,
             layout: str = "ros2", use_attitude: bool | None = None, header: str = "",
             config: EkfConfig | None = None, orientation_in_messages: bool | None = None, x0=None) -> str:
    """robot_localization YAML for ``params``: ``ros_export(...).text``.

    Args:
        params, P0, node, frequency, layout, use_attitude, header, config,
            orientation_in_messages, x0: as ``ros_export``.

    Returns:
        The YAML text.
    """
    return ros_export(params, P0, config=config, node=node, frequency=frequency, layout=layout,
                      use_attitude=use_attitude, header=header, orientation_in_messages=orientation_in_messages,
                      x0=x0).text


def params_from_ros_yaml(text: str, base: EkfParams | None = None, *, node: str | None = None,
                         config: bool = False):
    """Parse ``ros_yaml``'s output (either layout).  Needs PyYAML.

    Args:
        text: the YAML.
        base: the parameters for values absent from the YAML (default
            ``default_params()``).
        node: the ROS 2 node's name in the YAML (default: the first node).
        config: also return the node's ``EkfConfig``.

    Returns:
        ``(EkfParams, P0 or None, use_attitude)``; with ``config=True``
        ``(EkfParams, P0 or None, EkfConfig, initial_state or None)``: the config of
        the node the YAML configures (``node=True``, IMU only, its ``frequency``,
        ``sensor_timeout``, ``predict_to_current_time`` and
        ``gravitational_acceleration``, each at the node's default when absent).

    Raises:
        CioError: YAML that is not robot_localization's parameters.
    """
    import yaml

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
    if not config:
        return base._replace(**upd), P0, use_att

    def num(key, default):
        v = p.get(key, default)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise CioError(f"ros yaml: {key}: expected a number, got {v!r}") from None
        if not (np.isfinite(v) and v > 0):
            raise CioError(f"ros yaml: {key}: expected a finite number > 0, got {v!r}")
        return v

    if isinstance(cfg, list) and len(cfg) == 15:
        fused = [bool(c) for c in cfg]
        if fused[:3] != [False] * 3 or fused[6:9] != [False] * 3 or fused[9:15] != [True] * 6 or len(set(fused[3:6])) != 1:
            raise CioError(f"ros yaml: imu0_config: expected roll/pitch/yaw all on or all off, angular velocity and "
                           f"linear acceleration on, the rest off (what the CIO filter fuses), got {cfg}")
    if bool(p.get("two_d_mode", False)):
        raise CioError("ros yaml: two_d_mode: true is not reproduced by the node mode (expected false)")
    for key in ("imu0_relative", "imu0_differential", "dynamic_process_noise_covariance", "use_control",
                "smooth_lagged_data"):
        if bool(p.get(key, False)):
            raise CioError(f"ros yaml: {key}: true is not reproduced by the node mode (expected false)")
    if not bool(p.get("imu0_remove_gravitational_acceleration", False)):
        raise CioError("ros yaml: imu0_remove_gravitational_acceleration: expected true (the CIO filter removes "
                       "gravity; the node's default is false)")
    freq = num("frequency", 30.0)
    ec = EkfConfig(contact="none", use_attitude=use_att, motion="ros", node=True, node_frequency=freq,
                   node_sensor_timeout=num("sensor_timeout", 1.0 / freq),
                   node_predict_to_current_time=bool(p.get("predict_to_current_time", False)),
                   node_gravity=num("gravitational_acceleration", ROS_GRAVITY))
    x0 = p.get("initial_state")
    if x0 is not None:
        x0 = np.asarray(x0, float)
        if x0.shape != (15,):
            raise CioError(f"ros yaml: initial_state: expected 15 entries, got {x0.size}")
    return base._replace(**upd), P0, ec, x0
