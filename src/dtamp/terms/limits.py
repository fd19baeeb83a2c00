"""Box and capacity constraints: joint limits, grasp offsets, weights, capacity."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dtamp._transcription import CONSTRAINT_POINTS, ResidualFamily, TranscriptionContext, register_term
from dtamp.terms._common import finite_limits, spline_point
from dtamp.terms.grasp import delta_bounds

_FAR = 1e6  # stands in for an unbounded (continuous) joint's limit


@register_term("limits")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Joint limits, delta bounds, 0 <= w <= 1 and sum_j w_ij <= 1."""
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    families = []
    for group in ctx.groups:
        dof = group.dof

        def joint_limits(local, p, dof=dof):
            q, _, _ = spline_point(local, dof, p["s"], h)
            return jnp.concatenate([q - p["lower"], p["upper"] - q])

        indices, subjects, times = [], [], []
        for i in group.robots:
            for k in range(scene.segments):
                for s in CONSTRAINT_POINTS:
                    indices.append(layout.robot_segment(i, k))
                    subjects.append(scene.robots[i].name)
                    times.append(ctx.segment_times(k, s))
        count = len(indices)
        families.append(
            ResidualFamily(
                name="joint_limits",
                kind="inequality",
                residual=joint_limits,
                indices=np.array(indices),
                params={
                    "s": np.tile(CONSTRAINT_POINTS, count // len(CONSTRAINT_POINTS)),
                    "lower": np.broadcast_to(finite_limits(group.model.lower, -_FAR), (count, dof)),
                    "upper": np.broadcast_to(finite_limits(group.model.upper, _FAR), (count, dof)),
                },
                subjects=tuple(subjects),
                times=np.array(times),
            )
        )

    robots, objects = len(scene.robots), len(scene.objects)
    pairs = [(i, j) for i in range(robots) for j in range(objects)]
    bounds = np.array([delta_bounds(scene.objects[j]) for _, j in pairs])
    families.append(
        ResidualFamily(
            name="delta_bounds",
            kind="inequality",
            residual=lambda local, p: jnp.concatenate([local - p["lower"], p["upper"] - local]),
            indices=np.array([[layout.delta[i, j]] for i, j in pairs]),
            params={"lower": bounds[:, :1], "upper": bounds[:, 1:]},
            subjects=tuple(ctx.pair_names[i][j] for i, j in pairs),
        )
    )
    families.append(
        ResidualFamily(
            name="weight_bounds",
            kind="inequality",
            residual=lambda local, p: jnp.concatenate([local, 1.0 - local]),
            # One instance per segment: an instance spanning all segments
            # would make J^T J's pattern couple every segment's weights and
            # ruin the band of the time ordering.
            indices=np.array([[layout.weight[i, j, k]] for i, j in pairs for k in range(scene.segments)]),
            params={"unused": np.zeros(len(pairs) * scene.segments)},
            subjects=tuple(ctx.pair_names[i][j] for i, j in pairs for _ in range(scene.segments)),
            times=np.array([ctx.segment_times(k, 0.0) for _ in pairs for k in range(scene.segments)]),
        )
    )
    # A hand holds one object or one drawer handle at full weight; a drawer
    # (the last robots) may hold several objects.
    actuators = layout.actuators
    families.append(
        ResidualFamily(
            name="capacity",
            kind="inequality",
            residual=lambda local, p: 1.0 - jnp.sum(local, keepdims=True),
            indices=np.array(
                [
                    np.concatenate([layout.weight[i, :, k], layout.handle_weight[i, :, k]])
                    for i in range(actuators)
                    for k in range(scene.segments)
                ]
            ),
            params={"unused": np.zeros(actuators * scene.segments)},
            subjects=tuple(scene.robots[i].name for i in range(actuators) for _ in range(scene.segments)),
            times=np.array([ctx.segment_times(k, 0.0) for _ in range(actuators) for k in range(scene.segments)]),
        )
    )
    return families
