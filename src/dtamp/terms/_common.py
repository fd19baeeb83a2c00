"""Helpers shared by the term modules: spline evaluation, poses, features."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from dtamp import _hermite
from dtamp._rotations import rotvec_to_matrix

#: A rotation error is measured as the displacement (m) of points this far
#: from the frame origin along two of its axes, so that one tolerance in
#: metres serves positions and orientations alike.
ORIENTATION_LENGTH = 0.1


def with_value(fn):
    """``fn`` returning its value twice: the auxiliary output of a Jacobian."""

    def both(*args):
        value = fn(*args)
        return value, value

    return both


def spline_point(local: Float[Array, " k"], dim: int, s: Float[Array, ""], h: float) -> tuple[Array, Array, Array]:
    """Value, velocity and acceleration of a segment's ``[a, va, b, vb]``."""
    return _hermite.evaluate(local.reshape(4, dim), s, h, xp=jnp)


Frame = tuple[Float[Array, "3 3"], Float[Array, "3"]]


def object_frame(pose6: Float[Array, "6"]) -> Frame:
    """Object pose vector (position, rotation vector) to (rotation, position)."""
    return rotvec_to_matrix(pose6[3:]), pose6[:3]


def object_matrix(pose6: Float[Array, "6"]) -> Float[Array, "4 4"]:
    """Object pose vector to a 4x4 transform (for results, not residuals)."""
    rot, pos = object_frame(pose6)
    return jnp.concatenate([jnp.concatenate([rot, pos[:, None]], axis=1), jnp.array([[0.0, 0.0, 0.0, 1.0]])])


def compose(first: Frame, second: Frame) -> Frame:
    """``first * second`` for rigid frames."""
    return first[0] @ second[0], first[1] + first[0] @ second[1]


def invert(frame: Frame) -> Frame:
    """Inverse of a rigid frame."""
    rot_t = frame[0].T
    return rot_t, -rot_t @ frame[1]


def pose_features(frame: Frame | tuple[np.ndarray, np.ndarray], xp: Any = jnp) -> Float[Array, "9"]:
    """Position and two scaled rotation columns: smooth, zero difference iff equal poses.

    ``xp=numpy`` evaluates it on constants at build time without compiling.
    """
    rot, pos = frame
    return xp.concatenate([pos, ORIENTATION_LENGTH * rot[:, 0], ORIENTATION_LENGTH * rot[:, 2]])


def axis_rotation(
    axis: Float[Array, "3"] | np.ndarray, angle: Float[Array, ""] | float, xp: Any = jnp
) -> Float[Array, "3 3"]:
    """Rotation by ``angle`` about a unit axis (``xp``: ``jax.numpy`` or ``numpy``)."""
    k = xp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return xp.eye(3) + xp.sin(angle) * k + (1.0 - xp.cos(angle)) * (k @ k)


def feature_rate(fn, primal, tangent) -> tuple[Array, Array]:
    """Features of the frame ``fn(primal)`` and their time derivative along ``tangent``."""
    return jax.jvp(lambda v: pose_features(fn(v)), (primal,), (tangent,))


def finite_limits(values: np.ndarray, fill: float) -> np.ndarray:
    """Replace infinite joint limits by a far finite value (keeps residuals finite)."""
    return np.where(np.isfinite(values), values, fill)
