"""The robot_localization family's evaluation presets on the paper's schedules
(docs/ekf.md, "The measured preset").

For each log (``cio simulate`` output; the detector's events, as ``cio evaluate``
uses), runs ``evaluate_log(estimator="ekf")`` for:

* ``ahrs``: the previous preset (the Mahony AHRS fused every sample removes
  gravity; robot_localization's default Q), aligned start and truth start;
* ``measured``: the default (own attitude, bias states, Q on the rate and
  acceleration states from the log's IMU, AHRS tilt/heading aid at 1 Hz), both
  starts;
* ``measured``, no AHRS (``attitude="off"``) and AHRS every sample
  (``attitude_rate_hz=inf``), aligned start;

and prints CIO velocity RMSE, the last 10 % (pooled and the worst episode's),
IMU-only, velocity NEES (3 dof) and tilt RMS.  It also prints the measured Q next
to the same increment statistic of the truth (angular velocity; body-frame
acceleration Rᵀp̈) as a check of the IMU-based derivation.

Usage: python benchmarks/ekf_preset_study.py LOG.h5 [LOG.h5 ...] [--rows "a;b"] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

ROWS = {
    "ahrs, aligned": dict(preset="ahrs", start="align"),
    "ahrs, truth start": dict(preset="ahrs", start="truth"),
    "measured, aligned (default)": dict(preset="measured", start="align"),
    "measured, truth start": dict(preset="measured", start="truth"),
    "measured, no AHRS, aligned": dict(preset="measured", start="align", attitude="off"),
    "measured, AHRS every sample, aligned": dict(preset="measured", start="align", rate=np.inf),
}


def truth_q(log):
    """The increment statistic of measured_q on the truth: Q = mean(Δx²)/dt for the
    body angular velocity and the body-frame acceleration Rᵀp̈ (no noise to remove)."""
    from cio_jax import geometry

    t = np.asarray(log.time, float)
    dt = float(np.median(np.diff(t, axis=-1)))
    w = np.asarray(log.truth.angular_velocity, float)
    R = np.asarray(geometry.quat_to_rot(np.asarray(log.truth.quat, float)))
    vw = np.einsum("etij,etj->eti", R, np.asarray(log.truth.velocity, float))
    aw = np.diff(vw, axis=1) / dt
    ab = np.einsum("etji,etj->eti", R[:, 1:], aw)
    return np.mean(np.diff(w, axis=1) ** 2, (0, 1)) / dt, np.mean(np.diff(ab, axis=1) ** 2, (0, 1)) / dt


def tilt_deg(x, q_true):
    from cio_jax.geometry import quat_from_rpy
    from cio_jax.pipeline import tilt_errors

    te = tilt_errors(np.asarray(quat_from_rpy(np.asarray(x[..., 3:6], float))), q_true)
    return float(np.degrees(np.sqrt(np.mean(te[..., :2] ** 2))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--rows", default=";".join(ROWS), help="row names separated by ;")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from cio_jax.ekf import measured_q, run_batch
    from cio_jax.io import read_log
    from cio_jax.pipeline import ekf_preset, evaluate_log, log_events

    jitted = jax.jit(run_batch, static_argnums=0)
    keep = {}

    def runner(c, p, u, a, b):
        out = jitted(c, p, u, a, b)
        keep[c.contact] = out
        return out

    table = {}
    for path in args.logs:
        log = read_log(path)
        t0 = time.time()
        ev = log_events(log, "detector", return_in_event=True)
        print(f"{path}: {log.n_episodes} episodes, detector {time.time() - t0:.0f} s, "
              f"{int(np.asarray(ev[0]).sum())} update flags", flush=True)
        mq = measured_q(log.time, log.gyro, log.accel)
        qr_t, qa_t = truth_q(log)
        print("  Q rate  [(rad/s)^2/s] IMU " + " ".join(f"{v:.3g}" for v in mq.q_rate)
              + " | truth " + " ".join(f"{v:.3g}" for v in qr_t))
        print("  Q accel [(m/s^2)^2/s] IMU " + " ".join(f"{v:.3g}" for v in mq.q_accel)
              + " | truth " + " ".join(f"{v:.3g}" for v in qa_t), flush=True)
        rows = {"q_rate": mq.q_rate.tolist(), "q_accel": mq.q_accel.tolist(), "q_rate_truth": qr_t.tolist(),
                "q_accel_truth": qa_t.tolist()}
        for name in args.rows.split(";"):
            spec = ROWS[name]
            t0 = time.time()
            pre = ekf_preset(log, spec["preset"], attitude=spec.get("attitude", "auto"))
            rate = spec.get("rate", pre.attitude_rate_hz)
            res = evaluate_log(log, estimator="ekf", start=spec["start"], config=pre.config, params=pre.params,
                               runner=runner, event_data=ev, truth_start_beside=False,
                               attitude_rate_hz=rate)
            m = res.metrics
            x = np.asarray(keep["normal"].x)
            vt = np.asarray(log.truth.velocity)
            T = x.shape[1]
            k = int(0.9 * T)
            l10 = np.sqrt(np.mean(np.sum((x[:, k:, 6:9] - vt[:, k:]) ** 2, -1), 1))
            r = {"cio": m["vel_rmse_cio"], "last10": m["vel_rmse_final_cio"], "last10_worst": float(l10.max()),
                 "imu": m["vel_rmse_imu"], "nees": m.get("vel_nees_mean_cio"), "nees_imu": m.get("vel_nees_mean_imu"),
                 "tilt_deg": tilt_deg(x, np.asarray(log.truth.quat)), "bounds": m.get("vel_nees_bounds"),
                 "seconds": time.time() - t0}
            rows[name] = r
            print(f"  {name:38s} CIO {r['cio']:.3f}  last10 {r['last10']:.3f} (worst {r['last10_worst']:.3f})  "
                  f"IMU-only {r['imu']:.3f}  NEES {r['nees']:.2f} / {r['nees_imu']:.2f}  tilt {r['tilt_deg']:.2f} deg"
                  f"  [{r['seconds']:.0f} s]", flush=True)
        lo, hi = rows[args.rows.split(";")[0]]["bounds"]
        print(f"  NEES 95 % bounds [{lo:.2f}, {hi:.2f}]")
        table[path] = rows
    if args.json:
        with open(args.json, "w") as f:
            json.dump(table, f, indent=1)


if __name__ == "__main__":
    main()
