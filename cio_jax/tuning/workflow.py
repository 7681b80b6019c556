"""The ``cio tune`` workflow as a library call: ``tune_log(log, TuneOptions) ->
TuneReport`` (windowing, the tune with the identifiability rule, the evaluation of
the tuned against the default parameters on the held-out episodes, the provenance and
the export documents) and ``write_outputs(report)`` (the files).  See docs/tuning.md."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfConfig, default_ins_params, default_params, ros_export
from cio_jax.errors import WriteError
from cio_jax.files import file_sha256, write_text_atomic
from cio_jax.jsonio import to_json
from cio_jax.tuning.data import TuningError, data_from_log, data_hash, pad_time, windows
from cio_jax.tuning.export import plot_history, provenance
from cio_jax.tuning.ident import tune_identified
from cio_jax.tuning.ins import INS_DEFAULT_TUNE, INS_FORMAT, ins_data_from_log, ins_value
from cio_jax.tuning.params import TuneSpace, params_from_noise
from cio_jax.tuning.program import TuneSettings, make_optimizer
from cio_jax.tuning.tune import auto_loss, evaluate_params

#: the default names tuned by the EKF
EKF_DEFAULT_TUNE = ("Q", "R_gyro", "R_accel")
_TRUTH_KEYS = ("anees", "anees_dof", "anees_bounds", "truth_nll")


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """What ``tune_log`` does (the options of ``cio tune``; None: the estimator's default).

    Args:
        estimator: ``"ekf"`` (robot_localization's model, exported as its YAML) or
            ``"ins"`` (the strapdown INS, exported as our JSON).
        loss: ``"auto"`` (EKF: mse with /truth velocity, else nll; INS: truth-nll with
            /truth, else nll) or one of ``LOSSES``.
        tune: the names tuned (a tuple or a comma-separated string; None: the default).
        q_form, r_form: ``"diag"`` or ``"chol"`` (EKF).
        validation: held-out fraction of episodes.
        steps, batch, lr, optimizer, polish, gradient, eval_every, patience, segment, seed: the
            driver's (``TuneSettings``, ``make_optimizer``); ``polish`` applies to Adam only.
        init: path of ``cio noise``'s JSON: the EKF's starting R and Q bounds.
        contact: the EKF's collision update (default normal; none with ``out``).
        attitude: ``"auto"``, ``"on"`` or ``"off"``: the EKF fuses /imu/attitude.
        ekf: further ``EkfConfig`` fields (typed values).
        aid, aid_rate, ground, wheel: the INS's options (as ``cio evaluate``).
        hold: hold what the data cannot inform or separate (``tune_identified``).
        events: the collision source (auto, truth, detector, none).
        window: cut every episode into windows of this many seconds.
        dtype: the filter's float type.
        out: the export target (EKF: a .yaml path, the provenance .json beside it, and the
            tuned filter is robot_localization's node; INS: a .json path).
        layout: ``"ros2"`` or ``"ros1"`` (EKF YAML).
        source: the log's path (the report and the provenance).
        episodes: the episode selection's text (provenance).
    """

    estimator: str = "ekf"
    loss: str = "auto"
    tune: Any = None
    q_form: str = "diag"
    r_form: str = "diag"
    validation: float = 0.2
    steps: int = 200
    batch: int = 32
    lr: float = 0.05
    optimizer: str = "adam"
    polish: int = 0
    gradient: str = "auto"
    eval_every: int = 10
    patience: int = 5
    segment: int = 100
    seed: int = 0
    init: str | None = None
    contact: str | None = None
    attitude: str | None = None
    ekf: dict = dataclasses.field(default_factory=dict)
    aid: str | None = None
    aid_rate: float | None = None
    ground: str | None = None
    wheel: bool | None = None
    hold: bool = True
    events: str = "auto"
    window: float | None = None
    dtype: Any = jnp.float64
    out: str | None = None
    layout: str | None = None
    source: str | None = None
    episodes: str | None = None


class TuneReport(NamedTuple):
    """What ``tune_log`` found.

    ``summary`` is ``cio tune --json``'s document (without ``files``); ``metrics``
    ``{"tuned", "default"}`` on the held-out episodes (``n_held`` of them);
    ``vs_reference``: the log has a reference and no truth; ``exports``: ``(path, text,
    what)`` of each file ``write_outputs`` writes; ``warnings``: where the node cannot
    reproduce the tuned filter (EKF export)."""

    estimator: str
    result: Any
    ident: dict
    summary: dict
    metrics: dict
    n_held: int
    has_truth: bool
    vs_reference: bool
    exports: tuple
    warnings: tuple
    setup: Any = None


def _names(tune, default) -> tuple[str, ...]:
    text = ",".join(tune) if isinstance(tune, (tuple, list)) else tune
    return tuple(s.strip() for s in (text or ",".join(default)).split(",") if s.strip())


def _check_loss(loss, has_truth, has_ref, mse_hint):
    if loss in ("truth-nll", "nees") and not has_truth:
        raise TuningError("needs /truth (a reference trajectory is not truth: use loss='mse' against it, or nll)",
                          field="loss", value=loss)
    if loss == "mse" and not (has_truth or has_ref):
        raise TuningError(f"needs /truth/velocity or a /reference velocity{mse_hint}; use loss='nll' for logs "
                          "without either", field="loss", value="mse")


def _settings(o: TuneOptions, loss, spec, segment, polish, calibrate) -> TuneSettings:
    return TuneSettings(loss=loss, spec=spec, steps=o.steps, batch=None if o.optimizer == "lbfgs" else o.batch,
                        optimizer=make_optimizer(o.optimizer, o.lr, o.steps), validation=o.validation, seed=o.seed,
                        eval_every=o.eval_every, patience=o.patience, segment=segment, calibrate_scale=calibrate,
                        polish=polish, gradient=o.gradient)


def _progress_callback(bar, desc):
    last: dict = {}

    def cb(rec):   # the bar's postfix, and the plain line's tail when stderr is not a terminal
        if "eval_validation" in rec:
            last.update(train=f"{rec['eval_train']:.5g}", validation=f"{rec['eval_validation']:.5g}")
        bar.set(bar.n + 1, desc=desc, loss=f"{rec['loss']:.5g}", **last)

    return cb


def _tune(config, data, settings, o, base, total, desc, progress):
    bar_cm = progress(total, f"{desc} (first step compiles)") if progress else contextlib.nullcontext()
    with bar_cm as bar:
        return tune_identified(config, data, settings, base=base, hold_auto=o.hold,
                               callback=None if bar is None else _progress_callback(bar, desc))


def ident_summary(ident: dict) -> dict:
    """The identifiability keys of ``cio tune --json`` (and of the export).

    Args:
        ident: ``tune_identified``'s report.

    Returns:
        ``status``, ``held``, ``identifiability`` (the analysis' JSON-able part),
        ``identifiability_rule``.
    """
    return {"status": ident["status"], "held": ident["held"],
            "identifiability": {k: ident["analysis"][k] for k in ("names", "correlation", "condition_number",
                                                                    "no_information", "collinear",
                                                                    "information_diagonal", "positive_definite")},
            "identifiability_rule": ident["rule"]}


def _start(res) -> dict:
    h = res.history
    i = h["eval_step"].index(res.best_step)
    return {"loss_train": h["eval_train"][i], "loss_validation": h["eval_validation"][i]}


def _run_keys(res) -> dict:
    h = res.history
    return {"loss_train_initial": h["eval_train"][0], "loss_validation_initial": h["eval_validation"][0],
            "best_step": res.best_step, "steps_run": res.n_steps_run, "stopped_early": res.stopped_early,
            "covariance_scale": res.covariance_scale,
            "n_train": int(len(res.train_idx)), "n_validation": int(len(res.validation_idx)),
            "metrics_on": "validation" if len(res.validation_idx) else "training"}


def _metric_keys(m_tuned, m_def) -> dict:
    return {"nll_validation_tuned": m_tuned["nll"], "nll_validation_default": m_def["nll"],
            "nis_per_dof_validation_tuned": m_tuned["nis_per_dof"],
            "nis_per_dof_validation_default": m_def["nis_per_dof"],
            "vel_rmse_validation_tuned": m_tuned.get("vel_rmse"), "vel_rmse_validation_default": m_def.get("vel_rmse"),
            "anees_validation": m_tuned.get("anees"), "anees_validation_default": m_def.get("anees")}


def _provenance(res, data, log, o, metrics, fmt, **data_extra) -> dict:
    src = None if o.source is None else os.path.abspath(o.source)
    sha = None if o.source is None else file_sha256(o.source)
    prov = provenance(res, data=None, source=src, data_sha256=sha, metrics=metrics, format=fmt)
    prov["data"].update(n_episodes=data.n_episodes, n_steps=int(log.n_steps), episodes_option=o.episodes,
                        events=o.events, **data_extra, arrays_sha256=data_hash(data))
    return prov


def _held(data, res):
    return data.take(res.validation_idx) if len(res.validation_idx) else data.take(res.train_idx)


def _drop_truth(keys, *ms):
    for m in ms:
        for k in keys:
            m.pop(k, None)


def _tune_ekf(log, o: TuneOptions, window, progress) -> TuneReport:
    dtype = o.dtype
    use_att = {"auto": log.attitude is not None, "on": True, "off": False}[o.attitude or "auto"]
    if use_att and log.attitude is None:
        raise TuningError("the log has no /imu/attitude", field="attitude", value="on")
    contact = o.contact or ("none" if o.out else "normal")
    # the YAML target: tune the filter robot_localization's node runs (docs/ekf.md); ekf= can override
    config = dataclasses.replace(EkfConfig(contact=contact, use_attitude=use_att, **({"node": True} if o.out else {})), **o.ekf)
    spec = TuneSpace(_names(o.tune, EKF_DEFAULT_TUNE), o.q_form, o.r_form)
    base = default_params(dtype)
    if o.init:
        try:
            with open(o.init) as f:
                noise = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise TuningError(f"cannot read {o.init} as JSON ({e})", field="init") from None
        base = params_from_noise(noise, base)
    data = data_from_log(log, events=o.events, dtype=dtype, bias=bool(getattr(config, "bias", False)),
                         ground=bool(getattr(config, "ground", False)))
    has_truth = log.truth is not None and log.truth.velocity is not None
    ref = log.reference if not has_truth else None
    loss = o.loss
    if loss == "auto":   # docs/tuning.md: calibrated mse is the most accurate where truth exists
        loss = auto_loss(data) if has_truth else "nll"   # a reference is not truth: mse only when asked
    _check_loss(loss, has_truth, ref is not None and (ref.velocity is not None or ref.velocity_body is not None),
                " (import the flight with a reference stream: docs/real-logs.md)")
    segment = min(o.segment, max(1, int(log.n_steps)))  # a segment beyond the log is the whole log
    if segment:
        data = pad_time(data, segment)   # zero-information samples (as tune does): one compiled shape
    polish = o.polish if o.optimizer == "adam" else 0
    res, ident = _tune(config, data, _settings(o, loss, spec, segment, polish, None), o, base,
                       2 * (o.steps + polish), "tune", progress)
    held = _held(data, res)
    runner = getattr(res.program, "runner", None) if getattr(res.program, "crop", None) else None   # the run's pass
    m_tuned = evaluate_params(config, res.params, held, P0=res.P0, truth_idx=res.truth_idx, size=res.eval_size,
                              runner=runner)
    m_def = evaluate_params(config, base, held, truth_idx=res.truth_idx, size=res.eval_size, runner=runner)
    if not has_truth:   # NEES against a reference (an estimate, or mocap) is not a consistency check
        _drop_truth(_TRUTH_KEYS, m_tuned, m_def)
    out = {"log": None if o.source is None else str(o.source), "loss": loss,
           "loss_against": ("truth" if has_truth else f"reference: {ref.describe()}" if loss == "mse" and ref
                            else "no truth (innovations)"), "tuned": list(spec.tune), "optimizer": o.optimizer,
           "polish": polish, **_start(res), **_run_keys(res), **_metric_keys(m_tuned, m_def),
           "anees_dof": m_tuned.get("anees_dof"), "anees_bounds": m_tuned.get("anees_bounds"),
           "n_bad_steps_validation": m_tuned["n_bad_steps"],
           "wall_s": res.wall_s, "filter_episode_evals": res.n_filter_evals, "window": window,
           **ident_summary(ident),
           "Q_diag": np.diag(np.asarray(res.params.Q)).tolist(),
           "R_gyro_diag": np.diag(np.asarray(res.params.R_gyro)).tolist(),
           "R_accel_diag": np.diag(np.asarray(res.params.R_accel)).tolist()}
    exports, warnings = (), ()
    if o.out:
        layout = o.layout or "ros2"
        prov = _provenance(res, data, log, o, {"tuned": m_tuned, "default": m_def, "on": out["metrics_on"]},
                           "cio_jax.tuned/1")
        jpath = os.path.splitext(o.out)[0] + ".json"
        P0 = res.P0 if res.P0 is not None else np.asarray(data.P0[0])
        header = (f"cio tune {os.path.basename(o.source or '')}: loss {loss}, tuned {','.join(spec.tune)}, "
                  f"validation {out['loss_validation']}\nprovenance: {os.path.basename(jpath)} "
                  f"(data sha256 {prov['data']['sha256'][:16]}...)")
        rate = 1.0 / float(np.median(np.diff(np.asarray(log.time)[0]))) if log.n_steps > 1 else 100.0
        has_q = log.attitude is not None and bool(np.isfinite(np.asarray(log.valid_data("attitude"))).any())
        ex = ros_export(res.params, P0, config=config, layout=layout, use_attitude=use_att,
                        frequency=round(rate, 3), header=header, orientation_in_messages=has_q)
        warnings = tuple(ex.warnings)
        prov["identifiability"] = {"status": out["status"], "held": out["held"], **out["identifiability"],
                                   "rule": out["identifiability_rule"]}
        prov["export"] = {"yaml": os.path.basename(o.out), "layout": layout, "target": ex.settings["target"],
                          "ros": "ROS 2" if layout == "ros2" else "ROS 1", "node_parameters": ex.settings,
                          "initial_estimate_covariance": np.asarray(P0, float).tolist(),
                          "orientation_in_messages": has_q, "warnings": list(ex.warnings)}
        exports = ((o.out, ex.text, "out"), (jpath, to_json(prov, indent=2), "out_provenance"))
    return TuneReport("ekf", res, ident, out, {"tuned": m_tuned, "default": m_def}, len(held.x0), has_truth,
                      ref is not None, exports, warnings)


def loss_of_metrics(loss: str, m: dict):
    """The tuning loss from ``metrics_from_terms``' numbers (the exported parameters' loss).

    Args:
        loss: one of ``LOSSES``.
        m: the metrics.

    Returns:
        The loss value, or None where the metrics do not define it.
    """
    if loss == "nll":
        return m.get("nll")
    if loss == "mse":
        return m.get("mse")
    if loss == "truth-nll":
        return m.get("truth_nll")
    if loss == "nis":
        v = m.get("nis_per_dof")
        return abs(math.log(v)) if v and v > 0 else None
    if loss == "nees":
        v, n = m.get("anees"), m.get("anees_dof")
        return abs(math.log(v / n)) if v and n else None
    return None


def _tune_ins(log, o: TuneOptions, window, progress) -> TuneReport:
    dtype = o.dtype
    if o.aid not in (None, "auto", "none") and log.attitude is None:
        raise TuningError("the log has no /imu/attitude", field="aid", value=o.aid)
    if o.wheel and log.encoder_counts is None:
        raise TuningError("the log has no /encoder/counts", field="wheel")
    data, setup = ins_data_from_log(log, events=o.events, aid=o.aid or "auto", aid_rate_hz=o.aid_rate,
                                    ground=(o.ground or "on") == "on", wheel=bool(o.wheel), dtype=dtype)
    config = setup.config
    names = _names(o.tune, INS_DEFAULT_TUNE)
    if o.tune is None:   # the default list without the σ of updates this filter does not make
        drop = {"normal_std"} if setup.events == "none" else set()
        drop |= {"ground_lateral_std", "ground_vertical_std"} if not config.ground else set()
        drop |= {"aid_tilt_std"} if config.aid == "none" else set()
        names = tuple(n for n in names if n not in drop)
    spec = TuneSpace(names)
    has_truth = log.truth is not None and log.truth.velocity is not None and log.truth.quat is not None
    ref = log.reference if not has_truth else None
    has_ref = ref is not None and (ref.velocity is not None or ref.velocity_body is not None)
    loss = o.loss
    if loss == "auto":   # docs/tuning.md, "Tuning the INS": not mse (it cannot see the noise's scale)
        loss = "truth-nll" if has_truth else "nll"
    _check_loss(loss, has_truth, has_ref, "")
    segment = min(o.segment, max(1, int(log.n_steps)))
    data = pad_time(data, segment)
    res, ident = _tune(config, data, _settings(o, loss, spec, segment, 0, False), o, None, 2 * o.steps,
                       "tune INS", progress)
    base = default_ins_params(dtype)
    held = _held(data, res)
    m_tuned = evaluate_params(config, res.params, held, truth_idx=res.truth_idx, size=res.eval_size)
    m_def = evaluate_params(config, base, held, truth_idx=res.truth_idx, size=res.eval_size)
    # what cio evaluate sees
    m_all = evaluate_params(config, res.params, data, truth_idx=res.truth_idx, size=res.eval_size)
    m_fit = evaluate_params(config, res.params, data.take(res.train_idx), truth_idx=res.truth_idx,
                            size=res.eval_size)
    loss_exported = loss_of_metrics(loss, m_fit)
    for n, hd in ident["held"].items():   # with a calibrated scale, the held values carry it too
        hd["exported_value"] = float(ins_value(res.params, n))
    if not has_truth:
        _drop_truth(("anees", "anees_dof", "anees_bounds", "anees_inside", "truth_nll"), m_tuned, m_def, m_all)
    values = {n: float(ins_value(res.params, n)) for n in spec.tune}
    defaults = {n: float(ins_value(base, n)) for n in spec.tune}
    cfg = {**dataclasses.asdict(config), "aid_rate_hz": setup.aid_rate_hz if config.aid != "none" else None}
    out = {"log": None if o.source is None else str(o.source), "estimator": "ins", "loss": loss,
           "loss_against": ("truth (world-frame velocity)" if has_truth else f"reference: {ref.describe()}"
                            if loss == "mse" and has_ref else "no truth (innovations)"),
           "tuned": list(spec.tune), "optimizer": o.optimizer, **ident_summary(ident),
           "values": values, "defaults": defaults, "config": cfg,
           "events": setup.events, "events_reason": setup.events_reason,
           **_start(res), "loss_exported": loss_exported, **_run_keys(res), **_metric_keys(m_tuned, m_def),
           "vel_world_rmse_all_tuned": m_all.get("vel_rmse"), "n_bad_steps_validation": m_tuned["n_bad_steps"],
           "wall_s": res.wall_s, "filter_episode_evals": res.n_filter_evals, "window": window}
    exports = ()
    if o.out:
        prov = _provenance(res, data, log, o, {"tuned": m_tuned, "default": m_def, "on": out["metrics_on"],
                                               "all": m_all}, INS_FORMAT,
                           events_used=setup.events, window=window)
        prov["config"] = cfg
        prov["identifiability"] = {"status": ident["status"], "held": ident["held"],
                                   **out["identifiability"], "rule": ident["rule"]}
        prov["values"], prov["defaults"] = values, defaults
        prov["loss_exported"] = loss_exported   # the tune loss of these parameters on the training episodes
        prov["export"] = {"json": os.path.basename(o.out), "estimator": "ins",
                          "use": "cio evaluate LOG.h5 --estimator ins --params " + os.path.basename(o.out)}
        exports = ((o.out, to_json(prov, indent=2), "out"),)
    return TuneReport("ins", res, ident, out, {"tuned": m_tuned, "default": m_def}, len(held.x0), has_truth,
                      ref is not None, exports, (), setup)


def tune_log(log, options: TuneOptions = TuneOptions(), *,
             progress: Callable[[int, str], Any] | None = None) -> TuneReport:
    """Tune a flight log's filter noise: ``cio tune``'s workflow.

    Args:
        log: a ``FlightLog`` (its episodes selected).
        options: the ``TuneOptions``.
        progress: ``progress(total, desc)`` → a context manager yielding a bar with ``n``
            and ``set(n, desc=..., **postfix)`` (the CLI's), or None.

    Returns:
        The ``TuneReport`` (files not yet written: ``write_outputs``).

    Raises:
        TuningError: an option the log cannot serve (named by its field).
        NonFiniteLoss: the loss or its gradient became NaN/Inf.
    """
    window = None
    if options.window is not None:
        log, window = windows(log, options.window)
    if options.estimator == "ins":
        return _tune_ins(log, options, window, progress)
    return _tune_ekf(log, options, window, progress)


def write_outputs(report: TuneReport, *, plot: str | None = None) -> list[str]:
    """Write the report's files: the loss curves into ``plot``, then its exports.

    Args:
        report: ``tune_log``'s report.
        plot: a directory for the curves, or None.

    Returns:
        The paths written, in order.

    Raises:
        WriteError: an OS error while writing (field ``out`` or ``out_provenance``).
    """
    files = plot_history(report.result, plot) if plot else []
    for path, text, field in report.exports:
        try:
            write_text_atomic(path, text)
        except WriteError as e:
            raise WriteError(e.detail, field=field) from None
        files.append(path)
    return files
