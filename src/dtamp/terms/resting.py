"""Resting constraints (section IV-B): an object nobody holds lies on a surface, a face down.

For each resting orientation d the residual is
``(1 - sum_i w_ij) * r_dj * phi_d(p_j)`` where ``phi_d`` stacks the error of
the downward axis (scaled like every orientation error) and the height error
above the surface under the object. ``sum_d r_dj = 1`` and ``0 <= r_dj <= 1``
make at least one orientation active.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dtamp._geometry import RESTING_ORIENTATIONS, resting_axis_sign, smooth_surface_height
from dtamp._rotations import rotvec_to_matrix
from dtamp._transcription import CONSTRAINT_POINTS, ResidualFamily, TranscriptionContext, register_term
from dtamp.terms._common import ORIENTATION_LENGTH, spline_point

_DOWN = np.array([0.0, 0.0, -1.0])


@register_term("resting")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """Resting, resting-weight sum and resting-weight bounds."""
    scene, layout, h = ctx.scene, ctx.layout, ctx.segment_duration
    robots = len(scene.robots)
    axes_signs = [resting_axis_sign(d) for d in range(RESTING_ORIENTATIONS)]
    down_axis = np.array([a for a, _ in axes_signs])
    down_sign = np.array([s for _, s in axes_signs])
    surfaces = {k: np.asarray(v) for k, v in ctx.surfaces.items()}

    def resting(local, p):
        pose, _, _ = spline_point(local[:24], 6, p["s"], h)
        free = 1.0 - jnp.sum(local[24 : 24 + robots])
        rest_weight = local[24 + robots :]
        rot = rotvec_to_matrix(pose[3:])
        down = rot[:, down_axis].T * down_sign[:, None]  # [D, 3] world direction of each face normal
        orientation_error = ORIENTATION_LENGTH * (down - _DOWN)
        height = pose[2] - smooth_surface_height(surfaces, pose[:2]) - p["half_size"][down_axis]
        phi = jnp.concatenate([orientation_error, height[:, None]], axis=1)  # [D, 4]
        return (free * rest_weight[:, None] * phi).reshape(-1)

    indices, params, subjects, times = [], {"s": [], "half_size": []}, [], []
    for j, obj in enumerate(scene.objects):
        for k in range(scene.segments):
            for s in CONSTRAINT_POINTS:
                indices.append(np.concatenate([layout.object_segment(j, k), layout.weight[:, j, k], layout.rest[j][k]]))
                params["s"].append(s)
                params["half_size"].append(0.5 * obj.size)
                subjects.append(obj.name)
                times.append(ctx.segment_times(k, s))
    seg_indices = np.array([layout.rest[j][k] for j in range(len(scene.objects)) for k in range(scene.segments)])
    seg_subjects = tuple(o.name for o in scene.objects for _ in range(scene.segments))
    seg_times = np.array([ctx.segment_times(k, 0.0) for _ in scene.objects for k in range(scene.segments)])
    return [
        ResidualFamily(
            name="resting",
            kind="equality",
            residual=resting,
            indices=np.array(indices),
            params={key: np.array(v) for key, v in params.items()},
            subjects=tuple(subjects),
            times=np.array(times),
        ),
        ResidualFamily(
            name="resting_sum",
            kind="equality",
            residual=lambda local, p: jnp.sum(local, keepdims=True) - 1.0,
            indices=seg_indices,
            params={"unused": np.zeros(len(seg_indices))},
            subjects=seg_subjects,
            times=seg_times,
        ),
        ResidualFamily(
            name="resting_bounds",
            kind="inequality",
            residual=lambda local, p: jnp.concatenate([local, 1.0 - local]),
            indices=seg_indices,
            params={"unused": np.zeros(len(seg_indices))},
            subjects=seg_subjects,
            times=seg_times,
        ),
    ]
