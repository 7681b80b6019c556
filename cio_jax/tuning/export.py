"""Export of a tune: the provenance JSON (the tuned filter and where it came from),
its loader for ``cio evaluate --params``, and the loss curves.  See docs/tuning.md."""

from __future__ import annotations

import dataclasses
import json
import os
from importlib import metadata

import jax.numpy as jnp
import numpy as np

from cio_jax.ekf import EkfParams, default_params
from cio_jax.files import save_figure
from cio_jax.tuning.data import TuneData, TuningError, data_hash

def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("cio_jax", "jax", "jaxlib", "optax", "numpy", "scipy", "allantools"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _arr(a):
    return np.asarray(a, float).tolist()


def params_to_dict(params: EkfParams) -> dict:
    """``params`` as JSON-able numbers (non-finite scalars as the strings "inf", "-inf", "nan").

    Args:
        params: the ``EkfParams``.

    Returns:
        field → number, nested list or None.
    """
    return {k: (None if v is None else _num(v) if np.ndim(v) == 0 else _arr(v)) for k, v in params._asdict().items()}


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))


def _unnum(v):
    return float(v)  # also "inf" / "-inf" / "nan" as written by _num


def provenance(result, *, data: TuneData | None = None, source: str | None = None,
               metrics: dict | None = None, data_sha256: str | None = None,
               format: str = "cio_jax.tuned/1") -> dict:
    """The tuned filter and where it came from (JSON-able; non-finite numbers as
    None, infinite gates and limits as the strings "inf").

    Args:
        result: the ``TuneResult``.
        data: the tuning data (its hash and shape), or None.
        source: where the data came from (a path), or None.
        metrics: metrics to record (e.g. tuned and default), or None.
        data_sha256: the data's hash when ``data`` is not given (a file's).
        format: the document's format string.

    Returns:
        The provenance document.
    """
    h = result.history
    return _clean({
        "format": format,
        "config": dataclasses.asdict(result.config),
        "params": params_to_dict(result.params),
        "P0": None if result.P0 is None else _arr(result.P0),
        "tuned": list(result.spec.tune),
        "q_form": result.spec.q_form, "r_form": result.spec.r_form,
        "loss": result.loss,
        "loss_train": h["eval_train"][h["eval_step"].index(result.best_step)],
        "loss_validation": h["eval_validation"][h["eval_step"].index(result.best_step)],
        "best_step": result.best_step, "steps_run": result.n_steps_run, "stopped_early": result.stopped_early,
        "covariance_scale": result.covariance_scale,
        "split": {"train": [int(i) for i in result.train_idx], "validation": [int(i) for i in result.validation_idx]},
        "truth_states": list(result.truth_idx),
        "data": {"source": source, "sha256": data_sha256 or (data_hash(data) if data is not None else None),
                 "n_episodes": None if data is None else data.n_episodes,
                 "n_steps": None if data is None else int(data.inputs.dt.shape[1])},
        "metrics": metrics or {},
        "history": {k: list(v) for k, v in h.items()},
        "wall_s": result.wall_s, "filter_episode_evals": result.n_filter_evals,
        "versions": _versions(),
    })


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def load_params(path, base: EkfParams | None = None, dtype=jnp.float64):
    """Read a tuned-parameters JSON (``cio tune``'s provenance file).

    Args:
        path: the JSON file.
        base: the parameters keys missing from the file keep (default ``default_params``).
        dtype: the arrays' dtype.

    Returns:
        ``(EkfParams, P0 or None, config dict)``.

    Raises:
        TuningError: a missing or unreadable file, or a bad entry (named).
    """
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise TuningError(f"no such file: {path}", field="params") from None
    except (OSError, json.JSONDecodeError) as e:
        raise TuningError(f"{path}: not a JSON file ({e})", field="params") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("params"), dict):
        raise TuningError(f"{path}: expected the JSON written by `cio tune` (key 'params')", field="params")
    base = base if base is not None else default_params(dtype)
    upd = {}
    for k, v in doc["params"].items():
        if k not in EkfParams._fields or v is None:
            continue
        ref = getattr(base, k)
        a = np.asarray(_unnum(v) if np.ndim(v) == 0 else v, float)
        if ref is not None and a.shape != np.shape(ref):
            raise TuningError(f"{path}: params.{k}: expected shape {np.shape(ref)}, got {a.shape}", field="params")
        upd[k] = jnp.asarray(a, dtype)
    for k in ("Q", "R_gyro", "R_accel", "R_attitude", "R_contact"):
        if k in upd and np.linalg.eigvalsh(0.5 * (np.asarray(upd[k]) + np.asarray(upd[k]).T)).min() <= 0:
            raise TuningError(f"{path}: params.{k}: expected a positive-definite matrix", field="params")
    P0 = None if doc.get("P0") is None else jnp.asarray(doc["P0"], dtype)
    return base._replace(**upd), P0, doc.get("config", {})


def plot_history(result, outdir, *, prefix: str = "") -> list[str]:
    """Training (minibatch and full-set) and validation loss curves → PNG.

    Args:
        result: a ``TuneResult``.
        outdir: the directory (created).
        prefix: the file name's prefix.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    h = result.history
    fig, ax = plt.subplots(figsize=(7, 4))
    if h["step"]:
        ax.plot(h["step"], h["loss_train"], color="0.7", lw=0.8, label="training minibatch")
    ax.plot(h["eval_step"], h["eval_train"], "C0o-", ms=3, label="training set")
    if np.isfinite(h["eval_validation"]).any():
        ax.plot(h["eval_step"], h["eval_validation"], "C3s-", ms=3, label="validation set")
    ax.axvline(result.best_step, color="k", lw=0.8, ls="--", label=f"best (step {result.best_step})")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"loss ({result.loss})")
    ax.set_title(f"cio tune: {', '.join(result.spec.tune)}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = os.path.join(outdir, f"{prefix}tune_curves.png")
    save_figure(fig, p, dpi=110)
    return [p]
