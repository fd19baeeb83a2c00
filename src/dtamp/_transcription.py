"""Transcription of formulation (5) into a sparse nonlinear least-squares problem.

Variables (section IV-F): per robot, joint values and joint velocities at the
N nodes of a cubic Hermite spline; per object, the 6-D pose (position and
rotation vector) and its time derivative at the nodes plus the resting weights
r_dj on the N-1 segments; per robot-object pair, the association weights w_ij
on the segments and the grasp parameters delta_ij, theta_ij.

Residuals come in *families* (:class:`ResidualFamily`): one small function of
a handful of gathered variables, vmapped over its instances. The Jacobian of a
family is ``vmap(jacrev(residual))``; the Gauss-Newton matrix J^T J is built
per instance and scattered into a sparsity pattern computed once.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtamp import _config, _kernel_cache
from dtamp._geometry import RESTING_ORIENTATIONS, resting_index, surface_height_params
from dtamp._lift import lift_amplitude
from dtamp._packed import PackedTree
from dtamp._robot import RobotModel
from dtamp._rotations import matrix_to_rotvec_np
from dtamp._scene import ObjectSpec, Scene

__all__ = [
    "CONSTRAINT_POINTS",
    "Layout",
    "Problem",
    "ResidualFamily",
    "RobotGroup",
    "SharedTable",
    "TranscriptionContext",
    "build_problem",
    "register_term",
]

Kind = Literal["equality", "inequality", "objective"]

#: Normalized times at which position and velocity constraints are evaluated
#: on every segment: both ends and the midpoint (section IV-F).
CONSTRAINT_POINTS = np.array([0.0, 0.5, 1.0])
#: 3-point Gauss-Legendre rule on [0, 1]: integrates the squared velocity and
#: acceleration of a cubic exactly.
QUADRATURE_POINTS = 0.5 + 0.5 * np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
QUADRATURE_WEIGHTS = np.array([5.0, 8.0, 5.0]) / 18.0


@dataclasses.dataclass(frozen=True, eq=False)
class SharedTable:
    """Values that several families read, computed once per cost evaluation.

    Collision families of one robot all need its world geometry at the same
    sample times (self, environment, other robots, objects). A family lists
    the tables it reads in ``ResidualFamily.shared`` and gets the gathered
    rows in its ``batch_residual``.

    Attributes:
        key: Identity: tables with the same key are the same table.
        function: ``function(local, params) -> [D]`` for one row.
        indices: [S, L] variables gathered for each row.
        params: Pytree of arrays with leading dimension S.
        batch_function: Optional ``batch_function(local [S, L], params) -> [S, D]``,
            the same values as ``function`` over all rows at once (a native
            kernel); ``jax.vmap(function)`` when None.
    """

    key: str
    function: Callable[[jax.Array, Any], jax.Array]
    indices: np.ndarray
    params: Any
    batch_function: Callable[[jax.Array, Any], jax.Array] | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class ResidualFamily:
    """Residuals of one kind, evaluated by one function over many instances.

    Attributes:
        name: Family name, used in reports (``position``, ``joint_limits``...).
        kind: ``equality`` (quadratic penalty on the value), ``inequality``
            (value must be >= 0; cubic penalty on the violation) or
            ``objective`` (least-squares cost term).
        residual: ``residual(local, params) -> [m]``; ``local`` is the vector
            of gathered variables, ``params`` one instance of ``params``.
        indices: [I, L] variable indices gathered for each instance.
        params: Pytree of arrays with leading dimension I.
        weight: Multiplies the squared residual (the beta of objective terms;
            a relative scale for constraints).
        subjects: Per instance, what it concerns (``"ur5_a/block"``).
        times: Per instance, the time (s) it is evaluated at.
    """

    name: str
    kind: Kind
    residual: Callable[[jax.Array, Any], jax.Array]
    indices: np.ndarray
    params: Any
    weight: float = 1.0
    subjects: tuple[str, ...] = ()
    times: np.ndarray | None = None
    #: Identifies constants the residual closes over that are not in
    #: ``params`` (pair lists, say), for the compiled-kernel cache.
    key: str = ""
    #: ``rev`` (reverse mode), ``fwd`` (forward mode) or ``auto``: forward
    #: when a residual has more rows than gathered variables.
    jacobian: str = "auto"
    #: Optional ``linearize(local, params) -> (value, jacobian)`` replacing
    #: autodiff of the whole residual (a family that knows its structure,
    #: such as collisions, chains small Jacobians itself).
    linearize: Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]] | None = None
    #: Optional ``batch_linearize(locals [I, L], params) -> (values [I, m],
    #: jacobians [I, m, L])``: ``linearize`` of all instances at once (a
    #: native kernel), in place of ``vmap(linearize)``.
    batch_linearize: Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]] | None = None
    #: For inequality families whose instances are mostly satisfied (collision
    #: pairs far apart): differentiate only the instances with a violated row,
    #: in chunks of this fraction of all instances (usually one chunk). Exact,
    #: since a satisfied inequality contributes nothing to the cubic penalty,
    #: its gradient or J^T J.
    active_fraction: float | None = None
    #: Optional ``batch_accumulate(x, indices, params, violated, scale, grad,
    #: hess, targets, keep, run) -> (cost, grad, hess, worst)``: the whole
    #: active-set linearization of the family in one call, in place of
    #: differentiating its violated instances chunk by chunk. For each
    #: instance with ``violated``, the rows of ``linearize`` below zero
    #: enter the cubic penalty (``r = scale v^1.5``): the cost ``sum r^2``,
    #: ``J^T r`` scatter-added into ``grad`` at the instance's ``indices``
    #: and the entries ``keep`` (flat, of its L x L block) of ``J^T J``
    #: into ``hess`` at ``targets[instance // run]``; ``worst`` is the
    #: largest violation of those instances. The step model's near rows
    #: keep ``linearize``.
    batch_accumulate: Callable[..., tuple[jax.Array, jax.Array, jax.Array, jax.Array]] | None = None
    #: An inequality family whose rows near their bound enter the solver's
    #: step model as cubic penalties (``solver.step_model: collision_cubic``).
    near_model: bool = False
    #: Optional ``batch_residual(locals [I, L], params) -> [I, m]``: the values
    #: of all instances at once, for the cost (the line search) and for
    #: finding the violated instances, in place of ``vmap(residual)``. For an
    #: inequality family it must equal the residual on every violated row
    #: and may return any value >= 0 on a satisfied one, so that a family can
    #: skip rows it can bound away from contact (collision broad phase).
    batch_residual: Callable[..., jax.Array] | None = None
    #: Tables the ``batch_residual`` reads, each with the row of every
    #: instance ([I] ints): it is then called as ``batch_residual(locals,
    #: params, values)`` with ``values`` the tuple of gathered [I, D] rows.
    shared: tuple[tuple[SharedTable, np.ndarray], ...] = ()
    #: Where a bounded cost evaluation (the line search's trials) takes this
    #: active-set family (:func:`_cost_stages`): 2 (the robots against
    #: obstacles and the floor) right after the cheap inequality families,
    #: 1 (robot against robot) after the other cheap families, 0 last. A
    #: trial the families evaluated so far put above its bound skips the rest.
    screen: int = 0

    @property
    def instances(self) -> int:
        """Number of instances I."""
        return int(self.indices.shape[0])


@functools.lru_cache(maxsize=64)
def lower_pairs(size: int) -> tuple[np.ndarray, np.ndarray]:
    """The local pairs (i, j), i >= j, of a block of ``size`` variables: the order of ``NearRows.lower_targets``."""
    return np.tril_indices(size)


@dataclasses.dataclass(frozen=True)
class NearRows:
    """An inequality family's modelled rows (:meth:`Problem.linearize_with_near_rows`).

    ``n`` instances of ``m`` rows over ``L`` gathered variables.
    """

    family: str
    #: The family's position in ``Problem.families``.
    position: int
    #: The family's weight (its rows enter the cost as weight * mu * max(0, -c)^3).
    weight: float
    #: [n] the instances (positions in the family).
    instances: np.ndarray
    #: [n, m] row values c.
    values: np.ndarray
    #: [n, m, L] their Jacobians dc / dx_local.
    jacobian: np.ndarray
    #: [n, L] the gathered variables.
    indices: np.ndarray
    #: [n, L (L + 1) / 2] where the block entries of the local pairs (i, j),
    #: i >= j (:func:`lower_pairs`), go in the lower triangle of the
    #: J^T J data: the position of (i, j) or of (j, i), whichever is stored.
    lower_targets: np.ndarray
    #: [n, m] the modelled rows: violated, or a collision row within ``near``.
    rows: np.ndarray
    #: Whether the rows' Gauss-Newton terms are in the linearization's
    #: J^T J and J^T r (families without an active set).
    in_hessian: bool


class _CostPoint(NamedTuple):
    """The last cost evaluation (:meth:`Problem.cost`)."""

    x: np.ndarray
    #: [2, instances of the active-set families, concatenated] (device array):
    #: row 0 the instances with a violated row, row 1 those with a row below ``near``.
    masks: Any
    near: float
    penalty: tuple[float, float]
    total: float
    #: The objective part (NaN where the evaluation was a line search's cut-short trial).
    objective: float


@dataclasses.dataclass(frozen=True, eq=False)
class RobotGroup:
    """Robots sharing one kinematic chain, so one vmapped FK serves them all."""

    model: RobotModel
    robots: tuple[int, ...]

    @property
    def dof(self) -> int:
        """Joints per robot."""
        return self.model.dof


class Layout:
    """Where every variable lives in the flat vector x."""

    def __init__(self, scene: Scene):
        n_nodes, n_seg = scene.nodes, scene.segments
        counter = 0

        def take(*shape: int) -> np.ndarray:
            nonlocal counter
            size = int(np.prod(shape))
            out = np.arange(counter, counter + size).reshape(shape)
            counter += size
            return out

        self.joint = [take(n_nodes, r.model.dof) for r in scene.robots]
        self.joint_rate = [take(n_nodes, r.model.dof) for r in scene.robots]
        self.pose = [take(n_nodes, 6) for _ in scene.objects]
        self.pose_rate = [take(n_nodes, 6) for _ in scene.objects]
        self.rest = [take(n_seg, RESTING_ORIENTATIONS) for _ in scene.objects]
        m, p = len(scene.robots), len(scene.objects)
        self.weight = take(m, p, n_seg)
        self.delta = take(m, p)
        self.theta = take(m, p)
        # gamma_ijk per segment (V-D); empty unless the scene has K > 1.
        orientations = scene.grasp_orientations if scene.grasp_orientations > 1 else 0
        self.orientation = take(m, p, n_seg, orientations)
        # Handle weights w_id of the ordinary robots (the actuators) for every
        # drawer (V-C); drawers' own robots come last in scene.robots.
        self.actuators = m - len(scene.drawers)
        self.handle_weight = take(self.actuators, len(scene.drawers), n_seg)
        # The angle about the handle's bar at which each actuator grasps it.
        self.handle_angle = take(self.actuators, len(scene.drawers))
        self.size = counter

    def elimination_keys(self) -> np.ndarray:
        """Per variable, where it sits in time, for the factorization's ordering.

        Node variables get ``2k`` (node k), segment variables ``2s + 1``
        (between nodes s and s + 1), and variables that every segment shares
        (grasp parameters, handle angles) ``inf``. Sorted by this key, J^T J
        is banded apart from a dense border of the shared variables, which
        :class:`dtamp._solver.BandedCholesky` factors with LAPACK.
        """
        keys = np.full(self.size, np.inf)
        for block in (*self.joint, *self.joint_rate, *self.pose, *self.pose_rate):
            keys[block] = 2.0 * np.arange(block.shape[0]).reshape((-1,) + (1,) * (block.ndim - 1))
        for block in self.rest:
            keys[block] = 2.0 * np.arange(block.shape[0])[:, None] + 1.0
        # weight [m, p, S], orientation [m, p, S, K], handle_weight [a, D, S]
        for block in (self.weight, self.orientation, self.handle_weight):
            if block.size:
                segment = np.arange(block.shape[2]).reshape((1, 1, -1) + (1,) * (block.ndim - 3))
                keys[block] = np.broadcast_to(2.0 * segment + 1.0, block.shape)
        return keys

    def robot_segment(self, robot: int, segment: int) -> np.ndarray:
        """Indices ``[q_k, qd_k, q_k+1, qd_k+1]`` (flattened, 4n)."""
        q, qd = self.joint[robot], self.joint_rate[robot]
        return np.concatenate([q[segment], qd[segment], q[segment + 1], qd[segment + 1]])

    def object_segment(self, obj: int, segment: int) -> np.ndarray:
        """Indices ``[p_k, pd_k, p_k+1, pd_k+1]`` (flattened, 24)."""
        p, pd = self.pose[obj], self.pose_rate[obj]
        return np.concatenate([p[segment], pd[segment], p[segment + 1], pd[segment + 1]])


@dataclasses.dataclass(frozen=True, eq=False)
class TranscriptionContext:
    """Everything a term builder needs to declare its residual families."""

    scene: Scene
    layout: Layout
    groups: tuple[RobotGroup, ...]
    segment_duration: float
    surfaces: dict[str, np.ndarray]

    @property
    def pair_names(self) -> list[list[str]]:
        """``"ROBOT/OBJECT"`` for every robot i, object j."""
        return [[f"{r.name}/{o.name}" for o in self.scene.objects] for r in self.scene.robots]

    def segment_times(self, segment: int, s: float) -> float:
        """Absolute time of normalized time ``s`` in ``segment``."""
        return (segment + s) * self.segment_duration

    def mounts(self, group: RobotGroup) -> np.ndarray:
        """[G, 4, 4] mount poses of a group's robots."""
        return np.stack([self.scene.robots[i].mount.matrix() for i in group.robots])


TermBuilder = Callable[[TranscriptionContext], list[ResidualFamily]]
_TERMS: dict[str, TermBuilder] = {}


def register_term(name: str) -> Callable[[TermBuilder], TermBuilder]:
    """Register a term builder: ``builder(context) -> [ResidualFamily, ...]``.

    Every registered term is part of every problem; pass one-off terms to
    :func:`build_problem` (or :func:`dtamp.solve`) as ``extra_terms``.
    """

    def decorator(builder: TermBuilder) -> TermBuilder:
        _TERMS[name] = builder
        return builder

    return decorator


def robot_groups(scene: Scene) -> tuple[RobotGroup, ...]:
    """Group robots with identical chains (mounts may differ)."""
    groups: dict[tuple, list[int]] = {}
    models: dict[tuple, RobotModel] = {}
    for i, robot in enumerate(scene.robots):
        key = robot.model.signature()
        groups.setdefault(key, []).append(i)
        models.setdefault(key, robot.model)
    return tuple(RobotGroup(model=models[k], robots=tuple(v)) for k, v in groups.items())


class Problem:
    """The least-squares problem: families, sparsity pattern and evaluators.

    Construction analyses the structure once (row counts, the pattern of
    J^T J, scatter maps); the jitted evaluators are then called every
    iteration with new values of x and the penalty weights.
    """

    def __init__(self, scene: Scene, families: Sequence[ResidualFamily], context: TranscriptionContext):
        self.scene = scene
        self.context = context
        self.layout = context.layout
        self.families = tuple(f for f in families if f.instances > 0)
        for f in self.families:
            # A least-squares weight; a bounded cost (the line search) also
            # relies on every family's part being non-negative.
            if not f.weight >= 0.0:
                raise ValueError(f"residual family {f.name!r}: weight {f.weight} must be >= 0")
        self.size = self.layout.size
        self._analyse()
        # The kernels take the constant arrays packed (_packed.py): one buffer per dtype.
        packed = PackedTree((self._data, self._scatter, self._shared))
        self._buffers = packed.buffers
        # No instance violated: the active-set families left out of the
        # linearization (the step model's). A device array like the cost's
        # masks: a NumPy one would make the kernel compile again (1.5 s).
        active_instances = sum(f.instances for f, s in zip(self.families, self._spec, strict=True) if s[3])
        self._no_masks = jax.device_put(np.zeros((2, active_instances), dtype=bool))
        # The line-search result a plain linearization passes (trial 0), by
        # whether the kernels' outputs are committed to their device (a
        # loaded exported kernel's are): it must match a search's result,
        # or the linearization kernel compiles a second time.
        self._no_search: dict[bool, jax.Array] = {}
        # The linearization queued behind the last line search, at its
        # accepted trial (line_search(..., linearize_after=True)): the
        # penalty weights, that trial's masks and the kernel's vector.
        self._queued: tuple[tuple[float, float], Any, jax.Array] | None = None
        spec, tables, modelled, size, nnz = self._spec, self._tables, self._modelled, self.size, self.hessian_nnz
        keeps = self._scatter_keep
        # With native kernels the dense blocks' J^T r and J^T J are summed in
        # one native call per family (dtamp._block_native): per family, its
        # kept entries' places in the block's lower triangle.
        blocks = None
        #: Which code the kernels run: ``"native"`` (dtamp's native CPU
        #: kernels, :func:`dtamp._config.native_kernels`) or ``"jax"``.
        self.kernels = "native" if _config.native_kernels() else "jax"
        if self.kernels == "native":
            from dtamp import _block_native

            _block_native.ensure_registered()
            blocks = tuple(
                _block_native.lower_entries(keep, f.indices.shape[1])
                for f, keep in zip(self.families, keeps, strict=True)
            )

        def linearize_kernel(start, step, searched, penalty, buffers, masks):
            # At start + 2^-k step, k the accepted trial of a line search's
            # result ``searched`` (none accepted: trial 0, and the result is
            # not used). A plain call passes -0, the point and k = 0: exactly
            # the point, signed zeros included, as in Problem.cost.
            data, scatter, _ = packed.unpack(buffers)
            k = jnp.maximum(searched[0], 0.0).astype(jnp.int32)
            x = start + jnp.asarray(LINE_SEARCH_FRACTIONS)[k] * step
            return _linearize_impl(spec, keeps, x, penalty, data, scatter, masks[0], size, nnz, blocks)

        stages = _cost_stages(self.families, tables[1])

        # One kernel for the cost and the line search (a cost evaluation is a
        # line search of one trial): compiled once, not twice (20 s of
        # wall.yaml's first compile).
        def cost_kernel(x, step, bounds, trials, penalty, near, buffers):
            data, _, shared = packed.unpack(buffers)
            return _line_search_impl(spec, tables, stages, x, step, bounds, trials, penalty, near, data, shared)

        def near_kernel(x, buffers, masks):
            return _near_impl(spec, modelled, x, packed.unpack(buffers)[0], masks[1])

        self._linearize: Callable[..., Any] = jax.jit(linearize_kernel)
        self._cost: Callable[..., Any] = jax.jit(cost_kernel)
        # Problem.cost evaluates the one trial -0 + 1 * x: exactly x, signed zeros included.
        self._negative_zeros = np.full(self.size, -0.0)
        self._near: Callable[..., Any] = jax.jit(near_kernel)
        self._compiled = False
        self._near_compiled = False
        # The point of the last cost evaluation and the violated instances
        # of the active-set families there (device arrays): the linearization
        # that follows an accepted line-search step reuses them instead of
        # evaluating those families' values again. Also the instances with a
        # row within ``near`` of its bound, and the penalty and cost there.
        self._last_cost: _CostPoint | None = None
        # The last linearization: point, penalty weights, the masks it used and its results.
        self._last_linearization: tuple[np.ndarray, tuple[float, float], Any, tuple] | None = None

    # -- structure ---------------------------------------------------------
    def _analyse(self) -> None:
        n = self.size
        # Only the lower triangle of J^T J is stored: CHOLMOD and cholespy
        # read just that half, and it halves the scatter work.
        # Consecutive instances that gather the same variables (the three
        # points of one segment) are summed before scattering: one block of
        # J^T J per run instead of one per instance.
        self._runs = tuple(_run_length(f.indices) for f in self.families)
        keys, positions, offsets = [], [], []
        total = 0
        for fam, run in zip(self.families, self._runs, strict=True):
            idx = fam.indices.astype(np.int64)[::run]
            if len(np.unique(idx[0])) != idx.shape[1]:
                raise ValueError(f"family {fam.name} gathers a variable twice")
            rows_k = np.repeat(idx[:, :, None], idx.shape[1], axis=2).reshape(-1)
            cols_k = np.repeat(idx[:, None, :], idx.shape[1], axis=1).reshape(-1)
            lower = rows_k >= cols_k
            positions.append(lower)
            keys.append(cols_k[lower] * n + rows_k[lower])  # CSC order: column, then row
            offsets.append(total)
            total += int(lower.sum())
        diag = np.arange(n, dtype=np.int64) * (n + 1)
        unique, inverse = np.unique(np.concatenate([*keys, diag]), return_inverse=True)
        self.hessian_rows = (unique % n).astype(np.int32)
        hessian_cols = unique // n
        self.hessian_indptr = np.searchsorted(hessian_cols, np.arange(n + 1)).astype(np.int32)
        self.hessian_nnz = int(unique.size)
        self.diagonal_positions = inverse[total:].astype(np.int32)
        # Block entries above the diagonal go to index nnz (for the host's
        # step-model blocks, ``_run_targets``, and where a run's entry is
        # above the diagonal though another run's is not).
        targets: list[np.ndarray] = []
        for lower, off in zip(positions, offsets, strict=True):
            target = np.full(lower.size, self.hessian_nnz, dtype=np.int32)
            target[lower] = inverse[off : off + int(lower.sum())]
            targets.append(target)
        # The kernels scatter only the block entries on or below the diagonal
        # for some run (``_scatter_keep``, static: about half of each L x L
        # block, the same half for every run of the built-in families), into
        # J^T J data with one extra slot, nnz, for the others; the relative
        # order of the scattered entries is unchanged, so are the sums.
        run_targets = [
            target.reshape(f.instances // run, -1)
            for f, run, target in zip(self.families, self._runs, targets, strict=True)
        ]
        self._scatter_keep = tuple(
            np.flatnonzero((target != self.hessian_nnz).any(axis=0)).astype(np.int32) for target in run_targets
        )
        # Host (NumPy) arrays: the kernels read them packed into device
        # buffers (``PackedTree`` in ``__init__``), the only transfer. Never
        # negative nor out of range: the kernels scatter with
        # ``jax.lax.scatter_add`` (:func:`_scatter_add`), without the index
        # conversion and the select per element that ``.at[].add`` adds.
        self._scatter = tuple(
            (f.indices[::run].astype(np.int32), target[:, keep])
            for f, run, target, keep in zip(self.families, self._runs, run_targets, self._scatter_keep, strict=True)
        )
        self._data = tuple(
            # The weight travels as an argument, not a baked constant, so a
            # solve with other objective weights reuses the compiled kernels.
            (f.indices.astype(np.int32), jax.tree_util.tree_map(np.asarray, f.params), np.float64(f.weight))
            for f in self.families
        )
        tables: dict[str, SharedTable] = {}
        for f in self.families:
            for table, _ in f.shared:
                tables.setdefault(table.key, table)
        order = list(tables)
        # Static: each table's function, and per family the tables it reads.
        self._tables = (
            tuple(tables[k].batch_function or jax.vmap(tables[k].function) for k in order),
            tuple(tuple(order.index(t.key) for t, _ in f.shared) for f in self.families),
        )
        self._shared = (
            tuple(
                (tables[k].indices.astype(np.int32), jax.tree_util.tree_map(np.asarray, tables[k].params))
                for k in order
            ),
            tuple(tuple(rows.astype(np.int32) for _, rows in f.shared) for f in self.families),
        )
        self._table_shapes = [(k, tables[k].indices.shape) for k in order]
        # The kernels' identity (None with user terms), and by it the rows of
        # each family's instances: tracing every residual to count them took
        # most of building a problem (wall.yaml: 1.8 of 2.1 s).
        self._key = self._kernel_key()
        counts = _kernel_cache.row_counts(
            self._key, len(self.families), lambda: [self._family_rows(f) for f in self.families]
        )
        self._rows_per_instance = {id(f): n for f, n in zip(self.families, counts, strict=True)}
        self.rows = int(sum(f.instances * self._rows_per_instance[id(f)] for f in self.families))
        # The families the solver's step model may take rows from.
        self._modelled = tuple(f.kind == "inequality" for f in self.families)
        # Per family and run of instances, where its L x L Jacobian block goes
        # in the J^T J data (``hessian_nnz`` above the diagonal), for the
        # step model's host-side blocks (:meth:`_near_rows`).
        self._run_targets = tuple(run_targets)
        self._lower_target_cache: dict[int, np.ndarray] = {}
        self._spec = tuple(
            (
                f.residual,
                f.kind,
                f.batch_linearize or (jax.vmap(f.linearize) if f.linearize else self._jacobian_mode(f)),
                _active_capacity(f),
                run,
                f.batch_residual or jax.vmap(f.residual),
                f.batch_accumulate,
            )
            for f, run in zip(self.families, self._runs, strict=True)
        )

    def _jacobian_mode(self, fam: ResidualFamily) -> str:
        if fam.jacobian != "auto":
            return fam.jacobian
        return "fwd" if self._rows_per_instance[id(fam)] > fam.indices.shape[1] else "rev"

    @staticmethod
    def _family_rows(fam: ResidualFamily) -> int:
        # Shapes only (NumPy slices, no device work): this runs at build time.
        local = jax.ShapeDtypeStruct((fam.indices.shape[1],), jnp.float64)
        one = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a)[1:], np.asarray(a).dtype), fam.params)
        return int(jax.eval_shape(fam.residual, local, one).shape[0])

    def counts(self) -> list[tuple[str, str, int, int]]:
        """(name, kind, instances, rows) for every family."""
        return [(f.name, f.kind, f.instances, f.instances * self._rows_per_instance[id(f)]) for f in self.families]

    # -- evaluation --------------------------------------------------------
    def compile(self, near_rows: bool = False) -> float:
        """Compile the linearization and cost kernels; returns the seconds spent.

        Called by the solver before iterating, so that compilation and solving
        are timed apart. With the persistent cache (:mod:`dtamp._config`) a
        later process loads the kernels instead of compiling them.
        ``near_rows``: also the kernels of :meth:`linearize_with_near_rows` (the step model).
        """
        start = time.perf_counter()
        if not self._compiled:
            self._compile_kernels()
        if near_rows and not self._near_compiled:
            self.linearize_with_near_rows(np.zeros(self.size), (1.0, 1.0), 0.0)
            self._near_compiled = True
        return time.perf_counter() - start

    def _compile_kernels(self) -> None:
        # A problem of the same structure compiled earlier in this process:
        # its kernels take this one's buffers as arguments, so they serve.
        kept = _kernel_cache.compiled(self._key)
        if kept is not None:
            # Already compiled for these shapes: no warm-up calls.
            self._linearize, self._cost = kept
            self._compiled = True
            return
        x, penalty = jnp.zeros(self.size), jnp.ones(2)
        loaded = _kernel_cache.load_or_export(
            self._key,
            {
                "linearize": (self._linearize, (x, x, jnp.zeros(4), penalty, self._buffers, self._no_masks)),
                "cost": (
                    self._cost,
                    self._cost_arguments(x, x, np.zeros(LINE_SEARCH_TRIALS), 1, (1.0, 1.0), 0.0),
                ),
            },
        )
        if loaded is not None:
            self._linearize, self._cost = jax.jit(loaded["linearize"]), jax.jit(loaded["cost"])
        self.linearize(np.zeros(self.size), (1.0, 1.0))
        self.cost(np.zeros(self.size), (1.0, 1.0))
        _kernel_cache.remember_compiled(self._key, (self._linearize, self._cost))
        self._compiled = True

    def _kernel_key(self) -> str | None:
        """Identity of the compiled kernels, or None when it cannot be known.

        The kernels depend on the residual code, the family structure and the
        constants the built-in terms bake in (segment duration, surfaces,
        robot chains; through the collision families' keys, the fitted
        collision models and the primitives' sizes). User terms may close over anything, so problems with
        them are not cached this way (JAX's own cache still applies).
        """
        if not all(getattr(f.residual, "__module__", "").startswith("dtamp.terms") for f in self.families):
            return None
        ctx = self.context
        parts: list[Any] = [
            ctx.segment_duration,
            {k: np.asarray(v).tolist() for k, v in ctx.surfaces.items()},
            [(g.model.signature(), len(g.robots)) for g in ctx.groups],
            len(self.scene.robots),
            self.size,
            self.hessian_nnz,
            self._table_shapes,
            ROW_BLOCK,
            # The scattered block entries are baked into the kernel and follow
            # from the index values, which the shapes below do not show.
            hashlib.sha256(b"".join(keep.tobytes() for keep in self._scatter_keep)).hexdigest(),
        ]
        for fam, (idx, params, _) in zip(self.families, self._data, strict=True):
            leaves = [(tuple(a.shape), str(a.dtype)) for a in jax.tree_util.tree_leaves(params)]
            parts.append(
                (
                    fam.name,
                    fam.kind,
                    fam.key,
                    fam.active_fraction,
                    fam.screen,
                    fam.batch_residual is not None,
                    fam.batch_linearize is not None,
                    tuple((t.key, rows.shape) for t, rows in fam.shared),
                    tuple(idx.shape),
                    str(jax.tree_util.tree_structure(params)),
                    leaves,
                )
            )
        return _kernel_cache.digest(repr(parts))

    def linearize(self, x: np.ndarray, penalty: tuple[float, float]) -> tuple[float, np.ndarray, np.ndarray, dict]:
        """Cost ||r||^2, gradient J^T r, lower triangle of J^T J (CSC pattern) and violations.

        Called again at the same point and weights (and the same cost
        evaluation there), it returns the same results without evaluating
        (:meth:`discard_reuse`).
        """
        x = np.asarray(x, dtype=np.float64)
        if self._last_cost is None or not np.array_equal(self._last_cost.x, x):
            self.cost(x, penalty)
        assert self._last_cost is not None
        key = _penalty_key(penalty)
        last = self._last_linearization
        if last is not None and last[1] == key and last[2] is self._last_cost.masks and np.array_equal(last[0], x):
            # The same point, weights and masks: the same numbers (the warm-up's
            # last linearization is the main stage's first).
            cost, grad, hess, raw = last[3]
        else:
            queued, self._queued = self._queued, None
            if queued is not None and queued[0] == key and queued[1] is self._last_cost.masks:
                # Queued behind the line search whose accepted trial this is.
                packed = queued[2]
            else:
                packed = self._linearize_at(x, key, self._last_cost.masks)
            cost, raw, grad, hess = self._split_linearization(packed)
            self._last_linearization = (x.copy(), key, self._last_cost.masks, (cost, grad, hess, raw))
        return cost, grad, hess, self._violations(raw)

    def _linearize_at(self, x: np.ndarray, penalty: tuple[float, float], masks: jax.Array) -> jax.Array:
        """The linearization kernel's vector at ``x`` (the kernel's point ``-0 + 1 * x``)."""
        committed = bool(masks.committed)
        searched = self._no_search.get(committed)
        if searched is None:
            zeros = np.zeros(4)
            searched = jax.device_put(zeros, masks.sharding) if committed else jax.device_put(zeros)
            self._no_search[committed] = searched
        weights = np.asarray(penalty, dtype=np.float64)
        return self._linearize(self._negative_zeros, x, searched, weights, self._buffers, masks)

    def discard_reuse(self, *, cost: bool = True, linearization: bool = True) -> None:
        """Forget the last cost evaluation and/or linearization, so that the next call evaluates anew.

        :meth:`cost` and :meth:`linearize` return their last numbers again
        for the same point and weights (bitwise what a new evaluation
        gives); a benchmark timing repeated calls at one point discards them
        first. Without the cost evaluation the linearization evaluates the
        cost first.
        """
        if cost:
            self._last_cost = None
        if linearization:
            self._last_linearization = None
            self._queued = None

    def _split_linearization(self, packed: jax.Array) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The linearization kernel's vector as cost, per-family violations, J^T r and J^T J data."""
        values = np.asarray(packed)
        count = len(self.families)
        raw = values[1 : 1 + count]
        grad = values[1 + count : 1 + count + self.size]
        return float(values[0]), raw, grad, values[1 + count + self.size :]

    def cost(
        self, x: np.ndarray, penalty: tuple[float, float], near: float = 0.0, bound: float = math.inf
    ) -> tuple[float, float]:
        """(total cost, objective part) at x.

        ``near``: also note the active-set families' instances with a row
        below ``near``, for :meth:`linearize_with_near_rows` at this point.
        ``bound``: for a caller that only needs to know whether the cost
        exceeds it (the line search). The families are evaluated in stages
        (:func:`_cost_stages`: the cheap inequality families first, the
        robots' collision families last); when the families evaluated so
        far already sum to more, the later stages are skipped, and the result
        is that partial sum, a lower bound of the cost above ``bound``, with a
        NaN objective. It is the line-search kernel's evaluation of one trial
        (:meth:`line_search`). Without a bound, at the point, weights and
        ``near`` of the last complete evaluation (such as the line search's
        accepted trial), it returns that evaluation's numbers (:meth:`discard_reuse`).
        """
        x = np.asarray(x, dtype=np.float64)
        last = self._last_cost
        if (
            math.isinf(bound)
            and last is not None
            and last.near == near
            and last.penalty == _penalty_key(penalty)
            and np.array_equal(last.x, x)
        ):
            # Evaluated already (the accepted trial of the last line search,
            # or this same call): the kernel would return the same numbers.
            return last.total, last.objective
        bounds = np.full(LINE_SEARCH_TRIALS, bound, dtype=np.float64)
        costs, masks = self._cost(*self._cost_arguments(self._negative_zeros, x, bounds, 1, penalty, near))
        _, total, objective, exceeded = (float(c) for c in np.asarray(costs))
        # A partial evaluation has no instance masks for the linearization.
        self._last_cost = None if exceeded else self._cost_point(x.copy(), masks, near, penalty, total, objective)
        return total, objective

    def _cost_arguments(self, start, step, bounds, trials: int, penalty, near: float) -> tuple:
        """The cost kernel's arguments: trials ``start + 2^-k step`` against ``bounds``."""
        return (
            start,
            step,
            bounds,
            np.int32(trials),
            np.asarray(penalty, dtype=np.float64),
            np.float64(near),
            self._buffers,
        )

    @staticmethod
    def _cost_point(point: np.ndarray, masks: Any, near: float, penalty, total: float, objective: float) -> _CostPoint:
        return _CostPoint(point, masks, near, _penalty_key(penalty), float(total), float(objective))

    def line_search(
        self,
        x: np.ndarray,
        step: np.ndarray,
        bounds: np.ndarray,
        penalty: tuple[float, float],
        near: float = 0.0,
        *,
        linearize_after: bool = False,
    ) -> tuple[int, np.ndarray | None, float, float]:
        """The first trial ``x + 2^-k step`` whose cost is at most ``bounds[k]``, in one kernel call.

        The trials are those of :meth:`cost` with ``bound=bounds[k]`` for
        ``k = 0, 1, ...`` (``len(bounds) == LINE_SEARCH_TRIALS``), each
        cut short the same way; the accepted one is evaluated whole, and the
        linearization at it reuses that evaluation as after :meth:`cost`.
        Doing the backtracking in the kernel spares a call (its dispatch and
        two hand-overs between threads) per rejected trial; the kernel is the
        one :meth:`cost` calls, compiled once. The fractions are powers of
        two, so ``x + 2^-k step`` rounds the same here and on the host.

        ``linearize_after``: also queue the linearization kernel behind the
        search, at its accepted trial with the same penalty weights; the
        next :meth:`linearize` there returns it (the same numbers as
        without, see docs/method.md). For a caller that linearizes after
        every accepted step (the solver without its step model); when no
        trial is accepted, the queued work is wasted.

        Returns:
            (k, point, total cost, objective part) of the accepted trial
            (``point`` is ``x + LINE_SEARCH_FRACTIONS[k] * step``, the point
            the next linearization reuses this evaluation at); -1, None and
            NaNs when none is accepted.
        """
        x = np.asarray(x, dtype=np.float64)
        step = np.asarray(step, dtype=np.float64)
        bounds = np.asarray(bounds, dtype=np.float64)
        if bounds.shape != (LINE_SEARCH_TRIALS,):
            raise ValueError(f"line_search: {bounds.shape} bounds, expected ({LINE_SEARCH_TRIALS},)")
        result, masks = self._cost(*self._cost_arguments(x, step, bounds, LINE_SEARCH_TRIALS, penalty, near))
        self._queued = None
        if linearize_after:
            # Queued on the device behind the search, reading its accepted
            # trial and masks there: no wait for the host in between.
            weights = _penalty_key(penalty)
            self._queued = (weights, masks, self._linearize(x, step, result, np.asarray(weights), self._buffers, masks))
        index, total, objective, _ = np.asarray(result)
        k = int(index)
        if k < 0:
            self._last_cost = None
            return -1, None, math.nan, math.nan
        point = x + LINE_SEARCH_FRACTIONS[k] * step
        self._last_cost = self._cost_point(point, masks, near, penalty, total, objective)
        return k, point.copy(), float(total), float(objective)

    def linearize_with_near_rows(
        self, x: np.ndarray, penalty: tuple[float, float], near: float
    ) -> tuple[float, np.ndarray, np.ndarray, dict, list[NearRows]]:
        """:meth:`linearize` for the solver's step model, and the rows it models.

        The rows: every collision row within ``near`` of its bound (satisfied
        or not) and every violated inequality row, with values and Jacobians
        at x. The active-set (robot collision) families are left out of
        ``J^T r`` and ``J^T J``: all their violated rows are among those
        rows, which the step model takes as they are (``in_hessian`` False),
        so they are differentiated once. The cost is :meth:`cost`'s at x and
        the violations include theirs.
        """
        x = np.asarray(x, dtype=np.float64)
        # Returns at once when the last evaluation is at this point, weights and near.
        self.cost(x, penalty, near)
        assert self._last_cost is not None
        _, raw, grad, hess = self._split_linearization(self._linearize_at(x, penalty, self._no_masks))
        violations = self._violations(raw)
        rows = self._near_rows(x)
        for part in rows:
            if not part.in_hessian and part.values.size:
                worst = float(np.max(np.maximum(0.0, -part.values)))
                violations[part.family] = max(violations.get(part.family, 0.0), worst)
        return self._last_cost.total, np.asarray(grad), np.asarray(hess), violations, rows

    def _near_rows(self, x: np.ndarray) -> list[NearRows]:
        """Per inequality family, the instances with a modelled row at x (the last cost point)."""
        assert self._last_cost is not None and np.array_equal(self._last_cost.x, x)
        near = self._last_cost.near
        parts = self._near(x, self._buffers, self._last_cost.masks)
        positions = [k for k, modelled in enumerate(self._modelled) if modelled]
        # Two transfers: the counts, then the arrays of the families with near
        # instances (not four per family, nor the padded buffers of the others).
        counts = jax.device_get([count for _, count, _, _ in parts])
        taken = [(k, int(c), part) for k, c, part in zip(positions, counts, parts, strict=True) if int(c)]
        fetched = jax.device_get([(order, value, jac) for _, _, (order, _, value, jac) in taken])
        out = []
        for (k, count, _), (order, value, jac) in zip(taken, fetched, strict=True):
            fam = self.families[k]
            instances = order[:count]
            value = value[:count]
            rows = _near_mask(value, near if fam.near_model else 0.0)
            out.append(
                NearRows(
                    family=fam.name,
                    position=k,
                    weight=float(fam.weight),
                    instances=instances,
                    values=value,
                    jacobian=jac[:count].reshape(count, value.shape[1], -1),
                    indices=fam.indices[instances],
                    lower_targets=self._lower_targets(k)[instances // self._runs[k]],
                    rows=rows,
                    in_hessian=not self._spec[k][3],
                )
            )
        return out

    def _lower_targets(self, k: int) -> np.ndarray:
        """Per run of family ``k``, the J^T J data positions of its local pairs i >= j (:class:`NearRows`).

        Built on first use, from ``_run_targets``: of the entries (i, j) and
        (j, i) one is stored, and the other targets ``nnz``, the largest.
        """
        cached = self._lower_target_cache.get(k)
        if cached is None:
            targets = self._run_targets[k]
            local = self.families[k].indices.shape[1]
            first, second = lower_pairs(local)
            cached = np.minimum(targets[:, first * local + second], targets[:, second * local + first])
            self._lower_target_cache[k] = cached
        return cached

    def _violations(self, raw: np.ndarray) -> dict[str, float]:
        result: dict[str, float] = {}
        for fam, value in zip(self.families, raw, strict=True):
            if fam.kind == "objective":
                continue
            result[fam.name] = max(result.get(fam.name, 0.0), float(value))
        return result

    def violation_details(self, x: np.ndarray) -> list[dict[str, Any]]:
        """Per instance violations, largest first: family, subject, time, amount."""
        details = []
        for fam, (idx, params, _) in zip(self.families, self._data, strict=True):
            if fam.kind == "objective":
                continue
            values = np.asarray(jax.vmap(fam.residual)(jnp.asarray(x)[idx], params))
            amount = np.abs(values) if fam.kind == "equality" else np.maximum(0.0, -values)
            per_instance = amount.max(axis=1)
            for k in np.flatnonzero(per_instance > 0):
                details.append(
                    {
                        "family": fam.name,
                        "subject": fam.subjects[k] if fam.subjects else "",
                        "t": float(fam.times[k]) if fam.times is not None else None,
                        "amount": float(per_instance[k]),
                    }
                )
        details.sort(key=lambda d: -d["amount"])
        return details


def _penalty_key(penalty: Sequence[float]) -> tuple[float, float]:
    """The penalty weights as Python floats: how reused evaluations and the queued linearization are keyed."""
    return float(penalty[0]), float(penalty[1])


def take(array: jax.Array, indices: jax.Array) -> jax.Array:
    """``array[indices]`` (along the first axis) for traced indices known to be in range.

    Plain indexing wraps negative indices with a select per element; the
    kernels' gather indices come from the problem's analysis or from
    ``jnp.nonzero`` and are never negative nor out of range.
    """
    return array.at[indices].get(mode="promise_in_bounds", wrap_negative_indices=False)


def _family_terms(residual, kind, weight, mode, x, penalty, idx, params):
    """Values, scaled residuals and their Jacobian for one family.

    ``mode``: ``"fwd"`` or ``"rev"`` (autodiff of ``residual``), or a
    callable linearizing all instances at once (``batch_linearize``, or
    ``linearize`` vmapped).
    """

    def with_aux(local, p):
        value = residual(local, p)
        return value, value

    if callable(mode):
        value, jac = mode(take(x, idx), params)  # pyright: ignore[reportGeneralTypeIssues]
    else:
        differentiate = jax.jacfwd if mode == "fwd" else jax.jacrev
        jac, value = jax.vmap(differentiate(with_aux, has_aux=True))(take(x, idx), params)
    if kind == "objective":
        scale = jnp.sqrt(weight)
        return value, scale * value, scale * jac
    if kind == "equality":
        scale = jnp.sqrt(weight * penalty[0])
        return value, scale * value, scale * jac
    # Cubic penalty mu * max(0, -c)^3 as the square of mu^0.5 * v^1.5.
    scale = jnp.sqrt(weight * penalty[1])
    violation = jnp.maximum(0.0, -value)
    r = scale * violation**1.5
    dr = -1.5 * scale * jnp.sqrt(violation)
    return value, r, dr[..., None] * jac


def _active_capacity(family: ResidualFamily) -> int:
    """Instances per chunk of a family's active-set linearization (0: no active set)."""
    if family.active_fraction is None or family.kind != "inequality":
        return 0
    capacity = int(np.ceil(family.active_fraction * family.instances))
    return capacity if capacity < family.instances else 0


_SCATTER_1D = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)


def _scatter_add(operand, indices, updates):
    """``operand.at[indices].add(updates)`` for indices known in range, in the given order.

    ``.at[].add`` converts the indices and wraps negative ones with a select
    per element; these come from the problem's analysis and are never out
    of range, so the scatter is promised in bounds.
    """
    return jax.lax.scatter_add(
        operand,
        indices.reshape(-1, 1),
        updates.reshape(-1),
        _SCATTER_1D,
        indices_are_sorted=False,
        unique_indices=False,
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def _accumulate(terms, grad, hess, run_idx, target, keep, violated_rows=None, native_entries=None):
    """Add one family's J^T r and J^T J blocks; rows of runs of instances are stacked first.

    ``keep``: the block entries scattered (flat positions in L x L, static),
    ``target`` their places in ``hess`` (nnz, its last slot, where a run's
    entry is above the diagonal). ``violated_rows`` ([runs, rows] booleans,
    one instance per run): J^T J sums only these rows (:func:`_violated_row_blocks`).
    ``native_entries``: sum both in one native call instead, with these
    places of the kept entries in the block's lower triangle
    (:mod:`dtamp._block_native`).
    """
    _value, r, jac = terms
    runs, local = run_idx.shape
    r = r.reshape(runs, -1)
    jac = jac.reshape(runs, -1, local)
    if native_entries is not None and violated_rows is None:
        from dtamp import _block_native

        grad, hess = _block_native.accumulate(r, jac, run_idx, target, native_entries, grad, hess)
        return jnp.sum(r * r), grad, hess
    grad = _scatter_add(grad, run_idx, jnp.einsum("im,iml->il", r, jac))
    if violated_rows is None:
        blocks = jnp.einsum("iml,imk->ilk", jac, jac)
    else:
        blocks = _violated_row_blocks(jac, violated_rows)
    hess = _scatter_add(hess, target, blocks.reshape(runs, local * local)[:, keep])
    return jnp.sum(r * r), grad, hess


#: J^T J of an active-set instance sums its violated rows this many at a
#: time (:func:`_violated_row_blocks`); families with fewer rows than twice
#: this sum them all.
ROW_BLOCK = 16


def _violated_row_blocks(jac, violated_rows):
    """``J^T J`` per instance ([I, n, n]) over its violated rows only.

    A satisfied row of the cubic penalty has a zero Jacobian row, so the
    sum over the violated ones is the whole of ``J^T J``. A collision
    instance has tens of rows (pairs) of which a few are violated: the
    violated rows are moved to the front, in their order, and summed
    ``ROW_BLOCK`` at a time until every instance's are done (one block
    nearly always), instead of one product over every row.
    """
    instances, rows, n = jac.shape
    if rows < 2 * ROW_BLOCK:
        return jnp.einsum("iml,imk->ilk", jac, jac)
    counts = jnp.sum(violated_rows, axis=1)
    blocks = -(-rows // ROW_BLOCK)
    # Violated rows first, in row order, each moved to its rank among them
    # (a scatter: XLA's sort, as argsort, cost about as much as the products).
    # The slots after them stay row 0 and are masked below.
    slots = jnp.where(violated_rows, jnp.cumsum(violated_rows, axis=1) - 1, blocks * ROW_BLOCK)
    order = jnp.zeros((instances, blocks * ROW_BLOCK), jnp.int32)
    order = order.at[jnp.arange(instances)[:, None], slots].set(
        jnp.broadcast_to(jnp.arange(rows, dtype=jnp.int32), (instances, rows)), mode="drop"
    )

    def block(state):
        b, total = state
        picked = jax.lax.dynamic_slice_in_dim(order, b * ROW_BLOCK, ROW_BLOCK, axis=1)
        part = jnp.take_along_axis(jac, picked[:, :, None], axis=1)
        valid = b * ROW_BLOCK + jnp.arange(ROW_BLOCK)[None, :] < counts[:, None]
        part = jnp.where(valid[:, :, None], part, 0.0)
        product = jnp.einsum("iml,imk->ilk", part, part)
        return b + 1, product if total is None else total + product

    # The first block outside the loop (nearly always the only one): no sum with zeros.
    state = block((jnp.zeros((), jnp.int32), None))
    return jax.lax.while_loop(lambda s: s[0] * ROW_BLOCK < jnp.max(counts), block, state)[1]


def _active_set_terms(
    residual, kind, weight, mode, capacity, run, violated, x, penalty, idx, params, grad, hess, target, keep
):
    """Linearize only the instances with a violated row, ``capacity`` at a time.

    ``violated`` comes from the cost evaluation at the same point
    (:func:`_cost_impl`), so the family's values are not evaluated twice.
    Usually one chunk holds them all; a loop rather than a second branch
    that differentiates every instance keeps one copy of the Jacobian code
    in the compiled kernel (a ``lax.cond`` with both took minutes to compile
    for the V-A scenes).
    """
    count = jnp.sum(violated)
    instances = idx.shape[0]
    chunks = -(-instances // capacity)
    # Violated instances first, padded to whole chunks with instance 0.
    order = jnp.nonzero(violated, size=chunks * capacity, fill_value=0)[0]

    def chunk(state):
        c, cost, worst, grad, hess = state
        active = jax.lax.dynamic_slice(order, (c * capacity,), (capacity,))
        valid = (c * capacity + jnp.arange(capacity) < count)[:, None]
        sub = jax.tree_util.tree_map(lambda a: take(a, active), params)
        chunk_value, r, jac = _family_terms(residual, kind, weight, mode, x, penalty, take(idx, active), sub)
        r, jac = jnp.where(valid, r, 0.0), jnp.where(valid[:, :, None], jac, 0.0)
        # Satisfied instances add no violation, so the largest is among these.
        worst = jnp.maximum(worst, jnp.max(jnp.where(valid, jnp.maximum(0.0, -chunk_value), 0.0)))
        rows = valid & _violated_mask(chunk_value)
        # Each active instance is a run of its own, with its run's targets.
        part, grad, hess = _accumulate(
            (chunk_value, r, jac), grad, hess, take(idx, active), take(target, active // run), keep, rows
        )
        return c + 1, cost + part, worst, grad, hess

    state = (jnp.zeros((), jnp.int32), jnp.zeros(()), jnp.zeros(()), grad, hess)
    _, cost, worst, grad, hess = jax.lax.while_loop(lambda s: s[0] * capacity < count, chunk, state)
    return cost, grad, hess, worst


def _linearize_impl(spec, keeps, x, penalty, data, scatter, violated, size, nnz, blocks=None):
    """The linearization kernel's vector; ``blocks``: per family, the native sums' entries (:func:`_accumulate`)."""
    cost = jnp.zeros(())
    grad = jnp.zeros(size)
    # One slot more: nnz takes the block entries above the diagonal.
    hess = jnp.zeros(nnz + 1)
    raw = []
    masks = _family_masks(violated, spec, data)
    entries = blocks if blocks is not None else (None,) * len(spec)
    for family, keep, (idx, params, weight), (run_idx, target), native in zip(
        spec, keeps, data, scatter, entries, strict=True
    ):
        residual, kind, mode, capacity, run, _, accumulate = family
        if capacity:
            instances = next(masks)  # the violated ones, from the cost evaluation
            if accumulate is not None:
                scale = jnp.sqrt(weight * penalty[1])
                part, grad, hess, violation = accumulate(
                    x, idx, params, instances, scale, grad, hess, target, keep, run
                )
            else:
                part, grad, hess, violation = _active_set_terms(
                    residual, kind, weight, mode, capacity, run, instances, x, penalty, idx, params, grad, hess,
                    target, keep,
                )  # fmt: skip
            cost = cost + part
            raw.append(violation)
            continue
        terms = _family_terms(residual, kind, weight, mode, x, penalty, idx, params)
        part, grad, hess = _accumulate(terms, grad, hess, run_idx, target, keep, native_entries=native)
        cost = cost + part
        value = terms[0]
        if kind == "equality":
            raw.append(jnp.max(jnp.abs(value)))
        elif kind == "inequality":
            raw.append(jnp.max(jnp.maximum(0.0, -value)))
        else:
            raw.append(jnp.zeros(()))
    # One vector, one transfer to the host: cost, per-family violations, J^T r, J^T J.
    return jnp.concatenate([cost[None], jnp.stack(raw), grad, hess[:nnz]])


def _cost_impl(spec, tables, stages, x, penalty, near, bound, data, shared):
    """[total, objective part, 1 if partly evaluated] and the active-set families' violated and near instances.

    The families are evaluated stage by stage (``stages``, per family, see
    :func:`_cost_stages`). After each stage but the last, when the parts so
    far already sum to more than ``bound``, the later stages (the collision
    families, most of a cost evaluation) are skipped, and the total is that
    partial sum. The parts are added in family order either way: rounding is
    monotone, so a partial sum of these non-negative parts (weights >= 0 are
    checked when the problem is built) never exceeds the whole, and the
    complete total is the sum it was without the bound.
    """
    functions, reads = tables
    table_data, family_rows = shared
    order = sorted(set(stages))
    instances = sum(idx.shape[0] for (_, _, _, capacity, *_), (idx, _, _) in zip(spec, data, strict=True) if capacity)

    def ordered_sum(parts):
        total = jnp.zeros(())
        for part in parts:
            if part is not None:
                total = total + part
        return total

    def evaluate(position, parts, masks, values):
        stage = order[position]
        members = [k for k in range(len(spec)) if stages[k] == stage]
        if values is None and any(reads[k] for k in members):
            values = [fn(take(x, idx), params) for fn, (idx, params) in zip(functions, table_data, strict=True)]
        parts, masks = list(parts), dict(masks)
        for k in members:
            (_, kind, _, capacity, _, batch, _), (idx, params, weight) = spec[k], data[k]
            if reads[k]:
                assert values is not None  # computed above for the first stage that reads them
                rows = family_rows[k]
                value = batch(
                    take(x, idx), params, tuple(take(values[t], r) for t, r in zip(reads[k], rows, strict=True))
                )
            else:
                value = batch(take(x, idx), params)
            if capacity:
                masks[k] = (jnp.any(_violated_mask(value), axis=1), jnp.any(_near_mask(value, near), axis=1))
            parts[k] = _family_cost(kind, weight, penalty, value)
        if position + 1 == len(order):
            objective = ordered_sum(part if s[1] == "objective" else None for part, s in zip(parts, spec, strict=True))
            mask = [masks[k] for k in sorted(masks)]
            stacked = (
                jnp.stack([jnp.concatenate([m[0] for m in mask]), jnp.concatenate([m[1] for m in mask])])
                if mask
                else jnp.zeros((2, 0), bool)
            )
            return jnp.stack([ordered_sum(parts), objective, jnp.zeros(())]), stacked
        partial = ordered_sum(parts)

        def exceeded(_):
            return jnp.stack([partial, jnp.full((), jnp.nan), jnp.ones(())]), jnp.zeros((2, instances), bool)

        return jax.lax.cond(partial > bound, exceeded, lambda _: evaluate(position + 1, parts, masks, values), None)

    # Cost, objective and the flag in one array: one transfer to the host.
    return evaluate(0, [None] * len(spec), {}, None)


#: Trials of :meth:`Problem.line_search`, and their step fractions 1, 1/2, ..., 1/64.
LINE_SEARCH_TRIALS = 7
LINE_SEARCH_FRACTIONS = tuple(0.5**k for k in range(LINE_SEARCH_TRIALS))


def _line_search_impl(spec, tables, stages, x, step, bounds, trials, penalty, near, data, shared):
    """The first of ``trials`` trials ``x + 2^-k step`` with a cost <= ``bounds[k]``.

    Each trial is :func:`_cost_impl` with its bound (cut short when the
    cheap stages already exceed it). Returns [k, total, objective, 1 if
    partly evaluated] of the last trial evaluated, with its masks; k is -1
    when none passed. :meth:`Problem.cost` is one trial from ``x = -0``
    with ``step`` the point.
    """
    costs_shape, masks_shape = jax.eval_shape(
        lambda: _cost_impl(spec, tables, stages, x, penalty, near, bounds[0], data, shared)
    )

    def trial(state):
        k, fraction, _, _, _ = state
        costs, masks = _cost_impl(spec, tables, stages, x + fraction * step, penalty, near, bounds[k], data, shared)
        passed = jnp.isfinite(costs[0]) & (costs[0] <= bounds[k])
        return k + 1, fraction * 0.5, passed, costs, masks

    state = (
        jnp.zeros((), jnp.int32),
        jnp.ones(()),
        jnp.zeros((), bool),
        jnp.zeros(costs_shape.shape, costs_shape.dtype),
        jnp.zeros(masks_shape.shape, masks_shape.dtype),
    )
    k, _, passed, costs, masks = jax.lax.while_loop(lambda s: ~s[2] & (s[0] < trials), trial, state)
    index = jnp.where(passed, k - 1, -1).astype(costs.dtype)
    return jnp.concatenate([index[None], costs]), masks


def _cost_stages(families: Sequence[ResidualFamily], reads: Sequence[tuple[int, ...]]) -> tuple[int, ...]:
    """Per family, its stage in a bounded cost evaluation (:func:`_cost_impl`).

    The line search rejects most trials (docs/method.md, "Trials rejected
    early"); each stage ends with a test of the bound, so the families that
    reject many trials for little work go first:

    0. the cheap inequality families (outside the active set, reading no
       shared table: bounds, joint limits, the objects' collisions), whose
       cubic penalties a crossed bound makes large;
    1. the active-set families of ``ResidualFamily.screen`` 2 (the robots
       against obstacles and the floor, which most rejected steps run into);
    2. the other cheap families (objectives, equalities);
    3. those of ``screen`` 1 (robot against robot);
    4. the other active-set families.
    """

    def stage(family: ResidualFamily, read: tuple[int, ...]) -> int:
        if not _active_capacity(family) and not read:
            return 0 if family.kind == "inequality" else 2
        return {2: 1, 1: 3}.get(family.screen, 4)

    return tuple(stage(f, read) for f, read in zip(families, reads, strict=True))


def _family_cost(kind, weight, penalty, value):
    """One family's part of the penalized cost from its values."""
    if kind == "objective":
        return weight * jnp.sum(value * value)
    if kind == "equality":
        return weight * penalty[0] * jnp.sum(value * value)
    return weight * penalty[1] * jnp.sum(jnp.maximum(0.0, -value) ** 3)


def _family_masks(flat, spec, data):
    """Per active-set family, in order, its part of the concatenated instance mask ``flat``."""
    parts, offset = [], 0
    for (_, _, _, capacity, *_), (idx, _, _) in zip(spec, data, strict=True):
        if capacity:
            parts.append(flat[offset : offset + idx.shape[0]])
            offset += idx.shape[0]
    return iter(parts)


def _violated_mask(value):
    """Rows below 0; a non-finite row counts as violated, so that it reaches the cost.

    The cost evaluation's violated instances and the linearization's
    violated rows (:func:`_violated_row_blocks`) are both this.
    """
    return ~(value >= 0.0)


def _near_mask(value, near):
    """Rows below ``near`` (non-finite ones included), except rows exactly at 0.

    A row at exactly 0 is, in practice, a hand-object collision row switched
    off by its association weight (``hand_switch`` in terms/collision.py):
    zero with a zero Jacobian, so it adds nothing to the step model, and a
    held object's rows would otherwise make most of its instances near.
    """
    return ~(value >= near) & (value != 0.0)


#: The step model differentiates an active-set family's near instances this
#: many chunks at most (one chunk, 1/8 of the family, when few are near).
NEAR_CHUNKS = 8


def _near_impl(spec, modelled, x, data, close):
    """Per inequality family: its near instances (first), their count, values and raw Jacobians.

    ``close``: the cost's near instances of every active-set family. Such a
    family is differentiated ``NEAR_CHUNKS``-th of its instances at a time,
    only as many chunks as it has near instances; the others whole (the
    host keeps their modelled rows).
    """
    out = []
    masks = _family_masks(close, spec, data)
    for (residual, _, mode, active, *_), (idx, params, _), take in zip(spec, data, modelled, strict=True):
        mask = next(masks) if active else None
        if not take:
            continue
        if mask is None:
            # Small families: every instance; the host keeps the near rows.
            value, _, jac = _family_terms(residual, "objective", 1.0, mode, x, None, idx, params)
            out.append((jnp.arange(idx.shape[0]), jnp.asarray(idx.shape[0]), value, jac))
            continue
        out.append(_near_chunks(residual, mode, x, idx, params, mask))
    return tuple(out)


def _near_chunks(residual, mode, x, idx, params, mask):
    """An active-set family's near instances (first), count, values and raw Jacobians, by chunks."""
    count = jnp.sum(mask)
    chunk = -(-idx.shape[0] // NEAR_CHUNKS)
    order = jnp.nonzero(mask, size=chunk * NEAR_CHUNKS, fill_value=0)[0]

    def terms(picked):
        sub = jax.tree_util.tree_map(lambda a: take(a, picked), params)
        value, _, jac = _family_terms(residual, "objective", 1.0, mode, x, None, take(idx, picked), sub)
        return value, jac

    value_shape, jac_shape = jax.eval_shape(terms, order[:chunk])

    def body(state):
        c, values, jacs = state
        start = c * chunk
        value, jac = terms(jax.lax.dynamic_slice(order, (start,), (chunk,)))
        zero = jnp.zeros((), start.dtype)
        values = jax.lax.dynamic_update_slice(values, value, (start, zero))
        jacs = jax.lax.dynamic_update_slice(jacs, jac, (start, zero, zero))
        return c + 1, values, jacs

    state = (
        jnp.zeros((), jnp.int32),
        jnp.zeros((order.shape[0], *value_shape.shape[1:])),
        jnp.zeros((order.shape[0], *jac_shape.shape[1:])),
    )
    _, values, jacs = jax.lax.while_loop(lambda st: st[0] * chunk < count, body, state)
    return order, count, values, jacs


def _run_length(indices: np.ndarray) -> int:
    """c such that instances come in runs of c identical index rows (the
    points of one segment), else 1."""
    count = indices.shape[0]
    run = 1
    while run < count and np.array_equal(indices[run], indices[0]):
        run += 1
    if run > 1 and count % run == 0:
        grouped = indices.reshape(count // run, run, -1)
        if np.array_equal(grouped, np.broadcast_to(grouped[:, :1], grouped.shape)):
            return run
    return 1


def build_problem(scene: Scene, extra_terms: Sequence[TermBuilder] = ()) -> Problem:
    """Transcribe a scene: layout, all registered terms plus ``extra_terms``."""
    import dtamp.terms  # noqa: F401  (registers the built-in terms)

    layout = Layout(scene)
    context = TranscriptionContext(
        scene=scene,
        layout=layout,
        groups=robot_groups(scene),
        segment_duration=scene.horizon / scene.segments,
        surfaces=surface_height_params(scene.surfaces),
    )
    families: list[ResidualFamily] = []
    for builder in [*_TERMS.values(), *extra_terms]:
        families.extend(builder(context))
    return Problem(scene, families, context)


def initial_guess(problem: Problem) -> np.ndarray:
    """Initialization of section V: robots at rest, weights 1/max(M, P), objects per setting.

    The weights start at ``solver.initial_weight``, by default 1/max(M, P)
    for M robots and P objects (the paper's 0.5 for two robots), so that no
    object's weights sum to more than one and no robot starts over capacity.

    ``hold_then_goal`` keeps each object at its start pose on every node but
    the last, which is at the goal (experiment V-A); ``linear`` interpolates
    position and rotation vector from start to goal; ``windows`` does so for
    object j only inside the j-th of P equal, non-overlapping time windows
    (the schedule heuristic of Fig. 6, experiment V-B), after a window in
    which each drawer with contents opens (V-C).
    """
    scene, layout = problem.scene, problem.layout
    x = np.zeros(layout.size)
    nodes = scene.nodes
    for i, robot in enumerate(scene.robots):
        x[layout.joint[i]] = np.broadcast_to(robot.rest, (nodes, robot.model.dof))
    windows = _task_windows(scene)
    for d, drawer in enumerate(scene.drawers):
        if scene.solver.object_init == "windows" and drawer.contents:
            # The drawer opens in its window (before its contents move), then stays open.
            first, last = windows[f"drawer:{d}"]
            alpha = np.clip((np.arange(nodes) - first) / max(last - first, 1), 0.0, 1.0)
            x[layout.joint[drawer.robot]] = (alpha * drawer.travel)[:, None]
            x[layout.joint_rate[drawer.robot][first + 1 : last]] = drawer.travel / _window_duration(scene, first, last)
    for j, obj in enumerate(scene.objects):
        start, goal = _object_ends(obj)
        if scene.solver.object_init in ("linear", "windows"):
            # ``windows`` (Fig. 6): object j moves only inside its window;
            # ``linear``: one window spanning the whole horizon.
            first, last = windows.get(f"object:{j}", (0, nodes - 1))
            alpha = np.clip((np.arange(nodes) - first) / max(last - first, 1), 0.0, 1.0)[:, None]
            poses = (1 - alpha) * start + alpha * goal
            rates = np.zeros((nodes, 6))
            rates[first + 1 : last] = (goal - start) / _window_duration(scene, first, last)
            holder = next((dd for dd in scene.drawers if j in dd.contents), None)
            lift = initial_lift(scene, j)
            if lift > 0.0:
                phase = np.pi * alpha[:, 0]
                poses[:, 2] += lift * np.sin(phase)
                rates[first + 1 : last, 2] += (
                    lift * np.pi / _window_duration(scene, first, last) * np.cos(phase[first + 1 : last])
                )
            if holder is not None and f"drawer:{scene.drawers.index(holder)}" in windows:
                # Until its own window, an object in a drawer rides along as the drawer opens.
                axis = holder.pose.rotation[:, 0]
                shift = axis * x[layout.joint[holder.robot]][:, :1]
                poses[: first + 1, :3] += shift[: first + 1]
                poses[first + 1 :, :3] += (1 - alpha[first + 1 :]) * shift[first]
                rates[: first + 1, :3] += axis * x[layout.joint_rate[holder.robot]][: first + 1, :1]
                rates[first + 1 : last, :3] -= shift[first] / _window_duration(scene, first, last)
            x[layout.pose_rate[j]] = rates
        else:
            poses = np.broadcast_to(start, (nodes, 6)).copy()
            poses[-1] = goal
        x[layout.pose[j]] = poses
        d = resting_index(obj.start.rotation)
        rest = np.zeros(RESTING_ORIENTATIONS)
        rest[d if d is not None else 0] = 1.0
        x[layout.rest[j]] = rest
    weight = scene.solver.initial_weight
    weight = weight if weight >= 0 else 1.0 / max(len(scene.robots), len(scene.objects))
    x[layout.weight] = weight
    x[layout.handle_weight] = weight
    if scene.solver.weight_init == "reach":
        x[layout.weight] = _reach_weights(problem, x, weight)
    for drawer in scene.drawers:
        # A drawer holds what starts inside it (V-C: initialized to 1), nothing else.
        x[layout.weight[drawer.robot]] = 0.0
        for j in drawer.contents:
            x[layout.weight[drawer.robot, j]] = 1.0
    # Grasp angle: approach the object from above at its start pose.
    from dtamp.terms.grasp import top_down_theta

    for j, obj in enumerate(scene.objects):
        x[layout.theta[:, j]] = top_down_theta(obj)
    if scene.solver.grasp_init == "alternate":
        x[layout.delta] = _alternate_offsets(scene)
    if layout.orientation.size:
        x[layout.orientation] = 1.0 / layout.orientation.shape[-1]
    return x


def _object_ends(obj: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal poses (position, rotation vector; the goal's nearest the start's) of the initial path."""
    start_rv = matrix_to_rotvec_np(obj.start.rotation)
    goal_rv = _closest_rotvec(matrix_to_rotvec_np(obj.goal.rotation), start_rv)
    return np.concatenate([obj.start.position, start_rv]), np.concatenate([obj.goal.position, goal_rv])


def initial_lift(scene: Scene, j: int) -> float:
    """Amplitude (m) by which object j's initial path is lifted over obstacles; 0 when it is not.

    Only ``linear`` and ``windows`` paths are lifted; not that of an object
    in a drawer (its path starts with the drawer opening), nor one whose
    window is a single segment (no node inside it to lift); see
    :func:`dtamp._lift.lift_amplitude`.
    """
    if scene.solver.object_init not in ("linear", "windows") or any(j in d.contents for d in scene.drawers):
        return 0.0
    first, last = _task_windows(scene).get(f"object:{j}", (0, scene.nodes - 1))
    if last - first < 2:
        return 0.0
    return lift_amplitude(scene, j, *_object_ends(scene.objects[j]))


def _alternate_offsets(scene: Scene) -> np.ndarray:
    """``solver.grasp_init: alternate``: [robots, objects] initial grasp offsets delta_ij.

    A handover needs two grippers on one object at once. Started at the same
    offset, the robot-robot collision rows push them apart in the angle theta
    as readily as along the object, and a chain of handovers can stall with
    two neighbours on one end (chain_4 and chain_5 with collisions did). So
    the manipulators (drawers excluded), in scene order, start at alternating
    halves: +1/2, -1/2, +1/2... of the offset bound.
    """
    from dtamp.terms.grasp import delta_bounds

    drawers = {d.robot for d in scene.drawers}
    sign = np.ones(len(scene.robots))
    arms = [i for i in range(len(scene.robots)) if i not in drawers]
    sign[arms] = np.where(np.arange(len(arms)) % 2 == 0, 1.0, -1.0)
    sign[list(drawers)] = 0.0
    half = np.array([delta_bounds(obj)[1] for obj in scene.objects])
    return 0.5 * sign[:, None] * half[None, :]


#: Radius (m) of the ball around a point in which a robot's sampled
#: end-effector positions are counted (``solver.weight_init: reach``).
REACH_RADIUS = 0.1


def _reach_weights(problem: Problem, x: np.ndarray, fallback: float) -> np.ndarray:
    """``solver.weight_init: reach``: w_ij per segment from how well each robot reaches object j there.

    For each robot, a fixed cloud of end-effector positions at random joint
    values (``RobotModel.workspace_points``) serves as a capability map: the
    number of its points within ``REACH_RADIUS`` of a position measures how
    many ways the robot has of reaching it (zero: out of reach; few: at the
    edge of the workspace). In a segment where object j moves in the initial
    guess ``x``, the robots share the object in proportion to that count at
    the object's position in the middle of the segment; where nobody
    reaches it everybody keeps ``fallback``; where it rests, nobody holds it
    (0). A robot given several objects in one segment has its weights scaled
    to sum to one (capacity). Collisions are ignored.
    """
    from scipy.spatial import KDTree

    scene, layout = problem.scene, problem.layout
    ordinary = [i for i in range(len(scene.robots)) if scene.drawer_of(i) is None]
    trees = {i: KDTree(scene.robots[i].model.workspace_points()) for i in ordinary}
    weights = np.array(x[layout.weight])
    for j in range(len(scene.objects)):
        pose = x[layout.pose[j]]
        for s in range(scene.segments):
            # Resting: neither position nor orientation changes over the segment.
            if np.allclose(pose[s], pose[s + 1], atol=1e-9):
                weights[ordinary, j, s] = 0.0
                continue
            middle = 0.5 * (pose[s, :3] + pose[s + 1, :3])
            counts = np.array(
                [
                    trees[i].query_ball_point(
                        scene.robots[i].mount.rotation.T @ (middle - scene.robots[i].mount.position),
                        REACH_RADIUS,
                        return_length=True,
                    )
                    for i in ordinary
                ],
                dtype=float,
            )
            weights[ordinary, j, s] = counts / counts.sum() if counts.sum() > 0 else fallback
    total = weights[ordinary].sum(axis=1, keepdims=True)
    weights[ordinary] = weights[ordinary] / np.maximum(total, 1.0)
    return weights


def _task_windows(scene: Scene) -> dict[str, tuple[int, int]]:
    """``solver.object_init: windows``: consecutive node windows sharing out segments 1..N-1.

    The tasks, in order: every drawer with contents (opened in its window),
    then every object. The robots start at rest, so nothing can move during
    the first segment.
    """
    if scene.solver.object_init != "windows":
        return {}
    tasks = [f"drawer:{d}" for d, drawer in enumerate(scene.drawers) if drawer.contents]
    tasks += [f"object:{j}" for j in range(len(scene.objects))]
    span = scene.segments - 1
    return {
        task: (1 + int(k * span / len(tasks)), 1 + int((k + 1) * span / len(tasks))) for k, task in enumerate(tasks)
    }


def _window_duration(scene: Scene, first: int, last: int) -> float:
    return max(last - first, 1) * scene.horizon / scene.segments


def warmup_mask(problem: Problem) -> np.ndarray:
    """Variables frozen during the warm-up stage: object trajectories, and the
    association weights when ``solver.warmup_freeze_weights`` is set."""
    layout = problem.layout
    mask = np.zeros(layout.size, dtype=bool)
    for j in range(len(problem.scene.objects)):
        mask[layout.pose[j]] = True
        mask[layout.pose_rate[j]] = True
    if problem.scene.solver.warmup_freeze_weights:
        mask[layout.weight] = True
        mask[layout.handle_weight] = True
    return mask


def _closest_rotvec(rotvec: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The rotation vector of the same rotation nearest to ``reference``."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return rotvec
    axis = rotvec / angle
    candidates = [axis * (angle + 2 * np.pi * k) for k in (-1, 0, 1)]
    return min(candidates, key=lambda c: float(np.linalg.norm(c - reference)))
