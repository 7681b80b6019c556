"""Shared scoring helpers.

From ``_consistency``: rmse, rms_over_time, nees, chi2_bounds, fraction_inside,
average_nis.
From ``_plots``: plot_evaluation (figures of ``cio_jax.pipeline.evaluate_log``).
From ``_detect_plots``: plot_detection (figures of ``cio_jax.pipeline.detect_log``).
"""

from cio_jax.metrics._consistency import (  # noqa: F401
    average_nis, chi2_bounds, fraction_inside, nees, rms_over_time, rmse,
)
from cio_jax.metrics._plots import plot_evaluation  # noqa: F401
from cio_jax.metrics._detect_plots import plot_detection  # noqa: F401
