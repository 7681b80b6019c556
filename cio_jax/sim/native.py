"""Native MuJoCo backend: ``mujoco.rollout`` (multithreaded C) in chunks of
``substeps`` physics steps, with the JAX controller vectorised over the batch
between chunks.

The per-episode obstacle poses and contact properties are written into a pool of
model copies made once per run (``rollout`` accepts one model per episode when the
models share a size signature), so nothing is recompiled or re-parsed per episode.
"""

from __future__ import annotations

import copy
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from cio_jax.geometry import hover_speed
from cio_jax.model import WHEEL_NAMES, ContactProps, load_model
from cio_jax.sim import controller as ctl
from cio_jax.sim.aero import control_with_wrench, drag_enabled
from cio_jax.sim.core import (SENSOR_DIM, CountedJit, CtrlState, Recording, SimConfig, aligned_zeros,
                              batched_control_step)
from cio_jax.sim.mission import EpisodeMission, init_state


def _control_batch(p, gains, dt, em, cs, t, qpos, qvel, sens, wind=None, *, kind: int, substeps: int):
    """The controller over a batch, jitted once per (mission kind, substeps, batch size,
    dtype, drag or not) for the whole process: vehicle parameters, gains, time step and
    wind are traced, so a new backend (vehicle, scenario, seed) reuses the compiled
    function.  ``wind`` None: no drag (the outputs of before drag was modelled)."""
    return batched_control_step(p, gains, kind, substeps, dt)(em, cs, t, qpos, qvel, sens, wind)


#: the compiled batched controller (``control_batch.traces``: how often it was traced)
control_batch = CountedJit(_control_batch, static_argnames=("kind", "substeps"))


def obstacle_geom_ids(m: mujoco.MjModel, template) -> np.ndarray:
    return np.array([m.geom(o.name).id for o in template], dtype=np.int64)


def obstacle_body_ids(m: mujoco.MjModel, template) -> np.ndarray:
    """Body ids of the movable obstacles (-1 for the floor, which is a world geom)."""
    return np.array([m.body(f"{o.name}_body").id if o.kind != "floor" else -1 for o in template], dtype=np.int64)


def tyre_geom_ids(m: mujoco.MjModel) -> np.ndarray:
    return np.array([i for i in range(m.ngeom) if m.geom(i).name.startswith(tuple(f"{w}_tyre" for w in WHEEL_NAMES))])


def apply_episode(m: mujoco.MjModel, batch, i: int, obs_ids, body_ids, tyre_ids) -> None:
    """Write episode i's obstacle poses and contact properties into model m.
    (The floor, template index 0, stays where it is.)

    Args:
        m: the model to write into.
        batch: the ``EpisodeBatch``.
        i: the episode.
        obs_ids, body_ids, tyre_ids: the model's obstacle geoms, obstacle bodies, tyre geoms.
    """
    mov = body_ids >= 0
    m.body_pos[body_ids[mov]] = batch.obstacle_pos[i][mov]
    m.body_quat[body_ids[mov]] = batch.obstacle_quat[i][mov]
    ids = np.concatenate([obs_ids, tyre_ids])
    m.geom_friction[ids, 0] = batch.friction[i]
    m.geom_solref[ids, 0] = batch.timeconst[i]
    m.geom_solref[ids, 1] = batch.dampratio[i]


def initial_qpos(m: mujoco.MjModel, batch) -> np.ndarray:
    """The episodes' start configurations.

    Args:
        m: the model.
        batch: the ``EpisodeBatch``.

    Returns:
        (E, nq) start positions (pose, yaw, wheel angles).
    """
    n = len(batch)
    qpos = np.zeros((n, m.nq))
    qpos[:, :3] = batch.init_pos
    qpos[:, 3] = np.cos(batch.init_yaw / 2)
    qpos[:, 6] = np.sin(batch.init_yaw / 2)
    qpos[:, 7:9] = batch.init_wheel
    return qpos


class MujocoPool:
    """A scenario's MuJoCo model and what ``mujoco.rollout`` needs to run batches of it:
    the per-episode model copies (made once, reused), one ``MjData`` per thread, the
    obstacle and tyre ids that episodes rewrite, and the full-physics state layout.
    Shared by the simulator's native backend and the navigation loop.

    Args:
        cfg: the vehicle (``VehicleConfig``).
        template: the scenario's obstacle template (``Scenario.template()``).
        timestep: the physics time step [s].
        nthread: MuJoCo threads (default: the CPUs, at most 8).

    Raises:
        RuntimeError: the model's sensor layout is not the simulator's (``SENSOR_DIM``).
    """

    def __init__(self, cfg, template, timestep: float, nthread: int | None = None):
        self.template = template
        self.model = load_model(cfg, template, ContactProps(), timestep)
        if self.model.nsensordata != SENSOR_DIM:
            raise RuntimeError(f"sensor layout: expected {SENSOR_DIM} values, model has {self.model.nsensordata}")
        self.nthread = nthread or max(1, min(os.cpu_count() or 1, 8))
        self.obs_ids = obstacle_geom_ids(self.model, template)
        self.body_ids = obstacle_body_ids(self.model, template)
        self.tyre_ids = tyre_geom_ids(self.model)
        self.datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self.state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.state_spec)
        nq, nv = self.model.nq, self.model.nv
        self.qpos = slice(1, 1 + nq)            # of a full-physics state vector
        self.qvel = slice(1 + nq, 1 + nq + nv)
        self._copies: list[mujoco.MjModel] = []

    def episode_models(self, batch) -> list[mujoco.MjModel]:
        """One model per episode of ``batch`` with its obstacle poses and contact properties.

        Args:
            batch: an ``EpisodeBatch``.

        Returns:
            ``len(batch)`` models (the pool's copies, rewritten).
        """
        n = len(batch)
        while len(self._copies) < n:
            self._copies.append(copy.copy(self.model))
        models = self._copies[:n]
        for i in range(n):
            apply_episode(models[i], batch, i, self.obs_ids, self.body_ids, self.tyre_ids)
        return models

    def initial_state(self, batch) -> np.ndarray:
        """The full-physics states (E, nstate) at rest at each episode's start pose.

        Args:
            batch: an ``EpisodeBatch``.

        Returns:
            The states, one row per episode.
        """
        m = self.model
        d = mujoco.MjData(m)
        qpos = initial_qpos(m, batch)
        out = np.zeros((len(batch), self.nstate))
        for i in range(len(batch)):
            d.qpos[:] = qpos[i]
            d.qvel[:] = 0.0
            d.time = 0.0
            mujoco.mj_getState(m, d, out[i], self.state_spec)
        return out


class NativeBackend:
    """Simulate batches of episodes with native MuJoCo.

    Args:
        cfg: the vehicle.
        scenario: the scenario.
        settings: physics step, substeps and sensors.
        chunk: the batch size the controller is compiled for.
        nthread: MuJoCo threads (default: the CPUs, at most 8).
        gains: the flight controller's gains (default ``ControllerGains.default()``).
    """

    name = "native"

    def __init__(self, cfg, scenario, settings: SimConfig = SimConfig(), chunk: int = 256,
                 nthread: int | None = None, gains: ctl.ControllerGains | None = None):
        self.cfg, self.scenario, self.settings = cfg, scenario, settings
        self.pool = MujocoPool(cfg, scenario.template(), settings.timestep, nthread)
        self.template = self.pool.template
        self.model = self.pool.model
        self.nthread = self.pool.nthread
        self.chunk = chunk
        self.params = cfg.params()
        self.gains = gains if gains is not None else ctl.ControllerGains.default()
        dt = jnp.asarray(settings.timestep)
        kind, S = scenario.mission, settings.substeps
        #: aerodynamic drag simulated (cio_jax.sim.aero): the rollout's controls then carry
        #: the free joint's drag wrench (qfrc_applied) after the actuators' ctrl
        self.drag = drag_enabled(cfg, settings)
        wind = jnp.asarray(settings.wind, dt.dtype) if self.drag else None
        self.control_spec = int(mujoco.mjtState.mjSTATE_CTRL) | (
            int(mujoco.mjtState.mjSTATE_QFRC_APPLIED) if self.drag else 0)
        self._step = lambda em, cs, t, q, v, sens: control_batch(  # noqa: E731
            self.params, self.gains, dt, em, cs, t, q, v, sens, wind, kind=kind, substeps=S)

    def initial_state(self, batch) -> np.ndarray:
        """The full-physics start states of ``batch`` (``MujocoPool.initial_state``)."""
        return self.pool.initial_state(batch)

    def run(self, batch, n_steps: int, record_ctrl: bool = False, pipeline: bool = True) -> Recording:
        """Simulate ``len(batch)`` episodes for ``n_steps`` control steps.

        ``record_ctrl`` keeps every physics step's ``ctrl`` in ``self.last_ctrl``
        (E, n_steps * substeps, nu; with drag nu + nv, ``control_spec``), for replaying
        the run open-loop (benchmarks).

        ``pipeline`` splits the batch into two groups and overlaps them.  With two or
        more MuJoCo threads (``nthread``), each group runs in a thread of its own --
        its controller, then its physics chunk in ``mujoco.rollout`` (the GIL
        released) on ``nthread // 2`` threads -- so one group's controller runs while
        the other's physics does.  With one (a sweep worker's share of the cores),
        one group's physics runs on a worker thread while the main thread records the
        other group's last chunk and runs its controller.  The episodes are
        independent, so the result is the same as without it (tested); the controller
        runs at half the batch size, the same in both pipelined forms (bit-identical
        to each other)."""
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps: expected an integer >= 1, got {n_steps!r}")
        E = len(batch)
        pool = self.pool
        models = pool.episode_models(batch)
        S = self.settings.substeps
        state = self.initial_state(batch)
        em = EpisodeMission.from_batch(batch)
        hover = float(hover_speed(self.cfg.total_mass, self.cfg.c_t, self.cfg.n_rotors))
        cs = CtrlState(jax.vmap(init_state)(em), jnp.full((E, self.cfg.n_rotors), hover))
        nq, nv, nu = self.model.nq, self.model.nv, self.model.nu
        # aligned: the truth and sensor passes take them into JAX without a copy
        rec_q = aligned_zeros((E, n_steps, nq))
        rec_v = aligned_zeros((E, n_steps, nv))
        rec_s = aligned_zeros((E, n_steps, SENSOR_DIM))
        rec_n = aligned_zeros((E, n_steps, nu))
        rec_a = aligned_zeros((E, n_steps, 3)) if self.drag else None
        spec = self.control_spec
        nc = nu + (nv if self.drag else 0)
        dt_ctrl = self.settings.sample_time
        self.last_ctrl = np.zeros((E, n_steps * S, nc)) if record_ctrl else None
        n_groups = 2 if (pipeline and E >= 2) else 1
        bounds = np.linspace(0, E, n_groups + 1).round().astype(int)
        # The jitted controller sees one fixed batch size per backend and mode (half
        # the chunk size when pipelined): a smaller group is padded (rows repeated),
        # not recompiled.
        P = max(int(bounds[1] - bounds[0]), -(-self.chunk // n_groups))
        groups = []
        for g in range(n_groups):
            sl = slice(int(bounds[g]), int(bounds[g + 1]))
            n = sl.stop - sl.start
            pad = (lambda x, n=n: np.concatenate([x, np.repeat(x[:1], P - n, axis=0)])) if P > n else (lambda x: x)
            padj = lambda tree, pad=pad, sl=sl: jax.tree.map(lambda x: jnp.asarray(pad(np.asarray(x)[sl])), tree)  # noqa: E731
            groups.append(dict(sl=sl, n=n, pad=pad, em=padj(em), cs=padj(cs), models=models[sl],
                               state=state[sl].copy(), sens=np.zeros((n, SENSOR_DIM)),
                               st_out=np.zeros((n, S, pool.nstate)), sd_out=np.zeros((n, S, SENSOR_DIM)),
                               n_end=None, f_aero=None, fut=None))

        def control(gr, k):
            t = np.asarray(k * dt_ctrl)
            pad = gr["pad"]
            # numpy in, numpy out: no JAX dispatch besides the one compiled call (slicing a
            # device array would be another XLA op per group and step)
            out = self._step(gr["em"], gr["cs"], t, pad(gr["state"][:, pool.qpos]),
                             pad(gr["state"][:, pool.qvel]), pad(gr["sens"]))
            gr["cs"], ctrl, n_end = out[:3]
            ctrl = np.asarray(ctrl, np.float64)[:gr["n"]]
            if self.drag:
                ctrl = control_with_wrench(ctrl, np.asarray(out[3], np.float64)[:gr["n"]], nv)
                gr["f_aero"] = np.asarray(out[3])[:, -1, :3]   # the last substep's: what sample k sees
            gr["n_end"] = n_end
            if record_ctrl:
                self.last_ctrl[gr["sl"], k * S:(k + 1) * S] = ctrl
            return ctrl

        def physics(gr, ctrl):
            rollout.rollout(gr["models"], pool.datas, gr["state"], ctrl, control_spec=spec, nstep=S,
                            state=gr["st_out"], sensordata=gr["sd_out"], skip_checks=True, persistent_pool=True)

        def record(gr, k):
            # MuJoCo computes sensors (and contact forces) at the start of a step, before
            # integrating: sample k is the instant before the last substep, for the
            # state and the sensors alike.
            sl, st_out = gr["sl"], gr["st_out"]
            before = st_out[:, -2] if S > 1 else gr["state"]
            rec_q[sl, k] = before[:, pool.qpos]
            rec_v[sl, k] = before[:, pool.qvel]
            gr["state"] = st_out[:, -1].copy()
            gr["sens"] = gr["sd_out"][:, -1].copy()
            rec_s[sl, k] = gr["sens"]
            rec_n[sl, k] = np.asarray(gr["n_end"])[:gr["n"]]
            if rec_a is not None:
                rec_a[sl, k] = np.asarray(gr["f_aero"])[:gr["n"]]

        if n_groups == 1:
            gr = groups[0]
            for k in range(n_steps):
                physics(gr, control(gr, k))
                record(gr, k)
        elif self.nthread >= n_groups:
            # one thread per group, each running its own group's controller and its own
            # rollouts on nthread // n_groups MuJoCo threads (one: on the calling thread,
            # no pool to wake and wait for; an odd thread count leaves one idle).  Both
            # cores stay busy without a third thread competing for them: measured at 256
            # episodes (A/B, 5 repeats), 0.72 of a raw rollout against 0.675 for the
            # one-physics-thread pipeline below (BENCHMARKS.md).
            per = self.nthread // n_groups
            ctrl0 = [control(gr, 0) for gr in groups]   # first call here: one trace, not one per thread
            # JAX's config contexts are per thread: the groups' threads run under the
            # caller's x64 setting (a sweep simulates inside `enable_x64(True)`)
            x64 = bool(jax.config.jax_enable_x64)
            stop = threading.Event()   # an error, Ctrl-C or SIGTERM anywhere stops both groups within a step

            def run_group(g):
                gr = groups[g]
                datas = pool.datas[g * per:(g + 1) * per]
                # this group's own rollout object: nthread 0 runs on this thread; more
                # starts a pool of its own (the module's persistent pool is one per process)
                ro = rollout.Rollout(nthread=per if per > 1 else 0)
                try:
                    with jax.enable_x64(x64):
                        for k in range(n_steps):
                            if stop.is_set():
                                return
                            ctrl = ctrl0[g] if k == 0 else control(gr, k)
                            ro.rollout(gr["models"], datas, gr["state"], ctrl, control_spec=spec, nstep=S,
                                       state=gr["st_out"], sensordata=gr["sd_out"], skip_checks=True)
                            record(gr, k)
                except BaseException:
                    stop.set()
                    raise
                finally:
                    ro.close()

            with ThreadPoolExecutor(max_workers=n_groups) as ex:
                futs = [ex.submit(run_group, g) for g in range(n_groups)]
                try:
                    for f in futs:
                        f.result()
                except BaseException:   # (KeyboardInterrupt / Terminated arrive in this thread)
                    stop.set()
                    raise
        else:
            # one worker: the groups' rollouts run one after the other, each overlapping
            # the main thread's bookkeeping and controller for the other group
            with ThreadPoolExecutor(max_workers=1) as ex1:
                for k in range(n_steps):
                    for gr in groups:
                        if gr["fut"] is not None:
                            gr["fut"].result()
                            record(gr, k - 1)
                        gr["fut"] = ex1.submit(physics, gr, control(gr, k))
                for gr in groups:
                    gr["fut"].result()
                    record(gr, n_steps - 1)
        time = (np.arange(n_steps) + 1) * dt_ctrl - self.settings.timestep
        return Recording(time, rec_q, rec_v, rec_s, rec_n, rec_a)
