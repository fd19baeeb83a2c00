"""Signed distances between collision primitives, differentiable in JAX.

Primitives: spheres (a capsule whose two end points coincide), capsules
(segment ``a``-``b`` swept by a sphere of radius ``r``), boxes (rotation
``R``, centre ``p``, half extents ``h``) and half-spaces (``n . x >= offset``).

How each pair is computed (all functions take one instance; vmap them):

* **capsule-capsule**: closed form. The closest points of the two axes
  (Ericson's segment-segment algorithm) are found on constants and the
  distance differentiated at those fixed parameters, which by the envelope
  theorem is the exact gradient; minus the radii, negative in penetration.
* **capsule-box**: an exact inner minimisation. The signed distance from a
  point of the axis to the box is a convex, piecewise smooth function of
  the axis parameter ``t`` in [0, 1]; its minimiser is one of 43 candidates
  in closed form (ends, face- and mid-plane crossings, medial planes, edge and
  corner stationary points), all evaluated at once. The distance is then
  differentiated through the selected closed-form ``t*`` (the envelope
  theorem alone fails where the minimum is a kink, on a medial plane).
  Minus the radius; in penetration it is minus the depth of the axis's
  deepest point inside the box, minus the radius.
* **box-box**: the separating-axis theorem over the 15 axes (3 face normals
  of each box and their 9 cross products). Each axis gives the gap between
  the boxes' projections; the largest gap is a lower bound on the distance
  when the boxes are apart and minus the penetration depth when they
  overlap. The maximum is smoothed by a log-sum-exp of temperature
  ``BOX_SMOOTHING`` minus ``BOX_SMOOTHING * log(15)``, which keeps it a
  lower bound (conservative) and within ``BOX_SMOOTHING * log(4)`` of the
  hard maximum when two faces touch.
* **box-half-space** and **capsule-half-space**: closed forms.

Where the gradient is not defined: the distance between two segments that
intersect (their axes cross), a sphere centre exactly on the other segment,
a point on the medial surface inside a box (the maximum over the faces ties),
and box-box axes that tie or are parallel edges (those cross axes are
dropped). Norms are computed as ``sqrt(|v|^2 + 1e-18)`` so that these sets
give finite values and subgradients instead of NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "BOX_SMOOTHING",
    "box_box_distance",
    "box_halfspace_distance",
    "capsule_box_distance",
    "capsule_capsule_distance",
    "capsule_halfspace_distance",
    "point_box_distance",
    "point_segment_distance",
]

#: Temperature (m) of the smooth maximum over the separating axes of two boxes.
BOX_SMOOTHING = 5e-4

Vec3 = Float[Array, "3"]
#: Points with trailing batch axes, components first.
Points = Float[Array, "3 *batch"]
EndValues = Float[Array, "2 *batch"]


def _norm(v: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + 1e-18)


def _dot(u: jax.Array, v: jax.Array) -> jax.Array:
    """Dot product over the leading (component) axis, so that batches may trail.

    Written out: XLA's CPU reduction over a leading axis of 3 measured ten
    times slower than these element-wise products.
    """
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def point_segment_distance(p: Points, a: Points, b: Points) -> jax.Array:
    """Distance from point ``p`` to the segment ``a``-``b``; ``[3, ...]`` points, components first (batches trail)."""
    ab = b - a
    t = jnp.clip(_dot(p - a, ab) / (_dot(ab, ab) + 1e-18), 0.0, 1.0)
    d = p - (a + t * ab)
    return jnp.sqrt(_dot(d, d) + 1e-18)


def point_box_distance_batch(p: Points, rotation: jax.Array, center: Points, half: Points) -> jax.Array:
    """:func:`point_box_distance` of ``[3, ...]`` points, components first.

    Kept apart from it: the capsule-box kernel differentiates the 3x3 form,
    and this one serves the broad phase's bounds.

    ``rotation`` is ``[9, ...]``, the row-major entries of each box's rotation.
    """
    d = p - center
    # Column j of the rotation (entries j, 3 + j, 6 + j) dotted with d: (R^T d)_j.
    q = [jnp.abs(_dot(rotation[j::3], d)) - half[j] for j in range(3)]
    outside = jnp.sqrt(sum(jnp.maximum(qj, 0.0) ** 2 for qj in q) + 1e-18)
    return outside + jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)


def point_box_distance(p: Vec3, rotation: Float[Array, "3 3"], center: Vec3, half: Vec3) -> jax.Array:
    """Signed distance from a point to a box (negative inside)."""
    local = rotation.T @ (p - center)
    q = jnp.abs(local) - half
    outside = _norm(jnp.maximum(q, 0.0))
    inside = jnp.minimum(jnp.max(q), 0.0)
    return outside + inside


def segment_closest_parameters(a1: Points, b1: Points, a2: Points, b2: Points) -> tuple[jax.Array, jax.Array]:
    """Parameters (s, t) in [0, 1]^2 of the closest points of two segments.

    Ericson, Real-Time Collision Detection, 5.1.9, written without branches;
    degenerate segments (points) and parallel segments are handled. Points
    may carry trailing batch axes (``[3, ...]``, components first), as in
    :func:`capsule_capsule_distance`.
    """
    d1, d2, r = b1 - a1, b2 - a2, a1 - a2
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    tiny = 1e-12
    denom = a * e - b * b
    safe_a, safe_e = jnp.maximum(a, tiny), jnp.maximum(e, tiny)
    # General case: s from the unclamped solution (0 when parallel), then t.
    s = jnp.where(
        denom > tiny * jnp.maximum(a * e, tiny), jnp.clip((b * f - c * e) / jnp.maximum(denom, tiny), 0.0, 1.0), 0.0
    )
    t = (b * s + f) / safe_e
    s = jnp.where(t < 0.0, jnp.clip(-c / safe_a, 0.0, 1.0), jnp.where(t > 1.0, jnp.clip((b - c) / safe_a, 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    # Degenerate segments.
    point1, point2 = a <= tiny, e <= tiny
    s = jnp.where(point1, 0.0, jnp.where(point2, jnp.clip(-c / safe_a, 0.0, 1.0), s))
    t = jnp.where(point2, 0.0, jnp.where(point1, jnp.clip(f / safe_e, 0.0, 1.0), t))
    return s, t


def capsule_capsule_distance(a1: Points, b1: Points, r1: jax.Array, a2: Points, b2: Points, r2: jax.Array) -> jax.Array:
    """Signed distance between two capsules (spheres when a == b).

    Closed form: the closest points of the two axes, found on constants and
    differentiated at fixed parameters (exact by the envelope theorem).

    Points are ``[3]`` or ``[3, ...]`` with trailing batch axes (components
    first, radii broadcasting against the batch): a whole family's pairs
    then run as a few long element-wise operations, about three times
    faster on the CPU than ``vmap`` over ``[N, 3]`` points, whose dot
    products of length 3 XLA does not vectorize.
    """
    s, t = jax.lax.stop_gradient(segment_closest_parameters(a1, b1, a2, b2))
    gap = a1 + s * (b1 - a1) - a2 - t * (b2 - a2)
    return jnp.sqrt(_dot(gap, gap) + 1e-18) - r1 - r2


_PAIR_I = np.array([0, 0, 1])
_PAIR_J = np.array([1, 2, 2])
_PAIR_SIGNS = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
_CORNER_SIGNS = np.array([[a, b, c] for a in (-1.0, 1.0) for b in (-1.0, 1.0) for c in (-1.0, 1.0)])


def segment_box_parameter(a: Vec3, b: Vec3, rotation: Float[Array, "3 3"], center: Vec3, half: Vec3) -> jax.Array:
    """The point ``a + t (b - a)`` of a segment deepest in (or nearest to) a box.

    The signed distance to a box along a line is convex and piecewise smooth,
    so its minimum on [0, 1] is at an end, where the line crosses a face
    plane or a mid plane, on a medial plane inside the box (two faces equally near), or at
    the stationary point of the distance to an edge or a corner outside. All
    43 candidates are evaluated and the best one taken: exact, without
    iterations or branches.
    """
    origin = rotation.T @ (a - center)
    direction = rotation.T @ (b - a)
    tiny = 1e-12

    def safe_div(num, den):
        ok = jnp.abs(den) > tiny
        return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)

    # Written as a few array operations, not 43 scalar expressions: the same
    # candidates, but a much smaller program to compile and differentiate.
    # The face planes, and the mid plane where |p_i| has its kink.
    offsets = jnp.stack([-half, half, jnp.zeros(3)], axis=1)  # [3, 3]
    planes = safe_div(offsets - origin[:, None], direction[:, None]).reshape(-1)
    # Pairs of axes (i, j) with signs (si, sj): medial planes
    # si p_i - h_i = sj p_j - h_j, and the points nearest to the edges
    # (si h_i, sj h_j), minimising sum (s p - h)^2 over those two axes.
    i, j = _PAIR_I, _PAIR_J
    si, sj = _PAIR_SIGNS[:, 0][None, :], _PAIR_SIGNS[:, 1][None, :]  # [1, 4]
    hi, hj, oi, oj = half[i][:, None], half[j][:, None], origin[i][:, None], origin[j][:, None]
    di, dj = direction[i][:, None], direction[j][:, None]
    medial = safe_div(hi - hj - si * oi + sj * oj, si * di - sj * dj).reshape(-1)
    edges = safe_div(si * hi * di + sj * hj * dj - oi * di - oj * dj, di**2 + dj**2).reshape(-1)
    # Nearest to each corner.
    corners = safe_div(_CORNER_SIGNS @ (half * direction) - origin @ direction, jnp.sum(direction**2))
    candidates = jnp.concatenate([jnp.array([0.0, 1.0]), planes, medial, edges, corners])
    t = jnp.clip(candidates, 0.0, 1.0)
    points = origin[None, :] + t[:, None] * direction[None, :]
    q = jnp.abs(points) - half[None, :]
    values = _norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q, axis=1), 0.0)
    return t[jnp.argmin(values)]


def capsule_box_distance(
    a: Vec3, b: Vec3, radius: jax.Array, rotation: Float[Array, "3 3"], center: Vec3, half: Vec3
) -> jax.Array:
    """Signed distance between a capsule and a box.

    The deepest or nearest point of the axis (:func:`segment_box_parameter`)
    is differentiated as the closed form it is: where the minimum sits on a
    kink (a medial plane inside the box) the envelope theorem does not hold,
    and the parameter's own derivative carries the rest.
    """
    t = segment_box_parameter(a, b, rotation, center, half)
    return point_box_distance(a + t * (b - a), rotation, center, half) - radius


def capsule_halfspace_distance(a: Points, b: Points, radius: jax.Array, normal: Vec3, offset: jax.Array) -> EndValues:
    """Signed distances of both capsule ends to ``normal . x = offset``.

    Two values: the minimum over the segment is at one of its ends, and two
    smooth rows serve a least-squares solver better than their minimum.
    Ends may be ``[3, ...]`` with trailing batch axes (``[2, ...]`` out), as
    in :func:`capsule_capsule_distance`.
    """
    n = jnp.reshape(normal, normal.shape + (1,) * (jnp.ndim(a) - 1))
    return jnp.stack([_dot(n, a), _dot(n, b)]) - offset - radius


def box_halfspace_distance(
    rotation: Float[Array, "3 3"], center: Vec3, half: Vec3, normal: Vec3, offset: jax.Array
) -> jax.Array:
    """Signed distance between a box and a half-space (exact)."""
    support = jnp.sum(half * jnp.abs(rotation.T @ normal))
    return jnp.dot(normal, center) - offset - support


def box_box_distance(
    rotation1: Float[Array, "3 3"],
    center1: Vec3,
    half1: Vec3,
    rotation2: Float[Array, "3 3"],
    center2: Vec3,
    half2: Vec3,
) -> jax.Array:
    """Smoothed separating-axis signed distance between two boxes (a lower bound)."""
    face_axes = jnp.concatenate([rotation1.T, rotation2.T], axis=0)  # rows: unit axes
    cross = jnp.cross(rotation1.T[:, None, :], rotation2.T[None, :, :]).reshape(9, 3)
    cross_norm = _norm(cross)
    # Parallel edges give a zero cross product: that axis separates nothing new.
    usable = cross_norm > 1e-6
    axes = jnp.concatenate([face_axes, cross / jnp.maximum(cross_norm, 1e-6)[:, None]], axis=0)
    offset = center2 - center1
    gaps = jnp.abs(axes @ offset) - jnp.abs(axes @ rotation1) @ half1 - jnp.abs(axes @ rotation2) @ half2
    gaps = jnp.where(jnp.concatenate([jnp.ones(6, bool), usable]), gaps, -1e3)
    tau = BOX_SMOOTHING
    return tau * jax.nn.logsumexp(gaps / tau) - tau * np.log(15.0)
