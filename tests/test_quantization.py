"""Encoder quantisation-noise theory: Lyapunov machinery, the paper's
(26), (27), (10) against the exact theory, Monte Carlo against the theory with
tolerances derived from the sample count, gradients against finite differences.

Named tolerances: closed forms vs Lyapunov are algebraic identities (RTOL_EXACT);
Monte Carlo is judged in units of its own derived standard error (Z_MC).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cio_jax.quantization as Q
from cio_jax.errors import ConfigError

RTOL_EXACT = 1e-11      # float64 identities (Lyapunov solve vs closed form)
Z_MC = 4.0              # Monte-Carlo acceptance, in derived standard errors
RTOL_FD = 1e-6          # gradients vs central finite differences

J = 0.00975             # Table 1 wheel spin inertia [kg m^2]
TS, TAU, S = 0.01, 0.1, 0.05   # the paper's worked example

# a grid of (tau, T_s) covering h = T_s/tau from 1e-3 to 3
GRID = [(0.1, 1e-4), (0.1, 0.01), (0.02, 0.01), (0.05, 0.05), (0.01, 0.03)]


def _brute_gain(sys, n=200000):
    """sum_k h[k]^2 by explicit recursion in NumPy (independent of the solver)."""
    A, b, c, d = (np.asarray(x) for x in sys)
    x, total = b.copy(), float(d) ** 2
    for _ in range(n):
        y = float(c @ x)
        total += y * y
        x = A @ x
        if abs(y) < 1e-30 and np.max(np.abs(x)) < 1e-30:
            break
    return total


# ------------------------------------------------------------------ Lyapunov (21, 22)

def test_lyapunov_kron_and_doubling_agree_and_solve_the_equation():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    A = jnp.asarray(0.95 * A / np.max(np.abs(np.linalg.eigvals(A))))
    B = rng.normal(size=(3, 3))
    Qm = jnp.asarray(B @ B.T)
    X1 = Q.solve_discrete_lyapunov(A, Qm, "kron")
    X2 = Q.solve_discrete_lyapunov(A, Qm, "doubling")
    np.testing.assert_allclose(X1, A @ X1 @ A.T + Qm, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(X1, X2, rtol=1e-9)
    assert X1.dtype == jnp.float64


def test_output_variance_equals_impulse_response_energy():
    sys = Q.LTISystem(jnp.array([[0.5, 0.2, 0.0], [-0.1, 0.7, 0.1], [0.0, 0.3, 0.2]]),
                      jnp.array([1.0, 0.5, -0.2]), jnp.array([0.3, -1.0, 2.0]), jnp.asarray(0.7))
    assert bool(Q.is_stable(sys))
    np.testing.assert_allclose(Q.noise_gain(sys), _brute_gain(sys), rtol=1e-12)
    np.testing.assert_allclose(Q.output_variance(sys, 2.5), 2.5 * _brute_gain(sys), rtol=1e-12)
    h = Q.impulse_response(sys, 400)
    np.testing.assert_allclose(jnp.sum(h**2), _brute_gain(sys), rtol=1e-12)


def test_series_is_the_convolution_of_impulse_responses():
    s1, s2 = Q.pseudo_differentiator(0.1, 0.01), Q.momentum_observer(7.0, 0.01)
    h = Q.impulse_response(Q.series(s1, s2), 300)
    h1, h2 = Q.impulse_response(s1, 300), Q.impulse_response(s2, 300)
    np.testing.assert_allclose(h, jnp.convolve(h1, h2)[:300], rtol=1e-12, atol=1e-12)


def test_unstable_system_is_flagged():
    sys = Q.LTISystem(jnp.array([[1.01]]), jnp.array([1.0]), jnp.array([1.0]), jnp.asarray(0.0))
    assert not bool(Q.is_stable(sys))


# --------------------------------------------------------------------- (25), (26)

@pytest.mark.parametrize("tau,ts", GRID)
def test_eq26_is_exact_for_the_discretised_pseudo_differentiator(tau, ts):
    bits = 9.0
    sys = Q.pseudo_differentiator(tau, ts)
    lyap = Q.output_variance(sys, Q.quantization_variance(bits))
    np.testing.assert_allclose(Q.one_stage_variance(bits, tau, ts), lyap, rtol=RTOL_EXACT)
    if ts / tau >= 1e-2:   # the brute-force sum needs ~ 30 tau/T_s terms
        np.testing.assert_allclose(lyap, _brute_gain(sys) * Q.quantization_variance(bits), rtol=1e-10)


def test_pseudo_differentiator_transfer_function_and_ramp_gain():
    # H(z) = (1/tau)(1 - z^-1)/(1 - a z^-1): h[0] = 1/tau, h[n] = -(1-a) a^(n-1) / tau
    tau, ts = 0.1, 0.01
    a = math.exp(-ts / tau)
    h = np.asarray(Q.impulse_response(Q.pseudo_differentiator(tau, ts), 50))
    n = np.arange(1, 50)
    np.testing.assert_allclose(h, np.r_[1 / tau, -(1 - a) * a ** (n - 1) / tau], rtol=1e-12)
    # a unit ramp settles to the slope times h/(1 - e^-h)
    h = np.asarray(Q.impulse_response(Q.pseudo_differentiator(tau, ts), 400))
    ramp_out = np.convolve(h, np.arange(400) * ts)[:400]
    np.testing.assert_allclose(ramp_out[-1], Q.derivative_gain(tau, ts), rtol=1e-12)
    assert float(Q.derivative_gain(tau, ts)) == pytest.approx(1.0508, abs=1e-4)


# ------------------------------------------------------------- (27) vs exact cascade

@pytest.mark.parametrize("tau,ts", GRID)
def test_exact_cascade_differs_from_eq27_by_the_predicted_factor(tau, ts):
    bits = 9.0
    V = Q.quantization_variance(bits)
    lyap = Q.output_variance(Q.estimator_system(tau, ts), V)
    np.testing.assert_allclose(Q.two_stage_variance_exact(bits, tau, ts), lyap, rtol=RTOL_EXACT)
    a = math.exp(-ts / tau)
    ratio = lyap / Q.two_stage_variance_paper(bits, tau, ts)
    np.testing.assert_allclose(ratio, (a + 3) / (2 * (1 + a)), rtol=RTOL_EXACT)
    np.testing.assert_allclose(ratio, Q.cascade_ratio(tau, tau, ts), rtol=RTOL_EXACT)
    # (27) is the white-input cascade, i.e. (26) applied twice
    np.testing.assert_allclose(Q.torque_noise_gain(tau, ts, 1.0, formula="paper27") * V,
                               Q.two_stage_variance_paper(bits, tau, ts), rtol=RTOL_EXACT)
    assert float(ratio) > 1.0


def test_unequal_cascade_ratio_and_momentum_observer():
    tau, ts, K = 0.1, 0.01, 25.0
    G = Q.torque_noise_gain(tau, ts, J, "momentum", K, "exact")
    Gw = Q.torque_noise_gain(tau, ts, J, "momentum", K, "paper27")
    np.testing.assert_allclose(G / Gw, Q.cascade_ratio(tau, 1 / K, ts), rtol=RTOL_EXACT)
    # the (5c) observer, discretised by ZOH, is a (25) stage with tau = 1/K
    for x, y in zip(Q.momentum_observer(K, ts), Q.pseudo_differentiator(1 / K, ts)):
        np.testing.assert_allclose(x, y, rtol=1e-14)
    # with K = 1/tau (Table 1 and the worked example) momentum == direct ...
    np.testing.assert_allclose(Q.torque_noise_gain(tau, ts, J, "momentum", 1 / tau),
                               Q.torque_noise_gain(tau, ts, J, "direct"), rtol=RTOL_EXACT)
    # ... and a faster observer is noisier
    assert float(G) > float(Q.torque_noise_gain(tau, ts, J, "direct"))


def test_unit_form_is_the_unit_ramp_gain_recursion():
    # y[k] = a y[k-1] + (1 - a)/T_s (xi[k] - xi[k-1])  (cio_jax.observers' default pd_form)
    tau, ts, K = 0.1, 0.01, 40.0
    a = math.exp(-ts / tau)
    h = np.asarray(Q.impulse_response(Q.pseudo_differentiator(tau, ts, "unit"), 60))
    n = np.arange(1, 60)
    np.testing.assert_allclose(h, np.r_[(1 - a) / ts, -(1 - a) ** 2 * a ** (n - 1) / ts], rtol=1e-12)
    h4 = np.asarray(Q.impulse_response(Q.pseudo_differentiator(tau, ts, "unit"), 400))
    np.testing.assert_allclose(np.convolve(h4, np.arange(400) * ts)[399], 1.0, rtol=1e-12)
    for x, y in zip(Q.momentum_observer(K, ts, "unit"), Q.pseudo_differentiator(1 / K, ts, "unit")):
        np.testing.assert_allclose(x, y, rtol=1e-14)
    # the unit form is the paper's divided by its ramp gain, per stage
    for est, gain, t2 in (("direct", None, tau), ("momentum", K, 1 / K)):
        for f in ("exact", "paper27"):
            r_p = float(Q.required_bits(S, tau, ts, J, est, gain, f))
            r_u = float(Q.required_bits(S, tau, ts, J, est, gain, f, form="unit"))
            kk = float(Q.derivative_gain(tau, ts) * Q.derivative_gain(t2, ts))
            assert r_u == pytest.approx(r_p - math.log2(kk), rel=1e-12)
    assert float(Q.required_bits(S, TAU, TS, J, form="unit")) == pytest.approx(6.6744, abs=5e-5)


# ---------------------------------------------------------------- resolution rule (10)

def test_worked_example_numbers():
    r = {f: float(Q.required_bits(S, TAU, TS, J, formula=f)) for f in Q.FORMULAS}
    h = TS / TAU
    # (27) solved for q: the consistent version of (10)
    r27 = math.log2(2 * math.pi * math.sqrt(3) * J * math.exp(h) / (S * TAU**2 * (math.exp(h) + 1)))
    # (10) as printed
    r10 = math.log2(2 * math.pi * J / (TAU**2 * S) * math.sqrt(3 * math.exp(h) / (4 + math.exp(-h))))
    assert r["paper27"] == pytest.approx(r27, rel=1e-12)
    assert r["paper10"] == pytest.approx(r10, rel=1e-12)
    assert r["exact"] == pytest.approx(r27 + 0.5 * math.log2((math.exp(-h) + 3) / (2 * (1 + math.exp(-h)))),
                                       rel=1e-12)
    assert (round(r["exact"], 4), round(r["paper27"], 4), round(r["paper10"], 4)) == (6.8175, 6.7997, 6.6544)
    # the paper's 7.1865 bit: (27) with its *variance* set to the 3-sigma level 0.05/(3J)
    q = math.sqrt(S / (3 * J) * 3 * TAU**4 * (math.exp(h) + 1) ** 2 / math.exp(2 * h))
    assert math.log2(2 * math.pi / q) == pytest.approx(7.1865, abs=5e-5)
    # momentum with K = 10 = 1/tau: same numbers
    assert float(Q.required_bits(S, TAU, TS, J, "momentum", 10.0)) == pytest.approx(r["exact"], rel=1e-12)


@pytest.mark.parametrize("estimator,gain", [("direct", None), ("momentum", 30.0)])
def test_integer_bits_is_the_least_meeting_the_rule(estimator, gain):
    for signal in (0.01, 0.05, 0.3):
        r = Q.required_bits(signal, TAU, TS, J, estimator, gain)
        n = int(Q.integer_bits(r))
        s = lambda b: 3 * float(Q.torque_noise_std(b, TAU, TS, J, estimator, gain))  # noqa: E731
        assert s(n) <= signal < s(n - 1)
        assert s(float(r)) == pytest.approx(signal, rel=1e-12)


def test_bad_arguments_raise_config_errors():
    with pytest.raises(ConfigError, match="tau"):
        Q.required_bits(S, -0.1, TS, J)
    with pytest.raises(ConfigError, match="ts"):
        Q.required_bits(S, TAU, 0.0, J)
    with pytest.raises(ConfigError, match="formula"):
        Q.required_bits(S, TAU, TS, J, formula="paper99")
    with pytest.raises(ConfigError, match="gain"):
        Q.torque_noise_gain(TAU, TS, J, "momentum", None)


def test_sweeping_tau_does_not_recompile():
    traces = []

    def f(tau, ts):
        traces.append(1)
        return Q.required_bits(S, tau, ts, J, "momentum", 10.0)

    g = jax.jit(f)
    a = g(jnp.asarray(0.1), jnp.asarray(0.01))
    b = g(jnp.asarray(0.05), jnp.asarray(0.02))
    assert len(traces) == 1 and float(a) != float(b)


# ---------------------------------------------------------------------- gradients

def _fd(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@pytest.mark.parametrize("estimator,gain,form", [("direct", None, "paper"), ("momentum", 10.0, "paper"),
                                                 ("momentum", 40.0, "paper"), ("direct", None, "unit")])
def test_gradients_are_finite_and_match_finite_differences(estimator, gain, form):
    sens = jax.jit(Q.noise_sensitivity, static_argnames=("estimator", "gain", "form"))(
        8.0, S, TAU, TS, J, estimator, gain, form)
    for v in sens:
        assert bool(jnp.isfinite(v))
    sig = lambda tau, ts: Q.torque_noise_std(8.0, tau, ts, J, estimator, gain, form=form)  # noqa: E731
    rb = lambda tau, ts: Q.required_bits(S, tau, ts, J, estimator, gain, form=form)  # noqa: E731
    np.testing.assert_allclose(sens.dsigma_dtau, _fd(lambda t: sig(t, TS), TAU, 1e-6), rtol=RTOL_FD)
    np.testing.assert_allclose(sens.dsigma_dts, _fd(lambda t: sig(TAU, t), TS, 1e-7), rtol=RTOL_FD)
    np.testing.assert_allclose(sens.dbits_dtau, _fd(lambda t: rb(t, TS), TAU, 1e-6), rtol=RTOL_FD)
    np.testing.assert_allclose(sens.dbits_dts, _fd(lambda t: rb(TAU, t), TS, 1e-7), rtol=RTOL_FD)
    assert float(sens.dsigma_dtau) < 0
    # paper form: slower sampling is noisier; unit form: the output scale falls with T_s
    assert (float(sens.dsigma_dts) > 0) == (form == "paper")


def test_gradient_through_doubling_matches_kron():
    def g(tau, method):
        sys = Q.estimator_system(tau, TS, J)
        return Q.output_variance(sys, 1.0, method=method)

    d1 = jax.grad(lambda t: g(t, "kron"))(TAU)
    d2 = jax.grad(lambda t: g(t, "doubling"))(TAU)
    assert bool(jnp.isfinite(d1)) and float(d1) == pytest.approx(float(d2), rel=1e-8)


def test_optimal_time_constants_under_bandwidth_constraint():
    w_b = 10.0
    d = jax.jit(Q.optimal_time_constants, static_argnames=("n_grid", "newton_steps"))(S, TS, J, w_b)
    np.testing.assert_allclose(Q.bandwidth(d.t1, d.t2), w_b, rtol=1e-9)
    np.testing.assert_allclose(d.t1, d.t2, rtol=1e-6)          # the symmetric split is optimal
    np.testing.assert_allclose(d.t1, math.sqrt(math.sqrt(2) - 1) / w_b, rtol=1e-6)
    assert abs(float(d.grad_at_optimum)) < 1e-6
    # any other split on the constraint needs more bits
    for x in (0.1, 0.3, 0.6, 0.9):
        t1, t2 = math.sqrt(x) / w_b, math.sqrt((1 - x) / (1 + x)) / w_b
        assert float(Q.cascade_required_bits(S, t1, t2, TS, J)) > float(d.bits)
    # and the equal-stage tau obeying the constraint is faster than the paper's 0.1 s
    assert float(Q.bandwidth(TAU, TAU)) < w_b and float(d.tau_equal) < TAU


# --------------------------------------------------------------------- Monte Carlo

MC = jax.jit(Q.monte_carlo_cascade, static_argnames=("n_episodes", "n_steps", "n_burn", "form"))
E, N, NB = 8, 3000, 700   # episodes, samples per episode after burn-in, burn-in (>= 30 t/T_s + margin)

# One compiled run for every Monte-Carlo test (swept quantities are arrays).
# Rows 0-3: direct estimator, white error, h = T_s/tau = 0.1 (the paper), 0.5, 1, 2.
# Row 4: momentum observer, tau = 0.05, K_we = 50 (t2 = 1/K = 0.02), white error.
# Row 5: direct, the paper's filter, a slow smooth wheel (0.01 counts/sample).
CFG = np.array([  # bits, t1, t2, T_s, counts/sample, mod_depth, jitter
    [7.0, 0.1, 0.1, 0.01, 10.0, 0.0, 1.0],
    [12.0, 0.02, 0.02, 0.01, 10.0, 0.0, 1.0],
    [6.0, 0.05, 0.05, 0.05, 10.0, 0.0, 1.0],
    [9.0, 0.01, 0.01, 0.02, 10.0, 0.0, 1.0],
    [8.0, 0.05, 0.02, 0.01, 5.0, 0.0, 1.0],
    [7.0, 0.1, 0.1, 0.01, 0.01, 0.2, 0.0],
])
WHITE = np.array([0, 1, 2, 3, 4])


def _run_cfg(key, form="paper"):
    bits, t1, t2, ts, c, depth, jit = CFG.T
    motion = Q.WheelMotion(jnp.asarray(c), jnp.zeros(6), jnp.asarray(depth), jnp.ones(6), jnp.asarray(jit))
    return MC(key, bits, t1, t2, ts, motion, inertia=J, n_episodes=E, n_steps=N, n_burn=NB, form=form)


@pytest.fixture(scope="module")
def mc():
    return _run_cfg(jax.random.PRNGKey(42))


def _sys(i):
    bits, t1, t2, ts = CFG[i, :4]
    return Q.series(Q.pseudo_differentiator(t1, ts), Q.LTISystem(*(J * x if k >= 2 else x for k, x in
                    enumerate(Q.pseudo_differentiator(t2, ts))))), Q.quantization_variance(bits)


def test_error_is_white_uniform_under_white_motion(mc):
    V = np.asarray(Q.quantization_variance(CFG[WHITE, 0]))
    # mean of xi^2 for iid uniform: relative sd sqrt(Var(xi^2)/V^2 / (N E)) = sqrt(0.8 / (N E))
    z = (np.asarray(mc.error_var)[WHITE].mean(-1) / V - 1) / math.sqrt(0.8 / (N * E))
    assert np.all(np.abs(z) < Z_MC), z
    # lag-1 correlation of an iid sequence: sd 1/sqrt(N E)
    assert np.all(np.abs(np.asarray(mc.error_lag1)[WHITE].mean(-1)) < Z_MC / math.sqrt(N * E))


def test_cascade_helper_matches_estimator_system():
    for i, est, gain in ((0, "direct", None), (4, "momentum", 50.0)):
        sys, V = _sys(i)
        ref = Q.estimator_system(CFG[i, 1], CFG[i, 3], J, est, gain)
        np.testing.assert_allclose(Q.noise_gain(sys), Q.noise_gain(ref), rtol=RTOL_EXACT)


def test_monte_carlo_matches_exact_theory_and_rejects_the_white_cascade(mc):
    rejected = 0
    for i in WHITE:
        bits, t1, t2, ts = CFG[i, :4]
        sys, V = _sys(i)
        exact = float(Q.output_variance(sys, V))
        se, n_eff = Q.mc_standard_error(sys, V, N, E, length=1024)
        m = float(mc.torque_var[i].mean())
        assert abs(m - exact) < Z_MC * float(se), (i, m / exact, float(se) / exact)
        # the derived standard error agrees with the spread over episodes (chi^2 with E-1 = 7 dof:
        # the ratio of sds lies in [0.35, 1.65] with probability > 0.999)
        emp = float(mc.torque_var[i].std(ddof=1)) / math.sqrt(E)
        assert 0.35 < emp / float(se) < 1.65, emp / float(se)
        assert 0 < float(n_eff)
        # (27) / the white cascade is off by the predicted factor; where that exceeds the MC
        # resolution, MC rejects it
        white = exact / float(Q.cascade_ratio(t1, t2, ts))
        if abs(exact - white) > 3 * Z_MC * float(se):
            assert abs(m - white) > Z_MC * float(se)
            rejected += 1
        # first stage (the wheel rate) against (26)
        sys1 = Q.pseudo_differentiator(t1, ts)
        se1, _ = Q.mc_standard_error(sys1, V, N, E, length=1024)
        v26 = float(Q.one_stage_variance(bits, t1, ts))
        assert abs(float(mc.velocity_var[i].mean()) - v26) < Z_MC * float(se1)
        # white error: the output is close to uniform (the feedthrough d xi carries much of the
        # variance), lighter-tailed than a Gaussian, which would put 0.27 % of samples beyond 3 sigma
        assert float(mc.torque_exceed[i].mean()) < 1e-3
    assert rejected >= 3   # h = 0.5, 1, 2 and the momentum row: the test above did bite


def test_white_noise_assumption_fails_for_a_slow_wheel(mc):
    # 0.01 counts/sample = 0.1 count per tau: the error is a slow sawtooth
    sys, V = _sys(5)
    exact = float(Q.output_variance(sys, V))
    ratio = float(mc.torque_var[5].mean()) / exact
    assert 0.2 < ratio < 0.5                                   # RMS well below the theory (~0.32) ...
    assert float(mc.torque_peak[5].max()) > 3 * math.sqrt(exact)   # ... yet count steps exceed 3 sigma
    assert float(mc.torque_exceed[5].mean()) > 0.005           # about once per count (c = 0.01)
    assert float(mc.error_lag1[5].mean()) > 0.8


def test_monte_carlo_wrapper_maps_estimators_to_cascades(monkeypatch):
    import cio_jax.quantization._montecarlo as M

    seen = []
    monkeypatch.setattr(M, "monte_carlo_cascade", lambda key, bits, t1, t2, ts, motion, **kw: seen.append(
        (float(t1), float(t2))))
    M.monte_carlo(None, 8.0, 0.05, 0.01, Q.white_motion(), estimator="momentum", gain=50.0)
    M.monte_carlo(None, 8.0, 0.05, 0.01, Q.white_motion(), estimator="direct")
    assert seen == [(0.05, 0.02), (0.05, 0.05)]


def test_monte_carlo_sweep_does_not_recompile(mc):
    bits, t1, t2, ts, c, depth, jit = CFG.T
    motion = Q.WheelMotion(jnp.asarray(c), jnp.zeros(6), jnp.asarray(depth), jnp.ones(6), jnp.asarray(jit))
    before = MC._cache_size()
    r = MC(jax.random.PRNGKey(1), bits + 1.0, t1 * 1.5, t2, ts, motion, inertia=J,
           n_episodes=E, n_steps=N, n_burn=NB, form="paper")
    assert MC._cache_size() == before
    assert r.torque_var.shape == (6, E)


def test_monte_carlo_unit_form_scales_exactly(mc):
    r = _run_cfg(jax.random.PRNGKey(42), form="unit")
    k = [float(Q.derivative_gain(t1, ts) * Q.derivative_gain(t2, ts)) for _, t1, t2, ts in CFG[:, :4]]
    np.testing.assert_allclose(np.asarray(r.torque_var),
                               np.asarray(mc.torque_var) / np.square(k)[:, None], rtol=1e-9)
    np.testing.assert_allclose(r.error_var, mc.error_var, rtol=1e-12)
