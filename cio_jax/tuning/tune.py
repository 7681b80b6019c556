"""Tune the EKF's noise covariances by gradient descent through the filter.

The filter is ``cio_jax.ekf`` (any static ``EkfConfig``: its options pass through
untouched); what is tuned is a subset of its traced parameters:

====================  ==========================================  ======================
name                  parameter                                    θ (unconstrained)
====================  ==========================================  ======================
``Q``                 process-noise rate (15×15)                   log-diagonal (15,) or
                                                                   per-3×3-block Cholesky
``R_gyro``            gyro covariance (3×3, (rad/s)²)              log-diag or Cholesky
``R_accel``           accelerometer covariance (3×3, (m/s²)²)      log-diag or Cholesky
``R_attitude``        AHRS attitude covariance (3×3, rad²)         log-diag or Cholesky
``R_contact``         Σ_ε of the parallel collision update         log-diag or Cholesky
``var_normal``        σ_n² of the 1-D normal collision update      log (scalar)
``P0``                initial covariance (15×15, all episodes)     log-diagonal (15,)
====================  ==========================================  ======================

The losses (``LOSSES``, ``cio_jax.tuning.losses``) are accumulated inside the scan,
per episode, so that no per-step covariance is stored; backpropagation runs through
``lax.scan`` in ``jax.checkpoint`` segments (``segment`` steps each): memory is
O(T/segment + segment) filter states per episode instead of O(T).  The driver
(``tune``) takes any optax transformation (default: Adam with a cosine schedule on
minibatches of episodes; ``make_optimizer("lbfgs")`` on the whole training set), keeps
the best parameters by a held-out validation split with early stopping, and raises
``NonFiniteLoss`` (with the last finite result attached) on a NaN or Inf loss or
gradient, never carries on.  See docs/tuning.md.
"""

from __future__ import annotations

import dataclasses
import time as _time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfConfig, EkfParams
from cio_jax.tuning.data import (
    NonFiniteLoss, TuneData, TuningError, pad_episodes, pad_time, split_episodes, truth_states,
)
from cio_jax.tuning.losses import Terms, loss_from_terms, metrics_from_terms
from cio_jax.tuning.params import TuneSpace, consistency_scale, hold_mask
from cio_jax.tuning.crops import crop_plan, draw_crops
from cio_jax.tuning.program import (
    _OPT_KEYS, StepProgram, TuneSettings, _Backend, backend, eval_runner, make_optimizer, states_runner, step_program,
)


class TuneResult(NamedTuple):
    """The result of ``tune``: the best parameters (by validation loss, or training loss
    without a split) and how they were found.  ``history``: step, loss_train
    (minibatch), eval_step, eval_train, eval_validation, eval_wall_s (seconds since the
    start, compilation included), eval_cost_s (of which spent in the evaluations,
    cumulative).  ``n_filter_evals``: episode-passes of the filter (forward+backward
    count as one).  ``covariance_scale``: c applied to every covariance after the loss
    (``calibrate_scale``).  ``program``: the compiled optimiser step of the run (of its
    first stage with ``polish``).  ``eval_size``: the episode count the run's forward
    passes were compiled for (``eval_chunks``; pass it to ``evaluate_params``).  ``zero_gradient``: θ's structure of booleans, True
    where the gradient was exactly 0 at every step (the loss does not depend on the
    entry: its Hessian row and column are 0)."""

    spec: TuneSpace
    config: EkfConfig
    loss: str
    theta: dict
    params: EkfParams
    P0: Any
    history: dict
    best_step: int
    train_idx: np.ndarray
    validation_idx: np.ndarray
    n_steps_run: int
    stopped_early: bool
    wall_s: float
    n_filter_evals: int
    truth_idx: tuple
    covariance_scale: float = 1.0
    program: Any = None
    eval_size: int | None = None
    zero_gradient: dict | None = None


def auto_loss(data: TuneData, config=None) -> str:
    """The recommended loss for ``data``.

    ``"mse"`` (then the covariances' scale calibrated: ``TuneSettings.calibrate_scale``)
    when it has velocity truth — on the default scenarios, held out, it cut the velocity
    RMSE by 23–26 % against robot_localization's defaults, where ``truth-nll`` cut it by
    9 %, with ANEES 8.5 / 12.5 against 11.0 / 14.1 (64- and 256-episode logs;
    docs/tuning.md) — else ``"nll"`` (maximum likelihood, no truth).

    Args:
        data: the tuning data.
        config: the filter's configuration (its velocity columns), None for the EKF.

    Returns:
        ``"mse"`` or ``"nll"``.
    """
    cols = backend(config).vel_cols if config is not None else frozenset(range(6, 9))
    return "mse" if cols <= set(truth_states(data)) else "nll"


class _Run(NamedTuple):
    """What one ``tune`` call holds fixed."""

    config: Any
    settings: TuneSettings
    spec: TuneSpace
    be: _Backend
    base: Any
    train_eval: list
    valid: list | None
    tr_idx: np.ndarray
    va_idx: np.ndarray
    truth_idx: tuple
    runner: Callable
    program: StepProgram
    t_start: float
    eval_size: int
    n_train_eval: int
    n_valid: int
    both: Any = None    # crops: the training then the validation episodes, evaluated in one pass


class _State(NamedTuple):
    """What changes between steps: the best θ so far, the early-stop count, the filter
    passes and the history."""

    theta: dict
    score: float
    step: int
    bad_evals: int
    stopped: bool
    n_evals: int
    hist: dict
    zero_grad: dict | None = None


def _snapshot(run: _Run, st: _State, k: int) -> TuneResult:
    params, P0t = run.be.apply_theta(run.spec, st.theta, run.base, None)
    return TuneResult(run.spec, run.config, run.settings.loss, st.theta, params, P0t, st.hist, st.step, run.tr_idx,
                      run.va_idx, k, st.stopped, _time.perf_counter() - run.t_start, st.n_evals, run.truth_idx,
                      program=run.program, eval_size=run.eval_size, zero_gradient=st.zero_grad)


def eval_chunks(data: TuneData, size: int) -> list:
    """``data`` cut into chunks of ``size`` episodes, the last one padded
    (``pad_episodes``): every forward pass of a run is then one compiled shape.

    Args:
        data: the episodes.
        size: the episodes per chunk.

    Returns:
        ``[(chunk, n_real), ...]`` in episode order.
    """
    E = data.n_episodes
    return [(pad_episodes(data.take(np.arange(i, min(i + size, E))), size), min(size, E - i))
            for i in range(0, E, size)]


def eval_terms(runner, params, chunks: list, P0=None) -> Terms:
    """The per-episode ``Terms`` of ``eval_chunks``' chunks, the padding dropped (the
    chunks are dispatched before any result is read: JAX's dispatch is asynchronous).

    Args:
        runner: the jitted forward pass (``eval_runner``).
        params: the filter's parameters.
        chunks: ``eval_chunks``' list.
        P0: a common initial covariance, or None (the data's).

    Returns:
        The ``Terms``, one entry per real episode.
    """
    outs = [(runner(params, c, P0), n) for c, n in chunks]
    parts = [Terms(*(a[:n] for a in t)) for t, n in outs]
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)


def _full_loss(run: _Run, th: dict, chunks: list) -> float:
    params, P0t = run.be.apply_theta(run.spec, th, run.base, None)
    return float(loss_from_terms(run.settings.loss, eval_terms(run.runner, params, chunks, P0t), len(run.truth_idx)))


def _evaluate(run: _Run, st: _State, k: int, th: dict) -> tuple[_State, float, float]:
    """The full-set losses at step ``k``, the history and the best θ updated."""
    s, hist = run.settings, st.hist
    t_eval = _time.perf_counter()
    if run.both is not None:   # crops: one pass over both sets (its states kept for the crops)
        params, P0t = run.be.apply_theta(run.spec, th, run.base, None)
        t = run.runner(params, run.both, P0t)
        n = run.n_train_eval
        lt, lv = (float(loss_from_terms(s.loss, Terms(*(a[sl] for a in t)), len(run.truth_idx)))
                  for sl in (slice(0, n), slice(n, None)))
        lv = lv if run.valid is not None else float("nan")
        n_evals = st.n_evals + run.both.n_episodes
    else:
        lt = _full_loss(run, th, run.train_eval)
        n_evals = st.n_evals + run.n_train_eval
        if run.valid is not None:
            lv = _full_loss(run, th, run.valid)
            n_evals += run.n_valid
        else:
            lv = float("nan")
    hist["eval_step"].append(k)
    hist["eval_train"].append(lt)
    hist["eval_validation"].append(lv)
    now = _time.perf_counter()
    hist["eval_wall_s"].append(now - run.t_start)
    hist["eval_cost_s"].append((hist["eval_cost_s"][-1] if hist["eval_cost_s"] else 0.0) + now - t_eval)
    st = st._replace(n_evals=n_evals)
    score = lv if run.valid is not None else lt
    if not np.isfinite(score):
        raise NonFiniteLoss(f"{'validation' if run.valid is not None else 'training'} loss is {score} at step {k} "
                            f"(loss {s.loss}): NaN/Inf in the filter or a step it flagged bad (non-PD S, "
                            "non-finite P); stopped, last finite parameters in .result", _snapshot(run, st, k))
    if (not np.isfinite(st.score)) or score < st.score - s.tol * abs(st.score):
        st = st._replace(theta=th, score=score, step=k, bad_evals=0)
    else:
        st = st._replace(bad_evals=st.bad_evals + 1, stopped=st.stopped or st.bad_evals + 1 >= s.patience)
    return st, lt, lv


def _finish(run: _Run, st: _State, k: int, calibrate: bool) -> TuneResult:
    res = _snapshot(run, st, k)
    if not calibrate:
        return res
    # on the sets the evaluations ran on (no new compilation), with the data's own P0
    # unless P0 is tuned: P0 is data here, so it is not scaled, and the estimate moves
    # by that alone (0.07 % in velocity RMSE on the default scenarios; with P0 scaled
    # too it is unchanged, tested)
    chunks = run.train_eval + (run.valid or []) if run.both is None else [(run.both, run.both.n_episodes)]
    t = eval_terms(run.runner, res.params, chunks, res.P0)   # Terms: (E,) per episode
    c = consistency_scale(metrics_from_terms(t, len(run.truth_idx)))
    if not (np.isfinite(c) and c > 0):
        raise NonFiniteLoss(f"the consistency scale is {c}; parameters left uncalibrated in .result", res,
                            field="calibrate_scale")
    return res._replace(params=run.be.scale(res.params, c), P0=None if res.P0 is None else res.P0 * c,
                        covariance_scale=c)


def tune(config: EkfConfig, data: TuneData, settings: TuneSettings = TuneSettings(), *,
         base: EkfParams | None = None, P0=None, hold: dict | None = None,
         callback: Callable[[dict], None] | None = None) -> TuneResult:
    """Tune ``settings.spec.tune`` of ``base`` on ``data``.

    Each step draws ``settings.batch`` training episodes (or takes the whole training
    set); every ``eval_every`` steps the full-set losses are evaluated and the best θ by
    validation loss kept (``TuneSettings``).

    Args:
        config: the filter's static configuration: an ``EkfConfig``, or an ``InsConfig``
            (the INS's noise, ``cio_jax.tuning.ins``: ``spec.tune`` from ``INS_TUNABLE``,
            ``base`` ``InsParams``, ``data`` from ``ins_data_from_log``).
        data: the episodes (``TuneData``).
        settings: how to run (``TuneSettings``).
        base: the starting parameters (default ``default_params``).
        P0: the starting P0 (15, 15) when "P0" is tuned (default the data's first).
        hold: θ's names → booleans of θ's shape: entries kept at their starting value
            (their gradient zeroed; ``cio_jax.tuning.ident``).
        callback: called after every step with ``{"step", "loss"}`` (and the
            evaluation's ``eval_train``, ``eval_validation``): progress bars.

    Returns:
        The ``TuneResult``.

    Raises:
        TuningError: a setting out of range, or a loss the data has no truth for.
        NonFiniteLoss: a NaN/Inf loss or gradient (the last finite result attached).
    """
    t_start = _time.perf_counter()
    s = settings
    be = backend(config)
    spec = be.check_spec(s.spec)
    s.check()
    loss = s.loss
    dtype = data.x0.dtype
    base = base if base is not None else be.default_params(dtype)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), base)
    truth_idx = tuple(int(i) for i in (truth_states(data) if s.truth_idx is None else s.truth_idx))
    if loss in ("truth-nll", "nees", "mse") and (not truth_idx or (loss == "mse" and not be.vel_cols & set(truth_idx))):
        raise TuningError(f"needs truth ({'velocity' if loss == 'mse' else 'states'}) in the data; "
                          "use nll (or nis) for logs without truth", field="loss", value=loss)
    if P0 is None and "P0" in spec.tune:
        P0 = data.P0[0]
    theta = be.init_theta(spec, base, P0)
    hold = hold_mask(theta, hold)
    data = be.node_data(config, data)
    data = pad_time(data, s.segment) if s.segment else data
    tr_idx, va_idx = split_episodes(data.n_episodes, s.validation, s.seed)
    train = data.take(tr_idx)
    valid = data.take(va_idx) if len(va_idx) else None
    if len(tr_idx) > s.eval_train_max:
        sub = np.sort(np.random.default_rng(s.seed + 2).choice(len(tr_idx), s.eval_train_max, replace=False))
        train_eval = train.take(sub)
    else:
        train_eval = train
    b = len(tr_idx) if s.batch is None else min(s.batch, len(tr_idx))
    opt = s.transformation()
    T = int(data.inputs.dt.shape[1])
    okey = _OPT_KEYS.get(id(opt))
    stochastic = s.batch is not None and not (okey is not None and okey[0] is opt and okey[1].startswith("('lbfgs'"))
    crop = crop_plan(s.gradient, T, s.segment, s.crop_length, s.crop_burn, stochastic, be is backend(EkfConfig()))
    prog = step_program(config, spec, loss, truth_idx, s.segment, opt, crop)
    runner = eval_runner(config, truth_idx)
    # one compiled forward pass for both sets: chunks of the smaller one's size
    size = min(train_eval.n_episodes, valid.n_episodes) if valid is not None else train_eval.n_episodes
    both = None
    if crop is not None:
        # one forward program for the run: over the training then the validation episodes,
        # it gives the crops' starts (crops are drawn from the training ones) and every
        # evaluation (its states kept: a refresh at that θ); the report's passes pad to it
        both = train if valid is None else data.take(np.concatenate([tr_idx, va_idx]))
        prog.states = states_runner(config, truth_idx, s.segment)
        prog.runner = runner = _KeepStates(prog.states, both)
        train_eval, size = train, both.n_episodes
        crop_cost = s.crops * crop[0] / T        # episodes' worth of filter steps per step
    opt_state = prog.init(theta)
    rng = np.random.default_rng(s.seed + 1)
    run = _Run(config, s, spec, be, base, eval_chunks(train_eval, size) if crop is None else [(both, len(tr_idx))],
               None if valid is None else eval_chunks(valid, size), tr_idx, va_idx, truth_idx,
               runner, prog, t_start, size, train_eval.n_episodes, 0 if valid is None else valid.n_episodes, both)
    st = _State(theta, np.inf, 0, 0, False, 0, {"step": [], "loss_train": [], "eval_step": [], "eval_train": [],
                                                "eval_validation": [], "eval_wall_s": [], "eval_cost_s": []})
    st, _, _ = _evaluate(run, st, 0, theta)
    k, evaluated = 0, 0
    zg = jax.tree_util.tree_map(lambda a: np.ones(np.shape(a), bool), theta)
    for k in range(1, s.steps + 1):
        if crop is not None:
            if (k - 1) % (s.crop_refresh or s.eval_every) == 0:   # the crops' start states at the current θ
                if evaluated == k - 1 and runner.kept is not None:
                    states = runner.kept        # the evaluation at this θ ran the pass
                else:
                    params_k, P0_k = be.apply_theta(spec, theta, base, None)
                    states = prog.states(params_k, both, P0_k)[1]
                    st = st._replace(n_evals=st.n_evals + both.n_episodes)
            e, sg = draw_crops(rng, len(tr_idx), T, s.segment, crop[0], s.crops)
            mb = (both, states, e, sg)
        else:
            mb = train if s.batch is None else train.take(np.sort(rng.choice(len(tr_idx), size=b, replace=False)))
        new_theta, opt_state, val, g = prog.step(theta, opt_state, base, mb, hold)
        st = st._replace(n_evals=st.n_evals + (b if crop is None else crop_cost))
        val = float(val)
        if not np.isfinite(val) or not _finite_tree(g):
            what = "loss" if not np.isfinite(val) else "gradient"
            raise NonFiniteLoss(f"training {what} is non-finite ({val}) at step {k} (loss {loss}): NaN/Inf in the "
                                "filter or a step it flagged bad (non-PD S, non-finite P); stopped, last finite "
                                "parameters in .result", _snapshot(run, st, k))
        theta = new_theta
        zg = jax.tree_util.tree_map(lambda z, a: z & (np.asarray(a) == 0), zg, g)
        st = st._replace(zero_grad=zg)
        st.hist["step"].append(k)
        st.hist["loss_train"].append(val)
        rec = {"step": k, "loss": val}
        if k % s.eval_every == 0 or k == s.steps:
            st, lt, lv = _evaluate(run, st, k, theta)
            evaluated = k
            rec.update(eval_train=lt, eval_validation=lv)
        if callback is not None:
            callback(rec)
        if st.stopped:
            break
    calibrate = (loss == "mse") if s.calibrate_scale is None else bool(s.calibrate_scale)
    res = _finish(run, st, k, calibrate)
    if not s.polish:
        return res
    polish = dataclasses.replace(s, steps=s.polish, batch=None, optimizer=make_optimizer("lbfgs"), eval_every=2,
                                 patience=3, polish=0, truth_idx=truth_idx)
    second = tune(config, data, polish, base=res.params, P0=res.P0 if res.P0 is not None else P0, hold=hold,
                  callback=None if callback is None else
                  (lambda r, n=res.n_steps_run: callback({**r, "step": n + r["step"]})))
    return _polished(res, second, t_start)


class _KeepStates:
    """A forward pass ``(params, data, P0) -> Terms`` made of the states runner
    (``program.states_runner``) that keeps the states of its last call on ``keep`` (the
    training set): the crops' starts at the θ just evaluated."""

    def __init__(self, states_prog, keep):
        self.prog, self.keep, self.kept = states_prog, keep, None

    def __call__(self, params, data, P0):
        terms, states = self.prog(params, data, P0)
        if data is self.keep:
            self.kept = states
        return terms


def _finite_tree(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree_util.tree_leaves(tree))


def _polished(first: TuneResult, second: TuneResult, t_start: float) -> TuneResult:
    """One result of a run followed by an L-BFGS run started at its result: the
    second's parameters (its step 0 is the first's result, so by validation it is no
    worse than that start), the histories joined with the second's steps and clocks
    continuing the first's."""
    n, h1, h2 = first.n_steps_run, first.history, second.history
    w1, c1 = first.wall_s, h1["eval_cost_s"][-1]
    # the second run's evaluation at its step 0 is the first's best again: not repeated
    hist = {"step": h1["step"] + [n + k for k in h2["step"]], "loss_train": h1["loss_train"] + h2["loss_train"],
            "eval_step": h1["eval_step"] + [n + k for k in h2["eval_step"][1:]],
            "eval_train": h1["eval_train"] + h2["eval_train"][1:],
            "eval_validation": h1["eval_validation"] + h2["eval_validation"][1:],
            "eval_wall_s": h1["eval_wall_s"] + [w1 + w for w in h2["eval_wall_s"][1:]],
            "eval_cost_s": h1["eval_cost_s"] + [c1 + c for c in h2["eval_cost_s"][1:]]}
    best = first.best_step if second.best_step == 0 else n + second.best_step
    return second._replace(history=hist, best_step=best, n_steps_run=n + second.n_steps_run,
                           wall_s=_time.perf_counter() - t_start,
                           n_filter_evals=first.n_filter_evals + second.n_filter_evals, program=first.program,
                           zero_gradient=None if first.zero_gradient is None or second.zero_gradient is None else
                           jax.tree_util.tree_map(lambda a, b: a & b, first.zero_gradient, second.zero_gradient))


def evaluate_params(config: EkfConfig, params: EkfParams, data: TuneData, *, P0=None, truth_idx=None,
                    runner=None, size: int | None = None) -> dict[str, Any]:
    """Metrics of fixed parameters on ``data``; one forward pass.

    Args:
        config: the filter's static configuration.
        params: the parameters.
        data: the episodes.
        P0: a common initial covariance (n, n), or None (the data's).
        truth_idx: the states with truth (default every state with truth in ``data``).
        runner: the jitted forward pass (default ``eval_runner(config, truth_idx)``).
        size: run in chunks of this many episodes (``TuneResult.eval_size``: the tune's
            compiled pass serves them), None: all at once.

    Returns:
        ``metrics_from_terms``' dict.
    """
    if truth_idx is None:
        truth_idx = truth_states(data)
    truth_idx = tuple(truth_idx)
    runner = runner or eval_runner(config, truth_idx)
    data = backend(config).node_data(config, data)
    dtype = data.x0.dtype
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)
    P0 = None if P0 is None else jnp.asarray(P0, dtype)
    t = runner(params, data, P0) if size is None else eval_terms(runner, params, eval_chunks(data, size), P0)
    return metrics_from_terms(t, len(truth_idx))


