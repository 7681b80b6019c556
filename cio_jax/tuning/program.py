"""The compiled pieces of the driver: the filter's backend (EKF or INS), the optimiser,
the static ``TuneSettings``, the jitted optimiser step (``StepProgram``, one per setting
in the process) and the jitted forward pass (``eval_runner``).  See docs/tuning.md."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cio_jax.ekf import InsConfig, default_ins_params, default_params
from cio_jax.ekf import EkfState, NodeCarry
from cio_jax.tuning.cache import CachedProgram
from cio_jax.tuning.crops import GRADIENTS, crop_batch, crop_start
from cio_jax.tuning.data import TuningError, node_data
from cio_jax.tuning.ins import apply_theta_ins, check_spec_ins, init_theta_ins, run_terms_ins, scale_ins
from cio_jax.tuning.losses import LOSSES, Terms, loss_from_terms, run_terms
from cio_jax.tuning.params import TuneSpace, apply_theta, check_spec, init_theta, scale_covariances


class _Backend(NamedTuple):
    """The filter-specific pieces of the driver: the EKF's (robot_localization's model)
    or the INS's (``cio_jax.tuning.ins``)."""

    check_spec: Callable
    default_params: Callable
    init_theta: Callable
    apply_theta: Callable
    run_terms: Callable
    node_data: Callable
    scale: Callable
    vel_cols: frozenset


_INS = _Backend(check_spec_ins, default_ins_params, init_theta_ins, apply_theta_ins, run_terms_ins,
                lambda c, d: d, scale_ins, frozenset(range(3)))
_EKF = _Backend(check_spec, default_params, init_theta, apply_theta, run_terms, node_data, scale_covariances,
                frozenset(range(6, 9)))


def backend(config) -> _Backend:
    """The driver's filter-specific functions for ``config``.

    Args:
        config: an ``EkfConfig`` or an ``InsConfig``.

    Returns:
        The INS's functions for an ``InsConfig``, else the EKF's.
    """
    return _INS if isinstance(config, InsConfig) else _EKF


@functools.lru_cache(maxsize=32)
def make_optimizer(name: str = "adam", lr: float = 0.05, steps: int = 200) -> optax.GradientTransformation:
    """The optimiser ``cio tune --optimizer`` names (one object per argument set, so that
    ``step_program`` finds its compiled step again).

    Args:
        name: ``"adam"`` (Adam, learning rate cosine-decayed from ``lr`` over ``steps`` to
            5 % of it; use it with minibatches) or ``"lbfgs"`` (L-BFGS with a backtracking
            Armijo line search on values only: one gradient per step to compile and run;
            use it on the whole training set, ``TuneSettings(batch=None)``).
        lr: Adam's peak learning rate, on log-variances.
        steps: the schedule's length.

    Returns:
        The optax transformation.

    Raises:
        TuningError: an unknown name or a learning rate that is not finite and > 0.
    """
    if name == "adam":
        if not (np.isfinite(lr) and lr > 0):
            raise TuningError(f"expected a finite number > 0, got {lr}", field="lr")
        opt = optax.adam(optax.cosine_decay_schedule(float(lr), max(int(steps), 1), alpha=0.05))
    elif name == "lbfgs":
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=20,
                                                                            store_grad=False))
    else:
        raise TuningError(f"expected adam or lbfgs, got {name!r}", field="optimizer")
    _OPT_KEYS[id(opt)] = (opt, repr((name, float(lr), int(steps) if name == "adam" else 0)))
    return opt


#: id of each ``make_optimizer`` result -> (the object, its arguments' text): the key of
#: its exported programs (``cio_jax.tuning.cache``); another transformation is not exported
_OPT_KEYS: dict = {}


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """How ``tune`` runs (static).

    Args:
        loss: one of ``LOSSES``.
        spec: what is tuned (``TuneSpace``; the INS's names for an ``InsConfig``).
        steps: optimiser steps at most.
        batch: training episodes per step, drawn without replacement (the same size every
            step: one compilation); None: the whole training set every step (L-BFGS).
        optimizer: an optax transformation; None: ``make_optimizer("adam", 0.05, steps)``.
        validation: the held-out fraction of episodes.
        seed: the split's and the minibatches' seed.
        eval_every: the loss is evaluated on the full training and validation sets every
            this many steps; the best θ by validation loss is kept.
        patience: training stops after this many evaluations without a relative
            improvement of ``tol`` (the per-measurement NLL is flat near its optimum: a
            10 % change of one variance moves it by ~1e-4, so keep ``tol`` small).
        tol: the relative improvement that counts.
        segment: ``jax.checkpoint`` segment length in steps (0: none).
        truth_idx: the states with truth used by the truth losses (None: every state with
            finite truth somewhere in the data).
        eval_train_max: the training-set loss at evaluations is over at most this many
            training episodes (a fixed seeded subset; it is for the curves only).
        calibrate_scale: None (on for ``loss="mse"``, off otherwise), True or False.  The
            velocity MSE cannot see the common scale of the covariances
            (``scale_covariances``); calibration then multiplies every covariance (and a
            tuned P0) by the ``consistency_scale`` measured on the tuning episodes
            (validation plus the training episodes the evaluations use), which makes their
            average NEES equal its degrees of freedom and leaves the estimates as they are.
        polish: then up to this many L-BFGS steps on the whole training set from the
            result, same loss and split, evaluated every 2 steps (patience 3): the result
            is the L-BFGS run's best by validation loss (its step 0, the first run's
            result, among the candidates), with one history.
        gradient: ``"auto"`` (time crops for EKF episodes of at least
            ``crops.CROP_AUTO_MIN`` samples with Adam, else the full gradient),
            ``"crops"`` or ``"full"`` (every step's gradient through whole episodes of
            ``batch`` of them).
        crops: the crops per step (K).
        crop_length: each crop's samples (the burn-in included).
        crop_burn: the crop's first samples that only settle the filter.
        crop_refresh: the crops' start states are refreshed (a forward pass over the
            training episodes) every this many steps; None: every ``eval_every`` steps,
            each refresh then the evaluation's own pass (on the Betaflight sample, 42
            forward passes instead of 79, the warm ``cio tune`` 35 → 23 s, the validation
            NLL −3.22346 → −3.22322).
        crop_batches: the identifiability rule's Hessian averages this many fixed draws
            of ``crops`` crops.
    """

    loss: str = "nll"
    spec: TuneSpace = TuneSpace()
    steps: int = 200
    batch: int | None = 32
    optimizer: Any = None
    validation: float = 0.2
    seed: int = 0
    eval_every: int = 10
    patience: int = 5
    tol: float = 1e-5
    segment: int = 100
    truth_idx: tuple | None = None
    eval_train_max: int = 256
    calibrate_scale: bool | None = None
    polish: int = 0
    gradient: str = "auto"
    crops: int = 8
    crop_length: int = 192
    crop_burn: int = 48
    crop_refresh: int | None = None
    crop_batches: int = 1

    def transformation(self) -> optax.GradientTransformation:
        """The optimiser: ``optimizer``, or the default Adam for ``steps``."""
        return self.optimizer if self.optimizer is not None else make_optimizer("adam", 0.05, self.steps)

    def check(self) -> None:
        """Raise ``TuningError`` (naming the field) for a value out of its range."""
        if self.loss not in LOSSES:
            raise TuningError(f"expected one of {', '.join(LOSSES)}, got {self.loss!r}", field="loss")
        for name, lo in (("steps", 1), ("batch", 1), ("eval_every", 1), ("patience", 1), ("segment", 0),
                         ("polish", 0), ("eval_train_max", 1), ("crops", 1), ("crop_length", 2),
                         ("crop_burn", 0), ("crop_refresh", 1), ("crop_batches", 1)):
            v = getattr(self, name)
            if name in ("batch", "crop_refresh") and v is None:
                continue
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise TuningError(f"expected an integer >= {lo}, got {v!r}", field=name)
        if self.gradient not in GRADIENTS:
            raise TuningError(f"expected one of {', '.join(GRADIENTS)}, got {self.gradient!r}", field="gradient")
        if not (np.isfinite(self.tol) and self.tol >= 0):
            raise TuningError(f"expected a finite number >= 0, got {self.tol}", field="tol")


def _objective(config, spec, loss, truth_idx, segment, crop=None):
    """objective(theta, base, data) -> the scalar loss (not jitted); with ``crop``
    (``crops.crop_plan``'s ``(length, burn, segment)``) ``data`` is ``(episodes,
    states, e, seg)``: the crops ``crops.crop_batch`` cuts, from ``crop_start``'s states."""
    be = backend(config)
    n_truth = len(truth_idx)
    with_truth = loss in ("truth-nll", "nees")

    def objective(theta, base, data):
        params, P0 = be.apply_theta(spec, theta, base, None)
        if crop is None:
            t = be.run_terms(config, params, data, P0=P0, truth_idx=truth_idx, with_truth=with_truth, segment=segment)
        else:
            length, burn, cseg = crop
            episodes, states, e, seg = data
            t = be.run_terms(config, params, crop_batch(episodes, e, seg * cseg, length),
                             start=crop_start(states, e, seg, P0), burn=burn, truth_idx=truth_idx,
                             with_truth=with_truth, segment=0, remat=True)
        return loss_from_terms(loss, t, n_truth)

    return objective


def _masked(g, hold):
    return jax.tree_util.tree_map(lambda a, m: jnp.where(m, jnp.zeros_like(a), a), g, hold)


class StepProgram:
    """The jitted optimiser step for one static setting, ``step(theta, opt_state, base,
    data, hold) -> (theta, opt_state, loss, gradient)``; the gradient of the ``hold``
    entries (θ's structure of booleans) is zeroed, so they stay where θ starts them.
    ``traces`` counts its tracings (one per shape of the data); where the persistent
    cache is on, the traced step is exported and a later process loads it
    (``cio_jax.tuning.cache``: ``traces`` stays 0 there).

    Args:
        config: the filter's static configuration.
        spec: what is tuned (checked).
        loss: one of ``LOSSES``.
        truth_idx: the states with truth.
        segment: ``jax.checkpoint`` segment length.
        opt: the optax transformation (given the loss, its gradient and the loss
            function as extra arguments when it takes them: L-BFGS's line search).
        crop: None (``data`` is a batch of episodes), or ``(length, burn, segment)``:
            ``data`` is ``(episodes, states, e, seg)``, the gradient that of the crops
            (``cio_jax.tuning.crops``).
    """

    def __init__(self, config, spec, loss, truth_idx, segment, opt, crop=None):
        self.key = (config, spec, loss, tuple(truth_idx), segment, opt, crop)
        self.opt = opt
        self.crop = crop
        self.traces = 0
        objective = _objective(config, spec, loss, tuple(truth_idx), segment, crop)
        extra = isinstance(opt, optax.GradientTransformationExtraArgs)

        def step(theta, opt_state, base, data, hold):
            self.traces += 1   # runs at trace time only
            f = lambda th: objective(th, base, data)  # noqa: E731
            val, g = jax.value_and_grad(f)(theta)
            g = _masked(g, hold)
            if extra:
                upd, opt_state = opt.update(g, opt_state, theta, value=val, grad=g, value_fn=f)
            else:
                upd, opt_state = opt.update(g, opt_state, theta)
            return optax.apply_updates(theta, upd), opt_state, val, g

        okey = _OPT_KEYS.get(id(opt))
        if okey is None or okey[0] is not opt:   # not make_optimizer's: traced in each process
            self.step = jax.jit(step)
            return
        static = repr((config, spec, loss, tuple(truth_idx), segment, okey[1]) + ((crop,) if crop else ()))
        tree = jax.tree_util.tree_structure
        self.step = CachedProgram("tune-step", static, step, lambda a: tree((a[0], a[1], 0.0, a[0])))

    def init(self, theta: dict):
        """The optimiser state for ``theta``, strongly typed: optax's L-BFGS starts its
        line-search counter as a weak-typed scalar and the step returns it strong, so the
        second step would recompile the whole program."""
        return jax.tree_util.tree_map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), self.opt.init(theta))


@functools.lru_cache(maxsize=32)
def step_program(config, spec, loss, truth_idx, segment, opt, crop=None) -> StepProgram:
    """The ``StepProgram`` of a static setting, one per setting in the process (a second
    ``tune`` with the same setting, e.g. the identifiability rule's re-tune or a polish,
    does not recompile).

    Args:
        config, spec, loss, truth_idx, segment, opt, crop: as ``StepProgram``.

    Returns:
        The program.
    """
    return StepProgram(config, spec, loss, truth_idx, segment, opt, crop)


#: filter steps per loop iteration of the forward passes (``scan_terms``): 2 ran the
#: states pass of a 3 × 19 800-sample Betaflight tune in 160 against 216 ms (one core),
#: compiled in the same time; 4 was slower
FORWARD_UNROLL = 2


@functools.lru_cache(maxsize=32)
def states_runner(config, truth_idx, segment: int) -> Callable:
    """The jitted forward pass that also returns the filter's state at every segment
    start, ``runner(params, data, P0) -> (Terms, EkfState)`` (the crops' starts;
    ``run_terms(states=True)``), one per configuration.

    Args:
        config: the EKF's static configuration.
        truth_idx: the states with truth (a tuple).
        segment: the spacing of the states (T a multiple of it).

    Returns:
        The jitted function.
    """
    rt = backend(config).run_terms
    zero = Terms(*([0.0] * len(Terms._fields)))
    st = EkfState(0.0, 0.0, NodeCarry(0.0, 0.0) if getattr(config, "node", False) else None)
    tree = jax.tree_util.tree_structure((zero, st))
    return CachedProgram("tune-states", repr((config, tuple(truth_idx), int(segment))),
                         lambda params, data, P0: rt(config, params, data, P0=P0, truth_idx=truth_idx,
                                                     with_truth=True, segment=segment, states=True,
                                                     unroll=FORWARD_UNROLL),
                         lambda a: tree)


@functools.lru_cache(maxsize=32)
def eval_runner(config, truth_idx) -> Callable[..., Terms]:
    """The jitted forward pass ``runner(params, data, P0) -> Terms`` (P0 None or (n, n)),
    one per configuration: shared by the driver's evaluations and ``evaluate_params``,
    one compilation per data shape.

    Args:
        config: the filter's static configuration.
        truth_idx: the states with truth (a tuple).

    Returns:
        The jitted function.
    """
    rt = backend(config).run_terms
    zero = jax.tree_util.tree_structure(Terms(*([0.0] * len(Terms._fields))))
    return CachedProgram("tune-eval", repr((config, tuple(truth_idx))),
                         lambda params, data, P0: rt(config, params, data, P0=P0, truth_idx=truth_idx,
                                                     with_truth=True, unroll=FORWARD_UNROLL), lambda a: zero)
