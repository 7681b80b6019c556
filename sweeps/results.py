"""A sweep's results: unit sums merged in unit order, ratio estimates with their
Monte-Carlo standard errors, the quantisation theory beside the measured torque noise,
and the table written as results.csv / results.json.

Exact: a unit's result is a set of sums and counts per point, merged by summation in
unit order, so the table does not depend on the number of workers, the scheduler, or
interruptions (``--resume``).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

import cio_jax.quantization as Q
from cio_jax.jsonio import to_json
from cio_jax.sweeps.parameters import METRICS
from cio_jax.sweeps.plan import Plan
from cio_jax.sweeps.spec import SweepSpec
from cio_jax.sweeps.store import atomic_write_text

# ratio quantities: metric -> (numerator, denominator, transform)
QUANTITIES = (
    ("recall", "n_hits", "n_truth", None),
    ("precision", "n_hits", "n_detected", None),
    ("false_alarms_per_min", "n_false_alarms", "minutes", None),
    ("onset_latency_s", "latency_sum", "n_hits", None),
    ("normal_angle_err_deg", "angle_sum", "n_angle", None),
    ("impulse_err_Ns", "impulse_err_sum", "n_impulse", None),
    ("force_dir_err_deg", "force_dir_sum", "n_force_dir", None),
    ("force_rmse_N", "force_sq_sum", "n_contact", "sqrt"),
    ("wheel_torque_noise_Nm", "mw_sq_sum", "n_quiet", "sqrt"),
    ("vel_rmse_cio_m_s", "vel_sq_cio", "n_vel", "sqrt"),
    ("vel_rmse_imu_m_s", "vel_sq_imu", "n_vel", "sqrt"),
    ("vel_rmse_drag_m_s", "vel_sq_drag", "n_vel", "sqrt"),
    ("vel_rmse_cio_drag_m_s", "vel_sq_cio_drag", "n_vel", "sqrt"),
)
N_SUMS = 6   # sum n, sum d, sum n^2, sum d^2, sum n d, episodes


def merge(plan: Plan, results: list[dict[str, Any]]) -> np.ndarray:
    """Sum unit results in unit order (deterministic whatever order they finished in).

    Args:
        plan: the sweep's plan.
        results: unit results (``run_unit``'s dicts), in any order.

    Returns:
        (points, ``QUANTITIES``, ``N_SUMS``) sums.
    """
    total = np.zeros((len(plan.points), len(QUANTITIES), N_SUMS))
    order = {u.id: k for k, u in enumerate(plan.units)}
    for r in sorted(results, key=lambda r: order[r["unit"]["id"]]):
        total[r["point_ids"]] += r["sums"]
    return total


def ratio_stats(s: np.ndarray) -> tuple[float | None, float | None]:
    """Ratio estimator R = sum n / sum d over episodes and its Monte-Carlo standard
    error (delta method, episodes as the independent units):
    SE^2 = sum (n_i - R d_i)^2 / (m (m - 1) dbar^2).

    Args:
        s: the ``N_SUMS`` sums of one quantity: sum n, sum d, sum n^2, sum d^2, sum n d, episodes m.

    Returns:
        (R, SE): None where undefined (no denominator; SE with fewer than 2 episodes).
    """
    sn, sd, snn, sdd, snd, m = s
    if sd <= 0 or m < 1:
        return None, None
    R = sn / sd
    if m < 2:
        return float(R), None
    ss = max(snn - 2 * R * snd + R * R * sdd, 0.0)
    dbar = sd / m
    return float(R), float(math.sqrt(ss / (m * (m - 1))) / dbar)


def theory_noise(spec: SweepSpec, p: dict[str, Any], cfg, dt: float) -> float | None:
    """Quantisation-theory sigma of the wheel-torque estimate for a point.

    Args:
        spec: the sweep spec.
        p: the point's parameters (encoder bits, tau, wheel form, K_we, pd form).
        cfg: the vehicle (wheel spin inertia, default K_we).
        dt: the sample time [s].

    Returns:
        sigma [N m], or None where the theory is not finite.
    """
    bits = p.get("sensors.encoder_bits", 12)
    tau = p.get("observer.tau_pd", 0.1)
    form = p.get("observer.wheel_form", "momentum")
    K = p.get("observer.k_wheel", float(cfg.wheel_torque_gain))
    with jax.enable_x64(True):
        v = Q.torque_noise_std(float(bits), float(tau), float(dt), float(cfg.wheel_spin_inertia), form,
                               float(K) if form == "momentum" else None, "exact", p.get("observer.pd_form", "unit"))
    v = float(v)
    return v if math.isfinite(v) else None


def finalize(spec: SweepSpec, plan: Plan, total: np.ndarray, dt: float, cfg) -> list[dict[str, Any]]:
    """One row per point: point id, the axis values, each metric and its standard error.

    Args:
        spec: the sweep spec.
        plan: its plan.
        total: the merged sums (``merge``).
        dt: the sample time [s] (for the theory column).
        cfg: the sweep's vehicle (``plan.sweep_vehicle``).

    Returns:
        The rows (dicts), in point order.
    """
    ctx_cfg = cfg
    rows = []
    for i, p in enumerate(plan.points):
        row: dict[str, Any] = {"point": i, **{k: (",".join(v) if isinstance(v, tuple) else v) for k, v in p.items()},
                               "episodes": int(total[i, 0, 5])}
        vals = {}
        for qi, (name, _, _, tf) in enumerate(QUANTITIES):
            R, se = ratio_stats(total[i, qi])
            if tf == "sqrt" and R is not None:
                r = math.sqrt(R)
                se = None if se is None or r == 0 else se / (2 * r)
                R = r
            vals[name] = (R, se)
        th = theory_noise(spec, plan.params[i], ctx_cfg, dt)
        vals["wheel_torque_noise_theory_Nm"] = (th, None)
        w, wse = vals["wheel_torque_noise_Nm"]
        vals["wheel_torque_noise_over_theory"] = ((w / th, None if wse is None else wse / th)
                                                  if (w is not None and th) else (None, None))
        for m in spec.metrics:
            row[m], row[f"{m}_se"] = vals[m]
        rows.append(row)
    return rows


def metric_columns(spec: SweepSpec) -> list[str]:
    """The metric columns of the table: each metric of the spec, then its standard error.

    Args:
        spec: the sweep spec.

    Returns:
        ``[m1, m1_se, m2, m2_se, ...]``.
    """
    return [c for m in spec.metrics for c in (m, f"{m}_se")]


# ------------------------------------------------------------------ the run

def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_results(root, spec: SweepSpec, plan: Plan, rows: list[dict[str, Any]]) -> tuple[str, str]:
    """results.csv (tidy: one row per point) and results.json, atomically.

    Args:
        root: the sweep's output directory.
        spec: the sweep spec.
        plan: its plan.
        rows: the table (``finalize``).

    Returns:
        (path of results.csv, path of results.json).
    """
    root = Path(root)
    cols = ["point", *[a.name for a in spec.axes], "episodes", *metric_columns(spec)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_value(r.get(c)) for c in cols])
    atomic_write_text(root / "results.csv", buf.getvalue())
    doc = {"name": spec.name, "description": spec.description, "spec_digest": spec.digest(),
           "spec": spec.to_dict(), "metrics": {m: {"unit": METRICS[m][0], "meaning": METRICS[m][1]}
                                               for m in spec.metrics},
           "points": [{"point": r["point"], "params": plan.params[r["point"]], "episodes": r["episodes"],
                       "metrics": {m: {"value": r[m], "se": r[f"{m}_se"]} for m in spec.metrics}} for r in rows]}
    atomic_write_text(root / "results.json", to_json(doc, indent=1) + "\n")
    return str(root / "results.csv"), str(root / "results.json")


