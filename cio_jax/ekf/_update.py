"""Masked, gated, Joseph-form Kalman updates with block-sparse H.

robot_localization's ``Ekf::correct`` builds a selection matrix H (ones at the
measured state indices), gates on the squared Mahalanobis distance
``yᵀ S⁻¹ y ≥ n_sigmas²`` (reject), wraps angle innovations and updates P in Joseph
form.  We keep that algebra but never form a dense H:

* H is a tuple of column blocks ``((start, M), ...)``: H[:, start:start+w] = M
  (``M=None`` means the identity, i.e. a pure selection).  P Hᵀ is then a sum of
  column slices of P, H P Hᵀ a few small products, and the Joseph form
  ``(I − KH) P (I − KH)ᵀ + K R Kᵀ`` expands to ``P + G + Gᵀ`` with
  ``G = (K S/2 − P Hᵀ) Kᵀ`` — exact for any K, symmetric up to rounding.
* A measurement component is *masked* (NaN/Inf as in robot_localization, a
  saturated sensor, or a step with no collision): its innovation is zeroed and its
  row/column of S replaced by the identity, so its gain column is exactly zero.  A
  fully masked or gated-out update has K = 0 and returns (x, P) bit for bit — a
  zero-information update, branch-free under ``vmap``.
* S⁻¹ = adj(S)/det(S) in closed form for m ≤ 3 (elementwise, so it vectorises across a
  batch), Cholesky otherwise.  A non-positive or non-finite S rejects the update
  and is reported in ``bad``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cio_jax.ekf._model import bcast, mm_small, mT, mv_small, trailing_batch, wrap_angle


class UpdateInfo(NamedTuple):
    nis: jnp.ndarray        # yᵀ S⁻¹ y over the unmasked components (0 if none)
    dof: jnp.ndarray        # number of unmasked components
    accepted: jnp.ndarray   # bool: the update was applied
    bad: jnp.ndarray        # bool: S was not positive definite / finite
    logdet: jnp.ndarray = 0.0  # log det S over the unmasked components (0 if none or bad):
                               # with ``nis`` the innovation likelihood (cio_jax.tuning)



def empty_info(dtype, bshape=()) -> UpdateInfo:
    """The ``UpdateInfo`` of an update that did not run (nothing measured)."""
    z = jnp.zeros(bshape, dtype)
    f = jnp.zeros(bshape, bool)
    return UpdateInfo(nis=z, dof=z, accepted=f, bad=f, logdet=z)

def _adj_small(S):
    """Adjugate, determinant and positive-definiteness of a small symmetric S
    (m×m): S⁻¹ = adj / det (det = 1 where S is not PD).  For m > 3 (unbatched
    only) adj is the inverse from a Cholesky factor and det = 1."""
    m = S.shape[0]
    if m > 3 and S.ndim > 2:
        raise ValueError("kalman_update: m > 3 needs an unbatched S (use vmap)")
    if m == 1:
        s = S[0, 0]
        ok = jnp.isfinite(s) & (s > 0)
        return jnp.ones_like(S), jnp.where(ok, s, 1.0), ok
    if m == 2:
        a, b, d = S[0, 0], S[0, 1], S[1, 1]
        det = a * d - b * b
        ok = jnp.isfinite(det) & (det > 0) & (a > 0)
        return jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, a])]), jnp.where(ok, det, 1.0), ok
    if m == 3:
        a, b, c = S[0, 0], S[0, 1], S[0, 2]
        d, e, f = S[1, 1], S[1, 2], S[2, 2]
        A = d * f - e * e
        B = c * e - b * f
        C = b * e - c * d
        D = a * f - c * c
        Ee = b * c - a * e
        Fq = a * d - b * b
        det = a * A + b * B + c * C
        ok = jnp.isfinite(det) & (det > 0) & (a > 0) & (Fq > 0)
        adj = jnp.stack([jnp.stack([A, B, C]), jnp.stack([B, D, Ee]), jnp.stack([C, Ee, Fq])])
        return adj, jnp.where(ok, det, 1.0), ok
    L = jnp.linalg.cholesky(S)
    ok = jnp.all(jnp.isfinite(L))
    eye = jnp.eye(m, dtype=S.dtype)
    L = jnp.where(ok, L, eye)
    Linv = jnp.linalg.solve(L, eye)  # small: fine
    return Linv.T @ Linv, jnp.ones((), S.dtype), ok


mm = mm_small


def _h_p(P, H, m):
    """H P (m, n) from P's row blocks (P symmetric: H P = (P Hᵀ)ᵀ).  Rows of P are
    slices of its leading axis: contiguous on the episode-minor layout, where a
    slice of the second axis is a strided gather that XLA:CPU's fused loops run
    several times slower ("Speed" below)."""
    out = None
    for start, M in H:
        rows = P[start:start + (m if M is None else M.shape[1])]
        term = rows if M is None else mm(M, rows)
        out = term if out is None else out + term
    return out


def _mtm(A, B):
    """Aᵀ B for (k, m) A and (k, n) B, unrolled over k: leading-axis slices only."""
    out = A[0][:, None] * B[0][None]
    for k in range(1, A.shape[0]):
        out = out + A[k][:, None] * B[k][None]
    return out


def _x_ht(X, H, m):
    """X @ Hᵀ for an (k, n) X (k = m: the small H P Hᵀ)."""
    out = None
    for start, M in H:
        cols = X[:, start:start + (m if M is None else M.shape[1])]
        term = cols if M is None else mm(cols, mT(M))
        out = term if out is None else out + term
    return out


@trailing_batch
def kalman_update(x, P, innovation, H, R, mask, gate_sigmas, angle_rows=()):
    """One masked, gated Joseph-form update.

    Args:
      x, P: prior mean (n,) and covariance (n, n).
      innovation: y = z − h(x) (m,), may hold NaN where ``mask`` is False.
      H: tuple of ``(start, M)`` column blocks of the (m, n) measurement Jacobian;
        ``M=None`` is an m×m identity (selection of x[start:start+m]).
      R: (m, m) measurement covariance.
      mask: (m,) bool, components to use.
      (Leading axes are the matrix/vector axes; any trailing axes of x, P,
      innovation, mask and the blocks M are a batch — see ``_model``.  R is shared.)
      gate_sigmas: scalar Mahalanobis threshold in sigmas (reject when
        yᵀS⁻¹y ≥ gate²); ``inf`` disables the gate (robot_localization's default).
      angle_rows: static indices into y to wrap to [-π, π).

    Returns:
      (x⁺, P⁺, UpdateInfo)
    """
    m = innovation.shape[0]
    nb = P.ndim - 2
    y = innovation
    if angle_rows:
        idx = jnp.asarray(angle_rows)
        y = y.at[idx].set(wrap_angle(y[idx]))
    mask = mask & jnp.isfinite(y)
    y = jnp.where(mask, y, 0.0)
    # P Hᵀ under a cond on "any episode has this measurement" (zeros otherwise,
    # when every component is masked and K = 0 anyway): a fusion boundary, so S,
    # its adjugate and the gate read P Hᵀ from a buffer instead of re-deriving it
    # (measured 14 % on the whole step; see "Speed" below).  H's starts are static.
    starts = tuple(st for st, _ in H)
    # H P (m, n): P's rows (P is symmetric), the transpose of P Hᵀ
    HP = jax.lax.cond(jnp.any(mask), lambda P, Ms: _h_p(P, tuple(zip(starts, Ms)), m),
                      lambda P, Ms: jnp.zeros((m,) + P.shape[1:], P.dtype),
                      P, tuple(M for _, M in H))    # (m, n)
    S = _x_ht(HP, H, m) + bcast(R, nb)     # (m, m)
    S = 0.5 * (S + mT(S))
    both = mask[:, None] & mask[None, :]
    eye = bcast(jnp.eye(m, dtype=P.dtype), nb)
    S = jnp.where(both, S, eye)
    adj, det, ok = _adj_small(S)
    adj = jnp.where(ok, adj, eye)
    HP = jnp.where(mask[:, None], HP, 0.0)
    nis = jnp.sum(y * mv_small(adj, y), axis=0) / det
    any_used = jnp.any(mask, axis=0)
    gate2 = jnp.asarray(gate_sigmas, P.dtype) ** 2
    accepted = any_used & ok & (nis < gate2)
    # Joseph form (13c), (I − K H) P (I − K H)ᵀ + K R Kᵀ, evaluated as
    # P + G + Gᵀ with G = (K S / 2 − P Hᵀ) Kᵀ: the same matrix for *any* gain K
    # (expand the product), so masked/rejected gains stay exact; one 15×m×15
    # product instead of four.
    # G + Gᵀ = Σ_k (d_k k_kᵀ + k_k d_kᵀ) over the m columns: built without a
    # transpose of P-sized arrays.  Each entry is a + b and its mirror b + a (the
    # same two products): exactly symmetric, so the next update may read rows of P
    # for its columns.  The gain is held transposed, Kᵀ (m, n) and Dᵀ, so that its
    # columns are leading-axis slices.
    #
    # Speed: the gain and the P-sized update each run under a ``cond`` on "any
    # episode accepted".  Besides skipping the work when nothing was accepted
    # (most collision steps), a conditional is a fusion boundary: XLA's CPU loop
    # fusion otherwise copies every cheap elementwise producer into each consumer
    # that reads it — the innovation, masks, gate, S⁻¹ and gain re-evaluated for
    # each of the 15×m gain entries and 15×15 covariance entries (measured at
    # batch 2048: the step 3-4× slower).  As operands of a conditional they are
    # computed once into buffers.  (``optimization_barrier`` does not stop fusion
    # on XLA:CPU.)  Under ``vmap`` the conds become selects: the same values.
    # The mean's update runs in the gain's conditional too, so that the innovation
    # is read from a buffer.
    any_acc = jnp.any(accepted)

    def gain(x, y, HP, adj, det, S, accepted):
        Kt_det = jnp.where(accepted, _mtm(adj, HP), 0.0)     # Kᵀ = adj(S)ᵀ H P / det
        Kt = Kt_det / det
        dx = Kt[0] * y[0]
        for k in range(1, Kt.shape[0]):
            dx = dx + Kt[k] * y[k]
        return x + dx, Kt, (0.5 * _mtm(S, Kt_det) - det * HP) / det

    def no_gain(x, y, HP, adj, det, S, accepted):
        return x, jnp.zeros_like(HP), -HP

    x_new, Kt, Dt = jax.lax.cond(any_acc, gain, no_gain, x, y, HP, adj, det, S, accepted)

    def joseph(P, Kt, Dt):
        P_new = P
        for k in range(m):
            P_new = P_new + (Dt[k][:, None] * Kt[k][None] + Kt[k][:, None] * Dt[k][None])
        return P_new

    P_new = jax.lax.cond(any_acc, joseph, lambda P, Kt, Dt: P, P, Kt, Dt)
    dof = jnp.sum(mask, axis=0).astype(P.dtype)
    logdet = jnp.log(det) if m <= 3 else 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.diagonal(jnp.linalg.cholesky(S)))))
    info = UpdateInfo(nis=jnp.where(any_used & ok, nis, 0.0), dof=dof, accepted=accepted,
                      bad=any_used & ~ok, logdet=jnp.where(any_used & ok, logdet, 0.0))
    return x_new, P_new, info
