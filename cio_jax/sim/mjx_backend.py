"""MJX backend: vmap over episodes, scan over time, compiled once per shape.

Per-episode obstacle poses and contact properties are *data* (batched fields of the
``mjx.Model``: ``body_pos``, ``body_quat``, ``geom_friction``, ``geom_solref``), so a
new seed or parameter value never recompiles; only (episodes, steps) are static.
The controller and mission are the same JAX functions the native backend calls.
MJX is the backend for accelerators and differentiable simulation; on a 2-core CPU
the native backend is ~100x faster (BENCHMARKS.md).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cio_jax.geometry import hover_speed
from cio_jax.model import ContactProps, load_model
from cio_jax.sim import controller as ctl
from cio_jax.sim.aero import WRENCH_DIM, drag_enabled
from cio_jax.sim.core import CountedJit, CtrlState, Recording, SimConfig, control_step
from cio_jax.sim.mission import EpisodeMission, init_state
from cio_jax.sim.native import initial_qpos, obstacle_body_ids, obstacle_geom_ids, tyre_geom_ids


def contact_block(m, d, tyre_sets, floor_ids, obs_ids):
    """The native contact-sensor block (2 wheels x {obs, floor} x [found, force, torque,
    pos, normal]) computed from MJX contact data, with the native sensors' signs
    (force/torque on the partner, normal from the wheel towards the partner)."""
    from mujoco.mjx._src import support

    c = d._impl.contact
    if c.geom1.shape[0] == 0:
        return jnp.zeros((2 * 2 * 13,), d.qpos.dtype)
    f6, idx = support.contact_force_dim(m, d, 3)
    f_c = jnp.zeros((c.geom1.shape[0], 3), d.qpos.dtype).at[idx].set(f6[:, :3])
    frame = c.frame.reshape(-1, 3, 3)
    f_w = jnp.einsum("ci,cij->cj", f_c, frame)            # world force on geom2 from geom1
    active = (c.dist < 0) & (jnp.sum(f_w**2, -1) > 1e-12)
    out = []
    for tyres in tyre_sets:
        in1, in2 = jnp.isin(c.geom1, tyres), jnp.isin(c.geom2, tyres)
        other = jnp.where(in2, c.geom1, c.geom2)
        on_wheel = jnp.where(in2[:, None], f_w, -f_w)          # force on the wheel
        n_wheel_to_partner = jnp.where(in2[:, None], -frame[:, 0], frame[:, 0])
        for partner in (obs_ids, floor_ids):
            sel = active & (in1 | in2) & jnp.isin(other, partner)
            w = jnp.where(sel, jnp.linalg.norm(on_wheel, axis=-1), 0.0)
            F = jnp.sum(on_wheel * sel[:, None], axis=0)
            wsum = jnp.sum(w)
            pos = jnp.sum(c.pos * w[:, None], axis=0) / jnp.where(wsum > 0, wsum, 1.0)
            tq = jnp.sum(jnp.cross(c.pos - pos, on_wheel) * sel[:, None], axis=0)
            k = jnp.argmax(w)
            normal = jnp.where(wsum > 0, n_wheel_to_partner[k], 0.0)
            out += [jnp.sum(sel).astype(d.qpos.dtype)[None], -F, -tq, pos, normal]
    return jnp.concatenate(out)


class _Static(NamedTuple):
    """What the compiled rollout is specialised on (hashable)."""

    kind: int          # mission kind
    substeps: int
    n_rotors: int
    n_steps: int
    dt_ctrl: float


def _mjx_rollout(mx, p, gains, dt, hover, tyre_sets, floor_ids, obs_ids, bpos, bquat, fr, sr, qpos0, em,
                wind=None, *, static: _Static):
    """E episodes (leading axis of ``bpos``...``em``), vmapped, scanned over time.

    Jitted once per (static, shapes, drag or not) for the whole process: the model,
    vehicle parameters, gains, wind and per-episode fields are traced arguments, so a
    new backend instance, vehicle or seed reuses the compiled function.  ``wind`` None:
    no drag; else the drag wrench (``cio_jax.sim.aero``) enters each substep as the free
    joint's ``qfrc_applied``, and its world force at each sample is a fifth output."""
    kind, S, n_rot, n_steps, dt_ctrl = static

    def episode(bpos, bquat, fr, sr, qpos0, em):
        m = mx.replace(body_pos=bpos, body_quat=bquat, geom_friction=fr, geom_solref=sr)
        d = mjx.make_data(m).replace(qpos=qpos0)
        d = mjx.forward(m, d)
        cs = CtrlState(init_state(em), jnp.full((n_rot,), hover, qpos0.dtype))
        sens_of = lambda d: jnp.concatenate([d.sensordata, contact_block(m, d, tyre_sets, floor_ids, obs_ids)])  # noqa: E731

        def ctrl_step(carry, k):
            d, cs = carry
            t = k * dt_ctrl
            out = control_step(p, gains, kind, S, dt, em, cs, t, d.qpos, d.qvel, sens_of(d), wind)
            cs, ctrl, n_end = out[:3]
            if wind is None:
                def phys(d, u):
                    return mjx.step(m, d.replace(ctrl=u)), (d.qpos, d.qvel)

                d, (qs, vs) = jax.lax.scan(phys, d, ctrl.astype(d.qpos.dtype))
                # as native: sensors of a step describe its start, so sample the state there too
                return (d, cs), (qs[-1], vs[-1], sens_of(d), n_end)
            qfrc = jnp.zeros(ctrl.shape[:1] + d.qvel.shape, d.qpos.dtype).at[:, :WRENCH_DIM].set(out[3])

            def phys_drag(d, uq):
                u, q = uq
                return mjx.step(m, d.replace(ctrl=u, qfrc_applied=q)), (d.qpos, d.qvel)

            d, (qs, vs) = jax.lax.scan(phys_drag, d, (ctrl.astype(d.qpos.dtype), qfrc))
            return (d, cs), (qs[-1], vs[-1], sens_of(d), n_end, out[3][-1, :3])

        _, out = jax.lax.scan(ctrl_step, (d, cs), jnp.arange(n_steps, dtype=qpos0.dtype))
        return out

    return jax.vmap(episode)(bpos, bquat, fr, sr, qpos0, em)


#: the compiled MJX rollout (``mjx_rollout.traces``: how often it was traced)
mjx_rollout = CountedJit(_mjx_rollout, static_argnames=("static",))


class MjxBackend:
    name = "mjx"

    def __init__(self, cfg, scenario, settings: SimConfig = SimConfig(), chunk: int = 256,
                 gains: ctl.ControllerGains | None = None):
        self.cfg, self.scenario, self.settings = cfg, scenario, settings
        self.template = scenario.template()
        self.model = load_model(cfg, self.template, ContactProps(), settings.timestep, contact_sensors=False)
        self.mx = mjx.put_model(self.model)
        self.obs_ids = obstacle_geom_ids(self.model, self.template)
        self.body_ids = obstacle_body_ids(self.model, self.template)
        self.tyre_ids = tyre_geom_ids(self.model)
        self.params = cfg.params()
        self.gains = gains if gains is not None else ctl.ControllerGains.default()
        self.chunk = chunk
        half = len(self.tyre_ids) // 2
        self._ids = ((jnp.asarray(self.tyre_ids[:half]), jnp.asarray(self.tyre_ids[half:])),
                     jnp.asarray(self.obs_ids[:1]),   # template index 0 is the floor
                     jnp.asarray(self.obs_ids[1:]) if len(self.obs_ids) > 1 else jnp.asarray([-7]))
        self._hover = float(hover_speed(cfg.total_mass, cfg.c_t, cfg.n_rotors))
        self.drag = drag_enabled(cfg, settings)
        self._t0 = mjx_rollout.traces

    @property
    def compiles(self) -> int:
        """Traces of the shared compiled rollout since this backend was made."""
        return mjx_rollout.traces - self._t0

    def _episode_fields(self, batch):
        """Per-episode model fields (E, ...) as arrays."""
        E = len(batch)
        mov = self.body_ids >= 0
        bpos = np.broadcast_to(np.asarray(self.model.body_pos), (E,) + self.model.body_pos.shape).copy()
        bquat = np.broadcast_to(np.asarray(self.model.body_quat), (E,) + self.model.body_quat.shape).copy()
        bpos[:, self.body_ids[mov]] = batch.obstacle_pos[:, mov]
        bquat[:, self.body_ids[mov]] = batch.obstacle_quat[:, mov]
        fr = np.broadcast_to(np.asarray(self.model.geom_friction), (E,) + self.model.geom_friction.shape).copy()
        sr = np.broadcast_to(np.asarray(self.model.geom_solref), (E,) + self.model.geom_solref.shape).copy()
        ids = np.concatenate([self.obs_ids, self.tyre_ids])
        fr[:, ids, 0] = batch.friction[:, None]
        sr[:, ids, 0] = batch.timeconst[:, None]
        sr[:, ids, 1] = batch.dampratio[:, None]
        return bpos, bquat, fr, sr

    def run(self, batch, n_steps: int) -> Recording:
        """Simulate ``len(batch)`` episodes.  A batch smaller than the largest this backend
        has run (a ragged last chunk) is padded to that size: no recompilation."""
        E = len(batch)
        self._P = P = max(E, getattr(self, "_P", 0))
        pad = lambda x: np.concatenate([x, np.repeat(x[:1], P - E, axis=0)]) if P > E else x  # noqa: E731
        bpos, bquat, fr, sr = (jnp.asarray(pad(x)) for x in self._episode_fields(batch))
        qpos0 = jnp.asarray(pad(initial_qpos(self.model, batch)))
        em = jax.tree.map(lambda x: jnp.asarray(pad(np.asarray(x))), EpisodeMission.from_batch(batch))
        st = _Static(int(self.scenario.mission), int(self.settings.substeps), int(self.cfg.n_rotors), int(n_steps),
                     float(self.settings.sample_time))
        tyre_sets, floor_ids, obs_ids = self._ids
        dtype = qpos0.dtype
        wind = jnp.asarray(self.settings.wind, dtype) if self.drag else None
        out = mjx_rollout(self.mx, self.params, self.gains, jnp.asarray(self.settings.timestep, dtype),
                          jnp.asarray(self._hover, dtype), tyre_sets, floor_ids, obs_ids,
                          bpos, bquat, fr, sr, qpos0, em, wind, static=st)
        time = (np.arange(n_steps) + 1) * self.settings.sample_time - self.settings.timestep
        cut = lambda x: np.asarray(x)[:E]  # noqa: E731
        return Recording(time, *(cut(x) for x in out[:4]), cut(out[4]) if self.drag else None)
