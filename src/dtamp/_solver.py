"""Penalty Gauss-Newton with a sparse Cholesky factorization.

Equalities enter the least-squares cost with a quadratic penalty, inequalities
with a cubic one (section IV-F). Each iteration solves
``(J^T J + lambda I) dx = -J^T r`` with a Cholesky factorization whose
structure is fixed: by default a banded one in the time ordering
(:class:`BandedCholesky`), else CHOLMOD through scikit-sparse (analysed once,
refactored every iteration) or cholespy. A backtracking line search on
the penalized cost means no step ever increases it, and a rejected or
non-finite step raises the damping instead of moving. When the iterate is
stationary for the current penalty weights but a constraint is still above
tolerance, the weights grow by ``penalty.growth`` (up to ``penalty.max``),
unless the last ``penalty.stall_growths`` growths did not halve it (the solve
then ends as ``violation_stalled``, see :func:`_stalled`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse

from dtamp._scene import PenaltySettings, SolverSettings
from dtamp._step_model import CollisionCubicModel
from dtamp._transcription import LINE_SEARCH_FRACTIONS, Problem

__all__ = ["BandedCholesky", "IterationRecord", "SolveReport", "SparseCholesky", "gauss_newton", "make_factorization"]

_ARMIJO = 1e-4
_MAX_DAMPING = 1e10
_SIMPLICIAL_MAX_SIZE = 5000
#: The stall stop (``penalty.stall_growths``) ignores violations below this
#: many tolerances: near-feasible solves may creep to the tolerance over many
#: growths and converge (three_blocks.yaml: 1.45e-3 to 1.01e-3 over ten).
STALL_TOLERANCE_FACTOR = 5.0


class SparseCholesky:
    """Cholesky of a symmetric matrix with a fixed CSC pattern.

    ``backend`` is ``"cholmod"`` (scikit-sparse: symbolic analysis once,
    numeric refactorization each call) or ``"cholespy"``.
    """

    def __init__(self, indptr: np.ndarray, rows: np.ndarray, size: int, backend: str | None = None):
        self.indptr, self.rows, self.size = indptr, rows, size
        self._factor: Any = None
        if backend is None:
            try:
                import sksparse.cholmod  # noqa: F401

                backend = "cholmod"
            except ImportError:
                backend = "cholespy"
        self.backend = backend

    @staticmethod
    def _analyze(analyze: Any, matrix: scipy.sparse.csc_matrix) -> Any:
        """Symbolic analysis, once per solve.

        The Gauss-Newton matrices of typical scenes are small and fairly dense
        (the velocity constraint couples every robot at a segment); there the
        simplicial factorization measured as fast as or faster than the
        supernodal one (chain_5: 5.3 ms against 8.3 ms with the reference
        BLAS, 4.9 ms with OpenBLAS). The rule is fixed, not timed, so that a
        solve is deterministic.
        """
        mode = "simplicial" if matrix.get_shape()[0] <= _SIMPLICIAL_MAX_SIZE else "supernodal"
        return analyze(matrix, mode=mode)

    def solve(self, data: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Factor the matrix with values ``data`` and solve for ``rhs``.

        Raises:
            np.linalg.LinAlgError: The matrix is not positive definite.
        """
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze

            matrix = scipy.sparse.csc_matrix((data, self.rows, self.indptr), shape=(self.size, self.size))
            try:
                if self._factor is None:
                    self._factor = self._analyze(analyze, matrix)
                self._factor.cholesky_inplace(matrix)
            except CholmodNotPositiveDefiniteError as exc:
                raise np.linalg.LinAlgError(str(exc)) from None
            return np.asarray(self._factor(rhs))
        from cholespy import CholeskySolverD, MatrixType  # pyright: ignore[reportAttributeAccessIssue]

        try:
            solver = CholeskySolverD(
                self.size, self.indptr.astype(np.int32), self.rows.astype(np.int32), data, MatrixType.CSC
            )
        except ValueError as exc:
            raise np.linalg.LinAlgError(str(exc)) from None
        out = np.zeros(rhs.shape)
        solver.solve(np.array(rhs, dtype=np.float64, order="C"), out)
        if not np.all(np.isfinite(out)):
            raise np.linalg.LinAlgError("non-finite solution")
        return out


class BandedCholesky:
    """Cholesky of J^T J ordered in time: a band plus a dense border.

    Sorted by :meth:`dtamp._transcription.Layout.elimination_keys`, every
    residual couples variables of one or two neighbouring nodes, so the
    matrix is banded except for the few variables all segments share (grasp
    parameters), which go last. The band is factored by LAPACK's ``dpbtrf``
    and the border by a Schur complement. On these small, fairly dense
    matrices that is several times faster than a general sparse
    factorization (chain_5: 1.5 ms against 5.2 ms with CHOLMOD), because the
    band is processed with dense BLAS kernels. The ordering is fixed, so
    nothing is analysed per iteration.
    """

    backend = "banded"

    def __init__(self, indptr: np.ndarray, rows: np.ndarray, size: int, keys: np.ndarray):
        order = np.argsort(keys, kind="stable")
        border = int(np.isinf(keys).sum())
        interior = size - border
        position = np.empty(size, dtype=np.int64)
        position[order] = np.arange(size)
        columns = np.repeat(np.arange(size), np.diff(indptr))
        permuted_rows, permuted_cols = position[rows], position[columns]
        high = np.maximum(permuted_rows, permuted_cols)
        low = np.minimum(permuted_rows, permuted_cols)
        in_band = high < interior
        self.bandwidth = int((high - low)[in_band].max(initial=0))
        self.order, self.interior, self.border, self.size = order, interior, border, size
        # Where each stored entry of the CSC data goes: the band is kept as
        # a C-ordered [interior, bandwidth + 1] array whose transpose is
        # LAPACK's lower band storage ab[i - j, j].
        self._band_entries = np.flatnonzero(in_band)
        self._band_flat = low[in_band] * (self.bandwidth + 1) + (high - low)[in_band]
        coupling = (low < interior) & (high >= interior)
        self._coupling_entries = np.flatnonzero(coupling)
        # Column 0 of the stacked right-hand side is b; the coupling follows.
        # Column by column: the stacked array is in Fortran order.
        self._coupling_flat = (1 + high[coupling] - interior) * interior + low[coupling]
        corner = low >= interior
        self._corner_entries = np.flatnonzero(corner)
        self._corner_flat = (high[corner] - interior) * border + (low[corner] - interior)

    @property
    def suitable(self) -> bool:
        """Whether the band is narrow enough for this to beat a sparse factorization.

        A fixed rule, not timed, so that a solve is deterministic: the band
        must be at most half the interior and the border at most 64 wide.
        """
        return self.border <= 64 and self.bandwidth <= self.interior // 2

    def solve(self, data: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Factor the matrix with values ``data`` and solve for ``rhs``.

        The LAPACK routines that :func:`scipy.linalg.cho_factor` and
        ``cho_solve`` call, called directly, on work arrays kept from call
        to call and overwritten in place: on the solve's critical path the
        wrappers' checks and the copies took about a quarter of this
        function's time (wall.yaml, 2026-12-24). The numbers are the same.

        Raises:
            np.linalg.LinAlgError: The matrix is not positive definite.
        """
        n1, g = self.interior, self.border
        lapack, band, stacked = self._work
        # Entries outside the pattern must be zero again: the last
        # factorization wrote its fill-in over them.
        band.fill(0.0)
        band.reshape(-1)[self._band_flat] = data[self._band_entries]
        factor, info = lapack["pbtrf"](band.T, lower=1, overwrite_ab=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"band not positive definite (dpbtrf info {info})")
        permuted = np.asarray(rhs, dtype=float)[self.order]
        # With the band A = L L^T, coupling C and corner D: one forward
        # substitution gives Z = L^-1 C and y = L^-1 b together, the border
        # solves the Schur complement D - Z^T Z, one back substitution the rest.
        stacked.fill(0.0)
        stacked[:, 0] = permuted[:n1]
        stacked.T.reshape(-1)[self._coupling_flat] = data[self._coupling_entries]
        forward, info = lapack["tbtrs"](factor, stacked, uplo="L", overwrite_b=1)
        interior_rhs = forward[:, 0]
        border_part = np.zeros(0)
        if g:
            solved_coupling = forward[:, 1:]
            corner = np.zeros((g, g))
            corner.reshape(-1)[self._corner_flat] = data[self._corner_entries]
            schur = corner - solved_coupling.T @ solved_coupling
            schur_factor, info = lapack["potrf"](schur, lower=1, overwrite_a=1, clean=0)
            if info != 0:
                raise np.linalg.LinAlgError(f"border not positive definite (dpotrf info {info})")
            border_part, info = lapack["potrs"](schur_factor, permuted[n1:] - solved_coupling.T @ interior_rhs, lower=1)
            interior_rhs = interior_rhs - solved_coupling @ border_part
        interior_part, info = lapack["tbtrs"](factor, interior_rhs[:, None], uplo="L", trans="T")
        permuted = np.concatenate([interior_part[:, 0], border_part])
        out = np.empty(self.size)
        out[self.order] = permuted
        if not np.all(np.isfinite(out)):
            raise np.linalg.LinAlgError("non-finite solution")
        return out

    @functools.cached_property
    def _work(self) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
        """LAPACK's routines by name, the band ([interior, bandwidth + 1], C order) and the
        stacked right-hand sides (Fortran order); made at the first solve, not for a
        factorization that :func:`make_factorization` finds unsuitable."""
        import scipy.linalg

        names = ("pbtrf", "tbtrs", "potrf", "potrs")
        lapack: dict[str, Any] = dict(zip(names, scipy.linalg.get_lapack_funcs(names, dtype=np.float64), strict=True))
        band = np.zeros((self.interior, self.bandwidth + 1))
        return lapack, band, np.zeros((self.interior, self.border + 1), order="F")


def make_factorization(problem: Problem, backend: str | None = None) -> BandedCholesky | SparseCholesky:
    """The factorization of the Gauss-Newton matrix of ``problem``.

    ``backend`` is ``"banded"``, ``"cholmod"``, ``"cholespy"`` or None (the
    banded one when the time ordering makes the matrix narrow, else the best
    sparse one available).
    """
    keys = problem.layout.elimination_keys()
    indptr, rows, size = problem.hessian_indptr, problem.hessian_rows, problem.size
    if backend in (None, "banded"):
        banded = BandedCholesky(indptr, rows, size, keys)
        if backend == "banded" or banded.suitable:
            return banded
    return SparseCholesky(indptr, rows, size, backend)


@dataclasses.dataclass
class IterationRecord:
    """One accepted (or rejected) Gauss-Newton iteration."""

    iteration: int
    cost: float
    objective: float
    max_violation: float
    step: float
    damping: float
    penalty: float


@dataclasses.dataclass(frozen=True)
class Attempt:
    """One run of the main stage: a solve makes a second one with
    ``solver.fallback_step_model`` when the first ends at a local minimum of
    the violation (see :func:`dtamp.solve`)."""

    step_model: str
    status: str
    iterations: int
    solve_s: float
    largest_violation: float


@dataclasses.dataclass
class SolveReport:
    """What happened during a solve (serialised into result.json)."""

    variables: int
    residual_rows: int
    iterations: int
    converged: bool
    status: str
    compile_s: float
    solve_s: float
    objective: float
    cost: float
    max_violation: dict[str, float]
    penalty: tuple[float, float]
    history: list[IterationRecord]
    backend: str
    warmup_iterations: int = 0
    #: The step model of the main stage whose iterate this is.
    step_model: str = "gauss_newton"
    #: Every run of the main stage, in order (one unless the fallback ran).
    attempts: tuple[Attempt, ...] = ()
    #: The kernels' code, ``native`` or ``jax`` (``Problem.kernels``): both
    #: take the same steps up to rounding, which can still move a path.
    kernels: str = "jax"

    @property
    def largest_violation(self) -> float:
        """The largest violation over all constraint families."""
        return max(self.max_violation.values(), default=0.0)

    def runs(self) -> str:
        """The main-stage runs, e.g. ``gauss_newton: violation_stalled, then collision_cubic: converged``;
        empty when there was only one."""
        if len(self.attempts) < 2:
            return ""
        return ", then ".join(f"{a.step_model}: {a.status}" for a in self.attempts)


ProgressFn = Callable[[IterationRecord], None]
StopFn = Callable[[], str | None]


def _stalled(earlier: list[float], largest: float, growths: int, tolerance: float) -> bool:
    """Whether ``growths`` penalty growths failed to halve a violation well above tolerance.

    At a regular stationary point of the penalized cost an equality's
    violation falls like ``1/mu`` and an inequality's like ``mu^-1/2``: after
    four growths by 3 (``mu`` times 81) by 81 or 9 times. Not even halving
    means the iterate is at a stationary point of the violation itself, a
    local minimum the remaining growths cannot leave (drawer_goal_on_top.yaml:
    0.0126 to 0.0085 over twelve growths).
    """
    if growths <= 0 or len(earlier) < growths:
        return False
    return largest > STALL_TOLERANCE_FACTOR * tolerance and largest > 0.5 * earlier[-growths]


def gauss_newton(
    problem: Problem,
    x0: np.ndarray,
    settings: SolverSettings,
    penalty: PenaltySettings,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
    frozen: np.ndarray | None = None,
    backend: str | None = None,
) -> tuple[np.ndarray, SolveReport]:
    """Minimize the penalized least-squares cost of ``problem`` from ``x0``.

    Args:
        problem: The transcribed problem.
        x0: Initial iterate.
        settings: Iteration limits and tolerances.
        penalty: Initial penalty weights and their growth.
        progress: Called after every iteration.
        should_stop: Polled every iteration; a returned string ends the solve
            with that status (used for interrupts and time limits).
        frozen: Boolean mask of variables kept at their value in ``x0``.
        backend: Sparse Cholesky backend (default: the best available).

    Returns:
        The final iterate and the report.
    """
    x = np.array(x0, dtype=float)
    mu = np.array([penalty.equality, penalty.inequality], dtype=float)
    chol = make_factorization(problem, backend)
    free = np.ones(problem.size, dtype=bool) if frozen is None else ~np.asarray(frozen, dtype=bool)
    # Frozen variables (the warm-up stage) get no gradient and one extra unit
    # of damping, keep their coupling in J^T J, and their part of the step is
    # discarded. The free part is then a Schur-complement step that assumes
    # the frozen variables would follow; on the chain scenes this reached the
    # right assignments where the exactly reduced step (rows and columns of
    # frozen variables removed) let far robots' weights collapse.
    frozen_diagonal = problem.diagonal_positions[~free]

    # The step model that sees the collision rows near contact (not in the
    # warm-up stage, where it was measured to help less: docs/method.md).
    model = None
    if settings.step_model == "collision_cubic" and frozen is None:
        model = CollisionCubicModel(problem, settings.model_newton_steps)
    near = settings.near_distance if model is not None else 0.0

    compile_s = problem.compile(near_rows=model is not None)

    def linearize(point: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, dict, list]:
        if model is None:
            return (*problem.linearize(point, tuple(weights)), [])
        return problem.linearize_with_near_rows(point, tuple(weights), near)

    solve_start = time.perf_counter()
    # The cost first: the linearization at the same point reuses its collision values.
    objective = problem.cost(x, tuple(mu), near)[1]
    cost, grad, hess, violations, near_rows = linearize(x, mu)

    damping = settings.initial_damping
    history: list[IterationRecord] = []
    status = "max_iterations"
    converged = False
    if not np.isfinite(cost):
        status = "non_finite_initial"
    iteration = 0
    failures = 0
    # The largest violation at each stationary point that grew the penalty.
    growth_violations: list[float] = []
    while np.isfinite(cost) and iteration < settings.max_iterations:
        stop_reason = should_stop() if should_stop else None
        if stop_reason:
            status = stop_reason
            break
        grad_free = np.where(free, grad, 0.0)
        try:
            if near_rows and model is not None:
                # Armijo on the model's predicted decrease instead of the slope.
                step, slope = model.step(near_rows, float(mu[1]), hess, grad, damping, chol.solve)
            else:
                data = hess.copy()
                data[problem.diagonal_positions] += damping
                data[frozen_diagonal] += 1.0
                step = np.where(free, -chol.solve(data, grad_free), 0.0)
                slope = 2.0 * float(grad_free @ step)
        except np.linalg.LinAlgError:
            damping *= 10.0
            failures += 1
            if damping > _MAX_DAMPING or failures > 20:
                status = "factorization_failed"
                break
            continue
        # Backtracking by halves from the whole step to 1/64 of it, against
        # Armijo's bound, all in one kernel call: a trial the cheap families
        # already put above its bound is rejected without evaluating the
        # collision families.
        bounds = np.array([cost + _ARMIJO * alpha * slope for alpha in LINE_SEARCH_FRACTIONS])
        # The linearization at the accepted trial is queued behind the search
        # (the step model linearizes with its near rows instead).
        accepted_trial, trial, _, trial_objective = problem.line_search(
            x, step, bounds, tuple(mu), near, linearize_after=model is None
        )
        accepted = trial is not None
        alpha = LINE_SEARCH_FRACTIONS[accepted_trial] if accepted else 0.0
        if not accepted:
            damping *= 10.0
            failures += 1
            if damping > _MAX_DAMPING or failures > 30:
                stationary = True
            else:
                continue
        else:
            failures = 0
            iteration += 1
            x = trial
            previous = cost
            objective = trial_objective
            cost, grad, hess, violations, near_rows = linearize(x, mu)
            damping = max(damping / 3.0, 1e-12) if alpha == 1.0 else min(damping * 2.0, _MAX_DAMPING)
            step_norm = float(np.max(np.abs(alpha * step)))
            largest = max(violations.values(), default=0.0)
            record = IterationRecord(
                iteration=iteration,
                cost=cost,
                objective=objective,
                max_violation=largest,
                step=step_norm,
                damping=damping,
                penalty=float(mu[0]),
            )
            history.append(record)
            if progress:
                progress(record)
            stationary = step_norm < settings.step_tolerance or (previous - cost) <= settings.cost_tolerance * max(
                1.0, cost
            )
        if stationary:
            largest = max(violations.values(), default=0.0)
            if largest <= settings.violation_tolerance:
                converged, status = True, "converged"
                break
            if mu[0] * penalty.growth > penalty.max * (1 + 1e-12):
                status = "constraints_not_satisfied"
                break
            if _stalled(growth_violations, largest, penalty.stall_growths, settings.violation_tolerance):
                status = "violation_stalled"
                break
            growth_violations.append(largest)
            mu = mu * penalty.growth
            damping = max(damping, settings.initial_damping)
            failures = 0
            cost, grad, hess, violations, near_rows = linearize(x, mu)

    largest = max(violations.values(), default=0.0)
    if status == "max_iterations" and largest <= settings.violation_tolerance and history:
        # Ran out of iterations while feasible: usable, but say so.
        status = "max_iterations_feasible"
    solve_s = time.perf_counter() - solve_start
    objective = problem.cost(x, tuple(mu), near)[1]
    report = SolveReport(
        variables=problem.size,
        residual_rows=problem.rows,
        iterations=iteration,
        converged=converged,
        status=status,
        compile_s=compile_s,
        solve_s=solve_s,
        objective=objective,
        cost=cost,
        max_violation=violations,
        penalty=(float(mu[0]), float(mu[1])),
        history=history,
        backend=chol.backend,
        kernels=problem.kernels,
        step_model=settings.step_model if frozen is None else "gauss_newton",
    )
    if frozen is None:
        report.attempts = (Attempt(report.step_model, status, iteration, solve_s, report.largest_violation),)
    return x, report
