"""The Python entry points: solve a scene, continue a solve."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from dtamp._plan import Result
from dtamp._scene import Scene
from dtamp._solver import IterationRecord, ProgressFn, SolveReport, StopFn, gauss_newton
from dtamp._transcription import Problem, TermBuilder, build_problem, initial_guess, warmup_mask


def solve(
    scene: Scene,
    *,
    extra_terms: Sequence[TermBuilder] = (),
    initial: np.ndarray | None = None,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
    problem: Problem | None = None,
    notify: Callable[[str], None] | None = None,
) -> Result:
    """Transcribe and solve a scene.

    Args:
        scene: A scene from :func:`dtamp.load_scene` (or built in code).
        extra_terms: Additional term builders (your own cost terms or
            constraints), see :func:`dtamp.register_term`.
        initial: Initial iterate (e.g. ``previous.x`` to continue a solve);
            defaults to the initialization of section V.
        progress: Called with an :class:`IterationRecord` after every iteration.
        should_stop: Polled every iteration; returning a string stops the solve.
        problem: A problem already built for this scene (reuses its compiled
            kernels across solves of the same scene, e.g. in a sweep).
        notify: Called with a line of text when the solve changes course
            (the fallback step model below).

    Returns:
        The :class:`Result`; check ``result.converged`` before using the plan.

    After the warm-up, the main stage runs with ``solver.step_model``. When
    that is the default step and it ends at a local minimum of the violation
    (``violation_stalled`` or ``constraints_not_satisfied``) on a scene with
    collisions, the main stage runs again from the same start with
    ``solver.fallback_step_model`` (``collision_cubic``, whose steps see the
    obstacles; ``none`` turns this off). ``report.attempts`` lists both runs.
    """
    if problem is None:
        problem = build_problem(scene, extra_terms)
    x0 = initial_guess(problem) if initial is None else np.asarray(initial, dtype=float)
    if x0.shape != (problem.size,):
        raise ValueError(f"initial iterate has {x0.shape} entries, the problem has {problem.size} variables")
    settings = scene.solver
    warmup: SolveReport | None = None
    if initial is None and settings.warmup_iterations > 0:
        # Stage one (see SolverSettings.warmup_iterations): robots only.
        x0, warmup = gauss_newton(
            problem,
            x0,
            dataclasses.replace(settings, max_iterations=settings.warmup_iterations),
            scene.penalty,
            progress=progress,
            should_stop=should_stop,
            frozen=warmup_mask(problem),
        )
        if warmup.status in ("interrupted", "time_limit"):
            interrupted = dataclasses.replace(warmup, converged=False, warmup_iterations=warmup.iterations)
            return Result(scene, problem, x0, interrupted)
    x, report = gauss_newton(
        problem, x0, settings, scene.penalty, progress=_numbered(progress, warmup), should_stop=should_stop
    )
    if _falls_back(scene, report):
        first = report
        if notify is not None:
            notify(
                f"the {settings.step_model} step ended with {first.status} after {first.iterations} iterations "
                f"(largest violation {first.largest_violation:.2g}); solving the main stage again with the "
                f"{settings.fallback_step_model} step model (solver.fallback_step_model)"
            )
        fallback = dataclasses.replace(settings, step_model=settings.fallback_step_model)
        x_again, again = gauss_newton(
            problem,
            x0,
            fallback,
            scene.penalty,
            progress=_numbered(progress, warmup, first.iterations),
            should_stop=should_stop,
        )
        x, report = _after_fallback((x, first), (x_again, again))
    if warmup is not None:
        report = _merge(warmup, report)
    return Result(scene, problem, x, report)


#: Main-stage outcomes that are a local minimum of the violation, which the fallback step model may leave.
FALLBACK_STATUSES = ("violation_stalled", "constraints_not_satisfied")


def _falls_back(scene: Scene, report: SolveReport) -> bool:
    """Whether to run the main stage again with ``solver.fallback_step_model``.

    Only with collisions on, which the fallback step model exists for, and
    only from the default step: the collision_cubic step models the same
    rows, so running it twice would give the same answer.
    """
    settings = scene.solver
    return (
        scene.collision.enabled
        and settings.step_model == "gauss_newton"
        and settings.fallback_step_model != "none"
        and report.status in FALLBACK_STATUSES
    )


def _after_fallback(
    before: tuple[np.ndarray, SolveReport], after: tuple[np.ndarray, SolveReport]
) -> tuple[np.ndarray, SolveReport]:
    """One report for both main-stage runs: the fallback's iterate unless the first one was closer to feasible.

    The fallback's is kept when it converged, was stopped (interrupt, time
    limit), or ended with a smaller largest violation. Iterations, history,
    compile and solve times cover both runs; the rest is the kept run's.
    """
    first, again = before[1], after[1]
    keep_again = (
        again.converged
        or again.status in ("interrupted", "time_limit")
        or again.largest_violation < first.largest_violation
    )
    x, kept = after if keep_again else before
    return x, _joined(first, again, kept)


def _numbered(progress: ProgressFn | None, warmup: SolveReport | None, earlier: int = 0) -> ProgressFn | None:
    """``progress`` with the main stage's iterations numbered on from the warm-up (and an earlier attempt)."""
    offset = earlier + (warmup.iterations if warmup is not None else 0)
    if progress is None or offset == 0:
        return progress

    def numbered_on(record: IterationRecord) -> None:
        progress(dataclasses.replace(record, iteration=record.iteration + offset))

    return numbered_on


def _merge(warmup: SolveReport, main: SolveReport) -> SolveReport:
    """One report for both stages (iterations numbered on)."""
    return dataclasses.replace(_joined(warmup, main), warmup_iterations=warmup.iterations)


def _joined(earlier: SolveReport, later: SolveReport, kept: SolveReport | None = None) -> SolveReport:
    """``kept``'s report (``later``'s by default) with the iterations, history,
    compile and solve times and attempts of both runs, ``later``'s iterations
    numbered on from ``earlier``'s."""
    offset = earlier.iterations
    history = earlier.history + [dataclasses.replace(h, iteration=h.iteration + offset) for h in later.history]
    return dataclasses.replace(
        later if kept is None else kept,
        iterations=earlier.iterations + later.iterations,
        compile_s=earlier.compile_s + later.compile_s,
        solve_s=earlier.solve_s + later.solve_s,
        history=history,
        attempts=earlier.attempts + later.attempts,
    )
