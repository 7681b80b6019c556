"""Observers (5a-5c, 7a-7c): convergence with the time constant the gain implies
(fitted error decay), agreement with the model's own signals, gradients, no
recompiles, float32.  Synthetic signals from cio_jax.model.accelerations
(cio_jax.observers.synthetic); the MuJoCo comparison lives in test_observers_mujoco.py."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax import quantization as Q
from cio_jax.model import VehicleParams, default
from cio_jax.observers import (
    ObserverConfig,
    make_force_observer,
    make_moment_observer,
    make_observer,
    make_rolling_observer,
    make_wheel_torque_observer,
    observer_params,
    samples_from_arrays,
    scan_episode,
)
from cio_jax.observers import synthetic as syn
from cio_jax.pipeline import estimator_params, run_estimators

DT = 0.01
# Named tolerances (relative unless stated).
TAU_FIT_EXACT = 1e-6      # force / rolling observers on exact synthetic data
TAU_FIT_MOMENT = 0.03     # moment observer: the body turns while the wrench is applied
TAU_FIT_WHEEL = 0.03      # wheel observer, fast pseudo-differentiator (tau_pd << 1/K)
STEADY_FORCE = 1e-9       # [N]
STEADY_MOMENT = 0.01      # [N m]
STEADY_WHEEL = 2e-3       # [N m] with 2^20 counts/rev
STEADY_WHEEL_4096 = 0.01  # [N m] with 4096 counts/rev (quantisation)

VP = default().params()


_SIMS = {}


def _sim(contacts, n=200, **kw):
    """Synthetic flight; one compiled simulator per (n, options), reused across tests."""
    key = (n, tuple(sorted((k, v if not hasattr(v, "shape") else None) for k, v in kw.items() if k != "x0")))
    if key not in _SIMS:
        _SIMS[key] = jax.jit(lambda c, x0: syn.simulate_flying(VP, c, n, x0=x0, substeps=4,
                                                                  **{k: v for k, v in kw.items() if k != "x0"}))
    x0 = kw.get("x0")
    if x0 is None:
        x0 = syn.FlyingState(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3),
                             jnp.zeros(2), jnp.zeros(2), jnp.full(8, float(syn.hover_speed(VP))))
    elif x0.rotor is None:
        x0 = x0._replace(rotor=jnp.full(8, float(syn.hover_speed(VP))))
    return _SIMS[key](contacts, x0)


def _fit_tau(t, err, floor):
    """Time constant of an exponential error decay, by a log-linear fit."""
    e = np.linalg.norm(np.atleast_2d(np.asarray(err).T).T, axis=-1) if np.ndim(err) > 1 else np.abs(np.asarray(err))
    ok = e > floor
    slope, _ = np.polyfit(np.asarray(t)[ok], np.log(e[ok]), 1)
    return -1.0 / slope


def _radial_contacts(onset=0.3, duration=5.0, magnitude=3.0, lateral=0.0, angle=math.pi / 4):
    # On the left rim at ``angle`` (from +x towards +z), pushing through the wheel
    # centre (radial, plus an optional lateral part): no wheel torque.
    pts = jnp.stack([syn.rim_point(VP, 0, angle), syn.rim_point(VP, 1, 0.0)])
    f = jnp.array([[-magnitude * math.cos(angle), lateral, -magnitude * math.sin(angle)], [0.0, 0.0, 0.0]])
    return syn.make_contacts(onset, duration, f, pts)


def _tangential_contacts(onset=0.3, duration=5.0, fz=-0.3):
    # Downward force at the front of the left rim: a pure wheel torque r*|fz| (plus f, M).
    pts = jnp.stack([syn.rim_point(VP, 0, 0.0), syn.rim_point(VP, 1, 0.0)])
    f = jnp.array([[0.0, 0.0, fz], [0.0, 0.0, 0.0]])
    return syn.make_contacts(onset, duration, f, pts)


@pytest.mark.parametrize("gain", [10.0, 25.0])
def test_force_observer_time_constant(gain):
    inp, tr = _sim(_radial_contacts(lateral=1.0), n=200, counts_per_rev=2**20)
    op = observer_params(VP, DT, k_force=gain)
    out = jax.jit(lambda s, p: scan_episode(make_force_observer(), s, p))(samples_from_arrays(inp, VP), op)
    k0 = 30
    t = np.arange(200 - k0) * DT
    err = np.asarray(out[k0:] - tr.force[k0:])
    tau = _fit_tau(t, err, 1e-10)
    assert abs(tau - 1.0 / gain) / (1.0 / gain) < TAU_FIT_EXACT
    # the discrete pole is exactly exp(-K T_s)
    ratio = np.linalg.norm(err[5]) / np.linalg.norm(err[4])
    assert ratio == pytest.approx(math.exp(-gain * DT), rel=1e-9)
    assert np.abs(err[-1]).max() < STEADY_FORCE * 1e3


def test_moment_observer_time_constant():
    gain = 10.0
    inp, tr = _sim(_radial_contacts(lateral=1.0), n=150, counts_per_rev=2**20)
    op = observer_params(VP, DT, k_moment=gain)
    out = jax.jit(lambda s, p: scan_episode(make_moment_observer(), s, p))(samples_from_arrays(inp, VP), op)
    k0 = 30
    err = np.asarray(out[k0:] - tr.moment[k0:])
    t = np.arange(err.shape[0]) * DT
    sel = slice(0, 40)
    tau = _fit_tau(t[sel], err[sel], STEADY_MOMENT)
    assert abs(tau - 1.0 / gain) * gain < TAU_FIT_MOMENT
    assert np.abs(err[-30:]).max() < STEADY_MOMENT


def test_wheel_torque_observer_time_constant():
    gain = 10.0
    inp, tr = _sim(_tangential_contacts(), n=150, counts_per_rev=2**20)
    op = observer_params(VP, DT, k_wheel=gain, tau_pd=0.005)
    out = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(samples_from_arrays(inp, VP), op)
    k0 = 30
    err = np.asarray(out.momentum[k0:, 0] - tr.wheel_torque[k0:, 0])
    t = np.arange(err.shape[0]) * DT
    sel = slice(3, 40)                     # after the fast pseudo-differentiator pole has died out
    tau = _fit_tau(t[sel], err[sel], STEADY_WHEEL)
    assert abs(tau - 1.0 / gain) * gain < TAU_FIT_WHEEL
    assert np.abs(err[-40:]).max() < STEADY_WHEEL
    # the untouched right wheel reads (almost) nothing although the body turns
    assert np.abs(np.asarray(out.momentum[:, 1])).max() < STEADY_WHEEL


def test_wheel_torque_forms_and_default_pd():
    """Default tau = 0.1 s and 4096 counts/rev: both forms converge to the torque;
    with K_we = 1/tau the two forms are the same filter (unit pseudo-differentiator)."""
    inp, tr = _sim(_tangential_contacts(), n=200, counts_per_rev=4096)
    op = observer_params(VP, DT)                          # K_we = 10 = 1/tau
    out = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(samples_from_arrays(inp, VP), op)
    np.testing.assert_allclose(out.momentum, out.direct, atol=1e-12)
    late = slice(120, 200)
    assert np.abs(np.asarray(out.momentum[late] - tr.wheel_torque[late])).max() < STEADY_WHEEL_4096
    # with another gain they differ, both still converge
    op2 = observer_params(VP, DT, k_wheel=20.0)
    out2 = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(samples_from_arrays(inp, VP), op2)
    assert np.abs(np.asarray(out2.momentum - out2.direct)).max() > 1e-4
    assert np.abs(np.asarray(out2.momentum[late] - tr.wheel_torque[late])).max() < STEADY_WHEEL_4096


def test_paper_pd_form_gain():
    """The paper's (25a, 25b) pseudo-differentiator reads a ramp T_s/(tau (1 - a)) high."""
    inp, tr = _sim(_tangential_contacts(), n=200, counts_per_rev=2**20)
    s = samples_from_arrays(inp, VP)
    op = observer_params(VP, DT)
    unit = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(s, op)
    paper = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(ObserverConfig(pd_form="paper")), s, p))(s, op)
    a = math.exp(-DT / 0.1)
    gain = DT / (0.1 * (1 - a))
    late = slice(150, 200)
    np.testing.assert_allclose(np.asarray(paper.momentum[late, 0]) / np.asarray(unit.momentum[late, 0]), gain, rtol=2e-3)


def test_free_wheels_read_no_torque_while_body_pitches():
    """Absolute wheel angle phi = theta + int gamma_y: a free wheel reads zero torque
    while the body pitches (a naive PD(theta) + gyro would read J tau gamma_y')."""
    # The body starts pitching at 2 rad/s and the controller stops it; no contact at all.
    pts = jnp.zeros((2, 3))
    f = jnp.zeros((2, 3))
    x0 = syn.FlyingState(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.array([0.0, 2.0, 0.0]),
                         jnp.zeros(2), jnp.zeros(2))
    con = syn.make_contacts(10.0, 1.0, f, pts)
    inp, tr = _sim(con, n=150, counts_per_rev=2**20, x0=x0)
    assert np.abs(np.asarray(inp.gyro[:, 1])).max() > 0.5      # the body does pitch (controller recovers)
    op = observer_params(VP, DT)
    out = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(samples_from_arrays(inp, VP, DT), op)
    assert np.abs(np.asarray(out.momentum[20:])).max() < 2e-3


def test_moment_observer_needs_wheel_gyroscopic_term():
    """With spinning wheels, dropping gamma x J(w_l + w_r) e_y (the paper's 3b) biases M^."""
    x0 = syn.FlyingState(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3),
                         jnp.zeros(2), jnp.array([80.0, 80.0]))
    inp, tr = _sim(_radial_contacts(onset=0.2), n=150, x0=x0, counts_per_rev=2**20)
    s = samples_from_arrays(inp, VP)
    op = observer_params(VP, DT)
    # the initial wheel rate is not known from one sample: start the observers at rest
    good = jax.jit(lambda s, p: scan_episode(make_moment_observer(), s, p))(s, op)
    bad = jax.jit(lambda s, p: scan_episode(make_moment_observer(ObserverConfig(wheel_gyroscopic=False)), s, p))(s, op)
    late = slice(100, 150)
    e_good = np.abs(np.asarray(good[late] - tr.moment[late])).max()
    e_bad = np.abs(np.asarray(bad[late] - tr.moment[late])).max()
    gyro_term = np.abs(VP.wheel_spin_inertia * 160.0 * np.asarray(inp.gyro[late])).max()
    assert e_good < STEADY_MOMENT * 3
    assert e_bad > 5 * e_good and e_bad > 0.3 * gyro_term


# ---------------------------------------------------------------- rolling mode

def _rolling(n=200, fx=-4.0, fy_l=0.0, onset=0.5, gz0=0.3, **kw):
    pts = jnp.zeros((2, 3))
    f = jnp.array([[fx / 2 - 0.2, fy_l, 0.0], [fx / 2 + 0.2, 0.0, 0.0]])  # unequal: a yaw moment 0.4 L
    con = syn.make_contacts(onset, 10.0, f, pts)
    return jax.jit(lambda c: syn.simulate_rolling(VP, c, n, gz0=gz0, counts_per_rev=2**22, **kw))(con)


@pytest.mark.parametrize("gains", [(10.0, 10.0, 10.0), (20.0, 5.0, 15.0)])
def test_rolling_observers_time_constants(gains):
    # rotors off: the rolling-frame pitch (needed to rotate f_in) does not enter the fit
    inp, tr = _rolling(rotor_speed=jnp.zeros(8))
    op = observer_params(VP, DT, k_roll=jnp.array(gains), tau_pd=0.002, tau_pitch=0.05)
    out = jax.jit(lambda s, p: scan_episode(make_rolling_observer(), s, p))(samples_from_arrays(inp, VP), op)
    k0 = 50
    t = np.arange(200 - k0) * DT
    ex = np.asarray(out.force[k0:, 0] - tr.force_roll[k0:, 0])
    ez = np.asarray(out.moment[k0:, 2] - tr.moment_roll[k0:, 2])
    sel = slice(2, 60)
    for err, k in ((ex, gains[0]), (ez, gains[2])):
        tau = _fit_tau(t[sel], err[sel], 0.02 * np.abs(err).max())   # above the quantisation noise
        assert abs(tau - 1.0 / k) * k < 0.03
    assert np.abs(ex[-30:]).max() < 0.02 and np.abs(ez[-30:]).max() < 0.01
    # (7b): the constraint force m_t v_x gamma_z - f_in,y', through its first-order filter
    a = math.exp(-gains[1] * DT)
    expect = np.zeros(200)
    for k in range(1, 200):
        expect[k] = a * expect[k - 1] + (1 - a) * float(tr.force_roll[k, 1])
    np.testing.assert_allclose(np.asarray(out.force[k0:, 1]), expect[k0:], atol=0.05)  # PD lag of v_x
    # the encoder odometry matches the rolling kinematics (6)
    np.testing.assert_allclose(out.v_x[k0:], tr.v_x[k0:], atol=5e-3)
    # pitch from the complementary filter
    assert np.abs(np.asarray(out.pitch[k0 + 50:]) - 0.05).max() < 0.005   # after the onset transient


def test_rolling_with_thrust():
    """Rotors tilted with the body push the vehicle: the rolling-frame pitch rotates f_in."""
    inp, tr = _rolling()
    op = observer_params(VP, DT, tau_pd=0.002, tau_pitch=0.2)
    out = jax.jit(lambda s, p: scan_episode(make_rolling_observer(), s, p))(samples_from_arrays(inp, VP), op)
    late = slice(150, 200)
    assert np.abs(np.asarray(out.force[late, 0] - tr.force_roll[late, 0])).max() < 0.05
    assert np.abs(np.asarray(out.moment[late, 2] - tr.moment_roll[late, 2])).max() < 0.01


def test_rolling_needs_effective_inertia():
    """Passive wheels: the ground traction that spins them up is not a collision; with
    m_t alone (the paper's 7a) an accelerating vehicle reads a phantom force 2J/r^2 v'."""
    inp, tr = _rolling(fx=0.0, onset=100.0, pitch=0.2)
    s = samples_from_arrays(inp, VP)
    op = observer_params(VP, DT, tau_pd=0.002, tau_pitch=0.05)
    good = jax.jit(lambda s, p: scan_episode(make_rolling_observer(), s, p))(s, op)
    bad = jax.jit(lambda s, p: scan_episode(make_rolling_observer(ObserverConfig(rolling_effective_inertia=False)), s, p))(s, op)
    late = slice(100, 200)
    assert np.abs(np.asarray(good.force[late, 0])).max() < 0.02
    vdot = np.gradient(np.asarray(tr.v_x), DT)[late]
    phantom = -2 * float(VP.wheel_spin_inertia) / float(VP.wheel_radius) ** 2 * vdot
    np.testing.assert_allclose(np.asarray(bad.force[late, 0]), phantom, rtol=0.05)


# ---------------------------------------------------------------- JAX properties

def _loss(op, samples):
    out = scan_episode(make_observer(), samples, op)
    return jnp.sum(out.f_hat ** 2) + jnp.sum(out.m_hat ** 2) + jnp.sum(out.mw_hat ** 2) + jnp.sum(out.f_roll ** 2)


def test_gradients_finite():
    """One gradient through a flying and a rolling episode (one compile)."""
    inp, tr = _sim(_tangential_contacts(fz=-1.0), n=150, counts_per_rev=2**20)
    rin, _ = _rolling(n=150)
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]) if jnp.ndim(a) else a,
                                  samples_from_arrays(inp, VP), samples_from_arrays(rin, VP))
    op = observer_params(VP, DT)
    g = jax.jit(jax.grad(lambda p: jnp.sum(jax.vmap(lambda s: _loss(p, s))(both))))(op)
    for name in ("k_force", "k_moment", "k_wheel", "k_roll", "tau_pd", "tau_pitch"):
        v = np.asarray(getattr(g, name))
        assert np.all(np.isfinite(v)), name
    for name in ("k_force", "k_moment", "k_wheel", "k_roll", "tau_pd"):
        assert np.all(np.asarray(getattr(g, name)) != 0), name
    for name in ("total_mass", "wheel_spin_inertia", "body_inertia", "c_t", "wheel_radius", "half_shaft"):
        assert np.all(np.isfinite(np.asarray(getattr(g.vehicle, name)))), name


def test_vmap_over_gains():
    inp, tr = _sim(_radial_contacts(lateral=1.0), n=150, counts_per_rev=2**20)
    s = samples_from_arrays(inp, VP)
    op = observer_params(VP, DT)
    gains = jnp.array([5.0, 10.0, 40.0])
    f = jax.jit(jax.vmap(lambda k: scan_episode(make_force_observer(), s, op._replace(k_force=k))))
    out = f(gains)
    for i, k in enumerate(np.asarray(gains)):
        one = scan_episode(make_force_observer(), s, op._replace(k_force=jnp.asarray(k)))
        np.testing.assert_allclose(out[i], one, rtol=1e-12, atol=1e-12)


def test_new_gain_does_not_recompile():
    inp, tr = _sim(_radial_contacts(), n=150, counts_per_rev=2**20)
    s = samples_from_arrays(inp, VP)
    traces = []

    def run(op, s):
        traces.append(1)
        return scan_episode(make_observer(), s, op)

    f = jax.jit(run)
    for k in (5.0, 10.0, 20.0):
        op = observer_params(VP, DT, k_force=k, k_moment=k, k_wheel=k, tau_pd=0.05 + k / 1000)
        jax.block_until_ready(f(op, s))
    op = observer_params(VP._replace(total_mass=VP.total_mass * 1.1), 0.02)
    jax.block_until_ready(f(op, s))
    assert len(traces) == 1


def test_float32():
    inp, tr = _sim(_tangential_contacts(fz=-1.0), n=150, counts_per_rev=2**20)
    s64 = samples_from_arrays(inp, VP)
    out64 = scan_episode(make_observer(), s64, observer_params(VP, DT))
    vp32 = VehicleParams.from_config(default(), dtype=jnp.float32)
    inp32 = inp._replace(accel=inp.accel.astype(jnp.float32), gyro=inp.gyro.astype(jnp.float32),
                         rotor_speed=inp.rotor_speed.astype(jnp.float32),
                         counts_per_rev=jnp.asarray(inp.counts_per_rev, jnp.float32))
    s32 = samples_from_arrays(inp32, vp32)
    out32 = jax.jit(lambda s, p: scan_episode(make_observer(), s, p))(s32, observer_params(vp32, DT))
    assert out32.f_hat.dtype == jnp.float32 and out32.mw_hat.dtype == jnp.float32
    np.testing.assert_allclose(out32.f_hat, out64.f_hat, atol=2e-3)
    np.testing.assert_allclose(out32.m_hat, out64.m_hat, atol=2e-3)
    np.testing.assert_allclose(out32.mw_hat, out64.mw_hat, atol=1e-3)


def test_encoder_increments_survive_many_turns_in_float32():
    """Counts far from zero (10^7): the increment form keeps float32 exact."""
    c = jnp.array([[10_000_000, -10_000_000], [10_000_001, -10_000_003]])[None]
    inp = syn.EstimatorInputs(jnp.zeros((1, 2, 3), jnp.float32), jnp.zeros((1, 2, 3), jnp.float32), c,
                              jnp.asarray(4096.0, jnp.float32), jnp.zeros((1, 2, 8), jnp.float32), jnp.zeros((1, 2), jnp.int32))
    vp32 = VehicleParams.from_config(default(), dtype=jnp.float32)
    s = samples_from_arrays(inp, vp32)
    np.testing.assert_allclose(np.asarray(s.dtheta[0, 1]), 2 * np.pi * np.array([1, -3]) / 4096, rtol=1e-6)
    # the first sample carries the start-up increment (here: the only interval's)
    np.testing.assert_array_equal(np.asarray(s.dtheta[0, 0]), np.asarray(s.dtheta[0, 1]))


START_WHEEL_TOL = 0.02    # [N m] wheel torque from the first sample, 12-bit encoders, spinning wheels
START_MOMENT_TOL = 0.05   # [N m]


def test_log_starting_with_spinning_wheels_has_no_transient_or_alarm():
    """A log cut mid-motion starts with the wheels spinning (here
    60 and 45 rad/s relative to the body, hovering, no contact).  The observers start
    from the logged rate (the mean increment of the first intervals), so neither the
    wheel-torque nor the moment observer shows a start-up transient, and the detector
    raises no alarm.  Started as if at rest (the old behaviour, emulated by zeroing
    the first increment) the same log reads a large spurious torque."""
    x0 = syn.FlyingState(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3),
                         jnp.array([0.3, 1.1]), jnp.array([60.0, 45.0]))
    con = syn.make_contacts(10.0, 1.0, jnp.zeros((2, 3)), jnp.zeros((2, 3)))
    inp, _ = _sim(con, n=100, counts_per_rev=4096, x0=x0)
    batch = jax.tree_util.tree_map(lambda x: x[None] if jnp.ndim(x) > 0 else x, inp)
    out = jax.jit(run_estimators)(batch, VP, estimator_params(VP, DT))
    assert not np.asarray(out.in_event).any()
    assert np.abs(np.asarray(out.mw_hat)).max() < START_WHEEL_TOL
    assert np.abs(np.asarray(out.m_hat)).max() < START_MOMENT_TOL
    # same through the observers-only driver
    s = samples_from_arrays(inp, VP, DT)
    op = observer_params(VP, DT)
    mw = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(s, op).momentum
    assert np.abs(np.asarray(mw)).max() < START_WHEEL_TOL
    # the test can fail: starting from rest gives a transient far above the tolerance
    s_rest = s._replace(dtheta=s.dtheta.at[0].set(0.0))
    mw_rest = jax.jit(lambda s, p: scan_episode(make_wheel_torque_observer(), s, p))(s_rest, op).momentum
    assert np.abs(np.asarray(mw_rest)).max() > 10 * START_WHEEL_TOL


QUANT_STD_TOL_REL = 0.08   # Monte Carlo: 64 episodes x 1500 samples (sampling error of a std ~1-3 %)


@pytest.mark.parametrize("bits", [8, 12])
def test_wheel_torque_on_quantised_counts_matches_theory(bits):
    """The wheel-torque observer (the library's own, both forms) on
    quantised counts of a free wheel has the noise std that
    ``quantization.torque_noise_std`` predicts (exact Lyapunov, unit PD form, the
    observer's K_we and tau).  The wheel turns at an irrational rate with a random
    code-wheel phase, so the quantisation error is white uniform (the theory's model)."""
    E, T = 64, 1500
    cpr = 2 ** bits
    rng = np.random.default_rng(bits)
    rate = 2 * np.pi * (3.0 + np.sqrt(2.0) + rng.uniform(0, 1, (E, 1))) / cpr / DT   # ~4-5 counts/sample
    theta = rate * (np.arange(T) * DT)[None] + rng.uniform(0, 2 * np.pi, (E, 1))
    counts = np.floor(theta[..., None] * cpr / (2 * np.pi) + rng.uniform(0, 1, (E, 1, 2))).astype(np.int64)
    z3 = jnp.zeros((E, T, 3))
    inp = syn.EstimatorInputs(z3.at[..., 2].set(9.81), z3, jnp.asarray(counts), jnp.asarray(float(cpr)),
                              jnp.zeros((E, T, 8)), jnp.zeros((E, T), jnp.int32))
    s = samples_from_arrays(inp, VP, DT)
    op = observer_params(VP, DT)                        # K_we = 10 /s, tau = 0.1 s
    out = jax.jit(jax.vmap(lambda s: scan_episode(make_wheel_torque_observer(), s, op)))(s)
    J = float(VP.wheel_spin_inertia)
    for est, series in (("momentum", out.momentum), ("direct", out.direct)):
        x = np.asarray(series)[:, 300:]                 # past the start-up (5 tau)
        x = x - x.mean(axis=1, keepdims=True)
        measured = x.std()
        theory = float(Q.torque_noise_std(bits, 0.1, DT, J, est, 10.0 if est == "momentum" else None, form="unit"))
        print(f"bits {bits} {est}: measured {measured:.3e} N m, theory {theory:.3e} N m")
        assert measured == pytest.approx(theory, rel=QUANT_STD_TOL_REL), (est, measured, theory)
