"""Monte-Carlo sweeps (``cio sweep``, docs/sweeps.md).

    parameters.py what a sweep can vary and measure (PARAMETERS, METRICS)
    spec.py       the TOML spec: scenario, axes over any stage's parameters, designs
    plan.py       points, simulation groups, work units (points × seed chunks)
    units.py      one work unit: simulate once, evaluate every point of its group
    velocity.py   the velocity metrics (CIO and IMU-only filters on the unit's readings)
    results.py    merged sums → metrics with standard errors → results.csv / .json
    engine.py     the driver: ``run_sweep``
    store.py      atomic unit files and a manifest (``--resume``)
    executors.py  in process, local worker processes, Dask distributed
    plots.py      heatmaps, Pareto fronts, threshold (ROC-style) curves
    *.toml        the studies, as specs
    paper_experiments.py, encoder_resolution.py   the paper studies (benchmarks/ runs them)

Public API::

    load_spec(path) -> SweepSpec;  spec_from_dict(d) -> SweepSpec
    run_sweep(spec, out, *, resume=False, workers=1, scheduler=None, episodes_dir=None,
              progress=None) -> summary dict (rows, paths, timing)
    plot_sweep(spec, rows, out_dir) -> list of PNG paths
"""

from cio_jax.sweeps.engine import run_sweep
from cio_jax.sweeps.executors import ExecutorError
from cio_jax.sweeps.parameters import METRICS, PARAMETERS, SpecError
from cio_jax.sweeps.plots import plot_sweep
from cio_jax.sweeps.spec import SweepSpec, load_spec, spec_from_dict
from cio_jax.sweeps.store import StoreError

__all__ = ["METRICS", "PARAMETERS", "ExecutorError", "SpecError", "StoreError", "SweepSpec", "load_spec",
           "plot_sweep", "run_sweep", "spec_from_dict"]
