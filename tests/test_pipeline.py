"""The pipeline layer: typed results, one JSON encoder, layering of the stage packages."""

import ast
import json
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax import jsonio, pipeline
from cio_jax.detection import score
from cio_jax.model import default
from cio_jax.observers import synthetic as syn

VP = default().params()
DT = 0.01


class _P(NamedTuple):
    a: float
    b: np.ndarray


def test_to_json_undefined_values_are_null():
    s = jsonio.to_json({"x": math.nan, "y": [np.float32(1.5), np.inf], "p": _P(-math.inf, np.arange(2)),
                          "z": np.int64(3), "ok": np.bool_(True)})
    assert "NaN" not in s and "Infinity" not in s
    assert json.loads(s) == {"x": None, "y": [1.5, None], "p": {"a": None, "b": [0, 1]}, "z": 3, "ok": True}


def test_detect_result_matches_the_stages():
    pts = jnp.stack([syn.rim_point(VP, 0, 0.0), syn.rim_point(VP, 1, 0.0)])
    F = jnp.zeros((2, 2, 3)).at[:, 0, 0].set(-jnp.array([6.0, 9.0]))
    con = syn.make_contacts(jnp.array([0.5, 1.5]), 0.2, F, jnp.broadcast_to(pts, (2, 2, 3)), ramp=0.03)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    inp, tr = jax.jit(jax.vmap(lambda k: syn.simulate_flying(VP, con, 250, key=k, substeps=4)))(keys)
    inp = inp._replace(counts_per_rev=inp.counts_per_rev[0])
    truth = {"in_collision": np.asarray(tr.in_collision), "contact_force": np.asarray(tr.force),
             "normal": np.asarray(tr.normal)}
    st = pipeline.estimator_params(VP, DT, threshold_on=2.0)
    run = jax.jit(pipeline.run_estimators, static_argnames="config")
    res = pipeline.detect(inp, VP, st, dt=DT, truth=truth, runner=run)
    ref = score(run(inp, VP, st), truth, DT, bandwidth=float(np.asarray(st.observer.k_force)))
    assert res.scores == ref
    assert len(res.events) == ref["n_detected"] > 0
    d = json.loads(res.to_json())
    assert d["recall"] == ref["recall"] and d["n_events"] == len(res.events) and "out" not in d and "outputs" not in d
    assert d["settings"]["threshold_N"] == 2.0


def test_stage_packages_import_only_upstream_public_apis():
    """No stage package imports the pipeline or a sibling's private module."""
    root = Path(__file__).resolve().parents[1] / "cio_jax"
    stages = ("model", "io", "sim", "sensors", "observers", "detection", "contact", "ekf", "quantization",
              "metrics")
    bad = []
    for pkg in stages:
        for f in (root / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cio_jax."):
                    parts = node.module.split(".")
                    if parts[1] in ("pipeline", "cli") or parts[1] == "sweeps":
                        bad.append(f"{f.relative_to(root)}: {node.module}")
    assert not bad, bad
    for f in (root / "pipeline").glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cio_jax."):
                parts = node.module.split(".")
                assert not (len(parts) > 2 and parts[1] != "pipeline" and parts[2].startswith("_")), \
                    f"{f.name}: imports private {node.module}"
