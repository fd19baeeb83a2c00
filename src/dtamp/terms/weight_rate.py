"""Weight-rate limits (experiment V-E): lower <= dw_ij/dt <= upper.

The association weights are constant on each segment, so their rate is the
jump between consecutive segments divided by the segment duration. Slow
switches give grippers time to close, and since an object moves only when
its weights sum to one (section IV-E), the object stays still while a pick,
a place or a handover is under way.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dtamp._transcription import ResidualFamily, TranscriptionContext, register_term


@register_term("weight_rate")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """One instance per robot-object pair and pair of neighbouring segments."""
    limits = ctx.scene.weight_rate
    if limits is None or ctx.scene.segments < 2:
        return []
    layout, h = ctx.layout, ctx.segment_duration
    robots, objects, segments = len(ctx.scene.robots), len(ctx.scene.objects), ctx.scene.segments
    pairs = [(i, j, k) for i in range(robots) for j in range(objects) for k in range(segments - 1)]

    def weight_rate(local, p):
        rate = (local[1] - local[0]) / h
        return jnp.stack([p["upper"] - rate, rate - p["lower"]])

    return [
        ResidualFamily(
            name="weight_rate",
            kind="inequality",
            residual=weight_rate,
            indices=np.array([[layout.weight[i, j, k], layout.weight[i, j, k + 1]] for i, j, k in pairs]),
            params={
                "upper": np.full(len(pairs), limits.upper),
                "lower": np.full(len(pairs), limits.lower),
            },
            subjects=tuple(ctx.pair_names[i][j] for i, j, _ in pairs),
            times=np.array([ctx.segment_times(k + 1, 0.0) for _, _, k in pairs]),
            key=f"h={h}",
        )
    ]
