"""Native sums of the dense Jacobian blocks into ``J^T r`` and ``J^T J``, for the linearization.

A family outside the active set adds, per run of instances (the evaluation
points of one segment, which gather the same variables), its block's
``J^T r`` to the gradient and the kept entries of its ``L x L`` block of
``J^T J`` to the Hessian data (:func:`dtamp._transcription._accumulate`).
In XLA that is a batched product of whole blocks, a gather of the kept
entries and a scatter: at wall.yaml's solution these took about 40% of a
native linearization (docs/method.md, "The dense blocks' sums, native").
Here one loop per family does the same sums: the lower triangle only
(``J^T J`` is symmetric), a row with at most a quarter of its columns
nonzero over its nonzeros only (a joint limit or rate reads one joint's
four Hermite values; a satisfied inequality's row is zero), the other rows
four at a time, and the kept entries added straight to their places.

The target ``dtamp_block_accumulation`` takes

0. ``r`` [runs, R]: the scaled residuals of each run (its instances' rows stacked);
1. ``jacobian`` [runs * R, L]: their Jacobians over the run's gathered variables;
2. ``variables`` [runs, L] int32: those variables;
3. ``targets`` [runs, K] int32: the kept block entries' places in the Hessian data;
4. ``entries`` [K] int32: the kept entries as ``max(l, k) * L + min(l, k)``,
   their place in the lower triangle of the block;
5. ``grad`` [n] and 6. ``hess`` [nnz + 1], aliased to the results,

and returns ``grad + J^T r`` and ``hess`` with the entries added. The sums
are the same as XLA's up to rounding (the order of the products differs).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from numba import cfunc, njit, types

from dtamp import _config, _native
from dtamp._native import aliased_vector, float64_matrix, int32_matrix, int32_vector, not_executing

__all__ = ["TARGET", "TARGETS", "accumulate", "ensure_registered", "lower_entries"]

#: The FFI target of one family's sums.
TARGET = "dtamp_block_accumulation"
#: Every target of this module, which the exported kernels may call.
TARGETS = (TARGET,)


def lower_entries(keep: np.ndarray, width: int) -> np.ndarray:
    """The kept entries ``l * L + k`` of an ``L x L`` block as places in its lower triangle, ``max * L + min``."""
    rows, cols = np.divmod(np.asarray(keep, dtype=np.int64), width)
    return (np.maximum(rows, cols) * width + np.minimum(rows, cols)).astype(np.int32)


def accumulate(r, jacobian, variables, targets, entries: np.ndarray, grad, hess):
    """``grad + J^T r`` and ``hess`` plus the kept ``J^T J`` entries, in one native call.

    Args:
        r: [runs, R] scaled residuals.
        jacobian: [runs, R, L] their Jacobians.
        variables: [runs, L] int32, the runs' gathered variables.
        targets: [runs, K] int32, the kept entries' places in ``hess``.
        entries: [K] static kept entries, from :func:`lower_entries`.
        grad: [n] gradient so far.
        hess: [nnz + 1] Hessian data so far.
    """
    runs, rows, width = jacobian.shape
    call = jax.ffi.ffi_call(
        TARGET,
        (jax.ShapeDtypeStruct(grad.shape, grad.dtype), jax.ShapeDtypeStruct(hess.shape, hess.dtype)),
        input_output_aliases={5: 0, 6: 1},
        vmap_method="sequential",
    )
    return call(
        r.reshape(runs, rows),
        jacobian.reshape(runs * rows, width),
        variables,
        targets,
        jnp.asarray(entries, dtype=jnp.int32),
        grad,
        hess,
    )


@njit(cache=True, inline="always")
def _add_rows(lower, jacobian, first, count, width):
    """Add ``sum_m J_m^T J_m`` over rows ``first[:count]`` to the lower triangle, four rows per pass."""
    m = 0
    # Four rows per pass: each entry of the triangle is loaded once for four products.
    while m + 4 <= count:
        r0, r1, r2, r3 = jacobian[first[m]], jacobian[first[m + 1]], jacobian[first[m + 2]], jacobian[first[m + 3]]
        for row_index in range(width):
            a0, a1, a2, a3 = r0[row_index], r1[row_index], r2[row_index], r3[row_index]
            base = row_index * width
            for col in range(row_index + 1):
                lower[base + col] += a0 * r0[col] + a1 * r1[col] + a2 * r2[col] + a3 * r3[col]
        m += 4
    while m < count:
        r0 = jacobian[first[m]]
        for row_index in range(width):
            a0 = r0[row_index]
            base = row_index * width
            for col in range(row_index + 1):
                lower[base + col] += a0 * r0[col]
        m += 1


@njit(cache=True)
def _accumulation_loop(r, jacobian, variables, targets, entries, grad, hess):
    runs, rows = r.shape
    width = jacobian.shape[1]
    lower = np.empty(width * width)
    nonzero = np.empty(width, np.int64)
    dense = np.empty(rows, np.int64)
    for i in range(runs):
        start = i * rows
        lower[:] = 0.0
        dense_rows = 0
        touched = False  # some row of the run has a nonzero entry
        for m in range(rows):
            residual = r[i, m]
            row = jacobian[start + m]
            count = 0
            for col in range(width):
                value = row[col]
                if value != 0.0:
                    nonzero[count] = col
                    count += 1
                    grad[variables[i, col]] += residual * value
            touched = touched or count > 0
            if 4 * count > width:
                dense[dense_rows] = start + m
                dense_rows += 1
                continue
            # A sparse row (a joint limit or rate reads one joint's four
            # Hermite values of the block's tens): only its nonzero products.
            for a in range(count):
                col_a = nonzero[a]
                value = row[col_a]
                base = col_a * width
                for b in range(a + 1):
                    lower[base + nonzero[b]] += value * row[nonzero[b]]
        _add_rows(lower, jacobian, dense, dense_rows, width)
        if not touched:
            continue  # no nonzero row: nothing to add (a satisfied inequality's run)
        place = targets[i]
        for p in range(entries.size):
            hess[place[p]] += lower[entries[p]]


@cfunc(types.int64(types.int64), cache=True)
def _handler(frame):
    if not_executing(frame):
        return 0
    # The gradient and J^T J come in as arguments 5 and 6, aliased to the results.
    grad, hess = aliased_vector(frame, 5, 0), aliased_vector(frame, 6, 1)
    _accumulation_loop(
        float64_matrix(frame, 0, False),
        float64_matrix(frame, 1, False),
        int32_matrix(frame, 2),
        int32_matrix(frame, 3),
        int32_vector(frame, 4),
        grad,
        hess,
    )
    return 0


@functools.lru_cache(maxsize=1)
def ensure_registered() -> None:
    """Compile (or load from Numba's cache) and register the handler, once per process."""
    _native.register(TARGET, _handler)
    _config.record_native_compiled("blocks")
