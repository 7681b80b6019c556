"""The strapdown INS against today's default filter on the paper's schedules
(docs/ekf.md, "The strapdown INS").

Simulates (once, cached in DIR) exactly what

    cio simulate --scenario table2 --episodes N --seed 3
    cio simulate --scenario table3 --episodes N --seed 4

write (default sensors, ``cio_jax.sim`` API), runs the project's detector on each
(``log_events(log, "detector")``, as ``cio evaluate`` does), and prints per schedule,
for each filter: CIO velocity RMSE, the last 10 % of the run, the IMU-only figure,
the velocity NEES (3 dof, body frame) against its 95 % bounds and the tilt RMS:

* ``rl default``: ``evaluate_log(estimator="ekf")`` (robot_localization family, Mahony AHRS
  fused, truth start);
* ``rl default, aligned start``: the same filter started from ``align_log`` through
  ``ekf_initial_state`` (no truth at the start);
* ``ins align (default)``: ``evaluate_ins_log`` with its defaults: aligned start, the
  AHRS tilt fused at 1 Hz with σ 0.03 rad;
* ``ins align, no aid``: the same without the attitude aid;
* ``ins truth start``: the INS from the truth at the first sample, biases unknown;
* ``ins align + aid R Hz σ S``: the AHRS tilt fused at R Hz with σ S rad
  (``--aid`` a comma list of RATE:SIGMA; ``inf`` = every sample).

Usage: python benchmarks/ins_study.py [--episodes 4] [--dir /tmp/ins_study] [--only table2]
       [--aid inf:0.03,5:0.03,0.2:0.03,1:0.01] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

SCHEDULES = {"table2": 3, "table3": 4}


def ensure_log(d, name, episodes):
    from cio_jax import model
    from cio_jax.sensors.models import sensors_from_dict
    from cio_jax.sim.api import simulate_to_file
    from cio_jax.sim.core import SimConfig
    from cio_jax.sim.scenarios import load_scenario

    path = os.path.join(d, f"{name}_{episodes}.h5")
    if not os.path.exists(path):
        os.makedirs(d, exist_ok=True)
        scenario, sensors = load_scenario(name)
        spec, sp = sensors_from_dict(sensors, source=name)
        simulate_to_file(path, model.load(None), scenario, episodes, backend="native", seed=SCHEDULES[name],
                         settings=SimConfig(sensors=spec), sensor_params=sp, chunk=min(256, episodes))
    return path


def _rl_tilt_deg(x, q_true):
    from cio_jax.geometry import quat_from_rpy
    from cio_jax.pipeline import tilt_errors

    te = tilt_errors(np.asarray(quat_from_rpy(np.asarray(x[..., 3:6], float))), q_true)
    return float(np.degrees(np.sqrt(np.mean(te[..., :2] ** 2))))


def rl_rows(log, ev, runner):
    """Today's default, truth start and aligned start."""
    import jax.numpy as jnp

    from cio_jax.ekf import align_log, default_params, ekf_initial_state, imu_only, make_inputs
    from cio_jax.pipeline import evaluate_log, evaluation_config, score

    keep = {}

    def capture(cfg, p, u, a, b):
        out = runner(cfg, p, u, a, b)
        keep[cfg.contact] = out
        return out

    res = evaluate_log(log, estimator="ekf", event_data=ev, runner=capture)
    rows = {"rl default (truth start)": _row(res.metrics, _rl_tilt_deg(np.asarray(keep["normal"].x), log.truth.quat))}
    # the same filter from the alignment (no truth at the start)
    cfg = evaluation_config(log)
    params = default_params(jnp.float64, bias=cfg.bias)
    collision, normal, _, _ = ev
    inputs = make_inputs(log.time, log.gyro, log.accel, log.valid_data("attitude") if cfg.use_attitude else None,
                         collision, normal, dtype=jnp.float64, rolling=(np.asarray(log.mode) == 1) if cfg.ground else None)
    al = align_log(log)
    x0, P0 = ekf_initial_state(al, log.gyro[:, 0], log.accel[:, 0], bias=cfg.bias)
    x0, P0 = jnp.asarray(x0), jnp.asarray(P0)
    oc = runner(cfg, params, inputs, x0, P0)
    oi = runner(imu_only(cfg), params, inputs._replace(rolling=None), x0, P0)
    m = score(oc, oi, log.time, log.truth.velocity, collision, mode=log.mode).metrics
    rows["rl default, aligned start"] = _row(m, _rl_tilt_deg(np.asarray(oc.x), log.truth.quat))
    return rows


def _row(m, tilt=None):
    return {"cio": m["vel_rmse_cio"], "last10": m["vel_rmse_final_cio"], "imu": m["vel_rmse_imu"],
            "nees": m.get("vel_nees_mean_cio"), "nees_imu": m.get("vel_nees_mean_imu"),
            "tilt_deg": tilt if tilt is not None else m.get("tilt_rms_deg_cio"),
            "world_cio": m.get("vel_world_rmse_cio"), "bounds": m["vel_nees_bounds"],
            "last10_per_episode_max": m.get("last10_per_episode_max")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--dir", default="/tmp/ins_study")
    ap.add_argument("--only", default="table2,table3")
    ap.add_argument("--aid", default="inf:0.03")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from cio_jax.ekf import run_batch
    from cio_jax.io import read_log
    from cio_jax.pipeline import evaluate_ins_log, log_events
    from cio_jax.pipeline import jit_ins_runner

    rl_runner = jax.jit(run_batch, static_argnums=0)
    ins_runner = jit_ins_runner()
    out = {}
    for name in args.only.split(","):
        log = read_log(ensure_log(args.dir, name, args.episodes))
        t0 = time.perf_counter()
        ev = log_events(log, "detector", return_in_event=True)
        rows = rl_rows(log, ev, rl_runner)
        T = log.n_steps

        def ins_row(**kw):
            res = evaluate_ins_log(log, event_data=ev, runner=ins_runner, **kw)
            m = res.metrics
            e = res.curves["vel_cio"] - log.truth.velocity
            last = np.sqrt(np.mean(np.sum(e[:, int(0.9 * T):] ** 2, -1), axis=1))
            m["last10_per_episode_max"] = float(last.max())
            return _row(m), m

        rows["ins align (default: AHRS tilt 1 Hz σ 0.03)"], m_al = ins_row(start="align")
        rows["ins align, no aid"], _ = ins_row(start="align", aid="none")
        rows["ins truth start (aid default)"], _ = ins_row(start="truth")
        for spec in [s for s in args.aid.split(",") if s]:
            rate, sig = spec.split(":")
            from cio_jax.ekf import default_ins_params

            r, _ = ins_row(start="align", aid="tilt", aid_rate_hz=float(rate),
                           params=default_ins_params(aid_tilt_std=float(sig)))
            rows[f"ins align + AHRS tilt {rate} Hz σ {sig}"] = r
        out[name] = {"rows": rows, "alignment": m_al.get("alignment"), "seconds": time.perf_counter() - t0,
                     "episodes": log.n_episodes}
        base = rows["rl default (truth start)"]["imu"]
        print(f"\n{name} ({log.n_episodes} episodes, detector events; NEES 95 % bounds "
              f"[{rows['ins align, no aid']['bounds'][0]:.2f}, {rows['ins align, no aid']['bounds'][1]:.2f}]; "
              f"rl IMU-only baseline {base:.3f} m/s)")
        print(f"{'filter':44s} {'CIO':>7s} {'last10%':>8s} {'max ep':>7s} {'IMU-only':>9s} {'NEES':>7s} "
              f"{'tilt°':>6s} {'CIO/rlIMU':>9s}")
        for k, r in rows.items():
            mx = r.get("last10_per_episode_max")
            print(f"{k:44s} {r['cio']:7.3f} {r['last10']:8.3f} {(mx if mx is not None else float('nan')):7.3f} "
                  f"{r['imu']:9.3f} {r['nees']:7.2f} {r['tilt_deg']:6.2f} {r['cio'] / base:9.3f}")
        print("alignment:", m_al.get("alignment"))
    if args.json:
        from cio_jax.files import write_text_atomic

        write_text_atomic(args.json, json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
