"""The one CLI contract, in one namespace: option kinds, path checks, the shared flags,
the JSON printer, the progress bar and the bounds (docs/cli.md).

Every ``cio`` subcommand builds its options from these, so that a value is validated
once, the same way, before any work starts.  Each piece lives in a module of its own:

    _parser     CioArgumentParser (usage errors: one line, exit 2)
    _numbers    positive_float, nonneg_float, finite_float, probability, positive_upto
    _counts     seed, count
    _episodes   episodes -> EpisodeSelection
    _inputs     input_file, text_file, name_or_file, vehicle_file -> InputPath; check_utf8
    _outputs    output_file, check_output, plot_dir, plot_target -> OutputPath, PlotDir
    _paths      check_paths
    _adders     add_vehicle, add_json, add_quiet, add_force, add_plot, add_episodes, add_precision;
                apply_precision
    _printing   print_json, fmt_metric, note, write_text_atomic (to_jsonable: cio_jax.jsonio's)
    _progress   progress (a bar on a terminal, a plain line every 10 s otherwise)
    _limits     LIMITS, check_budget, check_disk, check_less, check_time_constant
"""

from __future__ import annotations

from cio_jax.cli._adders import (PRECISIONS, add_episodes, add_force, add_json, add_plot, add_precision, add_quiet,
                                 add_vehicle, apply_precision)
from cio_jax.cli._counts import count, seed
from cio_jax.cli._episodes import EpisodeSelection, episodes
from cio_jax.cli._inputs import InputPath, check_utf8, input_file, name_or_file, text_file, vehicle_file
from cio_jax.cli._limits import (LIMITS, TS_OVER_TAU, available_memory, check_budget, check_disk, check_less,
                                 check_time_constant)
from cio_jax.cli._numbers import finite_float, nonneg_float, positive_float, positive_upto, probability
from cio_jax.cli._outputs import (H5_SUFFIXES, PLOT_SUFFIXES, OutputPath, PlotDir, check_output, output_file,
                                  plot_dir, plot_target)
from cio_jax.cli._parser import CioArgumentParser
from cio_jax.cli._paths import check_paths
from cio_jax.cli._printing import fmt_metric, note, print_json, write_text_atomic
from cio_jax.cli._progress import PROGRESS_INTERVAL_S, progress
from cio_jax.jsonio import to_jsonable

__all__ = [
    "CioArgumentParser", "EpisodeSelection", "InputPath", "OutputPath", "PlotDir", "LIMITS",
    "positive_float", "positive_upto", "nonneg_float", "finite_float", "probability", "seed", "count", "episodes",
    "input_file", "text_file", "name_or_file", "vehicle_file", "output_file", "check_output", "plot_dir",
    "plot_target", "check_utf8", "check_paths", "add_vehicle", "add_json", "add_quiet", "add_force", "add_plot",
    "add_episodes", "to_jsonable", "print_json", "add_precision", "apply_precision", "PRECISIONS",
    "write_text_atomic", "H5_SUFFIXES", "PLOT_SUFFIXES", "fmt_metric", "check_less", "check_time_constant",
    "TS_OVER_TAU", "progress", "PROGRESS_INTERVAL_S", "note", "available_memory", "check_budget", "check_disk",
]
