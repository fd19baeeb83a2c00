"""Closed-form Jacobians of features of frames fixed to a robot's end effector.

Joint k turns everything after it about its world axis ``a_k`` through its
origin ``o_k`` (:meth:`dtamp._robot.RobotModel.joint_frames`), or slides it
along ``a_k``. A point p fixed to the end effector therefore moves with
column ``a_k x (p - o_k)`` (revolute) or ``a_k`` (prismatic) per unit of
q_k, a direction d with ``a_k x d`` (or not at all). The features of a frame
(:func:`dtamp.terms._common.pose_features`: its origin and two scaled axes)
get their Jacobian from these columns, their time derivative is that
Jacobian times the joint rates, and the derivative of that rate with respect
to q has a closed form too (below). The position, velocity and end-effector
velocity families use these instead of nested forward/reverse autodiff
through the kinematic chain, which measured several times slower and
produced much larger programs to compile.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from dtamp._robot import RobotModel
from dtamp.terms._common import ORIENTATION_LENGTH, Frame


def revolute_mask(model: RobotModel) -> np.ndarray:
    """[n] True for revolute (and continuous) joints, False for prismatic ones."""
    return np.array([t != "prismatic" for t in model.joint_types])


def feature_columns(
    axes: Float[Array, "n 3"], origins: Float[Array, "n 3"], revolute: np.ndarray, frame: Frame
) -> Float[Array, "n 3 3"]:
    """Per joint, how the frame's origin and its two scaled feature axes move per unit of q_k.

    Returns:
        ``[n, 3, 3]``: joint, then the vector (origin, x axis, z axis, the
        latter two scaled like the features), then xyz. Transposed and
        flattened, it is the ``[9, n]`` Jacobian of the features.
    """
    rot, pos = frame
    turning = revolute[:, None]
    point = jnp.where(turning, jnp.cross(axes, pos - origins), axes)
    x_axis = jnp.where(turning, jnp.cross(axes, ORIENTATION_LENGTH * rot[:, 0]), 0.0)
    z_axis = jnp.where(turning, jnp.cross(axes, ORIENTATION_LENGTH * rot[:, 2]), 0.0)
    return jnp.stack([point, x_axis, z_axis], axis=1)


def as_jacobian(columns: Float[Array, "n v 3"]) -> Float[Array, "m n"]:
    """``[n, v, 3]`` per-joint columns as a ``[3 v, n]`` Jacobian."""
    return columns.reshape(columns.shape[0], -1).T


def rate_jacobian(
    axes: Float[Array, "n 3"], revolute: np.ndarray, columns: Float[Array, "n v 3"], rate: Float[Array, " n"]
) -> Float[Array, "m n"]:
    """Derivative with respect to q of the time derivative ``columns^T dq/dt``.

    With joint rates qd, joint m moving changes the column of every later
    joint k > m by turning it with the rest of the chain (``a_m x J_k``) and
    the column of every joint k <= m through the moving point or direction
    (``a_k x J_m``, revolute k). Summed over k:
    ``d(rate)/dq_m = [m revolute] a_m x S_m + W_m x J_m`` with
    ``S_m = sum_{k>m} qd_k J_k`` and ``W_m = sum_{k<=m, revolute} qd_k a_k``.

    Returns:
        ``[3 v, n]``, rows as in :func:`as_jacobian`.
    """
    weighted = columns * rate[:, None, None]
    after = jnp.cumsum(weighted[::-1], axis=0)[::-1] - weighted
    spin = jnp.cumsum(jnp.where(revolute[:, None], axes * rate[:, None], 0.0), axis=0)
    turned = jnp.where(revolute[:, None, None], jnp.cross(axes[:, None, :], after), 0.0)
    return as_jacobian(turned + jnp.cross(spin[:, None, :], columns))


def angular_rate(axes: Float[Array, "n 3"], revolute: np.ndarray, rate: Float[Array, " n"]) -> Float[Array, "3"]:
    """World angular velocity of the end effector."""
    return jnp.sum(jnp.where(revolute[:, None], axes * rate[:, None], 0.0), axis=0)


def cross_matrix(vector: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """``[v]_x``: ``cross_matrix(v) @ u == cross(v, u)``."""
    zero = jnp.zeros(())
    return jnp.array([[zero, -vector[2], vector[1]], [vector[2], zero, -vector[0]], [-vector[1], vector[0], zero]])
