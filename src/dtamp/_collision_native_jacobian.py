"""Native (Numba) active-set linearization of a collision family.

The active-set linearization (:func:`dtamp._transcription._active_set_terms`)
differentiates the sample times with a violated row and adds their rows of
the cubic penalty to the cost, ``J^T r`` and ``J^T J``. In JAX that is
:meth:`dtamp.terms.collision._FamilySpec.linearize` under ``vmap``, chunk by
chunk, then the penalty's scaling, the violated rows' blocks of ``J^T J``
and their scatter: hundreds of small XLA operations per chunk. Here one call
does the whole family (``ResidualFamily.batch_accumulate``), with the same
formulas:

* the sources' world geometry and its Jacobian over their configurations:
  robots by forward kinematics (:func:`dtamp._collision_native.forward`),
  columns ``a_k x (p - o_k)`` (revolute) or ``a_k`` (prismatic) for points,
  ``[a_k]_x R`` for box rotations; objects by Rodrigues' formula and its
  derivative (the Taylor branch of :func:`dtamp._rotations.rotvec_to_matrix`
  below its small angle); obstacles constant;
* each pair's gradient with respect to the geometry values it reads, in
  closed form: capsule pairs by the envelope theorem (as
  :func:`dtamp.terms.collision._cc_gradient`), capsule-box through the
  selected candidate ``t*`` of the 43 and its own derivative (as forward
  mode through :func:`dtamp._collision.capsule_box_distance`), box-box by
  the softmax of the separating axes' gaps and the derivatives of the
  (normalized cross-product) axes, the half-space pairs trivially;
* the hand switch ``prod S(w_m)`` with its derivative;
* the chain to the instance's variables, in reduced form: every column of
  an instance's block is a Hermite weight of its sample time (or 1, for a
  switch weight) times one of the few configuration coordinates of its
  sources, so a row is its gradient ``g`` over those coordinates, the
  instance's ``J^T J`` block is the weights' outer product times
  ``sum s^2 g g^T`` (``s`` the penalty's slope) and ``J^T r`` likewise: a
  15 x 15 sum per row instead of a 60 x 60 one.

Rows are culled as in the cost kernels (:mod:`dtamp._collision_native`):
a pair whose lower bound clears the margin, and a hand's pair whose switch
is 0, is satisfied; only the rows below zero are differentiated, which is
all the cubic penalty reads.

The target ``dtamp_family_linearization`` takes

0. ``x`` [N]: the variables; 1. ``indices`` [I, L] int32: each instance's;
2. ``violated`` [I] int32: the instances to linearize (nonzero);
3. ``s`` [I]: their sample times in the segment;
4. ``mounts`` [I, 32]: the mount (4x4 row-major) of the family's first and
   second robot;
5. ``fixed`` [I, G]: the geometry of the constant sources (obstacles), any
   values elsewhere;
6. ``sources`` [S, 6] int32: kind (0 the first robot, 1 the second, 2 an
   object, 3 constant), first and last gathered variable, offset in G,
   capsules, boxes;
7-9. the first robot's ``joints``, ``capsules`` and ``boxes``
   (:func:`dtamp._collision_native.robot_table_inputs`); 10-12. the second's;
13. ``gather`` [P, 24] int32 and 14. ``constants`` [P, 6], padded;
15. ``pairs`` [P, 3] int32: kernel index in ``KERNELS``, first row, 1 if
    switched;
16. ``settings`` [5]: segment duration, margin, number of switch weights
    (the last gathered variables), the penalty's scale ``sqrt(weight mu)``,
    instances per run of ``targets``;
17. ``targets`` [runs, K] int32: where each run's kept block entries go in
    ``hess``; 18. ``keep`` [K] int32: those entries (flat, in L x L);
19. ``grad`` [N] and 20. ``hess`` [nnz + 1], aliased to the first two results;

and returns ``grad`` and ``hess`` with the family added, and [cost,
largest violation].
"""

from __future__ import annotations

import math

import numpy as np
from numba import cfunc, njit

from dtamp._collision_native import (
    _SIGNATURE,
    _TINY,
    LINEARIZATION_TARGET,
    _bb,
    _bb_bound,
    _bf,
    _box_local,
    _cb,
    _cb_bound,
    _cc,
    _clip01,
    _matmul3,
    _safe_div,
    bb_gaps,
    cc_bound,
    cc_closest,
    forward,
    hermite_weights,
    primitives,
    row_into,
)
from dtamp._native import aliased_vector, float64_matrix, float64_vector, int32_matrix, int32_vector, not_executing

__all__ = ["LINEARIZATION_TARGET", "accumulation_handler"]

_EPS = 1e-18
#: dtamp._rotations' small-angle threshold on the squared angle (its Taylor branch below).
_SMALL_ANGLE_SQ = 1e-8
#: dtamp.terms.collision.HAND_CONTACT_WEIGHT
_HAND_CONTACT_WEIGHT = 0.25
#: Geometry values each kernel reads, by its index in ``KERNELS`` (cc, cb, bb, cf, bf).
_READS = (12, 18, 24, 6, 12)


# -- pair gradients ----------------------------------------------------


@njit(cache=True, inline="always")
def _abs_slope(x):
    """The derivative JAX gives ``|x|``: 1 at 0 (either sign), not ``sign(0) = 0``.

    A block lying flat, or axis-aligned with an obstacle, has rows on that
    kink (``|R^T n|`` and the separating axes' projections); the JAX path
    takes this one-sided derivative there, and so must its native twin.
    """
    return 1.0 if x >= 0.0 else -1.0


@njit(cache=True)
def _cc_gradient(v, c, g):
    """Capsule-capsule distance and its gradient over v = a1, b1, a2, b2 (dtamp.terms.collision._cc_gradient)."""
    s, t = cc_closest(v)
    d10, d11, d12 = v[3] - v[0], v[4] - v[1], v[5] - v[2]
    d20, d21, d22 = v[9] - v[6], v[10] - v[7], v[11] - v[8]
    gap = (v[0] + s * d10 - v[6] - t * d20, v[1] + s * d11 - v[7] - t * d21, v[2] + s * d12 - v[8] - t * d22)
    length = math.sqrt(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2] + _EPS)
    for i in range(3):
        n = gap[i] / length
        g[i], g[3 + i], g[6 + i], g[9 + i] = (1.0 - s) * n, s * n, -(1.0 - t) * n, -t * n
    return length - c[0] - c[1]


@njit(cache=True)
def _box_gradient(l0, l1, l2, h0, h1, h2, out):
    """Gradient of the point-box distance over the point's box coordinates (JAX's conventions)."""
    q = (abs(l0) - h0, abs(l1) - h1, abs(l2) - h2)
    local = (l0, l1, l2)
    m0, m1, m2 = max(q[0], 0.0), max(q[1], 0.0), max(q[2], 0.0)
    outside = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + _EPS)
    for i in range(3):
        out[i] = np.sign(local[i]) * max(q[i], 0.0) / outside if q[i] > 0.0 else 0.0
    top = max(max(q[0], q[1]), q[2])
    if top < 0.0:
        ties = 0
        for i in range(3):
            if q[i] == top:
                ties += 1
        for i in range(3):
            if q[i] == top:
                out[i] += _abs_slope(local[i]) / ties


@njit(cache=True)
def _cb_gradient(v, c, g):
    """Capsule-box distance and its gradient over v = a, b, R (row-major), centre (18 values).

    The first best of the 43 candidates of :func:`dtamp._collision_native._cb`,
    differentiated through its closed form (zero for the ends and for a
    clipped candidate).
    """
    value = _cb(v, c)
    h = (c[1], c[2], c[3])
    o = _box_local(v, 6, v[0], v[1], v[2], v[15], v[16], v[17])
    d = _box_local(v, 6, v[3], v[4], v[5], v[0], v[1], v[2])
    # The selected candidate, again, with its derivatives over o and d.
    best, best_t, best_go, best_gd = np.inf, 0.0, np.zeros(3), np.zeros(3)
    go, gd = np.zeros(3), np.zeros(3)
    for k in range(43):
        go[:], gd[:] = 0.0, 0.0
        if k < 2:
            raw = float(k)
        elif k < 11:
            i, which = (k - 2) // 3, (k - 2) % 3
            offset = -h[i] if which == 0 else (h[i] if which == 1 else 0.0)
            raw = _safe_div(offset - o[i], d[i])
            if abs(d[i]) > _TINY:
                go[i], gd[i] = -1.0 / d[i], -raw / d[i]
        elif k < 23:
            pair, m = (k - 11) // 4, (k - 11) % 4
            i, j = (0, 0, 1)[pair], (1, 2, 2)[pair]
            si, sj = (-1.0, -1.0, 1.0, 1.0)[m], (-1.0, 1.0, -1.0, 1.0)[m]
            den = si * d[i] - sj * d[j]
            raw = _safe_div(h[i] - h[j] - si * o[i] + sj * o[j], den)
            if abs(den) > _TINY:
                go[i], go[j], gd[i], gd[j] = -si / den, sj / den, -raw * si / den, raw * sj / den
        elif k < 35:
            pair, m = (k - 23) // 4, (k - 23) % 4
            i, j = (0, 0, 1)[pair], (1, 2, 2)[pair]
            si, sj = (-1.0, -1.0, 1.0, 1.0)[m], (-1.0, 1.0, -1.0, 1.0)[m]
            den = d[i] * d[i] + d[j] * d[j]
            raw = _safe_div(si * h[i] * d[i] + sj * h[j] * d[j] - o[i] * d[i] - o[j] * d[j], den)
            if abs(den) > _TINY:
                go[i], go[j] = -d[i] / den, -d[j] / den
                gd[i] = (si * h[i] - o[i]) / den - 2.0 * raw * d[i] / den
                gd[j] = (sj * h[j] - o[j]) / den - 2.0 * raw * d[j] / den
        else:
            m = k - 35
            signs = (-1.0 if m < 4 else 1.0, -1.0 if m % 4 < 2 else 1.0, -1.0 if m % 2 == 0 else 1.0)
            den = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            num = signs[0] * (h[0] * d[0]) + signs[1] * (h[1] * d[1]) + signs[2] * (h[2] * d[2])
            raw = _safe_div(num - (o[0] * d[0] + o[1] * d[1] + o[2] * d[2]), den)
            if abs(den) > _TINY:
                for i in range(3):
                    go[i] = -d[i] / den
                    gd[i] = (signs[i] * h[i] - o[i]) / den - 2.0 * raw * d[i] / den
        t = _clip01(raw)
        q0, q1, q2 = o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]
        m0, m1, m2 = max(abs(q0) - h[0], 0.0), max(abs(q1) - h[1], 0.0), max(abs(q2) - h[2], 0.0)
        candidate = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + _EPS) + min(
            max(max(abs(q0) - h[0], abs(q1) - h[1]), abs(q2) - h[2]), 0.0
        )
        if candidate < best:
            best, best_t = candidate, t
            inside = 0.0 < raw < 1.0
            for i in range(3):
                best_go[i], best_gd[i] = (go[i], gd[i]) if inside else (0.0, 0.0)
    t = best_t
    p = (v[0] + t * (v[3] - v[0]), v[1] + t * (v[4] - v[1]), v[2] + t * (v[5] - v[2]))
    local = _box_local(v, 6, p[0], p[1], p[2], v[15], v[16], v[17])
    gl = np.empty(3)
    _box_gradient(local[0], local[1], local[2], h[0], h[1], h[2], gl)
    # value = f(local(p(t))): local = R^T (p - c), p = a + t (b - a); t = t(o, d).
    dt = gl[0] * d[0] + gl[1] * d[1] + gl[2] * d[2]
    for i in range(18):
        g[i] = 0.0
    for i in range(3):
        gp = v[6 + 3 * i] * gl[0] + v[7 + 3 * i] * gl[1] + v[8 + 3 * i] * gl[2]
        go_i = dt * (v[6 + 3 * i] * best_go[0] + v[7 + 3 * i] * best_go[1] + v[8 + 3 * i] * best_go[2])
        gd_i = dt * (v[6 + 3 * i] * best_gd[0] + v[7 + 3 * i] * best_gd[1] + v[8 + 3 * i] * best_gd[2])
        g[i] = (1.0 - t) * gp + go_i - gd_i
        g[3 + i] = t * gp + gd_i
        g[15 + i] = -gp - go_i
        for j in range(3):
            g[6 + 3 * i + j] = (
                gl[j] * (p[i] - v[15 + i]) + dt * best_go[j] * (v[i] - v[15 + i]) + dt * best_gd[j] * (v[3 + i] - v[i])
            )
    return value


@njit(cache=True)
def _bb_gradient(v, c, g):
    """Box-box distance and its gradient over v = R1 (row-major), centre 1, R2, centre 2 (24 values)."""
    tau = 5e-4  # dtamp._collision.BOX_SMOOTHING
    axes, norms, usable, gaps = np.empty((15, 3)), np.empty(15), np.empty(15, dtype=np.bool_), np.empty(15)
    top, total = bb_gaps(v, c, axes, norms, usable, gaps)
    value = tau * (math.log(total) + top) - tau * math.log(15.0)
    off = (v[21] - v[9], v[22] - v[10], v[23] - v[11])
    for i in range(24):
        g[i] = 0.0
    ga = np.empty(3)
    for k in range(15):
        if not usable[k]:
            continue
        weight = math.exp(gaps[k] / tau - top) / total
        a = axes[k]
        sign = _abs_slope(a[0] * off[0] + a[1] * off[1] + a[2] * off[2])
        for i in range(3):
            ga[i] = sign * off[i]
            g[21 + i] += weight * sign * a[i]
            g[9 + i] -= weight * sign * a[i]
        for box, base in ((0, 0), (1, 12)):
            for m in range(3):
                col0, col1, col2 = v[base + m], v[base + 3 + m], v[base + 6 + m]
                sm = _abs_slope(a[0] * col0 + a[1] * col1 + a[2] * col2) * c[3 * box + m]
                ga[0] -= sm * col0
                ga[1] -= sm * col1
                ga[2] -= sm * col2
                for i in range(3):
                    g[base + 3 * i + m] -= weight * sm * a[i]
        if k < 6:  # a face normal: column k % 3 of R1 or R2
            base, col = (0, k) if k < 3 else (12, k - 3)
            for i in range(3):
                g[base + 3 * i + col] += weight * ga[i]
        else:  # a normalized cross product x / |x| of u = R1[:, i], w = R2[:, j]
            ci, cj = (k - 6) // 3, (k - 6) % 3
            n = norms[k]
            x = (a[0] * n, a[1] * n, a[2] * n)
            xg = (x[0] * ga[0] + x[1] * ga[1] + x[2] * ga[2]) / (n * n * n)
            gx = (weight * (ga[0] / n - x[0] * xg), weight * (ga[1] / n - x[1] * xg), weight * (ga[2] / n - x[2] * xg))
            u = (v[ci], v[3 + ci], v[6 + ci])
            w = (v[12 + cj], v[15 + cj], v[18 + cj])
            # d(u x w) = du x w + u x dw: du gets w x gx, dw gets gx x u.
            g[ci] += w[1] * gx[2] - w[2] * gx[1]
            g[3 + ci] += w[2] * gx[0] - w[0] * gx[2]
            g[6 + ci] += w[0] * gx[1] - w[1] * gx[0]
            g[12 + cj] += gx[1] * u[2] - gx[2] * u[1]
            g[15 + cj] += gx[2] * u[0] - gx[0] * u[2]
            g[18 + cj] += gx[0] * u[1] - gx[1] * u[0]
    return value


@njit(cache=True)
def _bf_gradient(v, c, g):
    """Box-floor distance and its gradient over v = R (row-major), centre (12 values)."""
    for k in range(12):
        g[k] = 0.0
    g[11] = 1.0
    for m in range(3):
        g[6 + m] = -c[m] * _abs_slope(v[6 + m])
    return _bf(v, c)


# -- sources -------------------------------------------------------------


@njit(cache=True)
def _robot_jacobian(rot, pos, axes, origins, joints, capsules, boxes, geometry, offset, jac):
    """Columns of a robot's world geometry over its joints (``_Builder.robot_geometry_jacobian``)."""
    count_c, count_b = capsules.shape[0], boxes.shape[0]
    dof = joints.shape[0]

    def point(row, body):
        for k in range(dof):
            for i in range(3):
                jac[row + i, k] = 0.0
            if k >= body:
                continue
            a = axes[k]
            if joints[k, 16] != 0.0:
                for i in range(3):
                    jac[row + i, k] = a[i]
            else:
                r0 = geometry[row] - origins[k, 0]
                r1 = geometry[row + 1] - origins[k, 1]
                r2 = geometry[row + 2] - origins[k, 2]
                jac[row, k] = a[1] * r2 - a[2] * r1
                jac[row + 1, k] = a[2] * r0 - a[0] * r2
                jac[row + 2, k] = a[0] * r1 - a[1] * r0

    for c in range(count_c):
        body = int(capsules[c, 0])
        point(offset + 3 * c, body)
        point(offset + 3 * (count_c + c), body)
    base = offset + 6 * count_c
    for b in range(count_b):
        body = int(boxes[b, 0])
        row = base + 9 * b
        for k in range(dof):
            revolute = k < body and joints[k, 16] == 0.0
            a = axes[k]
            for j in range(3):
                r0, r1, r2 = geometry[row + j], geometry[row + 3 + j], geometry[row + 6 + j]
                jac[row + j, k] = a[1] * r2 - a[2] * r1 if revolute else 0.0
                jac[row + 3 + j, k] = a[2] * r0 - a[0] * r2 if revolute else 0.0
                jac[row + 6 + j, k] = a[0] * r1 - a[1] * r0 if revolute else 0.0
        point(base + 9 * count_b + 3 * b, body)


@njit(cache=True)
def _object_geometry(pose, geometry, offset, jac):
    """An object's box rotation (Rodrigues) and centre from its pose, and their Jacobian over the pose."""
    r = (pose[3], pose[4], pose[5])
    angle_sq = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if angle_sq < _SMALL_ANGLE_SQ:
        sin_over, cos_over = 1.0 - angle_sq / 6.0, 0.5 - angle_sq / 24.0
        d_sin, d_cos = -1.0 / 6.0, -1.0 / 24.0  # over angle_sq
    else:
        angle = math.sqrt(angle_sq)
        sin, cos = math.sin(angle), math.cos(angle)
        sin_over, cos_over = sin / angle, (1.0 - cos) / angle_sq
        d_sin = (angle * cos - sin) / (2.0 * angle_sq * angle)
        d_cos = sin / (2.0 * angle_sq * angle) - (1.0 - cos) / (angle_sq * angle_sq)
    k = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    kk = np.empty((3, 3))
    _matmul3(k, k, kk)
    for i in range(3):
        for j in range(3):
            geometry[offset + 3 * i + j] = (1.0 if i == j else 0.0) + sin_over * k[i, j] + cos_over * kk[i, j]
        geometry[offset + 9 + i] = pose[i]
    for row in range(12):
        for col in range(6):
            jac[offset + row, col] = 0.0
    for i in range(3):
        jac[offset + 9 + i, i] = 1.0
    dk, dkk, kdk = np.zeros((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for m in range(3):
        dk[:, :] = 0.0
        # d K / d r_m
        if m == 0:
            dk[1, 2], dk[2, 1] = -1.0, 1.0
        elif m == 1:
            dk[0, 2], dk[2, 0] = 1.0, -1.0
        else:
            dk[0, 1], dk[1, 0] = -1.0, 1.0
        _matmul3(dk, k, dkk)
        _matmul3(k, dk, kdk)
        dkk += kdk
        for i in range(3):
            for j in range(3):
                jac[offset + 3 * i + j, 3 + m] = (
                    2.0 * r[m] * (d_sin * k[i, j] + d_cos * kk[i, j]) + sin_over * dk[i, j] + cos_over * dkk[i, j]
                )


# -- the family loop -----------------------------------------------------


@njit(cache=True)
def _hand_switch(w):
    """dtamp.terms.collision.hand_switch and its derivative."""
    u = (0.5 - w) / (0.5 - _HAND_CONTACT_WEIGHT)
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return u * u * (3.0 - 2.0 * u), -(6.0 * u - 6.0 * u * u) / (0.5 - _HAND_CONTACT_WEIGHT)


@njit(cache=True)
def _accumulation_loop(
    x, indices, violated, s_values, mounts, fixed, sources, joints_a, capsules_a, boxes_a, joints_b, capsules_b,
    boxes_b, gather, constants, pairs, settings, targets, keep, grad, hess, stats,
):  # fmt: skip
    """A family's active-set linearization, added into ``grad`` and ``hess`` (see the module's docstring)."""
    h, margin, switch_weights = settings[0], settings[1], int(settings[2])
    scale, run = settings[3], int(settings[4])
    instances, width = indices.shape
    size = fixed.shape[1]
    count_sources = sources.shape[0]
    # Each source's configuration, then the switch weights: the reduced
    # coordinates a row's Jacobian is a combination of. Column ``col`` of the
    # instance's block is ``factor[col]`` (a Hermite weight, or 1 for a
    # switch weight) times reduced coordinate ``coordinate[col]``.
    dims = np.zeros(count_sources, dtype=np.int64)
    first = np.zeros(count_sources, dtype=np.int64)
    owner = np.zeros(size, dtype=np.int64)
    reduced = 0
    for n in range(count_sources):
        lo, hi, offset = sources[n, 1], sources[n, 2], sources[n, 3]
        dims[n] = (hi - lo) // 4 if sources[n, 0] != 3 else 0
        first[n] = reduced
        reduced += dims[n]
        end = offset + 6 * sources[n, 4] + 12 * sources[n, 5]
        for i in range(offset, end):
            owner[i] = n
    switch_first = reduced
    reduced += switch_weights
    coordinate = np.full(width, -1, dtype=np.int64)
    node_of = np.full(width, 4, dtype=np.int64)  # 4: weight 1
    for n in range(count_sources):
        lo = sources[n, 1]
        for node in range(4):
            for j in range(dims[n]):
                coordinate[lo + node * dims[n] + j] = first[n] + j
                node_of[lo + node * dims[n] + j] = node
    for m in range(switch_weights):
        coordinate[width - switch_weights + m] = switch_first + m
    entries = keep.shape[0]
    row_of, col_of = np.empty(entries, dtype=np.int64), np.empty(entries, dtype=np.int64)
    for e in range(entries):
        row_of[e], col_of[e] = keep[e] // width, keep[e] % width
    depth = max(1, dims.max())
    local = np.empty(width)
    geometry = np.empty(size)
    geometry_jac = np.zeros((size, depth))
    config = np.empty(depth)
    frames = max(joints_a.shape[0], joints_b.shape[0]) + 1
    rot, pos = np.empty((frames, 3, 3)), np.empty((frames, 3))
    axes, origins = np.empty((frames, 3)), np.empty((frames, 3))
    v, pair_grad, con = np.empty(24), np.empty(24), np.empty(constants.shape[1])
    row_grad = np.empty(max(1, reduced))
    normal = np.zeros((max(1, reduced), max(1, reduced)))
    rhs = np.zeros(max(1, reduced))
    factor_grad = np.empty(max(1, switch_weights))
    column_factor = np.empty(width)
    cost, worst = 0.0, 0.0
    for c in range(instances):
        if violated[c] == 0:
            continue
        for col in range(width):
            local[col] = x[indices[c, col]]
        w = hermite_weights(s_values[c], h)
        geometry[:] = fixed[c]
        for n in range(count_sources):
            kind, lo, dim, offset = sources[n, 0], sources[n, 1], dims[n], sources[n, 3]
            if kind == 3:
                continue
            for j in range(dim):
                config[j] = w[0] * local[lo + j] + w[1] * local[lo + dim + j] + w[2] * local[lo + 2 * dim + j]
                config[j] += w[3] * local[lo + 3 * dim + j]
            if kind == 2:
                _object_geometry(config, geometry, offset, geometry_jac)
                continue
            joints, capsules, boxes = (joints_a, capsules_a, boxes_a) if kind == 0 else (joints_b, capsules_b, boxes_b)
            forward(config, mounts[c, 16 * kind : 16 * kind + 16], joints, rot, pos, axes, origins)
            primitives(rot, pos, capsules, boxes, geometry[offset:])
            _robot_jacobian(rot, pos, axes, origins, joints, capsules, boxes, geometry, offset, geometry_jac)
        factor = 1.0
        if switch_weights:
            factor_grad[:] = 1.0
            for m in range(switch_weights):
                value, slope = _hand_switch(local[width - switch_weights + m])
                factor *= value
                for n in range(switch_weights):
                    factor_grad[n] *= slope if n == m else value
        normal[:, :] = 0.0
        rhs[:] = 0.0
        any_row = False
        for p in range(pairs.shape[0]):
            kernel, switched = pairs[p, 0], pairs[p, 2] != 0
            if switched and factor == 0.0:
                continue  # the row is 0: satisfied
            row_into(constants, p, con)
            count = _READS[kernel]
            for k in range(count):
                v[k] = geometry[gather[p, k]]
            row_scale = factor if switched else 1.0
            raw = 0.0
            for end in range(2 if kernel == 3 else 1):
                if kernel == 3:  # capsule-floor: both ends, two rows
                    d = v[2 + 3 * end] - con[1] - con[0] - margin
                    if not d < 0.0:
                        if d != d:
                            cost, worst = math.nan, math.nan
                        continue
                    pair_grad[:count] = 0.0
                    pair_grad[2 + 3 * end] = 1.0
                else:
                    # The cost kernels' bounds: a pair they clear is satisfied.
                    if kernel == 0:
                        lower = cc_bound(v, con, margin)
                    elif kernel == 1:
                        lower = _cb_bound(v, con)
                    elif kernel == 2:
                        lower = _bb_bound(v, con)
                    else:
                        lower = -np.inf
                    if lower > margin + 1e-6:
                        continue
                    if kernel == 0:
                        raw = _cc(v, con) - margin
                    elif kernel == 1:
                        raw = _cb(v, con) - margin
                    elif kernel == 2:
                        raw = _bb(v, con) - margin
                    else:
                        raw = _bf(v, con) - margin
                    d = row_scale * raw
                    if not d < 0.0:
                        if d != d:  # a non-finite row makes the cost non-finite, as in the JAX path
                            cost, worst = math.nan, math.nan
                        continue
                    if kernel == 0:
                        _cc_gradient(v, con, pair_grad)
                    elif kernel == 1:
                        _cb_gradient(v, con, pair_grad)
                    elif kernel == 2:
                        _bb_gradient(v, con, pair_grad)
                    else:
                        _bf_gradient(v, con, pair_grad)
                    for k in range(count):
                        pair_grad[k] *= row_scale
                _reduce(pair_grad, count, gather[p], owner, sources, first, dims, geometry_jac, row_grad, reduced)
                if switched and kernel != 3:
                    for m in range(switch_weights):
                        row_grad[switch_first + m] = raw * factor_grad[m]
                # The cubic penalty's row: r = scale v^1.5, dr/dc = -1.5 scale v^0.5.
                violation = -d
                worst = max(worst, violation)
                residual = scale * violation * math.sqrt(violation)
                slope = -1.5 * scale * math.sqrt(violation)
                cost += residual * residual
                for a in range(reduced):
                    ga = slope * row_grad[a]
                    if ga == 0.0:
                        continue
                    rhs[a] += residual * ga
                    for b in range(reduced):
                        normal[a, b] += ga * slope * row_grad[b]
                any_row = True
        if not any_row:
            continue
        column_factor[:] = 1.0
        for col in range(width):
            if node_of[col] < 4:
                column_factor[col] = w[node_of[col]]
        for col in range(width):
            a = coordinate[col]
            if a >= 0 and rhs[a] != 0.0:
                grad[indices[c, col]] += column_factor[col] * rhs[a]
        target = targets[c // run]
        for e in range(entries):
            a, b = coordinate[row_of[e]], coordinate[col_of[e]]
            if a >= 0 and b >= 0:
                hess[target[e]] += column_factor[row_of[e]] * column_factor[col_of[e]] * normal[a, b]
    stats[0], stats[1] = cost, worst


@njit(cache=True)
def _reduce(pair_grad, count, gathered, owner, sources, first, dims, geometry_jac, row_grad, reduced):
    """A row's gradient over the reduced coordinates: the pair gradient x the geometry Jacobian."""
    row_grad[:reduced] = 0.0
    for k in range(count):
        g = gathered[k]
        n = owner[g]
        if sources[n, 0] == 3 or pair_grad[k] == 0.0:
            continue
        for j in range(dims[n]):
            row_grad[first[n] + j] += pair_grad[k] * geometry_jac[g, j]


@cfunc(_SIGNATURE, cache=True)
def accumulation_handler(frame):
    if not_executing(frame):
        return 0
    # The gradient and J^T J come in as arguments 19 and 20, aliased to the results.
    grad, hess = aliased_vector(frame, 19, 0), aliased_vector(frame, 20, 1)
    _accumulation_loop(
        float64_vector(frame, 0, False),
        int32_matrix(frame, 1),
        int32_vector(frame, 2),
        float64_vector(frame, 3, False),
        float64_matrix(frame, 4, False),
        float64_matrix(frame, 5, False),
        int32_matrix(frame, 6),
        float64_matrix(frame, 7, False),
        float64_matrix(frame, 8, False),
        float64_matrix(frame, 9, False),
        float64_matrix(frame, 10, False),
        float64_matrix(frame, 11, False),
        float64_matrix(frame, 12, False),
        int32_matrix(frame, 13),
        float64_matrix(frame, 14, False),
        int32_matrix(frame, 15),
        float64_vector(frame, 16, False),
        int32_matrix(frame, 17),
        int32_vector(frame, 18),
        grad,
        hess,
        float64_vector(frame, 2, True),
    )
    return 0
