"""Native (Numba) collision distances of whole families, for the cost evaluation.

The same distances as :mod:`dtamp._collision` and the bounds of
:mod:`dtamp.terms.collision`'s broad phase, operation for operation, as one
loop over every sample time x pair of a family, called from the cost kernels
through XLA's FFI (:mod:`dtamp._native`). In XLA the broad phase and the 43
candidates of a capsule-box distance are hundreds of small operations per
family, run at about a microsecond each; here one call does them all. Their
derivatives, for the linearization, are in :mod:`dtamp._collision_native_jacobian`.

The target ``dtamp_pair_values`` takes

0. ``geometry`` [I, G]: the family's world geometry per sample time;
1. ``gather`` [P, k] int32: each pair's geometry values;
2. ``constants`` [P, c]: radii, half extents, floor heights;
3. ``switched`` [P] int32: the pair is a hand's, switched off with ``factor``;
4. ``factor`` [I]: the hand switch per sample time;
5. ``settings`` [3]: the threshold (the family's margin), 1 to cull, and
   the kernel's index in :data:`KERNELS`;

and returns the distances [I, P] ([I, 2P] for capsule-floor pairs, both
ends of each). When culling (:func:`dtamp.terms.collision._culled_distances`),
a pair whose switch is 0 gets the threshold, a pair whose bound clears the
threshold by 1e-6 gets the bound, and only the others are computed exactly.
Capsule pairs are always culled, by the distance of the axes' midpoints
less both half lengths (``constants`` has them after the radii) and radii;
the JAX path computes them all exactly, a difference only in rows that are
satisfied either way.

The target ``dtamp_robot_geometry`` computes a robot model's world
geometry at many sample times (:func:`_table_loop`, inputs from
:func:`robot_table_inputs`), the table every collision family of that
model reads.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import cfunc, njit, types

from dtamp import _config, _native
from dtamp._native import float64_matrix, float64_vector, int32_matrix, int32_vector, not_executing

__all__ = [
    "KERNELS",
    "LINEARIZATION_TARGET",
    "PAIR_TARGET",
    "TABLE_TARGET",
    "TARGETS",
    "ensure_registered",
    "robot_table_inputs",
]

#: Kernels with a native loop (all of :data:`dtamp.terms.collision._KERNELS`), in the order
#: of their index in ``settings[2]``.
KERNELS = ("cc", "cb", "bb", "cf", "bf")


#: The FFI target of one kernel's pair distances (the kernel in ``settings[2]``).
PAIR_TARGET = "dtamp_pair_values"
#: The FFI target of a robot model's world geometry at many sample times.
TABLE_TARGET = "dtamp_robot_geometry"
#: The FFI target of a family's values and Jacobians on a chunk of sample times
#: (:mod:`dtamp._collision_native_jacobian`).
LINEARIZATION_TARGET = "dtamp_family_linearization"
#: Every target, which the exported kernels may call.
TARGETS = (PAIR_TARGET, TABLE_TARGET, LINEARIZATION_TARGET)


def robot_table_inputs(model, fitted) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constant ``joints``, ``capsules`` and ``boxes`` arguments of :data:`TABLE_TARGET` for a robot model.

    Args:
        model: The :class:`dtamp._robot.RobotModel`.
        fitted: Its :class:`dtamp._collision_model.CollisionModel`.
    """
    capsules = np.concatenate(
        [np.asarray(fitted.capsule_body, float)[:, None], fitted.capsule_a, fitted.capsule_b], axis=1
    ).reshape(-1, 7)
    boxes = np.concatenate(
        [np.asarray(fitted.box_body, float)[:, None], fitted.box_rotation.reshape(-1, 9), fitted.box_center], axis=1
    ).reshape(-1, 13)
    return joint_rows(model), capsules, boxes


def joint_rows(model) -> np.ndarray:
    """[n, 39] the chain of a :class:`dtamp._robot.RobotModel` as :func:`forward` reads it (see :func:`_table_loop`)."""
    rows = []
    for origin, axis, joint_type in zip(model.joint_origins, model.joint_axes, model.joint_types, strict=True):
        axis = np.asarray(axis, dtype=float)
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        identity = float(np.allclose(origin[:3, :3], np.eye(3)))
        prismatic = float(joint_type == "prismatic")
        rows.append(
            np.concatenate(
                [np.asarray(origin).reshape(-1), [prismatic], axis, [identity], k.reshape(-1), (k @ k).reshape(-1)]
            )
        )
    return np.array(rows, dtype=float).reshape(-1, 39)


@functools.lru_cache(maxsize=1)
def ensure_registered() -> None:
    """Compile (or load from Numba's cache) and register every kernel's handler, once per process."""
    from dtamp import _collision_native_jacobian

    _native.register(PAIR_TARGET, _pair_handler)
    _native.register(TABLE_TARGET, _table_handler)
    _native.register(LINEARIZATION_TARGET, _collision_native_jacobian.accumulation_handler)
    _config.record_native_compiled("collisions")


_TINY = 1e-12
_EPS = 1e-18


@njit(cache=True, inline="always")
def _clip01(x):
    return min(max(x, 0.0), 1.0)


# -- exact distances (dtamp._collision) -------------------------------


@njit(cache=True)
def cc_closest(v):
    """Parameters (s, t) of the closest points of the axes, v = a1, b1, a2, b2 (segment_closest_parameters)."""
    d10, d11, d12 = v[3] - v[0], v[4] - v[1], v[5] - v[2]
    d20, d21, d22 = v[9] - v[6], v[10] - v[7], v[11] - v[8]
    r0, r1, r2 = v[0] - v[6], v[1] - v[7], v[2] - v[8]
    a = d10 * d10 + d11 * d11 + d12 * d12
    e = d20 * d20 + d21 * d21 + d22 * d22
    f = d20 * r0 + d21 * r1 + d22 * r2
    cc = d10 * r0 + d11 * r1 + d12 * r2
    b = d10 * d20 + d11 * d21 + d12 * d22
    denom = a * e - b * b
    safe_a, safe_e = max(a, _TINY), max(e, _TINY)
    s = _clip01((b * f - cc * e) / max(denom, _TINY)) if denom > _TINY * max(a * e, _TINY) else 0.0
    t = (b * s + f) / safe_e
    if t < 0.0:
        s = _clip01(-cc / safe_a)
    elif t > 1.0:
        s = _clip01((b - cc) / safe_a)
    t = _clip01(t)
    point1, point2 = a <= _TINY, e <= _TINY
    if point1:
        s = 0.0
    elif point2:
        s = _clip01(-cc / safe_a)
    if point2:
        t = 0.0
    elif point1:
        t = _clip01(f / safe_e)
    return s, t


@njit(cache=True)
def _cc(v, c):
    """capsule_capsule_distance: v = a1, b1, a2, b2; c = r1, r2."""
    s, t = cc_closest(v)
    g0 = v[0] + s * (v[3] - v[0]) - v[6] - t * (v[9] - v[6])
    g1 = v[1] + s * (v[4] - v[1]) - v[7] - t * (v[10] - v[7])
    g2 = v[2] + s * (v[5] - v[2]) - v[8] - t * (v[11] - v[8])
    return math.sqrt(g0 * g0 + g1 * g1 + g2 * g2 + _EPS) - c[0] - c[1]


@njit(cache=True)
def _box_local(v, r, p0, p1, p2, c0, c1, c2):
    """R^T (p - c) for the row-major rotation at v[r:r + 9]."""
    d0, d1, d2 = p0 - c0, p1 - c1, p2 - c2
    return (
        v[r] * d0 + v[r + 3] * d1 + v[r + 6] * d2,
        v[r + 1] * d0 + v[r + 4] * d1 + v[r + 7] * d2,
        v[r + 2] * d0 + v[r + 5] * d1 + v[r + 8] * d2,
    )


@njit(cache=True)
def _box_value(l0, l1, l2, h0, h1, h2):
    """Signed distance of a point in box coordinates to the box (point_box_distance)."""
    q0, q1, q2 = abs(l0) - h0, abs(l1) - h1, abs(l2) - h2
    m0, m1, m2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
    return math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + _EPS) + min(max(max(q0, q1), q2), 0.0)


@njit(cache=True, inline="always")
def _safe_div(num, den):
    return num / den if abs(den) > _TINY else 0.0


_PAIR_I = np.array([0, 0, 1])
_PAIR_J = np.array([1, 2, 2])
_SIGNS_I = np.array([-1.0, -1.0, 1.0, 1.0])
_SIGNS_J = np.array([-1.0, 1.0, -1.0, 1.0])


@njit(cache=True)
def _cb(v, c):
    """capsule_box_distance: v = a, b, R (row-major), center; c = radius, half extents.

    The 43 candidates of segment_box_parameter in its order (ends, face and
    mid planes, medial planes, edges, corners), the first best one taken.
    """
    h = (c[1], c[2], c[3])
    o = _box_local(v, 6, v[0], v[1], v[2], v[15], v[16], v[17])
    d0, d1, d2 = v[3] - v[0], v[4] - v[1], v[5] - v[2]
    direction = _box_local(v, 6, v[3], v[4], v[5], v[0], v[1], v[2])  # R^T (b - a)
    candidates = np.empty(43)
    candidates[0], candidates[1] = 0.0, 1.0
    n = 2
    for i in range(3):
        for offset in (-h[i], h[i], 0.0):
            candidates[n] = _safe_div(offset - o[i], direction[i])
            n += 1
    for pair in range(3):
        i, j = _PAIR_I[pair], _PAIR_J[pair]
        for k in range(4):
            si, sj = _SIGNS_I[k], _SIGNS_J[k]
            candidates[n] = _safe_div(h[i] - h[j] - si * o[i] + sj * o[j], si * direction[i] - sj * direction[j])
            n += 1
    for pair in range(3):
        i, j = _PAIR_I[pair], _PAIR_J[pair]
        di, dj = direction[i], direction[j]
        for k in range(4):
            si, sj = _SIGNS_I[k], _SIGNS_J[k]
            candidates[n] = _safe_div(si * h[i] * di + sj * h[j] * dj - o[i] * di - o[j] * dj, di * di + dj * dj)
            n += 1
    hd0, hd1, hd2 = h[0] * direction[0], h[1] * direction[1], h[2] * direction[2]
    od = o[0] * direction[0] + o[1] * direction[1] + o[2] * direction[2]
    dd = direction[0] * direction[0] + direction[1] * direction[1] + direction[2] * direction[2]
    for s0 in (-1.0, 1.0):
        for s1 in (-1.0, 1.0):
            for s2 in (-1.0, 1.0):
                candidates[n] = _safe_div(s0 * hd0 + s1 * hd1 + s2 * hd2 - od, dd)
                n += 1
    best, best_t = np.inf, 0.0
    for k in range(43):
        t = _clip01(candidates[k])
        value = _box_value(o[0] + t * direction[0], o[1] + t * direction[1], o[2] + t * direction[2], h[0], h[1], h[2])
        if value < best:
            best, best_t = value, t
    t = best_t
    local = _box_local(v, 6, v[0] + t * d0, v[1] + t * d1, v[2] + t * d2, v[15], v[16], v[17])
    return _box_value(local[0], local[1], local[2], h[0], h[1], h[2]) - c[0]


@njit(cache=True)
def bb_gaps(v, c, axes, norms, usable, gaps):
    """The 15 separating axes of two boxes, their gaps and the log-sum-exp's (top, total).

    ``v`` = R1 (row-major), center1, R2, center2; ``c`` = half extents 1, 2.
    Fills ``axes`` [15, 3] (unit), ``norms`` [15] (the cross products'
    norms, floored at 1e-6; 1 for face axes), ``usable`` and ``gaps`` (-1e3
    where a cross axis is unusable).
    """
    tau = 5e-4  # dtamp._collision.BOX_SMOOTHING
    for k in range(3):
        for m in range(3):
            axes[k, m] = v[3 * m + k]
            axes[3 + k, m] = v[12 + 3 * m + k]
    for k in range(6):
        norms[k], usable[k] = 1.0, True
    for i in range(3):
        for j in range(3):
            u0, u1, u2 = v[i], v[3 + i], v[6 + i]
            w0, w1, w2 = v[12 + j], v[15 + j], v[18 + j]
            x0, x1, x2 = u1 * w2 - u2 * w1, u2 * w0 - u0 * w2, u0 * w1 - u1 * w0
            norm = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2 + _EPS)
            usable[6 + 3 * i + j] = norm > 1e-6
            scale = max(norm, 1e-6)
            norms[6 + 3 * i + j] = scale
            axes[6 + 3 * i + j, 0], axes[6 + 3 * i + j, 1], axes[6 + 3 * i + j, 2] = x0 / scale, x1 / scale, x2 / scale
    off0, off1, off2 = v[21] - v[9], v[22] - v[10], v[23] - v[11]
    for k in range(15):
        a0, a1, a2 = axes[k, 0], axes[k, 1], axes[k, 2]
        gap = abs(a0 * off0 + a1 * off1 + a2 * off2)
        support1 = 0.0
        support2 = 0.0
        for m in range(3):
            support1 += abs(a0 * v[m] + a1 * v[3 + m] + a2 * v[6 + m]) * c[m]
            support2 += abs(a0 * v[12 + m] + a1 * v[15 + m] + a2 * v[18 + m]) * c[3 + m]
        gaps[k] = gap - support1 - support2 if usable[k] else -1e3
    top = -np.inf
    for k in range(15):
        top = max(top, gaps[k] / tau)
    total = 0.0
    for k in range(15):
        total += math.exp(gaps[k] / tau - top)
    return top, total


@njit(cache=True)
def _bb(v, c):
    """box_box_distance: v = R1 (row-major), center1, R2, center2; c = half extents 1, 2."""
    tau = 5e-4  # dtamp._collision.BOX_SMOOTHING
    axes, norms, usable, gaps = np.empty((15, 3)), np.empty(15), np.empty(15, dtype=np.bool_), np.empty(15)
    top, total = bb_gaps(v, c, axes, norms, usable, gaps)
    return tau * (math.log(total) + top) - tau * math.log(15.0)


@njit(cache=True)
def _bf(v, c):
    """box_halfspace_distance with the upward normal: v = R (row-major), center; c = half, floor."""
    support = c[0] * abs(v[6]) + c[1] * abs(v[7]) + c[2] * abs(v[8])
    return v[11] - c[3] - support


# -- broad-phase bounds (dtamp.terms.collision._cb_bound, _bb_bound) --


@njit(cache=True)
def _box_value_batch(v, r, p0, p1, p2, c0, c1, c2, h0, h1, h2):
    """point_box_distance_batch: the distance of point p to the box (rotation at v[r:r + 9], centre c)."""
    l0, l1, l2 = _box_local(v, r, p0, p1, p2, c0, c1, c2)
    return _box_value(l0, l1, l2, h0, h1, h2)


@njit(cache=True)
def _cb_bound(v, c):
    a0, a1, a2, b0, b1, b2 = v[0], v[1], v[2], v[3], v[4], v[5]
    p0, p1, p2 = v[15], v[16], v[17]
    ab0, ab1, ab2 = b0 - a0, b1 - a1, b2 - a2
    t = _clip01(((p0 - a0) * ab0 + (p1 - a1) * ab1 + (p2 - a2) * ab2) / (ab0 * ab0 + ab1 * ab1 + ab2 * ab2 + _EPS))
    e0, e1, e2 = p0 - (a0 + t * ab0), p1 - (a1 + t * ab1), p2 - (a2 + t * ab2)
    half = math.sqrt(c[1] * c[1] + c[2] * c[2] + c[3] * c[3])
    sphere = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + _EPS) - half
    midpoint = _box_value_batch(
        v, 6, 0.5 * (a0 + b0), 0.5 * (a1 + b1), 0.5 * (a2 + b2), p0, p1, p2, c[1], c[2], c[3]
    ) - 0.5 * math.sqrt(ab0 * ab0 + ab1 * ab1 + ab2 * ab2)
    return max(sphere, midpoint) - c[0]


@njit(cache=True)
def _bb_bound(v, c):
    half1 = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    half2 = math.sqrt(c[3] * c[3] + c[4] * c[4] + c[5] * c[5])
    first = _box_value_batch(v, 12, v[9], v[10], v[11], v[21], v[22], v[23], c[3], c[4], c[5]) - half1
    second = _box_value_batch(v, 0, v[21], v[22], v[23], v[9], v[10], v[11], c[0], c[1], c[2]) - half2
    return max(first, second)


# -- family loops ------------------------------------------------------


@njit(cache=True)
def _gather(geometry, i, gather, p, v):
    for k in range(gather.shape[1]):
        v[k] = geometry[i, gather[p, k]]


@njit(cache=True, inline="always")
def row_into(table, p, out):
    """Row ``p`` of ``table`` copied into ``out``.

    In a loop over pairs, ``table[p]`` makes a new array view each time,
    with a reference count taken and dropped: measured as 40% of the
    capsule-pair loop, whose culled pairs otherwise cost a dozen flops.
    """
    for k in range(table.shape[1]):
        out[k] = table[p, k]


@njit(cache=True)
def cc_bound(v, c, threshold):
    """The capsules' distance bound where it clears ``threshold`` by 1e-6, else -inf.

    The distance of the axes' midpoints less both half lengths (``c`` after
    the radii) and the radii.
    """
    m0 = 0.5 * (v[0] + v[3]) - 0.5 * (v[6] + v[9])
    m1 = 0.5 * (v[1] + v[4]) - 0.5 * (v[7] + v[10])
    m2 = 0.5 * (v[2] + v[5]) - 0.5 * (v[8] + v[11])
    reach = threshold + 1e-6 + c[0] + c[1] + c[2] + c[3]
    squared = m0 * m0 + m1 * m1 + m2 * m2
    if squared > reach * reach:
        lower = math.sqrt(squared) - c[2] - c[3] - c[0] - c[1]
        if lower > threshold + 1e-6:
            return lower
    return -np.inf


@njit(cache=True)
def _cc_loop(geometry, gather, constants, settings, out):
    """Capsule pairs; culled by the distance of the axes' midpoints less both half lengths.

    ``constants`` per pair: the radii, then the half lengths of the axes.
    """
    threshold, cull = settings[0], settings[1] != 0.0
    count = gather.shape[0]
    v = np.empty(gather.shape[1])
    # The capsules the pairs read (known by their end points' first geometry
    # index): their midpoints once per instance, not once per pair.
    ends = np.empty((2 * count, 2), dtype=np.int64)
    slot = np.empty((count, 2), dtype=np.int64)
    known = 0
    for p in range(count):
        for side in range(2):
            a, b = gather[p, 6 * side], gather[p, 6 * side + 3]
            found = -1
            for k in range(known):
                if ends[k, 0] == a and ends[k, 1] == b:
                    found = k
                    break
            if found < 0:
                ends[known, 0], ends[known, 1] = a, b
                found = known
                known += 1
            slot[p, side] = found
    reach = np.empty(count)
    for p in range(count):
        reach[p] = threshold + 1e-6 + constants[p, 0] + constants[p, 1] + constants[p, 2] + constants[p, 3]
    middle = np.empty((known, 3))
    c = np.empty(constants.shape[1])
    for i in range(geometry.shape[0]):
        if cull:
            for k in range(known):
                for j in range(3):
                    middle[k, j] = 0.5 * (geometry[i, ends[k, 0] + j] + geometry[i, ends[k, 1] + j])
        for p in range(count):
            if cull:
                # cc_bound, from the shared midpoints (the same operations).
                first, second = slot[p, 0], slot[p, 1]
                m0 = middle[first, 0] - middle[second, 0]
                m1 = middle[first, 1] - middle[second, 1]
                m2 = middle[first, 2] - middle[second, 2]
                squared = m0 * m0 + m1 * m1 + m2 * m2
                if squared > reach[p] * reach[p]:
                    lower = math.sqrt(squared) - constants[p, 2] - constants[p, 3] - constants[p, 0] - constants[p, 1]
                    if lower > threshold + 1e-6:
                        out[i, p] = lower
                        continue
            row_into(constants, p, c)
            _gather(geometry, i, gather, p, v)
            out[i, p] = _cc(v, c)


@njit(cache=True)
def _cf_loop(geometry, gather, constants, out):
    # capsule_halfspace_distance with the upward normal: both ends' heights.
    for i in range(geometry.shape[0]):
        for p in range(gather.shape[0]):
            out[i, 2 * p] = geometry[i, gather[p, 2]] - constants[p, 1] - constants[p, 0]
            out[i, 2 * p + 1] = geometry[i, gather[p, 5]] - constants[p, 1] - constants[p, 0]


@njit(cache=True)
def _bf_loop(geometry, gather, constants, out):
    v, c = np.empty(gather.shape[1]), np.empty(constants.shape[1])
    for i in range(geometry.shape[0]):
        for p in range(gather.shape[0]):
            row_into(constants, p, c)
            _gather(geometry, i, gather, p, v)
            out[i, p] = _bf(v, c)


@njit(cache=True)
def _culled_loop(boxes, geometry, gather, constants, switched, factor, settings, out):
    # boxes: box-box pairs (else capsule-box); a flag, not a function argument,
    # so that Numba can cache the handlers.
    threshold, cull = settings[0], settings[1] != 0.0
    v, c = np.empty(gather.shape[1]), np.empty(constants.shape[1])
    for i in range(geometry.shape[0]):
        for p in range(gather.shape[0]):
            if cull and switched[p] != 0 and factor[i] == 0.0:
                out[i, p] = threshold
                continue
            row_into(constants, p, c)
            _gather(geometry, i, gather, p, v)
            if cull:
                lower = _bb_bound(v, c) if boxes else _cb_bound(v, c)
                if lower > threshold + 1e-6:
                    out[i, p] = lower
                    continue
            out[i, p] = _bb(v, c) if boxes else _cb(v, c)


# -- robot geometry tables (dtamp.terms.collision._Builder.robot_table) --


@njit(cache=True)
def _matmul3(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True)
def hermite_weights(s, h):
    """Hermite value weights of a segment's rows [a, va, b, vb] at ``s`` (dtamp._hermite.node_weights)."""
    s2 = s * s
    s3 = s2 * s
    return 2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h, -2 * s3 + 3 * s2, (s3 - s2) * h


@njit(cache=True)
def forward(q, mount, joints, rot, pos, axes, origins):
    """Body frames ``rot`` [n + 1, 3, 3], ``pos`` [n + 1, 3] of a chain at joints ``q`` (``RobotModel._chain``),
    and every joint's world axis and origin ([n, 3] each). ``mount``: 4x4 row-major;
    ``joints`` as in :func:`_table_loop`.

    The frame is carried in scalars: array slices and copies per joint made this several times slower.
    """
    r00, r01, r02, p0 = mount[0], mount[1], mount[2], mount[3]
    r10, r11, r12, p1 = mount[4], mount[5], mount[6], mount[7]
    r20, r21, r22, p2 = mount[8], mount[9], mount[10], mount[11]
    rot[0, 0, 0], rot[0, 0, 1], rot[0, 0, 2] = r00, r01, r02
    rot[0, 1, 0], rot[0, 1, 1], rot[0, 1, 2] = r10, r11, r12
    rot[0, 2, 0], rot[0, 2, 1], rot[0, 2, 2] = r20, r21, r22
    pos[0, 0], pos[0, 1], pos[0, 2] = p0, p1, p2
    for k in range(joints.shape[0]):
        o3, o7, o11 = joints[k, 3], joints[k, 7], joints[k, 11]
        p0 += r00 * o3 + r01 * o7 + r02 * o11
        p1 += r10 * o3 + r11 * o7 + r12 * o11
        p2 += r20 * o3 + r21 * o7 + r22 * o11
        if joints[k, 20] == 0.0:  # the origin turns the frame
            a00, a01, a02 = joints[k, 0], joints[k, 1], joints[k, 2]
            a10, a11, a12 = joints[k, 4], joints[k, 5], joints[k, 6]
            a20, a21, a22 = joints[k, 8], joints[k, 9], joints[k, 10]
            r00, r01, r02 = (
                r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21, r00 * a02 + r01 * a12 + r02 * a22
            )  # fmt: skip
            r10, r11, r12 = (
                r10 * a00 + r11 * a10 + r12 * a20, r10 * a01 + r11 * a11 + r12 * a21, r10 * a02 + r11 * a12 + r12 * a22
            )  # fmt: skip
            r20, r21, r22 = (
                r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21, r20 * a02 + r21 * a12 + r22 * a22
            )  # fmt: skip
        u0, u1, u2 = joints[k, 17], joints[k, 18], joints[k, 19]
        x0 = r00 * u0 + r01 * u1 + r02 * u2
        x1 = r10 * u0 + r11 * u1 + r12 * u2
        x2 = r20 * u0 + r21 * u1 + r22 * u2
        axes[k, 0], axes[k, 1], axes[k, 2] = x0, x1, x2
        origins[k, 0], origins[k, 1], origins[k, 2] = p0, p1, p2
        if joints[k, 16] != 0.0:  # prismatic: slide along the world axis
            p0 += x0 * q[k]
            p1 += x1 * q[k]
            p2 += x2 * q[k]
        else:  # rot @ (I + sin q K + (1 - cos q) K^2)
            sin, cos1 = math.sin(q[k]), 1.0 - math.cos(q[k])
            t00 = 1.0 + sin * joints[k, 21] + cos1 * joints[k, 30]
            t01 = sin * joints[k, 22] + cos1 * joints[k, 31]
            t02 = sin * joints[k, 23] + cos1 * joints[k, 32]
            t10 = sin * joints[k, 24] + cos1 * joints[k, 33]
            t11 = 1.0 + sin * joints[k, 25] + cos1 * joints[k, 34]
            t12 = sin * joints[k, 26] + cos1 * joints[k, 35]
            t20 = sin * joints[k, 27] + cos1 * joints[k, 36]
            t21 = sin * joints[k, 28] + cos1 * joints[k, 37]
            t22 = 1.0 + sin * joints[k, 29] + cos1 * joints[k, 38]
            r00, r01, r02 = (
                r00 * t00 + r01 * t10 + r02 * t20, r00 * t01 + r01 * t11 + r02 * t21, r00 * t02 + r01 * t12 + r02 * t22
            )  # fmt: skip
            r10, r11, r12 = (
                r10 * t00 + r11 * t10 + r12 * t20, r10 * t01 + r11 * t11 + r12 * t21, r10 * t02 + r11 * t12 + r12 * t22
            )  # fmt: skip
            r20, r21, r22 = (
                r20 * t00 + r21 * t10 + r22 * t20, r20 * t01 + r21 * t11 + r22 * t21, r20 * t02 + r21 * t12 + r22 * t22
            )  # fmt: skip
        rot[k + 1, 0, 0], rot[k + 1, 0, 1], rot[k + 1, 0, 2] = r00, r01, r02
        rot[k + 1, 1, 0], rot[k + 1, 1, 1], rot[k + 1, 1, 2] = r10, r11, r12
        rot[k + 1, 2, 0], rot[k + 1, 2, 1], rot[k + 1, 2, 2] = r20, r21, r22
        pos[k + 1, 0], pos[k + 1, 1], pos[k + 1, 2] = p0, p1, p2


@njit(cache=True)
def primitives(rot, pos, capsules, boxes, g):
    """A robot's flat world geometry ``g`` (``_Builder.robot_geometry``) from its body frames."""
    count_c, count_b = capsules.shape[0], boxes.shape[0]
    for c in range(count_c):
        body = int(capsules[c, 0])
        for i in range(3):
            r0, r1, r2 = rot[body, i, 0], rot[body, i, 1], rot[body, i, 2]
            g[3 * c + i] = r0 * capsules[c, 1] + r1 * capsules[c, 2] + r2 * capsules[c, 3] + pos[body, i]
            g[3 * (count_c + c) + i] = r0 * capsules[c, 4] + r1 * capsules[c, 5] + r2 * capsules[c, 6] + pos[body, i]
    base = 6 * count_c
    for b in range(count_b):
        body = int(boxes[b, 0])
        for i in range(3):
            r0, r1, r2 = rot[body, i, 0], rot[body, i, 1], rot[body, i, 2]
            for j in range(3):
                g[base + 9 * b + 3 * i + j] = r0 * boxes[b, 1 + j] + r1 * boxes[b, 4 + j] + r2 * boxes[b, 7 + j]
            g[base + 9 * count_b + 3 * b + i] = r0 * boxes[b, 10] + r1 * boxes[b, 11] + r2 * boxes[b, 12] + pos[body, i]


@njit(cache=True)
def _table_loop(local, s_values, mounts, joints, capsules, boxes, settings, out):
    """World geometry of one robot model at each row's sample time (``_Builder.robot_geometry``).

    ``joints`` [n, 39] per joint: its origin (4x4 row-major), 1 if
    prismatic, the axis, 1 if the origin's rotation is the identity, and
    the axis's cross-product matrix K and K @ K (row-major, from NumPy, as
    :func:`dtamp._robot._rotate_about` bakes them in). ``capsules`` [C, 7]:
    body, end points a and b in its frame; ``boxes`` [B, 13]: body,
    rotation (row-major), centre. ``settings``: the segment duration.
    """
    h, dof = settings[0], joints.shape[0]
    q = np.empty(dof)
    rot = np.empty((dof + 1, 3, 3))
    pos = np.empty((dof + 1, 3))
    axes, origins = np.empty((dof, 3)), np.empty((dof, 3))
    for row in range(local.shape[0]):
        w0, w1, w2, w3 = hermite_weights(s_values[row], h)
        for j in range(dof):
            q[j] = w0 * local[row, j] + w1 * local[row, dof + j] + w2 * local[row, 2 * dof + j]
            q[j] += w3 * local[row, 3 * dof + j]
        forward(q, mounts[row], joints, rot, pos, axes, origins)
        primitives(rot, pos, capsules, boxes, out[row])


_SIGNATURE = types.int64(types.int64)


@cfunc(_SIGNATURE, cache=True)
def _table_handler(frame):
    if not_executing(frame):
        return 0
    _table_loop(
        float64_matrix(frame, 0, False),
        float64_vector(frame, 1, False),
        float64_matrix(frame, 2, False),
        float64_matrix(frame, 3, False),
        float64_matrix(frame, 4, False),
        float64_matrix(frame, 5, False),
        float64_vector(frame, 6, False),
        float64_matrix(frame, 0, True),
    )
    return 0


@njit(cache=True)
def _pair_loop(geometry, gather, constants, switched, factor, settings, out):
    kind = int(settings[2])  # the kernel's index in KERNELS
    if kind == 0:
        _cc_loop(geometry, gather, constants, settings, out)
    elif kind == 1 or kind == 2:
        _culled_loop(kind == 2, geometry, gather, constants, switched, factor, settings, out)
    elif kind == 3:
        _cf_loop(geometry, gather, constants, out)
    else:
        _bf_loop(geometry, gather, constants, out)


@cfunc(_SIGNATURE, cache=True)
def _pair_handler(frame):
    if not_executing(frame):
        return 0
    _pair_loop(
        float64_matrix(frame, 0, False),
        int32_matrix(frame, 1),
        float64_matrix(frame, 2, False),
        int32_vector(frame, 3),
        float64_vector(frame, 4, False),
        float64_vector(frame, 5, False),
        float64_matrix(frame, 0, True),
    )
    return 0
