"""Benchmark: thrust identification.

1. Time to fit C_T and C_Q from one hour of 100 Hz free-flight data (360 001
   samples, one episode, 8 rotors): first call (compile + fit) and the median of
   repeated calls on fresh data of the same shape (compiled loop reused).
2. Known-truth error of the fit against log length and noise level, on SYNTHETIC
   free-flight logs (cio_jax.sysid.simulate_free_flight): mean |relative error| over
   seeds, and the mean reported standard error.

    python benchmarks/bench_sysid.py [--quick] [--timing-only] [--ct-from auto|force|joint] [--json OUT.json]

The fit runs with the default options (``FitOptions()``: the force stage, the moment
stage and, when the force-vs-moment balance passes, the joint fit, with the
identifiability rule and plausibility checks); ``--ct-from joint`` times the single
joint least-squares fit alone.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller grid (smoke test)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--timing-only", action="store_true", help="part 1 only (the one-hour fit's wall time)")
    ap.add_argument("--ct-from", choices=("auto", "force", "joint"), default=None,
                    help="FitOptions.ct_from (default: the library's default)")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)

    import cio_jax.model as model
    from cio_jax.sysid import FitOptions, fit_thrust, simulate_free_flight

    cfg = model.default()
    out = {"machine": f"{platform.processor() or platform.machine()}, {jax.device_count()} {jax.default_backend()} "
                      f"device(s), jax {jax.__version__}"}

    # 1. one hour at 100 Hz
    dur = 600.0 if args.quick else 3600.0
    t0 = time.perf_counter()
    logs = [simulate_free_flight(cfg, duration_s=dur, n_episodes=1, seed=100 + i, substeps=2)
            for i in range(args.repeats + 1)]
    t_sim = time.perf_counter() - t0
    times, cpus, iters, parts = [], [], [], []
    opts = FitOptions() if args.ct_from is None else FitOptions(ct_from=args.ct_from)
    out["options"] = "FitOptions()" if args.ct_from is None else f"FitOptions(ct_from={args.ct_from!r})"
    for i, log in enumerate(logs):
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fit_thrust(log, opts=opts)
        dt = time.perf_counter() - t0
        times.append(dt)
        cpus.append(time.process_time() - c0)   # CPU time of all threads: less sensitive to a loaded machine
        iters.append(sum(fit.iterations))
        parts.append(fit.timing)
        print(f"  fit {i} ({'compile + fit' if i == 0 else 'compiled'}): {dt:.2f} s (CPU {cpus[-1]:.2f} s), "
              f"{sum(fit.iterations)} L-BFGS iterations, C_T err {fit.values['C_T'] / cfg.c_t - 1:+.2e}, "
              f"C_Q err {fit.values['C_Q'] / cfg.c_q - 1:+.2e}; "
              + ", ".join(f"{k} {v:.2f}" for k, v in fit.timing.items()))
    steady = statistics.median(times[1:])
    out["one_hour"] = {"duration_s": dur, "samples": logs[0].n_steps, "first_call_s": times[0],
                       "median_compiled_s": steady, "median_compiled_cpu_s": statistics.median(cpus[1:]),
                       "first_call_cpu_s": cpus[0], "iterations": iters, "simulate_s": t_sim / len(logs),
                       "median_parts_s": {k: statistics.median(p[k] for p in parts[1:]) for k in parts[0]},
                       "per_iteration_ms": 1e3 * steady / max(1, statistics.median(iters[1:]))}
    print(f"{dur:.0f} s of 100 Hz data: first call {times[0]:.2f} s, compiled {steady:.2f} s (median of "
          f"{len(times) - 1}; CPU {statistics.median(cpus[1:]):.2f} s), {out['one_hour']['per_iteration_ms']:.1f} ms per iteration incl. line search")

    if args.timing_only:
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=2)
        return
    # 2. error vs log length and noise
    lengths = [10.0, 60.0] if args.quick else [10.0, 60.0, 600.0]
    noises = [0.25, 1.0, 4.0]
    rows = []
    for i, L in enumerate(lengths):
        for j, s in enumerate(noises):
            e_ct, e_cq, se_ct, se_cq, sr_cq = [], [], [], [], []
            n_seeds = 2 if args.quick else (4 if L >= 600 else 8)
            for seed in range(1000 * (3 * i + j), 1000 * (3 * i + j) + n_seeds):  # independent per cell
                log = simulate_free_flight(cfg, duration_s=L, n_episodes=1, seed=seed,
                                           accel_noise=0.05 * s, gyro_noise=0.005 * s)
                fit = fit_thrust(log)
                e_ct.append(abs(fit.values["C_T"] / cfg.c_t - 1))
                e_cq.append(abs(fit.values["C_Q"] / cfg.c_q - 1))
                se_ct.append(fit.stderr["C_T"] / cfg.c_t)
                se_cq.append(fit.stderr["C_Q"] / cfg.c_q)
                sr_cq.append(fit.stderr_robust["C_Q"] / cfg.c_q)
            row = {"length_s": L, "noise_scale": s, "seeds": n_seeds, "accel_noise": 0.05 * s, "gyro_noise": 0.005 * s,
                   "C_T_abs_rel_err": float(np.mean(e_ct)), "C_T_rel_stderr": float(np.mean(se_ct)),
                   "C_Q_abs_rel_err": float(np.mean(e_cq)), "C_Q_rel_stderr": float(np.mean(se_cq)),
                   "C_Q_rel_stderr_robust": float(np.mean(sr_cq))}
            rows.append(row)
            print(f"  {L:6.0f} s, noise x{s:<4}: C_T {row['C_T_abs_rel_err']:.1e} (se {row['C_T_rel_stderr']:.1e}), "
                  f"C_Q {row['C_Q_abs_rel_err']:.1e} (se {row['C_Q_rel_stderr']:.1e}, robust "
                  f"{row['C_Q_rel_stderr_robust']:.1e})")
    out["known_truth"] = rows
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
