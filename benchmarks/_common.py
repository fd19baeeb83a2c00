"""Shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import dataclasses

from dtamp._scene import Scene, SolverSettings


def without_collisions(scene: Scene) -> Scene:
    """The scene with collision avoidance off, as the paper's Table I is measured.

    The chain scenes' ``grasp_init`` and ``warmup_iterations`` are their
    settings for collision avoidance (room for two grippers at a handover);
    without it the defaults are better (measured: chain_4 103 iterations with
    them against 170, chain_5 86 against not converged), so they are reset.
    """
    defaults = SolverSettings()
    return scene.replace(
        collision=dataclasses.replace(scene.collision, enabled=False),
        solver=dataclasses.replace(
            scene.solver, grasp_init=defaults.grasp_init, warmup_iterations=defaults.warmup_iterations
        ),
    )


def pop_overrides(argv: list[str]) -> list[str]:
    """Remove every ``--set KEY=VALUE`` pair from ``argv`` and return the values, in order."""
    overrides = []
    while "--set" in argv:
        at = argv.index("--set")
        overrides.append(argv[at + 1])
        del argv[at : at + 2]
    return overrides
