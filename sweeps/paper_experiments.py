"""The paper's experiments in simulation and the small-contact study.

Library functions; the command that runs them and writes ``OUTDIR/results.json`` and
the figures is ``python benchmarks/paper_experiments.py OUTDIR [--logs DIR]
[--episodes N] [--skip-study]`` (docs/sweeps.md, "The paper studies").

* ``small_contact_study``: a batch of small, slow contacts on the wheel rims
  (synthetic signals from the model, ``cio_jax.observers.synthetic``: IMU white noise
  and bias, 12-bit encoders), the IMU-based estimates high-passed as in the paper
  (section 4.1).  Recall per force bin with W = force + moment terms ("IMU only")
  and with the wheel-torque term added, at the same threshold; false alarms from
  contact-free episodes.
* ``paper_runs``: the Table 2 (flying) and Table 3 (rolling) schedules and the 15 cm
  box, from logs simulated by ``cio_jax.sim`` (``cio simulate --scenario table2``
  etc.), with Fig. 7/8/9-style plots.

The caller sets the precision (the benchmark script enables x64).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax import detection, pipeline
from cio_jax.contact import solve_contact_points_batch
from cio_jax.files import save_figure, write_text_atomic
from cio_jax.io import read_log
from cio_jax.jsonio import to_json
from cio_jax.model import default
from cio_jax.observers import ObserverConfig
from cio_jax.observers import synthetic as syn


# (name, W terms, factor on w_we).  The wheel-torque estimate's noise floor (encoder
# quantisation) is ~100x below the IMU terms' (accelerometer vibration), so weighting it
# 25x (5x in sqrt(W)) keeps its noise well below the threshold: the false-alarm rate on
# contact-free episodes is the check.
VARIANTS = (("imu_only", ("force", "moment"), 1.0),
            ("with_wheel", ("force", "moment", "wheel"), 1.0),
            ("with_wheel_x25", ("force", "moment", "wheel"), 25.0))


def small_contact_study(n_episodes: int = 128, seed: int = 0, threshold: float = 1.5, tau_hp: float = 0.5,
                        n_steps: int = 700, force_range=(0.3, 4.0), ramp_range=(1.0, 2.0)):
    """Recall of small slow rim contacts with and without the wheel-torque term.

    Args:
        n_episodes: synthetic episodes (each with one rim contact; as many contact-free).
        seed: seed of the contacts' sampling and of the sensor noise.
        threshold: the detector's threshold on sqrt(W) [N].
        tau_hp: the IMU high-pass time constant [s].
        n_steps: samples per episode (T_s = 10 ms).
        force_range: range of the normal force [N].
        ramp_range: range of the contact's rise and fall time [s].

    Returns:
        A dict: the settings and, per detector variant (``VARIANTS``), recall,
        precision, onset latency, recall per peak-force bin and the false-alarm rate
        on the contact-free episodes.
    """
    vp = default().params()
    rng = np.random.default_rng(seed)
    E = n_episodes
    mag = rng.uniform(*force_range, E)                     # normal force [N]
    mu = rng.uniform(0.3, 0.9, E) * rng.choice([-1, 1], E)  # friction (tangential), sign
    ang = rng.uniform(-math.pi / 3, math.pi / 3, E)         # front half of the rim
    wheel = rng.integers(0, 2, E)
    ramp = rng.uniform(*ramp_range, E)                      # slow: rise and fall times [s]
    dur = ramp * 2 + rng.uniform(0.5, 1.5, E)
    onset = np.full(E, 0.8)
    radial = np.stack([np.cos(ang), np.sin(ang)], -1)
    tangent = np.stack([-np.sin(ang), np.cos(ang)], -1)
    fp = -mag[:, None] * radial + (mu * mag)[:, None] * tangent
    F = np.zeros((E, 1, 2, 3))
    P = np.zeros((E, 1, 2, 3))
    c = np.asarray(jax.vmap(lambda a: jnp.stack([syn.rim_point(vp, 0, a), syn.rim_point(vp, 1, a)]))(jnp.asarray(ang)))
    for e in range(E):
        F[e, 0, wheel[e]] = [fp[e, 0], 0.0, fp[e, 1]]
        P[e, 0] = c[e]
    contacts = syn.Contacts(jnp.asarray(onset[:, None]), jnp.asarray(dur[:, None]), jnp.asarray(ramp[:, None]),
                            jnp.asarray(F), jnp.asarray(P), jnp.asarray(-radial[:, None, [0, 0, 1]] * np.array([1, 0, 1])))
    noise = syn.SensorNoise(accel_std=0.3, gyro_std=0.01, accel_bias=jnp.array([0.05, -0.03, 0.08]), gyro_bias=0.002)
    keys = jax.random.split(jax.random.PRNGKey(seed), E)
    sim = jax.jit(jax.vmap(lambda con, k: syn.simulate_flying(vp, con, n_steps, noise=noise, key=k,
                                                              counts_per_rev=4096, substeps=4)))
    inp, tr = sim(contacts, keys)
    inp = inp._replace(counts_per_rev=inp.counts_per_rev[0])
    # contact-free episodes for the false-alarm rate
    free = syn.Contacts(contacts.onset + 100.0, contacts.duration, contacts.ramp, contacts.force,
                        contacts.point, contacts.normal)
    inp0, tr0 = sim(free, jax.random.split(jax.random.PRNGKey(seed + 1), E))
    inp0 = inp0._replace(counts_per_rev=inp0.counts_per_rev[0])

    st = pipeline.estimator_params(vp, 0.01, threshold_on=threshold, tau_hp=tau_hp)
    run = jax.jit(pipeline.run_estimators, static_argnames="config")
    truth = {"in_collision": np.asarray(tr.in_collision), "contact_force": np.asarray(tr.force),
             "contact_moment": np.asarray(tr.moment), "normal": np.asarray(tr.normal)}
    res = {"n_episodes": E, "threshold_N": threshold, "tau_hp_s": tau_hp, "force_range_N": list(force_range),
           "ramp_range_s": list(ramp_range), "variants": {}}
    bins = np.array([0.3, 0.75, 1.5, 2.5, 4.0])
    peak = np.linalg.norm(np.asarray(tr.force), axis=-1).max(axis=1)
    for name, terms, wscale in VARIANTS:
        cfg = pipeline.EstimatorConfig(observer=ObserverConfig(highpass=True),
                                        detector=detection.DetectorConfig(terms=terms))
        st = st._replace(detector=st.detector._replace(weights=st.detector.weights * jnp.array([1.0, 1.0, wscale])))
        out = run(inp, vp, st, config=cfg)
        m = detection.score(out, truth, 0.01)
        hit, _, ep = detection.per_event_hits(out, truth, 0.01)
        per_bin = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            sel = (peak[ep] >= lo) & (peak[ep] < hi)
            per_bin.append({"peak_force_N": [float(lo), float(hi)], "n": int(sel.sum()),
                            "recall": float(hit[sel].mean()) if sel.any() else None})
        out0 = run(inp0, vp, st, config=cfg)
        fa = int(np.asarray(out0.onset).sum())
        st = st._replace(detector=st.detector._replace(weights=st.detector.weights / jnp.array([1.0, 1.0, wscale])))
        res["variants"][name] = {"terms": list(terms), "wheel_weight_scale": wscale, "recall": m["recall"], "precision": m["precision"],
                                 "onset_latency_s": m["onset_latency_s"], "recall_by_force": per_bin,
                                 "false_alarms_per_min_contact_free": fa / (E * n_steps * 0.01 / 60)}
    return res


def _plot_run(path, log, out, dt, title, threshold):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(log.time[0])
    tr = log.truth
    fig, ax = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    f = np.asarray(out.f_hat[0]); m = np.asarray(out.m_hat[0]); mw = np.asarray(out.mw_hat[0])
    for i, c in enumerate("xyz"):
        ax[0].plot(t, f[:, i], lw=0.8, label=f"$\\hat f_{c}$")
        ax[1].plot(t, m[:, i], lw=0.8, label=f"$\\hat M_{c}$")
    if tr is not None and tr.contact_force is not None:
        ax[0].plot(t, -np.linalg.norm(tr.contact_force[0], axis=-1), "k:", lw=0.8, label="-|f| truth")
    ax[2].plot(t, mw[:, 0], lw=0.8, label="$\\hat M_{w,l}$")
    ax[2].plot(t, mw[:, 1], lw=0.8, label="$\\hat M_{w,r}$")
    ax[3].plot(t, np.asarray(out.sqrt_W[0]), "k", lw=0.8, label="$\\sqrt{W}$")
    ax[3].axhline(threshold, color="r", ls="--", lw=0.8, label="threshold")
    for a in ax:
        a.fill_between(t, 0, 1, where=np.asarray(out.in_event[0]), color="r", alpha=0.2,
                       transform=a.get_xaxis_transform(), lw=0)
        if tr is not None and tr.in_collision is not None:
            a.fill_between(t, 0, 1, where=np.asarray(tr.in_collision[0], bool), color="k", alpha=0.12,
                           transform=a.get_xaxis_transform(), lw=0)
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=7, ncol=4)
    ax[0].set_ylabel("f [N]"); ax[1].set_ylabel("M [N m]"); ax[2].set_ylabel("M_w [N m]")
    ax[3].set_ylabel("sqrt(W) [N]"); ax[3].set_xlabel("t [s]")
    ax[0].set_title(title + " (grey: true contact, red: detected)")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def paper_runs(outdir: Path, logs: Path, threshold: float = 2.0, tau_hp=None) -> dict:
    """Run the estimators on simulated table2 / table3 / rolling-box logs in ``logs``.

    Args:
        outdir: where the Fig. 7/8/9-style plots are written.
        logs: directory with ``table2.h5``, ``table3.h5`` and ``rolling-box.h5``
            (``cio simulate --scenario table2`` etc.); a missing log is reported.
        threshold: the detector's threshold on sqrt(W) [N].
        tau_hp: the IMU high-pass time constant [s]; None: no high-pass.

    Returns:
        A dict per log: each variant's scores (table2, table3) or the contact-depth
        estimate (rolling-box).
    """
    run = jax.jit(pipeline.run_estimators, static_argnames="config")
    res = {}
    for fam, fig in (("table2", "fig7_flying"), ("table3", "fig8_rolling")):
        p = logs / f"{fam}.h5"
        if not p.is_file():
            res[fam] = f"missing {p}"
            continue
        log = read_log(p)
        cfg = log.vehicle()
        vp = cfg.params()
        inp, dt = detection.inputs_from_log(log, vp)
        st = pipeline.estimator_params(vp, dt, threshold_on=threshold, tau_hp=tau_hp or 1.0)
        r = {}
        for name, terms, wscale in VARIANTS:
            conf = pipeline.EstimatorConfig(observer=ObserverConfig(highpass=tau_hp is not None),
                                             detector=detection.DetectorConfig(terms=terms))
            stv = st._replace(detector=st.detector._replace(weights=st.detector.weights * np.array([1.0, 1.0, wscale])))
            out = run(inp, vp, stv, config=conf)
            r[name] = detection.score(out, log.truth, dt)
            hit, on, ep = detection.per_event_hits(out, log.truth, dt)
            r[name]["truth_onsets_s"] = (on * dt).round(2).tolist()
            r[name]["hit"] = hit.tolist()
            _plot_run(outdir / f"{fig}_{name}.png", log, out, dt, f"{fam}: W terms {'+'.join(terms)}, w_we x{wscale:g}",
                      threshold)
        res[fam] = r
    p = logs / "rolling-box.h5"
    if p.is_file():
        log = read_log(p)
        vp = log.vehicle().params()
        inp, dt = detection.inputs_from_log(log, vp)
        st = pipeline.estimator_params(vp, dt, threshold_on=threshold)
        out = run(inp, vp, st)
        o = out.observers
        cp = jax.jit(lambda f, m, w: solve_contact_points_batch(vp, f, m, w))(o.f_imu, o.m_imu, o.mw_momentum)
        c = np.asarray(log.truth.in_collision, bool)
        depth = -np.asarray(cp.point[..., 2])            # below the axle (wheel centres at z = 0)
        ok = np.asarray(cp.ok)
        sel = c[..., None] & ok
        tdepth = None
        if log.truth.wheel_contact_point is not None:
            wcp = np.asarray(log.truth.wheel_contact_point)
            tsel = c[..., None] & (np.linalg.norm(wcp, axis=-1) > 0)
            tdepth = float(np.median(-wcp[..., 2][tsel])) if tsel.any() else None
        res["rolling-box"] = {"est_depth_median_m": float(np.median(depth[sel])) if sel.any() else None,
                              "true_depth_m": 0.2667 - 0.15, "truth_contact_depth_median_m": tdepth,
                              "n_samples": int(sel.sum())}
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = np.asarray(log.time[0])
        fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        ax[0].plot(t, np.where(ok[0, :, 0], depth[0, :, 0], np.nan), label="left, est.")
        ax[0].plot(t, np.where(ok[0, :, 1], depth[0, :, 1], np.nan), label="right, est.")
        ax[0].axhline(0.117, color="k", ls="--", label="box edge (0.117 m below axle)")
        ax[0].set_ylabel("contact depth below axle [m]")
        ax[0].legend(fontsize=7)
        ax[1].plot(t, np.asarray(out.sqrt_W[0]), "k", lw=0.8)
        ax[1].fill_between(t, 0, 1, where=c[0], color="k", alpha=0.12, transform=ax[1].get_xaxis_transform())
        ax[1].set_ylabel("sqrt(W) [N]"); ax[1].set_xlabel("t [s]")
        ax[0].set_title("Fig. 9: contact point, 15 cm box, rolling (IMU force includes the ground reaction)")
        fig.tight_layout()
        save_figure(fig, outdir / "fig9_box.png", dpi=90)
    return res


def run_paper_experiments(outdir, logs=None, *, episodes: int = 128, skip_study: bool = False) -> dict:
    """The small-contact study and the paper runs, written to ``outdir/results.json``.

    Args:
        outdir: output directory (created): ``results.json`` and the figures.
        logs: directory of the simulated logs for ``paper_runs``; None: skip them.
        episodes: episodes of ``small_contact_study``.
        skip_study: leave the small-contact study out.

    Returns:
        The results dict written to ``results.json`` (``small_contact_study``,
        ``paper_runs``; each present when run).
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    if not skip_study:
        res["small_contact_study"] = small_contact_study(episodes)
    if logs:
        res["paper_runs"] = paper_runs(out, Path(logs))
    write_text_atomic(out / "results.json", to_json(res, indent=2))
    return res
