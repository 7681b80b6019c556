"""One work unit of a sweep: simulate (or read) a chunk of episodes once, then for every
point of its group re-run the sensor models, observers and detector, and sum the
per-episode counts of every quantity.

* **sensor-stage axes** (encoder bits, IMU noise) re-run the sensor model on the
  recorded true signals (``cio_jax.sim.simulate_truth``: no re-simulation);
* **traced axes** (sensor noise, encoder resolution, observer gains and time
  constants, detector weights and thresholds) are stacked and vmapped, ``point_batch``
  points per call of one compiled function (``POINT_BATCH``);
* **static axes** (observer forms, high-pass, detector terms) form groups, one
  compile each; the last chunk is padded to the chunk size (no recompile).
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.detection import DetectorConfig, count_windows, episode_counts, merge_gaps
from cio_jax.observers import EstimatorInputs, ObserverConfig
from cio_jax.pipeline import EstimatorConfig, estimator_params, run_estimators
from cio_jax.sensors import SensorParams, SensorConfig
from cio_jax.sim import (TrueSignals, episode_encoder_counts, episode_keys, episode_sensors,
                         make_backend, simulate_truth)
from cio_jax.sim import scenario_from_dict
from cio_jax.sweeps.executors import SIM_THREADS_ENV
from cio_jax.sweeps.parameters import DRAG_METRICS, SIM_SETTINGS, sim_config
from cio_jax.sweeps.plan import Plan, Unit, make_plan, static_key, sweep_vehicle, traced_names
from cio_jax.sweeps.results import N_SUMS, QUANTITIES
from cio_jax.sweeps.spec import SweepSpec
from cio_jax.sweeps.store import atomic_savez
from cio_jax.sweeps.velocity import velocity_errors

TRUTH_FIELDS = ("in_collision", "contact_force", "contact_moment", "normal", "position", "quat", "velocity")


class _Context:
    """Per-process state of a sweep: vehicle, scenarios, backends (model pools)."""

    def __init__(self, spec: SweepSpec):
        self.spec = spec
        self.cfg = sweep_vehicle(spec)
        self.scenarios = {}
        self.backends = {}

    def scenario(self, scen: dict):
        k = repr(sorted(scen.items()))
        if k not in self.scenarios:
            self.scenarios[k] = scenario_from_dict({a: (list(b) if isinstance(b, tuple) else b) for a, b in scen.items()
                                                    if a not in SIM_SETTINGS})
        return self.scenarios[k]

    def backend(self, scen: dict):
        k = repr(sorted(scen.items()))
        if k not in self.backends:
            # a local worker process's share of the cores (executors.SIM_THREADS_ENV)
            nt = os.environ.get(SIM_THREADS_ENV)
            self.backends[k] = make_backend(self.spec.backend, self.cfg, self.scenario(scen), sim_config(scen),
                                            self.spec.chunk, nthread=int(nt) if nt else None)
        return self.backends[k]


_CONTEXTS = threading.local()


def _context(spec: SweepSpec) -> _Context:
    """The calling thread's context.  Per thread, not per process: a backend's MuJoCo
    model pool and MjData are written by every rollout, so two threads of one process
    (a Dask worker with several threads, an in-process LocalCluster) sharing one would
    race inside MuJoCo (it segfaulted)."""
    d = spec.digest()
    ctxs = getattr(_CONTEXTS, "by_digest", None)
    if ctxs is None or d not in ctxs:
        _CONTEXTS.by_digest = ctxs = {d: _Context(spec)}
    return ctxs[d]


def load_episodes(spec: SweepSpec, plan: Plan, unit: Unit, episodes_dir=None):
    """(time, truth dict, TrueSignals) of a unit: simulated, or read from ``episodes_dir``
    (written there after simulating when given).

    Args:
        spec: the sweep spec.
        plan: its plan.
        unit: the work unit.
        episodes_dir: a directory of simulated episodes to reuse and fill, or None.

    Returns:
        (time (T,), truth dict of ``TRUTH_FIELDS`` arrays, ``TrueSignals``).
    """
    path = None
    if episodes_dir is not None:
        scen = plan.sim_groups[unit.group]
        tag = hashlib.sha256(f"{spec.backend} {sorted(scen.items())!r} {spec.vehicle}".encode()).hexdigest()[:12]
        path = os.path.join(episodes_dir, f"s{spec.seed}_{tag}_{unit.start}_{unit.stop}.npz")
        if os.path.isfile(path):
            z = np.load(path)
            truth = {k[6:]: z[k] for k in z.files if k.startswith("truth_")}
            sig = TrueSignals(*(z[f"sig_{f}"] for f in TrueSignals._fields))
            return z["time"], truth, sig
    ctx = _context(spec)
    scen = plan.sim_groups[unit.group]
    t, tr, sig = simulate_truth(ctx.cfg, ctx.scenario(scen), spec.seed, unit.start, unit.stop,
                                backend=spec.backend, backend_obj=ctx.backend(scen), pad_to=spec.chunk)
    # (not pipeline=False in single-core workers: the controller would then run at
    # another batch size than in process, and the episodes differ in the last bits)
    truth = {k: np.asarray(getattr(tr, k)) for k in TRUTH_FIELDS}
    if path is not None:
        os.makedirs(episodes_dir, exist_ok=True)
        atomic_savez(path, time=t, **{f"truth_{k}": v for k, v in truth.items()},
                     **{f"sig_{f}": np.asarray(getattr(sig, f)) for f in TrueSignals._fields})
    return t, truth, sig


def point_batch(keys, sig, dt, vehicle, sensor_params, settings, tp, quiet, *, config, spec, names, pwm_range,
                 with_imu=False, est_dtype="float32"):
    """Sensors (re-run on the true signals) → observers → detector for a stack of
    points (leading axis of every ``tp`` entry), vmapped.

    The sensor stage runs once per call when no sensor-noise parameter is an axis
    (IMU, rotor readings and their noise do not depend on the encoder resolution; each
    sensor has its own part of the episode key): only the encoder counts are formed per
    point, from the true wheel angles (``episode_encoder_counts``, count for count what
    the full sensor model gives).  The sensors run in the dtype of ``sig`` (float64:
    the readings of ``simulate``); the observers and the detector in ``est_dtype``.
    Returns per point: onset, in_event, f_hat, the sum
    of mw_hat^2 over the ``quiet`` samples per episode (E,), and with ``with_imu`` the
    normal estimate and the IMU readings (the IMU with a leading axis of 1 when shared).
    Pure: ``POINT_BATCH`` is its compiled form."""
    dtype = sig.accel.dtype
    edt = jnp.dtype(est_dtype)
    cast = lambda tree: jax.tree.map(  # noqa: E731
        lambda x: x.astype(edt) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)
    vehicle_e, settings = cast(vehicle), cast(settings)
    noise_names = tuple(k for k in names if k.startswith("sensors.") and k != "sensors.encoder_bits")
    spec_cpr = jnp.asarray(float(spec.counts_per_rev), dtype)

    def sensors(v, cpr):
        sp = sensor_params._replace(**{k.split(".", 1)[1]: v[k] for k in noise_names})
        return episode_sensors(keys, spec, sp, dt, sig.accel, sig.gyro, sig.wheel_angle, sig.rotor_speed, sig.quat,
                               vehicle, pwm_range, counts_per_rev=cpr, velocity_world=sig.velocity_world)

    shared = None if noise_names else sensors({}, spec_cpr)

    def one(tpp):
        v = dict(zip(names, tpp))
        bits = v.get("sensors.encoder_bits")
        cpr = spec_cpr if bits is None else 2.0 ** bits
        if shared is None:      # the whole sensor model per point (a sensor-noise axis)
            so = sensors(v, cpr)
            counts = so.encoder_counts
        else:                   # shared IMU/rotor readings; the encoder alone per point
            so = shared
            counts = so.encoder_counts if bits is None else episode_encoder_counts(
                keys, sig.wheel_angle, cpr, decimation=spec.encoder_decimation)
        inputs = EstimatorInputs(so.accel.astype(edt), so.gyro.astype(edt), counts, cpr,
                                 so.rotor_speed.astype(edt), sig.mode.astype(jnp.int32))
        v = {k: (x if k.startswith("sensors.") else x.astype(edt)) for k, x in v.items()}
        ob = settings.observer
        kw = {k.split(".", 1)[1]: v[k] for k in names
              if k.startswith("observer.") and k != "observer.k_roll"}
        if "observer.k_roll" in v:
            kw["k_roll"] = jnp.stack([v["observer.k_roll"]] * 3)
        ob = ob._replace(**kw)
        de = settings.detector
        th_on = v.get("detector.threshold_on", de.threshold_on)
        th_off = v.get("detector.threshold_off", 0.7 * th_on if "detector.threshold_on" in v else de.threshold_off)
        w = de.weights
        for i, k in enumerate(("detector.w_force", "detector.w_moment", "detector.w_wheel")):
            if k in v:
                w = w.at[i].set(v[k])
        if "detector.wheel_weight_scale" in v:
            w = w.at[2].multiply(v["detector.wheel_weight_scale"])
        de = de._replace(weights=w, threshold_on=th_on, threshold_off=th_off,
                         min_duration=v.get("detector.min_duration", de.min_duration))
        out = run_estimators(inputs, vehicle_e, settings._replace(observer=ob, detector=de), config)
        mw = out.mw_hat.astype(jnp.float64 if jax.config.jax_enable_x64 else edt)
        mw_sq = jnp.sum(jnp.where(quiet[..., None], mw ** 2, 0.0), axis=(1, 2))
        res = (out.onset, out.in_event, out.f_hat, mw_sq)
        if not with_imu:
            return res
        imu = (so.accel, so.gyro) if shared is None else ()
        return res + (out.normal_hat,) + imu

    out = jax.vmap(one)(tp)
    if with_imu and shared is not None:
        out = out + (shared.accel[None], shared.gyro[None])
    return out


class PointBatch:
    """``point_batch`` jitted (static: config, spec, names, pwm_range, with_imu,
    est_dtype), one instance per process; ``traces`` counts its traces (a new point
    value or chunk must not recompile)."""

    def __init__(self):
        self.traces = 0
        self.run = jax.jit(self._traced, static_argnames=("config", "spec", "names", "pwm_range", "with_imu",
                                                            "est_dtype"))

    def _traced(self, keys, sig, dt, vehicle, sensor_params, settings, tp, quiet, *, config, spec, names,
                pwm_range, with_imu, est_dtype):
        self.traces += 1   # trace time only
        return point_batch(keys, sig, dt, vehicle, sensor_params, settings, tp, quiet, config=config, spec=spec,
                           names=names, pwm_range=pwm_range, with_imu=with_imu, est_dtype=est_dtype)


POINT_BATCH = PointBatch()


def _quiet_mask(c: np.ndarray, dt: float, scoring: dict) -> np.ndarray:
    """Samples far from any contact (for the wheel-torque noise): not within ``early``
    before a contact, nor ``quiet_after`` after one, nor in the first ``quiet_after`` s
    (the score's ``merge_gaps`` rule)."""
    c = merge_gaps(np.asarray(c, bool), int(round(scoring["merge_gap"] / dt)))
    E, T = c.shape
    before, after = int(round(scoring["early"] / dt)), int(round(scoring["quiet_after"] / dt))
    near = c.copy()
    for k in range(1, after + 1):
        near[:, k:] |= c[:, :-k]
    for k in range(1, before + 1):
        near[:, :-k] |= c[:, k:]
    near[:, :after] = True
    return ~near


def run_unit(spec: SweepSpec, unit: Unit, episodes_dir=None) -> dict[str, Any]:
    """Compute one work unit.

    Args:
        spec: the sweep spec.
        unit: the work unit (a simulation group's chunk of episodes).
        episodes_dir: a directory of simulated episodes to reuse and fill, or None.

    Returns:
        A dict: ``unit`` (as a dict), ``point_ids`` of the group's points, ``sums``
        (points, ``QUANTITIES``, ``N_SUMS``), the simulation and estimator times, the
        process id and the wall-clock start and end.
    """
    began = time.time()
    with jax.enable_x64(True):
        plan = make_plan(spec)
        ctx = _context(spec)
        t0 = time.perf_counter()
        tgrid, truth, sig = load_episodes(spec, plan, unit, episodes_dir)
        t_sim = time.perf_counter() - t0
        t1 = time.perf_counter()
        n = unit.stop - unit.start
        P_ep = spec.chunk
        pad = lambda x: np.concatenate([x, np.repeat(x[:1], P_ep - n, axis=0)]) if n < P_ep else x  # noqa: E731
        sig_j = type(sig)(*(jnp.asarray(pad(np.asarray(x))) for x in sig))
        keys = jnp.asarray(pad(np.asarray(episode_keys(spec.seed, unit.start, unit.stop))))
        dt = float(np.median(np.diff(tgrid)))
        vp = ctx.cfg.params()
        settings = estimator_params(vp, dt)
        sensor_params = SensorParams.default(jnp.float64)
        sspec = SensorConfig(ahrs=False)   # the estimators here read no attitude (the EKFs: use_attitude=False)
        pwm = (float(ctx.cfg.pwm.pwm_min), float(ctx.cfg.pwm.pwm_max))
        quiet = _quiet_mask(truth["in_collision"], dt, spec.scoring)
        # the truth half of the scoring (events, windows, true impulses), once for every point
        windows = count_windows(truth, dt, early=spec.scoring["early"], late=spec.scoring["late"],
                                merge_gap=spec.scoring["merge_gap"])
        quiet_j = jnp.asarray(pad(quiet))
        n_quiet = 2.0 * quiet.sum(axis=1)
        ids = [i for i, g in enumerate(plan.point_group) if g == unit.group]
        sums = np.zeros((len(ids), len(QUANTITIES), N_SUMS))
        groups: dict[tuple, list[int]] = {}
        for j, i in enumerate(ids):
            groups.setdefault(static_key(plan.params[i]), []).append(j)
        B = spec.point_batch
        with_ekf = any(m.startswith("vel_rmse") for m in spec.metrics)
        with_drag = any(m in DRAG_METRICS for m in spec.metrics)
        imu_cache: dict = {}
        for skey, members in groups.items():
            wheel_form, pd_form, highpass, terms, _ = skey
            config = EstimatorConfig(ObserverConfig(pd_form=pd_form, wheel_form=wheel_form, highpass=highpass),
                                     DetectorConfig(terms=terms))
            # (a group whose points differ only in EKF parameters still needs a stacked axis)
            names = traced_names([plan.params[ids[j]] for j in members]) or ("_point",)
            for b0 in range(0, len(members), B):
                batch = members[b0:b0 + B]
                full = batch + [batch[0]] * (B - len(batch)) if len(members) > B else batch
                tp = tuple(jnp.asarray([float(plan.params[ids[j]].get(k, 0.0)) for j in full], jnp.float64)
                           for k in names)
                res = jax.device_get(POINT_BATCH.run(
                    keys, sig_j, jnp.asarray(dt), vp, sensor_params, settings, tp, quiet_j, config=config,
                    spec=sspec, names=names, pwm_range=pwm, with_imu=with_ekf, est_dtype=spec.estimator_dtype))
                on, ine, f_hat, mw_sq = res[:4]
                for q, j in enumerate(batch):
                    out = _Out(on[q, :n], ine[q, :n], f_hat[q, :n])
                    cnt = episode_counts(out, truth, dt, windows=windows)
                    cnt["mw_sq_sum"] = mw_sq[q, :n]
                    cnt["n_quiet"] = n_quiet
                    if with_ekf:
                        pp = plan.params[ids[j]]
                        skey_s = tuple(sorted((k, v) for k, v in pp.items() if k.startswith("sensors.")))
                        qi_ = q if res[5].shape[0] > 1 else 0
                        ve = velocity_errors(
                            pp, tgrid, truth, res[5][qi_], res[6][qi_], ine[q], res[4][q], n, imu_cache, skey_s,
                            mode=pad(np.asarray(sig.mode)),
                            drag_vehicle=ctx.cfg if with_drag and pp.get("ekf.estimator", "ins") == "ins" else None)
                        cnt["vel_sq_cio"], cnt["vel_sq_imu"], cnt["n_vel"] = ve[0], ve[1], ve[-1]
                        if len(ve) == 5:
                            cnt["vel_sq_cio_drag"], cnt["vel_sq_drag"] = ve[2], ve[3]
                    for qi, (_, num, den, _) in enumerate(QUANTITIES):
                        a = cnt.get(num, np.zeros(n))
                        d = cnt.get(den, np.zeros(n))
                        sums[j, qi] = (a.sum(), d.sum(), (a * a).sum(), (d * d).sum(), (a * d).sum(), n)
        t_est = time.perf_counter() - t1
    return {"unit": unit._asdict(), "point_ids": np.asarray(ids, np.int64), "sums": sums,
            "sim_s": t_sim, "estimators_s": t_est, "pid": os.getpid(), "began": began, "ended": time.time()}


class _Out(NamedTuple):
    onset: np.ndarray
    in_event: np.ndarray
    f_hat: np.ndarray


