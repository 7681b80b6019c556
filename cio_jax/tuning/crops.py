"""Time crops: the tuning gradient of long episodes from short crops of them
(docs/tuning.md, "Long episodes: time crops").

A gradient through a whole long episode (a 10-s window of a 2-kHz flight: 20 000
filter steps) costs one reverse pass over every step, about ten forward passes'
worth; Adam needs a few hundred of them.  With crops, each optimiser step draws K
crops of ``length`` samples from the training episodes and runs them as one batch
of K short episodes (the episode-minor layout: one scan of ``length`` steps).  Each
crop starts from the state — x, P and robot_localization's node carry — that a
forward pass over the whole episode had at that sample (``run_terms(states=True)``,
at the segment starts; refreshed every few steps at the current θ), held fixed
(no gradient through it), and its first ``burn`` samples only settle the filter
after θ moved since the refresh: the loss is summed over the rest.  The loss
minimised is the same; only the gradient is estimated, from the crops, so that a
step costs ``K × length`` filter steps instead of the training set's.  The
validation loss, and so the choice of the best θ, stay the full forward pass's.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfState, NodeCarry
from cio_jax.tuning.data import TuneData, TuningError

#: ``gradient="auto"`` uses crops for episodes at least this many samples long
CROP_AUTO_MIN = 4000
GRADIENTS = ("auto", "crops", "full")


def crop_batch(data: TuneData, e, s, length: int) -> TuneData:
    """The crops ``data[e_k, s_k : s_k + length]`` as a batch of K episodes (jit-able).

    Args:
        data: the episodes (E, T, ...).
        e: (K,) episode of each crop.
        s: (K,) first sample of each crop (``s_k + length`` ≤ T).
        length: the crops' length in samples (static).

    Returns:
        ``TuneData`` of K episodes of ``length`` samples (x0 and P0 the episodes'; a
        crop starts from ``crop_start``'s state instead).
    """
    idx = jnp.asarray(s)[:, None] + jnp.arange(length)[None, :]
    ee = jnp.asarray(e)[:, None]
    take = lambda a: a[ee, idx]  # noqa: E731
    inputs = type(data.inputs)(*(None if a is None else take(a) for a in data.inputs))
    vw = None if data.vel_world is None else data.vel_world[jnp.asarray(e)]
    return TuneData(inputs, data.x0[jnp.asarray(e)], data.P0[jnp.asarray(e)], take(data.truth), vw)


def crop_start(states: EkfState, e, seg, P0=None) -> EkfState:
    """The filter states the crops start from, episode-minor (..., K) (jit-able).

    Args:
        states: ``run_terms(..., states=True)``'s states: leaves (n_segments, ..., E).
        e: (K,) episode of each crop.
        seg: (K,) segment each crop starts at.
        P0: the tuned initial covariance (n, n), or None: crops at the episode's
            first sample then start from it (the only place P0 enters).

    Returns:
        The ``EkfState`` (x (n, K), P (n, n, K), the node carry).
    """
    e, seg = jnp.asarray(e), jnp.asarray(seg)
    pick = lambda a: jnp.moveaxis(a[seg, ..., e], 0, -1)  # noqa: E731
    x, P = pick(states.x), pick(states.P)
    if P0 is not None:
        P = jnp.where(seg == 0, jnp.asarray(P0, P.dtype)[..., None], P)
    node = None if states.node is None else NodeCarry(*(pick(a) for a in states.node))
    return EkfState(x, P, node)


def draw_crops(rng: np.random.Generator, n_episodes: int, T: int, segment: int, length: int, K: int):
    """K crops drawn uniformly from the crops of ``length`` samples that start at a
    segment start of one of ``n_episodes`` episodes of T samples (without replacement
    when there are enough of them).

    Args:
        rng: the generator.
        n_episodes: the episodes.
        T: their length (a multiple of ``segment``).
        segment: the spacing of the crops' starts.
        length: the crops' length (≤ T).
        K: the crops wanted.

    Returns:
        ``(e, seg)``: int32 arrays (K,), sorted by episode then start.
    """
    per = (T - length) // segment + 1
    total = n_episodes * per
    flat = rng.choice(total, size=K, replace=K > total)
    flat = np.sort(flat)
    return (flat // per).astype(np.int32), (flat % per).astype(np.int32)


def tile_crops(n_episodes: int, T: int, segment: int, length: int, K: int, n_batches: int, seed: int):
    """``n_batches`` fixed draws of K crops (the identifiability rule's Hessian: the
    same crops at every point of its central differences).

    Args:
        n_episodes, T, segment, length, K: as ``draw_crops``.
        n_batches: the draws.
        seed: their seed.

    Returns:
        A list of ``(e, seg)``.
    """
    rng = np.random.default_rng(seed)
    return [draw_crops(rng, n_episodes, T, segment, length, K) for _ in range(n_batches)]


def crop_plan(gradient: str, T: int, segment: int, length: int, burn: int, stochastic: bool, ekf: bool):
    """Whether (and how) a run uses crops.

    Args:
        gradient: ``"auto"`` (crops for EKF episodes of at least ``CROP_AUTO_MIN``
            samples with a stochastic optimiser), ``"crops"`` or ``"full"``.
        T: the episodes' length (padded).
        segment: the crops' start spacing (the checkpoint segment).
        length: the crops' length.
        burn: the burn-in samples.
        stochastic: the optimiser takes minibatch gradients (Adam; not L-BFGS).
        ekf: the filter is the EKF (the INS has no crops).

    Returns:
        ``(length, burn, segment)`` or None (the full gradient).

    Raises:
        TuningError: a gradient mode not in ``GRADIENTS``, crops asked where they
            cannot run, or a burn-in not shorter than the crop (naming the field).
    """
    if gradient not in GRADIENTS:
        raise TuningError(f"expected one of {', '.join(GRADIENTS)}, got {gradient!r}", field="gradient")
    if gradient == "full":
        return None
    fits = ekf and stochastic and segment > 0 and length <= T
    if gradient == "auto" and not (fits and T >= CROP_AUTO_MIN):
        return None
    if not fits:
        why = ("the INS" if not ekf else "L-BFGS (it needs the full gradient)" if not stochastic
               else "segment 0" if segment <= 0 else f"episodes of {T} samples, shorter than the crop")
        raise TuningError(f"crops need the EKF, Adam, a segment > 0 and episodes at least crop_length long; "
                          f"got {why}", field="gradient", value=gradient)
    if not 0 <= burn < length:
        raise TuningError(f"expected 0 <= crop_burn < crop_length ({length}), got {burn}", field="crop_burn")
    return (int(length), int(burn), int(segment))
