"""cio_jax.geometry: the one home of rotations, quaternions, g and hover speed,
tested once against independent references (scipy's Rotation, closed forms)."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp
from scipy.spatial.transform import Rotation

from cio_jax import geometry as geo

TOL = 1e-12  # float64 NumPy path: exact to rounding


@pytest.fixture
def quats():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[0] = [1, 0, 0, 0]
    q[1] = [0, 1, 0, 0]          # half turns: Shepperd's other branches
    q[2] = [0, 0, 1, 0]
    q[3] = [0, 0, 0, 1]
    return q


def test_quat_to_rot_matches_scipy(quats):
    R_ref = Rotation.from_quat(geo.quat_wxyz_to_xyzw(quats)).as_matrix()
    np.testing.assert_allclose(geo.quat_to_rot(quats), R_ref, atol=TOL)
    # JAX path gives the same (float32 unless x64)
    np.testing.assert_allclose(np.asarray(geo.quat_to_rot(jnp.asarray(quats))), R_ref, atol=1e-6)


def test_rot_to_quat_round_trip(quats):
    q = geo.rot_to_quat(geo.quat_to_rot(quats))
    q = q * np.sign(np.sum(q * quats, axis=-1, keepdims=True))   # q and -q are one rotation
    np.testing.assert_allclose(q, quats, atol=1e-12)


def test_conventions_round_trip(quats):
    xyzw = geo.quat_wxyz_to_xyzw(quats)
    np.testing.assert_array_equal(xyzw[..., 3], quats[..., 0])
    np.testing.assert_array_equal(geo.quat_xyzw_to_wxyz(xyzw), quats)


def test_quat_mul_composes_rotations(quats):
    p, q = quats[:32], quats[32:]
    np.testing.assert_allclose(geo.quat_to_rot(geo.quat_mul(p, q)),
                               geo.quat_to_rot(p) @ geo.quat_to_rot(q), atol=TOL)
    np.testing.assert_allclose(geo.quat_mul(p, geo.quat_conj(p)), np.tile([1.0, 0, 0, 0], (32, 1)), atol=TOL)


def test_quat_rotate_and_axis_angle():
    rng = np.random.default_rng(1)
    rv = rng.normal(size=(16, 3))
    q = geo.quat_from_axis_angle(rv)
    np.testing.assert_allclose(geo.quat_to_rot(q), Rotation.from_rotvec(rv).as_matrix(), atol=TOL)
    v = rng.normal(size=(16, 3))
    np.testing.assert_allclose(geo.quat_rotate(q, v), Rotation.from_rotvec(rv).apply(v), atol=TOL)
    np.testing.assert_allclose(geo.quat_from_axis_angle(np.zeros(3)), [1, 0, 0, 0], atol=0)
    np.testing.assert_allclose(geo.quat_to_axis_angle(q), Rotation.from_quat(geo.quat_wxyz_to_xyzw(q)).as_rotvec(),
                               atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_axis_angle(-q), geo.quat_to_axis_angle(q), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_axis_angle(np.array([1.0, 0, 0, 0])), np.zeros(3), atol=0)
    # gradient finite at zero rotation (the small-angle branch)
    g = jax.jacfwd(geo.quat_from_axis_angle)(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g[1:], 0.5 * np.eye(3), atol=1e-7)


@pytest.mark.parametrize("n", [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0.3, -0.4, 0.5], [-1, 2, -3]])
def test_quat_z_to(n):
    n = np.asarray(n, float)
    q = geo.quat_z_to(n)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=TOL)
    np.testing.assert_allclose(geo.quat_rotate(q, [0, 0, 1.0]), n / np.linalg.norm(n), atol=TOL)


def test_euler(quats):
    rpy = geo.rpy_from_quat(quats[4:])
    ref = Rotation.from_quat(geo.quat_wxyz_to_xyzw(quats[4:])).as_euler("ZYX")[:, ::-1]
    np.testing.assert_allclose(rpy, ref, atol=1e-9)
    q = geo.quat_from_rpy(rpy)
    np.testing.assert_allclose(geo.quat_to_rot(q), geo.quat_to_rot(quats[4:]), atol=1e-9)
    np.testing.assert_allclose(geo.yaw_from_quat(quats[4:]), rpy[:, 2], atol=TOL)
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(geo.rotz(np.array([0.7]), v),
                               Rotation.from_euler("z", 0.7).apply(v), atol=TOL)


def test_gravity_and_hover_speed():
    assert geo.GRAVITY == 9.81
    from cio_jax.ekf import GRAVITY as g_ekf
    from cio_jax.model import GRAVITY as g_model
    assert g_ekf is geo.GRAVITY and g_model is geo.GRAVITY
    n = geo.hover_speed(1.2, 1.5e-5, 4)
    np.testing.assert_allclose(4 * 1.5e-5 * n**2, 1.2 * 9.81, rtol=1e-14)
    # the vehicle-params form agrees with the config form
    from cio_jax.model import default, hover_speed
    cfg = default()
    np.testing.assert_allclose(float(hover_speed(cfg.params())),
                               geo.hover_speed(cfg.total_mass, cfg.c_t, cfg.n_rotors), rtol=1e-6)


def test_namespace_follows_input(quats):
    assert isinstance(geo.quat_to_rot(quats), np.ndarray)
    assert geo.quat_to_rot(quats).dtype == np.float64
    out = jax.jit(geo.quat_to_rot)(jnp.asarray(quats, jnp.float32))
    assert isinstance(out, jax.Array)
