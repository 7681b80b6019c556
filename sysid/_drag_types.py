"""Drag fit: options and the result type (no computation; docs/sysid.md, "Drag fitting")."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from cio_jax.jsonio import to_json
from cio_jax.model import VehicleConfig
from cio_jax.sysid._types import SysidError

# Plausibility bounds (docs/sysid.md, "Drag fitting", with their sources)
MU_MAX = 1.0          # [1/s] PX4 EKF2_MCOEF's range is 0 .. 1 (src/modules/ekf2/params_drag.yaml)
SIGNIFICANT = 2.0     # mu is identified when |mu| >= SIGNIFICANT standard errors ...
REL_SE = 0.5          # ... and its standard error <= REL_SE of the expected mu; a body term is fitted only
                      # when its standard error <= REL_SE of the expected C_d A (an information rule)
MU_DEFAULT = 0.15     # [1/s] the expected mu of a vehicle without rotor drag in its config (EKF2_MCOEF default)
BCOEF_DEFAULT = 100.0  # [kg/m^2] EKF2_BCOEF_X/Y default: the expected C_d A = m / BCOEF when the config has none


@dataclasses.dataclass(frozen=True)
class DragOptions:
    """Settings of ``fit_drag`` (host side only: the fit is a linear least squares).

    ``velocity``: which velocity the drag is fitted against: ``"auto"`` (the truth's
    body velocity when the log has one, else the reference velocity), ``"truth"`` or
    ``"reference"``.  ``rotors``: ``"auto"`` (logged rotor speeds when present, else
    every rotor at the vehicle's hover speed) or ``"hover"``.  ``body``: ``"auto"``
    (fit the body C_d A on x and y where the data separate it from the rotor drag, else
    hold it at the vehicle's value), ``"fit"`` (always; the status then says
    unidentifiable where they are not separable) or ``"hold"``.
    """

    velocity: str = "auto"
    rotors: str = "auto"
    body: str = "auto"
    accel_bias: bool = True        # a constant x, y accelerometer bias per episode (held at 0 where the
                                   # identifiability rule says the data cannot separate it from the drag)
    rotor_gate: bool = True        # exclude samples with idle rotors (logged speeds, or the PWM map)
    use_truth: bool = True         # exclude truth in_collision / floor_contact when present
    guard_s: float = 0.1           # exclusion guard around excluded samples [s]
    min_input_frac: float = 0.2    # rotors below this fraction of hover (speed or thrust) -> not flying
    rounds: int = 3                # reweighting / outlier rounds (>= 1)
    outlier_sigma: float = 5.0     # |residual| > k robust sigma -> an unflagged contact, excluded
    bias_bound: float = 0.5        # [m/s^2] the largest accelerometer bias a consumer MEMS IMU has
    hac_lags: int | None = None    # Newey-West bandwidth (samples); None: from the residuals
    wind: bool = False             # also fit a constant horizontal wind per episode (world frame); default:
                                   # still air (the reference's ground velocity is the air velocity)
    reference_delay_s: float = 0.0  # the reference velocity lags the IMU by this [s] (a GPS receiver's own
                                    # velocity: ~0.1-0.2 s); the fit pairs a(t) with v_ref(t + delay)
    thrust_axis: str = "auto"      # the thrust axis's x, y offset (a_xy gains alpha f_z in flight):
                                   # "auto" fitted where the data separate it from the bias (the rest on
                                   # the ground, the thrust's variation), else held at the vehicle's;
                                   # "fit" always; "hold" never (and no rest rows)

    def __post_init__(self):
        for name, allowed in (("velocity", ("auto", "truth", "reference")), ("rotors", ("auto", "hover")),
                              ("body", ("auto", "fit", "hold")), ("thrust_axis", ("auto", "fit", "hold"))):
            if getattr(self, name) not in allowed:
                raise SysidError(f"expected one of {', '.join(map(repr, allowed))}, got {getattr(self, name)!r}",
                                 field=name)
        if self.rounds < 1:
            raise SysidError(f"expected >= 1, got {self.rounds}", field="rounds")
        if not self.bias_bound > 0:
            raise SysidError(f"expected > 0 m/s^2, got {self.bias_bound!r}", field="bias_bound")
        if self.hac_lags is not None and self.hac_lags < 0:
            raise SysidError(f"expected >= 0 samples, got {self.hac_lags}", field="hac_lags")
        if not (np.isfinite(self.reference_delay_s) and abs(self.reference_delay_s) < 5.0):
            raise SysidError(f"expected a delay in (-5, 5) s, got {self.reference_delay_s!r}",
                             field="reference_delay_s")
        if not self.guard_s >= 0:
            raise SysidError(f"expected >= 0 s, got {self.guard_s!r}", field="guard_s")


@dataclasses.dataclass
class DragFit:
    """The result of ``fit_drag``.

    ``mu`` is the rotor-drag coefficient at hover, k_r R n_h / m_t [1/s] (PX4's
    ``EKF2_MCOEF``), ``mu_se`` its standard error (the larger of the HAC and the
    white-noise one); ``cda`` the body C_d A on x and y [m^2] (``None`` per axis where
    it was held, with ``cda_held`` saying at what and why); ``rho_rotor_body`` the
    correlation of k_r with each body term in the fit that had both.  ``noise`` is the
    residual RMS per body axis [m/s^2]: the drag measurement noise to deploy
    (vibration included).  ``status``: ``converged``, ``implausible`` or
    ``unidentifiable`` (``status_reasons`` say why).  ``vehicle`` is the vehicle config
    with the fitted values written into its ``[drag]`` table (unchanged when the status is
    ``unidentifiable``).  ``thrust_axis`` is the thrust axis's body x, y offset
    per unit z (the accelerometer's x, y read thrust_axis × f_z in flight; ``None`` per axis
    where held, ``thrust_axis_held`` saying why), ``thrust_axis_se`` its standard error.
    Where a body term is held
    at the vehicle's value, ``mu_body_zero`` is the mu the same fit gives with that term
    at 0: how much the held prior weighs on mu (not in ``mu_se``).
    """

    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]
    stderr_robust: dict[str, float]
    corr: np.ndarray
    mu: float
    mu_se: float
    mu_logged: float
    k_r: float
    k_r_se: float
    cda: list
    cda_se: list
    cda_held: dict
    rho_rotor_body: dict
    noise: list
    status: str
    status_reasons: list
    warnings: list
    identifiability: dict
    plausibility: dict
    samples: dict
    speed: dict
    velocity_source: str
    rotor_source: str
    hac_lags: int
    vehicle: VehicleConfig
    bias: list | None = None
    wind: list | None = None            # per episode: the fitted wind [m/s] (world x, y) with errors
    mu_body_zero: float | None = None   # mu had the held body drag been 0 (the held prior's weight on mu)
    thrust_axis: list = dataclasses.field(default_factory=lambda: [None, None])
    thrust_axis_se: list = dataclasses.field(default_factory=lambda: [None, None])
    thrust_axis_held: dict = dataclasses.field(default_factory=dict)
    plot_data: dict = dataclasses.field(repr=False, default_factory=dict)

    @property
    def converged(self) -> bool:
        """True only when every fitted term is identified and plausible."""
        return self.status == "converged"

    def to_dict(self) -> dict[str, Any]:
        return {
            "mu_hover_per_s": {"value": self.mu, "stderr": self.mu_se},
            "mu_logged_per_s": self.mu_logged, "mu_if_no_body_drag_per_s": self.mu_body_zero,
            "k_r": {"value": self.k_r, "stderr": self.k_r_se, "units": "N s/m per rev/s"},
            "cda_m2": {"x": _maybe(self.cda[0], self.cda_se[0]), "y": _maybe(self.cda[1], self.cda_se[1])},
            "cda_held": self.cda_held, "rho_rotor_body": self.rho_rotor_body,
            "parameters": {k: {"value": self.values[k], "stderr": self.stderr[k],
                               "stderr_robust": self.stderr_robust.get(k)} for k in self.values},
            "correlation": {"names": list(self.names), "matrix": np.asarray(self.corr).tolist()},
            "noise_m_s2": {"x": self.noise[0], "y": self.noise[1]},
            "status": self.status, "status_reasons": list(self.status_reasons), "converged": self.converged,
            "warnings": list(self.warnings), "identifiability": self.identifiability,
            "plausibility": self.plausibility, "samples": self.samples, "speed_m_s": self.speed,
            "velocity_source": self.velocity_source, "rotor_source": self.rotor_source, "hac_lags": self.hac_lags,
            "accel_bias": self.bias, "wind": self.wind,
            "thrust_axis": {"x": _maybe(self.thrust_axis[0], self.thrust_axis_se[0]),
                            "y": _maybe(self.thrust_axis[1], self.thrust_axis_se[1]),
                            "held": self.thrust_axis_held},
        }

    def to_json(self, indent: int | None = 2) -> str:
        """Through the package's one encoder (NaN/inf -> null)."""
        return to_json(self.to_dict(), indent)


def _maybe(v, se):
    return None if v is None else {"value": v, "stderr": se}
