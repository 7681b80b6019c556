"""Identifiability of a tune at its solution (docs/tuning.md, "Identifiability").

The information matrix is the Hessian H of the tuning loss (on the training episodes)
in θ, the log-parameters the optimiser moves (``jax.hessian``; one entry per scalar of
θ: a log-σ of the INS, a log-variance of a diagonal EKF covariance).  As in ``cio
sysid`` (``cio_jax.sysid.information``), H scaled to unit diagonal gives the
condition number, and the parameter correlations are those of H⁻¹.  The rule, applied
to the entries being tuned:

- **no information**: H_ii ≤ ``INFO_REL_FLOOR`` × max_j H_jj (the loss is flat along
  the entry: e.g. the wheel σ on a log without wheel speeds, σ_n on a log without
  collision updates, the AHRS aid σ without an AHRS — those are exactly 0);
- **collinear**: a pair with |ρ_ij| > ``RHO_COLLINEAR`` (sysid's 0.999: the pair's
  variance inflation 1 / (1 − ρ²) exceeds 500), or, when no pair says it but the
  unit-diagonal information has a condition number above ``COND_MAX``, the largest
  entry of its weakest eigenvector with the next largest.

With the ``mse`` loss and the covariance scale calibrated after it (``tune``'s
``calibrate_scale``), the common scale of the noise is set by the calibration, not
by the loss (which cannot see it): its direction (all entries equally) gets the
information of the best-determined entry before the rule is applied.

Entries with no information, and of each collinear pair the one with less information
of its own (H_ii; the later in the list on a tie), are **held** at their starting value
(the default, or ``--init``) and the tune is run again with them held
(``tune(..., hold=...)``).  Status words, first that applies: ``not-converged`` (the
optimiser's best was its last evaluation at the step limit, still improving; or H on
the free entries is not positive definite: not a minimum), ``unidentifiable`` (a
collinear pair remains: holding was switched off), ``converged``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jax.flatten_util import ravel_pytree

from cio_jax.sysid import RHO_COLLINEAR, information
from cio_jax.tuning.crops import tile_crops
from cio_jax.tuning.data import pad_time, split_episodes
from cio_jax.tuning.params import hold_mask
from cio_jax.tuning.program import TuneSettings, backend
from cio_jax.tuning.tune import tune

INFO_REL_FLOOR = 1e-6
COND_MAX = 1e6
#: with time crops, skip the second run when every held entry is still at its start (its
#: gradient was 0 at every step: the first run already is the run with it held).  Off: the
#: second run, from the first's solution with Adam's schedule restarted, also goes on
#: optimising (on the Betaflight sample it took the validation NLL from -3.06 to -3.22),
#: which the defaults' users get today
SKIP_UNMOVED_RETUNE = False


def flat_names(theta: dict) -> list[str]:
    """Names of θ's scalars in ``ravel_pytree`` order (dict keys sorted).

    Args:
        theta: θ, name → array.

    Returns:
        ``name`` for a scalar, ``name[i,j]`` for each entry of an array.
    """
    out = []
    for k in sorted(theta):
        a = np.asarray(theta[k])
        if a.ndim == 0:
            out.append(k)
        else:
            out += [f"{k}[{','.join(str(j) for j in ix)}]" for ix in np.ndindex(a.shape)]
    return out


def _flat_mask(theta: dict, held: set[str]) -> dict:
    names = iter(flat_names(theta))
    mask = {}
    for k in sorted(theta):
        a = np.asarray(theta[k])
        mask[k] = np.array([next(names) in held for _ in range(a.size)], bool).reshape(a.shape)
    return mask


#: central-difference step in θ (log units: a 0.1 % change of a value) of the Hessian
FD_STEP = 1e-3


def hessian(program, theta: dict, base, data, hold: dict, columns: list[int] | None = None) -> np.ndarray:
    """H = ∇²_θ loss at ``theta`` on ``data``, by central differences of the gradient
    that the tune's own compiled optimiser step returns (``TuneResult.program``: no
    further compilation; ``data`` of the step's shape).

    Args:
        program: the ``StepProgram`` of the tune.
        theta: where.
        base: the parameters θ is applied to.
        data: episodes of the step's shape (with crops, the step's ``(episodes, states,
            e, seg)``; a list of them: H averaged over the list, the same crops at every
            point of the differences).
        hold: θ's structure of booleans (rows of held entries are 0: their gradient is masked).
        columns: the columns computed (default all), the others left 0.

    Returns:
        H (P, P), symmetrised over the computed columns.
    """
    opt_state = program.init(theta)
    vec, unravel = ravel_pytree(theta)

    batches = data if isinstance(data, list) else [data]

    def grad(v):
        gs = [program.step(unravel(v), opt_state, base, d, hold)[3] for d in batches]   # dispatched, then read
        return np.mean([np.asarray(ravel_pytree(g)[0], float) for g in gs], axis=0)

    P = int(vec.size)
    H = np.zeros((P, P))
    for i in (range(P) if columns is None else columns):
        e = jnp.zeros_like(vec).at[i].set(FD_STEP)
        H[:, i] = (grad(vec + e) - grad(vec - e)) / (2.0 * FD_STEP)
    if columns is not None:
        c = np.asarray(columns, int)
        Hc = H[np.ix_(c, c)]
        H[np.ix_(c, c)] = 0.5 * (Hc + Hc.T)
        return H
    return 0.5 * (H + H.T)


def analyse(H: np.ndarray, names: list[str], free: list[str], *, scale_direction: bool = False) -> dict[str, Any]:
    """The rule (module doc) on the ``free`` entries of H.

    Args:
        H: the information (P, P).
        names: the names of its rows (``flat_names``).
        free: the entries the rule applies to.
        scale_direction: give the common-scale direction the best-determined entry's
            information first (``mse`` with the covariance scale calibrated).

    Returns:
        JSON-able: ``names`` (informed entries), ``correlation``, ``condition_number``,
        ``no_information``, ``collinear`` (pairs with ρ and the rule), ``hold``,
        ``information_diagonal``, ``min_eigenvalue``, ``positive_definite``.
    """
    idx = [names.index(n) for n in free]
    Hf = H[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    d = np.abs(np.diag(Hf))          # negative curvature is information too (not at a minimum: the status says so)
    dmax = float(np.max(d)) if d.size else 0.0
    noinfo = [free[i] for i in range(len(free)) if not (dmax > 0 and d[i] > INFO_REL_FLOOR * dmax)]
    inf_names = [n for n in free if n not in noinfo]
    ii = [free.index(n) for n in inf_names]
    Hi = Hf[np.ix_(ii, ii)]
    if scale_direction and len(ii) > 1:
        u = np.full(len(ii), 1.0 / np.sqrt(len(ii)))
        Hi = Hi + float(np.max(np.diag(Hi))) * np.outer(u, u)
    info = information(Hi) if len(ii) else {"corr": np.zeros((0, 0)), "condition_number": 1.0}
    corr, cond = info["corr"], info["condition_number"]
    pairs = []
    at_minimum = bool(np.all(np.diag(Hi) > 0))   # else no correlations: H^-1 is no covariance there
    for a in range(len(ii) if at_minimum else 0):
        for b in range(a + 1, len(ii)):
            r = float(corr[a, b])
            if not np.isfinite(r) or abs(r) > RHO_COLLINEAR:
                pairs.append({"pair": [inf_names[a], inf_names[b]], "rho": r if np.isfinite(r) else None,
                              "rule": f"|rho| > {RHO_COLLINEAR}" if np.isfinite(r) else "singular information"})
    if at_minimum and not pairs and len(ii) > 1 and not cond <= COND_MAX:
        dd = np.sqrt(np.clip(np.diag(Hi), 1e-300, None))
        w, V = np.linalg.eigh(Hi / np.outer(dd, dd))
        o = np.argsort(-np.abs(V[:, 0]))
        pairs.append({"pair": [inf_names[o[0]], inf_names[o[1]]], "rho": None,
                      "rule": f"condition number {cond:.3g} > {COND_MAX:g} (weakest eigenvector)"})
    pairs.sort(key=lambda p: -abs(p["rho"]) if p["rho"] is not None else -2.0)
    hold = list(noinfo)
    for p in pairs:
        a, b = p["pair"]
        if a in hold or b in hold:
            continue
        da, db = H[names.index(a), names.index(a)], H[names.index(b), names.index(b)]
        hold.append(b if db <= da else a)
    try:
        ev = np.linalg.eigvalsh(Hf) if Hf.size else np.zeros(0)
    except np.linalg.LinAlgError:
        ev = np.array([np.nan])
    return {"names": inf_names, "correlation": np.asarray(corr, float).tolist(), "condition_number": float(cond),
            "no_information": noinfo, "collinear": pairs, "hold": hold,
            "information_diagonal": {n: float(H[names.index(n), names.index(n)]) for n in free},
            "min_eigenvalue": float(np.min(ev)) if ev.size else None,
            "positive_definite": bool(ev.size == 0 or (np.all(np.isfinite(ev)) and np.min(ev) > 0))}


def _still_improving(res) -> bool:
    h = res.history
    return (not res.stopped_early) and bool(h["eval_step"]) and res.best_step == h["eval_step"][-1] \
        and res.best_step > 0


def tune_identified(config, data, settings: TuneSettings = TuneSettings(), *, base=None, P0=None,
                    hold_auto: bool = True, callback=None) -> tuple[Any, dict]:
    """``tune``, then the identifiability rule at its solution; entries the rule holds
    are reset to their starting value and the tune run again with them held.

    Args:
        config: the filter's static configuration (``EkfConfig`` or ``InsConfig``).
        data: the episodes.
        settings: the tune's ``TuneSettings``.
        base: the starting parameters (default the filter's defaults).
        P0: the starting P0 when "P0" is tuned.
        hold_auto: hold what the rule says (off: reported only).
        callback: ``tune``'s progress callback (both runs).

    Returns:
        ``(TuneResult, report)``; the report (JSON-able): ``status``, ``held`` (name →
        value and why), ``analysis`` (the final one: correlations, condition number),
        ``first`` (the first one when it held any), ``rule``, ``still_improving``.
    """
    be = backend(config)
    spec = be.check_spec(settings.spec)
    dtype = data.x0.dtype
    base = base if base is not None else be.default_params(dtype)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), base)
    loss, segment = settings.loss, settings.segment
    calibrate = (loss == "mse") if settings.calibrate_scale is None else settings.calibrate_scale
    res = tune(config, data, settings, base=base, P0=P0, callback=callback)
    program = res.program
    tr_idx, _ = split_episodes(data.n_episodes, settings.validation, settings.seed)
    d = be.node_data(config, data)
    d = pad_time(d, segment) if segment else d
    n_h = len(tr_idx) if settings.batch is None or program.crop else min(settings.batch, len(tr_idx))
    train = d.take(tr_idx[:n_h])            # the step's shape: the minibatch size, or the training set
    if P0 is None and "P0" in spec.tune:
        P0 = data.P0[0]
    theta0 = be.init_theta(spec, base, P0)
    names = flat_names(theta0)
    scale_dir = loss == "mse" and bool(calibrate)

    def run_analysis(r, free, hold, b):
        th = {k: jnp.asarray(v, dtype) for k, v in r.theta.items()}
        b = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), b)
        at = train
        if program.crop:   # the crops' states at the solution; fixed draws (crops.tile_crops)
            length, _, cseg = program.crop
            params, P0t = be.apply_theta(spec, th, b, None)
            episodes = program.runner.keep          # the run's: training episodes first
            states = program.states(params, episodes, P0t)[1]
            at = [(episodes, states, e, sg) for e, sg in tile_crops(len(tr_idx), int(train.inputs.dt.shape[1]),
                                                                     cseg, length, settings.crops,
                                                                     settings.crop_batches, settings.seed + 3)]
        # an entry whose gradient was exactly 0 at every step (the loss does not depend on it)
        # has a zero row, hence column: not differenced
        zero = set() if r.zero_gradient is None else \
            {n for n, z in zip(names, np.concatenate([np.ravel(r.zero_gradient[k]) for k in sorted(r.zero_gradient)]))
             if z}
        H = hessian(program, th, b, at, hold, columns=[names.index(n) for n in free if n not in zero])
        return analyse(H, names, free, scale_direction=scale_dir), H

    first, H_first = run_analysis(res, names, hold_mask(theta0, None), base)
    held = {}
    report: dict[str, Any] = {}
    retuned = False
    if hold_auto and first["hold"]:
        hold_set = set(first["hold"])
        if len(hold_set) == len(names):
            hold_set = set()                       # nothing left to tune: report, do not hold everything
        if hold_set:
            mask = _flat_mask(theta0, hold_set)
            start = {k: jnp.where(jnp.asarray(mask[k]), theta0[k], res.theta[k]) for k in theta0}
            base2, P0_2 = be.apply_theta(spec, start, base, None)
            # with crops, a run whose held entries never moved (their gradient was 0 at
            # every step: no information) already is the run with them held
            unmoved = all(bool(np.all(np.asarray(res.theta[k])[mask[k]] == np.asarray(theta0[k])[mask[k]]))
                          for k in theta0)
            if not (SKIP_UNMOVED_RETUNE and program.crop and unmoved):
                res = tune(config, data, settings, base=base2, P0=P0_2 if "P0" in spec.tune else P0,
                           callback=callback, hold=mask)
                retuned = True
            report["first"] = first
            v0 = np.concatenate([np.ravel(np.asarray(theta0[k], float)) for k in sorted(theta0)])
            for n in sorted(hold_set, key=names.index):
                why = "no information" if n in first["no_information"] else \
                    "collinear with " + next(p["pair"][1 - p["pair"].index(n)] for p in first["collinear"]
                                             if n in p["pair"])
                held[n] = {"log_value": float(v0[names.index(n)]), "value": float(np.exp(v0[names.index(n)])),
                           "why": why}
    free = [n for n in names if n not in held]
    final = first
    if held:
        final = run_analysis(res, free, hold_mask(theta0, mask), base2)[0] if retuned else \
            analyse(H_first, names, free, scale_direction=scale_dir)
    status = "converged"
    if _still_improving(res) or not final["positive_definite"]:
        status = "not-converged"
    elif final["collinear"] or (not hold_auto and final["no_information"]):
        status = "unidentifiable"
    report.update(status=status, held=held, analysis=final, rule={
        "no_information": f"H_ii <= {INFO_REL_FLOOR:g} * max_j H_jj",
        "collinear": f"|rho| > {RHO_COLLINEAR} (from H^-1), or a condition number of the unit-diagonal "
                     f"information > {COND_MAX:g}",
        "space": "theta = log of each tuned value", "loss": loss,
        "common_scale": "set by the covariance calibration" if scale_dir else "fitted by the loss"},
        still_improving=_still_improving(res), retuned=retuned)
    return res, report
