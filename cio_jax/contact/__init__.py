"""Contact-point estimation on the wheel rims (9): a vmapped, fixed-iteration
Levenberg-Marquardt solver with per-element status flags (never NaN), and the
rolling-mode box experiment (paper section 4.2)."""

from cio_jax.contact._box import BoxResult, box_experiment, box_wrench
from cio_jax.contact._ground import GroundReaction, ground_reaction, remove_ground_reaction
from cio_jax.contact._solver import (
    BAD_INPUT,
    NO_FORCE,
    NOT_CONVERGED,
    OUTSIDE_RIM,
    ContactParams,
    ContactPoints,
    contact_params,
    rim_points,
    solve_contact_points,
    solve_contact_points_batch,
)

__all__ = [
    "BAD_INPUT", "BoxResult", "box_experiment", "box_wrench", "GroundReaction", "ground_reaction",
    "remove_ground_reaction", "NO_FORCE", "NOT_CONVERGED", "OUTSIDE_RIM", "ContactParams", "ContactPoints",
    "contact_params", "rim_points", "solve_contact_points", "solve_contact_points_batch",
]
