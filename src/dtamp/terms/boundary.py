"""Boundary conditions: objects start and end at rest at their start and goal
poses; robots start at their rest configuration (``solver.fix_robot_start``)
and start and end with zero joint velocity."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dtamp._transcription import ResidualFamily, TranscriptionContext, register_term
from dtamp.terms._common import object_frame, pose_features


@register_term("boundary")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Start/goal poses of objects and start/end states of robots."""
    scene, layout = ctx.scene, ctx.layout
    last = scene.nodes - 1

    def object_boundary(local, p):
        features = pose_features(object_frame(local[:6]))
        return jnp.concatenate([features - p["target"], local[6:]])

    indices, targets, subjects, times = [], [], [], []
    for j, obj in enumerate(scene.objects):
        for node, pose in ((0, obj.start), (last, obj.goal)):
            indices.append(np.concatenate([layout.pose[j][node], layout.pose_rate[j][node]]))
            targets.append(pose_features((np.asarray(pose.rotation), np.asarray(pose.position)), xp=np))
            subjects.append(obj.name)
            times.append(node * ctx.segment_duration)
    families = [
        ResidualFamily(
            name="object_boundary",
            kind="equality",
            residual=object_boundary,
            indices=np.array(indices),
            params={"target": np.array(targets)},
            subjects=tuple(subjects),
            times=np.array(times),
        )
    ]

    def robot_boundary(local, p):
        dof = local.shape[0] // 2
        return jnp.concatenate([p["fix"] * (local[:dof] - p["rest"]), local[dof:]])

    for group in ctx.groups:
        indices, rests, fixes, subjects, times = [], [], [], [], []
        for i in group.robots:
            robot = scene.robots[i]
            for node in (0, last):
                indices.append(np.concatenate([layout.joint[i][node], layout.joint_rate[i][node]]))
                rests.append(robot.rest)
                fixes.append(1.0 if node == 0 and scene.solver.fix_robot_start else 0.0)
                subjects.append(robot.name)
                times.append(node * ctx.segment_duration)
        families.append(
            ResidualFamily(
                name="robot_boundary",
                kind="equality",
                residual=robot_boundary,
                indices=np.array(indices),
                params={"rest": np.array(rests), "fix": np.array(fixes)},
                subjects=tuple(subjects),
                times=np.array(times),
            )
        )
    return families
