"""Contact-point solver (9): exact recovery, status flags, never NaN, the box check."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cio_jax.contact import (
    BAD_INPUT,
    NO_FORCE,
    OUTSIDE_RIM,
    box_experiment,
    ground_reaction,
    remove_ground_reaction,
    rim_points,
    solve_contact_points,
    solve_contact_points_batch,
)
from cio_jax.geometry import GRAVITY
from cio_jax.model import default, wheel_centres, wheel_contact_wrench

VP = default().params()
POINT_TOL = 1e-9   # [m], exact wrenches


def _random_contacts(n, key, one_wheel=False, lateral=0.5):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    ang = jax.random.uniform(k1, (n, 2), minval=-math.pi, maxval=math.pi)
    rad = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    tan = jnp.stack([-jnp.sin(ang), jnp.cos(ang)], -1)
    nrm = jax.random.uniform(k2, (n, 2), minval=1.0, maxval=10.0)
    mu = jax.random.uniform(k3, (n, 2), minval=-0.5, maxval=0.5)
    fp = -nrm[..., None] * rad + (mu * nrm)[..., None] * tan          # into the wheel, with friction
    # lateral part on the right wheel only (pushing +y), |f_y| <= lateral * normal
    fy = jnp.stack([jnp.zeros(n), lateral * nrm[:, 1] * jax.random.uniform(k4, (n,))], -1)
    f = jnp.stack([fp[..., 0], fy, fp[..., 1]], -1)
    if one_wheel:
        f = f.at[:, 1].set(0.0)
    pts = jax.vmap(lambda a: rim_points(VP, a))(ang)
    w = jax.vmap(lambda ff, p: wheel_contact_wrench(VP, ff, p))(f, pts)
    return w, pts, f


def test_exact_recovery_batch():
    w, pts, f = _random_contacts(500, jax.random.PRNGKey(0))
    out = jax.jit(lambda a, b, c: solve_contact_points_batch(VP, a, b, c))(w.force, w.moment, w.wheel_torque)
    assert out.point.shape == (500, 2, 3) and out.status.shape == (500, 2)
    assert np.all(np.asarray(out.status) == 0)
    np.testing.assert_allclose(out.point, pts, atol=POINT_TOL)
    np.testing.assert_allclose(out.force, f, atol=1e-8)
    assert float(jnp.max(out.residual)) < 1e-9


def test_one_wheel_and_flags():
    w, pts, f = _random_contacts(200, jax.random.PRNGKey(1), one_wheel=True)
    out = jax.jit(lambda a, b, c: solve_contact_points_batch(VP, a, b, c))(w.force, w.moment, w.wheel_torque)
    st = np.asarray(out.status)
    assert np.all(st[:, 0] == 0) and np.all(st[:, 1] & NO_FORCE)
    np.testing.assert_allclose(out.point[:, 0], pts[:, 0], atol=POINT_TOL)


def test_never_nan_and_flags():
    cases = jnp.array([
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],            # nothing: NO_FORCE on both
        [np.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],         # NaN input
        [-2.0, 0.0, 0.0, 0.0, 0.0, 0.625, 5.0, 0.0],         # lever arm 2.5 m > r: OUTSIDE_RIM
        [1e9, -1e9, 1e9, 1e9, 1e9, -1e9, 1e9, 1e9],          # absurd magnitudes
        [np.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ])
    out = jax.jit(lambda c: solve_contact_points_batch(VP, c[:, :3], c[:, 3:6], c[:, 6:]))(cases)
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    st = np.asarray(out.status)
    assert np.all(st[0] & NO_FORCE)
    assert np.all(st[1] & BAD_INPUT) and np.all(st[4] & BAD_INPUT)
    assert st[2, 0] & OUTSIDE_RIM
    assert not np.asarray(out.ok)[:2].any()


def test_noisy_wrench_and_gradient():
    w, pts, f = _random_contacts(200, jax.random.PRNGKey(2))
    k = jax.random.PRNGKey(3)
    fn = w.force + 0.05 * jax.random.normal(k, w.force.shape)
    out = jax.jit(lambda a, b, c: solve_contact_points_batch(VP, a, b, c))(fn, w.moment, w.wheel_torque)
    err = np.linalg.norm(np.asarray(out.point - pts), axis=-1)
    assert np.median(err) < 0.01
    g = jax.jit(jax.grad(lambda tw: jnp.sum(solve_contact_points(VP, w.force[0], w.moment[0], tw).point)))(w.wheel_torque[0])
    assert np.all(np.isfinite(np.asarray(g)))


def test_box_experiment_bias():
    """Paper section 4.2: 15 cm box, true contact 0.117 m below the axle.  Without the
    ground reaction the solver is exact; with it (rolling mode, IMU force includes the
    ground normal) the point is pulled down the rim and the box height comes out low."""
    box = jax.jit(lambda h, push, tf: box_experiment(VP, h, push, tf))
    r = box(0.15, 5.0, 0.5)
    assert float(r.true_depth) == pytest.approx(0.1167)
    np.testing.assert_allclose(r.est_depth_no_ground, 0.1167, atol=1e-9)
    assert np.all(np.asarray(r.est_height) < 0.15) and np.all(np.asarray(r.depth_bias) > 0.05)
    assert np.all(np.asarray(r.status) == 0)
    # the bias shrinks as the rotors carry more of the weight (less ground reaction)
    r9 = box(0.15, 5.0, 0.9)
    assert np.all(np.asarray(r9.depth_bias) < np.asarray(r.depth_bias))


GROUND_DEPTH_TOL = 0.01   # [m]: within 1 cm for pushes >= 5 N


@pytest.mark.parametrize("push", [5.0, 10.0, 40.0])
@pytest.mark.parametrize("tf", [0.0, 0.5])
def test_ground_reaction_removed_recovers_a_horizontal_collision(push, tf):
    """Rolling, pitch 0.1 rad, both wheels hit at 30 deg below the axle by a force
    horizontal in the rolling frame (push per wheel), the ground carrying the weight
    minus the rotors' lift at the bottom of each rim.  The combined wrench puts the
    point near the ground contact; with the estimated ground reaction (weight minus
    lift, through the attitude) removed, the depth is within 1 cm."""
    th = 0.1
    cs = jnp.array([math.cos(th), math.sin(th)])
    R = jnp.array([[cs[0], 0.0, -cs[1]], [0.0, 1.0, 0.0], [cs[1], 0.0, cs[0]]])   # body-from-rolling
    r = float(VP.wheel_radius)
    phi = -math.radians(30.0)
    rho = R @ jnp.array([r * math.cos(phi), 0.0, r * math.sin(phi)])
    c = wheel_centres(VP)
    f_col = R @ jnp.array([-push, 0.0, 0.0])
    lift = tf * float(VP.total_mass) * GRAVITY
    f_in = R @ jnp.array([2 * push, 0.0, lift])                       # rotors push forward and lift
    gr = ground_reaction(VP, cs, f_in)
    w_c = wheel_contact_wrench(VP, jnp.stack([f_col, f_col]), c + rho[None])
    w_g = wheel_contact_wrench(VP, gr.force, gr.point)                # the true ground = the model here
    F, M, Mw = w_c.force + w_g.force, w_c.moment + w_g.moment, w_c.wheel_torque + w_g.wheel_torque
    true_depth = -float((R.T @ rho)[2])
    depth = lambda pts: -np.asarray((pts - c) @ R)[:, 2]              # rolling-frame depth below the axle
    combined = depth(solve_contact_points(VP, F, M, Mw).point)
    removed = depth(solve_contact_points(VP, *remove_ground_reaction(VP, F, M, Mw, gr)).point)
    assert np.abs(removed - true_depth).max() < GROUND_DEPTH_TOL
    assert np.abs(combined - true_depth).max() > 3 * GROUND_DEPTH_TOL or push >= 40.0
    assert np.all(np.asarray(gr.sigma) > 0)


def test_box_with_ground_removed_is_not_observable():
    """The paper's box: the edge pushes the rim *upwards* too, unloading the ground by
    the same amount, so the measured sum cannot tell the two apart.  Removing weight
    minus lift takes the box's vertical part with it and the point goes to hub height
    (depth 0 against the true 0.117 m); only the true ground force (not measurable)
    gives 0.117 m.  Pinned here so that a change of model is seen."""
    r = box_experiment(VP, 0.15, 5.0, 0.0)
    np.testing.assert_allclose(np.asarray(r.est_depth_no_ground), float(r.true_depth), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.est_depth_removed), 0.0, atol=1e-3)
    assert np.all(np.asarray(r.est_depth) > 0.2)


def _static_box_contacts(h, push, lift, mu_box):
    """Per-wheel contacts that hold the robot still against a box edge of height h:
    the edge (normal N along the rim radius, friction mu_box N along the rim tangent)
    and the ground at the bottom of the rim (G_x, G_z).  Solved from the three static
    equations per wheel (horizontal, vertical, passive-wheel torque) for a rotor force
    (push forward, lift up).  Returns (forces (2, 2, 3), points (2, 2, 3)): [wheel, contact]."""
    r = float(VP.wheel_radius)
    d = r - h
    rho = np.array([math.sqrt(r * r - d * d), 0.0, -d])
    n = -rho / r                                    # into the wheel
    t = np.array([-n[2], 0.0, n[0]])                 # rim tangent (x-z plane)
    fx, fz = -0.5 * push, 0.5 * (float(VP.total_mass) * GRAVITY - lift)   # per wheel: -(rotor + weight)
    tb = rho[2] * t[0] - rho[0] * t[2]               # axle torque of a unit tangential force at the edge
    # unknowns (N, G_x, G_z):  x: N(n_x + mu t_x) + G_x = fx;  z: N(n_z + mu t_z) + G_z = fz;
    # torque: mu N tb + (-r) G_x = 0
    A = np.array([[n[0] + mu_box * t[0], 1.0, 0.0], [n[2] + mu_box * t[2], 0.0, 1.0], [mu_box * tb, -r, 0.0]])
    N, gx, gz = np.linalg.solve(A, np.array([fx, 0.0 * fx + fz, 0.0]))
    fb = N * (n + mu_box * t)
    fg = np.array([gx, 0.0, gz])
    c = np.asarray(wheel_centres(VP))
    f = np.stack([np.stack([fb, fg])] * 2)
    p = np.stack([np.stack([c[i] + rho, c[i] + np.array([0.0, 0.0, -r])]) for i in range(2)])
    return f, p, d, gz


@pytest.mark.parametrize("mu_box", [0.0, 0.4])
def test_box_depth_is_not_observable_from_a_static_wrench(mu_box):
    """From first principles.  Held still against a box edge, the
    robot's contact forces sum (Newton-Euler) to minus the rotor and gravity wrench, and
    the passive wheels' axle torques to zero, *whatever the edge height*.  Boxes from 3
    to 20 cm (true contact 0.24 to 0.07 m below the axle), with or without friction on
    the edge, with the ground's friction set by the wheel-torque balance and its normal
    by the vertical balance, give identical observer inputs (force, moment, wheel
    torques; to 1e-9) for the same rotor force: no estimator that reads them can place
    the contact within 1 cm for both a 3 cm and a 20 cm box.  Removing the modelled
    ground reaction (weight minus lift) therefore returns one depth for all of them
    (hub height for a frictionless edge)."""
    push, lift = 5.0, 0.3 * float(VP.total_mass) * 9.80665
    wr, depths, gzs = [], [], []
    for h in (0.03, 0.08, 0.15, 0.20):
        f, p, d, gz = _static_box_contacts(h, push, lift, mu_box)
        assert gz > 0
        w = [wheel_contact_wrench(VP, jnp.asarray(f[:, k]), jnp.asarray(p[:, k])) for k in range(2)]
        wr.append(np.concatenate([np.asarray(w[0].force + w[1].force), np.asarray(w[0].moment + w[1].moment),
                                  np.asarray(w[0].wheel_torque + w[1].wheel_torque)]))
        depths.append(d)
        gzs.append(gz)
    wr = np.array(wr)
    np.testing.assert_allclose(wr, np.broadcast_to(wr[0], wr.shape), atol=1e-9)
    assert max(depths) - min(depths) > 0.15 and max(gzs) - min(gzs) > 0.5   # really different contacts
    # each box alone (its own force only, the ground's known) is solved exactly: the
    # information lost is the split between the two contacts, not the solver
    f, p, d, _ = _static_box_contacts(0.15, push, lift, mu_box)
    wb = wheel_contact_wrench(VP, jnp.asarray(f[:, 0]), jnp.asarray(p[:, 0]))
    cz = float(wheel_centres(VP)[0, 2])
    np.testing.assert_allclose(-(np.asarray(solve_contact_points(VP, wb.force, wb.moment, wb.wheel_torque).point)[:, 2] - cz),
                               d, atol=1e-6)
    # the lead's reconstruction: ground friction from the wheel torques, ground normal from
    # weight minus lift, at the rim bottoms -> one answer for every box
    gr = ground_reaction(VP, jnp.array([1.0, 0.0]), jnp.array([push, 0.0, lift]))
    sol = solve_contact_points(VP, *remove_ground_reaction(VP, jnp.asarray(wr[0, :3]), jnp.asarray(wr[0, 3:6]),
                                                           jnp.asarray(wr[0, 6:]), gr))
    est = -(np.asarray(sol.point)[:, 2] - cz)
    assert np.abs(est - 0.0).max() < 1e-3 if mu_box == 0.0 else np.isfinite(est).all()
    errs = [np.abs(est - dd).max() for dd in depths]
    assert max(errs) > 0.05          # at least one box is far off, as it must be
