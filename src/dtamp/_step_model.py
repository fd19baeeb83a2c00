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

from dtamp._transcription import NearRows, Problem

_ARMIJO = 1e-4
_MIN_FRACTION = 1e-4
# A Newton step on the model this small (in every component) ends the inner loop.
_INNER_STEP_TOLERANCE = 1e-9
# The inner loop also ends when the model can lose at most this part of what it lost.
_INNER_DECREASE = 1e-3


class _Rows:
    """One family's modelled rows, flattened: value, Jacobian, variables, block targets; mu w for all."""

    def __init__(self, near: NearRows, mu: float):
        instance, row = np.nonzero(near.rows)
        self.values = near.values[instance, row]
        self.jacobian = near.jacobian[instance, row]
        self.indices = near.indices[instance]
        self.targets = near.targets[instance]
        self.weight = near.weight * mu
        self.in_hessian = near.in_hessian

    def violation(self, step: np.ndarray) -> np.ndarray:
        """max(0, -(c + a . d)) per row, for the step d."""
        linear = self.values + np.einsum("rl,rl->r", self.jacobian, step[self.indices])
        return np.maximum(0.0, -linear)

    def gradient(self, coefficient: np.ndarray, size: int) -> np.ndarray:
        """sum over rows of coefficient * a, scattered to the problem's variables."""
        local = coefficient[:, None] * self.jacobian
        return np.bincount(self.indices.reshape(-1), local.reshape(-1), minlength=size)

    def hessian(self, coefficient: np.ndarray, nnz: int) -> np.ndarray | None:
        """sum over rows of coefficient * a a^T, as J^T J data (lower triangle); None if all zero."""
        touched = np.flatnonzero(coefficient)
        if touched.size == 0:
            return None
        a = self.jacobian[touched]
        blocks = (coefficient[touched, None] * a)[:, :, None] * a[:, None, :]
        # Entries above the diagonal target nnz and are dropped.
        return np.bincount(self.targets[touched].reshape(-1), blocks.reshape(-1), minlength=nnz + 1)[:nnz]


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
        families = [r for r in (_Rows(n, mu) for n in near) if r.values.size]
        data, gradient = hess.copy(), grad.copy()
        for rows in families:
            if not rows.in_hessian:
                continue
            # Their Gauss-Newton terms (residual mu^0.5 w^0.5 v^1.5) leave the model.
            v = np.maximum(0.0, -rows.values)
            block = rows.hessian(2.25 * rows.weight * v, self.nnz)
            if block is not None:
                data -= block
            gradient -= rows.gradient(-1.5 * rows.weight * v**2, self.size)
        lower = sp.csc_matrix((data, self.rows, self.indptr), shape=(self.size, self.size))
        diagonal = data[self.diagonal]

        def quadratic(d: np.ndarray) -> np.ndarray:
            return lower @ d + lower.T @ d - diagonal * d + damping * d

        def model(d: np.ndarray) -> float:
            value = 0.5 * d @ quadratic(d) + gradient @ d
            return float(value + 0.5 * sum(np.sum(r.weight * r.violation(d) ** 3) for r in families))

        d = np.zeros(self.size)
        current = model(d)
        start = current
        for _ in range(self.newton_steps):
            g = quadratic(d) + gradient
            matrix = data.copy()
            matrix[self.diagonal] += damping
            for rows in families:
                v = rows.violation(d)
                g -= rows.gradient(1.5 * rows.weight * v**2, self.size)
                block = rows.hessian(3.0 * rows.weight * v, self.nnz)
                if block is not None:
                    matrix += block
            newton = -solve(matrix, g)
            slope = float(g @ newton)
            # -slope / 2 estimates what the model can still lose (the Newton
            # decrement): stop when that is a small part of what it lost.
            if slope >= 0.0 or -0.5 * slope <= _INNER_DECREASE * (start - current):
                break
            fraction = 1.0
            while fraction >= _MIN_FRACTION:
                trial = model(d + fraction * newton)
                if trial <= current + _ARMIJO * fraction * slope:
                    break
                fraction *= 0.5
            else:
                break
            d = d + fraction * newton
            current = trial
            if np.max(np.abs(fraction * newton)) < _INNER_STEP_TOLERANCE:
                break
        # The model is half the cost's: the predicted change of ||r||^2 is twice its.
        return d, 2.0 * (current - start)
