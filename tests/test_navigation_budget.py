"""The flight budget: covariance propagation vs Monte Carlo on the simulator's IMU."""

import numpy as np
import pytest

from cio_jax.cli import main
from cio_jax.errors import ConfigError
from cio_jax.navigation.budget import BudgetModel, budget, monte_carlo, propagate
from cio_jax.sensors.models import SensorParams

TOL_BUDGET = 0.10   # the budget's stated accuracy: 10 %
RUNS = 1000         # MC std error of a std ~ 1/sqrt(2 * RUNS) = 2.2 %


@pytest.mark.parametrize("every", [None, 3.0])
def test_budget_agrees_with_monte_carlo(every):
    sp = SensorParams.default()
    m = BudgetModel.from_sensors(sp)
    H = 20.0
    t, s, _ = propagate(m, H, every)
    mc = monte_carlo(m, sp, H, collision_every=every, runs=RUNS, seed=1)
    ratio = mc[50:] / s[50:]
    assert np.all(np.abs(ratio - 1) < TOL_BUDGET), (ratio.min(), ratio.max())
    if every is None:
        b = budget(m, 0.3, horizon=H)
        t_th = b["no_collisions"]["time_s"]
        t_mc = float(t[np.nonzero(mc > 0.3)[0][0]])
        assert t_th is not None and abs(t_mc - t_th) <= TOL_BUDGET * t_th, (t_th, t_mc)
    else:
        # collisions keep it bounded: the steady saw-tooth's peak (just before each update)
        b = budget(m, 0.3, collision_every=every, horizon=H)
        peak_mc = float(mc[len(mc) // 2:].max())
        assert b["with_collisions"]["bounded"]
        assert abs(peak_mc / b["with_collisions"]["peak_sigma_mps"] - 1) < TOL_BUDGET


def test_budget_closed_form_and_collisions_bound_it():
    # no bias, no attitude noise: sigma_v^2 = density^2 t exactly (random walk)
    m = BudgetModel(accel_density=0.01, accel_bias0=0.0, accel_bias_rw=0.0, tilt_sigma=0.0, dt=0.01, var_normal=1e-4)
    t, s, _ = propagate(m, 10.0)
    np.testing.assert_allclose(s, 0.01 * np.sqrt(t), rtol=1e-9)
    b = budget(m, 0.02, collision_every=1.0, horizon=10.0)
    assert b["no_collisions"]["time_s"] == pytest.approx(4.0, abs=0.011)
    assert b["with_collisions"]["bounded"] and b["with_collisions"]["time_s"] is None
    # steady state with R = q = 1e-4 (m/s)^2 per second: post = R pre / (pre + R), pre = post + q
    # -> pre = q (1 + sqrt 5) / 2 (the golden ratio), peak sigma = 0.01 sqrt(1.618) m/s
    assert b["with_collisions"]["peak_sigma_mps"] == pytest.approx(0.01 * np.sqrt((1 + np.sqrt(5)) / 2), rel=2e-3)
    with pytest.raises(ConfigError, match="^bound: expected a finite speed") as ei:
        budget(m, -1.0)
    assert ei.value.field == "bound"


def test_cli_budget(capsys, tmp_path):
    f = tmp_path / "imu.toml"
    f.write_text("[sensors]\naccel_density = 0.004\naccel_bias0 = 0.05\n")
    assert main(["budget", "--imu", str(f), "--bound", "0.5", "--horizon", "60", "--json"]) == 0
    import json

    out = json.loads(capsys.readouterr().out)
    assert out["no_collisions"]["time_s"] < 12.0 and out["with_collisions"]["bounded"]
    f.write_text("[sensors]\naccel_dens = 1\n")
    assert main(["budget", "--imu", str(f)]) == 2
    assert "sensors.accel_dens" in capsys.readouterr().err


def test_cli_navigate_json_and_bad_input(capsys, tmp_path):
    import json

    assert main(["navigate", "--maze", "tunnel", "--episodes", "2", "--estimator", "truth", "--time-limit", "1.0",
                 "--json", "--plot", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("success_rate", "crash_rate", "time_to_goal_median_s", "vel_rmse"):
        assert k in out
    assert out["episodes"] == 2 and out["success_rate"] == 0.0   # 1 s is too short for 10 m
    assert (tmp_path / "plots" / "tunnel_truth_trajectories.png").is_file()
    capsys.readouterr()
    assert main(["navigate", "--maze", "labyrinth"]) == 2   # usage errors: one line, exit 2 (docs/cli.md)
    assert main(["navigate", "--time-limit", "-3"]) == 2
    assert main(["navigate", "--mode", "hover"]) == 2
    assert main(["navigate", "--sensors", "lidar"]) == 2
    err = capsys.readouterr().err
    assert "--maze" in err and "--time-limit" in err and "--mode" in err and "--sensors" in err
    assert "Traceback" not in err
