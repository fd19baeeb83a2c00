"""Grasp-orientation weights gamma_ijk (experiment V-D): sum_k gamma_ijk = 1, 0 <= gamma_ijk <= 1.

With ``grasp_orientations: K`` in the scene, the position constraint (3) of
robot i and object j holds for each orientation k, theta_ij + k 2 pi / K
about the object's long axis, in proportion gamma_ijk (terms/grasp.py); these
families keep the gammas a partition of one on every segment.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dtamp._transcription import ResidualFamily, TranscriptionContext, register_term


@register_term("grasp_orientation")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """One instance per robot, object and segment."""
    gamma = ctx.layout.orientation
    if gamma.size == 0:
        return []
    robots, objects, segments, _ = gamma.shape
    cells = [(i, j, k) for i in range(robots) for j in range(objects) for k in range(segments)]
    indices = np.array([gamma[i, j, k] for i, j, k in cells])
    common = {
        "indices": indices,
        "params": {"unused": np.zeros(len(cells))},
        "subjects": tuple(ctx.pair_names[i][j] for i, j, _ in cells),
        "times": np.array([ctx.segment_times(k, 0.0) for _, _, k in cells]),
    }
    return [
        ResidualFamily(
            name="orientation_sum", kind="equality", residual=lambda g, p: jnp.sum(g, keepdims=True) - 1.0, **common
        ),
        ResidualFamily(
            name="orientation_bounds", kind="inequality", residual=lambda g, p: jnp.concatenate([g, 1.0 - g]), **common
        ),
    ]
