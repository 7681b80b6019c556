"""The mission: what velocity setpoint a scenario commands, from the true state.

Pure JAX on one episode (vmapped over the batch).  Branchless: the mission kind is a
static integer per family.

* approach: hover until ``t_go``, fly (or roll) along ``approach_dir`` at
  ``approach_speed``; at the first collision, back away along the contact normal at
  ``retreat_speed`` for ``retreat_time``, then hover;
* bounce: fly along ``approach_dir``; at every new collision reflect the setpoint
  about the contact normal (paper eq. 16);
* free: sums of sinusoids on (v_x, v_y, v_z, yaw rate) plus a weak position hold;
* schedule: a list of approaches; before each one's start time, hold the position of
  its staging point (with its yaw); from the start, approach along its direction; at
  its collision, back away along the normal for ``retreat_time``, then go to the next
  staging point.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cio_jax.sim.scenarios import MISSION_APPROACH, MISSION_BOUNCE, MISSION_FREE, MISSION_SCHEDULE


class MissionState(NamedTuple):
    phase: jnp.ndarray       # 0 hover, 1 approach, 2 retreat, 3 hover after
    t_event: jnp.ndarray     # time of the last collision onset [s]
    v_sp: jnp.ndarray        # (3,) current bounce setpoint
    was_contact: jnp.ndarray  # bool, collision at the previous control step


class EpisodeMission(NamedTuple):
    """The per-episode mission parameters (arrays) taken from an EpisodeBatch."""

    init_pos: jnp.ndarray
    init_yaw: jnp.ndarray
    rolling: jnp.ndarray
    approach_dir: jnp.ndarray
    approach_speed: jnp.ndarray
    t_go: jnp.ndarray
    retreat_speed: jnp.ndarray
    retreat_time: jnp.ndarray
    sine_amp: jnp.ndarray
    sine_freq: jnp.ndarray
    sine_phase: jnp.ndarray
    sched_start: jnp.ndarray
    sched_dir: jnp.ndarray
    sched_speed: jnp.ndarray
    sched_yaw: jnp.ndarray
    sched_stage: jnp.ndarray

    @classmethod
    def from_batch(cls, b, dtype=None):
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        return cls(*(f(getattr(b, k)) for k in cls._fields))


def init_state(em: EpisodeMission) -> MissionState:
    z = jnp.zeros_like(em.t_go)
    return MissionState(phase=z - 1.0, t_event=z - 1e3, v_sp=em.approach_dir * em.approach_speed,
                        was_contact=jnp.zeros(z.shape, bool))


def setpoint(kind: int, em: EpisodeMission, st: MissionState, t, pos, contact, normal_world):
    """-> (v_sp (3,), yaw_sp, new state).  ``contact``: collision now (bool);
    ``normal_world``: its normal, from the obstacle into the robot."""
    if kind == MISSION_FREE:
        arg = em.sine_freq * t + em.sine_phase                      # (4, M)
        v = jnp.sum(em.sine_amp * jnp.sin(arg), axis=-1)
        yaw = em.init_yaw + jnp.sum(em.sine_amp[3] / em.sine_freq[3] * (jnp.cos(em.sine_phase[3]) - jnp.cos(arg[3])))
        v_sp = v[:3] + 0.5 * (em.init_pos - pos)
        return v_sp, yaw, st._replace(was_contact=contact)

    onset = contact & ~st.was_contact & (t >= em.t_go)
    if kind == MISSION_APPROACH:
        phase = jnp.maximum(st.phase, 0.0)
        phase = jnp.where((phase == 0) & (t >= em.t_go), 1, phase)
        hit = onset & (phase <= 1)
        t_event = jnp.where(hit, t, st.t_event)
        phase = jnp.where(hit, 2, phase)
        phase = jnp.where((phase == 2) & (t - t_event > em.retreat_time), 3, phase)
        # rolling: back away along the approach line (the wheels cannot move sideways)
        away = jnp.where(em.rolling > 0.5, -em.approach_dir, normal_world)
        away = jnp.where(hit, away, st.v_sp)
        v_sp = jnp.where(phase == 1, em.approach_speed * em.approach_dir,
                         jnp.where(phase == 2, em.retreat_speed * away, jnp.zeros(3, pos.dtype)))
        new = MissionState(phase, t_event, jnp.where(hit, away, st.v_sp), contact)
        return v_sp, em.init_yaw, new

    if kind == MISSION_BOUNCE:
        v = st.v_sp
        vn = jnp.dot(v, normal_world)
        refl = v - 2.0 * jnp.minimum(vn, 0.0) * normal_world
        v_new = jnp.where(onset, refl, v)
        go = t >= em.t_go
        v_sp = jnp.where(go, v_new, jnp.zeros(3, pos.dtype))
        return v_sp, em.init_yaw, MissionState(st.phase, jnp.where(onset, t, st.t_event), v_new, contact)
    if kind == MISSION_SCHEDULE:
        # phase = index of the last event whose collision happened (-1: none yet)
        started = em.sched_start <= t
        j = jnp.sum(started) - 1                                   # current event (-1: none)
        jc = jnp.clip(j, 0, em.sched_start.shape[0] - 1)
        approaching = (j >= 0) & (st.phase < j)
        hit = onset & approaching
        phase = jnp.where(hit, j.astype(st.phase.dtype), st.phase)
        t_event = jnp.where(hit, t, st.t_event)
        away = jnp.where(em.rolling > 0.5, -em.sched_dir[jc], normal_world)
        away = jnp.where(hit, away, st.v_sp)
        retreating = (~approaching | hit) & (t - t_event < em.retreat_time)
        nxt = jnp.clip(j + 1, 0, em.sched_start.shape[0] - 1)
        target = jnp.where(approaching, em.sched_stage[jc], em.sched_stage[nxt])
        hold = target - pos
        hn = jnp.sqrt(jnp.sum(hold**2) + 1e-12)
        hold = hold * jnp.minimum(1.0, 1.0 / hn)                  # at most 1 m/s, gain 1/s
        v_sp = jnp.where(approaching, em.sched_speed[jc] * em.sched_dir[jc],
                         jnp.where(retreating, em.retreat_speed * away, hold))
        # before an event starts, hold its staging point
        v_sp = jnp.where(j < 0, jnp.clip(em.sched_stage[0] - pos, -1.0, 1.0), v_sp)
        yaw = jnp.where(approaching | (j < 0), em.sched_yaw[jc], em.sched_yaw[nxt])
        return v_sp, yaw, MissionState(phase, t_event, away, contact)
    raise ValueError(f"mission kind {kind}")
