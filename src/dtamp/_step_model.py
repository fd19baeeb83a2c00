"""A Gauss-Newton step that sees the collision rows it runs into.

The Gauss-Newton model of the cubic penalty ``mu w max(0, -c)^3`` is blind to
a row that is satisfied at the iterate: its residual and Jacobian are zero
there, so a step can cross an obstacle and the line search has to cut it
back (docs/method.md, "Why the steps are short"). With
``solver.step_model: collision_cubic`` every collision row within
``solver.near_distance`` of its bound, satisfied or not, and every violated
inequality row enter the model as the cubic penalty of their linearization
instead:

    Phi(d) = 1/2 d^T H' d + g'^T d + lambda/2 |d|^2 + 1/2 sum_k mu w_k max(0, -(c_k + a_k . d))^3

with ``H', g'`` the solver's ``J^T J`` and ``J^T r`` less those rows'
Gauss-Newton terms. ``Phi`` is convex; the step is its minimizer by a few
Newton steps with backtracking, each a refactorization of the fixed pattern.
With no such rows it is the Gauss-Newton step. The rows come from
:meth:`dtamp._transcription.Problem.linearize_with_near_rows`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from dtamp._transcription import NearRows, Problem, lower_pairs

_ARMIJO = 1e-4
_MIN_FRACTION = 1e-4
# A Newton step on the model this small (in every component) ends the inner loop.
_INNER_STEP_TOLERANCE = 1e-9
# The inner loop also ends when the model can lose at most this part of what it lost.
_INNER_DECREASE = 1e-3


def _offsets(lengths: Sequence[np.ndarray]) -> np.ndarray:
    """CSR/CSC pointers (int32) for rows or columns of the concatenated ``lengths``."""
    return np.concatenate([np.zeros(1, dtype=np.int32), np.cumsum(np.concatenate(lengths), dtype=np.int32)])


class _Rows:
    """The modelled rows of every family, as one set of sparse matrices.

    Built once per step from the rows' values ``c_k``, weights ``mu w_k`` and
    Jacobians ``a_k``: ``A`` (``[rows, variables]``, for ``c + A d``), its
    transpose (for gradients) and ``B`` (``[nnz, rows]``), whose column ``k``
    is the lower triangle of ``a_k a_k^T`` in the pattern's data order, so
    that ``sum_k coefficient_k a_k a_k^T`` is the product ``B @ coefficient``.
    All three are assembled from their parts without sorting, and every
    evaluation of the model is then a few sparse products, not a pass over
    every family.
    """

    def __init__(self, near: Sequence[NearRows], mu: float, size: int, nnz: int):
        # Each list starts with an empty part, so that no rows concatenate too.
        values, weights, in_hessian = [np.zeros(0)], [np.zeros(0)], [np.zeros(0, dtype=bool)]
        jacobians, columns, row_lengths = [np.zeros(0)], [np.zeros(0, dtype=np.int32)], [np.zeros(0, dtype=np.int32)]
        products, targets, block_lengths = [np.zeros(0)], [np.zeros(0, dtype=np.int32)], [np.zeros(0, dtype=np.int32)]
        for part in near:
            instance, row = np.nonzero(part.rows)
            count, local = instance.size, part.indices.shape[1]
            jacobian = part.jacobian[instance, row]  # [k, L]
            values.append(part.values[instance, row])
            weights.append(np.full(count, part.weight * mu))
            in_hessian.append(np.full(count, part.in_hessian))
            jacobians.append(jacobian.reshape(-1))
            columns.append(part.indices[instance].reshape(-1))
            row_lengths.append(np.full(count, local, dtype=np.int32))
            first, second = lower_pairs(local)
            products.append((jacobian.take(first, axis=1) * jacobian.take(second, axis=1)).reshape(-1))
            targets.append(part.lower_targets[instance].reshape(-1))
            block_lengths.append(np.full(count, first.size, dtype=np.int32))
        self.values = np.concatenate(values)
        self.weight = np.concatenate(weights)
        self.in_hessian = np.concatenate(in_hessian)
        self.count = self.values.size
        # 32-bit indices throughout: SciPy then takes them as they are
        # instead of scanning them for the index type (half of this
        # constructor's time with 64-bit ones).
        data, indices = np.concatenate(jacobians), np.concatenate(columns).astype(np.int32, copy=False)
        indptr = _offsets(row_lengths)
        self.jacobian = sp.csr_matrix((data, indices, indptr), shape=(self.count, size))
        self.transpose = sp.csc_matrix((data, indices, indptr), shape=(size, self.count))
        self.blocks = sp.csc_matrix(
            (np.concatenate(products), np.concatenate(targets).astype(np.int32, copy=False), _offsets(block_lengths)),
            shape=(nnz, self.count),
        )

    def violation(self, step: np.ndarray) -> np.ndarray:
        """max(0, -(c + a . d)) per row, for the step d."""
        return np.maximum(0.0, -(self.values + self.jacobian @ step))

    def gradient(self, coefficient: np.ndarray) -> np.ndarray:
        """sum over rows of coefficient * a, over the problem's variables."""
        return self.transpose @ coefficient

    def hessian(self, coefficient: np.ndarray) -> np.ndarray:
        """sum over rows of coefficient * a a^T, as J^T J data (lower triangle)."""
        return self.blocks @ coefficient


class CollisionCubicModel:
    """The step model of ``solver.step_model: collision_cubic`` for one problem."""

    def __init__(self, problem: Problem, newton_steps: int):
        self.size = problem.size
        self.nnz = problem.hessian_nnz
        self.rows = problem.hessian_rows
        self.indptr = problem.hessian_indptr
        self.diagonal = problem.diagonal_positions
        self.newton_steps = newton_steps

    def step(
        self,
        near: Sequence[NearRows],
        mu: float,
        hess: np.ndarray,
        grad: np.ndarray,
        damping: float,
        solve: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> tuple[np.ndarray, float]:
        """The model's minimizer and its predicted change of the cost ||r||^2.

        ``solve(data, rhs)`` factors the matrix with J^T J data ``data`` and
        solves; it may raise ``numpy.linalg.LinAlgError``.
        """
        rows = _Rows(near, mu, self.size, self.nnz)
        data, gradient = hess.copy(), grad.copy()
        if rows.count:
            # The Gauss-Newton terms of the rows in J^T J (residual mu^0.5 w^0.5 v^1.5) leave the model.
            v = np.where(rows.in_hessian, np.maximum(0.0, -rows.values), 0.0)
            data -= rows.hessian(2.25 * rows.weight * v)
            gradient -= rows.gradient(-1.5 * rows.weight * v**2)
        lower = sp.csc_matrix((data, self.rows, self.indptr), shape=(self.size, self.size))
        upper = lower.T  # made once: a transpose per product took a tenth of a step
        diagonal = data[self.diagonal]

        def evaluate(d: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
            """The model at d, with the quadratic part's product and the rows' violations there,
            which the next Newton step at an accepted point reuses."""
            product = lower @ d + upper @ d - diagonal * d + damping * d
            value = 0.5 * d @ product + gradient @ d
            violation = np.zeros(0)
            if rows.count:
                violation = rows.violation(d)
                value += 0.5 * rows.weight @ violation**3
            return float(value), product, violation

        d = np.zeros(self.size)
        current, product, violation = evaluate(d)
        start = current
        for _ in range(self.newton_steps):
            g = product + gradient
            matrix = data.copy()
            matrix[self.diagonal] += damping
            if rows.count:
                g -= rows.gradient(1.5 * rows.weight * violation**2)
                matrix += rows.hessian(3.0 * rows.weight * violation)
            newton = -solve(matrix, g)
            slope = float(g @ newton)
            # -slope / 2 estimates what the model can still lose (the Newton
            # decrement): stop when that is a small part of what it lost.
            if slope >= 0.0 or -0.5 * slope <= _INNER_DECREASE * (start - current):
                break
            fraction = 1.0
            while fraction >= _MIN_FRACTION:
                point = d + fraction * newton
                trial, trial_product, trial_violation = evaluate(point)
                if trial <= current + _ARMIJO * fraction * slope:
                    break
                fraction *= 0.5
            else:
                break
            d, product, violation = point, trial_product, trial_violation
            current = trial
            if np.max(np.abs(fraction * newton)) < _INNER_STEP_TOLERANCE:
                break
        # The model is half the cost's: the predicted change of ||r||^2 is twice its.
        return d, 2.0 * (current - start)
