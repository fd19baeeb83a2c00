"""Rotation helpers shared by the JAX model and the NumPy checker.

Object orientations are optimized as rotation vectors (axis times angle). The
map rotation vector -> rotation matrix (Rodrigues) is analytic everywhere, so
it is safe inside the solver; residuals always compare rotation *matrices*,
never log maps, so they stay smooth near a half turn.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

_SMALL_ANGLE_SQ = 1e-8


def _skew(v: Float[Array, "3"], xp: Any = jnp) -> Float[Array, "3 3"]:
    zero = xp.zeros_like(v[0])
    return xp.array(
        [
            [zero, -v[2], v[1]],
            [v[2], zero, -v[0]],
            [-v[1], v[0], zero],
        ]
    )


def rotvec_to_matrix(rotvec: Float[Array, "3"], xp: Any = jnp) -> Float[Array, "3 3"]:
    """Rodrigues' formula, differentiable at zero (Taylor branch).

    Args:
        rotvec: Rotation vector, axis times angle in radians.
        xp: ``jax.numpy`` (default, inside residuals) or ``numpy`` (results).

    Returns:
        The rotation matrix.
    """
    angle_sq = xp.dot(rotvec, rotvec)
    small = angle_sq < _SMALL_ANGLE_SQ
    # Keep the sqrt away from zero on the branch that is not taken, so that
    # the gradient of the unused branch is finite (the jnp.where NaN trap).
    safe_sq = xp.where(small, 1.0, angle_sq)
    angle = xp.sqrt(safe_sq)
    sin_over = xp.where(small, 1.0 - angle_sq / 6.0, xp.sin(angle) / angle)
    one_minus_cos_over = xp.where(small, 0.5 - angle_sq / 24.0, (1.0 - xp.cos(angle)) / safe_sq)
    k = _skew(rotvec, xp)
    return xp.eye(3) + sin_over * k + one_minus_cos_over * (k @ k)


def rpy_to_matrix_np(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed X, then Y, then Z) to a rotation matrix."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_rpy_np(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix_np` (for writing URDF origins)."""
    pitch = np.arcsin(np.clip(-rot[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) < 1e-9:
        # Gimbal lock: put everything into yaw.
        roll = 0.0
        yaw = np.arctan2(-rot[0, 1], rot[1, 1])
    else:
        roll = np.arctan2(rot[2, 1], rot[2, 2])
        yaw = np.arctan2(rot[1, 0], rot[0, 0])
    return np.array([roll, pitch, yaw])


def quat_to_matrix_np(quat_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] to a rotation matrix."""
    w, x, y, z = (float(a) for a in quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_np(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] to unit quaternions [..., 4] (w >= 0)."""
    rot = np.asarray(rot, dtype=float)
    flat = rot.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for n, m in enumerate(flat):
        tr = np.trace(m)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[n] = q if q[0] >= 0 else -q
    return out.reshape(rot.shape[:-2] + (4,))


def matrix_to_rotvec_np(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix to rotation vector (used for initial values only)."""
    q = matrix_to_quat_np(rot)
    w = np.clip(q[0], -1.0, 1.0)
    angle = 2.0 * np.arccos(w)
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-12:
        return np.zeros(3)
    return q[1:] / s * angle


def matrix_to_pose_np(mat: np.ndarray) -> np.ndarray:
    """4x4 transforms [..., 4, 4] to poses [..., 7] as [x, y, z, qw, qx, qy, qz]."""
    mat = np.asarray(mat)
    return np.concatenate([mat[..., :3, 3], matrix_to_quat_np(mat[..., :3, :3])], axis=-1)
