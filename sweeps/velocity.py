"""The velocity metrics of a sweep (``vel_rmse_cio_m_s``, ``vel_rmse_imu_m_s``): the
point's velocity estimator run with the detector's events (CIO) and on the IMU alone;
with the strapdown INS also the drag-aided pair (``vel_rmse_cio_drag_m_s``,
``vel_rmse_drag_m_s``: CIO + rotor drag and IMU + rotor drag, the vehicle's drag model at
hover μ times ``ekf.drag_mu_scale``).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import jax
import numpy as np

from cio_jax import ekf as ins
from cio_jax.ekf import VEL, EkfConfig, align, default_params, make_inputs, run_batch
from cio_jax.pipeline import drag_setup_arrays, events_from_truth, initial_state, run_cio_and_imu, truth_start
from cio_jax.sensors import SensorParams

#: the sweep's velocity estimator (``ekf.estimator``) and the INS's start (``ekf.start``) by default:
#: the truth at the first sample, because the sweep's episodes start in motion (the wall
#: family: 4 of 4 episodes without a still span, so the alignment can only level; CIO 0.266
#: m/s from that levelled start against 0.178 from the truth, docs/sweeps.md)
DEFAULT_VEL_ESTIMATOR = "ins"
DEFAULT_INS_START = "truth"

_EKF_RUNNER: dict = {}   # the jitted filter runs, one per estimator (this module is a driver: it jits)


def velocity_errors(p: dict[str, Any], tgrid, truth, accel, gyro, in_event, normal_hat, n: int, imu_cache: dict,
                    sensor_key, mode=None, drag_vehicle=None) -> tuple:
    """Per-episode sum |v^ - v|^2 (body frame) for CIO (events from the detector, the
    ``after`` rule of ``pipeline.events_from_truth``) and the same estimator on the IMU
    alone (cached per sensor/estimator parameters: it does not see the detector), and
    the sample counts.  ``ekf.estimator`` "ins" (default): the strapdown INS of
    ``cio evaluate`` (``_ins_rmse``); "ekf": robot_localization's 15 states with the
    ``ekf.contact`` update, from the truth at the first sample, no attitude input.

    Args:
        p: the point's parameters (``ekf.*``, ``sensors.*``).
        tgrid: (T,) sample times.
        truth: the truth arrays of the unit (``position``, ``quat``, ``velocity``: (n, T, ...)).
        accel, gyro: (E, T, 3) IMU readings (E >= n: padded episodes).
        in_event, normal_hat: (E, T) detector in-event and (E, T, 3) normal estimate.
        n: the unit's real episodes (the rest is padding).
        imu_cache: the IMU-only results already computed in this unit (updated).
        sensor_key: the point's ``sensors.*`` values, sorted (key, value) pairs.
        mode: (E, T) flight mode (1: rolling; the INS's ground constraint) or None.
        drag_vehicle: the ``VehicleConfig`` whose drag model the drag-aided INS runs use
            (``pipeline.drag_setup_arrays``), or None (no drag-aided runs).

    Returns:
        (CIO sum, IMU-only sum, samples), each (n,); with ``drag_vehicle`` (the INS
        only) (CIO sum, IMU-only sum, CIO + drag sum, IMU + drag sum, samples), the
        drag sums NaN where the vehicle has no drag model.
    """
    if p.get("ekf.estimator", DEFAULT_VEL_ESTIMATOR) == "ins":
        return _ins_rmse(p, tgrid, truth, accel, gyro, in_event, normal_hat, n, imu_cache, sensor_key, mode,
                         drag_vehicle)
    if "run" not in _EKF_RUNNER:
        _EKF_RUNNER["run"] = jax.jit(run_batch, static_argnums=0)
    run = _EKF_RUNNER["run"]
    E, T = in_event.shape
    kw = {k.split(".", 1)[1]: float(v) for k, v in p.items()
          if k.startswith("ekf.") and k not in ("ekf.contact", "ekf.estimator", "ekf.start", "ekf.drag_mu_scale")}
    params = default_params(**kw)
    cfg = EkfConfig(contact=p.get("ekf.contact", "parallel"), use_attitude=False)
    time_ = np.broadcast_to(np.asarray(tgrid)[None, :], (E, T))
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], E - n, axis=0)]) if n < E else x  # noqa: E731
    vel = pad(truth["velocity"])
    x0, P0 = initial_state(pad(truth["position"][:, 0]), pad(truth["quat"][:, 0]), vel[:, 0], gyro[:, 0],
                           accel[:, 0])

    def sq(out):
        e = np.asarray(out.x)[..., VEL] - vel
        return np.sum(e * e, axis=(1, 2))[:n]

    coll, nrm = events_from_truth(in_event, normal_hat, "after")
    key = ("ekf", sensor_key, tuple(sorted(kw.items())))
    pair = run_cio_and_imu(cfg, params, make_inputs(time_, gyro, accel, None, coll, nrm), x0, P0, runner=run,
                           imu=imu_cache.get(key))
    if key not in imu_cache:
        imu_cache[key] = sq(pair.imu)   # the baseline's error sums stand in for its outputs next time
    return sq(pair.cio), imu_cache[key], np.full(n, float(T))


def _ins_rmse(p, tgrid, truth, accel, gyro, in_event, normal_hat, n, imu_cache, sensor_key, mode, drag_vehicle=None):
    """``velocity_errors`` for the strapdown INS: the configuration of ``cio evaluate``'s
    default (1-D normal update with ``ekf.normal_std``, the ground constraint while
    ``mode`` = 1, no attitude aid), its noise from the point's IMU (the default
    ``SensorParams`` with the point's ``sensors.*`` densities and random walks), started
    from the truth at the first sample (``ekf.start`` "truth", the default: biases zero
    with their priors) or from the start-up alignment ("align": zero-velocity updates in
    a pre-mission rest, a levelled-only start where there is none)."""
    if "ins" not in _EKF_RUNNER:
        _EKF_RUNNER["ins"] = jax.jit(ins.run_ins_batch, static_argnums=0)
    run = _EKF_RUNNER["ins"]
    E, T = in_event.shape
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], E - n, axis=0)]) if n < E else x  # noqa: E731
    sp = SensorParams.default()
    imu_kw = {k: float(v) for k, v in sensor_key if k.split(".", 1)[1] in
              ("accel_density", "gyro_density", "accel_bias_rw", "gyro_bias_rw")}
    sp = sp._replace(**{k.split(".", 1)[1]: v for k, v in imu_kw.items()})
    kw = {} if "ekf.normal_std" not in p else {"normal_std": float(p["ekf.normal_std"])}
    params = ins.default_ins_params(np.float64, sp, **kw)
    start = p.get("ekf.start", DEFAULT_INS_START)
    time_ = np.broadcast_to(np.asarray(tgrid)[None, :], (E, T))
    vel = pad(truth["velocity"])
    if start == "align":
        al = align(time_, np.asarray(accel), np.asarray(gyro), accel_density=float(sp.accel_density),
                   gyro_density=float(sp.gyro_density))
        x0, P0, zupt = al.x0, al.P0, al.rest
    else:
        tr = SimpleNamespace(**{k: pad(truth[k]) for k in ("position", "velocity", "quat")})
        x0, P0 = truth_start(SimpleNamespace(truth=tr))
        zupt = np.zeros((E, T), bool)
    rolling = np.zeros((E, T), bool) if mode is None else np.asarray(mode) == 1
    cfg = ins.InsConfig(contact="normal", ground=True, zupt=True)
    coll, nrm = events_from_truth(in_event, normal_hat, "after")
    inputs = ins.make_ins_inputs(time_, gyro, accel, collision=coll, normal=nrm, rolling=rolling, zupt=zupt,
                                 dtype=np.float64)

    def sq(out):
        e = np.asarray(out.v_body) - vel
        return np.sum(e * e, axis=(1, 2))[:n]

    key = ("ins", start, sensor_key, tuple(sorted(kw.items())))
    if drag_vehicle is None:
        pair = run_cio_and_imu(cfg, params, inputs, x0, P0, runner=run, imu=imu_cache.get(key))
        if key not in imu_cache:
            imu_cache[key] = sq(pair.imu)
        return sq(pair.cio), imu_cache[key], np.full(n, float(T))
    scale = float(p.get("ekf.drag_mu_scale", 1.0))
    setup = drag_setup_arrays(drag_vehicle, params, np.zeros((E, T), np.int8) if mode is None else mode,
                              float(np.median(np.diff(tgrid))), drag_mu_scale=scale, in_event=in_event, zupt=zupt)
    if setup.mode is None:
        pair = run_cio_and_imu(cfg, params, inputs, x0, P0, runner=run, imu=imu_cache.get(key))
        if key not in imu_cache:
            imu_cache[key] = sq(pair.imu)
        nan = np.full(n, np.nan)
        return sq(pair.cio), imu_cache[key], nan, nan, np.full(n, float(T))
    dkey = key + (("drag_mu_scale", scale),)
    runs = run_cio_and_imu(cfg, setup.params, inputs._replace(drag_mu=setup.mu), x0, P0, runner=run,
                           imu=imu_cache.get(key), drag=True, drag_imu=imu_cache.get(dkey))
    if key not in imu_cache:
        imu_cache[key] = sq(runs.imu)
    if dkey not in imu_cache:
        imu_cache[dkey] = sq(runs.drag)
    return sq(runs.cio), imu_cache[key], sq(runs.cio_drag), imu_cache[dkey], np.full(n, float(T))


