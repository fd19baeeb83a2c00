"""Drawers (experiment V-C): robots actuate a drawer through its handle.

For actuator (ordinary robot) i and drawer d with handle frame h_d(q_d), the
handle weight w_id on each segment enters

* the position constraint (3) at the handle: w_id (f_i(m_i) - h_d(q_d, phi_id)) = 0,
  where phi_id, a variable per pair like theta for objects, is the angle about
  the handle's bar at which robot i grasps it (a gripper closes on a bar from
  any side; with the angle fixed level the UR5 could not hold the handle and
  stay clear of the floor, measured);
* the velocity constraint (4) of the drawer:
  dh_d/dt - sum_i w_id df_i/dt = 0, so the drawer's travel q_d changes only
  while a robot holds the handle (with the weights summing to one);
* bounds 0 <= w_id <= 1, and the robot's capacity (terms/limits.py):
  sum_j w_ij + sum_d w_id <= 1, a hand holds a block or a handle.

The drawer itself is a one-joint robot (dtamp._drawer) holding what lies in
it through the ordinary constraints (3), (4) with weight w_drawer,object.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dtamp._transcription import CONSTRAINT_POINTS, ResidualFamily, TranscriptionContext, register_term
from dtamp.terms._common import axis_rotation, feature_rate, pose_features, spline_point


def handle_frame(q: jax.Array, p: dict, angle: jax.Array | float = 0.0) -> tuple[jax.Array, jax.Array]:
    """World grasp frame of a drawer's handle at travel ``q[0]``, turned by ``angle`` about the bar.

    ``p``: cabinet rotation and position, handle frame (x along the bar). A
    gripper may close on the bar from any side: the angle about the bar is a
    variable of each robot-drawer pair, like theta for objects.
    """
    rotation, position, handle = p["cabinet_rotation"], p["cabinet_position"], p["handle"]
    local = handle[:3, 3] + jnp.array([1.0, 0.0, 0.0]) * q[0]
    turn = axis_rotation(jnp.array([1.0, 0.0, 0.0]), angle)
    return rotation @ handle[:3, :3] @ turn, position + rotation @ local


def _drawer_params(ctx: TranscriptionContext, d: int) -> dict:
    drawer = ctx.scene.drawers[d]
    return {
        "cabinet_rotation": drawer.pose.rotation,
        "cabinet_position": drawer.pose.position,
        "handle": drawer.handle,
    }


@register_term("drawer")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Handle position per actuator group, handle velocity per drawer, weight bounds."""
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    if not scene.drawers:
        return []
    families: list[ResidualFamily] = []
    actuator_groups = [g for g in ctx.groups if scene.drawer_of(g.robots[0]) is None]

    for group in actuator_groups:
        model, dof = group.model, group.dof
        mounts = ctx.mounts(group)

        def handle_position(local, p, model=model, dof=dof):
            q, _, _ = spline_point(local[: 4 * dof], dof, p["s"], h)
            travel, _, _ = spline_point(local[4 * dof : 4 * dof + 4], 1, p["s"], h)
            weight, angle = local[-2], local[-1]
            ee = pose_features(model.forward_kinematics_frame(q, p["mount"]))
            return weight * (ee - pose_features(handle_frame(travel, p, angle)))

        indices, subjects, times = [], [], []
        params: dict = {"s": [], "mount": [], "cabinet_rotation": [], "cabinet_position": [], "handle": []}
        for g, i in enumerate(group.robots):
            for d, drawer in enumerate(scene.drawers):
                drawer_params = _drawer_params(ctx, d)
                for k in range(scene.segments):
                    for s in CONSTRAINT_POINTS:
                        indices.append(
                            np.concatenate(
                                [
                                    layout.robot_segment(i, k),
                                    layout.robot_segment(drawer.robot, k),
                                    [layout.handle_weight[i, d, k], layout.handle_angle[i, d]],
                                ]
                            )
                        )
                        params["s"].append(s)
                        params["mount"].append(mounts[g])
                        for key, value in drawer_params.items():
                            params[key].append(value)
                        subjects.append(f"{scene.robots[i].name}/{drawer.name}")
                        times.append(ctx.segment_times(k, s))
        families.append(
            ResidualFamily(
                name="handle_position",
                kind="equality",
                residual=handle_position,
                indices=np.array(indices),
                params={key: np.array(v) for key, v in params.items()},
                subjects=tuple(subjects),
                times=np.array(times),
            )
        )

    # Velocity: local = drawer segment (4), then per actuator group and robot: segment (4n), w_id.
    group_sizes = tuple((len(g.robots), 4 * g.dof + 1) for g in actuator_groups)

    def handle_velocity(local, p):
        travel, travel_rate, _ = spline_point(local[:4], 1, p["s"], h)
        _, handle_rate = feature_rate(lambda v: handle_frame(v, p), travel, travel_rate)
        pulled = jnp.zeros(9)
        offset = 4
        for group, (count, width), mounts in zip(actuator_groups, group_sizes, p["mounts"], strict=True):
            block = local[offset : offset + count * width].reshape(count, width)
            offset += count * width
            dof, model = group.dof, group.model

            def robot_rate(row, mount, dof=dof, model=model):
                q, qd, _ = spline_point(row[: 4 * dof], dof, p["s"], h)
                _, rate = feature_rate(lambda v: model.forward_kinematics_frame(v, mount), q, qd)
                return row[-1] * rate

            pulled = pulled + jnp.sum(jax.vmap(robot_rate)(block, mounts), axis=0)
        return handle_rate - pulled

    indices, subjects, times = [], [], []
    params = {"s": [], "cabinet_rotation": [], "cabinet_position": [], "handle": []}
    mounts_per_group: list[list[np.ndarray]] = [[] for _ in actuator_groups]
    for d, drawer in enumerate(scene.drawers):
        drawer_params = _drawer_params(ctx, d)
        for k in range(scene.segments):
            for s in CONSTRAINT_POINTS:
                parts = [layout.robot_segment(drawer.robot, k)]
                for group in actuator_groups:
                    for i in group.robots:
                        parts.append(layout.robot_segment(i, k))
                        parts.append(np.array([layout.handle_weight[i, d, k]]))
                indices.append(np.concatenate(parts))
                params["s"].append(s)
                for key, value in drawer_params.items():
                    params[key].append(value)
                for g, group in enumerate(actuator_groups):
                    mounts_per_group[g].append(ctx.mounts(group))
                subjects.append(drawer.name)
                times.append(ctx.segment_times(k, s))
    families.append(
        ResidualFamily(
            name="handle_velocity",
            kind="equality",
            residual=handle_velocity,
            indices=np.array(indices),
            params={
                **{key: np.array(v) for key, v in params.items()},
                "mounts": tuple(np.array(m) for m in mounts_per_group),
            },
            subjects=tuple(subjects),
            times=np.array(times),
        )
    )
    cells = [
        (i, d, k) for i in range(layout.actuators) for d in range(len(scene.drawers)) for k in range(scene.segments)
    ]
    families.append(
        ResidualFamily(
            name="handle_weight_bounds",
            kind="inequality",
            residual=lambda local, p: jnp.concatenate([local, 1.0 - local]),
            indices=np.array([[layout.handle_weight[i, d, k]] for i, d, k in cells]),
            params={"unused": np.zeros(len(cells))},
            subjects=tuple(f"{scene.robots[i].name}/{scene.drawers[d].name}" for i, d, _ in cells),
            times=np.array([ctx.segment_times(k, 0.0) for _, _, k in cells]),
        )
    )
    return families
