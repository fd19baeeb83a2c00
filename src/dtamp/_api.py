"""The Python entry points: solve a scene, continue a solve."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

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

    Returns:
        The :class:`Result`; check ``result.converged`` before using the plan.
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
    main_progress: ProgressFn | None = progress
    if progress is not None and warmup is not None:
        offset = warmup.iterations

        def numbered_on(record: IterationRecord) -> None:  # iterations continue from the warm-up
            progress(dataclasses.replace(record, iteration=record.iteration + offset))

        main_progress = numbered_on

    x, report = gauss_newton(problem, x0, settings, scene.penalty, progress=main_progress, should_stop=should_stop)
    if warmup is not None:
        report = _merge(warmup, report)
    return Result(scene, problem, x, report)


def _merge(warmup: SolveReport, main: SolveReport) -> SolveReport:
    """One report for both stages (iterations numbered on)."""
    offset = warmup.iterations
    history = warmup.history + [dataclasses.replace(h, iteration=h.iteration + offset) for h in main.history]
    return dataclasses.replace(
        main,
        iterations=warmup.iterations + main.iterations,
        warmup_iterations=warmup.iterations,
        compile_s=warmup.compile_s + main.compile_s,
        solve_s=warmup.solve_s + main.solve_s,
        history=history,
    )
