"""Benchmark: the CIO EKF vs dynamax's ``extended_kalman_filter`` on the same
15-state model.

Model (both filters): robot_localization's transfer function f(x, dt) with
dt = 0.01 s, process covariance dt·Q (Q = robot_localization's default), and the
IMU emission h(x) = (ω, a − Rᵀ(rpy) g) with R = blockdiag(R_gyro, R_accel) fed
the raw gyro and specific force.  Ours runs with ``gravity_coupling=True`` (the
same h, sequential 3-D updates — the same posterior since R is block diagonal)
and, for reference, in robot_localization's default preprocessing mode, both
through ``run_batch`` (episode-minor layout); and the same filter written the
naive way (``vmap`` of the per-episode ``run_filter``) for comparison.  Both
return the filtered means only; both in float32 (x64 off).  Time is steps per
second over the batch (episodes × steps / wall time), median of repeats, after a
compile/warm-up call.

``--motion rigid`` (default: both) runs the rigid-body model (v̇ = a − ω×v)
in ours and in dynamax's dynamics function; every model is measured in the same
process, interleaved.

``cio_ins_eval``: the strapdown INS (``run_ins_batch``, docs/ekf.md "The strapdown
INS") on the same IMU stream with the measurement updates of ``cio evaluate``'s
default active (``InsConfig(contact="normal", ground=True, aid="tilt", zupt=True)``):
zero-velocity updates over the first 1 s, the attitude aid at 1 Hz, collisions in
bursts of 30 samples every 250 (a random phase per episode: about 12 % of the
episodes in contact at any step), and the ground constraint on half of the episodes
from step 500.  ``cio_ekf_same_model_contact`` is the 15-state filter with the same
collision and ground masks (``contact="normal", ground=True``).  ``cio_ins_batch``:
the INS with no measurement (the IMU is its input, so its step is a prediction only).

Both cores: like the ``cio`` command, the benchmark gives JAX one CPU device per core
(``cio_jax.use_cpu_cores``) and ``run_batch`` / ``run_ins_batch`` split the episodes
across them; ``--one-device`` keeps JAX's single CPU device (run both: the split
against dynamax as written, and the per-core ratio).  dynamax's filter under ``vmap``
runs on one device as written (``dynamax_ekf``).  Its episodes sharded over the same
devices by ``jit``'s ``in_shardings`` (what a dynamax user would write to use both
cores) hung on XLA:CPU here (jax 0.10.2: no progress after 5 minutes at 2048 × 100, the
threads idle), so ``--dynamax-sharded`` is off by default.

Usage: python benchmarks/bench_ekf.py [--batch 2048] [--steps 1000] [--repeats 3] [--motion ros,rigid] [--one-device]
Needs dynamax (the dev extra); the library and tests do not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-dynamax", action="store_true")
    ap.add_argument("--motion", default="ros,rigid", help="comma-separated motion models to measure")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--one-device", action="store_true", help="keep JAX's single CPU device")
    ap.add_argument("--dynamax-sharded", action="store_true",
                    help="also dynamax with its episodes sharded over the devices (hung on XLA:CPU here)")
    args = ap.parse_args(argv)
    if not args.one_device:
        import cio_jax

        cio_jax.use_cpu_cores()
    from cio_jax._devices import episode_mesh

    from cio_jax.ekf import (EkfConfig, default_params, gravity_body, make_inputs, ros_default_Q, run_batch, run_filter,
                             simulate_model, transition)

    dtype = jnp.float32
    dt = 0.01
    B, T = args.batch, args.steps
    Q = ros_default_Q(dtype)
    x0 = jnp.zeros(15, dtype)
    P0 = jnp.eye(15, dtype=dtype) * 1e-4
    data = jax.jit(partial(simulate_model, n_steps=T, n_episodes=B, dt=dt, Q=Q, x0=x0, P0=P0,
                           dtype=dtype))(jax.random.PRNGKey(0))
    inputs = make_inputs(data["time"], data["gyro"], data["accel"], dtype=dtype)
    params = default_params(dtype)
    X0 = jnp.broadcast_to(x0, (B, 15))
    PP0 = jnp.broadcast_to(P0, (B, 15, 15))
    jax.block_until_ready(inputs)

    fns = {}
    motions = [m for m in args.motion.split(",") if m]
    for motion in motions:
        sfx = "" if motion == "ros" else f"_{motion}"
        same = EkfConfig(contact="none", gravity_coupling=True, store_cov=False, motion=motion)
        ros = EkfConfig(contact="none", store_cov=False, motion=motion)
        # ours: run_batch (episode-minor layout), the library's batch entry point
        for name, cfg in ((f"cio_ekf_same_model{sfx}", same), (f"cio_ekf_ros_preprocess{sfx}", ros)):
            fns[name] = (jax.jit(lambda p, u, a, b, cfg=cfg: run_batch(cfg, p, u, a, b).x),
                         (params, inputs, X0, PP0))
        # ours, written the naive way: the per-episode filter under vmap (reference)
        fns[f"cio_ekf_same_model_vmap{sfx}"] = (jax.jit(jax.vmap(
            lambda p, u, a, b, same=same: run_filter(same, p, u, a, b)[1].x, in_axes=(None, 0, 0, 0))),
            (params, inputs, X0, PP0))
        if not args.skip_dynamax:
            from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter

            R = jnp.zeros((6, 6), dtype).at[:3, :3].set(params.R_gyro).at[3:, 3:].set(params.R_accel)
            dparams = ParamsNLGSSM(
                initial_mean=x0, initial_covariance=P0,
                dynamics_function=lambda z, motion=motion: transition(z, jnp.asarray(dt, dtype), motion),
                dynamics_covariance=dt * Q,
                emission_function=lambda z: jnp.concatenate([z[9:12], z[12:15] - gravity_body(z[3:6])]),
                emission_covariance=R)
            emissions = jnp.concatenate([inputs.gyro, inputs.accel], axis=-1)
            dyn = jax.vmap(lambda y, dparams=dparams: extended_kalman_filter(
                dparams, y, output_fields=["filtered_means"]).filtered_means)
            fns[f"dynamax_ekf{sfx}"] = (jax.jit(dyn), (emissions,))
            mesh = episode_mesh(B)
            if mesh is not None and args.dynamax_sharded:   # its episodes sharded over the devices
                sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("episodes"))
                fns[f"dynamax_ekf_sharded{sfx}"] = (jax.jit(dyn, in_shardings=sh, out_shardings=sh),
                                                    (jax.device_put(emissions, sh),))

    # the strapdown INS (error-state, 15 error states) on the same IMU stream, batched
    # (episode-minor, run_ins_batch): the IMU is its input, so a step is a
    # prediction only (no IMU updates); the body-frame velocity is returned
    from cio_jax.ekf import InsConfig, decimate_aid, default_ins_params, make_ins_inputs, run_ins_batch

    ins_params = default_ins_params(dtype)
    ins_x0 = jnp.broadcast_to(jnp.zeros(16, dtype).at[6].set(1.0), (B, 16))
    ins_P0 = jnp.broadcast_to(jnp.eye(15, dtype=dtype) * 1e-4, (B, 15, 15))
    ins_inputs = make_ins_inputs(data["time"], data["gyro"], data["accel"], dtype=dtype)
    fns["cio_ins_batch"] = (jax.jit(lambda p, u, a, b: run_ins_batch(InsConfig(contact="none", zupt=False),
                                                                     p, u, a, b).v_body),
                            (ins_params, ins_inputs, ins_x0, ins_P0))
    # the measurement masks of an evaluation (module doc)
    rng = np.random.default_rng(1)
    k = np.arange(T)
    coll = ((k[None, :] + rng.integers(0, 250, (B, 1))) % 250) < 30
    coll[:, :100] = False
    normal = rng.normal(0.0, 1.0, (B, T, 3))
    rolling = np.zeros((B, T), bool)
    rolling[1::2, min(500, T):] = True
    zupt = np.broadcast_to(k < 100, (B, T))
    att = decimate_aid(np.asarray(data["attitude"]), np.asarray(data["time"]), 1.0)
    eval_cfg = InsConfig(contact="normal", ground=True, aid="tilt", zupt=True)
    eval_inputs = make_ins_inputs(data["time"], data["gyro"], data["accel"], attitude=att, collision=coll,
                                  normal=normal, rolling=rolling, zupt=zupt, dtype=dtype)
    fns["cio_ins_eval"] = (jax.jit(lambda p, u, a, b: run_ins_batch(eval_cfg, p, u, a, b).v_body),
                           (ins_params, eval_inputs, ins_x0, ins_P0))
    contact_cfg = EkfConfig(contact="normal", ground=True, gravity_coupling=True, store_cov=False, motion="ros")
    contact_inputs = make_inputs(data["time"], data["gyro"], data["accel"], None, coll, normal, dtype=dtype,
                                 rolling=rolling)
    fns["cio_ekf_same_model_contact"] = (jax.jit(lambda p, u, a, b: run_batch(contact_cfg, p, u, a, b).x),
                                         (params, contact_inputs, X0, PP0))
    jax.block_until_ready(eval_inputs)

    # compile + warm up, then interleave the repeats (the machine is shared: each
    # round sees the same load for every filter)
    outs, times = {}, {k: [] for k in fns}
    for k, (fn, a) in fns.items():
        outs[k] = jax.block_until_ready(fn(*a))
    for _ in range(args.repeats):
        for k, (fn, a) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[k].append(time.perf_counter() - t0)
    # Accuracy side notes.  simulate_model's attitude is a random walk (Q's rate
    # 0.03 rad²/s): a few of 2048 true trajectories pass near pitch ±90°, the Euler
    # singularity of robot_localization's model, where every filter of this model
    # diverges.  Compare over the regular episodes only (|true pitch| < 1.2 rad
    # throughout), velocities, rates and accelerations (positions integrate drift).
    regular = np.asarray(jnp.max(jnp.abs(data["state"][:, :, 4]), axis=1) < 1.2)

    def max_diff(a, b):
        return float(np.max(np.abs(np.asarray(a)[regular, :, 6:15] - np.asarray(b)[regular, :, 6:15])))

    results = {"episodes_regular": int(regular.sum()), "episodes_near_gimbal_lock": int((~regular).sum())}
    for k, ts in times.items():
        t = statistics.median(ts)
        results[k] = {"seconds_median": t, "seconds_all": ts, "steps_per_s": B * T / t}
    for motion in motions:
        sfx = "" if motion == "ros" else f"_{motion}"
        # float32: the two layouts round differently (fusion order)
        results[f"max_abs_diff_run_batch_vs_vmap_vel_rate_acc{sfx}"] = max_diff(
            outs[f"cio_ekf_same_model{sfx}"], outs[f"cio_ekf_same_model_vmap{sfx}"])
        if f"dynamax_ekf{sfx}" in results:
            # dynamax conditions then predicts; ours predicts (dt = 0 at step 0) then
            # conditions: the filtered means at the same sample are comparable.  They
            # differ by the relinearisation of the accel Jacobian after our gyro update
            # (sequential 3-D updates) and dynamax's 1e-9 diagonal boost in its solve.
            results[f"max_abs_diff_vs_dynamax_vel_rate_acc{sfx}"] = max_diff(
                outs[f"dynamax_ekf{sfx}"], outs[f"cio_ekf_same_model{sfx}"])
            for ref in ("dynamax_ekf", "dynamax_ekf_sharded"):
                if ref + sfx not in results:
                    continue
                for k in ("cio_ekf_same_model", "cio_ekf_ros_preprocess", "cio_ekf_same_model_vmap"):
                    results[f"ratio_{k}{sfx}_over_{ref}{sfx}"] = (results[k + sfx]["steps_per_s"]
                                                                  / results[ref + sfx]["steps_per_s"])
    for ins_key in ("cio_ins_batch", "cio_ins_eval"):
        for ref in ("cio_ekf_same_model", "cio_ekf_same_model_contact", "dynamax_ekf", "dynamax_ekf_sharded"):
            if ref in results:
                results[f"ratio_{ins_key}_over_{ref}"] = (results[ins_key]["steps_per_s"]
                                                          / results[ref]["steps_per_s"])
    ev = np.asarray(outs["cio_ins_eval"])
    results["cio_ins_eval_finite_fraction"] = float(np.mean(np.isfinite(ev)))
    results["config"] = {"batch": B, "steps": T, "repeats": args.repeats, "dtype": "float32",
                         "jax": jax.__version__, "backend": jax.default_backend(),
                         "cpus": os.cpu_count(), "devices": jax.device_count(),
                         "machine": platform.processor() or platform.machine(),
                         "load_average": os.getloadavg()}
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for k, v in results.items():
            print(k, v)


if __name__ == "__main__":
    main()
