"""Covariance tuning: gradient descent through the EKF vs the alternatives, same
data, same run.

Methods, each scored on the same held-out validation episodes:

* ``defaults``  — robot_localization's default Q and ``default_params``' sensor noise;
* ``oracle``    — the simulator's true Q and R (model-matched data only);
* ``random``    — random search, log-uniform within ×e^±5 of the defaults, best
                  training innovation NLL;
* ``bo-nees`` / ``bo-nis`` — Bayesian optimisation of Chen et al.'s consistency cost
                  J = |log(ANEES/n)| (truth) or |log(ANIS/m)| on the training set,
                  optuna's TPE sampler (its GP sampler needs PyTorch, not installed),
                  same box;
* ``bo-nll``    — the same optimiser on our objective (the innovation NLL), for the
                  "reaches the BO's best validation loss" comparison;
* ``grad-nll``  — ours: L-BFGS on the innovation NLL (no truth);
* ``grad-nll-adam`` — ours: Adam on the innovation NLL, minibatches of ``--fast-batch``
                  episodes, peak lr ``--fast-lr`` (cosine), validated every step;
* ``grad-mse``  — ours: Adam on the velocity MSE (truth), bouncing data only.

Datasets: (A) model-matched episodes of robot_localization's own model
(``simulate_model``; oracle exact), (B) the "billiard" episodes with collisions,
flying and rolling (``simulate_bouncing``, truth collision events, parallel
update).  ``--scale`` times tuning on 1024 episodes × 1000 steps instead.

The "reaches the BO's best" figures: the first evaluation at which the gradient run's
validation NLL is at or below bo-nll's, as wall time since ``tune`` started
(``wall_s_to_reach``: its validation evaluations charged to it) and as the same less the
evaluations' time (``optimiser_s_to_reach``: the BO's clock holds no validation either),
each over the median of ``--bo-repeats`` runs of the BO (same seed, same trials);
compiled runs repeated ``--grad-repeats`` times, the median reported.

    python benchmarks/bench_tune.py [--episodes 32] [--steps 400] [--trials 60] [--only A|B]
    python benchmarks/bench_tune.py --scale
    python benchmarks/bench_tune.py --flight bb.h5 [--flight-baseline /path/to/other/venv/bin/cio]

``--flight``: ``cio tune LOG --window 10 --out tuned.yaml`` as a new user runs it, in a
fresh process, cold (an empty compilation cache) and then warm (the same cache, the
same command), ``--flight-repeats`` times each: wall time from the command line to the
written YAML, the process's CPU time (user + system: on a shared machine the figure that
load moves least), the time to the first optimiser step's end (the plain progress line of
step 1, every 0.5 s), the tuned loss, the status and the held entries;
``--flight-baseline`` runs another install's ``cio`` (e.g. the previous release) the same
way in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cio_jax.ekf import EkfConfig, default_params, simulate_bouncing, simulate_model  # noqa: E402
from cio_jax.io import read_log  # noqa: E402
from cio_jax.pipeline import evaluation_config, events_from_truth  # noqa: E402
from cio_jax.tuning import (  # noqa: E402
    TuneSpace, TuneData, TuneSettings, apply_theta, data_from_log, data_from_simulation, eval_runner, init_theta,
    loss_from_terms, make_optimizer, metrics_from_terms, pad_time, split_episodes, truth_states, tune,
)


def _tune(cfg, data, *, base=None, optimizer="adam", lr=0.05, batch=32, steps=200, **kw):
    """``tune`` with the optimiser named (Adam on minibatches, L-BFGS on the whole training set)."""
    s = TuneSettings(steps=steps, batch=None if optimizer == "lbfgs" else batch,
                     optimizer=make_optimizer(optimizer, lr, steps), **kw)
    return tune(cfg, data, s, base=base)

Q_TRUE = np.array([0.01] * 3 + [0.01] * 3 + [0.05] * 3 + [0.01] * 3 + [1.0] * 3)
GYRO_STD, ACCEL_STD, ATT_STD = 0.02, 0.05, 0.02
BOX = 5.0


def dataset_a(E, T, seed=0):
    P0 = np.eye(15) * 1e-4
    d = simulate_model(jax.random.PRNGKey(seed), T, E, Q=np.diag(Q_TRUE), x0=np.zeros(15), P0=P0,
                       gyro_std=GYRO_STD, accel_std=ACCEL_STD, attitude_std=ATT_STD)
    cfg = EkfConfig(contact="none", use_attitude=True, gravity_coupling=True)
    spec = TuneSpace(("Q", "R_gyro", "R_accel", "R_attitude"))
    oracle = default_params()._replace(Q=jnp.diag(jnp.asarray(Q_TRUE)), R_gyro=jnp.eye(3) * GYRO_STD**2,
                                       R_accel=jnp.eye(3) * ACCEL_STD**2, R_attitude=jnp.eye(3) * ATT_STD**2)
    return data_from_simulation(d, P0=P0), cfg, spec, oracle


def dataset_b(E, T, seed=1):
    parts = []
    for i, mode in enumerate(("flying", "rolling")):
        parts.append(simulate_bouncing(jax.random.PRNGKey(seed + i), T, E // 2, mode=mode, gyro_std=GYRO_STD,
                                       accel_std=ACCEL_STD, attitude_std=ATT_STD))
    d = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in ("time", "gyro", "accel", "attitude", "state",
                                                                         "in_collision", "normal")}
    c, n = events_from_truth(d["in_collision"], d["normal"], "after")
    data = data_from_simulation(d, P0=np.diag([1e-6] * 6 + [1e-4] * 6 + [1e-2] * 3), collision=c, normal=n)
    # like a real log: no acceleration truth (the impacts make it a spike train)
    data = data._replace(truth=data.truth.at[..., 12:].set(jnp.nan))
    cfg = EkfConfig(contact="parallel", use_attitude=True)
    spec = TuneSpace(("Q", "R_gyro", "R_accel", "R_attitude", "R_contact"))
    return data, cfg, spec, None


def flat(theta):
    keys = sorted(theta)
    return keys, np.concatenate([np.ravel(np.asarray(theta[k])) for k in keys])


def unflat(keys, shapes, v):
    out, i = {}, 0
    for k in keys:
        n = int(np.prod(shapes[k]))
        out[k] = jnp.asarray(v[i:i + n].reshape(shapes[k]))
        i += n
    return out


def run_dataset(name, data, cfg, spec, oracle, args):
    base = default_params()
    data = pad_time(data, args.segment)
    tr, va = split_episodes(data.n_episodes, 0.25, 0)
    train, valid = data.take(tr), data.take(va)
    tidx = truth_states(data)
    runner = eval_runner(cfg, tidx)
    th0 = init_theta(spec, base)
    keys, v0 = flat(th0)
    shapes = {k: np.shape(th0[k]) for k in keys}
    n_t = len(tidx)

    def terms(params, d):
        return runner(params, d, None)

    def score(params, d, loss):
        return float(loss_from_terms(loss, terms(params, d), n_t))

    def report(params, **extra):
        m = metrics_from_terms(terms(params, valid), n_t)
        return {"nll_validation": m["nll"], "vel_rmse_validation": m.get("vel_rmse"), "anees_validation": m.get("anees"),
                "anees_bounds": m.get("anees_bounds"), "nis_per_dof_validation": m["nis_per_dof"],
                "n_bad_steps": m["n_bad_steps"], **extra}

    def _objective(trial, loss):
        v = np.array([trial.suggest_float(f"t{i}", v0[i] - 5.0, v0[i] + 5.0) for i in range(len(v0))])
        p, _ = apply_theta(spec, unflat(keys, shapes, v), base)
        val = score(p, train, loss)
        return val if np.isfinite(val) else 1e30

    rows = {}
    terms(base, train)  # compile the forward pass once, outside every method's clock
    terms(base, valid)
    rows["defaults"] = report(base, wall_s=0.0, filter_episode_evals=0)
    if oracle is not None:
        rows["oracle"] = report(oracle, wall_s=0.0, filter_episode_evals=0)
    print(name, "defaults", rows["defaults"], flush=True)

    def search(method, loss, sampler, repeats=1):
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        walls = []
        # the last run is the one reported; the others, same seed and so the same trials,
        # only time it again (the machine is noisy)
        for s in [type(sampler)(seed=0) for _ in range(repeats - 1)] + [sampler]:
            t0 = time.perf_counter()
            study = optuna.create_study(sampler=s)
            study.enqueue_trial({f"t{i}": float(v0[i]) for i in range(len(v0))})   # start from the defaults
            study.optimize(lambda trial: _objective(trial, loss), n_trials=args.trials)
            walls.append(time.perf_counter() - t0)
        wall = float(np.median(walls))
        best = np.array([study.best_params[f"t{i}"] for i in range(len(v0))])
        p, _ = apply_theta(spec, unflat(keys, shapes, best), base)
        r = report(p, wall_s=wall, wall_s_repeats=walls, filter_episode_evals=args.trials * len(tr), objective=loss,
                   best_train_objective=study.best_value)
        print(name, method, r, flush=True)
        return r, p

    import optuna

    rows["random"], _ = search("random", "nll", optuna.samplers.RandomSampler(seed=0))
    bo_name = "bo-nees" if n_t else "bo-nis"
    rows[bo_name], _ = search(bo_name, "nees" if n_t else "nis", optuna.samplers.TPESampler(seed=0))
    rows["bo-nll"], bo_nll_params = search("bo-nll", "nll", optuna.samplers.TPESampler(seed=0), args.bo_repeats)

    def grad(method, loss, optimizer, steps, batch, lr, warm, eval_every=5, eval_train_max=256):
        res = _tune(cfg, data, loss=loss, spec=spec, base=base, steps=steps, optimizer=optimizer, batch=batch, lr=lr,
                   validation=0.25, seed=0, eval_every=eval_every, patience=4, segment=args.segment,
                   eval_train_max=eval_train_max)
        assert list(res.validation_idx) == list(va)
        r = report(res.params, wall_s=res.wall_s, filter_episode_evals=res.n_filter_evals, objective=loss,
                   optimizer=optimizer, batch=batch, lr=lr, eval_every=eval_every,
                   steps=res.n_steps_run, best_step=res.best_step, warm_compile_cache=warm)
        if loss == "nll":
            # when the run's iterate first had a validation NLL at least as good as bo-nll's best:
            # wall time since tune() started (its evaluations charged to it), and the same less
            # the time spent in those evaluations (the BO is not charged for validating its
            # trials either; its best is validated once, after its clock)
            h, target, bo_wall = res.history, rows["bo-nll"]["nll_validation"], rows["bo-nll"]["wall_s"]
            hit = [(w, w - c, k) for w, c, lv, k in zip(h["eval_wall_s"], h["eval_cost_s"], h["eval_validation"],
                                                        h["eval_step"]) if lv <= target]
            w, w_opt, k = hit[0] if hit else (None, None, None)
            r.update(wall_s_to_reach_bo_nll_best=w, optimiser_s_to_reach_bo_nll_best=w_opt, step_reached=k,
                     ratio_to_reach_over_bo_nll_wall=(w / bo_wall) if hit else None,
                     ratio_optimiser_to_reach_over_bo_nll_wall=(w_opt / bo_wall) if hit else None)
        print(name, method, r, flush=True)
        return r

    def repeated(method, *a, **kw):
        """The compiled runs, repeated (the machine is noisy): the row of the median time to reach."""
        runs = [grad(method, *a, True, **kw) for _ in range(args.grad_repeats)]
        key = "optimiser_s_to_reach_bo_nll_best"
        ok = sorted((r for r in runs if r.get(key) is not None), key=lambda r: r[key])
        row = dict(ok[len(ok) // 2] if ok else runs[0])
        row["repeats_" + key] = [r.get(key) for r in runs]
        row["repeats_wall_s_to_reach_bo_nll_best"] = [r.get("wall_s_to_reach_bo_nll_best") for r in runs]
        return row

    rows["grad-nll"] = grad("grad-nll", "nll", "lbfgs", args.lbfgs_steps, 0 + len(tr), 1.0, False)
    # rerun with the compilation cached (what a second `cio tune` in one process costs)
    rows["grad-nll (compiled)"] = repeated("grad-nll", "nll", "lbfgs", args.lbfgs_steps, len(tr), 1.0)
    # Adam on minibatches of --fast-batch episodes: its first steps are sign steps of size lr
    # in every log-variance, each a fraction of a BO trial's filtering; evaluated every step
    # so that the time it first reaches the BO's best is read to the step
    fast = ("nll", "adam", args.adam_steps, args.fast_batch, args.fast_lr)
    rows["grad-nll-adam"] = grad("grad-nll-adam", *fast, False, eval_every=1, eval_train_max=4)
    rows["grad-nll-adam (compiled)"] = repeated("grad-nll-adam", *fast, eval_every=1, eval_train_max=4)
    if name == "B":
        rows["grad-mse"] = grad("grad-mse", "mse", "adam", args.adam_steps, 8, 0.1, False)
    return {"dataset": name, "n_train": len(tr), "n_validation": len(va), "n_steps": int(data.inputs.dt.shape[1]),
            "truth_states": list(tidx), "tuned": list(spec.tune), "trials": args.trials, "rows": rows}


def scale(args):
    """1024 episodes × 1000 steps: Adam, batch 32, early stopping."""
    E, T = 1024, 1000
    t0 = time.perf_counter()
    data, cfg, spec, _ = dataset_a(E, T, seed=5)
    jax.block_until_ready(data.truth)
    t_sim = time.perf_counter() - t0
    res = _tune(cfg, data, loss="nll", spec=spec, steps=args.adam_steps, batch=32, lr=0.1, validation=0.1,
               eval_every=10, patience=3, segment=args.segment)
    h = res.history
    out = {"n_episodes": E, "n_steps": T, "simulate_s": t_sim, "tune_wall_s": res.wall_s, "steps_run": res.n_steps_run,
           "best_step": res.best_step, "validation_nll": h["eval_validation"], "eval_wall_s": h["eval_wall_s"],
           "filter_episode_evals": res.n_filter_evals}
    print(json.dumps(out, indent=1))
    return out


# --------------------------------------------------------------------------- default scenarios

SCEN_SPEC = TuneSpace(("Q", "R_gyro", "R_accel", "R_attitude", "var_normal"))
SCEN_LOSSES = ("nll", "truth-nll", "mse", "nees")


def _concat(datas):
    T = max(int(d.inputs.dt.shape[1]) for d in datas)
    datas = [pad_time(d, T) if int(d.inputs.dt.shape[1]) != T else d for d in datas]
    return TuneData(*jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=0), *(tuple(d) for d in datas)))


def dataset_scenarios(paths, events, motion, segment):
    """Logs from ``cio simulate`` (flying ``wall``, ``rolling-wall``) as ``cio
    evaluate`` runs them: ``evaluation_config`` (rigid-body or ros kinematics,
    1-D normal collision update, AHRS attitude, rolling ground constraint),
    collision events from ``events`` (the detector by default), truth initial
    state.  Returns (data, config, per-log episode ranges)."""
    datas, groups, cfg, i0 = [], [], None, 0
    for p in paths:
        log = read_log(p)
        c = evaluation_config(log, motion=motion)
        if cfg is not None and c != cfg:
            raise SystemExit(f"{p}: needs another EkfConfig ({c}) than the first log ({cfg})")
        cfg = c
        d = pad_time(data_from_log(log, events=events, ground=c.ground), segment)
        datas.append(d)
        groups.append(np.arange(i0, i0 + d.n_episodes))
        i0 += d.n_episodes
    return _concat(datas), cfg, groups


def run_scenarios(args):
    """Held-out test episodes (a seeded quarter of each log) never seen by any
    tuning; the rest split 80/20 into training and validation (early stopping).
    Each loss tuned by Adam (batch, steps, lr below), scored on the test
    episodes.  Oracle: the velocity-MSE-optimal filter *on the test episodes
    themselves* (L-BFGS on the test set's velocity MSE, from the best of the
    tuned filters) — a lower bound on the velocity RMSE any tuning can reach
    with this filter and these parameters; the simulator's own noise is no
    oracle here (the motion is not the filter's random walk)."""
    data, cfg, groups = dataset_scenarios(args.logs, args.events, args.motion, args.segment)
    rng = np.random.default_rng(100)
    test = np.sort(np.concatenate([rng.permutation(g)[: max(1, len(g) // 4)] for g in groups]))
    trval = np.setdiff1d(np.arange(data.n_episodes), test)
    held, pool = data.take(test), data.take(trval)
    tidx = truth_states(data)
    n_t = len(tidx)
    runner = eval_runner(cfg, tidx)
    base = default_params()

    def report(params, **extra):
        m = metrics_from_terms(runner(params, held, None), n_t)
        return {"vel_rmse_test": m.get("vel_rmse"), "anees_test": m.get("anees"), "anees_bounds": m.get("anees_bounds"),
                "anees_inside": m.get("anees_inside"), "nll_test": m["nll"], "nis_per_dof_test": m["nis_per_dof"],
                "truth_nll_test": m.get("truth_nll"), "n_bad_steps": m["n_bad_steps"], **extra}

    rows = {"defaults": report(base)}
    print("scenarios", cfg, "test", len(test), "train+validation", len(trval), flush=True)
    print("defaults", rows["defaults"], flush=True)
    best_mse = (np.inf, None)

    def record(label, res, t0):
        nonlocal best_mse
        r = report(res.params, wall_s=time.perf_counter() - t0, steps=res.n_steps_run, best_step=res.best_step,
                   covariance_scale=res.covariance_scale,
                   loss_validation=res.history["eval_validation"][res.history["eval_step"].index(res.best_step)])
        rows[label] = r
        print(label, r, flush=True)
        if r["vel_rmse_test"] is not None and r["vel_rmse_test"] < best_mse[0]:
            best_mse = (r["vel_rmse_test"], res.params)

    for loss in args.losses:
        t0 = time.perf_counter()
        res = _tune(cfg, pool, loss=loss, spec=SCEN_SPEC, base=base, steps=args.adam_steps, batch=args.batch,
                   lr=args.lr, validation=0.2, seed=0, eval_every=10, patience=3, segment=args.segment)
        record(f"tuned ({loss})", res, t0)
        if args.polish_steps:
            # then L-BFGS on the whole training split from the Adam result, same loss, same
            # split, the best step by validation kept (no test episode seen); `tune(polish=)`
            # does the same but with the Adam run's tol (1e-5 by default) for this stage
            t0 = time.perf_counter()
            res = _tune(cfg, pool, loss=loss, spec=SCEN_SPEC, base=res.params, steps=args.polish_steps,
                       optimizer="lbfgs", validation=0.2, seed=0, eval_every=2, patience=3, tol=1e-6,
                       segment=args.segment)
            record(f"tuned ({loss}) + L-BFGS", res, t0)
    if args.oracle_steps:
        t0 = time.perf_counter()
        start = best_mse[1] if best_mse[1] is not None else base
        res = _tune(cfg, held, loss="mse", spec=SCEN_SPEC, base=start, steps=args.oracle_steps, optimizer="lbfgs",
                   validation=0.0, seed=0, eval_every=5, patience=3, tol=1e-6, segment=args.segment)
        rows["oracle (mse on the test set)"] = report(res.params, wall_s=time.perf_counter() - t0,
                                                      steps=res.n_steps_run)
        print("oracle", rows["oracle (mse on the test set)"], flush=True)
    ref = rows.get("oracle (mse on the test set)")
    for k, r in rows.items():
        if r["vel_rmse_test"] is None:
            continue
        r["vs_defaults"] = r["vel_rmse_test"] / rows["defaults"]["vel_rmse_test"] - 1
        if ref:
            r["vs_oracle"] = r["vel_rmse_test"] / ref["vel_rmse_test"] - 1
    return {"dataset": "scenarios", "logs": list(args.logs), "events": args.events, "config": dataclasses.asdict(cfg),
            "n_test": len(test), "n_train_validation": len(trval), "n_steps": int(data.inputs.dt.shape[1]),
            "truth_states": list(tidx), "tuned": list(SCEN_SPEC.tune), "rows": rows}


def _cio_run(cio, log, workdir, cache, window):
    """One ``cio tune`` process: (wall s, s to the end of step 1, summary JSON)."""
    import os
    import re
    import subprocess

    import resource

    out = os.path.join(workdir, "tuned.yaml")
    env = {**os.environ, "CIO_JAX_CACHE": cache, "CIO_PROGRESS_INTERVAL": "0.5"}
    cpu0 = sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2])
    t0 = time.perf_counter()
    p = subprocess.Popen([cio, "tune", log, "--window", str(window), "--out", out], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    first = None
    for line in p.stderr:
        m = re.search(r"(\d+)/\d+ step", line)
        if first is None and m and int(m.group(1)) >= 1:
            first = time.perf_counter() - t0
    p.wait()
    wall = time.perf_counter() - t0
    cpu = sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2]) - cpu0   # user + system of the process
    if p.returncode != 0:
        raise RuntimeError(f"{cio} tune failed ({p.returncode}): {p.stdout.read()[-2000:]}")
    with open(os.path.splitext(out)[0] + ".json") as f:
        prov = json.load(f)
    ident = prov.get("identifiability", {})
    return wall, first, {"cpu_s": cpu, "loss_validation": prov.get("loss_validation"),
                         "loss_train": prov.get("loss_train"), "status": ident.get("status"),
                         "held": sorted(ident.get("held", {})), "load": os.getloadavg()[0]}


def flight(args):
    """Cold and warm ``cio tune --window 10 --out`` on one real flight, ours and the baseline."""
    import os
    import shutil
    import tempfile

    cios = {"ours": os.path.join(os.path.dirname(sys.executable), "cio")}
    if args.flight_baseline:
        cios["baseline"] = args.flight_baseline
    out = {"log": args.flight, "window": 10, "repeats": args.flight_repeats, "load_before": os.getloadavg()}
    for name, cio in cios.items():
        rows = {"cold": [], "warm": []}
        for _ in range(args.flight_repeats):
            work = tempfile.mkdtemp(prefix="bench-flight-")
            cache = os.path.join(work, "cache")
            for kind in ("cold", "warm"):
                wall, first, loss = _cio_run(cio, args.flight, work, cache, 10)
                rows[kind].append({"wall_s": wall, "first_step_s": first, **loss})
                print(name, kind, rows[kind][-1], flush=True)
            shutil.rmtree(work, ignore_errors=True)
        out[name] = {k: {"wall_s_median": float(np.median([r["wall_s"] for r in v])),
                         "cpu_s_median": float(np.median([r["cpu_s"] for r in v])),
                         "first_step_s_median": float(np.median([r["first_step_s"] for r in v])),
                         "runs": v} for k, v in rows.items()}
    out["load_after"] = os.getloadavg()
    print(json.dumps({k: v for k, v in out.items()}, indent=1, default=float))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--lbfgs-steps", type=int, default=25)
    ap.add_argument("--adam-steps", type=int, default=60)
    ap.add_argument("--segment", type=int, default=100)
    ap.add_argument("--only", choices=("A", "B"), default=None)
    ap.add_argument("--scale", action="store_true")
    ap.add_argument("--out", default=None, help="write the results as JSON")
    ap.add_argument("--logs", nargs="+", default=None, metavar="LOG.h5",
                    help="default-scenario logs (cio simulate --scenario wall / rolling-wall): tune each loss, "
                         "score on held-out episodes against the defaults and the oracle")
    ap.add_argument("--events", default="detector", choices=("auto", "truth", "detector"))
    ap.add_argument("--motion", default="rigid", choices=("rigid", "ros"))
    ap.add_argument("--losses", default=",".join(SCEN_LOSSES), type=lambda s: tuple(s.split(",")))
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--oracle-steps", type=int, default=30)
    ap.add_argument("--polish-steps", type=int, default=0,
                    help="--logs: after each Adam run, this many L-BFGS steps on the whole training split")
    ap.add_argument("--bo-repeats", type=int, default=3, help="repeats of bo-nll's run (same trials; median wall)")
    ap.add_argument("--grad-repeats", type=int, default=3, help="repeats of each compiled gradient run")
    ap.add_argument("--fast-batch", type=int, default=1, help="grad-nll-adam's minibatch (episodes)")
    ap.add_argument("--fast-lr", type=float, default=1.5, help="grad-nll-adam's peak learning rate")
    ap.add_argument("--flight", default=None, metavar="LOG.h5",
                    help="a real flight (cio import): cold and warm cio tune --window 10 --out, as a user runs it")
    ap.add_argument("--flight-baseline", default=None, metavar="CIO", help="another install's cio, same runs")
    ap.add_argument("--flight-repeats", type=int, default=1)
    args = ap.parse_args(argv)
    if args.flight:
        out = flight(args)
    elif args.logs:
        out = run_scenarios(args)
    elif args.scale:
        out = scale(args)
    else:
        out = []
        if args.only in (None, "A"):
            out.append(run_dataset("A", *dataset_a(args.episodes, args.steps), args))
        if args.only in (None, "B"):
            out.append(run_dataset("B", *dataset_b(args.episodes, args.steps), args))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
