"""Monte-Carlo sweeps (``cio sweep``, docs/sweeps.md).

    spec.py       the TOML spec: scenario, axes over any stage's parameters, designs
    engine.py     points × seed chunks → work units → merged metrics with standard errors
    store.py      atomic unit files and a manifest (``--resume``)
    executors.py  in process, local worker processes, Dask distributed
    plots.py      heatmaps, Pareto fronts, threshold (ROC-style) curves
    *.toml        the studies, as specs

Public API::

    load_spec(path) -> SweepSpec;  spec_from_dict(d) -> SweepSpec
    run_sweep(spec, out, *, resume=False, workers=1, scheduler=None, episodes_dir=None,
              progress=None) -> summary dict (rows, paths, timing)
"""

from cio_jax.sweeps.engine import run_sweep
from cio_jax.sweeps.spec import METRICS, PARAMETERS, SpecError, SweepSpec, load_spec, spec_from_dict

__all__ = ["METRICS", "PARAMETERS", "SpecError", "SweepSpec", "load_spec", "run_sweep", "spec_from_dict"]
