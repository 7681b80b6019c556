"""``demo``: the whole data flow on built-in defaults, in about a minute.

scenario (flying wall collisions) -> native MuJoCo -> IMU/encoder models -> force
observer (5a) -> detector (8, force term) -> metrics against MuJoCo's contact
forces -> HDF5 log.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from cio_jax.detection import DetectorConfig, inputs_from_log
from cio_jax.io import read_log
from cio_jax.pipeline.detect import detect
from cio_jax.pipeline.estimators import EstimatorConfig, estimator_params, run_estimators
from cio_jax.sim import Scenario, simulate_to_file

#: the demo's scenario family: flying wall collisions
DEMO_SCENARIO = "wall"


def demo(cfg, episodes: int, seed: int, out: str, threshold: float | None = None, progress=None) -> dict:
    """Simulate flying wall collisions, detect them from the IMU, score, write the log.

    The simulation runs in float64 whatever JAX's precision; the estimators see only
    what a logged flight has (the log is read back) and run in JAX's default float.

    Args:
        cfg: the VehicleConfig.
        episodes: how many episodes to simulate.
        seed: PRNG seed.
        out: where to write the simulated log (HDF5).
        threshold: detection threshold on sqrt(W) [N] (default: the detector's default).
        progress: called with the number of episodes simulated since the last call.

    Returns:
        A JSON-able dict: the log's size and sample time, the detector's terms and
        threshold, recall, precision, false alarms, onset latency, normal, force and
        impulse errors against MuJoCo's contact forces, the observer's bandwidth, the
        log's path and the times taken [s].
    """
    t0 = time.perf_counter()
    scenario = Scenario(DEMO_SCENARIO)
    with jax.enable_x64(True):  # the simulated log does not depend on the estimators' precision
        sim = simulate_to_file(out, cfg, scenario, episodes, backend="native", seed=seed, chunk=min(episodes, 256),
                               progress=progress)
    t_sim = time.perf_counter() - t0

    log = read_log(out)                       # the estimators see only what a logged flight has
    vp = type(cfg.params()).from_config(cfg, dtype=jax.numpy.zeros(()).dtype)
    inputs, dt = inputs_from_log(log, vp)
    kw = {} if threshold is None else {"threshold_on": threshold}
    settings = estimator_params(vp, dt, **kw)
    config = EstimatorConfig(detector=DetectorConfig(terms=("force",)))
    run = jax.jit(run_estimators, static_argnames="config")
    det = detect(inputs, vp, settings, config, dt=dt, truth=log.truth, runner=run)
    metrics = det.scores
    k_f = float(np.asarray(settings.observer.k_force))
    t_all = time.perf_counter() - t0
    peak = np.linalg.norm(log.truth.contact_force, axis=-1).max(axis=1)
    return {
        "episodes": log.n_episodes, "samples_per_episode": log.n_steps, "sample_time_s": dt,
        "scenario": "wall (flying collisions, native MuJoCo)",
        "detector": {"terms": ["force"], "threshold_N": float(np.asarray(settings.detector.threshold_on))},
        "recall": metrics["recall"], "precision": metrics["precision"],
        "false_alarms_per_min": metrics["false_alarms_per_min"],
        "onset_latency_s": metrics["onset_latency_s"],
        "normal_angle_err_deg": metrics["normal_angle_err_deg"],
        "force_rmse_N": metrics["force_rmse"],
        "observer_bandwidth_per_s": k_f,
        "force_rmse_filtered_N": metrics["force_rmse_filtered"],
        "impulse_rel_err_median": metrics["impulse_rel_err_median"],
        "impulse_rel_err_mean": metrics["impulse_rel_err_mean"],
        "impulse_true_median_Ns": metrics["impulse_true_median_Ns"],
        "force_dir_err_deg": metrics["force_dir_err_deg"],
        "force_dir_err_median_deg": metrics["force_dir_err_median_deg"],
        "friction_angle_deg": metrics["friction_angle_deg"],
        "n_truth_events": metrics["n_truth"], "n_hits": metrics["n_hits"],
        "median_peak_contact_force_N": float(np.median(peak)),
        "log": sim["out"], "sim_time_s": t_sim, "total_time_s": t_all,
        "float": str(np.asarray(det.out.sqrt_W).dtype),
    }
