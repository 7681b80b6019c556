"""Attitude-reference study: replace a paper-schedule log's /imu/attitude by
variants and run the CIO filter (docs/ekf.md, "What limits the flying figure").

Usage: python benchmarks/ahrs_study.py LOGS VARIANTS [CONFIGS] [DIR]
  LOGS      comma list of table2,table3 (DIR/NAME.h5, made by paper_schedules.py)
  VARIANTS  logged | truth | mahony:KP:KI | gm:TILT_DEG:YAW_DEG:TAU_S (datasheet, Gauss-Markov)
  CONFIGS   default,bias,bias-att0.03,bias-att0.1,att0.03,att0.1,bias-pre,no-attitude+bias,collisions-only
  DIR       default /tmp/ekf_logs
e.g. python benchmarks/ahrs_study.py table2 logged,mahony:0.2:0.1,gm:0.5:1.0:2.0,truth default,bias
"""
import dataclasses, json, sys, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
from cio_jax.io import read_log
from cio_jax.ekf import default_params, run_batch
from cio_jax.pipeline import evaluate_log, evaluation_config, log_events
from cio_jax.sensors import mahony_ahrs
from cio_jax.geometry import yaw_from_quat, quat_mul, quat_conj, quat_to_axis_angle, quat_from_axis_angle

runner = jax.jit(run_batch, static_argnums=0)
names = sys.argv[1].split(",")
variants = sys.argv[2].split(",")
cfgs = sys.argv[3].split(",") if len(sys.argv) > 3 else ["default"]
LOGDIR = sys.argv[4] if len(sys.argv) > 4 else "/tmp/ekf_logs"
CONF = {"default": ({}, {}), "no-attitude+bias": (dict(attitude="off", bias=True), {}), "bias": (dict(bias=True), {}),
        "collisions-only": (dict(ground=False), {}), "bias-att0.03": (dict(bias=True), dict(attitude_std=0.03)),
        "bias-att0.1": (dict(bias=True), dict(attitude_std=0.1)), "bias-att0.3": (dict(bias=True), dict(attitude_std=0.3)),
        "bias-pre": (dict(bias=True, gravity_coupling=False), {}),
        "couple-att0.03": (dict(gravity_coupling=True), dict(attitude_std=0.03)),
        "att0.03": ({}, dict(attitude_std=0.03)), "att0.1": ({}, dict(attitude_std=0.1)),
        "sn0.3": ({}, dict(normal_std=0.3)), "sn0.5": ({}, dict(normal_std=0.5)), "sn1.0": ({}, dict(normal_std=1.0))}

def tilt_err(att, q):
    e = np.asarray(quat_to_axis_angle(quat_mul(quat_conj(jnp.asarray(q)), jnp.asarray(att))))  # body-frame error
    return np.sqrt(np.mean(e[..., 0] ** 2)), np.sqrt(np.mean(e[..., 1] ** 2)), np.sqrt(np.mean(e[..., 2] ** 2))

def gm(rng, shape, sigma, tau, dt):
    a = np.exp(-dt / tau)
    w = rng.standard_normal(shape) * sigma * np.sqrt(1 - a * a)
    x = np.zeros(shape); x[:, 0] = rng.standard_normal(shape[:1] + shape[2:]) * sigma
    for k in range(1, shape[1]):
        x[:, k] = a * x[:, k - 1] + w[:, k]
    return x

out = {}
for name in names:
    log = read_log(f"{LOGDIR}/{name}.h5")
    q = log.truth.quat
    dt = float(np.median(np.diff(log.time[0])))
    ev = log_events(log, "detector", when="after", return_in_event=True)
    rng = np.random.default_rng(7)
    yaw_ref = (np.asarray(yaw_from_quat(jnp.asarray(q))) + rng.standard_normal(q.shape[:2]) * np.radians(2.0)
               + rng.standard_normal((q.shape[0], 1)) * np.radians(1.0))
    for var in variants:
        if var == "logged":
            att = log.attitude
        elif var == "truth":
            att = q
        elif var.startswith("mahony"):
            kp, ki = (float(x) for x in var.split(":")[1:3])
            att = np.asarray(mahony_ahrs(jnp.asarray(log.accel), jnp.asarray(log.gyro), dt, jnp.asarray(q[:, 0]),
                                         jnp.asarray(yaw_ref), kp, ki, 0.2))
        elif var.startswith("gm"):   # datasheet: Gauss-Markov per axis, sigma (deg) roll/pitch, yaw, tau (s)
            s_rp, s_y, tau = (float(x) for x in var.split(":")[1:4])
            e = np.stack([gm(rng, q.shape[:2], np.radians(s_rp), tau, dt), gm(rng, q.shape[:2], np.radians(s_rp), tau, dt),
                          gm(rng, q.shape[:2], np.radians(s_y), tau, dt)], -1)
            att = np.asarray(quat_mul(jnp.asarray(q), quat_from_axis_angle(jnp.asarray(e))))
        att = att * np.sign(att[..., :1] + 1e-30)
        te = tilt_err(att, q)
        lg = dataclasses.replace(log, attitude=att)
        for cname in cfgs:
            kw, pkw = CONF[cname]
            cfg = evaluation_config(lg, **kw)
            t0 = time.time()
            m = evaluate_log(lg, config=cfg, params=default_params(jnp.float64, bias=cfg.bias, **pkw), runner=runner, event_data=ev).metrics
            r = dict(tilt_rms=te, cio=m["vel_rmse_cio"], imu=m["vel_rmse_imu"], ratio=m["vel_rmse_ratio_cio_over_imu"],
                     last10=m["vel_rmse_final_cio"], last10_ratio=m["vel_rmse_final_cio"] / m["vel_rmse_cio"],
                     nees=m.get("vel_nees_mean_cio"), nees_imu=m.get("vel_nees_mean_imu"), bounds=m["vel_nees_bounds"])
            out[f"{name}/{var}/{cname}"] = r
            print(f"{name} {var:22s} {cname:16s} tilt {np.degrees(te[0]):.2f}/{np.degrees(te[1]):.2f}/{np.degrees(te[2]):.2f} deg  "
                  f"CIO {r['cio']:.3f} IMU {r['imu']:.3f} ratio {r['ratio']:.2f} last10 {r['last10']:.3f} ({r['last10_ratio']:.2f}x) "
                  f"NEES {r['nees']:.2f}/{r['nees_imu']:.2f} [{time.time()-t0:.0f}s]", flush=True)
print(json.dumps(out, default=float))
