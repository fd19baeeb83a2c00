"""Kinematic switches: the position constraint (3) and the velocity constraint (4).

Grasp model (section IV): the end effector's approach axis (its z) is
perpendicular to the object's long axis, its x axis is along the long axis,
the grasp centre slides ``delta`` along the long axis from the object centre
and the gripper turns by ``theta`` about it. At ``theta = 0`` the end
effector's y axis is the object's axis ``(l + 1) mod 3`` and its approach
axis z the object's axis ``(l + 2) mod 3`` for long axis ``l`` (local +y for a
block whose long axis is z).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dtamp import _config, _hermite
from dtamp._scene import ObjectSpec
from dtamp._transcription import CONSTRAINT_POINTS, ResidualFamily, TranscriptionContext, register_term
from dtamp.terms import _kinematics
from dtamp.terms._common import (
    ORIENTATION_LENGTH,
    Frame,
    axis_rotation,
    compose,
    feature_rate,
    invert,
    object_frame,
    pose_features,
    spline_point,
    with_value,
)

#: Fingers stay this far (m) inside the object's ends: |delta| <= L/2 - margin.
GRASP_END_MARGIN = 0.03


def grasp_frame_axes(obj: ObjectSpec) -> np.ndarray:
    """[3, 3] columns: end-effector x, y, z in the object frame at theta = 0."""
    long_axis = obj.long_axis
    eye = np.eye(3)
    return np.stack([eye[long_axis], eye[(long_axis + 1) % 3], eye[(long_axis + 2) % 3]], axis=1)


def delta_bounds(obj: ObjectSpec) -> tuple[float, float]:
    """Bounds of the grasp offset along the long axis."""
    half = max(0.5 * float(obj.size[obj.long_axis]) - GRASP_END_MARGIN, 0.0)
    return -half, half


def top_down_theta(obj: ObjectSpec) -> float:
    """Grasp angle whose approach axis points down at the start pose."""
    down = obj.start.rotation.T @ np.array([0.0, 0.0, -1.0])
    axes = grasp_frame_axes(obj)
    # Approach direction at theta is -sin(theta) * y0 + cos(theta) * z0.
    return float(np.arctan2(-down @ axes[:, 1], down @ axes[:, 2]))


def grasp_in_object(delta: jax.Array, theta: jax.Array, axes: jax.Array, xp: Any = jnp) -> Frame:
    """Frame of the end effector in the object frame while grasping."""
    long_axis = axes[:, 0]
    return axis_rotation(long_axis, theta, xp) @ axes, delta * long_axis


def orientation_angles(count: int) -> np.ndarray:
    """Offsets added to theta for the K grasp orientations (V-D): k * 2 pi / K."""
    return 2.0 * np.pi * np.arange(max(count, 1)) / max(count, 1)


def grasp_in_object_np(delta: float, theta: float, obj: ObjectSpec) -> np.ndarray:
    """4x4 end-effector pose in the object frame (for writing results)."""
    rot, pos = grasp_in_object(np.asarray(delta), np.asarray(theta), grasp_frame_axes(obj), xp=np)  # pyright: ignore[reportArgumentType]
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, pos
    return out


@register_term("grasp")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Position constraints per robot group, velocity constraints per object."""
    families = [*_position_families(ctx), _velocity_family(ctx)]
    if not _config.native_kernels():
        return families
    # Both families' values and Jacobians in one native call each (dtamp._kinematic_native).
    from dtamp import _kinematic_native

    _kinematic_native.ensure_registered()
    count = ctx.layout.orientation.shape[-1]
    common = {"h": ctx.segment_duration, "length": ORIENTATION_LENGTH, "angles": orientation_angles(count)[:count]}
    kernels = [functools.partial(_kinematic_native.position, model=g.model, **common) for g in ctx.groups]
    kernels.append(functools.partial(_kinematic_native.velocity, models=tuple(g.model for g in ctx.groups), **common))
    return [
        dataclasses.replace(
            family,
            batch_linearize=functools.partial(kernel, linearize=True),
            batch_residual=functools.partial(kernel, linearize=False),
        )
        for family, kernel in zip(families, kernels, strict=True)
    ]


def _position_families(ctx: TranscriptionContext) -> list[ResidualFamily]:
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    orientations = layout.orientation.shape[-1]
    angles = orientation_angles(orientations)
    families = []
    for group in ctx.groups:
        model, dof = group.model, group.dof
        mounts = ctx.mounts(group)
        base = 4 * dof + 24  # weight, delta, theta, then the K gammas

        def residual(local, p, model=model, dof=dof, base=base):
            q, _, _ = spline_point(local[: 4 * dof], dof, p["s"], h)
            pose, _, _ = spline_point(local[4 * dof : 4 * dof + 24], 6, p["s"], h)
            weight, delta, theta = local[base], local[base + 1], local[base + 2]
            ee = pose_features(model.forward_kinematics_frame(q, p["mount"]))
            if not orientations:
                target = compose(object_frame(pose), grasp_in_object(delta, theta, p["axes"]))
                return weight * (ee - pose_features(target))
            # V-D: gamma_k w (f - g_k) = 0 for every orientation k.
            gamma = local[base + 3 :]

            def for_orientation(share, angle):
                target = compose(object_frame(pose), grasp_in_object(delta, theta + angle, p["axes"]))
                return share * weight * (ee - pose_features(target))

            return jax.vmap(for_orientation)(gamma, jnp.asarray(angles)).reshape(-1)

        def linearize(local, p, model=model, dof=dof, base=base):
            # The end effector's features move with q in closed form
            # (_kinematics); the target is cheap, so forward-mode over its
            # eight inputs (pose, delta, theta). Both chain to the node rows
            # through the Hermite value weights.
            value_weights, _ = _hermite.node_weights(p["s"], h, xp=jnp)
            q = value_weights @ local[: 4 * dof].reshape(4, dof)
            pose = value_weights @ local[4 * dof : 4 * dof + 24].reshape(4, 6)
            weight, offsets = local[base], local[base + 1 : base + 3]
            revolute = _kinematics.revolute_mask(model)
            axes, origins, ee = model.joint_frames(q, p["mount"])
            ee_features = pose_features(ee)
            ee_jacobian = _kinematics.as_jacobian(_kinematics.feature_columns(axes, origins, revolute, ee))

            def target(pose, delta_theta, angle):
                grasp = grasp_in_object(delta_theta[0], delta_theta[1] + angle, p["axes"])
                return pose_features(compose(object_frame(pose), grasp))

            def for_angle(angle):
                (d_pose, d_offsets), value = jax.jacfwd(with_value(target), argnums=(0, 1), has_aux=True)(
                    pose, offsets, angle
                )
                return ee_features - value, d_pose, d_offsets

            def block(scale, difference, d_pose, d_offsets):
                # d/d[robot rows, object rows, weight, delta, theta] of scale * w * (f - g)
                return jnp.concatenate(
                    [
                        scale * weight * _hermite.chain_rows(value_weights, ee_jacobian),
                        -scale * weight * _hermite.chain_rows(value_weights, d_pose),
                        scale * difference[:, None],
                        -scale * weight * d_offsets,
                    ],
                    axis=1,
                )

            if not orientations:
                difference, d_pose, d_offsets = for_angle(0.0)
                return weight * difference, block(1.0, difference, d_pose, d_offsets)
            gamma = local[base + 3 :]
            differences, d_poses, d_offsets = jax.vmap(for_angle)(jnp.asarray(angles))
            shared = jax.vmap(block)(gamma, differences, d_poses, d_offsets)  # [K, 9, base + 3 - 0]
            own = weight * differences[:, :, None] * jnp.eye(orientations)[:, None, :]  # d/d gamma_k
            value = (gamma[:, None] * weight * differences).reshape(-1)
            return value, jnp.concatenate([shared, own], axis=2).reshape(9 * orientations, -1)

        indices, params, subjects, times = [], {"s": [], "mount": [], "axes": []}, [], []
        for g, i in enumerate(group.robots):
            for j, obj in enumerate(scene.objects):
                axes = grasp_frame_axes(obj)
                for k in range(scene.segments):
                    for s in CONSTRAINT_POINTS:
                        indices.append(
                            np.concatenate(
                                [
                                    layout.robot_segment(i, k),
                                    layout.object_segment(j, k),
                                    [layout.weight[i, j, k], layout.delta[i, j], layout.theta[i, j]],
                                    layout.orientation[i, j, k],
                                ]
                            )
                        )
                        params["s"].append(s)
                        params["mount"].append(mounts[g])
                        params["axes"].append(axes)
                        subjects.append(ctx.pair_names[i][j])
                        times.append(ctx.segment_times(k, s))
        families.append(
            ResidualFamily(
                name="position",
                kind="equality",
                residual=residual,
                indices=np.array(indices),
                params={key: np.array(v) for key, v in params.items()},
                subjects=tuple(subjects),
                times=np.array(times),
                key=f"orientations={orientations}",
                linearize=linearize,
            )
        )
    return families


def _velocity_family(ctx: TranscriptionContext) -> ResidualFamily:
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    groups = ctx.groups
    # Local layout: object segment (24), then per group, per robot:
    # robot segment (4n), weight, delta, theta.
    orientations = layout.orientation.shape[-1]
    angles = orientation_angles(orientations)
    group_sizes = tuple((len(g.robots), 4 * g.dof + 3 + orientations) for g in groups)

    def object_rate(segment, p):
        pose, pose_rate, _ = spline_point(segment, 6, p["s"], h)
        return feature_rate(object_frame, pose, pose_rate)[1]

    def carried_rate(q, qd, grasp, mount, p, model):
        """What one robot contributes to the object's rate: w * d/dt of the grasped frame.

        ``grasp`` is ``[w, delta, theta, gamma_1..K]``.
        """
        weight, delta, theta = grasp[0], grasp[1], grasp[2]

        def for_angle(angle):
            object_in_ee = invert(grasp_in_object(delta, theta + angle, p["axes"]))
            fk = model.forward_kinematics_frame
            return feature_rate(lambda v: compose(fk(v, mount), object_in_ee), q, qd)[1]

        if not orientations:
            return weight * for_angle(0.0)
        # The object moves with the grasp orientations in the proportions gamma_k.
        rates = jax.vmap(for_angle)(jnp.asarray(angles))
        return weight * (grasp[3:] @ rates)

    def robot_blocks(local, p):
        offset = 24
        for group, (count, width), mounts in zip(groups, group_sizes, p["mounts"], strict=True):
            yield group, local[offset : offset + count * width].reshape(count, width), mounts
            offset += count * width

    def residual(local, p):
        carried = jnp.zeros(9)
        for group, block, mounts in robot_blocks(local, p):
            dof = group.dof

            def rate(row, mount, dof=dof, model=group.model):
                q, qd, _ = spline_point(row[: 4 * dof], dof, p["s"], h)
                return carried_rate(q, qd, row[4 * dof :], mount, p, model)

            carried = carried + jnp.sum(jax.vmap(rate)(block, mounts), axis=0)
        return object_rate(local[:24], p) - carried

    def linearize(local, p):
        # Each robot's term reads only its own segment and grasp, and its
        # segment only through q and dq/dt, which are linear in the node
        # rows: differentiate with respect to (q, dq/dt, grasp) and chain
        # with the Hermite weights, block by block.
        jac, value = jax.jacrev(with_value(object_rate), has_aux=True)(local[:24], p)
        blocks = [jac]
        value_weights, rate_weights = _hermite.node_weights(p["s"], h, xp=jnp)
        for group, block, mounts in robot_blocks(local, p):
            dof, model = group.dof, group.model

            def one(row, mount, dof=dof, model=model):
                nodes = row[: 4 * dof].reshape(4, dof)
                q, qd = value_weights @ nodes, rate_weights @ nodes
                rate, dq, dqd, dgrasp = _carried_rate_linearized(q, qd, row[4 * dof :], mount, p, model, orientations)
                d_rows = _hermite.chain_rows(value_weights, dq, rate_weights, dqd)
                return rate, jnp.concatenate([d_rows, dgrasp], axis=1)

            rates, jacs = jax.vmap(one)(block, mounts)
            value = value - jnp.sum(rates, axis=0)
            blocks.append(-jnp.transpose(jacs, (1, 0, 2)).reshape(9, -1))
        return value, jnp.concatenate(blocks, axis=1)

    indices, subjects, times = [], [], []
    params: dict = {"s": [], "axes": [], "mounts": tuple([] for _ in groups)}
    group_mounts = [ctx.mounts(g) for g in groups]
    for j, obj in enumerate(scene.objects):
        axes = grasp_frame_axes(obj)
        for k in range(scene.segments):
            for s in CONSTRAINT_POINTS:
                parts: list[Any] = [layout.object_segment(j, k)]
                for group in groups:
                    for i in group.robots:
                        parts.append(layout.robot_segment(i, k))
                        parts.append([layout.weight[i, j, k], layout.delta[i, j], layout.theta[i, j]])
                        parts.append(layout.orientation[i, j, k])
                indices.append(np.concatenate(parts))
                params["s"].append(s)
                params["axes"].append(axes)
                for g, mounts in enumerate(group_mounts):
                    params["mounts"][g].append(mounts)
                subjects.append(obj.name)
                times.append(ctx.segment_times(k, s))
    return ResidualFamily(
        name="velocity",
        kind="equality",
        residual=residual,
        indices=np.array(indices),
        params={
            "s": np.array(params["s"]),
            "axes": np.array(params["axes"]),
            "mounts": tuple(np.array(m) for m in params["mounts"]),
        },
        subjects=tuple(subjects),
        times=np.array(times),
        key=f"orientations={orientations}",
        linearize=linearize,
    )


def _carried_rate_linearized(q, qd, grasp, mount, p, model, orientations):
    """One robot's term of the velocity constraint, w * d/dt(features of the grasped frame),
    and its derivatives with respect to q, dq/dt and the grasp ``[w, delta, theta, gamma_1..K]``,
    in closed form (:mod:`dtamp.terms._kinematics`)."""
    revolute = _kinematics.revolute_mask(model)
    axes, origins, ee = model.joint_frames(q, mount)
    spin = _kinematics.cross_matrix(_kinematics.angular_rate(axes, revolute, qd))
    weight, offsets = grasp[0], grasp[1:3]

    def for_angle(angle):
        def grasped(delta_theta):
            object_in_ee = invert(grasp_in_object(delta_theta[0], delta_theta[1] + angle, p["axes"]))
            return compose(ee, object_in_ee)

        frame = grasped(offsets)
        columns = _kinematics.feature_columns(axes, origins, revolute, frame)
        jacobian = _kinematics.as_jacobian(columns)
        # Each feature vector's rate is spin x (vector) plus terms free of
        # the grasp, so the grasp enters through the vectors alone.
        moved = jax.jacfwd(lambda v: pose_features(grasped(v)))(offsets).reshape(3, 3, 2)
        d_offsets = jnp.einsum("ij,vjk->vik", spin, moved).reshape(9, 2)
        return jacobian @ qd, _kinematics.rate_jacobian(axes, revolute, columns, qd), jacobian, d_offsets

    if not orientations:
        rate, d_q, d_qd, d_offsets = for_angle(0.0)
        return weight * rate, weight * d_q, weight * d_qd, jnp.concatenate([rate[:, None], weight * d_offsets], axis=1)
    rates, d_qs, d_qds, d_offsets = jax.vmap(for_angle)(jnp.asarray(orientation_angles(orientations)))
    share = grasp[3:]
    mixed = share @ rates
    return (
        weight * mixed,
        weight * jnp.einsum("k,kin->in", share, d_qs),
        weight * jnp.einsum("k,kin->in", share, d_qds),
        jnp.concatenate([mixed[:, None], weight * jnp.einsum("k,kij->ij", share, d_offsets), weight * rates.T], axis=1),
    )
