"""Aerodynamic drag in the simulator (cio_jax.sim.aero): off = bit for bit the simulator
of before drag; on = the accelerometer sees rotor and body drag, with the physics of
cio_jax.model.drag; the truth's aero_force is separate from the contact force."""

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from cio_jax import model
from cio_jax.errors import ConfigError
from cio_jax.geometry import quat_to_rot
from cio_jax.sensors.models import SensorParams
from cio_jax.sim import controller as ctl
from cio_jax.sim.aero import aero_in_body
from cio_jax.sim.api import generator_record
from cio_jax.sim.core import SimConfig, to_flightlog
from cio_jax.sim.native import NativeBackend
from cio_jax.sim.scenarios import Scenario

REFERENCE = Path(__file__).parent / "data" / "sim_nodrag_reference.json"
# Steady flight: the accelerometer against the drag model at the recorded state.  What
# remains is the velocity held over a control step (10 ms) and the rotor speed's
# change within it: at constant velocity both vanish.
STEADY_ACCEL_ATOL = 2e-3      # [m/s^2]
# mu at the recorded rotor speeds against the level-hover mu: tilted flight needs
# more thrust (n ~ 1/sqrt(cos tilt)), a few per cent at 2 m/s.
MU_HOVER_RTOL = 0.05
# Coasting: the velocity against the ODE dv/dt = -mu v - (c/m)|v| v over 3 s.
COAST_RTOL = 0.02
# Free flight: the truth interval-mean contact force (from momentum) with the drag taken
# out is the thrust's variation within a sample interval, as without drag (~0.02 N RMS).
CONTACT_MEAN_RMS_N = 0.03


@pytest.fixture(scope="module")
def cfg():
    return model.default()


def _digest(x):
    return hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()


@pytest.mark.parametrize("how", ["switch", "no_table"])
def test_no_drag_is_bit_for_bit_the_simulator_before_drag(cfg, how):
    """SimConfig(drag=False), or a vehicle without [drag]: every output array has the
    digest of the simulator before drag was modelled (tests/data/sim_nodrag_reference.json)."""
    ref = json.loads(REFERENCE.read_text())["arrays"]
    if how == "switch":
        vehicle, st = cfg, SimConfig(drag=False)
    else:
        vehicle, st = dataclasses.replace(cfg, drag_rotor=0.0, drag_body_cda=(0.0, 0.0, 0.0)), SimConfig()
    for fam in ("wall", "free-flight"):
        sc = Scenario(fam)
        b = sc.sample(3, 3, vehicle)
        rec = NativeBackend(vehicle, sc, st).run(b, 150)
        assert rec.aero is None
        log = to_flightlog(rec, b, vehicle, st, SensorParams.default(), jax.random.PRNGKey(0), {})
        assert log.truth.aero_force is None
        out = {"accel": log.accel, "gyro": log.gyro, "enc": log.encoder_counts, "qvel": rec.qvel,
               "sens": rec.sens, "rotor": rec.rotor}
        out.update({k: getattr(log.truth, k) for k in ("position", "velocity", "quat", "contact_force",
                                                         "contact_force_mean")})
        bad = [k for k, v in out.items() if _digest(v) != ref[f"{fam}/{k}"]["sha256"]]
        assert not bad, f"{fam}: differ from the simulator before drag: {bad}"


def _far_wall_batch(cfg, speed, n=2, t_go=0.0):
    """Approach episodes along world x = body x whose wall (the template's, 500 m away,
    the scenario's placement undone) is out of reach: steady flight."""
    sc = Scenario("wall")
    b = sc.sample(5, n, cfg)
    pos, quat = b.obstacle_pos.copy(), b.obstacle_quat.copy()
    pos[:, 1:], quat[:, 1:] = 0.0, np.array([1.0, 0.0, 0.0, 0.0])
    return sc, dataclasses.replace(b, approach_dir=np.tile([1.0, 0.0, 0.0], (n, 1)),
                                   approach_speed=np.full(n, speed), init_yaw=np.zeros(n),
                                   t_go=np.full(n, t_go), obstacle_pos=pos, obstacle_quat=quat)


def _model_accel(p, rec, wind=np.zeros(3)):
    """The drag specific force of the model at each recorded sample (body)."""
    R = quat_to_rot(rec.qpos[..., 3:7] / np.linalg.norm(rec.qpos[..., 3:7], axis=-1, keepdims=True))
    v_air = np.einsum("etji,etj->eti", R, rec.qvel[..., :3] - wind)
    return np.asarray(model.drag_specific_force(p, rec.rotor, v_air, rec.qvel[..., 3:6])), v_air


def test_steady_flight_accelerometer_sees_rotor_and_body_drag(cfg):
    """Constant velocity in still air: body-x specific force = -mu v_x - (c_x/m)|v| v_x."""
    sc, b = _far_wall_batch(cfg, 2.0)
    rec = NativeBackend(cfg, sc).run(b, 800)
    p = cfg.params()
    tail = slice(600, None)                       # after 6 s: steady
    acc = rec.sens[:, tail, 0]
    v = np.einsum("etji,etj->eti", quat_to_rot(rec.qpos[:, tail, 3:7]), rec.qvel[:, tail, :3])
    mu = np.asarray(model.drag_mu(p, rec.rotor[:, tail]))
    speed = np.linalg.norm(v, axis=-1)
    expect = -mu * v[..., 0] - float(p.drag_body[0]) * speed * v[..., 0] / cfg.total_mass
    assert v[..., 0].min() > 1.5, "steady forward flight"
    assert np.all(expect < -0.15), "drag must be a sizeable specific force at 2 m/s"
    np.testing.assert_allclose(acc, expect, atol=STEADY_ACCEL_ATOL)
    np.testing.assert_allclose(mu, float(model.hover_mu(p)), rtol=MU_HOVER_RTOL)
    # the truth's aero force is what the accelerometer sees on top of thrust
    aero = aero_in_body(rec.qpos, rec.aero)
    np.testing.assert_allclose(aero[:, tail, 0] / cfg.total_mass, acc, atol=STEADY_ACCEL_ATOL)


def test_wind_at_zero_ground_speed_is_drag_of_minus_the_wind(cfg):
    """Holding position in a 3 m/s wind: the air-relative velocity is -w, and the drag
    pushes the vehicle downwind (body specific force along +w)."""
    wind = np.array([3.0, -1.0, 0.0])
    st = SimConfig(wind=tuple(wind))
    sc = Scenario("free-flight")
    b = sc.sample(2, 2, cfg)
    b = dataclasses.replace(b, sine_amp=np.zeros_like(b.sine_amp))   # position hold only
    rec = NativeBackend(cfg, sc, st).run(b, 1200)
    tail = slice(1000, None)
    assert np.abs(rec.qvel[:, tail, :3]).max() < 0.02, "at rest over the ground"
    acc_model, v_air = _model_accel(cfg.params(), rec, wind)
    R = quat_to_rot(rec.qpos[:, tail, 3:7])
    np.testing.assert_allclose(v_air[:, tail], np.einsum("etji,j->eti", R, -wind), atol=0.02)
    np.testing.assert_allclose(rec.sens[:, tail, :2], acc_model[:, tail, :2], atol=STEADY_ACCEL_ATOL)
    acc_world = np.einsum("etij,etj->eti", R[..., :2, :2], rec.sens[:, tail, :2])
    assert np.all(acc_world @ wind[:2] > 0), "the drag pushes downwind"


def test_coasting_vehicle_decelerates_at_the_drag_rate(cfg):
    """Level, hover thrust, no velocity loop, 3 m/s start: v(t) follows
    dv/dt = -mu_hover v - (c_x/m)|v| v."""
    sc, b = _far_wall_batch(cfg, 0.0, n=1, t_go=1e3)
    gains = ctl.ControllerGains.default()._replace(vel=np.zeros(3))
    be = NativeBackend(cfg, sc, gains=gains)
    v0 = 3.0
    start = be.initial_state

    def moving(batch):
        s = start(batch)
        s[:, be.pool.qvel.start] = v0          # world x = body x
        return s

    be.initial_state = moving
    T = 300
    rec = be.run(b, T)
    p = cfg.params()
    mu, c = float(model.hover_mu(p)), float(p.drag_body[0]) / cfg.total_mass
    dt = SimConfig().timestep
    v, vs = v0, []
    for _ in range(T * SimConfig().substeps):      # the ODE on the physics step
        v += dt * (-mu * v - c * abs(v) * v)
        vs.append(v)
    expect = np.asarray(vs)[SimConfig().substeps - 2::SimConfig().substeps][:T]   # the sample instants
    speed = np.linalg.norm(rec.qvel[0, :, :2], axis=-1)
    assert speed[-1] < 0.75 * v0, "drag must slow the vehicle noticeably in 3 s"
    np.testing.assert_allclose(speed, expect, rtol=COAST_RTOL)


def test_truth_separates_drag_from_contact(cfg):
    """Free flight with drag: no contact force in the truth (its momentum-based interval
    mean has the drag taken out), the drag in aero_force; the noiseless accelerometer
    = (f_in + contact + aero)/m_t at every sample."""
    sc = Scenario("free-flight")
    b = sc.sample(4, 2, cfg)
    st = SimConfig()
    rec = NativeBackend(cfg, sc, st).run(b, 300)
    log = to_flightlog(rec, b, cfg, st, SensorParams.noiseless(), jax.random.PRNGKey(0), {})
    tr = log.truth
    assert np.abs(tr.aero_force).max() > 0.1
    assert np.abs(tr.contact_force).max() == 0.0
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(tr.contact_force_mean) < CONTACT_MEAN_RMS_N < rms(tr.contact_force_mean + tr.aero_force)
    f_in, _ = model.input_wrench(cfg.params(), rec.rotor)
    np.testing.assert_allclose(rec.sens[..., :3], (np.asarray(f_in) + tr.contact_force + tr.aero_force)
                               / cfg.total_mass, atol=1e-8)


def test_wind_is_validated_and_recorded(cfg):
    sc = Scenario("free-flight")
    with pytest.raises(ConfigError) as e:
        NativeBackend(cfg, sc, SimConfig(wind=(1.0, 2.0)))
    assert e.value.field == "wind"
    with pytest.raises(ConfigError) as e:
        NativeBackend(cfg, sc, SimConfig(drag=False, wind=(1.0, 0.0, 0.0)))
    assert e.value.field == "wind" and "drag" in str(e.value)
    gen = generator_record(sc, SimConfig(wind=(1.0, 0.0, 0.0)), SensorParams.default(), "native", 0, 8, cfg)
    assert gen["settings"]["drag"] is True and gen["settings"]["wind"] == [1.0, 0.0, 0.0]
    plain = dataclasses.replace(cfg, drag_rotor=0.0, drag_body_cda=(0.0, 0.0, 0.0))
    assert "drag" not in generator_record(sc, SimConfig(), SensorParams.default(), "native", 0, 8, plain)["settings"]


def test_mjx_backend_applies_the_same_drag(cfg):
    """MJX and native agree with drag on (free flight in a wind: no contact), and the
    MJX recording carries the drag force."""
    from cio_jax.sim.mjx_backend import MjxBackend

    st = SimConfig(wind=(2.0, 0.0, 0.0))
    sc = Scenario("free-flight")
    b = sc.sample(6, 2, cfg)
    rn = NativeBackend(cfg, sc, st).run(b, 200)
    with jax.numpy_rank_promotion("allow"):   # MJX relies on implicit rank promotion
        rm = MjxBackend(cfg, sc, st).run(b, 200)
    np.testing.assert_allclose(rm.qpos, rn.qpos, atol=1e-6)
    np.testing.assert_allclose(rm.aero, rn.aero, atol=1e-6)
    assert np.abs(rn.aero).max() > 0.2
