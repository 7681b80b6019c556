"""Thrust fit: errors, options, data containers and the result type (no computation).

See ``cio_jax.sysid._thrust`` for the physics and how the modules compose:
_types (this) -> _prepare (masks, windows, arrays) -> _model (parameters, residuals,
loss, closed form) -> _optimize (compiled L-BFGS rounds) -> _stats (Hessian, HAC,
diagnostics) -> _thrust (``fit_thrust``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from cio_jax.errors import CioError
from cio_jax.jsonio import to_json
from cio_jax.model import VehicleConfig


class SysidError(CioError):
    """The log cannot support the requested fit (names what is missing)."""


# PWM is normalised inside the fit, x = (pwm - PWM_CENTER) / PWM_HALF, for conditioning.
PWM_CENTER, PWM_HALF = 1500.0, 500.0


# --------------------------------------------------------------------------- options

@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Static fit settings (hashable: one compiled fitter per distinct value)."""

    inputs: str = "auto"            # "speed" | "pwm" | "auto" (speed if logged, else PWM)
    fit_cq: bool = True
    motor_lag: bool = False         # also fit a first-order motor time constant
    window: int = 10                # samples per moment window
    rounds: int = 3                 # reweighting / outlier rounds (>= 1)
    outlier_sigma: float = 5.0      # |r_f| > k sigma (robust) -> contact, excluded
    guard_s: float = 0.1            # exclusion guard around contacts / mode changes [s]
    min_input_frac: float = 0.2     # rotors below this fraction of hover (speed or thrust) -> not flying
    use_truth: bool = True          # exclude truth in_collision / floor_contact when present
    force_only: bool = False        # fit the force balance alone (no moment windows; C_Q held)
    accel_bias: bool = True         # fit a constant accelerometer bias per episode (x, y, z; x, y with PWM
                                    # inputs, whose constant thrust term absorbs a z bias)
    com_offset: bool = False        # fit the CoM offset (x, y) from the rotor plane's centre
    bias_auto: bool = True          # with accel_bias: an axis the data cannot separate from the thrust
                                    # (identifiability rule, ``_ident``) is held at 0 and reported
    bias_fixed: tuple = ()          # bias axes held at 0 (set by the identifiability rule; 0, 1, 2 = x, y, z)
    ct_from: str = "auto"           # "force": C_T and the bias from the force rows, C_Q (CoM offset) from the
                                    # moment rows with C_T held; "joint": all rows together; "auto": joint
                                    # only when the moment rows pass the balance check, else "force"
    hold_core: bool = False         # internal (the moment stage): C_T / the PWM map held at the config's
    bias_bound: float = 0.5         # [m/s^2] the largest accelerometer bias a consumer MEMS IMU plausibly has
    hac_lags: int | None = None     # Newey-West bandwidth (samples); None: from the residuals' autocorrelation
    wheel_rate_span: int = 1        # encoder rate: central difference over +-span samples (wider: less
                                    # quantisation noise, more lag bias; 5 biases C_Q by ~0.1 %)
    max_iter: int = 300             # L-BFGS iterations per round
    chunk: int = 25                 # iterations per compiled chunk (progress granularity)
    gtol: float = 1e-9              # stop when |grad| (normalised loss) below this,
    ftol: float = 1e-15             # or when an iteration lowers the loss by less than ftol * loss

    def compile_key(self) -> "FitOptions":
        """The options the compiled functions depend on (others are host-side only)."""
        return FitOptions(fit_cq=self.fit_cq and not self.force_only, motor_lag=self.motor_lag, window=self.window,
                          force_only=self.force_only, accel_bias=self.accel_bias, com_offset=self.com_offset,
                          bias_fixed=tuple(sorted(set(self.bias_fixed))), hold_core=self.hold_core)

    @property
    def fits_cq(self) -> bool:
        return self.fit_cq and not self.force_only

    def __post_init__(self):
        if self.inputs not in ("auto", "speed", "pwm"):
            raise SysidError(f"expected 'auto', 'speed' or 'pwm', got {self.inputs!r}", field="inputs")
        if self.window < 2:
            raise SysidError(f"expected >= 2 samples, got {self.window}", field="window")
        if self.rounds < 1:
            raise SysidError(f"expected >= 1, got {self.rounds}", field="rounds")
        if self.force_only and self.com_offset:
            raise SysidError("the CoM offset is seen only by the moment balance; not with force_only",
                             field="com_offset")
        if self.ct_from not in ("auto", "force", "joint"):
            raise SysidError(f"expected 'auto', 'force' or 'joint', got {self.ct_from!r}", field="ct_from")
        if any(a not in (0, 1, 2) for a in self.bias_fixed):
            raise SysidError(f"expected axes 0, 1, 2 (x, y, z), got {self.bias_fixed!r}", field="bias_fixed")
        if not self.bias_bound > 0:
            raise SysidError(f"expected > 0 m/s^2, got {self.bias_bound!r}", field="bias_bound")
        if self.hac_lags is not None and self.hac_lags < 0:
            raise SysidError(f"expected >= 0 samples, got {self.hac_lags}", field="hac_lags")


# --------------------------------------------------------------------------- data

class FitData(NamedTuple):
    """Arrays for the loss (a pytree; every field traced)."""

    accel: jnp.ndarray          # (E, T, 3) specific force
    inputs: jnp.ndarray         # (E, T, R) rotor speed [rev/s] or PWM [us]
    dt: jnp.ndarray             # (E, T) sample interval, dt[:, 0] = dt[:, 1]
    h: jnp.ndarray              # (E,) median sample interval (the motor-lag filter's step)
    mask_f: jnp.ndarray         # (E, T) float 0/1: free-flight samples
    dH: jnp.ndarray             # (E, W, 3) H(t_e) - H(t_s) + int gamma x H over each window
    mask_m: jnp.ndarray         # (E, W) float 0/1: windows entirely in free flight
    w_start: jnp.ndarray        # (W,) int window start indices
    sig_f: jnp.ndarray          # (3,) residual scales [N]
    sig_m: jnp.ndarray          # (3,) residual scales [N m s]


@dataclasses.dataclass
class Prepared:
    data: FitData
    inputs: str
    cfg: VehicleConfig
    params: Any
    flags: dict                 # counts of excluded samples by reason
    time: np.ndarray
    base_mask: np.ndarray       # (E, T) before outlier detection


# --------------------------------------------------------------------------- results

@dataclasses.dataclass
class ThrustFit:
    """The result of ``fit_thrust``: values, errors, diagnostics, status and the
    fitted vehicle; ``to_dict`` / ``to_json`` are its JSON report.
    """

    inputs: str
    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]
    corr: np.ndarray
    residuals: dict[str, Any]
    samples: dict[str, int]
    closed_form: dict[str, Any] | None
    iterations: list[int]
    optimiser_converged: bool
    loss_history: list[float]
    vehicle: VehicleConfig
    stderr_robust: dict = dataclasses.field(default_factory=dict)
    timing: dict = dataclasses.field(default_factory=dict)
    warnings: list = dataclasses.field(default_factory=list)
    accel_bias: list | None = None            # per episode (3,) [m/s^2] with stderr, when fitted
    diagnostics: dict = dataclasses.field(default_factory=dict)
    written: dict = dataclasses.field(default_factory=dict)   # which fitted values the vehicle config took
    status: str = "converged"                 # converged | not-converged | unidentifiable | implausible | misfit
    status_reasons: list = dataclasses.field(default_factory=list)
    identifiability: dict = dataclasses.field(default_factory=dict)
    plausibility: dict = dataclasses.field(default_factory=dict)
    plot_data: dict = dataclasses.field(repr=False, default_factory=dict)   # raw m a_z, sum n^2 (or thrust)
    r_f: np.ndarray = dataclasses.field(repr=False, default=None)
    r_m: np.ndarray = dataclasses.field(repr=False, default=None)
    mask_f: np.ndarray = dataclasses.field(repr=False, default=None)
    mask_m: np.ndarray = dataclasses.field(repr=False, default=None)
    time: np.ndarray = dataclasses.field(repr=False, default=None)

    @property
    def converged(self) -> bool:
        """True only when the fit is trustworthy: the optimiser converged, every parameter
        is identified, the plausibility checks pass (``status == "converged"``)."""
        return self.status == "converged"

    def to_dict(self) -> dict:
        return {
            "inputs": self.inputs,
            "parameters": {k: {"value": self.values[k], "stderr": self.stderr[k],
                               **({"stderr_robust": self.stderr_robust[k]} if k in self.stderr_robust else {})}
                           for k in self.values},
            "correlation": {"names": list(self.names), "matrix": np.asarray(self.corr).tolist()},
            "residuals": self.residuals, "samples": self.samples, "closed_form": self.closed_form,
            "iterations": self.iterations, "status": self.status, "status_reasons": list(self.status_reasons),
            "converged": self.converged, "optimiser_converged": self.optimiser_converged,
            "identifiability": self.identifiability, "plausibility": self.plausibility, "timing_s": self.timing,
            "warnings": list(self.warnings), "accel_bias": self.accel_bias, "diagnostics": self.diagnostics,
            "vehicle_written": self.written,
        }

    def to_json(self, indent: int | None = 2) -> str:
        """Through the package's one encoder (NaN/inf -> null)."""
        return to_json(self.to_dict(), indent)


