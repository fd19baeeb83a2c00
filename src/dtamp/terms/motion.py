"""The objective of (5): beta1 f_v + beta2 f_a + beta3 f_ee, and optionally f_a(p_j).

Each integral over a segment is a 3-point Gauss-Legendre sum; the residual is
the integrand at a quadrature point times sqrt(quadrature weight * h), so the
sum of squares is the integral (exact for joint velocity and acceleration).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dtamp import _config, _hermite
from dtamp._transcription import (
    QUADRATURE_POINTS,
    QUADRATURE_WEIGHTS,
    ResidualFamily,
    TranscriptionContext,
    register_term,
)
from dtamp.terms import _kinematics
from dtamp.terms._common import spline_point


@register_term("motion")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Joint velocity, joint acceleration, end-effector velocity, object acceleration."""
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    weights = scene.objective
    quad_scale = np.sqrt(QUADRATURE_WEIGHTS * h)
    points = len(QUADRATURE_POINTS)
    families = []
    for group in ctx.groups:
        dof, model = group.dof, group.model
        mounts = ctx.mounts(group)
        indices, subjects, times, mount_rows = [], [], [], []
        for g, i in enumerate(group.robots):
            for k in range(scene.segments):
                for s in QUADRATURE_POINTS:
                    indices.append(layout.robot_segment(i, k))
                    subjects.append(scene.robots[i].name)
                    times.append(ctx.segment_times(k, s))
                    mount_rows.append(mounts[g])
        count = len(indices)
        params = {
            "s": np.tile(QUADRATURE_POINTS, count // points),
            "scale": np.tile(quad_scale, count // points),
        }

        def joint_velocity(local, p, dof=dof):
            _, qd, _ = spline_point(local, dof, p["s"], h)
            return p["scale"] * qd

        def joint_acceleration(local, p, dof=dof):
            _, _, qdd = spline_point(local, dof, p["s"], h)
            return p["scale"] * qdd

        def ee_velocity(local, p, dof=dof, model=model):
            q, qd, _ = spline_point(local, dof, p["s"], h)
            _, rate = jax.jvp(lambda v: model.forward_kinematics_frame(v, p["mount"])[1], (q,), (qd,))
            return p["scale"] * rate

        def ee_velocity_linearize(local, p, dof=dof, model=model):
            # Closed form (_kinematics): the rate is J(q) dq/dt, its
            # derivative J in dq/dt and rate_jacobian in q.
            value_weights, rate_weights = _hermite.node_weights(p["s"], h, xp=jnp)
            nodes = local.reshape(4, dof)
            q, qd = value_weights @ nodes, rate_weights @ nodes
            revolute = _kinematics.revolute_mask(model)
            axes, origins, ee = model.joint_frames(q, p["mount"])
            columns = _kinematics.feature_columns(axes, origins, revolute, ee)[:, :1]
            jacobian = _kinematics.as_jacobian(columns)
            d_q = _kinematics.rate_jacobian(axes, revolute, columns, qd)
            d_rows = _hermite.chain_rows(value_weights, d_q, rate_weights, jacobian)
            return p["scale"] * (jacobian @ qd), p["scale"] * d_rows

        common = {"indices": np.array(indices), "subjects": tuple(subjects), "times": np.array(times)}
        # The end-effector velocity in one native call (dtamp._kinematic_native) where native kernels run.
        native: dict[str, Any] = {}
        if weights.ee_velocity > 0 and _config.native_kernels():
            from dtamp import _kinematic_native

            _kinematic_native.ensure_registered()
            kernel = functools.partial(_kinematic_native.ee_velocity, model=model, h=h)
            native = {
                "batch_linearize": functools.partial(kernel, linearize=True),
                "batch_residual": functools.partial(kernel, linearize=False),
            }
        for name, fn, weight, extra, linearize, batched in (
            ("joint_velocity", joint_velocity, weights.joint_velocity, {}, None, {}),
            ("joint_acceleration", joint_acceleration, weights.joint_acceleration, {}, None, {}),
            (
                "ee_velocity",
                ee_velocity,
                weights.ee_velocity,
                {"mount": np.array(mount_rows)},
                ee_velocity_linearize,
                native,
            ),
        ):
            if weight > 0:
                families.append(
                    ResidualFamily(
                        name=name,
                        kind="objective",
                        residual=fn,
                        params={**params, **extra},
                        weight=weight,
                        linearize=linearize,
                        **batched,
                        **common,
                    )
                )

    if weights.object_acceleration > 0:

        def object_acceleration(local, p):
            _, _, acc = spline_point(local, 6, p["s"], h)
            return p["scale"] * acc

        indices, subjects, times = [], [], []
        for j, obj in enumerate(scene.objects):
            for k in range(scene.segments):
                for s in QUADRATURE_POINTS:
                    indices.append(layout.object_segment(j, k))
                    subjects.append(obj.name)
                    times.append(ctx.segment_times(k, s))
        count = len(indices)
        families.append(
            ResidualFamily(
                name="object_acceleration",
                kind="objective",
                residual=object_acceleration,
                indices=np.array(indices),
                params={
                    "s": np.tile(QUADRATURE_POINTS, count // points),
                    "scale": np.tile(quad_scale, count // points),
                },
                weight=weights.object_acceleration,
                subjects=tuple(subjects),
                times=np.array(times),
            )
        )
    return families
