"""The estimator stack online: native MuJoCo physics, the sensor models, observers
(5a–5c) + detector (8), the CIO EKF, the reactive planner and the flight controller
in one closed loop at the sensor rate, batched over episodes.

Per control step k (T_s = ``substeps`` × physics step, 10 ms by default):

1. physics: ``mujoco.rollout`` runs every episode's ``substeps`` steps with the
   rotor thrusts chosen at step k − 1 (C threads, the whole batch at once);
2. sample k (the state before the last substep, as ``sim.native``): the sensor
   models turn the true accelerometer / gyro / wheel angles / rotor speeds into
   readings — IMU white noise + bias random walk + saturation, quantised encoder
   counts, rotor-speed noise, an AHRS attitude — with the same noise model as
   ``sensors.apply_sensors`` (the noise sequences are drawn up front by it, same key
   layout, and stay on the device).  ``LoopConfig.sim.sensors``: the integrating IMU
   (``interval_mean_imu`` from the previous and current sample's truth: causal) by
   default, or point sampling; the white-noise AHRS by default, or the Mahony AHRS
   stepped online (``sensors.mahony_step``) — ``LOOP_SENSORS``;
3. the estimators, *the same step functions as offline*: ``pipeline.detect.
   make_estimator`` (observers + detector) and the filter (``LoopConfig.filter``): the
   strapdown INS ``ekf.make_ins`` (default; aligned by ``ekf.align`` over a pre-mission
   rest of ``REST_S`` before take-off, the rest's samples then run through
   ``ekf.run_ins``: ``ClosedLoop._take_off``; the AHRS aid of ``ins_for``), or
   ``ekf.make_ekf`` (``filter="ekf"``, the loop's filter before the INS).  The EKF gets the
   collision pseudo-measurement at k when the detector was in an event at k − 1,
   with that sample's normal (``pipeline.evaluate.events_from_truth(..., "after")``,
   the offline rule).  Its initial state is ``pipeline.evaluate.initial_state`` of
   sample 0 — exactly what ``evaluate_log`` does offline (tested step by step).  By
   default it has accelerometer and gyro bias states (``EkfConfig(bias=True)``) whose
   prior and random walk are the IMU's specification (``loop_params``,
   ``loop_initial_state``): they halve the rise of the velocity error over a maze run
   (docs/navigation.md);
4. the planner (``navigation.planner``) on the estimates and detector onsets
   (normals rotated to the world by the *estimated* attitude), then the flight
   controller (``sim.controller.command``) tracking its reference with the
   *estimated* velocity and attitude and the measured gyro; motor lag; thrusts.

Rolling (``LoopConfig.planner.mode == "rolling"``): the controller's rolling mode, the
observers' mode 1, and (with ``EkfConfig(wheel=True, ground=True)``, as ``navigate``
sets for CIO) the wheel odometry from the encoders — none within ``WHEEL_GUARD_S``
after a detector event — and the rolling ground constraint; floor contact is not a
collision.

Estimators: ``truth`` (the true state and true contacts: the upper bound), ``cio``
(CIO EKF with detector events), ``imu`` (the same EKF without contact updates; the
planner still reacts to detected collisions) and ``frozen`` (the initial state held
forever: shows the loop really uses the estimate).

One jitted function per control step for the whole batch; the Python loop runs
over time steps only (as ``sim.native``), because native MuJoCo's physics runs
between them.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import rollout

from cio_jax.ekf import InsConfig, InsInputs, run_ins
from cio_jax.errors import ConfigError
from cio_jax.geometry import quat_to_rot
from cio_jax.io import FlightLog, Truth
from cio_jax.navigation.loop_config import (
    LoopConfig, LoopParams, ins_truth_start, loop_alignment, aid_mask, loop_initial_state, loop_params,
)
from cio_jax.navigation.loop_step import Raw, Record, draw_noise, episode_truth, make_loop, read_sensors
from cio_jax.navigation.planner import PlannerParams, planner_params
from cio_jax.sim import MujocoPool
from cio_jax.sim import SENSOR_DIM


_CACHE: dict = {}
_REST_CACHE: dict = {}


def _rest_runner(ins_config: InsConfig):
    """``ekf.run_ins`` vmapped over episodes and jitted (one per INS config)."""
    if ins_config not in _REST_CACHE:
        _REST_CACHE[ins_config] = jax.jit(jax.vmap(functools.partial(run_ins, ins_config), in_axes=(None, 0, 0, 0)))
    return _REST_CACHE[ins_config]


def _compiled(config: LoopConfig, cfg):
    """The jitted, vmapped (init, step) for a static config and vehicle, built once
    per process (a new ClosedLoop of the same config reuses the compiled code)."""
    key = (config, cfg.to_toml())
    if key not in _CACHE:
        init, step = make_loop(config, cfg)
        _CACHE[key] = (jax.jit(jax.vmap(init, in_axes=(0, 0, None, 0, 0, 0, 0, 0, 0))),
                       jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None, 0, None, None, None))))
    return _CACHE[key]


@dataclasses.dataclass
class LoopResult:
    """Numpy records (E, T, ...) of a closed-loop run, plus what scoring needs."""

    time: np.ndarray          # (T,)
    records: Record           # fields (E, T, ...)
    n_steps_run: int
    layouts: list
    estimator: str
    sample_time: float
    k_start: int = 0          # take-off: the samples before it are the pre-mission rest
    filter: str = "ekf"
    alignment: dict | None = None  # the INS's start (aligned: at_rest, rest_s, message per episode)


class ClosedLoop:
    """Batched closed-loop runner on native MuJoCo for one scenario family.

    Args:
        cfg: the vehicle.
        scenario: the scenario (a maze family).
        config: the loop's static configuration.
        nthread: MuJoCo threads (default: the CPUs, at most 8).
    """

    def __init__(self, cfg, scenario, config: LoopConfig = LoopConfig(), nthread: int | None = None):
        self.cfg, self.scenario, self.config = cfg, scenario, config
        self.pool = MujocoPool(cfg, scenario.template(), config.sim.timestep, nthread)
        self.template, self.model, self.nthread = self.pool.template, self.pool.model, self.pool.nthread
        self._init, self._step = _compiled(config, cfg)

    def _physics(self, models, state, ctrl, st_out, sd_out):
        rollout.rollout(models, self.pool.datas, state, ctrl, nstep=self.config.sim.substeps, state=st_out,
                        sensordata=sd_out, skip_checks=True, persistent_pool=True)

    def run(self, batch, layouts, time_limit: float, *, seed: int = 0, lp: LoopParams | None = None,
            pp: PlannerParams | None = None, progress=None, stop_when=None) -> LoopResult:
        """Run ``len(batch)`` episodes for ``time_limit`` seconds after take-off (the
        pre-mission rest, ``config.rest``, comes before), or until ``stop_when(record, k)``
        — called with every step's ``Record`` (numpy, (E, ...)) — returns True (every
        episode over)."""
        cfg, config = self.cfg, self.config
        E = len(batch)
        S = config.sim.substeps
        Ts = config.sim.sample_time
        if int(round(time_limit / Ts)) < 2:
            raise ConfigError(f"expected at least {2 * Ts} s, got {time_limit}", field="time_limit")
        K_rest = config.rest_samples
        T = K_rest + int(round(time_limit / Ts))
        lp = lp if lp is not None else loop_params(cfg, config)
        dtype = jnp.asarray(lp.vehicle.total_mass).dtype
        models = self.pool.episode_models(batch)
        state = self.pool.initial_state(batch)
        hover = float(np.sqrt(cfg.total_mass * 9.81 / (cfg.c_t * cfg.n_rotors)))
        ctrl = np.full((E, S, cfg.n_rotors), cfg.c_t * hover**2)
        rotor = np.full((E, cfg.n_rotors), hover)
        st_out = np.zeros((E, S, self.pool.nstate))
        sd_out = np.zeros((E, S, SENSOR_DIM))
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
        # the noise sequences stay on the device; the step indexes them by k
        noise = draw_noise(key, config.sim.sensors, lp.sensors, Ts, E, T, cfg.n_rotors, np.dtype(dtype).name)

        def sample(k):
            self._physics(models, state, ctrl, st_out, sd_out)
            before = st_out[:, -2] if S > 1 else state
            sens = sd_out[:, -1]
            raw = Raw(jnp.asarray(before[:, self.pool.qpos], dtype), jnp.asarray(before[:, self.pool.qvel], dtype),
                      jnp.asarray(sens, dtype), jnp.asarray(rotor, dtype))
            state[:] = st_out[:, -1]
            return raw

        nk = lambda k: jax.tree_util.tree_map(lambda a: a[:, k], noise)  # noqa: E731
        if pp is None:
            pp = planner_params()
        goal = np.stack([lay.goal_dir for lay in layouts])
        pp_b = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (E,) + jnp.shape(a)), pp)
        pp_b = pp_b._replace(goal_dir=jnp.asarray(goal, dtype))
        forward = jnp.asarray(np.stack([lay.heading for lay in layouts]), dtype)
        yaw = jnp.asarray(batch.init_yaw, dtype)
        side = jnp.asarray(np.where(np.random.default_rng([seed, 3]).random(E) < 0.5, -1.0, 1.0), dtype)

        raw = sample(0)
        rd0, tr0 = _first(raw, nk(0), lp.sensors, config.sim.sensors.counts_per_rev)
        use_ins = config.filter == "ins"
        if not use_ins:
            x0, P0 = loop_initial_state(config, lp.sensors, np.asarray(tr0[0]), np.asarray(tr0[2]),
                                        np.asarray(tr0[5]), np.asarray(rd0.gyro), np.asarray(rd0.accel), dtype=dtype)
        elif config.start == "truth" and K_rest == 0:
            x0, P0 = ins_truth_start(lp.sensors, np.asarray(tr0[0]), np.asarray(tr0[2]), np.asarray(tr0[1]), dtype)
        else:   # a placeholder until take-off (held through the rest, replaced by the alignment)
            x0 = jnp.asarray(np.tile(np.r_[np.zeros(6), 1.0, np.zeros(9)], (E, 1)), dtype)
            P0 = jnp.asarray(np.broadcast_to(np.eye(15), (E, 15, 15)), dtype)
        carry = self._init(raw, nk(0), lp, pp_b, forward, yaw, side, x0, P0)
        recs = []
        t_axis = (np.arange(T) + 1) * Ts - config.sim.timestep
        aid_on = jnp.asarray(aid_mask(t_axis, config.aid_rate))
        k_run = T
        alignment = None
        check_every = max(1, int(round(1.0 / Ts)))
        for k in range(T):
            carry, c, rec = self._step(carry, raw, noise, lp, pp_b, jnp.asarray(t_axis[k], dtype),
                                       jnp.asarray(k, jnp.int32), aid_on)
            ctrl = np.asarray(c, np.float64)
            rotor = np.asarray(carry.rotor, np.float64)
            recs.append(jax.tree_util.tree_map(np.asarray, rec))
            if use_ins and K_rest and k + 1 == K_rest:
                # take-off: the INS's start from the rest's samples, then the rest through run_ins
                carry, alignment = self._take_off(carry, recs, t_axis[:K_rest], lp, np.asarray(tr0[0]),
                                                  np.asarray(tr0[2]), np.asarray(tr0[1]), dtype)
            if progress is not None and (k + 1) % check_every == 0:
                progress(k + 1, T)
            if stop_when is not None and stop_when(recs[-1], k + 1):
                k_run = k + 1
                break
            if k + 1 < T:
                raw = sample(k + 1)
        records = _stack(recs)
        return LoopResult(t_axis[:k_run], records, k_run, layouts, config.estimator, Ts, k_start=K_rest,
                          filter=config.filter, alignment=alignment)

    def _take_off(self, carry, recs, t_rest, lp, p0, q0, v0, dtype):
        """End of the pre-mission rest (K samples): the INS's start (``loop_alignment``, or
        with ``start="truth"`` the truth at sample 0), its zero-velocity updates over the
        aligned rest, and the rest's logged samples through ``ekf.run_ins`` (vmapped): the
        state at sample K − 1 goes into the carry; the rest's records get the estimates."""
        config = self.config
        K = len(t_rest)
        fi = jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *[r.ins_in for r in recs[:K]])
        E = fi.gyro.shape[0]
        if config.start == "truth":
            x0, P0 = ins_truth_start(lp.sensors, p0, q0, v0, dtype)
            zupt = np.zeros((E, K), bool)
            info = {"start": "truth"}
        else:
            att = np.stack([r.reading.attitude for r in recs[:K]], axis=1)
            al = loop_alignment(np.broadcast_to(t_rest, (E, K)), fi.accel, fi.gyro, att, p0, lp.sensors)
            x0, P0, zupt = jnp.asarray(al.x0, dtype), jnp.asarray(al.P0, dtype), al.rest
            info = {"start": "align", "at_rest": [bool(b) for b in al.at_rest],
                    "rest_s": [float(max(0, b - a) * config.sim.sample_time) for a, b in zip(al.rest_start, al.rest_end)],
                    "message": al.message}
        inputs = InsInputs(*(None if a is None else jnp.asarray(a) for a in fi._replace(zupt=zupt)))
        final, out = _rest_runner(config.ins_used)(lp.ins, inputs, x0, P0)
        xs = np.asarray(out.x)
        for j in range(K):
            recs[j] = recs[j]._replace(x_ekf=xs[:, j], ins_in=recs[j].ins_in._replace(zupt=np.asarray(zupt[:, j])))
        return carry._replace(ekf=final), info


@functools.partial(jax.jit, static_argnames=("cpr",))
def _first(raw, noise, sp, cpr):
    return jax.vmap(read_sensors, in_axes=(0, 0, None, None))(raw, noise, sp, cpr), jax.vmap(episode_truth)(raw)
    # (the initial state needs only position, attitude and velocity: the same flying or rolling)


def to_flightlog(res: LoopResult, cfg, config: LoopConfig = LoopConfig()):
    """The readings the loop's estimators saw, with the truth, as a FlightLog: save
    it with ``cio_jax.io.write_log`` and re-run any offline tool on it (``cio
    evaluate``, ``cio detect``).

    Args:
        res: the loop's result.
        cfg: the vehicle.
        config: the loop's configuration (mode, sensors).

    Returns:
        The ``FlightLog`` (readings, truth, vehicle, generator record).
    """
    r = res.records
    E, T = r.position.shape[:2]
    R = np.asarray(quat_to_rot(jnp.asarray(r.quat_true)))
    body = lambda v: np.einsum("etji,etj->eti", R, v)  # noqa: E731
    truth = Truth(position=r.position, velocity=body(r.vel_true), quat=r.quat_true,
                  in_collision=r.in_collision.astype(bool), normal=body(r.normal_true))
    rd = r.reading
    return FlightLog(time=np.broadcast_to(res.time, (E, T)).copy(), accel=np.asarray(rd.accel, float),
                     gyro=np.asarray(rd.gyro, float),
                     mode=np.full((E, T), 1 if config.planner.mode == "rolling" else 0, np.int8),
                     attitude=np.asarray(rd.attitude, float) if config.sim.sensors.ahrs else None,
                     encoder_counts=np.asarray(rd.counts).astype(np.int64),
                     counts_per_rev=config.sim.sensors.counts_per_rev,
                     rotor_speed=np.asarray(rd.rotor_speed, float), truth=truth, vehicle_toml=cfg.to_toml(),
                     generator_json=json.dumps({"generator": "cio_jax.navigation", "estimator": res.estimator,
                                                 "filter": res.filter, "rest_samples": res.k_start,
                                                 # the loop's physics has no aerodynamic drag
                                                 "settings": {"drag": False}}),
                     source="sim")


def _stack(recs):
    return jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *recs)
