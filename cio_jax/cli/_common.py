"""Helpers shared by the subcommands."""

from __future__ import annotations

import sys

import numpy as np


def enable_x64() -> None:
    """Entry points run the estimators in float64 (the library does not decide)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def to_jsonable(x):
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "__array__"):
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def print_json(obj) -> None:
    from cio_jax.pipeline.results import to_json  # the one encoder of every report

    sys.stdout.write(to_json(obj) + "\n")


def progress_bar(total: int, desc: str, enabled: bool):
    """A tqdm bar on stderr (disabled for --json or short runs); returns (update, close)."""
    if not enabled:
        return (lambda n: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, leave=False)
    return bar.update, bar.close
