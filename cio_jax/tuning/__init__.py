"""Covariance tuning for deployment: gradient descent through the EKF (or the INS) on
its noise parameters, Allan-variance starting values from a static segment, the
identifiability rule at the solution, and export as robot_localization YAML with a
provenance JSON.  See docs/tuning.md.

Public API::

    tune_log(log, TuneOptions) -> TuneReport; write_outputs(report, ...)   the cio tune workflow
    tune(config, data, TuneSettings(...), base=...) -> TuneResult; make_optimizer(name, lr, steps)
    tune_identified(config, data, settings) -> (TuneResult, report); analyse           (ident.py)
    TuneSpace(tune, q_form, r_form), TUNABLE, LOSSES
    TuneData, data_from_log(log, ...), data_from_simulation(d, P0=...), data_hash, windows
    init_theta(spec, params, P0), apply_theta(spec, theta, params, P0)
    run_terms(config, params, data, ...), loss_from_terms, metrics_from_terms
    auto_loss(data): mse with velocity truth, else nll
    evaluate_params(config, params, data) -> metrics; eval_runner(config, truth_idx)
    provenance(result, ...), load_params(path), params_from_noise(noise, base), plot_history
    allan_noise(time, gyro, accel, ...), noise_log(log, ...), plot_allan, stillness   (noise.py)
    the INS: ins_data_from_log, INS_TUNABLE, INS_DEFAULT_TUNE, load_ins_params           (ins.py)
    TuningError, NonFiniteLoss
"""

from cio_jax.tuning.data import (
    NonFiniteLoss, TuneData, TuningError, data_from_log, data_from_simulation, data_hash, node_data, pad_time,
    split_episodes, truth_states, windows,
)
from cio_jax.tuning.export import load_params, params_to_dict, plot_history, provenance
from cio_jax.tuning.ident import analyse, tune_identified
from cio_jax.tuning.ins import INS_DEFAULT_TUNE, INS_FORMAT, INS_TUNABLE, ins_data_from_log, load_ins_params
from cio_jax.tuning.losses import LOSSES, Terms, loss_from_terms, metrics_from_terms, run_terms
from cio_jax.tuning.noise import allan_channel, allan_noise, noise_log, plot_allan, stillness
from cio_jax.tuning.params import (
    COVARIANCE_FIELDS, TUNABLE, TuneSpace, apply_theta, consistency_scale, init_theta, params_from_noise, scale_covariances,
)
from cio_jax.tuning.program import StepProgram, TuneSettings, eval_runner, make_optimizer
from cio_jax.tuning.tune import TuneResult, auto_loss, evaluate_params, tune
from cio_jax.tuning.workflow import TuneOptions, TuneReport, tune_log, write_outputs

__all__ = [
    "COVARIANCE_FIELDS", "INS_DEFAULT_TUNE", "INS_FORMAT", "INS_TUNABLE", "LOSSES", "TUNABLE",
    "NonFiniteLoss", "TuneSpace", "StepProgram", "Terms", "TuneData", "TuneOptions", "TuneReport", "TuneResult",
    "TuneSettings", "TuningError",
    "allan_channel", "allan_noise", "analyse", "apply_theta", "auto_loss", "consistency_scale", "data_from_log",
    "data_from_simulation", "data_hash", "eval_runner", "evaluate_params", "init_theta", "ins_data_from_log",
    "load_ins_params", "load_params", "loss_from_terms", "make_optimizer", "metrics_from_terms", "node_data", "noise_log",
    "pad_time", "params_from_noise", "params_to_dict", "plot_allan", "plot_history", "provenance", "run_terms",
    "scale_covariances", "split_episodes", "stillness", "truth_states", "tune", "tune_identified", "tune_log",
    "windows", "write_outputs",
]
