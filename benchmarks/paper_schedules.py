"""The velocity-estimation figures on the paper's schedules, in one go.

Makes (once) and reuses the simulator logs

    cio simulate --scenario table2 --episodes 4 --seed 3 --out DIR/table2.h5   (flying, 100 s)
    cio simulate --scenario table3 --episodes 4 --seed 4 --out DIR/table3.h5   (rolling, 85 s)

(default sensors), runs the project's detector on them once (collision events,
``when="after"``), and evaluates CIO against the IMU-only baseline in several
filter configurations:

* ``default``: what ``cio evaluate`` runs — rigid-body kinematics, the 1-D normal
  update with the measured σ_n, the AHRS attitude when the log has one, and (rolling)
  the ground-contact constraint;
* ``collisions-only`` (rolling): the same without the ground constraint;
* ``+wheels`` (rolling): plus wheel odometry (not part of the IMU-only comparison);
* ``ros``: robot_localization's motion model (no ω×v), otherwise default;
* ``parallel``: the paper's 3-D update (overconfident by construction);
* ``no-attitude`` and ``no-attitude+bias``: without the AHRS, without/with bias states;
* ``bias``: the AHRS fused and bias states (gravity coupled through the attitude).

It prints the σ_n statistics (true normal velocity at the update times), a table and
the targets with PASS/FAIL, and writes everything as JSON (``--out``).

Usage: python benchmarks/paper_schedules.py [--dir /tmp/ekf_logs] [--out FILE.json]
       [--only table2|table3] [--configs default,ros,...]
       python benchmarks/paper_schedules.py --box LOG.h5   (contact depth on a rolling-box log)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

SCHEDULES = {"table2": dict(seed=3, mode="flying"), "table3": dict(seed=4, mode="rolling")}
CONFIGS = {
    "default": dict(),
    "collisions-only": dict(ground=False),
    "+wheels": dict(wheel=True),
    "ros": dict(motion="ros"),
    "parallel": dict(contact="parallel"),
    "no-attitude": dict(attitude="off"),
    "no-attitude+bias": dict(attitude="off", bias=True),
    "bias": dict(bias=True),
}
ROLLING_ONLY = ("collisions-only", "+wheels")


def ensure_log(d, name, episodes):
    path = os.path.join(d, f"{name}.h5")
    if not os.path.exists(path):
        os.makedirs(d, exist_ok=True)
        cmd = [sys.executable, "-m", "cio_jax.cli", "simulate", "--scenario", name, "--episodes", str(episodes),
               "--seed", str(SCHEDULES[name]["seed"]), "--out", path]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    return path


def box_depths(path):
    """Rolling-box log: contact depth below the axle from the combined IMU wrench and
    with the estimated ground reaction removed, against the simulator's true box contact
    points (per wheel, samples in contact with the box, solver ok)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cio_jax import detection, pipeline
    from cio_jax.contact import ground_reaction, remove_ground_reaction, solve_contact_points_batch
    from cio_jax.io import read_log
    from cio_jax.model import input_wrench
    from cio_jax.model.dynamics import wheel_centres

    log = read_log(path)
    vp = log.vehicle().params()
    inp, dt = detection.inputs_from_log(log, vp)
    out = jax.jit(pipeline.run_estimators, static_argnames="config")(inp, vp, pipeline.estimator_params(vp, dt))
    o = out.observers
    f_in, _ = input_wrench(vp, jnp.asarray(inp.rotor_speed, o.f_imu.dtype))
    pcs = jnp.stack([jnp.cos(o.pitch), jnp.sin(o.pitch)], -1)
    gr = jax.vmap(jax.vmap(lambda p, f: ground_reaction(vp, p, f)))(pcs, f_in)
    f_c, m_c, w_c = jax.vmap(jax.vmap(lambda f, m, w, g: remove_ground_reaction(vp, f, m, w, g)))(
        o.f_imu, o.m_imu, o.mw_momentum, gr)
    solve = jax.jit(lambda f, m, w: solve_contact_points_batch(vp, f, m, w))
    comb, rem = solve(o.f_imu, o.m_imu, o.mw_momentum), solve(f_c, m_c, w_c)
    cz = np.asarray(wheel_centres(vp))[:, 2]
    wcp = np.asarray(log.truth.wheel_contact_point)
    box = np.asarray(log.truth.in_collision, bool)[..., None] & (np.linalg.norm(wcp, axis=-1) > 0)
    mode = np.asarray(log.mode)[..., None] == 1
    push = np.asarray(f_in)[..., 0:1] >= 5.0                       # rotors push forward by >= 5 N
    true_d = -(wcp[..., 2] - cz)
    res = {"true_depth_median_m": float(np.median(true_d[box])), "edge_depth_m": float(vp.wheel_radius) - 0.15}
    for name, cp in (("combined", comb), ("ground_removed", rem)):
        d = -(np.asarray(cp.point)[..., 2] - cz)
        for sel_name, sel in (("all", box & mode), ("push>=5N", box & mode & push)):
            s = sel & np.asarray(cp.ok)
            err = np.abs(d - true_d)[s]
            res[f"{name}_{sel_name}"] = {"n": int(s.sum()), "depth_median_m": float(np.median(d[s])) if s.any() else None,
                                        "abs_err_median_m": float(np.median(err)) if s.any() else None,
                                        "within_1cm": float(np.mean(err < 0.01)) if s.any() else None}
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="/tmp/ekf_logs")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--only", choices=tuple(SCHEDULES), default=None)
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--out", default=None, help="write all metrics as JSON")
    ap.add_argument("--box", default=None, metavar="LOG",
                    help="only the contact-depth study on a rolling-box log, e.g. one made by "
                         "cio simulate --scenario rolling-box --episodes 4 --seed 5")
    args = ap.parse_args(argv)
    if args.box:
        res = box_depths(args.box)
        print(json.dumps(res, indent=1))
        if args.out:
            with open(args.out, "w") as fh:
                json.dump(res, fh, indent=2)
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from cio_jax.ekf import default_params, run_batch
    from cio_jax.ekf import normal_velocity_stats
    from cio_jax.pipeline import evaluate_log, evaluation_config, log_events
    from cio_jax.io import read_log

    runner = jax.jit(run_batch, static_argnums=0)
    names = [args.only] if args.only else list(SCHEDULES)
    configs = [c for c in args.configs.split(",") if c]
    results = {}
    for name in names:
        path = ensure_log(args.dir, name, args.episodes)
        log = read_log(path)
        rolling = SCHEDULES[name]["mode"] == "rolling"
        t0 = time.time()
        ev = log_events(log, "detector", when="after", return_in_event=True)
        stats = normal_velocity_stats(ev[0], ev[1], log.truth.velocity)
        print(f"\n== {name} ({path}: {log.n_episodes} episodes x {log.n_steps} samples, AHRS "
              f"{'yes' if log.attitude is not None else 'no'}); detector {time.time() - t0:.0f} s", flush=True)
        print("true N^T v at the update times: " + ", ".join(
            f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()), flush=True)
        results[name] = {"log": path, "normal_velocity_stats": stats, "configs": {}}
        for cname in configs:
            if cname in ROLLING_ONLY and not rolling:
                continue
            kw = dict(CONFIGS[cname])
            if kw.get("attitude") != "off" and log.attitude is None:
                print(f"  {cname}: skipped (no /imu/attitude in the log)")
                continue
            cfg = evaluation_config(log, **kw)
            t0 = time.time()
            res = evaluate_log(log, config=cfg, params=default_params(jnp.float64, bias=cfg.bias), runner=runner,
                               event_data=ev)
            m = res.metrics
            results[name]["configs"][cname] = m
            mode_m = m.get(SCHEDULES[name]["mode"], {})
            print(f"  {cname:18s} CIO {m['vel_rmse_cio']:8.3f}  IMU {m['vel_rmse_imu']:8.3f}  "
                  f"ratio {m['vel_rmse_ratio_cio_over_imu']:5.2f}  last10% {m['vel_rmse_final_cio']:7.3f} / "
                  f"{m['vel_rmse_final_imu']:7.3f}  NEES {m.get('vel_nees_mean_cio', float('nan')):8.2f} / "
                  f"{m.get('vel_nees_mean_imu', float('nan')):8.2f} (95% [{m['vel_nees_bounds'][0]:.2f}, "
                  f"{m['vel_nees_bounds'][1]:.2f}])  mode ratio {mode_m.get('vel_rmse_ratio_cio_over_imu', float('nan')):.2f}"
                  f"  [{time.time() - t0:.0f} s]", flush=True)
    # targets
    checks = []
    t2 = results.get("table2", {}).get("configs", {}).get("default")
    if t2:
        f = t2["flying"]
        checks += [("flying CIO vel RMSE <= 0.7 m/s", f["vel_rmse_cio"], f["vel_rmse_cio"] <= 0.7),
                   ("flying CIO <= 0.35x IMU-only", f["vel_rmse_ratio_cio_over_imu"],
                    f["vel_rmse_ratio_cio_over_imu"] <= 0.35)]
    for name in names:
        m = results[name]["configs"].get("default")
        if not m:
            continue
        checks += [(f"{name}: last-10% RMSE <= run RMSE (CIO)", m["vel_rmse_final_cio"] / m["vel_rmse_cio"],
                    m["vel_rmse_final_cio"] <= m["vel_rmse_cio"]),
                   (f"{name}: CIO NEES <= 2x 95% upper bound", m["vel_nees_mean_cio"] / m["vel_nees_bounds"][1],
                    m["vel_nees_mean_cio"] <= 2 * m["vel_nees_bounds"][1])]
    t3 = results.get("table3", {}).get("configs", {})
    for cname in ("default", "collisions-only"):
        if cname in t3:
            r = t3[cname]["rolling"]["vel_rmse_ratio_cio_over_imu"]
            checks.append((f"rolling CIO <= 0.5x IMU-only ({cname})", r, r <= 0.5))
    print("\n== targets")
    for label, val, ok in checks:
        print(f"  {'PASS' if ok else 'FAIL'}  {label}: {val:.3f}")
    results["targets"] = [{"target": a, "value": b, "pass": bool(c)} for a, b, c in checks]
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2, default=float)
        print("wrote", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
