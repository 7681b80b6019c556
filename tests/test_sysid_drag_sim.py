"""The drag fit on simulated flights (cio_jax.sim applies the vehicle's [drag]): the
fitted hover mu against the vehicle's hover mu, k_r n_h R / m_t (cio_jax.model.hover_mu)."""

import json

import pytest

from cio_jax import model, sysid
from cio_jax.cli import main
from cio_jax.cli.sysid_drag import drag_report
from cio_jax.io import write_log
from cio_jax.sim import Scenario, simulate

# Two 20 s free-flight episodes of the Rollocopter at up to ~1.7 m/s: measured mu = 0.1189
# +- 0.0014 1/s against the vehicle's 0.1234 (-3.7 %); the done-when bound is 5 %.  The fit on
# /truth/aero_force recovers mu to 0.02 %: the rest is the simulated IMU's own x-y artefact
# (docs/sysid.md, "Simulated flights").
MU_REL_TOL = 0.05


@pytest.fixture(scope="module")
def rollocopter_flight():
    cfg = model.load("rollocopter")
    return cfg, next(simulate(cfg, Scenario("free-flight", duration=20.0), 2, seed=1, chunk=2))


def test_drag_fit_recovers_the_simulated_hover_mu(rollocopter_flight):
    cfg, log = rollocopter_flight
    assert sysid.has_velocity(log)
    fit = sysid.fit_drag(log, cfg)
    mu_true = float(model.hover_mu(cfg.params()))
    assert fit.status == "converged", fit.status_reasons
    assert fit.mu == pytest.approx(mu_true, rel=MU_REL_TOL)
    # not the fit's prior: a vehicle without rotor drag expects sysid's default mu (0.15)
    assert abs(fit.mu - 0.15) > 5 * fit.mu_se


def test_sysid_thrust_report_carries_the_drag_fit(rollocopter_flight, tmp_path, capsys):
    cfg, log = rollocopter_flight
    write_log(tmp_path / "flight.h5", log)
    rc = main(["sysid", "thrust", str(tmp_path / "flight.h5"), "--json", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    drag = json.loads(out)["drag"]   # the log has a velocity (truth): the report has the drag fit
    assert drag["mu_hover_per_s"]["value"] == pytest.approx(float(model.hover_mu(cfg.params())), rel=MU_REL_TOL)
    assert drag_report(log.replace(truth=None), cfg) == (None, "")   # no velocity: no drag part
