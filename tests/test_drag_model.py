"""The aerodynamic drag model (cio_jax.model.drag) and the vehicle config's [drag] table."""

import math

import numpy as np
import pytest

from cio_jax import model
from cio_jax.errors import ConfigError

TOL = 1e-6   # relative, float32 arithmetic of the drag terms


def _strip_drag(text: str) -> str:
    return text.split("\n[drag]")[0] + "\n"


@pytest.mark.parametrize("name", model.BUILTIN)
def test_rotor_drag_is_linear_and_perpendicular(name):
    cfg = model.load(name)
    p = cfg.params()._replace(drag_body=np.zeros(3))      # rotor drag alone
    n = np.full(cfg.n_rotors, float(model.hover_speed(p)))
    fx = np.asarray(model.rotor_drag(p, n, np.array([2.0, 0.0, 0.0])))
    want = -cfg.drag_rotor * n.sum() * 2.0
    assert fx[0] == pytest.approx(want, rel=TOL) and abs(fx[1]) < 1e-9 and abs(fx[2]) < 1e-9
    # velocity along the rotor axes: no rotor drag
    assert np.allclose(np.asarray(model.rotor_drag(p, n, np.array([0.0, 0.0, 3.0]))), 0.0, atol=1e-9)
    # mu is the slope of the x-y specific force
    a1 = np.asarray(model.drag_specific_force(p, n, np.array([0.0, 1.0, 0.0])))
    assert a1[1] == pytest.approx(-float(model.drag_mu(p, n)), rel=TOL)
    assert float(model.hover_mu(p)) == pytest.approx(float(model.drag_mu(p, n)), rel=TOL)


def test_hover_mu_of_the_shipped_vehicles():
    """mu at hover from the cited coefficients (docs/vehicle.md): PX4 SITL iris 0.141 1/s
    (EKF2_MCOEF default 0.15), Crazyflie (Foerster 2015) 0.242 1/s, Rollocopter 0.123 1/s."""
    mus = {name: float(model.hover_mu(model.load(name).params())) for name in model.BUILTIN}
    assert mus["px4_450"] == pytest.approx(0.1411, abs=5e-4)
    assert mus["crazyflie21"] == pytest.approx(0.2416, abs=5e-4)
    assert mus["rollocopter"] == pytest.approx(0.1234, abs=5e-4)


def test_body_drag_is_quadratic_and_opposes_the_motion():
    cfg = model.load("rollocopter")
    p = cfg.params()._replace(drag_rotor=np.zeros(()))
    v = np.array([1.0, -2.0, 0.5])
    f = np.asarray(model.body_drag(p, v))
    want = -0.5 * cfg.air_density * np.asarray(cfg.drag_body_cda) * np.linalg.norm(v) * v
    np.testing.assert_allclose(f, want, rtol=TOL)
    assert float(f @ v) < 0
    f2 = np.asarray(model.body_drag(p, 2 * v))
    np.testing.assert_allclose(f2, 4 * f, rtol=TOL)


def test_rotation_moves_the_hubs():
    """A yaw rate moves each hub tangentially: equal speeds cancel the net force, and
    the drag opposes the rotation (negative yaw moment)."""
    cfg = model.load("px4_450")
    p = cfg.params()
    n = np.full(cfg.n_rotors, 100.0)
    omega = np.array([0.0, 0.0, 2.0])
    f = np.asarray(model.rotor_drag(p, n, np.zeros(3), omega))
    m = np.asarray(model.rotor_drag_moment(p, n, np.zeros(3), omega))
    assert np.allclose(f, 0.0, atol=1e-7)
    want_mz = -cfg.drag_rotor * 100.0 * cfg.n_rotors * cfg.arm_length**2 * 2.0
    assert m[2] == pytest.approx(want_mz, rel=1e-5)


def test_batched_inputs():
    cfg = model.load("rollocopter")
    p = cfg.params()
    n = np.full((5, 7, cfg.n_rotors), 110.0)
    v = np.random.default_rng(0).normal(size=(5, 7, 3))
    assert np.asarray(model.aero_force(p, n, v, np.zeros((5, 7, 3)))).shape == (5, 7, 3)
    assert np.asarray(model.drag_mu(p, n)).shape == (5, 7)
    # one set of speeds for a batch of velocities, and the other way round
    assert np.asarray(model.rotor_drag(p, n[0, 0], v)).shape == (5, 7, 3)
    assert np.asarray(model.rotor_drag_moment(p, n, v[0, 0], v[0, 0])).shape == (5, 7, 3)


def test_no_drag_table_means_no_drag():
    cfg = model.loads(_strip_drag(model.load("px4_450").to_toml()))
    assert not cfg.has_drag and cfg.drag_rotor == 0.0
    p = cfg.params()
    assert np.all(np.asarray(model.aero_force(p, np.full(4, 100.0), np.array([5.0, 1.0, 2.0]))) == 0.0)


def test_units_and_round_trip():
    base = _strip_drag(model.load("px4_450").to_toml())
    per_rad = model.loads(base + '[drag]\nrotor = { value = 1e-4, units = "N s/m per rad/s" }\n')
    kg_rad = model.loads(base + '[drag]\nrotor = { value = 1e-4, units = "kg/rad" }\n')
    per_rev = model.loads(base + '[drag]\nrotor = { value = 1e-4, units = "N s/m per rev/s" }\n')
    assert per_rad.drag_rotor == pytest.approx(2 * math.pi * 1e-4) == kg_rad.drag_rotor
    assert per_rev.drag_rotor == pytest.approx(1e-4)
    for name in model.BUILTIN:
        cfg = model.load(name)
        back = model.loads(cfg.to_toml())
        assert (back.drag_rotor, back.drag_body_cda, back.drag_sources) == \
            (cfg.drag_rotor, cfg.drag_body_cda, cfg.drag_sources)


@pytest.mark.parametrize("table, field", [
    ('rotor = { value = 1e-4, units = "N/m" }', "drag.rotor.units"),
    ('rotor = { value = -1e-4, units = "kg/rad" }', "drag.rotor.value"),
    ("rotor = 1e-4", "drag.rotor"),
    ("body_cda = [0.1, 0.1]", "drag.body_cda"),
    ("body_cda = [0.1, -0.1, 0.1]", "drag.body_cda[1]"),
    ("mu = 0.15", "drag.mu"),
])
def test_bad_drag_tables_name_the_key(table, field):
    base = _strip_drag(model.load("px4_450").to_toml())
    with pytest.raises(ConfigError) as e:
        model.loads(base + "[drag]\n" + table + "\n")
    assert str(e.value).startswith(field + ":"), str(e.value)
