"""The strapdown INS as the closed loop's filter (the default): it flies, it starts
from the IMU-only alignment over the pre-mission rest, and its online estimates are
``ekf.run_ins_batch`` on the loop's own log (online equals offline)."""

import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.detection import inputs_from_log
from cio_jax.ekf import InsConfig, align, decimate_aid, default_ins_params, make_ins_inputs, run_ins_batch
from cio_jax.errors import ConfigError
from cio_jax.geometry import rpy_from_quat
from cio_jax.model import default
from cio_jax.navigation import REST_S, ClosedLoop, LoopConfig, to_flightlog
from cio_jax.navigation.outcomes import episode_outcomes, summary
from cio_jax.pipeline import estimator_params, run_estimators
from cio_jax.pipeline import events_from_truth
from cio_jax.sensors.models import SensorParams
from cio_jax.sim.scenarios import Scenario
from cio_jax.sim.scenarios.mazes import sample_mazes

# float64; online (vmapped steps, the rest through vmap(run_ins)) vs offline
# (run_ins_batch, episode-minor) differ only by operation order
TOL_INS = 1e-8
TOL_OBS = 1e-9


@pytest.fixture(scope="module")
def cfg():
    return default()


@pytest.fixture(scope="module")
def ins_run(cfg):
    """Two tunnel episodes: the default pre-mission rest, then 4 s of CIO flight on the INS."""
    sc = Scenario("tunnel")
    batch, lays = sample_mazes(sc, 1, 2, cfg)
    config = LoopConfig(estimator="cio")
    return ClosedLoop(cfg, sc, config).run(batch, lays, 4.0, seed=1), config


def test_ins_is_the_default_filter_and_starts_aligned(ins_run):
    res, config = ins_run
    assert config.filter == "ins" and config.start == "align" and res.filter == "ins"
    K = res.k_start
    assert K == int(round(REST_S / res.sample_time)) and len(res.time) == K + 400
    r = res.records
    assert r.x_ekf.shape[-1] == 16
    assert res.alignment["at_rest"] == [True, True] and res.alignment["message"] == ""
    # the rest: motionless (rotors at hover); the aligned INS at take-off: velocity within
    # a few mm/s, tilt within 0.1 deg, the estimated gyro bias the IMU's own within 1e-4 rad/s
    assert np.max(np.abs(r.vel_true[:, :K])) < 1e-4
    assert np.max(np.abs(r.x_ekf[:, K - 1, 3:6])) < 5e-3
    tilt_est = np.asarray(rpy_from_quat(r.x_ekf[:, K - 1, 6:10]))[:, :2]
    tilt_true = np.asarray(rpy_from_quat(r.quat_true[:, K - 1]))[:, :2]
    assert np.max(np.abs(tilt_est - tilt_true)) < np.radians(0.1)
    assert np.all(r.ins_in.zupt[:, :K].sum(1) > 0) and not r.ins_in.zupt[:, K:].any()
    # after take-off it flies on the INS: moving, hitting walls, the error small
    o = episode_outcomes(res)
    s = summary(res, o)
    assert s["rest_s"] == pytest.approx(REST_S)
    assert not o["active"][:, :K].any()          # the rest is in no statistic
    assert np.max(np.linalg.norm(r.vel_true[:, -1], axis=-1)) > 0.3
    assert r.in_event[:, K:].any()
    assert s["vel_rmse"] < 0.2, s["vel_rmse"]


def test_ins_online_equals_offline(cfg, ins_run):
    """The loop's logged readings through the offline pipeline: the detector, then
    ``events_from_truth(..., "after")``, the AHRS aid decimated at the loop's rate, the
    alignment on the rest's samples and ``run_ins_batch``: the loop's INS state at every
    sample."""
    res, config = ins_run
    r = res.records
    K = res.k_start
    log = to_flightlog(res, cfg, config)
    vp = cfg.params()
    inputs, dt = inputs_from_log(log, vp)
    det = run_estimators(inputs, vp, estimator_params(vp, dt))
    np.testing.assert_array_equal(np.asarray(det.in_event), r.in_event)
    coll, nrm = events_from_truth(np.asarray(det.in_event), np.asarray(det.normal_hat), "after")
    np.testing.assert_allclose(nrm, r.ins_in.normal, atol=TOL_OBS)
    sp = SensorParams.default()
    yaw = np.asarray(rpy_from_quat(log.attitude[:, :K]))[..., 2]
    al = align(log.time[:, :K], log.accel[:, :K], log.gyro[:, :K], heading=yaw,
               accel_density=float(sp.accel_density), gyro_density=float(sp.gyro_density))
    x0 = al.x0.copy()
    x0[:, 0:3] = log.truth.position[:, 0]       # the mission's known start position
    zupt = np.zeros(log.time.shape, bool)
    zupt[:, :K] = al.rest
    att = decimate_aid(log.attitude, log.time, config.aid_rate)
    ins_in = make_ins_inputs(log.time, log.gyro, log.accel, attitude=att, collision=coll, normal=nrm, zupt=zupt)
    # the loop's default AHRS (white noise): fused whole, every sample, with its specified σ
    assert config.ins_config == InsConfig(contact="normal", aid="tilt+heading", zupt=True)
    assert config.aid_rate == np.inf
    s_ahrs = float(sp.ahrs_sigma)
    out = run_ins_batch(config.ins_config, default_ins_params(sensor_params=sp, aid_tilt_std=s_ahrs, aid_yaw_std=s_ahrs),
                        ins_in, x0, al.P0)
    np.testing.assert_allclose(np.asarray(out.x), r.x_ekf, atol=TOL_INS, rtol=0)
    assert int(np.asarray(out.contact.accepted).sum()) > 0
    assert int(np.asarray(out.aid.accepted).sum()) > 0
    # the velocity the controller flew on after take-off is the INS's world velocity
    np.testing.assert_allclose(r.vel_est[:, K:], r.x_ekf[:, K:, 3:6], atol=1e-12)


def test_loop_filter_options():
    """``filter``: ins (default) or ekf; the IMU-only estimator drops the contact updates
    only; bad values name the option."""
    assert LoopConfig().filter == "ins" and LoopConfig().rest == REST_S
    assert LoopConfig(filter="ekf").rest == 0.0 and LoopConfig(filter="ins", start="truth").rest == 0.0
    imu = LoopConfig(estimator="imu").ins_used
    assert imu.contact == "none" and not imu.wheel and not imu.ground and imu.zupt and imu.aid == "tilt+heading"
    # the Mahony AHRS (correlated error): cio evaluate's aid, tilt at 1 Hz
    from cio_jax.navigation import LOOP_SENSORS
    from cio_jax.sim import SimConfig

    mah = LoopConfig(sim=SimConfig(sensors=LOOP_SENSORS["mahony"]))
    assert mah.ins_config.aid == "tilt" and mah.aid_rate == 1.0
    for kw, name in ((dict(filter="kalman"), "filter"), (dict(start="zero"), "start"),
                     (dict(filter="ekf", start="truth"), "start"), (dict(rest_s=-1.0), "rest_s"),
                     (dict(rest_s=0.0), "rest_s")):
        with pytest.raises(ConfigError, match=f"^{name}: ") as ei:
            LoopConfig(**kw)
        assert ei.value.field == name


def test_cli_navigate_filter_option(capsys):
    assert main(["navigate", "--filter", "kalman"]) == 2
    assert main(["navigate", "--no-bias-states"]) == 2          # the INS always has bias states
    assert main(["navigate", "--filter", "ekf", "--start", "truth"]) == 2
    assert main(["navigate", "--rest", "0"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "--filter" in err and "--no-bias-states" in err and "--start" in err and "--rest" in err
    assert "Traceback" not in err
    assert all(len(ln) < 300 for ln in lines)
