"""Native (Numba) kinematic families: values and Jacobians of whole families.

The position (3) and velocity (4) constraints and the end-effector velocity
objective, with the same formulas as :mod:`dtamp.terms.grasp` and
:mod:`dtamp.terms.motion` (whose JAX code stays the reference these are
tested against), as one loop over a family's instances,
called from the kernels through XLA's FFI (:mod:`dtamp._native`). In XLA
each instance is a forward kinematics, the closed-form feature columns of
:mod:`dtamp.terms._kinematics`, a forward-mode derivative of the grasp
target and the Hermite chain: a few hundred small operations per family,
run at about a microsecond each, which made these two families about a
third of a linearization and of a cost evaluation at wall.yaml's solution
(docs/method.md, "Native position and velocity constraints").

Shared pieces:

* forward kinematics and the Hermite value weights of
  :mod:`dtamp._collision_native` (joints as
  :func:`dtamp._collision_native.robot_table_inputs` gives them);
* an object's rotation by Rodrigues' formula ``R = I + A K + B K^2``
  (``K = [r]_x``, ``A = sin t/t``, ``B = (1 - cos t)/t^2`` as functions of
  ``t^2 = r.r``), its derivatives, and for the velocity constraint the
  derivative of ``dR/dt`` with respect to ``r``; below ``t = 1`` the
  coefficients and their derivatives come from their Taylor series (the
  closed forms cancel there), so they are smooth through ``r = 0``.

The target ``dtamp_position_constraint`` takes

0. ``local`` [I, L]: each instance's gathered variables (robot segment,
   object segment, weight, delta, theta, the K gammas);
1. ``s`` [I]; 2. ``mounts`` [I, 16] (row-major); 3. ``grasp_axes`` [I, 9]
   (:func:`dtamp.terms.grasp.grasp_frame_axes`, row-major);
4. ``joints`` [n, 39]; 5. ``tail`` [16]: the last joint's frame to the end
   effector; 6. ``angles`` [max(K, 1)]: the orientations' offsets;
7. ``settings`` [4]: segment duration, the features' orientation length,
   K, 1 to differentiate;

and returns the values [I, 9 max(K, 1)] and, when differentiating, their
Jacobians [I, 9 max(K, 1) L]. The target ``dtamp_velocity_constraint``
takes ``local``, ``s``, ``grasp_axes``, ``mounts`` [I, 16 R] (every robot's,
in the family's order), ``joints`` [sum n, 39] (each group's chain after the
last), ``tails`` [G, 16], ``groups`` [G, 3] int32 (robots, joints, first
joint row), ``angles`` and ``settings``, and returns [I, 9] and [I, 9 L].
The target ``dtamp_ee_velocity`` takes ``local`` (a robot segment), ``s``,
the quadrature ``scale`` [I], ``mounts`` [I, 16], ``joints``, ``tail`` and
``settings`` [2] (segment duration, 1 to differentiate), and returns [I, 3]
and [I, 3 L].
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from numba import cfunc, njit, types

from dtamp import _collision_native, _config, _native
from dtamp._collision_native import forward, hermite_weights
from dtamp._native import float64_matrix, float64_vector, int32_matrix, not_executing

__all__ = [
    "EE_VELOCITY_TARGET",
    "POSITION_TARGET",
    "TARGETS",
    "VELOCITY_TARGET",
    "ee_velocity",
    "ensure_registered",
    "position",
    "rotation_and_rates",
    "velocity",
]

#: The FFI target of a position family's values (and Jacobians).
POSITION_TARGET = "dtamp_position_constraint"
#: The FFI target of the velocity family's values (and Jacobians).
VELOCITY_TARGET = "dtamp_velocity_constraint"
#: The FFI target of an end-effector velocity family's values (and Jacobians).
EE_VELOCITY_TARGET = "dtamp_ee_velocity"
#: Every target of this module, which the exported kernels may call.
TARGETS = (POSITION_TARGET, VELOCITY_TARGET, EE_VELOCITY_TARGET)


@functools.lru_cache(maxsize=1)
def ensure_registered() -> None:
    """Compile (or load from Numba's cache) and register the three handlers, once per process."""
    _native.register(POSITION_TARGET, _position_handler)
    _native.register(VELOCITY_TARGET, _velocity_handler)
    _native.register(EE_VELOCITY_TARGET, _ee_velocity_handler)
    _config.record_native_compiled("kinematics")


def _chain_inputs(model) -> tuple[np.ndarray, np.ndarray]:
    return _collision_native.joint_rows(model), np.asarray(model.tail, dtype=float).reshape(16)


def _call(target, local, rows, linearize, *arguments):
    instances, width = local.shape
    shapes = [jax.ShapeDtypeStruct((instances, rows), local.dtype)]
    if linearize:
        shapes.append(jax.ShapeDtypeStruct((instances, rows * width), local.dtype))
    out = jax.ffi.ffi_call(target, tuple(shapes), vmap_method="sequential")(local, *arguments)
    if linearize:
        return out[0], out[1].reshape(instances, rows, width)
    return out[0]


def position(local, params, model, h: float, length: float, angles: np.ndarray, linearize: bool):
    """A position family's values [I, 9 K'] (and Jacobians [I, 9 K', L] when ``linearize``), K' = max(K, 1).

    Args:
        local: [I, L] gathered variables; params: the family's (``s``, ``mount``, ``axes``).
        model: The group's :class:`dtamp._robot.RobotModel`.
        h: Segment duration; length: the features' orientation length.
        angles: [K] the orientations' offsets (empty: one grasp, no gammas).
    """
    joints, tail = _chain_inputs(model)
    instances = local.shape[0]
    settings = np.array([h, length, len(angles), float(linearize)])
    return _call(
        POSITION_TARGET,
        local,
        9 * max(len(angles), 1),
        linearize,
        params["s"],
        params["mount"].reshape(instances, 16),
        params["axes"].reshape(instances, 9),
        jnp.asarray(joints),
        jnp.asarray(tail),
        jnp.asarray(angles if len(angles) else np.zeros(1)),
        jnp.asarray(settings),
    )


def velocity(local, params, models, h: float, length: float, angles: np.ndarray, linearize: bool):
    """The velocity family's values [I, 9] (and Jacobians [I, 9, L] when ``linearize``).

    Args:
        local: [I, L] gathered variables; params: the family's (``s``, ``axes``, ``mounts`` per group).
        models: Per robot group, its model.
    """
    chains = [_chain_inputs(model) for model in models]
    instances = local.shape[0]
    groups, first = [], 0
    for model, mounts in zip(models, params["mounts"], strict=True):
        groups.append([mounts.shape[1], model.dof, first])
        first += model.dof
    mounts = jnp.concatenate([m.reshape(instances, -1) for m in params["mounts"]], axis=1)
    settings = np.array([h, length, len(angles), float(linearize)])
    return _call(
        VELOCITY_TARGET,
        local,
        9,
        linearize,
        params["s"],
        params["axes"].reshape(instances, 9),
        mounts,
        jnp.asarray(np.concatenate([joints for joints, _ in chains])),
        jnp.asarray(np.stack([tail for _, tail in chains])),
        jnp.asarray(np.array(groups, dtype=np.int32)),
        jnp.asarray(angles if len(angles) else np.zeros(1)),
        jnp.asarray(settings),
    )


def ee_velocity(local, params, model, h: float, linearize: bool):
    """An end-effector velocity family's values [I, 3] (and Jacobians [I, 3, L] when ``linearize``).

    Args:
        local: [I, L] robot segments; params: the family's (``s``, ``scale``, ``mount``).
        model: The group's :class:`dtamp._robot.RobotModel`; h: segment duration.
    """
    joints, tail = _chain_inputs(model)
    instances = local.shape[0]
    return _call(
        EE_VELOCITY_TARGET,
        local,
        3,
        linearize,
        params["s"],
        params["scale"],
        params["mount"].reshape(instances, 16),
        jnp.asarray(joints),
        jnp.asarray(tail),
        jnp.asarray(np.array([h, float(linearize)])),
    )


# -- rotations -----------------------------------------------------------------


@njit(cache=True)
def _rodrigues_coefficients(t, out):
    """``A = sin u/u``, ``B = (1 - cos u)/u^2`` of ``t = u^2`` and their first and second derivatives in t.

    ``out``: A, B, A', B', A'', B''. Series below t = 1 (A = sum (-t)^n/(2n+1)!,
    B = sum (-t)^n/(2n+2)!; 15 terms leave less than 1e-25), closed forms above.
    """
    if t < 1.0:
        for k in range(6):
            out[k] = 0.0
        power, previous, before = 1.0, 0.0, 0.0  # t^n, t^(n-1), t^(n-2)
        odd, even = 1.0, 2.0  # (2n+1)!, (2n+2)!
        sign = 1.0
        for n in range(15):
            a, b = sign / odd, sign / even
            out[0] += a * power
            out[1] += b * power
            out[2] += n * a * previous
            out[3] += n * b * previous
            out[4] += n * (n - 1) * a * before
            out[5] += n * (n - 1) * b * before
            before, previous, power = previous, power, power * t
            odd *= (2 * n + 2) * (2 * n + 3)
            even *= (2 * n + 3) * (2 * n + 4)
            sign = -sign
        return
    u = math.sqrt(t)
    sin, cos = math.sin(u), math.cos(u)
    out[0] = sin / u
    out[1] = (1.0 - cos) / t
    out[2] = (u * cos - sin) / (2.0 * t * u)
    out[3] = (u * sin - 2.0 * (1.0 - cos)) / (2.0 * t * t)
    out[4] = (3.0 * sin - 3.0 * u * cos - t * sin) / (4.0 * t * t * u)
    out[5] = (t * cos - 5.0 * u * sin + 8.0 * (1.0 - cos)) / (4.0 * t * t * t)


@njit(cache=True)
def _skew_entry(v0, v1, v2, i, j):
    """Entry (i, j) of ``[v]_x``."""
    if i == j:
        return 0.0
    if i == 0:
        return -v2 if j == 1 else v1
    if i == 1:
        return v2 if j == 0 else -v0
    return -v1 if j == 0 else v0


@njit(cache=True)
def rotation_and_rates(r, rate, scratch, rot, d_rot, rot_rate, d_rot_rate, level):
    """Rodrigues' rotation of ``r`` and, by ``level``, its derivatives (1), its rate and the rate's derivatives (2).

    With ``K = [r]_x``, ``E_m = [e_m]_x`` and ``S = [rate]_x``, the
    anticommutators are outer products: ``E_m K + K E_m = r e_m^T + e_m r^T - 2 r_m I``,
    ``S K + K S = r rate^T + rate r^T - 2 (r.rate) I`` and
    ``S E_m + E_m S = e_m rate^T + rate e_m^T - 2 rate_m I``.

    Args:
        r: [3] rotation vector; rate: [3] its time derivative (read at level 2).
        scratch: [6] for the coefficients.
        rot: [3, 3] out, ``R``; d_rot: [3, 3, 3] out, ``dR/dr_m`` (m first).
        rot_rate: [3, 3] out, ``dR/dt = sum_m rate_m dR/dr_m``; d_rot_rate: [3, 3, 3] out, ``d(dR/dt)/dr_m``.
    """
    square = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    _rodrigues_coefficients(square, scratch)
    a, b, da, db, dda, ddb = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    for i in range(3):
        for j in range(3):
            k = _skew_entry(r[0], r[1], r[2], i, j)
            kk = r[i] * r[j] - (square if i == j else 0.0)
            rot[i, j] = (1.0 if i == j else 0.0) + a * k + b * kk
            if level == 0:
                continue
            for m in range(3):
                e = _skew_entry(1.0 if m == 0 else 0.0, 1.0 if m == 1 else 0.0, 1.0 if m == 2 else 0.0, i, j)
                ek = (r[i] if m == j else 0.0) + (r[j] if m == i else 0.0) - (2.0 * r[m] if i == j else 0.0)
                d_rot[m, i, j] = 2.0 * r[m] * (da * k + db * kk) + a * e + b * ek
    if level < 2:
        return
    # d/dr_m of dR/dt = 2 (r.rate)(A' K + B' K^2) + A S + B (S K + K S).
    along = r[0] * rate[0] + r[1] * rate[1] + r[2] * rate[2]
    for i in range(3):
        for j in range(3):
            rot_rate[i, j] = rate[0] * d_rot[0, i, j] + rate[1] * d_rot[1, i, j] + rate[2] * d_rot[2, i, j]
            k = _skew_entry(r[0], r[1], r[2], i, j)
            kk = r[i] * r[j] - (square if i == j else 0.0)
            spin = _skew_entry(rate[0], rate[1], rate[2], i, j)
            spin_k = r[i] * rate[j] + rate[i] * r[j] - (2.0 * along if i == j else 0.0)
            for m in range(3):
                e = _skew_entry(1.0 if m == 0 else 0.0, 1.0 if m == 1 else 0.0, 1.0 if m == 2 else 0.0, i, j)
                ek = (r[i] if m == j else 0.0) + (r[j] if m == i else 0.0) - (2.0 * r[m] if i == j else 0.0)
                spin_e = (
                    (rate[j] if m == i else 0.0) + (rate[i] if m == j else 0.0) - (2.0 * rate[m] if i == j else 0.0)
                )
                d_rot_rate[m, i, j] = (
                    2.0 * rate[m] * (da * k + db * kk)
                    + 2.0 * along * (2.0 * r[m] * (dda * k + ddb * kk) + da * e + db * ek)
                    + 2.0 * r[m] * (da * spin + db * spin_k)
                    + b * spin_e
                )


@njit(cache=True)
def _axis_turn(u, angle, a, turned, d_turned):
    """``R(u, angle) a`` (Rodrigues about the unit axis u, :func:`dtamp.terms._common.axis_rotation`) and its
    derivative in the angle, for the columns of ``a`` ([3, 3] in, both [3, 3] out)."""
    sin, cos = math.sin(angle), math.cos(angle)
    for c in range(3):
        v0, v1, v2 = a[0, c], a[1, c], a[2, c]
        # K v = u x v and K^2 v = u (u.v) - v for a unit u.
        x0, x1, x2 = u[1] * v2 - u[2] * v1, u[2] * v0 - u[0] * v2, u[0] * v1 - u[1] * v0
        y0, y1, y2 = u[1] * x2 - u[2] * x1, u[2] * x0 - u[0] * x2, u[0] * x1 - u[1] * x0
        turned[0, c] = v0 + sin * x0 + (1.0 - cos) * y0
        turned[1, c] = v1 + sin * x1 + (1.0 - cos) * y1
        turned[2, c] = v2 + sin * x2 + (1.0 - cos) * y2
        d_turned[0, c] = cos * x0 + sin * y0
        d_turned[1, c] = cos * x1 + sin * y1
        d_turned[2, c] = cos * x2 + sin * y2


@njit(cache=True)
def _rate_weights(s, h):
    """Hermite rate weights of a segment's rows [a, va, b, vb] at ``s`` (dtamp._hermite.node_weights)."""
    return (6 * s * s - 6 * s) / h, 3 * s * s - 4 * s + 1, (-6 * s * s + 6 * s) / h, 3 * s * s - 2 * s


# -- robots ----------------------------------------------------------------------


@njit(cache=True)
def _end_effector(rot, pos, tail, ee_rot, ee_pos):
    """The end-effector frame from the last body's (``RobotModel._end_effector``)."""
    for i in range(3):
        ee_pos[i] = pos[i] + rot[i, 0] * tail[3] + rot[i, 1] * tail[7] + rot[i, 2] * tail[11]
        for j in range(3):
            ee_rot[i, j] = rot[i, 0] * tail[j] + rot[i, 1] * tail[4 + j] + rot[i, 2] * tail[8 + j]


@njit(cache=True)
def _feature_columns(axes, origins, joints, vectors, columns):
    """Per joint, how the point ``vectors[0]`` and the directions ``vectors[1:]`` fixed to the end effector move
    (:func:`dtamp.terms._kinematics.feature_columns`): ``columns`` [9, n], rows as the features."""
    for j in range(joints.shape[0]):
        a0, a1, a2 = axes[j, 0], axes[j, 1], axes[j, 2]
        if joints[j, 16] != 0.0:  # prismatic
            columns[0, j], columns[1, j], columns[2, j] = a0, a1, a2
            for row in range(3, 9):
                columns[row, j] = 0.0
            continue
        for v in range(3):
            p0, p1, p2 = vectors[v, 0], vectors[v, 1], vectors[v, 2]
            if v == 0:
                p0, p1, p2 = p0 - origins[j, 0], p1 - origins[j, 1], p2 - origins[j, 2]
            columns[3 * v, j] = a1 * p2 - a2 * p1
            columns[3 * v + 1, j] = a2 * p0 - a0 * p2
            columns[3 * v + 2, j] = a0 * p1 - a1 * p0


@njit(cache=True)
def _rate_jacobian(axes, joints, columns, qd, after, out):
    """d/dq of ``columns @ qd`` (:func:`dtamp.terms._kinematics.rate_jacobian`), [9, n] into ``out``."""
    dof = joints.shape[0]
    for row in range(9):
        after[row] = 0.0
    spin0 = spin1 = spin2 = 0.0
    # S_m = sum_{k > m} qd_k J_k, from the last joint back; W_m forward below.
    for m in range(dof - 1, -1, -1):
        revolute = joints[m, 16] == 0.0
        for v in range(3):
            s0, s1, s2 = after[3 * v], after[3 * v + 1], after[3 * v + 2]
            if revolute:
                a0, a1, a2 = axes[m, 0], axes[m, 1], axes[m, 2]
                out[3 * v, m] = a1 * s2 - a2 * s1
                out[3 * v + 1, m] = a2 * s0 - a0 * s2
                out[3 * v + 2, m] = a0 * s1 - a1 * s0
            else:
                out[3 * v, m] = out[3 * v + 1, m] = out[3 * v + 2, m] = 0.0
        for row in range(9):
            after[row] += qd[m] * columns[row, m]
    for m in range(dof):
        if joints[m, 16] == 0.0:
            spin0 += qd[m] * axes[m, 0]
            spin1 += qd[m] * axes[m, 1]
            spin2 += qd[m] * axes[m, 2]
        for v in range(3):
            c0, c1, c2 = columns[3 * v, m], columns[3 * v + 1, m], columns[3 * v + 2, m]
            out[3 * v, m] += spin1 * c2 - spin2 * c1
            out[3 * v + 1, m] += spin2 * c0 - spin0 * c2
            out[3 * v + 2, m] += spin0 * c1 - spin1 * c0


# -- the position constraint (3) ------------------------------------------------


@njit(cache=True)
def _position_loop(local, s_values, mounts, grasp_axes, joints, tail, angles, settings, values, jacobian):
    h, length, orientations, linearize = settings[0], settings[1], int(settings[2]), settings[3] != 0.0
    dof, width = joints.shape[0], local.shape[1]
    base = 4 * dof + 24  # weight, delta, theta, then the gammas
    q, pose = np.empty(dof), np.empty(6)
    rot, pos = np.empty((dof + 1, 3, 3)), np.empty((dof + 1, 3))
    axes, origins = np.empty((dof, 3)), np.empty((dof, 3))
    ee_rot, ee_pos, vectors = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    columns = np.empty((9, dof))
    features = vectors.reshape(9)  # the point and the two scaled axes, as pose_features orders them
    scratch, obj, d_obj = np.empty(6), np.empty((3, 3)), np.empty((3, 3, 3))
    unused, unused3 = np.empty((3, 3)), np.empty((3, 3, 3))
    frame, turned, d_turned = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    target, d_target = np.empty(9), np.empty((9, 8))  # over the pose (6), delta, theta
    for i in range(local.shape[0]):
        w0, w1, w2, w3 = hermite_weights(s_values[i], h)
        row = local[i]
        for j in range(dof):
            q[j] = w0 * row[j] + w1 * row[dof + j] + w2 * row[2 * dof + j] + w3 * row[3 * dof + j]
        for d in range(6):
            o = 4 * dof + d
            pose[d] = w0 * row[o] + w1 * row[o + 6] + w2 * row[o + 12] + w3 * row[o + 18]
        forward(q, mounts[i], joints, rot, pos, axes, origins)
        _end_effector(rot[dof], pos[dof], tail, ee_rot, ee_pos)
        for c in range(3):
            vectors[0, c], vectors[1, c], vectors[2, c] = ee_pos[c], length * ee_rot[c, 0], length * ee_rot[c, 2]
        if linearize:
            _feature_columns(axes, origins, joints, vectors, columns)
        rotation_and_rates(pose[3:], pose[3:], scratch, obj, d_obj, unused, unused3, 1 if linearize else 0)
        weight, delta, theta = row[base], row[base + 1], row[base + 2]
        g = grasp_axes[i]
        for a in range(3):
            for c in range(3):
                frame[a, c] = g[3 * a + c]
        u = (frame[0, 0], frame[1, 0], frame[2, 0])  # the long axis, in the object frame
        for k in range(max(orientations, 1)):
            _axis_turn(u, theta + angles[k], frame, turned, d_turned)
            share = row[base + 3 + k] if orientations else 1.0
            # The target: R_o (turned), p_o + R_o delta u; its x axis is R_o u for every theta.
            for c in range(3):
                target[c] = pose[c] + delta * (obj[c, 0] * u[0] + obj[c, 1] * u[1] + obj[c, 2] * u[2])
                target[3 + c] = length * (
                    obj[c, 0] * turned[0, 0] + obj[c, 1] * turned[1, 0] + obj[c, 2] * turned[2, 0]
                )
                target[6 + c] = length * (
                    obj[c, 0] * turned[0, 2] + obj[c, 1] * turned[1, 2] + obj[c, 2] * turned[2, 2]
                )
            first = 9 * k
            scaled = share * weight
            for m in range(9):
                values[i, first + m] = scaled * (features[m] - target[m])
            if not linearize:
                continue
            for m in range(9):
                for e in range(8):
                    d_target[m, e] = 0.0
            for c in range(3):
                d_target[c, c] = 1.0
                d_target[c, 6] = obj[c, 0] * u[0] + obj[c, 1] * u[1] + obj[c, 2] * u[2]
                d_target[6 + c, 7] = length * (
                    obj[c, 0] * d_turned[0, 2] + obj[c, 1] * d_turned[1, 2] + obj[c, 2] * d_turned[2, 2]
                )
                for m in range(3):
                    dr = d_obj[m]
                    d_target[c, 3 + m] = delta * (dr[c, 0] * u[0] + dr[c, 1] * u[1] + dr[c, 2] * u[2])
                    d_target[3 + c, 3 + m] = length * (
                        dr[c, 0] * turned[0, 0] + dr[c, 1] * turned[1, 0] + dr[c, 2] * turned[2, 0]
                    )
                    d_target[6 + c, 3 + m] = length * (
                        dr[c, 0] * turned[0, 2] + dr[c, 1] * turned[1, 2] + dr[c, 2] * turned[2, 2]
                    )
            weights = (w0, w1, w2, w3)
            for m in range(9):
                out = jacobian[i, (first + m) * width : (first + m + 1) * width]
                for node in range(4):
                    wn = scaled * weights[node]
                    for j in range(dof):
                        out[node * dof + j] = wn * columns[m, j]
                    for e in range(6):
                        out[4 * dof + 6 * node + e] = -wn * d_target[m, e]
                difference = features[m] - target[m]
                out[base] = share * difference
                out[base + 1] = -scaled * d_target[m, 6]
                out[base + 2] = -scaled * d_target[m, 7]
                for other in range(orientations):
                    out[base + 3 + other] = weight * difference if other == k else 0.0


@njit(cache=True)
def _position_run(frame):
    linearize = float64_vector(frame, 7, False)[3] != 0.0
    values = float64_matrix(frame, 0, True)
    _position_loop(
        float64_matrix(frame, 0, False),
        float64_vector(frame, 1, False),
        float64_matrix(frame, 2, False),
        float64_matrix(frame, 3, False),
        float64_matrix(frame, 4, False),
        float64_vector(frame, 5, False),
        float64_vector(frame, 6, False),
        float64_vector(frame, 7, False),
        values,
        float64_matrix(frame, 1, True) if linearize else values,
    )


# -- the velocity constraint (4) -------------------------------------------------


@njit(cache=True)
def _velocity_loop(local, s_values, grasp_axes, mounts, joints, tails, groups, angles, settings, values, jacobian):
    h, length, orientations, linearize = settings[0], settings[1], int(settings[2]), settings[3] != 0.0
    width = local.shape[1]
    most = 1
    for g in range(groups.shape[0]):
        most = max(most, groups[g, 1])
    q, qd, pose, pose_rate = np.empty(most), np.empty(most), np.empty(6), np.empty(6)
    rot, pos = np.empty((most + 1, 3, 3)), np.empty((most + 1, 3))
    axes, origins = np.empty((most, 3)), np.empty((most, 3))
    ee_rot, ee_pos, vectors = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    columns, rate_jac, after = np.empty((9, most)), np.empty((9, most)), np.empty(9)
    scratch, obj, d_obj = np.empty(6), np.empty((3, 3)), np.empty((3, 3, 3))
    obj_rate, d_obj_rate = np.empty((3, 3)), np.empty((3, 3, 3))
    frame, turned, d_turned = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    grasped_rot, d_vectors = np.empty((3, 3)), np.empty((3, 3, 2))  # d/d(delta, theta) of the vectors
    mixed, d_offsets = np.empty(9), np.empty((9, 2))
    d_q, d_qd, rates = np.empty((9, most)), np.empty((9, most)), np.empty((max(orientations, 1), 9))
    for i in range(local.shape[0]):
        s = s_values[i]
        w0, w1, w2, w3 = hermite_weights(s, h)
        r0, r1, r2, r3 = _rate_weights(s, h)
        row = local[i]
        for d in range(6):
            pose[d] = w0 * row[d] + w1 * row[d + 6] + w2 * row[d + 12] + w3 * row[d + 18]
            pose_rate[d] = r0 * row[d] + r1 * row[d + 6] + r2 * row[d + 12] + r3 * row[d + 18]
        rotation_and_rates(pose[3:], pose_rate[3:], scratch, obj, d_obj, obj_rate, d_obj_rate, 2)
        for c in range(3):
            values[i, c] = pose_rate[c]
            values[i, 3 + c] = length * obj_rate[c, 0]
            values[i, 6 + c] = length * obj_rate[c, 2]
        if linearize:
            jac = jacobian[i]
            jac[:] = 0.0
            for node, (wv, wr) in enumerate(((w0, r0), (w1, r1), (w2, r2), (w3, r3))):
                for c in range(3):
                    jac[c * width + 6 * node + c] = wr
                    for m in range(3):
                        col = 6 * node + 3 + m
                        jac[(3 + c) * width + col] = length * (wv * d_obj_rate[m, c, 0] + wr * d_obj[m, c, 0])
                        jac[(6 + c) * width + col] = length * (wv * d_obj_rate[m, c, 2] + wr * d_obj[m, c, 2])
        g = grasp_axes[i]
        for a in range(3):
            for c in range(3):
                frame[a, c] = g[3 * a + c]
        u = (frame[0, 0], frame[1, 0], frame[2, 0])
        offset, robot = 24, 0
        for group in range(groups.shape[0]):
            count, dof, first_joint = groups[group, 0], groups[group, 1], groups[group, 2]
            chain = joints[first_joint : first_joint + dof]
            tail = tails[group]
            block = 4 * dof + 3 + orientations
            for _ in range(count):
                for j in range(dof):
                    q[j] = w0 * row[offset + j] + w1 * row[offset + dof + j]
                    q[j] += w2 * row[offset + 2 * dof + j] + w3 * row[offset + 3 * dof + j]
                    qd[j] = r0 * row[offset + j] + r1 * row[offset + dof + j]
                    qd[j] += r2 * row[offset + 2 * dof + j] + r3 * row[offset + 3 * dof + j]
                forward(q[:dof], mounts[i, 16 * robot : 16 * robot + 16], chain, rot, pos, axes, origins)
                _end_effector(rot[dof], pos[dof], tail, ee_rot, ee_pos)
                spin0 = spin1 = spin2 = 0.0
                for j in range(dof):
                    if chain[j, 16] == 0.0:
                        spin0 += qd[j] * axes[j, 0]
                        spin1 += qd[j] * axes[j, 1]
                        spin2 += qd[j] * axes[j, 2]
                grasp = offset + 4 * dof
                weight, delta, theta = row[grasp], row[grasp + 1], row[grasp + 2]
                mixed[:] = 0.0
                if linearize:
                    d_q[:, :dof] = 0.0
                    d_qd[:, :dof] = 0.0
                    d_offsets[:, :] = 0.0
                for k in range(max(orientations, 1)):
                    share = row[grasp + 3 + k] if orientations else 1.0
                    _axis_turn(u, theta + angles[k], frame, turned, d_turned)
                    # The object's frame from the end effector: R_ee turned^T, p_ee - R_ee turned^T delta u,
                    # where turned^T u is the first unit vector (turned's first column is u for every theta).
                    for c in range(3):
                        for e in range(3):
                            grasped_rot[c, e] = (
                                ee_rot[c, 0] * turned[e, 0] + ee_rot[c, 1] * turned[e, 1] + ee_rot[c, 2] * turned[e, 2]
                            )
                    for c in range(3):
                        vectors[0, c] = ee_pos[c] - delta * ee_rot[c, 0]
                        vectors[1, c] = length * grasped_rot[c, 0]
                        vectors[2, c] = length * grasped_rot[c, 2]
                    _feature_columns(axes[:dof], origins[:dof], chain, vectors, columns)
                    for m in range(9):
                        total = 0.0
                        for j in range(dof):
                            total += columns[m, j] * qd[j]
                        rates[k, m] = total
                        mixed[m] += share * total
                    if not linearize:
                        continue
                    _rate_jacobian(axes[:dof], chain, columns, qd[:dof], after, rate_jac)
                    for m in range(9):
                        for j in range(dof):
                            d_q[m, j] += share * rate_jac[m, j]
                            d_qd[m, j] += share * columns[m, j]
                    # d/d(delta, theta) of the vectors: only delta moves the point (turned^T u does
                    # not turn); theta turns the two axes, through turned's derivative.
                    for c in range(3):
                        d_first = 0.0
                        d_third = 0.0
                        for e in range(3):
                            d_first += ee_rot[c, e] * d_turned[0, e]
                            d_third += ee_rot[c, e] * d_turned[2, e]
                        d_vectors[0, c, 0] = -ee_rot[c, 0]
                        d_vectors[0, c, 1] = 0.0
                        d_vectors[1, c, 0] = 0.0
                        d_vectors[1, c, 1] = length * d_first
                        d_vectors[2, c, 0] = 0.0
                        d_vectors[2, c, 1] = length * d_third
                    for v in range(3):
                        for p in range(2):
                            m0, m1, m2 = d_vectors[v, 0, p], d_vectors[v, 1, p], d_vectors[v, 2, p]
                            d_offsets[3 * v, p] += share * (spin1 * m2 - spin2 * m1)
                            d_offsets[3 * v + 1, p] += share * (spin2 * m0 - spin0 * m2)
                            d_offsets[3 * v + 2, p] += share * (spin0 * m1 - spin1 * m0)
                for m in range(9):
                    values[i, m] -= weight * mixed[m]
                if linearize:
                    jac = jacobian[i]
                    for m in range(9):
                        out = jac[m * width + offset : m * width + offset + block]
                        for j in range(dof):
                            dq, dqd = weight * d_q[m, j], weight * d_qd[m, j]
                            out[j] = -(w0 * dq + r0 * dqd)
                            out[dof + j] = -(w1 * dq + r1 * dqd)
                            out[2 * dof + j] = -(w2 * dq + r2 * dqd)
                            out[3 * dof + j] = -(w3 * dq + r3 * dqd)
                        out[4 * dof] = -mixed[m]
                        out[4 * dof + 1] = -weight * d_offsets[m, 0]
                        out[4 * dof + 2] = -weight * d_offsets[m, 1]
                        for k in range(orientations):
                            out[4 * dof + 3 + k] = -weight * rates[k, m]
                offset += block
                robot += 1


@njit(cache=True)
def _velocity_run(frame):
    linearize = float64_vector(frame, 8, False)[3] != 0.0
    values = float64_matrix(frame, 0, True)
    _velocity_loop(
        float64_matrix(frame, 0, False),
        float64_vector(frame, 1, False),
        float64_matrix(frame, 2, False),
        float64_matrix(frame, 3, False),
        float64_matrix(frame, 4, False),
        float64_matrix(frame, 5, False),
        int32_matrix(frame, 6),
        float64_vector(frame, 7, False),
        float64_vector(frame, 8, False),
        values,
        float64_matrix(frame, 1, True) if linearize else values,
    )


# -- the end-effector velocity objective ------------------------------------------


@njit(cache=True)
def _ee_velocity_loop(local, s_values, scale, mounts, joints, tail, settings, values, jacobian):
    h, linearize = settings[0], settings[1] != 0.0
    dof, width = joints.shape[0], local.shape[1]
    q, qd = np.empty(dof), np.empty(dof)
    rot, pos = np.empty((dof + 1, 3, 3)), np.empty((dof + 1, 3))
    axes, origins = np.empty((dof, 3)), np.empty((dof, 3))
    ee_rot, vectors = np.empty((3, 3)), np.zeros((3, 3))
    columns, rate_jac, after = np.empty((9, dof)), np.empty((9, dof)), np.empty(9)
    for i in range(local.shape[0]):
        s = s_values[i]
        w0, w1, w2, w3 = hermite_weights(s, h)
        r0, r1, r2, r3 = _rate_weights(s, h)
        row = local[i]
        for j in range(dof):
            q[j] = w0 * row[j] + w1 * row[dof + j] + w2 * row[2 * dof + j] + w3 * row[3 * dof + j]
            qd[j] = r0 * row[j] + r1 * row[dof + j] + r2 * row[2 * dof + j] + r3 * row[3 * dof + j]
        forward(q, mounts[i], joints, rot, pos, axes, origins)
        _end_effector(rot[dof], pos[dof], tail, ee_rot, vectors[0])
        # Only the point's rows are used; the directions stay zero.
        _feature_columns(axes, origins, joints, vectors, columns)
        for c in range(3):
            total = 0.0
            for j in range(dof):
                total += columns[c, j] * qd[j]
            values[i, c] = scale[i] * total
        if not linearize:
            continue
        _rate_jacobian(axes, joints, columns, qd, after, rate_jac)
        for c in range(3):
            out = jacobian[i, c * width : (c + 1) * width]
            for j in range(dof):
                dq, dqd = scale[i] * rate_jac[c, j], scale[i] * columns[c, j]
                out[j] = w0 * dq + r0 * dqd
                out[dof + j] = w1 * dq + r1 * dqd
                out[2 * dof + j] = w2 * dq + r2 * dqd
                out[3 * dof + j] = w3 * dq + r3 * dqd


@njit(cache=True)
def _ee_velocity_run(frame):
    linearize = float64_vector(frame, 6, False)[1] != 0.0
    values = float64_matrix(frame, 0, True)
    _ee_velocity_loop(
        float64_matrix(frame, 0, False),
        float64_vector(frame, 1, False),
        float64_vector(frame, 2, False),
        float64_matrix(frame, 3, False),
        float64_matrix(frame, 4, False),
        float64_vector(frame, 5, False),
        float64_vector(frame, 6, False),
        values,
        float64_matrix(frame, 1, True) if linearize else values,
    )


_SIGNATURE = types.int64(types.int64)


@cfunc(_SIGNATURE, cache=True)
def _position_handler(frame):
    if not_executing(frame):
        return 0
    _position_run(frame)
    return 0


@cfunc(_SIGNATURE, cache=True)
def _velocity_handler(frame):
    if not_executing(frame):
        return 0
    _velocity_run(frame)
    return 0


@cfunc(_SIGNATURE, cache=True)
def _ee_velocity_handler(frame):
    if not_executing(frame):
        return 0
    _ee_velocity_run(frame)
    return 0
