"""Typed results of the pipeline (their JSON goes through ``cio_jax.jsonio``)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from cio_jax.jsonio import to_json


def event_list(outputs, dt: float, t0=None) -> list[dict[str, Any]]:
    """The declared events of detector outputs (E, T): episode, onset and offset time
    [s], peak sqrt(W) [N] and the estimated normal at the peak (body frame)."""
    onset = np.asarray(outputs.onset, bool)
    offset = np.asarray(outputs.offset, bool)
    sw = np.asarray(outputs.sqrt_W)
    nrm = np.asarray(outputs.normal_hat)
    t0 = np.zeros(onset.shape[0]) if t0 is None else np.asarray(t0, float)
    events = []
    for e, k in zip(*np.nonzero(onset)):
        later = np.nonzero(offset[e, k + 1:])[0]
        end = k + 1 + later[0] if later.size else onset.shape[1]
        peak = k + int(np.argmax(sw[e, k:end]))
        events.append({"episode": int(e), "onset_s": float(t0[e] + k * dt), "offset_s": float(t0[e] + end * dt),
                       "peak_sqrt_W_N": float(sw[e, peak]), "normal": nrm[e, peak].tolist()})
    return events


@dataclasses.dataclass(frozen=True)
class DetectResult:
    """What ``pipeline.detect`` returns.

    ``outputs``: the estimator outputs (E, T, ...) (arrays; left out of the JSON);
    ``events``: ``event_list(outputs)``; ``scores``: ``cio_jax.detection.score``
    against truth, or None when there is no truth; ``settings``: what was run."""

    n_episodes: int
    n_steps: int
    dt: float
    settings: dict[str, Any]
    events: list[dict[str, Any]]
    scores: dict[str, Any] | None
    outputs: Any = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self, max_events: int | None = None) -> dict[str, Any]:
        ev = self.events if max_events is None else self.events[:max_events]
        d = {"n_episodes": self.n_episodes, "n_steps": self.n_steps, "sample_time_s": self.dt,
             "settings": self.settings, "n_events": len(self.events), "events": ev,
             "events_truncated": len(ev) < len(self.events), "truth": self.scores is not None}
        if self.scores is not None:
            d.update(self.scores)
        return d

    def to_json(self, indent: int | None = 2) -> str:
        return to_json(self, indent)


@dataclasses.dataclass(frozen=True)
class EvaluateResult:
    """What ``pipeline.evaluate_log`` returns (and ``evaluate_ekf_log``,
    ``evaluate_ins_log``, ``compare.score``).

    Attributes:
        metrics: the JSON-able numbers (``compare.score``: CIO and IMU-only velocity
            RMSE, drift, NEES/NIS; plus what was run).
        curves: arrays for ``cio_jax.metrics.plot_evaluation`` (left out of the JSON).
    """

    metrics: dict[str, Any]
    curves: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False, compare=False)

    #: why a metric is undefined (``null`` in the JSON), by key
    NULL_REASONS = {"vel_rmse_after_collision_cio": "no collision updates",
                    "vel_rmse_after_collision_imu": "no collision updates",
                    "vel_rmse_after_collision_ratio_cio_over_imu": "no collision updates"}

    def to_dict(self) -> dict[str, Any]:
        """The metrics as a dict.

        Returns:
            A shallow copy of ``metrics``.
        """
        return dict(self.metrics)

    def to_json(self, indent: int | None = 2) -> str:
        """The metrics as JSON through ``cio_jax.jsonio`` (undefined numbers ``null``,
        each explained under ``null_reasons``).

        Args:
            indent: JSON indentation (``None``: one line).

        Returns:
            The JSON text (``cio evaluate --json`` prints it).
        """
        return to_json(self, indent, reasons=dict(self.NULL_REASONS))

    def as_plot_input(self) -> dict[str, Any]:
        """The ``{"metrics", "curves"}`` dict ``cio_jax.metrics.plot_evaluation`` reads.

        Returns:
            ``{"metrics": metrics, "curves": curves}``.
        """
        return {"metrics": self.metrics, "curves": self.curves}
