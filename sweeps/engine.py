"""The sweep engine: points × seed chunks → work units → merged metrics.

Cheap by construction (docs/sweeps.md):

* **simulate once per (scenario, chunk)**: a work unit is (simulation group, chunk of
  episodes); it simulates its episodes once (or reads them from ``episodes_dir``)
  and evaluates *every* point of its group on them;
* **sensor-stage axes** (encoder bits, IMU noise) re-run the sensor model on the
  recorded true signals (``cio_jax.sim.simulate_truth``: no re-simulation);
* **traced axes** (sensor noise, encoder resolution, observer gains and time
  constants, detector weights and thresholds) are stacked and vmapped, ``point_batch``
  points per call of one compiled function;
* **static axes** (observer forms, high-pass, detector terms) form groups, one
  compile each; the last chunk is padded to the chunk size (no recompile).

Exact: episode i of every point is episode i of the stream ``spec.seed`` (scenario
sample and sensor-noise key depend on (seed, i) only: common random numbers across
points); a unit's result is a set of sums and counts per point, merged by summation
in unit order, so the table does not depend on the number of workers, the
scheduler, or interruptions (``--resume``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import os
import threading
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from cio_jax.sweeps.spec import METRICS, PARAMETERS, SweepSpec

# ratio quantities: metric -> (numerator, denominator, transform)
QUANTITIES = (
    ("recall", "n_hits", "n_truth", None),
    ("precision", "n_hits", "n_detected", None),
    ("false_alarms_per_min", "n_false_alarms", "minutes", None),
    ("onset_latency_s", "latency_sum", "n_hits", None),
    ("normal_angle_err_deg", "angle_sum", "n_angle", None),
    ("impulse_err_Ns", "impulse_err_sum", "n_impulse", None),
    ("force_dir_err_deg", "force_dir_sum", "n_force_dir", None),
    ("force_rmse_N", "force_sq_sum", "n_contact", "sqrt"),
    ("wheel_torque_noise_Nm", "mw_sq_sum", "n_quiet", "sqrt"),
    ("vel_rmse_cio_m_s", "vel_sq_cio", "n_vel", "sqrt"),
    ("vel_rmse_imu_m_s", "vel_sq_imu", "n_vel", "sqrt"),
)
TRUTH_FIELDS = ("in_collision", "contact_force", "contact_moment", "normal", "position", "quat", "velocity")
N_SUMS = 6   # sum n, sum d, sum n^2, sum d^2, sum n d, episodes
TRACES = {"estimators": 0}   # traces of the compiled point-batch function (tests)


# --------------------------------------------------------------------------- plan

class Unit(NamedTuple):
    id: str
    group: int      # simulation group
    chunk: int
    start: int      # episodes [start, stop)
    stop: int


@dataclasses.dataclass(frozen=True)
class Plan:
    points: list[dict[str, Any]]            # axis values per point (id = index)
    params: list[dict[str, Any]]            # fixed + axis values per point
    sim_groups: list[dict[str, Any]]        # scenario parameters per simulation group
    point_group: list[int]                  # simulation group of each point
    units: list[Unit]


def make_plan(spec: SweepSpec) -> Plan:
    points = spec.points()
    params = [{**spec.fixed, **p} for p in points]
    keys: dict[str, int] = {}
    sim_groups, point_group = [], []
    for p in params:
        scen = dict(spec.scenario)
        scen.update({k.split(".", 1)[1]: v for k, v in p.items() if k.startswith("scenario.")})
        k = repr(sorted(scen.items()))
        if k not in keys:
            keys[k] = len(sim_groups)
            sim_groups.append(scen)
        point_group.append(keys[k])
    n_chunks = math.ceil(spec.episodes / spec.chunk)
    units = [Unit(f"g{g}_c{c}", g, c, c * spec.chunk, min(spec.episodes, (c + 1) * spec.chunk))
             for g in range(len(sim_groups)) for c in range(n_chunks)]
    return Plan(points, params, sim_groups, point_group, units)


def static_key(p: dict[str, Any]) -> tuple:
    """The static (compile-time) choices of a point: one group, one compile each."""
    return (p.get("observer.wheel_form", "momentum"), p.get("observer.pd_form", "unit"),
            bool(p.get("observer.highpass", False)), tuple(p.get("detector.terms", ("force", "moment", "wheel"))),
            p.get("ekf.contact", "parallel"))


def traced_names(params: list[dict[str, Any]]) -> tuple[str, ...]:
    """Traced parameters of the sensor/observer/detector call (the EKF's are set per point)."""
    return tuple(sorted({k for p in params for k in p if PARAMETERS[k].traced and not k.startswith("ekf.")}))


_EKF_RUNNER = {}


#: the sweep's velocity estimator (``ekf.estimator``) and the INS's start (``ekf.start``) by default:
#: the truth at the first sample, because the sweep's episodes start in motion (the wall
#: family: 4 of 4 episodes without a still span, so the alignment can only level; CIO 0.266
#: m/s from that levelled start against 0.178 from the truth, docs/sweeps.md)
DEFAULT_VEL_ESTIMATOR = "ins"
DEFAULT_INS_START = "truth"


def _ekf_rmse(p: dict[str, Any], tgrid, truth, accel, gyro, in_event, normal_hat, n: int, imu_cache: dict,
              sensor_key, mode=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-episode sum |v^ - v|^2 (body frame) for CIO (events from the detector, the
    ``after`` rule of ``pipeline.events_from_truth``) and the same estimator on the IMU
    alone (cached per sensor/estimator parameters: it does not see the detector), and
    the sample counts.  ``ekf.estimator`` "ins" (default): the strapdown INS of
    ``cio evaluate`` (``_ins_rmse``); "ekf": robot_localization's 15 states with the
    ``ekf.contact`` update, from the truth at the first sample, no attitude input."""
    if p.get("ekf.estimator", DEFAULT_VEL_ESTIMATOR) == "ins":
        return _ins_rmse(p, tgrid, truth, accel, gyro, in_event, normal_hat, n, imu_cache, sensor_key, mode)
    import jax

    from cio_jax.ekf import EkfConfig, default_params, imu_only, make_inputs, run_batch
    from cio_jax.pipeline import events_from_truth, initial_state

    if "run" not in _EKF_RUNNER:
        _EKF_RUNNER["run"] = jax.jit(run_batch, static_argnums=0)
    run = _EKF_RUNNER["run"]
    E, T = in_event.shape
    kw = {k.split(".", 1)[1]: float(v) for k, v in p.items()
          if k.startswith("ekf.") and k not in ("ekf.contact", "ekf.estimator", "ekf.start")}
    params = default_params(**kw)
    cfg = EkfConfig(contact=p.get("ekf.contact", "parallel"), use_attitude=False)
    time_ = np.broadcast_to(np.asarray(tgrid)[None, :], (E, T))
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], E - n, axis=0)]) if n < E else x  # noqa: E731
    vel = pad(truth["velocity"])
    x0, P0 = initial_state(pad(truth["position"][:, 0]), pad(truth["quat"][:, 0]), vel[:, 0], gyro[:, 0],
                           accel[:, 0])

    def sq(out):
        e = np.asarray(out.x)[..., 6:9] - vel
        return np.sum(e * e, axis=(1, 2))[:n]

    coll, nrm = events_from_truth(in_event, normal_hat, "after")
    cio = sq(run(cfg, params, make_inputs(time_, gyro, accel, None, coll, nrm), x0, P0))
    key = ("ekf", sensor_key, tuple(sorted(kw.items())))
    if key not in imu_cache:
        imu_cache[key] = sq(run(imu_only(cfg), params, make_inputs(time_, gyro, accel), x0, P0))
    return cio, imu_cache[key], np.full(n, float(T))


def _ins_rmse(p, tgrid, truth, accel, gyro, in_event, normal_hat, n, imu_cache, sensor_key, mode):
    """``_ekf_rmse`` for the strapdown INS: the configuration of ``cio evaluate``'s
    default (1-D normal update with ``ekf.normal_std``, the ground constraint while
    ``mode`` = 1, no attitude aid), its noise from the point's IMU (the default
    ``SensorParams`` with the point's ``sensors.*`` densities and random walks), started
    from the truth at the first sample (``ekf.start`` "truth", the default: biases zero
    with their priors) or from the start-up alignment ("align": zero-velocity updates in
    a pre-mission rest, a levelled-only start where there is none)."""
    from types import SimpleNamespace

    import jax

    from cio_jax import ekf as ins
    from cio_jax.ekf import align
    from cio_jax.pipeline import events_from_truth
    from cio_jax.pipeline.evaluate_ins import truth_start
    from cio_jax.sensors.models import SensorParams

    if "ins" not in _EKF_RUNNER:
        _EKF_RUNNER["ins"] = jax.jit(ins.run_ins_batch, static_argnums=0)
    run = _EKF_RUNNER["ins"]
    E, T = in_event.shape
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], E - n, axis=0)]) if n < E else x  # noqa: E731
    sp = SensorParams.default()
    imu_kw = {k: float(v) for k, v in sensor_key if k.split(".", 1)[1] in
              ("accel_density", "gyro_density", "accel_bias_rw", "gyro_bias_rw")}
    sp = sp._replace(**{k.split(".", 1)[1]: v for k, v in imu_kw.items()})
    kw = {} if "ekf.normal_std" not in p else {"normal_std": float(p["ekf.normal_std"])}
    params = ins.default_ins_params(np.float64, sp, **kw)
    start = p.get("ekf.start", DEFAULT_INS_START)
    time_ = np.broadcast_to(np.asarray(tgrid)[None, :], (E, T))
    vel = pad(truth["velocity"])
    if start == "align":
        al = align(time_, np.asarray(accel), np.asarray(gyro), accel_density=float(sp.accel_density),
                   gyro_density=float(sp.gyro_density))
        x0, P0, zupt = al.x0, al.P0, al.rest
    else:
        tr = SimpleNamespace(**{k: pad(truth[k]) for k in ("position", "velocity", "quat")})
        x0, P0 = truth_start(SimpleNamespace(truth=tr))
        zupt = np.zeros((E, T), bool)
    rolling = np.zeros((E, T), bool) if mode is None else np.asarray(mode) == 1
    cfg = ins.InsConfig(contact="normal", ground=True, zupt=True)
    coll, nrm = events_from_truth(in_event, normal_hat, "after")
    inputs = ins.make_ins_inputs(time_, gyro, accel, collision=coll, normal=nrm, rolling=rolling, zupt=zupt,
                                 dtype=np.float64)

    def sq(out):
        e = np.asarray(out.v_body) - vel
        return np.sum(e * e, axis=(1, 2))[:n]

    cio = sq(run(cfg, params, inputs, x0, P0))
    key = ("ins", start, sensor_key, tuple(sorted(kw.items())))
    if key not in imu_cache:
        imu_cache[key] = sq(run(ins.ins_imu_only(cfg), params, inputs, x0, P0))
    return cio, imu_cache[key], np.full(n, float(T))


# ------------------------------------------------------------------ the unit

class _Context:
    """Per-process state of a sweep: vehicle, scenarios, backends (model pools)."""

    def __init__(self, spec: SweepSpec):
        from cio_jax import model
        from cio_jax.sim.scenarios import scenario_from_dict

        self.spec = spec
        self.cfg = model.default() if spec.vehicle in (None, "default", "rollocopter") else model.load(spec.vehicle)
        self.scenarios = {}
        self.backends = {}
        self._scen_from = scenario_from_dict

    def scenario(self, scen: dict):
        k = repr(sorted(scen.items()))
        if k not in self.scenarios:
            self.scenarios[k] = self._scen_from({a: (list(b) if isinstance(b, tuple) else b) for a, b in scen.items()})
        return self.scenarios[k]

    def backend(self, scen: dict):
        from cio_jax.sim import SimSettings, make_backend

        k = repr(sorted(scen.items()))
        if k not in self.backends:
            self.backends[k] = make_backend(self.spec.backend, self.cfg, self.scenario(scen), SimSettings(),
                                            self.spec.chunk)
            nt = os.environ.get("CIO_SWEEP_SIM_THREADS")
            if nt and hasattr(self.backends[k], "nthread"):
                import mujoco

                be = self.backends[k]
                be.nthread = int(nt)
                be._datas = [mujoco.MjData(be.model) for _ in range(be.nthread)]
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
    (written there after simulating when given)."""
    from cio_jax.sim import TrueSignals, simulate_truth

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
        from cio_jax.sweeps.store import atomic_savez

        os.makedirs(episodes_dir, exist_ok=True)
        atomic_savez(path, time=t, **{f"truth_{k}": v for k, v in truth.items()},
                     **{f"sig_{f}": np.asarray(getattr(sig, f)) for f in TrueSignals._fields})
    return t, truth, sig


@functools.partial(jax.jit, static_argnames=("config", "spec", "names", "pwm_range", "with_imu", "est_dtype"))
def _point_batch(keys, sig, dt, vehicle, sensor_params, settings, tp, quiet, *, config, spec, names, pwm_range,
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
    normal estimate and the IMU readings (the IMU with a leading axis of 1 when shared)."""
    import jax
    import jax.numpy as jnp

    from cio_jax.observers import EstimatorInputs
    from cio_jax.pipeline import run_estimators
    from cio_jax.sim import episode_encoder_counts, episode_sensors

    TRACES["estimators"] += 1  # trace time only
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


def _quiet_mask(c: np.ndarray, dt: float, scoring: dict) -> np.ndarray:
    """Samples far from any contact (for the wheel-torque noise): not within ``early``
    before a contact, nor ``quiet_after`` after one, nor in the first ``quiet_after`` s."""
    from cio_jax.detection import merge_gaps  # the score's rule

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
    """Compute one work unit: sums (n_points_in_group, n_quantities, N_SUMS) per point."""
    import jax
    import jax.numpy as jnp

    from cio_jax.detection import DetectorConfig, count_windows, episode_counts
    from cio_jax.observers import ObserverConfig
    from cio_jax.pipeline import EstimatorConfig, default_settings
    from cio_jax.sensors.models import SensorParams, SensorSpec
    from cio_jax.sim import episode_keys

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
        settings = default_settings(vp, dt)
        sensor_params = SensorParams.default(jnp.float64)
        sspec = SensorSpec(ahrs=False)   # the estimators here read no attitude (the EKFs: use_attitude=False)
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
                res = jax.device_get(_point_batch(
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
                        cnt["vel_sq_cio"], cnt["vel_sq_imu"], cnt["n_vel"] = _ekf_rmse(
                            pp, tgrid, truth, res[5][qi_], res[6][qi_], ine[q], res[4][q], n, imu_cache, skey_s,
                            mode=pad(np.asarray(sig.mode)))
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


# ------------------------------------------------------------------ merge

def merge(plan: Plan, results: list[dict[str, Any]]) -> np.ndarray:
    """Sum unit results in unit order (deterministic whatever order they finished in)."""
    total = np.zeros((len(plan.points), len(QUANTITIES), N_SUMS))
    order = {u.id: k for k, u in enumerate(plan.units)}
    for r in sorted(results, key=lambda r: order[r["unit"]["id"]]):
        total[r["point_ids"]] += r["sums"]
    return total


def ratio_stats(s: np.ndarray) -> tuple[float | None, float | None]:
    """Ratio estimator R = sum n / sum d over episodes and its Monte-Carlo standard
    error (delta method, episodes as the independent units):
    SE^2 = sum (n_i - R d_i)^2 / (m (m - 1) dbar^2)."""
    sn, sd, snn, sdd, snd, m = s
    if sd <= 0 or m < 1:
        return None, None
    R = sn / sd
    if m < 2:
        return float(R), None
    ss = max(snn - 2 * R * snd + R * R * sdd, 0.0)
    dbar = sd / m
    return float(R), float(math.sqrt(ss / (m * (m - 1))) / dbar)


def theory_noise(spec: SweepSpec, p: dict[str, Any], cfg, dt: float) -> float | None:
    """Quantisation-theory sigma of the wheel-torque estimate for a point."""
    import jax

    import cio_jax.quantization as Q

    bits = p.get("sensors.encoder_bits", 12)
    tau = p.get("observer.tau_pd", 0.1)
    form = p.get("observer.wheel_form", "momentum")
    K = p.get("observer.k_wheel", float(cfg.wheel_torque_gain))
    with jax.enable_x64(True):
        v = Q.torque_noise_std(float(bits), float(tau), float(dt), float(cfg.wheel_spin_inertia), form,
                               float(K) if form == "momentum" else None, "exact", p.get("observer.pd_form", "unit"))
    v = float(v)
    return v if math.isfinite(v) else None


def finalize(spec: SweepSpec, plan: Plan, total: np.ndarray, dt: float) -> list[dict[str, Any]]:
    """One row per point: point id, the axis values, each metric and its standard error."""
    ctx_cfg = _context(spec).cfg
    rows = []
    for i, p in enumerate(plan.points):
        row: dict[str, Any] = {"point": i, **{k: (",".join(v) if isinstance(v, tuple) else v) for k, v in p.items()},
                               "episodes": int(total[i, 0, 5])}
        vals = {}
        for qi, (name, _, _, tf) in enumerate(QUANTITIES):
            R, se = ratio_stats(total[i, qi])
            if tf == "sqrt" and R is not None:
                r = math.sqrt(R)
                se = None if se is None or r == 0 else se / (2 * r)
                R = r
            vals[name] = (R, se)
        th = theory_noise(spec, plan.params[i], ctx_cfg, dt)
        vals["wheel_torque_noise_theory_Nm"] = (th, None)
        w, wse = vals["wheel_torque_noise_Nm"]
        vals["wheel_torque_noise_over_theory"] = ((w / th, None if wse is None else wse / th)
                                                  if (w is not None and th) else (None, None))
        for m in spec.metrics:
            row[m], row[f"{m}_se"] = vals[m]
        rows.append(row)
    return rows


def metric_columns(spec: SweepSpec) -> list[str]:
    return [c for m in spec.metrics for c in (m, f"{m}_se")]


# ------------------------------------------------------------------ the run

def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_results(root, spec: SweepSpec, plan: Plan, rows: list[dict[str, Any]]) -> tuple[str, str]:
    """results.csv (tidy: one row per point) and results.json, atomically."""
    import csv
    import io
    import json
    from pathlib import Path

    from cio_jax.jsonio import to_json
    from cio_jax.sweeps.store import atomic_write_text

    root = Path(root)
    cols = ["point", *[a.name for a in spec.axes], "episodes", *metric_columns(spec)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_value(r.get(c)) for c in cols])
    atomic_write_text(root / "results.csv", buf.getvalue())
    doc = {"name": spec.name, "description": spec.description, "spec_digest": spec.digest(),
           "spec": spec.to_dict(), "metrics": {m: {"unit": METRICS[m][0], "meaning": METRICS[m][1]}
                                               for m in spec.metrics},
           "points": [{"point": r["point"], "params": plan.params[r["point"]], "episodes": r["episodes"],
                       "metrics": {m: {"value": r[m], "se": r[f"{m}_se"]} for m in spec.metrics}} for r in rows]}
    atomic_write_text(root / "results.json", to_json(doc, indent=1) + "\n")
    return str(root / "results.csv"), str(root / "results.json")


def run_sweep(spec: SweepSpec, out, *, resume: bool = False, workers: int = 1, scheduler=None,
              episodes_dir=None, progress=None) -> dict[str, Any]:
    """Run (or resume) a sweep into ``out``; returns a summary with the table rows.

    ``workers``: 1 runs the units in this process, N > 1 in N local worker processes;
    ``scheduler``: a Dask scheduler address or client (then ``workers`` is ignored).
    ``progress(done, total, elapsed_s, eta_s)`` is called after every unit."""
    import json
    from pathlib import Path

    from cio_jax.sweeps import executors
    from cio_jax.sweeps.store import Store, atomic_write_text

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise executors.ExecutorError(f"--workers: expected an integer >= 1, got {workers!r}")
    plan = make_plan(spec)
    store = Store(out, spec, plan.units, resume=resume)
    results, todo = [], []
    for u in plan.units:
        r = store.load(u.id) if resume else None
        if r is None:
            todo.append(u)
        else:
            results.append(r)
    total_units = len(plan.units)
    t0, start = time.perf_counter(), time.time()
    if scheduler is not None:
        it = executors.run_dask(spec, todo, scheduler, episodes_dir)
        how = f"dask {scheduler if isinstance(scheduler, str) else type(scheduler).__name__}"
    elif workers > 1 and len(todo) > 1:
        it = executors.run_processes(spec, todo, workers, episodes_dir)
        how = f"{workers} local worker processes"
    else:
        it = executors.run_inline(spec, todo, episodes_dir)
        how = "in process"
    ran = 0
    if progress is not None:
        progress(len(results), total_units, 0.0, None)
    for r in it:
        store.save(r)
        results.append(r)
        ran += 1
        el = time.perf_counter() - t0
        if progress is not None:
            progress(len(results), total_units, el, el / ran * (len(todo) - ran))
    wall = time.perf_counter() - t0
    total = merge(plan, results)
    from cio_jax.sim import SimSettings

    rows = finalize(spec, plan, total, SimSettings().sample_time)
    csv_path, json_path = write_results(store.root, spec, plan, rows)
    timing = {"wall_s": wall, "executor": how, "units_total": total_units, "units_run": ran,
              "units_resumed": total_units - len(todo),
              "sim_s": float(sum(r["sim_s"] for r in results if r["unit"]["id"] in {u.id for u in todo})),
              "estimators_s": float(sum(r["estimators_s"] for r in results
                                        if r["unit"]["id"] in {u.id for u in todo})),
              "worker_pids": sorted({int(r["pid"]) for r in results if r.get("pid") is not None}),
              # this run's units in the order they finished: when each began and ended
              # (seconds from the sweep's start, wall clock of the machine that ran it)
              "units": [{"id": r["unit"]["id"], "pid": r.get("pid"), "sim_s": r["sim_s"],
                         "estimators_s": r["estimators_s"],
                         "began_s": None if r.get("began") is None else r["began"] - start,
                         "ended_s": None if r.get("ended") is None else r["ended"] - start}
                        for r in results[len(results) - ran:]]}
    atomic_write_text(Path(store.root) / "timing.json", json.dumps(timing, indent=1) + "\n")
    return {"name": spec.name, "out": str(store.root), "csv": csv_path, "json": json_path, "points": len(rows),
            "episodes_per_point": spec.episodes, "rows": rows, "timing": timing}


__all__ = ["METRICS", "Plan", "QUANTITIES", "TRACES", "Unit", "finalize", "load_episodes", "make_plan", "merge",
           "metric_columns", "ratio_stats", "run_sweep", "run_unit", "static_key", "theory_noise", "write_results"]
