"""Vehicle model: config validation, thrust (1), mixer (2), allocation, dynamics (3a-4b) vs MuJoCo."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cio_jax import geometry, model
from cio_jax.errors import ConfigError
from cio_jax.model import mjcf

# MuJoCo and our equations solve the same linear system in float64: agreement is at
# round-off level.  1e-9 relative leaves room for the conditioning of the mass matrix.
DYN_RTOL = 1e-9
DYN_ATOL = 1e-9


@pytest.fixture(scope="module")
def cfg():
    return model.default()


@pytest.fixture(scope="module")
def p(cfg):
    return cfg.params()


def test_table1_derived_quantities(cfg, p):
    # paper Table 1: C_T ~ 3.545e-4, C_Q ~ 5.89e-6, hover ~ 118 rev/s
    assert cfg.c_t == pytest.approx(1.18 * 0.11 * 0.2286**4, rel=1e-12)
    assert cfg.c_t == pytest.approx(3.545e-4, rel=1e-3)
    assert cfg.c_q == pytest.approx(5.89e-6, rel=1e-3)
    n_h = float(model.hover_speed(p))
    assert n_h == pytest.approx(118.2, abs=0.1)
    # hover: eight rotors at n_h carry m_t g exactly
    f_in, m_in = model.input_wrench(p, jnp.full(8, n_h))
    np.testing.assert_allclose(np.asarray(f_in), [0, 0, cfg.total_mass * 9.81], atol=1e-10)
    np.testing.assert_allclose(np.asarray(m_in), 0.0, atol=1e-12)


def test_thrust_units(p):
    assert float(model.thrust(p, jnp.asarray(100.0))) == pytest.approx(float(p.c_t) * 1e4)
    assert float(model.drag_torque(p, jnp.asarray(100.0))) == pytest.approx(float(p.c_q) * 1e4)


def test_mixer_sign_pattern_and_arm(cfg, p):
    C = np.asarray(model.mixer4(p))
    assert C.shape == (4, 8)
    np.testing.assert_array_equal(np.sign(C[0]), np.ones(8))
    np.testing.assert_array_equal(np.sign(C[1]), [-1, 1, 1, -1, 1, -1, -1, 1])   # roll
    np.testing.assert_array_equal(np.sign(C[2]), [-1, -1, 1, 1, -1, -1, 1, 1])   # pitch
    np.testing.assert_array_equal(np.sign(C[3]), [-1, 1, -1, 1, 1, -1, 1, -1])   # yaw
    arm = cfg.arm_length / np.sqrt(2)
    np.testing.assert_allclose(np.abs(C[1]), cfg.c_t * arm, rtol=1e-12)
    np.testing.assert_allclose(np.abs(C[2]), cfg.c_t * arm, rtol=1e-12)
    np.testing.assert_allclose(np.abs(C[3]), cfg.c_q, rtol=1e-12)
    assert np.linalg.matrix_rank(C) == 4


def test_allocation_round_trip(cfg, p):
    w = jnp.array([cfg.total_mass * 9.81 * 1.1, 0.3, -0.2, 0.05])
    a = model.allocate(p, w)
    assert not bool(a.saturated)
    np.testing.assert_allclose(np.asarray(a.achieved), np.asarray(w), rtol=1e-10, atol=1e-10)
    f_in, m_in = model.input_wrench(p, a.speed)
    np.testing.assert_allclose(np.asarray(jnp.concatenate([f_in[2:], m_in])), np.asarray(w), rtol=1e-10, atol=1e-10)


def test_allocation_saturation_reported(cfg, p):
    big = model.allocate(p, jnp.array([500.0, 0.0, 0.0, 0.0]))     # beyond 8 x n_max
    assert bool(big.saturated)
    assert np.all(np.asarray(big.speed) <= cfg.max_rotor_speed + 1e-9)
    neg = model.allocate(p, jnp.array([1.0, 5.0, 0.0, 0.0]))        # needs n^2 < 0
    assert bool(neg.saturated)
    assert np.all(np.asarray(neg.speed) >= 0)


def test_pwm_map(cfg, p):
    # the default PWM map is consistent with C_T and n_max: 2000 us -> n_max
    np.testing.assert_allclose(float(model.pwm_to_speed(p, jnp.asarray(2000.0))), cfg.max_rotor_speed, rtol=1e-4)
    assert float(model.pwm_to_thrust(p, jnp.asarray(1000.0))) == pytest.approx(0.0, abs=1e-9)


def _random_state(cfg, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    v = rng.normal(size=3)
    g = rng.normal(size=3) * 2
    w = rng.normal(size=2) * 30
    n = 118 + rng.normal(size=8) * 10
    fw = rng.normal(size=(2, 3)) * 5
    ang = rng.uniform(0, 2 * np.pi, 2)
    r, L = cfg.wheel_radius, cfg.half_shaft
    pw = np.array([[r * np.cos(ang[0]), L, r * np.sin(ang[0])], [r * np.cos(ang[1]), -L, r * np.sin(ang[1])]])
    return q, v, g, w, n, fw, pw


def _mujoco_accelerations(cfg, m, q, v, g, w, n, fw, pw):
    d = mujoco.MjData(m)
    R = np.asarray(geometry.quat_to_rot(jnp.asarray(q)))
    d.qpos[:3] = [0.1, 0.2, 1.5]
    d.qpos[3:7] = q
    d.qvel[:3] = R @ v
    d.qvel[3:6] = g
    d.qvel[6:8] = w
    d.ctrl[:] = cfg.c_t * n**2
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    for i, name in enumerate(mjcf.WHEEL_NAMES):
        bid = m.body(name).id
        P = d.xpos[m.body("body").id] + R @ pw[i]
        F = R @ fw[i]
        d.xfrc_applied[bid, :3] = F
        d.xfrc_applied[bid, 3:] = np.cross(P - d.xipos[bid], F)
    mujoco.mj_forward(m, d)
    vdot = R.T @ d.qacc[:3] - np.cross(g, v)
    return vdot, d.qacc[3:6].copy(), d.qacc[6:8].copy(), d.sensordata[:3].copy()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("damping", [0.0, 0.002])
def test_dynamics_match_mujoco(cfg, seed, damping):
    """(3a)-(3c) with rim forces through (4a)-(4b) equal MuJoCo's accelerations."""
    c = cfg.replace(bearing_damping=damping)
    p = c.params()
    m = mjcf.load_model(c)
    q, v, g, w, n, fw, pw = _random_state(c, seed)
    vdot_mj, gdot_mj, wdot_mj, acc_mj = _mujoco_accelerations(c, m, q, v, g, w, n, fw, pw)
    f_in, m_in = model.input_wrench(p, jnp.asarray(n))
    cw = model.wheel_contact_wrench(p, jnp.asarray(fw), jnp.asarray(pw))
    a = model.accelerations(p, jnp.asarray(q), jnp.asarray(v), jnp.asarray(g), jnp.asarray(w), f_in, m_in,
                            cw.force, cw.moment, cw.wheel_torque)
    np.testing.assert_allclose(np.asarray(a.linear), vdot_mj, rtol=DYN_RTOL, atol=DYN_ATOL)
    np.testing.assert_allclose(np.asarray(a.angular), gdot_mj, rtol=DYN_RTOL, atol=DYN_ATOL)
    np.testing.assert_allclose(np.asarray(a.wheel), wdot_mj, rtol=DYN_RTOL, atol=DYN_ATOL)
    np.testing.assert_allclose(np.asarray(a.specific_force), acc_mj, rtol=DYN_RTOL, atol=DYN_ATOL)


def test_wheel_gyroscopic_term_size(cfg, p):
    """The term the paper's (3b) drops: at 30 rad/s wheel spin and 2 rad/s yaw rate it is
    J * 60 * 2 = 1.17 N m, and dropping it breaks the agreement with MuJoCo."""
    g = jnp.array([0.0, 0.0, 2.0])
    w = jnp.array([30.0, 30.0])
    term = np.asarray(model.gyroscopic_wheel_term(p, g, w))
    np.testing.assert_allclose(term, [-cfg.wheel_spin_inertia * 60 * 2, 0, 0], rtol=1e-12)
    m = mjcf.load_model(cfg)
    q = np.array([1.0, 0, 0, 0])
    n = np.full(8, 118.0)
    zeros = np.zeros((2, 3))
    _, gdot_mj, _, _ = _mujoco_accelerations(cfg, m, q, np.zeros(3), np.asarray(g), np.asarray(w), n, zeros, zeros + [[0, cfg.half_shaft, 0], [0, -cfg.half_shaft, 0]])
    f_in, m_in = model.input_wrench(p, jnp.asarray(n))
    z3 = jnp.zeros(3)
    args = (p, jnp.asarray(q), z3, g, w, f_in, m_in, z3, z3, jnp.zeros(2))
    full = np.asarray(model.accelerations(*args).angular)
    paper = np.asarray(model.accelerations(*args, wheel_gyroscopic=False).angular)
    np.testing.assert_allclose(full, gdot_mj, atol=1e-9)
    roll_err = abs(paper[0] - gdot_mj[0])
    assert roll_err == pytest.approx(abs(term[0]) / float(model.system_inertia(p)[0, 0]), rel=1e-9)
    assert roll_err > 5.0  # rad/s^2: not negligible


def test_contact_wrench_4a_4b(cfg, p):
    """Our 3-D p x f equals the paper's component form (4a)-(4b) for rim points."""
    rng = np.random.default_rng(5)
    f = rng.normal(size=(2, 3))
    ang = rng.uniform(0, 2 * np.pi, 2)
    r, L = cfg.wheel_radius, cfg.half_shaft
    rx, rz = r * np.cos(ang), r * np.sin(ang)
    pts = np.array([[rx[0], L, rz[0]], [rx[1], -L, rz[1]]])
    cw = model.wheel_contact_wrench(p, jnp.asarray(f), jnp.asarray(pts))
    fl, fr = f
    paper = np.array([
        L * (fl[2] - fr[2]) - (rz[0] * fl[1] + rz[1] * fr[1]),
        (rz[0] * fl[0] - rx[0] * fl[2]) + (rz[1] * fr[0] - rx[1] * fr[2]),
        L * (fr[0] - fl[0]) + (rx[0] * fl[1] + rx[1] * fr[1]),
    ])
    np.testing.assert_allclose(np.asarray(cw.moment), paper, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cw.wheel_torque), rz * f[:, 0] - rx * f[:, 2], rtol=1e-12)


def test_system_inertia_contents(cfg, p):
    I = np.asarray(model.system_inertia(p))
    jt, j, mw, L = cfg.wheel_transverse_inertia, cfg.wheel_spin_inertia, cfg.wheel_mass, cfg.half_shaft
    np.testing.assert_allclose(np.diag(I), [0.09 + 2 * jt + 2 * mw * L**2, 0.074 + 2 * j, 0.09 + 2 * jt + 2 * mw * L**2])
    # MuJoCo's composite inertia of the compiled model agrees
    m = mjcf.load_model(cfg)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    np.testing.assert_allclose(M[3:6, 3:6], I, rtol=1e-9, atol=1e-12)
    assert M[0, 0] == pytest.approx(cfg.total_mass)


def test_gradients_finite(p):
    def loss(params):
        f_in, m_in = model.input_wrench(params, jnp.full(8, 120.0))
        a = model.accelerations(params, jnp.array([1.0, 0, 0, 0]), jnp.ones(3), jnp.ones(3), jnp.ones(2),
                                f_in, m_in, jnp.ones(3), jnp.ones(3), jnp.ones(2))
        return jnp.sum(a.linear**2) + jnp.sum(a.angular**2) + jnp.sum(a.wheel**2)

    g = jax.grad(loss)(p)
    for leaf in jax.tree.leaves(g):
        assert np.all(np.isfinite(np.asarray(leaf)))


# -- configuration errors --------------------------------------------------------

BASE = model.default().to_toml()


def _edit(old, new):
    assert old in BASE
    return BASE.replace(old, new, 1)


def test_config_round_trip(cfg):
    again = model.loads(cfg.to_toml())
    assert again.c_t == cfg.c_t and again.rotor_spin == cfg.rotor_spin and again.pwm == cfg.pwm


@pytest.mark.parametrize("text,key", [
    (_edit("total = 4.036\n", ""), "mass.total: missing key"),
    (_edit("total = 4.036", "total = 4.036\ntotl = 1.0"), "mass.totl: unknown key"),
    (_edit("total = 4.036", "total = -1.0"), "mass.total: expected a finite number > 0"),
    (_edit("body_inertia = [0.09, 0.074, 0.09]", "body_inertia = [0.09, 0.0, 0.09]"), "mass.body_inertia[1]"),
    (_edit("body_inertia = [0.09, 0.074, 0.09]", "body_inertia = [0.09, 0.074]"), "mass.body_inertia: expected a list of 3"),
    (_edit("radius = 0.2667", "radius = \"big\""), "wheel.radius"),
    (_edit("spin = [1, -1, 1, -1, -1, 1, -1, 1]", "spin = [1, -1, 1]"), "rotor.spin: expected 8 entries"),
    (_edit("spin = [1, -1, 1, -1, -1, 1, -1, 1]", "spin = [1, -1, 1, -1, -1, 1, -1, 2]"), "rotor.spin[7]: expected +1 or -1"),
    (_edit("wheel = 0.283", "wheel = 3.0"), "mass.total: expected > 2 * mass.wheel"),
    ("name = \"x\"\n[mass\n", "not valid TOML"),
])
def test_config_errors_name_the_key(text, key):
    with pytest.raises(ConfigError) as e:
        model.loads(text)
    assert key in str(e.value)


def test_config_file_missing(tmp_path):
    with pytest.raises(ConfigError, match="no such vehicle config file"):
        model.load(tmp_path / "nope.toml")
    f = tmp_path / "v.toml"
    f.write_text(BASE.replace("total = 4.036", "total = 5.0"))
    assert model.load(f).total_mass == 5.0


def test_mjcf_loads_in_mjx(cfg):
    from mujoco import mjx

    m = mjcf.load_model(cfg, [mjcf.Plane("floor", (0, 0, 0), (0, 0, 1), "floor"), mjcf.Box("b", (1, 0, 0.1), (0.2, 0.2, 0.1))],
                        contact_sensors=False)
    mx = mjx.put_model(m)
    assert mx.nu == 8 and mx.nq == 9
    # and the native model carries the contact sensors
    mn = mjcf.load_model(cfg, [mjcf.Plane("floor", (0, 0, 0), (0, 0, 1), "floor")])
    assert mn.nsensordata == 10 + 4 * 13


def test_contact_wrench_batched(p):
    """Leading batch axes work under rank_promotion='raise'."""
    f = jnp.ones((4, 5, 2, 3))
    pts = jnp.zeros((4, 5, 2, 3))
    cw = model.wheel_contact_wrench(p, f, pts)
    assert cw.force.shape == (4, 5, 3) and cw.moment.shape == (4, 5, 3) and cw.wheel_torque.shape == (4, 5, 2)
