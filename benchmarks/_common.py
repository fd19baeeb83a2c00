"""Shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

from dtamp._scene import Scene, SolverSettings


def cpu_model() -> str:
    """The processor's model name and vector extension, since timings differ by machine.

    Sessions here have run on machines about twice as fast as each other
    (the slower one a Zen 1 AMD EPYC with AVX2 only, 2026-12-22), so a
    timing is only comparable with one taken on the same model.
    """
    import platform

    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    vector = "avx512f" if "avx512f" in flags else "avx2" if "avx2" in flags else "no avx2"
    return f"{name or platform.machine()} ({os.cpu_count()} cpus, {vector})"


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


def child_json(code: str, args: list[str], env: dict[str, str], what: str, cwd: Path | None = None) -> dict:
    """Run ``code`` in a fresh Python process with ``env`` added; the JSON object on its last output line.

    A failed child ends the script with ``what`` and the child's stderr.
    """
    done = subprocess.run(
        [sys.executable, "-c", code, *args], env={**os.environ, **env}, capture_output=True, text=True, cwd=cwd
    )
    if done.returncode != 0:
        raise SystemExit(f"{what} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])
