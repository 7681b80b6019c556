"""The rotor-drag flags, shared by ``cio detect`` and ``cio evaluate`` (docs/cli.md).

    add_drag(p, choices, what)  --drag MODE (dest "drag", default "auto")
    add_drag_mu(p)              --drag-mu MU, --drag-mu-scale X (dest "drag_mu", "drag_mu_scale")

The library checks the values (``DetectOptions.drag``, ``EvaluateOptions.drag*``);
its errors name the fields, which ``cli/_fields.py`` prints as these flags.
"""

from __future__ import annotations

from cio_jax.cli._numbers import finite_float


def add_drag(p, choices: tuple[str, ...], what: str) -> None:
    """``--drag MODE``: one of ``choices`` (default "auto"); ``what`` says what it does."""
    p.add_argument("--drag", choices=choices, default="auto", help=what + " (default: %(default)s)")


def add_drag_mu(p) -> None:
    """``--drag-mu MU`` (default: the vehicle's μ) and ``--drag-mu-scale X`` (default 1)."""
    p.add_argument("--drag-mu", type=finite_float, default=None, metavar="MU",
                   help="INS only: rotor-drag μ [1/s] at every free-flight sample (a fit: cio sysid drag; "
                        "default %(default)s: the vehicle's [drag] model)")
    p.add_argument("--drag-mu-scale", type=finite_float, default=1.0, metavar="X",
                   help="INS only: multiply the drag model's μ by X > 0 (a study of a wrong μ; default: %(default)s)")
