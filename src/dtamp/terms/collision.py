"""Collision avoidance (section IV-C): C_collision >= 0 with the cubic penalty.

The constraint is sampled at ``collision.samples_per_segment`` equally spaced
points of every segment (11, both ends included, as in IV-F). One family per
kind of pair, each instance one sample time, each row one pair of
primitives, so the work grows linearly with pairs x samples:

* ``self_collision``: non-adjacent bodies of one robot (pairs chosen in
  :mod:`dtamp._collision_model`);
* ``environment_collision``: robot primitives against obstacles and the floor;
* ``robot_collision``: primitives of two different robots;
* ``object_collision``: robot primitives against an object's box. The
  primitives on a robot's last body (the hand, which must touch what it
  grasps) are switched off smoothly by the association weights: their rows
  are ``(1 - omega) (d - margin)`` with ``1 - omega = prod_m S(w_m)`` over
  the segment's weight and its neighbours', ``S`` a smoothstep from 1 at
  ``w <= 1/4`` to 0 at ``w >= 1/2`` (the weight of holding, as for the
  plan's events). So the hand may close on an object during the segment
  before a pick, while it holds it, and during the segment after a place,
  and the constraint is whole wherever the robot's weight stays below 1/4
  (``dtamp check`` exempts the hand by the same rule). Every other link
  keeps clear of every object at all times.
* ``object_environment_collision`` and ``object_object_collision``: object
  boxes against obstacles, the floor and each other (``object_margin``,
  default 0: objects may touch, not penetrate).

Pairs that can never come close are pruned when the problem is built: a
primitive can be no farther from its robot's root than the chain's reach to
its body plus its own extent (:meth:`CollisionModel.bound`); robot-floor
pairs closer than the margin in 95% of random configurations (a base standing
on the floor) are structural and dropped.

Jacobians are assembled by the chain rule rather than by differentiating the
whole residual: the Jacobian of each body's world geometry (capsule end
points, box poses) over its source's configuration (closed form for robots,
:meth:`_Builder.robot_geometry_jacobian`; forward mode over the 6 pose values
for objects), times the gradient of each pair's distance with respect to the
few geometry values it reads (closed form for capsule pairs,
:func:`_cc_gradient`; forward mode for capsule-box, reverse mode for the
others: ``_PAIR_GRADIENT_MODE``), then the Hermite weights
to the node rows. That is one geometry Jacobian per instance instead of one
pass through every pair per variable. Only the sample times with a violated pair are differentiated
(``ACTIVE_FRACTION``; exact, since satisfied rows add nothing to the cubic
penalty); the cost evaluation at the same point finds them. The values
themselves (the line search's cost, the search for violated instances) go
through a broad phase: capsule-box and box-box pairs are bounded first and
computed exactly only when the bound is within the margin, and never for a
hand whose switch is 0 (``batch_value``, ``NEAR_FRACTION``; exact for the
same reason). Capsule-capsule and capsule-floor values and the bounds run
on whole batches, components first (``_COMPONENT_FIRST``, ``pair_bounds``),
not through ``vmap``, and each robot's world geometry comes from one table
per robot model (:meth:`_Builder.robot_table`), computed once per cost
evaluation for all the families that read it.

With native kernels (the default on the CPU, :func:`dtamp._config.native_kernels`)
the values, the tables and the active-set linearization
(:meth:`_FamilySpec.batch_accumulate`) run as Numba loops inside the same
XLA programs (:mod:`dtamp._collision_native`,
:mod:`dtamp._collision_native_jacobian`); the JAX code here stays their
reference and the path on every other configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np

from dtamp import _config, _hermite
from dtamp._collision import (
    _dot,
    box_box_distance,
    box_halfspace_distance,
    capsule_box_distance,
    capsule_capsule_distance,
    capsule_halfspace_distance,
    point_box_distance_batch,
    point_segment_distance,
    segment_closest_parameters,
)
from dtamp._collision_model import CollisionModel, collision_model, point_box_distance_np
from dtamp._robot import RobotModel, random_configurations
from dtamp._rotations import rotvec_to_matrix
from dtamp._transcription import ResidualFamily, SharedTable, TranscriptionContext, register_term, take
from dtamp.terms import _kinematics
from dtamp.terms._common import with_value

Prim = tuple[str, int]
_UP = np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------
# Pair kernels on gathered geometry values.


def _cc(v, c):
    return capsule_capsule_distance(v[0:3], v[3:6], c[0], v[6:9], v[9:12], c[1])


def _cb(v, c):
    return capsule_box_distance(v[0:3], v[3:6], c[0], v[6:15].reshape(3, 3), v[15:18], c[1:4])


def _bb(v, c):
    return box_box_distance(v[0:9].reshape(3, 3), v[9:12], c[0:3], v[12:21].reshape(3, 3), v[21:24], c[3:6])


def _cf(v, c):
    return capsule_halfspace_distance(v[0:3], v[3:6], c[0], jnp.asarray(_UP), c[1])


def _bf(v, c):
    return box_halfspace_distance(v[0:9].reshape(3, 3), v[9:12], c[0:3], jnp.asarray(_UP), c[3])[None]


_KERNELS: dict[str, Callable] = {"cc": _cc, "cb": _cb, "bb": _bb, "cf": _cf, "bf": _bf}
#: Kernels whose code also runs on whole batches, components first
#: (``v`` of shape [k, P, I]): the values of all pairs x samples as a few
#: long element-wise operations instead of ``vmap`` (see
#: :func:`dtamp._collision.capsule_capsule_distance`).
_COMPONENT_FIRST = frozenset({"cc", "cf"})


# Lower bounds of the distances of the expensive kernels (the capsule-box
# search over 43 candidate points, the box-box separating axes), a few
# operations each: a box lies within |half| of its centre, a segment within
# half its length of its midpoint. Capsule pairs are cheap enough exactly:
# culling them measured slower. The bounds run components first (``v`` of
# shape [k, P, I], constants [c, P, 1]; a 3x3 rotation is 9 row-major
# components), as ``_COMPONENT_FIRST`` kernels do: under ``vmap`` over
# [N, 3] points they took 0.25-0.33 ms of chain_5's cost evaluation.
def _cb_bound(v, c):
    a, b, rotation, center, half = v[0:3], v[3:6], v[6:15], v[15:18], c[1:4]
    sphere = point_segment_distance(center, a, b) - _length(half)
    midpoint = point_box_distance_batch(0.5 * (a + b), rotation, center, half) - 0.5 * _length(b - a)
    return jnp.maximum(sphere, midpoint) - c[0]


def _bb_bound(v, c):
    rotation1, center1, half1 = v[0:9], v[9:12], c[0:3]
    rotation2, center2, half2 = v[12:21], v[21:24], c[3:6]
    return jnp.maximum(
        point_box_distance_batch(center1, rotation2, center2, half2) - _length(half1),
        point_box_distance_batch(center2, rotation1, center1, half1) - _length(half2),
    )


def _length(v):
    return jnp.sqrt(_dot(v, v))


_BOUNDS: dict[str, Callable] = {"cb": _cb_bound, "bb": _bb_bound}


def pair_bounds(kernel: str, geometry: jax.Array, constants: jax.Array) -> jax.Array:
    """[I, P] lower bounds of one kernel's distances from gathered geometry [I, P, k] and constants [P, c]."""
    return _BOUNDS[kernel](jnp.transpose(geometry, (2, 1, 0)), jnp.asarray(constants).T[:, :, None]).T


#: The broad phase computes exact distances for this fraction of a family's
#: pairs x samples at a time (more chunks when more are near; exact either
#: way). Measured by bound: 0-1% of the capsule-box pairs of chain_5 and
#: wall.yaml are near at the initial guess, 2-14% at the solutions, and at
#: chain_5's solution 8 of 3080 once the held hands are left out. A chunk
#: costs the same however few pairs it holds: 1/8 made chain_5's
#: object_collision values cost 1.8 ms at the solution, 1/32 1.0 ms.
NEAR_FRACTION = 0.03125


def _culled_distances(
    kernel: str, geometry: jax.Array, constants: jax.Array, threshold: float, ignored: jax.Array | None = None
) -> jax.Array:
    """[I, P] distances of one kernel's pairs, exact where the bound is below ``threshold``.

    Elsewhere the bound itself (>= threshold, and <= the distance) stands in:
    the pairs it clears contribute nothing to the cubic penalty, so the cost
    and the violations are exact. Near pairs are found with a bound of every
    pair and computed ``NEAR_FRACTION`` of all at a time. Pairs marked in
    ``ignored`` ([I, P]; rows the caller multiplies by zero) get ``threshold``
    and are never computed.
    """
    instances, count = geometry.shape[:2]
    fn = _KERNELS[kernel]
    total = instances * count
    capacity = int(np.ceil(NEAR_FRACTION * total))
    if capacity >= total:
        return jax.vmap(jax.vmap(fn), in_axes=(0, None))(geometry, constants).reshape(instances, count)
    lower = pair_bounds(kernel, geometry, constants).reshape(-1)
    # 1e-6: the exact distances carry a 1e-9 regularization of their norms.
    near = ~(lower > threshold + 1e-6)
    if ignored is not None:
        near = near & ~ignored.reshape(-1)
        lower = jnp.where(ignored.reshape(-1), threshold, lower)
    found = jnp.sum(near)
    chunks = -(-total // capacity)
    order = jnp.nonzero(near, size=chunks * capacity, fill_value=0)[0]
    flat = geometry.reshape(total, -1)

    def chunk(state):
        c, values = state
        picked = jax.lax.dynamic_slice(order, (c * capacity,), (capacity,))
        exact = jax.vmap(fn)(take(flat, picked), take(constants, picked % count))
        valid = c * capacity + jnp.arange(capacity) < found
        # Padding goes out of range and is dropped.
        return c + 1, values.at[jnp.where(valid, picked, total)].set(exact, mode="drop")

    _, values = jax.lax.while_loop(lambda s: s[0] * capacity < found, chunk, (jnp.zeros((), jnp.int32), lower))
    return values.reshape(instances, count)


# ---------------------------------------------------------------------------
# Sources of geometry: robots and objects (variable), obstacles (constant).


@dataclasses.dataclass(frozen=True)
class _Source:
    """One body set whose world geometry is a slice of the flat vector G."""

    kind: str  # "robot" | "object" | "obstacles"
    index: int  # robot or object index (unused for obstacles)
    param: str  # name of the robot's mount in params
    local: tuple[int, int]  # slice of the gathered variables it depends on
    offset: int  # where its values start in G
    capsules: int
    boxes: int

    @property
    def size(self) -> int:
        return 6 * self.capsules + 12 * self.boxes

    def capsule_index(self, k: int) -> np.ndarray:
        base = self.offset
        return np.concatenate([base + 3 * k + np.arange(3), base + 3 * self.capsules + 3 * k + np.arange(3)])

    def box_index(self, k: int) -> np.ndarray:
        base = self.offset + 6 * self.capsules
        return np.concatenate([base + 9 * k + np.arange(9), base + 9 * self.boxes + 3 * k + np.arange(3)])


@dataclasses.dataclass(frozen=True, eq=False)
class _Pairs:
    """Static description of a family's rows: per kernel, gathers and constants."""

    gathers: dict[str, np.ndarray]  # kernel -> [P, k] indices into G
    constants: dict[str, np.ndarray]  # kernel -> [P, c]
    switched: np.ndarray  # per row: multiplied by the hand switch

    def digest(self) -> str:
        """Hash of everything the family's kernels bake in: gathers, constants (radii, box
        half extents) and switched rows. Part of the family's key, so that a compiled
        kernel is never reused for primitives of other sizes (an obstacle resized in a scene)."""
        digest = hashlib.sha256()
        for kernel in self.gathers:
            digest.update(kernel.encode())
            digest.update(np.ascontiguousarray(self.gathers[kernel]).tobytes())
            digest.update(np.ascontiguousarray(self.constants[kernel], dtype=np.float64).tobytes())
        digest.update(self.switched.tobytes())
        return digest.hexdigest()[:16]


class _PairsBuilder:
    def __init__(self) -> None:
        self.items: dict[str, list[tuple[np.ndarray, list[float], bool]]] = {k: [] for k in _KERNELS}

    def add(self, kernel: str, gather: np.ndarray, constants: list[float], switched: bool = False) -> None:
        self.items[kernel].append((gather, constants, switched))

    def build(self) -> _Pairs:
        gathers, constants, switched = {}, {}, []
        for kernel, items in self.items.items():
            if not items:
                continue
            gathers[kernel] = np.array([g for g, _, _ in items], dtype=np.int32)
            constants[kernel] = np.array([c for _, c, _ in items], dtype=float)
            per = 2 if kernel == "cf" else 1
            for _, _, s in items:
                switched.extend([s] * per)
        return _Pairs(gathers, constants, np.array(switched, dtype=bool))

    def __len__(self) -> int:
        return sum(len(v) for v in self.items.values())


def _native_kernels():
    """:mod:`dtamp._collision_native`, imported (with Numba) only when native kernels are used."""
    from dtamp import _collision_native

    return _collision_native


def _native_values(
    kernel: str,
    geometry: jax.Array,
    gather: np.ndarray,
    constants: jax.Array,
    switched: np.ndarray,
    factor: jax.Array | None,
    threshold: float,
) -> jax.Array:
    """[I, rows] distances of one kernel's pairs in one native call (:mod:`dtamp._collision_native`).

    The values of the JAX path of :meth:`_FamilySpec.batch_value`: the broad
    phase of :func:`_culled_distances` for the kernels it culls (when it
    would cull, and with the same pairs ignored), exact distances otherwise.
    """
    instances, count = geometry.shape[0], gather.shape[0]
    # Capsule pairs are culled too: in one loop a bound costs a few operations, not a batch of them.
    cull = kernel == "cc" or (kernel in _BOUNDS and int(np.ceil(NEAR_FRACTION * instances * count)) < instances * count)
    ignore = factor is not None and bool(switched.any())
    native = _native_kernels()
    call = jax.ffi.ffi_call(
        native.PAIR_TARGET,
        jax.ShapeDtypeStruct((instances, count * (2 if kernel == "cf" else 1)), geometry.dtype),
        vmap_method="sequential",
    )
    return call(
        geometry,
        jnp.asarray(gather, dtype=jnp.int32),
        jnp.asarray(constants, dtype=geometry.dtype),
        jnp.asarray(switched if ignore else np.zeros(count, bool), dtype=jnp.int32),
        factor if ignore and factor is not None else jnp.ones(instances, geometry.dtype),
        jnp.array([threshold, float(cull), float(native.KERNELS.index(kernel))], dtype=geometry.dtype),
    )


def _pair_values(pairs: _Pairs, geometry: jax.Array) -> jax.Array:
    out = []
    for kernel, gather in pairs.gathers.items():
        values = jax.vmap(_KERNELS[kernel])(geometry[gather], jnp.asarray(pairs.constants[kernel]))
        out.append(values.reshape(-1))
    return jnp.concatenate(out)


def _cc_gradient(v: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Capsule-capsule distances [P, 1] and their gradients [P, 1, 12] in closed form.

    ``v`` is [12, P] (a1, b1, a2, b2, components first), ``c`` [2, P] the
    radii. At the closest parameters (s, t) the gradient with respect to the
    end points is ``((1 - s) n, s n, -(1 - t) n, -t n)`` with ``n`` the unit
    vector between the closest points: the envelope theorem that
    :func:`dtamp._collision.capsule_capsule_distance` differentiates by, here
    without a reverse pass (a few long element-wise operations).
    """
    a1, b1, a2, b2 = v[0:3], v[3:6], v[6:9], v[9:12]
    s, t = segment_closest_parameters(a1, b1, a2, b2)
    gap = a1 + s * (b1 - a1) - a2 - t * (b2 - a2)
    length = jnp.sqrt(_dot(gap, gap) + 1e-18)
    n = gap / length
    grad = jnp.concatenate([(1.0 - s) * n, s * n, -(1.0 - t) * n, -t * n])  # [12, P]
    return (length - c[0] - c[1])[:, None], grad.T[:, None, :]


#: How the pair kernels without a closed-form gradient are differentiated
#: (reverse mode unless listed). The capsule-box distance reads 18 geometry
#: values; forward mode carries them through its 43 candidates in one pass
#: of batched operations, where the reverse pass adds the transposed
#: operations of every candidate. These kernels' time goes by their number
#: of operations, so forward mode was faster: steady wall.yaml solves 4-8%
#: faster (medians of 8 and 10 alternating solves in one process,
#: 2026-12-24), the same 89 iterations and events, the final iterate within
#: 8e-13 of reverse mode's. The box-box distance (24 values, a smooth
#: maximum over 15 axes) was slower in forward mode (+8%) and stays reverse.
_PAIR_GRADIENT_MODE: dict[str, Callable] = {"cb": jax.jacfwd}


def _pair_linearization(pairs: _Pairs, geometry: jax.Array, geometry_jac: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Distances and their Jacobian with respect to the columns of ``geometry_jac``.

    Each pair's gradient with respect to the few geometry values it reads is
    chained with the rows of ``geometry_jac`` (d geometry / d configuration) it gathers (a gather
    and a small batched product; a scatter into a dense sensitivity matrix
    was several times slower on the CPU).
    """
    values, jacs = [], []
    for kernel, gather in pairs.gathers.items():
        fn = _KERNELS[kernel]
        if kernel == "cc":
            value, grad = _cc_gradient(geometry[gather].T, jnp.asarray(pairs.constants[kernel]).T)
        else:
            differentiate = _PAIR_GRADIENT_MODE.get(kernel, jax.jacrev)
            grad, value = jax.vmap(
                differentiate(with_value(lambda v, c, fn=fn: jnp.atleast_1d(fn(v, c))), has_aux=True)
            )(geometry[gather], jnp.asarray(pairs.constants[kernel]))
        jacs.append(jnp.einsum("cpg,cgv->cpv", grad, geometry_jac[gather]).reshape(-1, geometry_jac.shape[1]))
        values.append(value.reshape(-1))
    return jnp.concatenate(values), jnp.concatenate(jacs, axis=0)


# ---------------------------------------------------------------------------
# The family builder.


#: Robot collision instances (sample times) are mostly clear of contact: only those
#: with a pair closer than its margin are differentiated, this fraction of the
#: family at a time (as many chunks as needed). Measured on wall.yaml and
#: chain_5: on average 1-17% of a robot family's instances are violated during
#: a solve, at most 78% in the first iterations of wall.yaml, and near the
#: solution only a few (chain_5: 0-11 of 297-495). Chunks of 1/8 made every
#: chain_5 linearization at its solution cost 19 ms, of 1/32 13 ms (solve
#: 6.0-6.2 -> 5.2 s; wall.yaml unchanged, 2.1-2.3 s).
ACTIVE_FRACTION = 1 / 32

#: A robot's hand may touch an object from this weight on (fully from 1/2,
#: the weight of holding); ``dtamp check`` exempts the hand from the same one.
HAND_CONTACT_WEIGHT = 0.25


def hand_switch(w: jax.Array) -> jax.Array:
    """Factor of a hand-object row per weight: 1 for w <= 1/4, 0 for w >= 1/2, smoothstep between."""
    u = jnp.clip((0.5 - w) / (0.5 - HAND_CONTACT_WEIGHT), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _model_key(model: RobotModel, fitted: CollisionModel) -> tuple:
    # The fitted primitives too: their end points and poses are baked into the robot geometry.
    return (model.signature(), str(model.urdf_path), model.gripper_capsule, fitted.digest())


class _FamilySpec:
    """Sources, pairs and the switch of one collision family; makes its functions."""

    def __init__(self, builder: _Builder, sources: list[_Source], pairs: _Pairs, margin: float, switch_weights: int):
        self.builder, self.sources, self.pairs = builder, sources, pairs
        self.margin, self.switch_weights = margin, switch_weights
        self.geometry_size = sum(s.size for s in sources)
        # Decided when the problem is built, as the kernels' cache key is (DTAMP_NATIVE).
        self.native = _config.native_kernels()
        self._native_inputs: tuple | None = None

    def source_value(self, source: _Source, local: jax.Array, p: dict) -> tuple[jax.Array, jax.Array]:
        """The source's configuration (joints or pose) at the sample, and d(it)/d(its 4 node rows)."""
        lo, hi = source.local
        dim = (hi - lo) // 4
        weights = _hermite.node_weights(p["s"], self.builder.h, xp=jnp)[0]
        return weights @ local[lo:hi].reshape(4, dim), weights

    def source_geometry(self, source: _Source, value: jax.Array | None, p: dict) -> jax.Array:
        """Flat world geometry of a source for its configuration ``value``."""
        if source.kind == "robot":
            assert value is not None
            return self.builder.robot_geometry(source.index, value, p[source.param])
        if source.kind == "object":
            assert value is not None
            return jnp.concatenate([rotvec_to_matrix(value[3:]).reshape(-1), value[:3]])
        return jnp.concatenate([p["obstacle_R"].reshape(-1), p["obstacle_p"].reshape(-1)])

    def geometry(self, local: jax.Array, p: dict) -> jax.Array:
        return jnp.concatenate([self._one_geometry(source, local, p) for source in self.sources])

    def _one_geometry(self, source: _Source, local: jax.Array, p: dict) -> jax.Array:
        value = self.source_value(source, local, p)[0] if source.local[1] > source.local[0] else None
        return self.source_geometry(source, value, p)

    def _batch_geometry(self, local: jax.Array, p: dict, shared: tuple | None) -> jax.Array:
        """[I, G] geometry of every instance; the robots' from their shared tables when given."""
        parts, robots = [], 0
        for source in self.sources:
            if source.kind == "robot" and shared is not None:
                parts.append(shared[robots])
                robots += 1
            else:
                parts.append(jax.vmap(functools.partial(self._one_geometry, source))(local, p))
        return jnp.concatenate(parts, axis=1)

    def switch(self, local: jax.Array) -> jax.Array:
        """1 - omega: 1 when the robot touches the object on none of the segments, 0 when on any."""
        if not self.switch_weights:
            return jnp.ones(())
        w = local[local.shape[0] - self.switch_weights :]
        return jnp.prod(hand_switch(w))

    def batch_value(self, local: jax.Array, p: dict, shared: tuple | None = None) -> jax.Array:
        """``value`` of every instance ([I, L] locals), with the broad phase.

        ``shared``: the robot sources' world geometry per instance, from the
        problem's shared tables (:meth:`_Builder.robot_table`); computed here
        when None.
        """
        geometry = self._batch_geometry(local, p, shared)
        # 1 - omega per instance. Where it is 0 (the hand holds the object, or
        # is about to) a switched row is 0 whatever the distance: those
        # pairs, the nearest ones, are left out of the broad phase's exact work.
        factor = jax.vmap(self.switch)(local) if self.switch_weights else None
        parts, row = [], 0
        for kernel, gather in self.pairs.gathers.items():
            constants = jnp.asarray(self.pairs.constants[kernel])
            first_row = row
            row += gather.shape[0] * (2 if kernel == "cf" else 1)
            if self.native:
                switched = self.pairs.switched[first_row:row] if kernel != "cf" else np.zeros(gather.shape[0], bool)
                values = _native_values(kernel, geometry, gather, constants, switched, factor, self.margin)
            elif kernel in _BOUNDS:  # one row per pair
                switched = self.pairs.switched[first_row:row]
                ignored = None
                if factor is not None and switched.any():
                    ignored = jnp.asarray(switched)[None, :] & (factor[:, None] == 0.0)
                values = _culled_distances(kernel, geometry[:, gather], constants, self.margin, ignored)
            elif kernel in _COMPONENT_FIRST:
                # Out [P, I] or [rows, P, I]; transposed, the order vmap over (I, P) gives.
                values = _KERNELS[kernel](geometry.T[gather.T], constants.T[:, :, None]).T
            else:
                values = jax.vmap(jax.vmap(_KERNELS[kernel]), in_axes=(0, None))(geometry[:, gather], constants)
            parts.append(values.reshape(local.shape[0], -1))
        d = jnp.concatenate(parts, axis=1) - self.margin
        if factor is None:
            return d
        return jnp.where(self.pairs.switched[None, :], factor[:, None] * d, d)

    def native_linearization_inputs(self) -> tuple:
        """The constant arguments of :data:`dtamp._collision_native.LINEARIZATION_TARGET` for this family."""
        native = _native_kernels()
        robots = [s for s in self.sources if s.kind == "robot"]
        robot_args = []
        for k in range(2):
            if k < len(robots):
                robot_args += self.builder.native_robot_inputs(robots[k].index)
            else:
                robot_args += [np.zeros((1, 39)), np.zeros((1, 7)), np.zeros((1, 13))]
        kinds = {"object": 2, "obstacles": 3}
        table = [
            [robots.index(s) if s.kind == "robot" else kinds[s.kind], *s.local, s.offset, s.capsules, s.boxes]
            for s in self.sources
        ]
        gathers, constants, pairs, row = [], [], [], 0
        for kernel, gather in self.pairs.gathers.items():
            index = native.KERNELS.index(kernel)
            for p, indices in enumerate(gather):
                gathers.append(np.pad(indices, (0, 24 - indices.shape[0])))
                values = self.pairs.constants[kernel][p]
                constants.append(np.pad(values, (0, 6 - values.shape[0])))
                pairs.append([index, row, int(self.pairs.switched[row])])
                row += 2 if kernel == "cf" else 1
        return (
            np.array(table, dtype=np.int32),
            *robot_args,
            np.array(gathers, dtype=np.int32),
            np.array(constants, dtype=float),
            np.array(pairs, dtype=np.int32),
            np.array([self.builder.h, self.margin, float(self.switch_weights)]),
        )

    def batch_accumulate(
        self,
        x: jax.Array,
        indices: jax.Array,
        p: dict,
        violated: jax.Array,
        scale: jax.Array,
        grad: jax.Array,
        hess: jax.Array,
        targets: jax.Array,
        keep: np.ndarray,
        run: int,
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """The active-set linearization of the whole family in one native call (``ResidualFamily.batch_accumulate``).

        The same rows, values and Jacobians as :meth:`linearize` on every
        row below zero, summed into the cubic penalty's cost, ``grad`` and
        ``hess`` as :func:`dtamp._transcription._active_set_terms` does
        (:mod:`dtamp._collision_native_jacobian`).
        """
        if self._native_inputs is None:
            self._native_inputs = self.native_linearization_inputs()
        *constant, settings = self._native_inputs
        instances = indices.shape[0]
        robots = [s for s in self.sources if s.kind == "robot"]
        mounts = [p[s.param].reshape(instances, 16) for s in robots]
        mounts += [jnp.zeros((instances, 16), x.dtype)] * (2 - len(mounts))
        fixed = [
            jax.vmap(functools.partial(self._one_geometry, source), in_axes=(None, 0))(x[:0], p)
            if source.kind == "obstacles"
            else jnp.zeros((instances, source.size), x.dtype)
            for source in self.sources
        ]
        settings = jnp.concatenate([jnp.asarray(settings), jnp.stack([scale, jnp.asarray(float(run), x.dtype)])])
        call = jax.ffi.ffi_call(
            _native_kernels().LINEARIZATION_TARGET,
            (
                jax.ShapeDtypeStruct(grad.shape, grad.dtype),
                jax.ShapeDtypeStruct(hess.shape, hess.dtype),
                jax.ShapeDtypeStruct((2,), x.dtype),
            ),
            input_output_aliases={19: 0, 20: 1},
            vmap_method="sequential",
        )
        grad, hess, stats = call(
            x,
            indices,
            violated.astype(jnp.int32),
            p["s"],
            jnp.concatenate(mounts, axis=1),
            jnp.concatenate(fixed, axis=1),
            *constant,
            settings,
            targets,
            np.asarray(keep, dtype=np.int32),
            grad,
            hess,
        )
        return stats[0], grad, hess, stats[1]

    def value(self, local: jax.Array, p: dict) -> jax.Array:
        d = _pair_values(self.pairs, self.geometry(local, p)) - self.margin
        return jnp.where(self.pairs.switched, self.switch(local) * d, d)

    def linearize(self, local: jax.Array, p: dict) -> tuple[jax.Array, jax.Array]:
        # The pairs are chained with the geometry's Jacobian over the sources'
        # configurations (n joints or 6 pose values each), and only then
        # through the Hermite weights to the 4 node rows of each: a quarter
        # of the gathered Jacobian rows that a chain over the node rows reads.
        geometry, blocks, moving = [], [], []
        for source in self.sources:
            lo, hi = source.local
            if hi > lo:
                value, weights = self.source_value(source, local, p)
                if source.kind == "robot":
                    geom, jac = self.builder.robot_geometry_jacobian(source.index, value, p[source.param])
                else:

                    def fn(v, source=source):
                        return self.source_geometry(source, v, p)

                    geom, jac = fn(value), jax.jacfwd(fn)(value)
                moving.append((source, weights, jac.shape[1]))
            else:
                geom, jac = self.source_geometry(source, None, p), jnp.zeros((source.size, 0))
            geometry.append(geom)
            blocks.append(jac)
        d, pair_jac = _pair_linearization(self.pairs, jnp.concatenate(geometry), jax.scipy.linalg.block_diag(*blocks))
        jac, offset = jnp.zeros((d.shape[0], local.shape[0])), 0
        for source, weights, width in moving:
            lo, hi = source.local
            jac = jac.at[:, lo:hi].set(_hermite.chain_rows(weights, pair_jac[:, offset : offset + width]))
            offset += width
        d = d - self.margin
        if not self.switch_weights:
            return d, jac
        scale, scale_grad = jax.value_and_grad(self.switch)(local)
        switched = self.pairs.switched
        value = jnp.where(switched, scale * d, d)
        jac = jnp.where(switched[:, None], scale * jac + d[:, None] * scale_grad[None, :], jac)
        return value, jac


@register_term("collision")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """All collision families of a scene (none when ``collision.enabled`` is false)."""
    scene = ctx.scene
    settings = scene.collision
    if not settings.enabled:
        return []
    builder = _Builder(ctx)
    if _config.native_kernels():
        # Before any kernel runs: kernels loaded from dtamp's cache are not traced here.
        _native_kernels().ensure_registered()
    families: list[ResidualFamily] = []
    for i in range(len(scene.robots)):
        if settings.self_collision:
            families += builder.self_family(i)
        families += builder.environment_family(i)
        for i2 in range(i + 1, len(scene.robots)):
            families += builder.robot_pair_family(i, i2)
        for j in range(len(scene.objects)):
            families += builder.robot_object_families(i, j)
    for j in range(len(scene.objects)):
        families += builder.object_environment_family(j)
        for j2 in range(j + 1, len(scene.objects)):
            families += builder.object_pair_family(j, j2)
    return merge_families(families)


def merge_families(families: list[ResidualFamily]) -> list[ResidualFamily]:
    """Concatenate the instances of families with the same name and key.

    Such families run the same residual code (everything subject-specific is
    in ``params``), so one vmapped kernel serves them: fewer programs to
    compile, larger batches to run.
    """
    merged: dict[tuple[str, str], list[ResidualFamily]] = {}
    for family in families:
        merged.setdefault((family.name, family.key), []).append(family)
    out = []
    for group in merged.values():
        first = group[0]
        if len(group) == 1:
            out.append(first)
            continue
        out.append(
            dataclasses.replace(
                first,
                indices=np.concatenate([f.indices for f in group]),
                params=jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[f.params for f in group]),
                subjects=tuple(s for f in group for s in f.subjects),
                times=np.concatenate([f.times for f in group if f.times is not None]),
                shared=tuple(
                    (table, np.concatenate([f.shared[n][1] for f in group]))
                    for n, (table, _) in enumerate(first.shared)
                ),
            )
        )
    return out


class _Builder:
    def __init__(self, ctx: TranscriptionContext):
        self.ctx = ctx
        self.scene = ctx.scene
        self.h = ctx.segment_duration
        self.samples = np.linspace(0.0, 1.0, self.scene.collision.samples_per_segment)
        self.models = [collision_model(r.model) for r in self.scene.robots]
        self.margin = self.scene.collision.margin
        self.object_margin = self.scene.collision.object_margin
        floors = [s for s in self.scene.surfaces if not s.bounded]
        self.floor = float(floors[0].height) if floors else None
        self._tables: dict[tuple, SharedTable] = {}
        self._native_robots: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # Each robot's model key, computed once: table rows are looked up per instance.
        self._model_keys = [_model_key(r.model, cm) for r, cm in zip(self.scene.robots, self.models, strict=True)]

    # -- robot geometry, shared by the families --------------------------
    def robot_geometry(self, i: int, value: jax.Array, mount: jax.Array) -> jax.Array:
        """Flat world geometry (capsule ends, box poses) of robot ``i`` at joints ``value``."""
        a, e, box_rot, box_pos = self._primitives(i, self.scene.robots[i].model.body_frames(value, mount))
        return jnp.concatenate([a.reshape(-1), e.reshape(-1), box_rot.reshape(-1), box_pos.reshape(-1)])

    def _primitives(self, i: int, frames: list) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Robot ``i``'s capsule ends [C, 3] (twice), box rotations [B, 3, 3] and centres [B, 3] from body frames."""
        cm = self.models[i]
        rot = jnp.stack([r for r, _ in frames])
        pos = jnp.stack([t for _, t in frames])
        cb, bb = cm.capsule_body, cm.box_body
        a = jnp.einsum("kij,kj->ki", rot[cb], cm.capsule_a) + pos[cb]
        e = jnp.einsum("kij,kj->ki", rot[cb], cm.capsule_b) + pos[cb]
        return a, e, rot[bb] @ cm.box_rotation, jnp.einsum("kij,kj->ki", rot[bb], cm.box_center) + pos[bb]

    def robot_geometry_jacobian(self, i: int, value: jax.Array, mount: jax.Array) -> tuple[jax.Array, jax.Array]:
        """:meth:`robot_geometry` and its [G, n] Jacobian with respect to the joints, in closed form.

        Joint k moves every body after it (body b > k): a point p with column
        ``a_k x (p - o_k)`` (revolute) or ``a_k`` (prismatic), a rotation R with
        ``[a_k]_x R`` (revolute) or not at all (:mod:`dtamp.terms._kinematics`).
        Measured cheaper than forward-mode autodiff through the chain.
        """
        cm, model = self.models[i], self.scene.robots[i].model
        frames, axes, origins = model.body_and_joint_frames(value, mount)
        a, e, box_rot, box_pos = self._primitives(i, frames)
        cb, bb = cm.capsule_body, cm.box_body
        revolute = _kinematics.revolute_mask(model)
        joints = np.arange(model.dof)

        def point_columns(points: jax.Array, bodies: np.ndarray) -> jax.Array:
            # [K, 3] points on bodies [K] -> [K, 3, n]
            turning = jnp.cross(axes[None, :, :], points[:, None, :] - origins[None, :, :])
            columns = jnp.where(revolute[None, :, None], turning, axes[None, :, :])
            moves = joints[None, :] < bodies[:, None]
            return jnp.where(moves[:, :, None], columns, 0.0).transpose(0, 2, 1)

        # d(box_rot)/dq_k = [a_k]_x box_rot for revolute k before the box's body.
        turned = jnp.cross(axes[None, :, None, :], jnp.swapaxes(box_rot, 1, 2)[:, None, :, :])  # [B, n, col, xyz]
        turned = jnp.swapaxes(turned, 2, 3)  # [B, n, row, col]
        moves = (joints[None, :] < bb[:, None]) & revolute[None, :]
        rot_columns = jnp.where(moves[:, :, None, None], turned, 0.0).reshape(len(bb), model.dof, 9)
        geometry = jnp.concatenate([a.reshape(-1), e.reshape(-1), box_rot.reshape(-1), box_pos.reshape(-1)])
        jacobian = jnp.concatenate(
            [
                point_columns(a, cb).reshape(-1, model.dof),
                point_columns(e, cb).reshape(-1, model.dof),
                rot_columns.transpose(0, 2, 1).reshape(-1, model.dof),
                point_columns(box_pos, bb).reshape(-1, model.dof),
            ]
        )
        return geometry, jacobian

    def _table_robots(self, i: int) -> list[int]:
        return [k for k, key in enumerate(self._model_keys) if key == self._model_keys[i]]

    def table_row(self, i: int, segment: int, sample: int) -> int:
        """Row of robot ``i`` at a segment's sample in its model's table."""
        per_robot = self.scene.segments * len(self.samples)
        position = self._model_keys[:i].count(self._model_keys[i])
        return position * per_robot + segment * len(self.samples) + sample

    def robot_table(self, i: int) -> SharedTable:
        """World geometry of every robot with robot ``i``'s model at every sample time.

        One table per model, so that families merged across robots of one
        model (neighbours in a chain) read one table.
        """
        key = self._model_keys[i]
        if key not in self._tables:
            robots = self._table_robots(i)
            first, dof, layout = robots[0], self.scene.robots[i].model.dof, self.ctx.layout
            indices, s_values, mounts = [], [], []
            for r in robots:
                for k in range(self.scene.segments):
                    for s in self.samples:
                        indices.append(layout.robot_segment(r, k))
                        s_values.append(s)
                        mounts.append(self.scene.robots[r].mount.matrix())

            def function(local: jax.Array, p: dict) -> jax.Array:
                weights = _hermite.node_weights(p["s"], self.h, xp=jnp)[0]
                return self.robot_geometry(first, weights @ local.reshape(4, dof), p["mount"])

            self._tables[key] = SharedTable(
                key=repr(("robot_geometry", key, tuple(self.samples))),
                function=function,
                indices=np.array(indices),
                params={"s": np.array(s_values), "mount": np.array(mounts)},
                batch_function=self._native_table(first) if _config.native_kernels() else None,
            )
        return self._tables[key]

    def native_robot_inputs(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Robot ``i``'s joints, capsules and boxes as the native kernels read them (once per robot)."""
        if i not in self._native_robots:
            self._native_robots[i] = _native_kernels().robot_table_inputs(self.scene.robots[i].model, self.models[i])
        return self._native_robots[i]

    def _native_table(self, i: int) -> Callable[[jax.Array, dict], jax.Array]:
        """The robot table's rows in one native call (:data:`dtamp._collision_native.TABLE_TARGET`)."""
        native = _native_kernels()
        joints, capsules, boxes = self.native_robot_inputs(i)
        width = 6 * capsules.shape[0] + 12 * boxes.shape[0]
        settings = np.array([self.h], dtype=float)

        def batch_function(local: jax.Array, p: dict) -> jax.Array:
            call = jax.ffi.ffi_call(
                native.TABLE_TARGET,
                jax.ShapeDtypeStruct((local.shape[0], width), local.dtype),
                vmap_method="sequential",
            )
            mounts = p["mount"].reshape(local.shape[0], 16)
            return call(local, p["s"], mounts, joints, capsules, boxes, settings)

        return batch_function

    # -- sources ---------------------------------------------------------
    def _robot_source(self, i: int, local_offset: int, offset: int, param: str = "mount") -> _Source:
        cm, dof = self.models[i], self.scene.robots[i].model.dof
        return _Source(
            "robot", i, param, (local_offset, local_offset + 4 * dof), offset, len(cm.capsule_link), len(cm.box_link)
        )

    def _object_source(self, j: int, local_offset: int, offset: int) -> _Source:
        return _Source("object", j, "", (local_offset, local_offset + 24), offset, 0, 1)

    def _obstacle_source(self, offset: int) -> _Source:
        return _Source("obstacles", -1, "", (0, 0), offset, 0, len(self.scene.obstacles))

    def _obstacle_params(self) -> dict:
        obstacles = self.scene.obstacles
        return {
            "obstacle_R": np.array([o.pose.rotation for o in obstacles]).reshape(-1, 3, 3),
            "obstacle_p": np.array([o.pose.position for o in obstacles]).reshape(-1, 3),
        }

    # -- pairs -----------------------------------------------------------
    def _add_pair(self, out: _PairsBuilder, s1: _Source, p1: Prim, s2: _Source, p2: Prim, switched=False) -> None:
        c1, c2 = self._primitive_constants(s1, p1), self._primitive_constants(s2, p2)
        g1 = s1.capsule_index(p1[1]) if p1[0] == "capsule" else s1.box_index(p1[1])
        g2 = s2.capsule_index(p2[1]) if p2[0] == "capsule" else s2.box_index(p2[1])
        if p1[0] == "capsule" and p2[0] == "capsule":
            # Radii, then half lengths (rigid, so the same in the world): the native broad phase's bound.
            lengths = [self._capsule_half_length(s1, p1), self._capsule_half_length(s2, p2)]
            out.add("cc", np.concatenate([g1, g2]), c1 + c2 + lengths, switched)
        elif p1[0] == "capsule":
            out.add("cb", np.concatenate([g1, g2]), c1 + c2, switched)
        elif p2[0] == "capsule":
            out.add("cb", np.concatenate([g2, g1]), c2 + c1, switched)
        else:
            out.add("bb", np.concatenate([g1, g2]), c1 + c2, switched)

    def _add_floor(self, out: _PairsBuilder, s: _Source, p: Prim) -> None:
        assert self.floor is not None
        c = self._primitive_constants(s, p)
        if p[0] == "capsule":
            out.add("cf", s.capsule_index(p[1]), [*c, self.floor])
        else:
            out.add("bf", s.box_index(p[1]), [*c, self.floor])

    def _capsule_half_length(self, s: _Source, p: Prim) -> float:
        cm = self.models[s.index]
        return 0.5 * float(np.linalg.norm(cm.capsule_b[p[1]] - cm.capsule_a[p[1]]))

    def _primitive_constants(self, s: _Source, p: Prim) -> list[float]:
        if s.kind == "robot":
            cm = self.models[s.index]
            return [float(cm.capsule_radius[p[1]])] if p[0] == "capsule" else cm.box_half[p[1]].tolist()
        if s.kind == "object":
            return (0.5 * self.scene.objects[s.index].size).tolist()
        return self.scene.obstacles[p[1]].half.tolist()

    # -- families --------------------------------------------------------
    def _family(
        self,
        name: str,
        sources: list[_Source],
        pairs: _PairsBuilder,
        margin: float,
        parts_of_segment: Callable[[int], list],
        subject: str,
        key: tuple,
        params: dict,
        segments: list[int] | None = None,
        switch_weights: int = 0,
        active_set: bool = True,
        screen: int = 0,
    ) -> list[ResidualFamily]:
        if not len(pairs):
            return []
        spec = _FamilySpec(self, sources, pairs.build(), margin, switch_weights)
        indices, s_values, times = [], [], []
        robots = [source.index for source in sources if source.kind == "robot"]
        rows: list[list[int]] = [[] for _ in robots]
        for k in range(self.scene.segments) if segments is None else segments:
            local = np.concatenate(parts_of_segment(k))
            for n, s in enumerate(self.samples):
                indices.append(local)
                s_values.append(s)
                times.append(self.ctx.segment_times(k, s))
                for r, i in enumerate(robots):
                    rows[r].append(self.table_row(i, k, n))
        count = len(indices)
        all_params: dict[str, Any] = {"s": np.array(s_values)}
        all_params.update({k: np.broadcast_to(v, (count, *np.shape(v))).copy() for k, v in params.items()})
        return [
            ResidualFamily(
                name=name,
                kind="inequality",
                residual=spec.value,
                indices=np.array(indices),
                params=all_params,
                subjects=(subject,) * count,
                times=np.array(times),
                key=repr(
                    (key, margin, len(self.scene.obstacles), self.floor, tuple(self.samples), spec.pairs.digest())
                ),
                linearize=spec.linearize,
                # The broad phase and the batched kernels (a resting object
                # touches its surface: nothing to cull, and its rows are few).
                batch_residual=spec.batch_value if active_set else None,
                batch_accumulate=spec.batch_accumulate if active_set and spec.native else None,
                # Object-object and object-environment rows are cheap, and a
                # resting object touches its surface: no active set for them.
                active_fraction=ACTIVE_FRACTION if active_set else None,
                near_model=True,
                screen=screen,
                shared=tuple((self.robot_table(i), np.array(r)) for i, r in zip(robots, rows, strict=True))
                if active_set
                else (),
            )
        ]

    def self_family(self, i: int) -> list[ResidualFamily]:
        robot, cm = self.scene.robots[i], self.models[i]
        source = self._robot_source(i, 0, 0)
        pairs = _PairsBuilder()
        for p1, p2 in cm.self_pairs:
            self._add_pair(pairs, source, p1, source, p2)  # type: ignore[arg-type]
        layout = self.ctx.layout
        return self._family(
            "self_collision",
            [source],
            pairs,
            self.margin,
            lambda k: [layout.robot_segment(i, k)],
            robot.name,
            key=("self", self._model_keys[i], cm.self_pairs),
            params={"mount": robot.mount.matrix()},
        )

    def environment_family(self, i: int) -> list[ResidualFamily]:
        robot, cm = self.scene.robots[i], self.models[i]
        reach = robot.model.body_reach()
        source = self._robot_source(i, 0, 0)
        obstacles = self._obstacle_source(source.size)
        pairs = _PairsBuilder()
        chosen = []
        for o, obstacle in enumerate(self.scene.obstacles):
            local = obstacle.pose.rotation.T @ (robot.mount.position - obstacle.pose.position)
            gap = float(point_box_distance_np(local[None], np.eye(3), np.zeros(3), obstacle.half)[0])
            for prim in cm.primitives:
                if gap <= cm.bound(prim, reach) + self.margin:
                    self._add_pair(pairs, source, prim, obstacles, ("box", o))
                    chosen.append((prim, o))
        floor_prims = self._floor_primitives(i) if self.floor is not None else ()
        for prim in floor_prims:
            self._add_floor(pairs, source, prim)
        layout = self.ctx.layout
        return self._family(
            "environment_collision",
            [source, obstacles],
            pairs,
            self.margin,
            lambda k: [layout.robot_segment(i, k)],
            robot.name,
            key=("environment", self._model_keys[i], tuple(chosen), floor_prims),
            params={"mount": robot.mount.matrix(), **self._obstacle_params()},
            # Most trial steps the line search rejects run a robot into an
            # obstacle or the floor (docs/method.md, "Trials rejected early").
            screen=2,
        )

    def _floor_primitives(self, i: int) -> tuple[Prim, ...]:
        robot, cm = self.scene.robots[i], self.models[i]
        model, mount = robot.model, robot.mount.matrix()
        configs = random_configurations(model, 200, seed=1)
        close = np.zeros(len(cm.primitives))
        for q in configs:
            geom = cm.world(model.body_frames(q, mount, xp=np))
            for n, (kind, k) in enumerate(cm.primitives):
                if kind == "capsule":
                    low = min(geom["a"][k][2], geom["b"][k][2]) - cm.capsule_radius[k]
                else:
                    low = geom["box_center"][k][2] - np.abs(geom["box_rotation"][k][2]) @ cm.box_half[k]
                close[n] += low - self.floor < self.margin  # type: ignore[operator]
        return tuple(p for p, c in zip(cm.primitives, close, strict=True) if c < 0.95 * len(configs))

    def robot_pair_family(self, i1: int, i2: int) -> list[ResidualFamily]:
        r1, r2 = self.scene.robots[i1], self.scene.robots[i2]
        cm1, cm2 = self.models[i1], self.models[i2]
        reach1, reach2 = r1.model.body_reach(), r2.model.body_reach()
        gap = float(np.linalg.norm(r1.mount.position - r2.mount.position))
        s1 = self._robot_source(i1, 0, 0, "mount")
        s2 = self._robot_source(i2, 4 * r1.model.dof, s1.size, "mount_other")
        pairs = _PairsBuilder()
        chosen = []
        for p in cm1.primitives:
            for q in cm2.primitives:
                if gap <= cm1.bound(p, reach1) + cm2.bound(q, reach2) + self.margin:
                    self._add_pair(pairs, s1, p, s2, q)
                    chosen.append((p, q))
        layout = self.ctx.layout
        # Pairs of robots with the same models and pair lists (neighbours in
        # a chain) share one family.
        return self._family(
            "robot_collision",
            [s1, s2],
            pairs,
            self.margin,
            lambda k: [layout.robot_segment(i1, k), layout.robot_segment(i2, k)],
            f"{r1.name}/{r2.name}",
            key=("robots", self._model_keys[i1], self._model_keys[i2], tuple(chosen)),
            params={"mount": r1.mount.matrix(), "mount_other": r2.mount.matrix()},
            # Second among the robots' families: arms that meet at a handover
            # reject many of the remaining trials (docs/method.md, "Trials rejected early").
            screen=1,
        )

    def robot_object_families(self, i: int, j: int) -> list[ResidualFamily]:
        robot, cm, obj = self.scene.robots[i], self.models[i], self.scene.objects[j]
        hand_body = robot.model.dof
        source = self._robot_source(i, 0, 0)
        box = self._object_source(j, 4 * robot.model.dof, source.size)
        pairs = _PairsBuilder()
        for prim in cm.primitives:
            self._add_pair(pairs, source, prim, box, ("box", 0), switched=cm.body_of(prim) == hand_body)
        layout, n_seg = self.ctx.layout, self.scene.segments
        # Each segment gathers its weight and its neighbours'; the first and
        # last segments have one neighbour, so they form their own families.
        groups: dict[int, list[int]] = {}
        for k in range(n_seg):
            groups.setdefault(len(_neighbours(k, n_seg)), []).append(k)
        families = []
        for count, segments in groups.items():
            families += self._family(
                "object_collision",
                [source, box],
                pairs,
                self.margin,
                lambda k: [
                    layout.robot_segment(i, k),
                    layout.object_segment(j, k),
                    layout.weight[i, j, _neighbours(k, n_seg)],
                ],
                self.ctx.pair_names[i][j],
                key=("robot_object", self._model_keys[i], tuple(obj.size), count),
                params={"mount": robot.mount.matrix()},
                segments=segments,
                switch_weights=count,
            )
        return families

    def object_environment_family(self, j: int) -> list[ResidualFamily]:
        obj = self.scene.objects[j]
        box = self._object_source(j, 0, 0)
        obstacles = self._obstacle_source(box.size)
        pairs = _PairsBuilder()
        for o in range(len(self.scene.obstacles)):
            self._add_pair(pairs, box, ("box", 0), obstacles, ("box", o))
        if self.floor is not None:
            self._add_floor(pairs, box, ("box", 0))
        layout = self.ctx.layout
        return self._family(
            "object_environment_collision",
            [box, obstacles],
            pairs,
            self.object_margin,
            lambda k: [layout.object_segment(j, k)],
            obj.name,
            key=("object_environment", tuple(obj.size)),
            params=self._obstacle_params(),
            active_set=False,
        )

    def object_pair_family(self, j1: int, j2: int) -> list[ResidualFamily]:
        o1, o2 = self.scene.objects[j1], self.scene.objects[j2]
        b1 = self._object_source(j1, 0, 0)
        b2 = self._object_source(j2, 24, b1.size)
        pairs = _PairsBuilder()
        self._add_pair(pairs, b1, ("box", 0), b2, ("box", 0))
        layout = self.ctx.layout
        return self._family(
            "object_object_collision",
            [b1, b2],
            pairs,
            self.object_margin,
            lambda k: [layout.object_segment(j1, k), layout.object_segment(j2, k)],
            f"{o1.name}/{o2.name}",
            key=("objects", tuple(o1.size), tuple(o2.size)),
            params={},
            active_set=False,
        )


def _neighbours(k: int, segments: int) -> list[int]:
    return [m for m in (k - 1, k, k + 1) if 0 <= m < segments]
