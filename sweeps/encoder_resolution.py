"""Monte-Carlo sweep of the encoder quantisation-noise theory.

Library functions; the command that runs the study and prints its tables is
``python benchmarks/encoder_resolution.py [--json FILE] [--quick]`` (docs/sweeps.md).

Part A (validation): a wheel whose quantisation error is exactly iid uniform
(``white_motion``), over R x tau x T_s, both estimators' second-stage noise
compared with the exact Lyapunov theory and with the paper's (27); deviations in
units of the derived Monte-Carlo standard error.

Part B (breakdown): a smoothly moving wheel (mean speed c counts/sample, 20 %
sinusoidal speed modulation at 1 Hz, random phase) -- the white-noise premise
fails when the wheel moves few counts per filter time constant, or locks to a
rational number of counts per sample.  Reports RMS ratio MC/theory, its spread
over episodes, peak noise / (3 sigma of theory), the fraction of samples beyond
3 sigma (false alarms of a detector thresholded at 3 sigma), and the lag-1
correlation of the error.

The caller sets the precision (the benchmark script enables x64); the study jits its
Monte-Carlo runs once, the swept quantities are arrays.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import cio_jax.quantization as Q
from cio_jax.model import default


def encoder_resolution_study(quick: bool = False) -> dict:
    """Part A (validation on white error) and part B (breakdown on a smooth wheel).

    Args:
        quick: smaller Monte-Carlo sizes (16 episodes x 2000 samples, not 32 x 4000).

    Returns:
        A dict: ``validation`` and ``breakdown`` rows (MC / theory ratios, z-scores,
        peaks, exceedances), their run times and the Monte-Carlo setup.
    """
    cfg = default()
    J, r_w = cfg.wheel_spin_inertia, cfg.wheel_radius
    mc = jax.jit(Q.monte_carlo, static_argnames=("estimator", "n_episodes", "n_steps", "n_burn"))
    E, N = (16, 2000) if quick else (32, 4000)
    out: dict = {"inertia": J, "episodes": E, "steps": N}

    # ---- A: validation, white error --------------------------------------------
    R, tau, ts = np.meshgrid([6.0, 8.0, 10.0, 12.0], [0.02, 0.1], [0.002, 0.01, 0.05], indexing="ij")
    R, tau, ts = (jnp.asarray(x.ravel()) for x in (R, tau, ts))
    n_burn = 1600
    t0 = time.perf_counter()
    res = mc(jax.random.PRNGKey(0), R, tau, ts, Q.white_motion(10.0), inertia=J,
             n_episodes=E, n_steps=N, n_burn=n_burn)
    jax.block_until_ready(res)
    rows = []
    for i in range(R.shape[0]):
        sys_ = Q.estimator_system(tau[i], ts[i], J)
        V = Q.quantization_variance(R[i])
        exact = float(Q.output_variance(sys_, V))
        p27 = float(Q.torque_noise_gain(tau[i], ts[i], J, formula="paper27") * V)
        se, neff = Q.mc_standard_error(sys_, V, N, E, length=min(N, 2048))
        m = float(res.torque_var[i].mean())
        rows.append(dict(estimator="direct", bits=float(R[i]), tau=float(tau[i]), ts=float(ts[i]),
                         mc_over_exact=m / exact, paper27_over_exact=p27 / exact,
                         rel_se=float(se) / exact, z_exact=(m - exact) / float(se),
                         z_paper27=(m - p27) / float(se), n_eff=float(neff),
                         emp_rel_se=float(res.torque_var[i].std(ddof=1)) / np.sqrt(E) / exact,
                         peak_over_3sigma=float(res.torque_peak[i].max()) / (3 * np.sqrt(exact)),
                         exceed=float(res.torque_exceed[i].mean())))
    # momentum observer (5c): stage(tau) -> observer(K), K != 1/tau
    tau_m, ts_m, bits_m = 0.05, 0.01, 8.0
    Ks = jnp.asarray([5.0, 50.0, 200.0])
    res_m = jax.jit(Q.monte_carlo_cascade, static_argnames=("n_episodes", "n_steps", "n_burn"))(
        jax.random.PRNGKey(2), bits_m, tau_m, 1.0 / Ks, ts_m, Q.white_motion(10.0), inertia=J,
        n_episodes=E, n_steps=N, n_burn=n_burn)
    for i in range(Ks.shape[0]):
        K = float(Ks[i])
        sys_ = Q.estimator_system(tau_m, ts_m, J, "momentum", K)
        V = Q.quantization_variance(bits_m)
        exact = float(Q.output_variance(sys_, V))
        white = float(Q.torque_noise_gain(tau_m, ts_m, J, "momentum", K, "paper27") * V)
        se, neff = Q.mc_standard_error(sys_, V, N, E, length=min(N, 2048))
        m = float(res_m.torque_var[i].mean())
        rows.append(dict(estimator=f"momentum K={K:g}", bits=bits_m, tau=tau_m, ts=ts_m,
                         mc_over_exact=m / exact, paper27_over_exact=white / exact,
                         rel_se=float(se) / exact, z_exact=(m - exact) / float(se),
                         z_paper27=(m - white) / float(se), n_eff=float(neff),
                         emp_rel_se=float(res_m.torque_var[i].std(ddof=1)) / np.sqrt(E) / exact,
                         peak_over_3sigma=float(res_m.torque_peak[i].max()) / (3 * np.sqrt(exact)),
                         exceed=float(res_m.torque_exceed[i].mean())))
    out["validation"] = rows
    out["validation_seconds"] = time.perf_counter() - t0

    # ---- B: breakdown, smooth wheel --------------------------------------------
    c = jnp.asarray([0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 1.5, 3.0, 10.0, 30.0])
    bits_b, ts_b = 7.0, 0.01
    rows = []
    t0 = time.perf_counter()
    for tau_b in (0.1, 0.02):
        nb = int(30 * tau_b / ts_b) + 100
        res = mc(jax.random.PRNGKey(1), bits_b, tau_b, ts_b, Q.smooth_motion(c, 0.2, 1.0), inertia=J,
                 n_episodes=E, n_steps=3 * N, n_burn=nb)
        th_t = float(Q.output_variance(Q.estimator_system(tau_b, ts_b, J), Q.quantization_variance(bits_b)))
        th_v = float(Q.one_stage_variance(bits_b, tau_b, ts_b))
        q = float(Q.quantization_step(bits_b))
        for i in range(c.shape[0]):
            tv = np.asarray(res.torque_var[i]) / th_t
            rows.append(dict(tau=tau_b, counts_per_sample=float(c[i]),
                             counts_per_tau=float(c[i]) * tau_b / ts_b,
                             ground_speed_m_s=float(c[i]) * q / ts_b * r_w,
                             torque_ratio=float(tv.mean()), torque_ratio_min=float(tv.min()),
                             torque_ratio_max=float(tv.max()),
                             velocity_ratio=float(res.velocity_var[i].mean()) / th_v,
                             peak_over_3sigma=float(res.torque_peak[i].max()) / (3 * np.sqrt(th_t)),
                             exceed=float(res.torque_exceed[i].mean()),
                             error_lag1=float(res.error_lag1[i].mean())))
    out["breakdown"] = rows
    out["breakdown_seconds"] = time.perf_counter() - t0
    out["breakdown_setup"] = dict(bits=bits_b, ts=ts_b, mod_depth=0.2, mod_freq=1.0,
                                  steps=3 * N, episodes=E)
    return out


def format_tables(out: dict) -> str:
    """The study's two tables as Markdown.

    Args:
        out: the result of ``encoder_resolution_study``.

    Returns:
        The text (validation table, then breakdown table), newline-terminated.
    """
    lines = []
    lines.append(f"A. validation (white error), {out['episodes']} episodes x {out['steps']} samples, "
                 f"{out['validation_seconds']:.1f} s")
    lines.append("| estimator | R | tau | T_s | MC/exact | white/exact | rel. SE (theory / empirical) | z exact | z white | N_eff | peak/3σ | > 3σ |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in out["validation"]:
        lines.append(f"| {r['estimator']} | {r['bits']:.0f} | {r['tau']} | {r['ts']} | {r['mc_over_exact']:.4f} | "
                     f"{r['paper27_over_exact']:.4f} | {r['rel_se']:.4f} / {r['emp_rel_se']:.4f} | "
                     f"{r['z_exact']:+.2f} | {r['z_paper27']:+.1f} | {r['n_eff']:.0f} | {r['peak_over_3sigma']:.3f} | {r['exceed']:.1e} |")
    s = out["breakdown_setup"]
    lines.append(f"\nB. breakdown (smooth wheel, R = {s['bits']:.0f}, T_s = {s['ts']}, "
                 f"{s['mod_depth']:.0%} speed modulation at {s['mod_freq']} Hz), {out['breakdown_seconds']:.1f} s")
    lines.append("| tau | counts/sample | counts/tau | ground speed at R=7 [m/s] | torque var MC/theory (episode min–max) "
                 "| velocity var MC/theory | peak/3σ | samples > 3σ | lag-1 corr of error |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in out["breakdown"]:
        lines.append(f"| {r['tau']} | {r['counts_per_sample']} | {r['counts_per_tau']:.3g} | {r['ground_speed_m_s']:.3g} | "
                     f"{r['torque_ratio']:.3f} ({r['torque_ratio_min']:.3f}–{r['torque_ratio_max']:.3f}) | "
                     f"{r['velocity_ratio']:.3f} | {r['peak_over_3sigma']:.3f} | {r['exceed']:.4f} | {r['error_lag1']:+.3f} |")
    return "\n".join(lines) + "\n"
