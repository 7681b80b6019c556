"""Disturbance observers (docs/observers.md): force (5a), moment (5b, generalized
momentum on the total angular momentum H), wheel torque (5c, momentum form and the
direct two-pseudo-differentiator form) and the rolling-mode observers (7a-7c).

Each is ``make_x(config) -> Observer(init, step)``; ``step(carry, sample, params)``
is pure, exact-ZOH, vmappable and differentiable in ``params``.  See
docs/observers.md for the equations and their derivations.
"""

from cio_jax.observers._filters import lowpass, pd_gain, pseudo_diff, safe_norm, safe_sqrt, safe_unit, zoh_pole
from cio_jax.observers._combined import ObserverOutput, ObserverState, make_observer
from cio_jax.observers._observers import (
    MomentState,
    Observer,
    WheelRateState,
    WheelTorqueOutput,
    make_force_observer,
    make_moment_observer,
    make_wheel_rate,
    make_wheel_torque_observer,
)
from cio_jax.observers._rolling import RollingOutput, make_rolling_observer, rolling_to_body
from cio_jax.observers._run import (EstimatorInputs, known_wrench, samples_from_arrays, scan_batch, scan_episode,
                                    start_increment)
from cio_jax.observers._types import ObserverConfig, ObserverParams, ObserverSample, observer_params

__all__ = [
    "EstimatorInputs", "known_wrench", "MomentState", "Observer", "ObserverConfig", "ObserverOutput", "ObserverParams",
    "ObserverSample", "ObserverState", "RollingOutput", "WheelRateState", "WheelTorqueOutput",
    "lowpass", "make_force_observer", "make_moment_observer", "make_observer", "make_rolling_observer",
    "make_wheel_rate", "make_wheel_torque_observer", "observer_params", "pd_gain", "pseudo_diff",
    "rolling_to_body", "safe_norm", "safe_sqrt", "safe_unit", "samples_from_arrays", "scan_batch",
    "scan_episode", "start_increment", "zoh_pole",
]
