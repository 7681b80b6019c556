"""Detector (8), event logic, scoring rule, run_estimators, inputs from logs, cio detect."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax import detection
from cio_jax.cli import main
from cio_jax.detection import (
    DetectorConfig,
    count_windows,
    detector_init,
    detector_params,
    detector_step,
    episode_counts,
    evaluation_function,
    score,
)
from cio_jax.errors import ConfigError, SchemaError
from cio_jax.io import FlightLog, Truth, read_log, write_log
from cio_jax.metrics import plot_detection
from cio_jax.pipeline import DetectOptions, estimator_params, detect_log, run_estimators
from cio_jax.model import default
from cio_jax.observers import synthetic as syn

VP = default().params()
DT = 0.01


def _detect(mag, **kw):
    """Run the detector on a force-only sqrt(W) sequence ``mag``."""
    dp = detector_params(VP, **kw)
    f = jnp.stack([jnp.asarray(mag, float), jnp.zeros(len(mag)), jnp.zeros(len(mag))], -1)
    z3, z2 = jnp.zeros(3), jnp.zeros(2)

    def step(s, fk):
        return detector_step(s, fk, z3, z2, dp, jnp.asarray(DT), ("force",))

    _, out = jax.lax.scan(step, detector_init(jnp.float64), f)
    return out


def test_evaluation_function_weights():
    f = jnp.array([3.0, 0.0, 4.0])
    m = jnp.array([0.0, 0.3125, 0.0])
    mw = jnp.array([0.2667, 0.0])
    w = detector_params(VP).weights
    assert float(evaluation_function(f, m, mw, w)) == pytest.approx(25.0 + 1.0 + 1.0)
    assert float(evaluation_function(f, m, mw, w, ("wheel",))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="terms"):
        DetectorConfig(terms=("force", "torque"))


def test_hysteresis_and_min_duration():
    mag = np.zeros(40)
    mag[5:7] = 3.0            # 2 samples above: shorter than min_duration = 3 samples
    mag[10:20] = 3.0          # on at 10, confirmed at 12
    mag[20:25] = 1.6          # below on (2.0), above off (1.5): stays on
    mag[25:30] = 1.0          # off at 25
    out = _detect(mag, threshold_on=2.0, threshold_off=1.5, min_duration=0.03)
    ine = np.asarray(out.in_event)
    assert not ine[:10].any()
    assert np.nonzero(np.asarray(out.onset))[0].tolist() == [12]
    assert np.nonzero(np.asarray(out.offset))[0].tolist() == [25]
    assert ine[12:25].all() and not ine[25:].any()
    n = np.asarray(out.normal_hat)
    np.testing.assert_allclose(n[15], [1.0, 0.0, 0.0])
    assert np.all(n[30] == 0)
    # min_duration 0: declared on the crossing sample
    out0 = _detect(mag, threshold_on=2.0, min_duration=0.0)
    assert np.nonzero(np.asarray(out0.onset))[0].tolist()[:2] == [5, 10]
    # sqrt(W) and its gradient are finite at W = 0
    g = jax.grad(lambda x: jnp.sum(_detect(x, threshold_on=2.0).sqrt_W))(jnp.zeros(40))
    assert np.all(np.isfinite(np.asarray(g)))


class _Out:
    def __init__(self, onset, in_event, f_hat=None, m_hat=None):
        self.onset, self.in_event = onset, in_event
        self.f_hat = np.zeros(onset.shape + (3,)) if f_hat is None else f_hat
        self.m_hat = np.zeros(onset.shape + (3,)) if m_hat is None else m_hat


def test_matching_rule():
    T = 1000
    c = np.zeros((1, T), bool)
    c[0, 100:120] = True      # event A
    c[0, 300:310] = True      # event B
    c[0, 600:650] = True      # event C (missed)
    c[0, 700:705] = True      # event D; window starts 5 samples early
    ine = np.zeros((1, T), bool)
    ine[0, 103:125] = True    # hit A, latency 0.03 s
    ine[0, 130:135] = True    # onset 130 = 120 + 10 <= late 30 samples: duplicate in A's window
    ine[0, 335:340] = True    # onset 335 = 310 + 25: hit B (late window), latency 0.35 s
    ine[0, 500:510] = True    # false alarm
    ine[0, 696:702] = True    # onset 696 >= 700 - 5: hit D, latency -0.04 s
    on = ine & ~np.concatenate([np.zeros((1, 1), bool), ine[:, :-1]], axis=1)
    f_hat = np.zeros((1, T, 3))
    f_hat[0, :, 0] = 1.0
    normal = np.zeros((1, T, 3))
    normal[0, :, 0] = 1.0
    normal[0, 300:310] = [0.0, 1.0, 0.0]   # B's truth normal is 90 deg off
    force = np.zeros((1, T, 3))
    force[0, c[0], 0] = 2.0
    truth = {"in_collision": c, "normal": normal, "contact_force": force}
    m = score(_Out(on, ine, f_hat), truth, DT, early=0.05, late=0.3, merge_gap=0.0)
    assert m["n_truth"] == 4 and m["n_hits"] == 3 and m["n_detected"] == 5
    assert m["n_duplicates"] == 1 and m["n_false_alarms"] == 1
    assert m["recall"] == pytest.approx(0.75) and m["precision"] == pytest.approx(0.6)
    assert m["false_alarms_per_min"] == pytest.approx(1 / (T * DT / 60))
    assert m["onset_latency_s"] == pytest.approx((0.03 + 0.35 - 0.04) / 3)
    assert m["normal_angle_err_deg"] == pytest.approx(30.0)
    assert m["force_rmse"] == pytest.approx(1.0)
    # no truth events / no detections: undefined metrics are None, not NaN
    m0 = score(_Out(np.zeros((1, 50), bool), np.zeros((1, 50), bool)), {"in_collision": np.zeros((1, 50), bool)}, DT)
    assert m0["recall"] is None and m0["precision"] is None and m0["false_alarms_per_min"] == 0


@functools.lru_cache(maxsize=1)
def _flying_batch():
    """Two noisy flying episodes with 6, 0.5 and 9 N contacts (simulated once per session)."""
    pts = jnp.stack([syn.rim_point(VP, 0, 0.0), syn.rim_point(VP, 1, 0.0)])
    F = jnp.zeros((3, 2, 3)).at[:, 0, 0].set(-jnp.array([6.0, 0.5, 9.0]))
    con = syn.make_contacts(jnp.array([0.5, 1.3, 2.1]), 0.2, F, jnp.broadcast_to(pts, (3, 2, 3)), ramp=0.03)
    noise = syn.SensorNoise(accel_std=0.2, gyro_std=0.005)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    inp, tr = jax.jit(jax.vmap(lambda k: syn.simulate_flying(VP, con, 300, noise=noise, key=k, substeps=4)))(keys)
    return inp._replace(counts_per_rev=inp.counts_per_rev[0]), tr


def test_run_estimators_flying_and_no_recompile():
    inp, tr = _flying_batch()
    traces = []

    def run(inp, vp, st):
        traces.append(1)
        return run_estimators(inp, vp, st)

    f = jax.jit(run)
    out = f(inp, VP, estimator_params(VP, DT, threshold_on=2.0))
    assert out.f_hat.shape == (2, 300, 3) and out.mw_hat.shape == (2, 300, 2) and out.W.shape == (2, 300)
    assert out.in_event.dtype == jnp.bool_ and out.normal_hat.shape == (2, 300, 3)
    truth = {"in_collision": np.asarray(tr.in_collision), "contact_force": np.asarray(tr.force),
             "contact_moment": np.asarray(tr.moment), "normal": np.asarray(tr.normal)}
    m = score(out, truth, DT)
    assert m["n_truth"] == 6
    assert m["recall"] == pytest.approx(4 / 6)          # the 0.5 N contacts are below threshold
    assert m["precision"] == 1.0 and m["false_alarms_per_min"] == 0.0
    assert 0.0 < m["onset_latency_s"] < 0.1
    assert m["normal_angle_err_deg"] < 10.0
    for k in ("recall", "precision", "false_alarms_per_min", "onset_latency_s", "normal_angle_err_deg",
              "force_rmse", "moment_rmse"):
        assert k in m
    # new thresholds and gains: same compiled function
    st2 = estimator_params(VP, DT, threshold_on=0.3, min_duration=0.05, k_force=20.0, tau_pd=0.05)
    out2 = f(inp, VP, st2)
    assert len(traces) == 1
    assert score(out2, truth, DT)["n_detected"] >= m["n_detected"]


def test_run_estimators_rolling_mode():
    f = jnp.array([[-3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    con = syn.make_contacts(1.0, 0.3, f, jnp.zeros((2, 3)), ramp=0.03)
    inp, tr = jax.jit(lambda c: syn.simulate_rolling(VP, c, 250, v0=0.0, rotor_speed=jnp.zeros(8)))(con)
    inp = jax.tree_util.tree_map(lambda x: x[None] if jnp.ndim(x) else x, inp)
    out = jax.jit(run_estimators)(inp, VP, estimator_params(VP, DT, threshold_on=2.0))
    m = score(out, {"in_collision": np.asarray(tr.in_collision)[None], "contact_force": np.asarray(tr.force)[None]}, DT)
    assert m["recall"] == 1.0 and m["precision"] == 1.0
    # the estimated normal points backwards (the obstacle is in front)
    assert m["normal_angle_err_deg"] < 5.0


def _flightlog(inp, tr, drop=None):
    E, T = inp.accel.shape[:2]
    kw = dict(time=np.broadcast_to(np.arange(T) * DT, (E, T)).copy(), accel=np.asarray(inp.accel, np.float64),
              gyro=np.asarray(inp.gyro, np.float64), mode=np.asarray(inp.mode, np.int8),
              encoder_counts=np.asarray(inp.counts, np.int64), counts_per_rev=int(inp.counts_per_rev),
              rotor_speed=np.asarray(inp.rotor_speed, np.float64),
              truth=Truth(contact_force=np.asarray(tr.force, np.float64), contact_moment=np.asarray(tr.moment, np.float64),
                          in_collision=np.asarray(tr.in_collision, bool), normal=np.asarray(tr.normal, np.float64)),
              vehicle_toml=default().to_toml())
    for k in drop or ():
        kw[k] = None
    return FlightLog(**kw)


def test_bad_logs_name_the_field():
    inp, tr = _flying_batch()
    with pytest.raises(SchemaError, match="/encoder/counts"):
        detection.inputs_from_log(_flightlog(inp, tr, drop=("encoder_counts", "counts_per_rev")))
    with pytest.raises(SchemaError, match="/rotor/speed or /rotor/pwm"):
        detection.inputs_from_log(_flightlog(inp, tr, drop=("rotor_speed",)))
    with pytest.raises(SchemaError, match="/imu/accel"):
        detection.inputs_from_log(_flightlog(inp, tr, drop=("accel",)))
    log = _flightlog(inp, tr)
    t = log.time.copy()
    t[0, 10:] += 0.005
    with pytest.raises(SchemaError, match="/time"):
        detection.inputs_from_log(log.replace(time=t))


def test_detect_log_on_a_flying_log(tmp_path):
    inp, tr = _flying_batch()
    log = read_log(write_log(tmp_path / "fly.h5", _flightlog(inp, tr)))
    res = detect_log(log, runner=jax.jit(run_estimators, static_argnames="config"))
    rep = res.to_dict()
    assert rep["recall"] == pytest.approx(4 / 6) and rep["precision"] == 1.0 and rep["n_events"] == 4
    paths = plot_detection(res, tmp_path / "plots", truth=log.truth)
    assert len(paths) == 4   # per episode: the whole log, its events zoomed
    assert (tmp_path / "plots" / "detect_ep000.png").stat().st_size > 0
    with pytest.raises(ConfigError, match="'torque' is not a term") as e:
        DetectOptions(terms="force,torque")
    assert e.value.field == "terms"
    # a log without encoders runs the force and moment observers alone, and says so
    log2 = _flightlog(inp, tr, drop=("encoder_counts", "counts_per_rev"))
    res2 = detect_log(log2)
    assert res2.choice.reasons["wheel"] == "left out: the log has no /encoder/counts"
    assert res2.terms == ("force", "moment")
    # asking for a term the log cannot feed is one clear error
    with pytest.raises(SchemaError, match="/encoder/counts") as e:
        detect_log(log2, options=DetectOptions(terms="force,wheel"))
    assert e.value.field == "terms"


def test_cli_detect_errors_are_one_line(tmp_path, capsys):
    inp, tr = _flying_batch()
    path = write_log(tmp_path / "noenc.h5", _flightlog(inp, tr, drop=("encoder_counts", "counts_per_rev")))
    assert main(["detect", str(path), "--terms", "force,torque"]) == 2
    assert "--terms" in capsys.readouterr().err
    assert main(["detect", str(path), "--terms", "force,wheel"]) == 2
    err = capsys.readouterr().err
    assert "--terms: 'wheel' cannot run on this log" in err and "/encoder/counts" in err and "Traceback" not in err


def test_flickering_contact_is_one_event():
    c = np.zeros((1, 200), bool)
    c[0, [50, 51, 55, 56, 57, 62]] = True      # bounces, gaps <= 0.1 s
    c[0, 150:152] = True                       # a separate contact
    ine = np.zeros((1, 200), bool)
    ine[0, 52:60] = True
    on = ine & ~np.concatenate([np.zeros((1, 1), bool), ine[:, :-1]], axis=1)
    m = score(_Out(on, ine), {"in_collision": c}, DT)
    assert m["n_truth"] == 2 and m["n_hits"] == 1 and m["recall"] == 0.5
    assert score(_Out(on, ine), {"in_collision": c}, DT, merge_gap=0.0)["n_truth"] == 4


def test_scores_mean_what_they_say():
    """A 20 ms, 40 N push whose force is 20 deg off the truth normal
    (friction): the impulse per event is recovered (observer DC gain 1 + the filter's
    tail), the force direction matches the true force, the wall-normal error equals
    the friction angle, and the force RMSE against the truth filtered at the
    observer's bandwidth is far below the raw-truth RMSE (which measures the
    bandwidth, not the observer)."""
    ang = np.radians(20.0)
    pts = jnp.stack([syn.rim_point(VP, 0, 0.0), syn.rim_point(VP, 1, 0.0)])
    F = 20.0 * jnp.array([-np.cos(ang), 0.0, np.sin(ang)])
    con = syn.make_contacts(jnp.array([0.5]), 0.02, jnp.broadcast_to(F, (1, 2, 3)), pts[None], ramp=0.005,
                            normal=jnp.array([[-1.0, 0.0, 0.0]]))
    inp, tr = jax.jit(lambda c: syn.simulate_flying(VP, c, 150, substeps=10, control=False))(con)
    batch = jax.tree_util.tree_map(lambda x: x[None] if jnp.ndim(x) > 0 else x, inp)
    out = jax.jit(run_estimators)(batch, VP, estimator_params(VP, DT, threshold_on=1.0))
    truth = {"in_collision": np.asarray(tr.in_collision)[None], "contact_force": np.asarray(tr.force)[None],
             "normal": np.asarray(tr.normal)[None]}
    m = score(out, truth, DT, bandwidth=10.0)
    assert m["n_hits"] == 1
    # point-sampled synthetic truth: sum(f) T_s of a 20 ms raised-cosine pulse is its integral to ~1 %
    assert m["impulse_rel_err_median"] < 0.03
    assert m["force_dir_err_deg"] < 2.0
    assert m["friction_angle_deg"] == pytest.approx(20.0, abs=0.5)
    assert m["normal_angle_err_deg"] == pytest.approx(20.0, abs=2.0)
    assert m["force_rmse_filtered"] < 0.1 * m["force_rmse"]


def test_shared_count_windows_give_each_estimate_its_own_counts():
    """A sweep forms the truth half of the scoring once per chunk (``count_windows``)
    and scores every point with it: the counts are those of ``episode_counts`` alone,
    bit for bit, and they agree with ``score`` (a separate code path) on the same
    estimate: recall, precision, false alarms, latency, normal angle, force RMSE."""
    rng = np.random.default_rng(3)
    E, T = 6, 400
    c = np.zeros((E, T), bool)
    for e in range(E):
        for s in rng.choice(np.arange(20, T - 30), 3, replace=False):
            c[e, s:s + rng.integers(1, 8)] = True
        c[e, rng.integers(0, T, 4)] = True                # flicker
    cf = np.where(c[..., None], rng.normal(0.0, 30.0, (E, T, 3)), 0.0)
    normal = np.where(c[..., None], [1.0, 0.0, 0.0], 0.0)
    truth = {"in_collision": c, "contact_force": cf, "normal": normal}
    w = count_windows(truth, DT)
    for k in range(3):
        ine = np.zeros((E, T), bool)
        for e in range(E):
            for s in rng.choice(np.arange(T - 15), 4, replace=False):
                ine[e, s:s + rng.integers(2, 12)] = True
        on = ine & ~np.concatenate([np.zeros((E, 1), bool), ine[:, :-1]], axis=1)
        f_hat = (cf + rng.normal(0.0, 5.0, cf.shape)).astype(np.float32)
        out = _Out(on, ine, f_hat=f_hat)
        alone, shared = episode_counts(out, truth, DT), episode_counts(out, truth, DT, windows=w)
        assert alone.keys() == shared.keys()
        assert all(np.array_equal(alone[q], shared[q]) for q in alone), k
        m = score(out, truth, DT)
        tot = {q: float(np.sum(v)) for q, v in shared.items()}
        assert tot["n_hits"] > 0 and tot["n_angle"] > 0
        assert tot["n_truth"] == m["n_truth"] and tot["n_hits"] == m["n_hits"]
        assert tot["n_hits"] / tot["n_detected"] == pytest.approx(m["precision"], rel=1e-12)
        assert tot["n_false_alarms"] / tot["minutes"] == pytest.approx(m["false_alarms_per_min"], rel=1e-12)
        assert tot["latency_sum"] / tot["n_hits"] == pytest.approx(m["onset_latency_s"], rel=1e-9)
        assert tot["angle_sum"] / tot["n_angle"] == pytest.approx(m["normal_angle_err_deg"], rel=1e-9)
        assert np.sqrt(tot["force_sq_sum"] / tot["n_contact"]) == pytest.approx(m["force_rmse"], rel=1e-12)
