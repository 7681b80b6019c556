"""Encoder quantisation-noise theory (paper section 2.5, Appendix A), exact and
differentiable, with a Monte-Carlo validator.  See docs/quantization.md.

All functions are pure jax.numpy (no jit, no global flag): call them with float64
enabled (``jax.config.update("jax_enable_x64", True)`` in your entry point, or
``with jax.enable_x64(True):``).
"""

from cio_jax.quantization._design import (
    Design,
    NoiseSensitivity,
    bandwidth,
    cascade_required_bits,
    equal_tau_for_bandwidth,
    noise_sensitivity,
    optimal_time_constants,
)
from cio_jax.quantization._lyapunov import (
    LTISystem,
    impulse_response,
    is_stable,
    noise_gain,
    output_variance,
    series,
    solve_discrete_lyapunov,
    spectral_radius,
    steady_state_covariance,
)
from cio_jax.quantization._montecarlo import (
    UNIFORM_EXCESS_KURTOSIS,
    MCResult,
    WheelMotion,
    counts_per_sample,
    mc_standard_error,
    monte_carlo,
    monte_carlo_cascade,
    smooth_motion,
    white_motion,
)
from cio_jax.quantization._report import MAX_BITS, EncoderReport, encoder_report, plot_encoder_noise
from cio_jax.quantization._rule import (
    integer_bits,
    max_step_for_signal,
    required_bits,
    torque_noise_gain,
    torque_noise_std,
    velocity_noise_std,
)
from cio_jax.quantization._theory import (
    ESTIMATORS,
    FORMS,
    FORMULAS,
    bits_from_step,
    cascade_ratio,
    derivative_gain,
    estimator_system,
    momentum_observer,
    one_stage_variance,
    pseudo_differentiator,
    quantization_step,
    quantization_variance,
    stage_time_constants,
    two_stage_variance_exact,
    two_stage_variance_paper,
)

__all__ = [
    # Lyapunov machinery (21, 22)
    "LTISystem", "series", "spectral_radius", "is_stable", "solve_discrete_lyapunov",
    "steady_state_covariance", "output_variance", "noise_gain", "impulse_response",
    # theory (23-27, 10)
    "ESTIMATORS", "FORMULAS", "FORMS", "quantization_step", "quantization_variance", "bits_from_step",
    "pseudo_differentiator", "momentum_observer", "estimator_system", "stage_time_constants",
    "one_stage_variance", "two_stage_variance_paper", "two_stage_variance_exact",
    "cascade_ratio", "derivative_gain", "torque_noise_gain", "torque_noise_std",
    "velocity_noise_std", "required_bits", "integer_bits", "max_step_for_signal",
    # design
    "NoiseSensitivity", "noise_sensitivity", "cascade_required_bits", "bandwidth",
    "equal_tau_for_bandwidth", "Design", "optimal_time_constants",
    # Monte Carlo
    "UNIFORM_EXCESS_KURTOSIS", "WheelMotion", "white_motion", "smooth_motion",
    "counts_per_sample", "MCResult", "monte_carlo", "monte_carlo_cascade", "mc_standard_error",
    # the encoder-resolution report
    "MAX_BITS", "EncoderReport", "encoder_report", "plot_encoder_noise",
]
