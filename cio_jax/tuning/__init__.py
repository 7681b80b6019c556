"""Covariance tuning for deployment (issue 11): gradient descent through the EKF
on its noise parameters, Allan-variance starting values from a static segment,
and export as robot_localization YAML with a provenance JSON.  See docs/tuning.md.

Public API::

    Spec(tune, q_form, r_form), TUNABLE, LOSSES
    TuneData, data_from_log(log, ...), data_from_simulation(d, P0=...), data_hash
    init_theta(spec, params, P0), apply_theta(spec, theta, params, P0)
    run_terms(config, params, data, ...), loss_from_terms, metrics_from_terms
    tune(config, data, loss=..., spec=..., ...) -> TuneResult       (optax driver)
    auto_loss(data): truth-nll with truth, else nll (cio tune's default)
    evaluate_params(config, params, data) -> metrics; eval_runner(config, truth_idx): the jitted forward pass
    provenance(result, ...), load_params(path), params_from_noise(noise, base), plot_history
    allan_noise(time, gyro, accel, ...), plot_allan, stillness        (noise.py)
    the INS (tune(InsConfig, ...)): ins_data_from_log, INS_TUNABLE, INS_DEFAULT_TUNE, load_ins_params (ins.py)
    identifiability at the solution: tune_identified, analyse                            (ident.py)
    TuningError, NonFiniteLoss
"""

from cio_jax.tuning.tune import (
    LOSSES, TUNABLE, NonFiniteLoss, Spec, Terms, TuneData, TuneResult, TuningError, apply_theta, auto_loss,
    data_from_log, data_from_simulation, data_hash, eval_runner, evaluate_params, init_theta, load_params,
    loss_from_terms, metrics_from_terms, pad_time, params_from_noise, plot_history, provenance, run_terms,
    split_episodes, truth_states, tune, COVARIANCE_FIELDS, consistency_scale, scale_covariances,
)
from cio_jax.tuning.noise import allan_channel, allan_noise, plot_allan, stillness
from cio_jax.tuning.tune import node_data  # robot_localization's node mode

__all__ = [
    "allan_channel", "allan_noise", "plot_allan", "stillness",
    "LOSSES", "TUNABLE", "NonFiniteLoss", "Spec", "Terms", "TuneData", "TuneResult", "TuningError",
    "apply_theta", "auto_loss", "data_from_log", "data_from_simulation", "data_hash", "eval_runner", "evaluate_params",
    "init_theta",
    "load_params", "loss_from_terms", "metrics_from_terms", "pad_time", "params_from_noise", "plot_history",
    "provenance", "run_terms", "split_episodes", "truth_states", "tune",
    "COVARIANCE_FIELDS", "consistency_scale", "scale_covariances",
]
from cio_jax.tuning.ins import INS_DEFAULT_TUNE, INS_FORMAT, INS_TUNABLE, ins_data_from_log, load_ins_params
from cio_jax.tuning.ident import analyse, tune_identified

__all__ += ["node_data"]
__all__ += ["INS_DEFAULT_TUNE", "INS_FORMAT", "INS_TUNABLE", "ins_data_from_log", "load_ins_params", "analyse",
            "tune_identified"]
