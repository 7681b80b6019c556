"""Benchmark: drag identification (cio_jax.sysid.fit_drag) on SYNTHETIC drag logs.

Known-truth error of mu (rotor drag at hover) and of the body C_d A against the speed
range and the log length, on logs built from the drag model
(cio_jax.sysid.simulate_drag_flight: the px4_450 vehicle, 100 Hz, accelerometer noise
0.3 m/s^2 per sample, bias (0.05, -0.03) m/s^2, default DragOptions()): per cell, the mean
|relative error| of mu over seeds, the mean quoted standard error, the spread of
(error / quoted error) (1 for honest error bars), how often the body term was fitted (on
both axes), and the median wall time of one fit.

    python benchmarks/bench_sysid_drag.py [--seeds 16] [--json OUT.json]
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
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)

    import cio_jax.model as model
    from cio_jax.sysid import fit_drag, simulate_drag_flight

    cfg = model.load("px4_450")
    rows = []
    for duration in (30.0, 120.0):
        for speed in (0.5, 2.0, 6.0):
            err, se, z, body, times, cda_err = [], [], [], [], [], []
            for s in range(args.seeds):
                log = simulate_drag_flight(cfg, duration_s=duration, speed=speed, accel_bias=(0.05, -0.03),
                                           seed=1000 + s)
                mu = json.loads(log.generator_json)["true"]["mu_hover"]
                t0 = time.perf_counter()
                fit = fit_drag(log)
                times.append(time.perf_counter() - t0)
                err.append(fit.mu / mu - 1.0)
                se.append(fit.mu_se / mu)
                z.append((fit.mu - mu) / fit.mu_se)
                both = all(c is not None for c in fit.cda)
                body.append(both)
                if both:
                    cda_err.append(np.mean([abs(fit.cda[a] / cfg.drag_body_cda[a] - 1.0) for a in range(2)]))
            rows.append({"duration_s": duration, "speed_m_s": speed, "seeds": args.seeds,
                         "mu_abs_rel_err": float(np.mean(np.abs(err))), "mu_rel_stderr": float(np.mean(se)),
                         "z_std": float(np.std(z)), "body_fitted_frac": float(np.mean(body)),
                         "cda_abs_rel_err": float(np.mean(cda_err)) if cda_err else None,
                         "fit_s_median": statistics.median(times)})
            r = rows[-1]
            cda = "-" if r["cda_abs_rel_err"] is None else f"{100 * r['cda_abs_rel_err']:.0f} %"
            print(f"{duration:5.0f} s  +-{speed:3.1f} m/s  mu |err| {100 * r['mu_abs_rel_err']:5.2f} %  "
                  f"quoted {100 * r['mu_rel_stderr']:5.2f} %  z std {r['z_std']:4.2f}  body fitted "
                  f"{100 * r['body_fitted_frac']:3.0f} %  C_dA |err| {cda}  fit {r['fit_s_median']:.2f} s", flush=True)
    # the held prior's weight: the vehicle given to the fit has no body drag (the truth has 0.015 m^2)
    zero = cfg.replace(drag_body_cda=(0.0, 0.0, 0.0))
    for speed in (2.0, 6.0):
        err, moved = [], []
        for s in range(args.seeds):
            log = simulate_drag_flight(cfg, duration_s=120.0, speed=speed, accel_bias=(0.05, -0.03), seed=1000 + s)
            mu = json.loads(log.generator_json)["true"]["mu_hover"]
            fit = fit_drag(log, zero)
            err.append(fit.mu / mu - 1.0)
            moved.append(all(c is not None for c in fit.cda))
        rows.append({"duration_s": 120.0, "speed_m_s": speed, "seeds": args.seeds, "prior_cda": 0.0,
                     "mu_mean_rel_err": float(np.mean(err)), "body_fitted_frac": float(np.mean(moved))})
        print(f"  120 s  +-{speed:3.1f} m/s  vehicle without body drag: mu mean error {100 * np.mean(err):+.2f} %, "
              f"body fitted {100 * np.mean(moved):3.0f} %", flush=True)
    out = {"machine": f"{platform.processor() or platform.machine()}, jax {jax.__version__}", "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
