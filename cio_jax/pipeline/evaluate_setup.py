"""The filter of a ``cio evaluate`` run, as its options choose it
(``FilterOptions``), built and evaluated (``evaluate_filter``): the estimator's
configuration and parameters (the EKF's preset, the INS's noise and limits, a tuned
file's parameters, robot_localization's node as ``cio tune`` exported it), a jitted
runner, then ``evaluate_log``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import (EkfConfig, InsConfig, default_ins_params, run_batch, run_ins_batch,
                         with_node_schedule)
from cio_jax.errors import CioError
from cio_jax.metrics import plot_evaluation
from cio_jax.pipeline.evaluate import EvaluateOptions, evaluate_log
from cio_jax.pipeline.evaluate_ekf import EKF_PRESETS, ekf_preset
from cio_jax.pipeline.evaluate_ins import resolve_aid
from cio_jax.pipeline.results import EvaluateResult


@dataclasses.dataclass(frozen=True)
class FilterOptions:
    """The filter of ``cio evaluate`` (``None``: the estimator's default).

    Attributes:
        estimator: ``"ins"`` (the strapdown INS) or ``"ekf"`` (robot_localization family).
        preset: the EKF's evaluation preset (``EKF_PRESETS``; default "measured").
        attitude: the EKF's AHRS fusion, "auto", "on" or "off" (``evaluation_config``).
        motion: the EKF's motion model, "rigid" (default) or "ros".
        contact: the EKF's collision update, "normal" (default) or "parallel".
        bias: the EKF's bias states (always on in the "measured" preset).
        ground: the rolling ground-contact constraint.
        wheel: wheel odometry in rolling mode (CIO only).
        normal_std: σ_n of the 1-D normal update [m/s] (default: the measured value).
        accel_limit: accelerometer saturation [m/s²] (default: none).
        gyro_limit: gyro saturation [rad/s] (default: none).
        aid: the INS's attitude aid (default: ``resolve_aid``'s "auto").
        aid_rate_hz: the INS aid's rate [Hz] (default: ``DEFAULT_AID_RATE_HZ``).
        tuned_ekf: ``load(base) -> (EkfParams, P0, config dict, export dict)``: the
            parameters of a tuned robot_localization filter (``cio tune``'s file, its
            missing keys from ``base``, the preset's parameters); a config with
            ``node`` scores robot_localization's node as exported.
        tuned_ins: ``(InsParams, document)`` of ``cio tune --estimator ins``: its
            parameters (``normal_std`` and the limits, when given, win) and, when
            ``aid``/``aid_rate_hz`` are not given, its aid.
    """

    estimator: str = "ins"
    preset: str | None = None
    attitude: str | None = None
    motion: str | None = None
    contact: str | None = None
    bias: bool = False
    ground: bool = True
    wheel: bool = False
    normal_std: float | None = None
    accel_limit: float | None = None
    gyro_limit: float | None = None
    aid: str | None = None
    aid_rate_hz: float | None = None
    tuned_ekf: Any = None
    tuned_ins: Any = None


def default_start(filt: FilterOptions, start: str | None = None) -> str:
    """The start of a run: ``start`` when given, else the truth (or reference) for a
    tuned robot_localization filter (scored as it was tuned), else the alignment.

    Args:
        filt: the filter.
        start: the start asked for, or ``None``.

    Returns:
        ``"align"`` or ``"truth"``.
    """
    return start or ("truth" if filt.tuned_ekf is not None and filt.estimator == "ekf" else "align")


def _param_kw(filt: FilterOptions) -> tuple[dict, dict]:
    limits = dict(accel_limit=np.inf if filt.accel_limit is None else filt.accel_limit,
                  gyro_limit=np.inf if filt.gyro_limit is None else filt.gyro_limit)
    extra = {} if filt.normal_std is None else {"normal_std": filt.normal_std}
    return limits, extra


def _ekf_filter(log, filt: FilterOptions, dtype):
    """(config, params, runner, keywords of evaluate_log, preset, node parity) of the EKF."""
    limits, extra = _param_kw(filt)
    pre = ekf_preset(log, filt.preset or EKF_PRESETS[0], attitude=filt.attitude or "auto",
                     contact=filt.contact or "normal", motion=filt.motion or "rigid", ground=filt.ground,
                     wheel=filt.wheel, bias=True if filt.bias else None, dtype=dtype, **limits, **extra)
    config, params = pre.config, pre.params
    node_cfg = None
    if filt.tuned_ekf is not None:
        params, _, tuned_cfg, export = filt.tuned_ekf(params)
        params = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, params)
        if (tuned_cfg or {}).get("node"):
            node_cfg = (tuned_cfg, export or {})
    runner = jax.jit(run_batch, static_argnums=0)
    if node_cfg is not None:
        # robot_localization's node, as `cio tune --out` exported it: the IMU-only column is the node
        config, runner = _node_evaluation(node_cfg, log, filt.contact, runner)
    return config, params, runner, {"attitude_rate_hz": pre.attitude_rate_hz}, pre, node_cfg is not None


def _node_evaluation(node_cfg, log, contact, runner):
    """(config, runner) scoring robot_localization's node as ``cio tune --out``
    exported it (docs/tuning.md): the tuned node settings, orientation in the
    messages when the tuning log had it (the node removes gravity with it, fused
    or not), the exported initial_estimate_covariance, the timer's schedule."""
    cfg, export = node_cfg
    fields = {k: cfg[k] for k in ("use_attitude", "node_frequency", "node_sensor_timeout",
                                  "node_predict_to_current_time", "node_gravity") if k in cfg}
    if fields.get("use_attitude") and log.attitude is None:
        raise CioError("the tuned node fuses the IMU's orientation; the log has no /imu/attitude", field="params")
    config = EkfConfig(contact=contact or "normal", motion="ros", node=True, **fields)
    att = log.valid_data("attitude") if (log.attitude is not None and export.get("orientation_in_messages", True)) \
        else None
    P0x = export.get("initial_estimate_covariance")

    def node_runner(c, p, inputs, x0, P0):
        if att is not None:
            inputs = inputs._replace(attitude=jnp.asarray(att, inputs.accel.dtype))
        if P0x is not None:
            P0 = jnp.broadcast_to(jnp.asarray(np.asarray(P0x, float), P0.dtype), P0.shape)
        return runner(c, p, with_node_schedule(c, inputs), x0, P0)

    return config, node_runner


def _ins_filter(log, filt: FilterOptions, dtype):
    """(config, params, runner, keywords of evaluate_log) of the strapdown INS."""
    limits, extra = _param_kw(filt)
    aid, aid_rate = filt.aid, filt.aid_rate_hz
    params = default_ins_params(dtype, **limits, **extra)
    if filt.tuned_ins is not None:   # cio tune --estimator ins: its parameters, and its aid where none is given
        params, doc = filt.tuned_ins
        upd = {}
        if filt.normal_std is not None:
            upd["var_normal"] = filt.normal_std ** 2
        for k in ("accel_limit", "gyro_limit"):
            if getattr(filt, k) is not None:
                upd[k] = limits[k]
        params = params._replace(**{k: np.asarray(v, params.var_normal.dtype) for k, v in upd.items()})
        cfg = tuned_ins_config(doc)
        aid = filt.aid if filt.aid is not None else cfg.get("aid")
        if aid not in (None, "none") and log.attitude is None:
            aid = None if filt.aid is None else aid      # the tuning log had an AHRS, this one has not: auto
        aid_rate = filt.aid_rate_hz if filt.aid_rate_hz is not None else cfg.get("aid_rate_hz")
    config = InsConfig(contact="normal", ground=filt.ground, wheel=filt.wheel, aid=resolve_aid(log, aid), zupt=True)
    runner = jax.jit(run_ins_batch, static_argnums=0)
    return config, params, runner, {"aid_rate_hz": aid_rate}


def tuned_ins_config(doc) -> dict:
    """The ``config`` record of ``cio tune --estimator ins``'s document.

    Args:
        doc: the document (a dict).

    Returns:
        Its ``config`` dict, or ``{}`` when it has none.
    """
    return doc.get("config") if isinstance(doc.get("config"), dict) else {}


def evaluate_filter(log, filt: FilterOptions, options: EvaluateOptions | None = None, *, dtype=None,
                    plot_dir=None) -> EvaluateResult:
    """Build the filter ``filt`` chooses (jitted) and evaluate it on ``log``
    (``evaluate_log``): what ``cio evaluate`` runs.

    Args:
        log: the FlightLog.
        filt: the filter (``FilterOptions``).
        options: the run's events, start, delay (``EvaluateOptions``; its ``config``,
            ``params``, ``runner`` and ``estimator`` are set from ``filt``; its
            ``start`` defaults to ``default_start(filt)``).
        dtype: the float type of the filter's parameters.
        plot_dir: write the figures (``cio_jax.metrics.plot_evaluation``) into this
            folder; their paths are listed under ``metrics["plots"]``.

    Returns:
        ``EvaluateResult``; for the EKF its metrics also say ``preset`` and, for
        "measured", ``process_noise_measured``; ``node_parity``: whether
        robot_localization's node was scored.

    Raises:
        CioError: ``field="params"`` for a tuned node that needs an attitude the log
            lacks; what ``ekf_preset`` and ``evaluate_log`` raise.
    """
    dtype = dtype or jnp.zeros(()).dtype
    o = options or EvaluateOptions()
    start = default_start(filt, o.start)
    pre, node = None, False
    if filt.estimator == "ekf":
        config, params, runner, kw, pre, node = _ekf_filter(log, filt, dtype)
    else:
        config, params, runner, kw = _ins_filter(log, filt, dtype)
    res = evaluate_log(log, o, estimator=filt.estimator, start=start, config=config, params=params, runner=runner,
                       **kw)
    m = res.metrics
    if pre is not None:
        m["preset"] = pre.name
        if pre.measured is not None:
            m["process_noise_measured"] = {"q_rate": [float(v) for v in pre.measured.q_rate],
                                           "q_accel": [float(v) for v in pre.measured.q_accel]}
    if plot_dir:
        m["plots"] = plot_evaluation(res.as_plot_input(), plot_dir)
    m["node_parity"] = node
    return res
