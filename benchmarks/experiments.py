"""The experiments of section V beyond the chains: solve, check, plot, time.

For every experiment scene, in one process: solve it (a first solve that
compiles, then a steady-state solve of the same problem for the timing),
write ``out/experiments/NAME/result.json``, run ``dtamp check`` on it, and
make its figures from result.json alone with ``dtamp plot`` (copied to
``docs/figures/NAME-weights.png``, ``NAME-objective.png`` and, for V-D,
``NAME-grasp-orientations.png``). The Fig. 4 experiment is two solves: the
``two_blocks`` scene, then a warm start from it with the blocks'
accelerations added to the objective (``two_blocks_fa``).

Run by hand, not in CI: ``python benchmarks/experiments.py [NAME ...]``.
Writes ``benchmarks/experiments.json`` (wall time, iterations, plan, check).
"""

from __future__ import annotations

import json
import platform
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "experiments"
FIGURES = ROOT / "docs" / "figures"
#: name -> (scene file, overrides, warm start from)
EXPERIMENTS = {
    "slow_handover": ("slow_handover.yaml", [], None),
    "two_blocks": ("two_blocks.yaml", [], None),
    "two_blocks_fa": ("two_blocks.yaml", ["objective.object_acceleration=1.0"], "two_blocks"),
    # The same objective from the scene's own initialization, not continued.
    "two_blocks_fa_scratch": ("two_blocks.yaml", ["objective.object_acceleration=1.0"], None),
    "reorient": ("reorient.yaml", [], None),
    "three_blocks": ("three_blocks.yaml", [], None),
    "drawer": ("drawer.yaml", [], None),
    "drawer_goal_on_top": ("drawer_goal_on_top.yaml", [], None),
    "wall": ("wall.yaml", [], None),
    "no_wall": ("no_wall.yaml", [], None),
}


def moving_windows(data: dict, threshold: float = 0.01) -> dict[str, list[float] | None]:
    """Per object, the first and last sample time at which it moves faster than ``threshold`` m/s."""
    import numpy as np

    t = np.array(data["t"])
    windows: dict[str, list[float] | None] = {}
    for obj in data["objects"]:
        position = np.array(obj["pose"])[:, :3]
        moving = t[np.linalg.norm(np.gradient(position, t, axis=0), axis=1) > threshold]
        windows[obj["name"]] = [round(float(moving.min()), 2), round(float(moving.max()), 2)] if moving.size else None
    return windows


def run(name: str) -> dict:
    import dtamp
    from dtamp._warmstart import load_warm_start
    from dtamp.check import check_result
    from dtamp.plots import plot_all
    from dtamp.resultfile import load_plan

    file, overrides, warm = EXPERIMENTS[name]
    scene = dtamp.load_scene(ROOT / "scenes" / "paper" / file, overrides=overrides)
    problem = dtamp.build_problem(scene)
    initial = None if warm is None else load_warm_start(problem, OUT / warm)[0]
    start = time.perf_counter()
    first = dtamp.solve(scene, problem=problem, initial=initial)
    first_run_s = time.perf_counter() - start
    start = time.perf_counter()
    result = dtamp.solve(scene, problem=problem, initial=initial)
    steady_s = time.perf_counter() - start
    folder = OUT / name
    if folder.exists():
        shutil.rmtree(folder)
    result.save(folder)
    report = check_result(folder)
    plots = plot_all(load_plan(folder), folder / "plots")
    FIGURES.mkdir(parents=True, exist_ok=True)
    for path in plots:
        label = {"grasp_weights.png": "grasp-orientations.png"}.get(path.name, path.name)
        if label in ("weights.png", "objective.png", "grasp-orientations.png"):
            shutil.copy(path, FIGURES / f"{name}-{label}")
    data = json.loads((folder / "result.json").read_text())
    del first
    return {
        "experiment": name,
        "scene": f"scenes/paper/{file}",
        "overrides": overrides,
        "warm_start": warm,
        "variables": result.report.variables,
        "converged": result.converged,
        "status": result.report.status,
        "iterations": result.report.iterations,
        "first_run_s": round(first_run_s, 2),
        "steady_solve_s": round(steady_s, 2),
        "max_violation": round(result.report.largest_violation, 6),
        "check_ok": report.ok,
        "check_worst": {k: round(v, 4) for k, v in report.worst.items()},
        "events": [e.describe() for e in result.events],
        "moving_windows": moving_windows(data),
    }


def main(argv: list[str]) -> int:
    names = argv or list(EXPERIMENTS)
    rows = []
    for name in names:
        row = run(name)
        rows.append(row)
        state = "converged" if row["converged"] else f"NOT converged ({row['status']})"
        print(
            f"{name:<15} {state:<36} {row['iterations']:>4} it  first {row['first_run_s']:6.2f} s  "
            f"steady {row['steady_solve_s']:6.2f} s  check {'ok' if row['check_ok'] else 'FAILED'}",
            flush=True,
        )
        for event in row["events"]:
            print(f"    {event}")
        print(f"    moving: {row['moving_windows']}")
    path = ROOT / "benchmarks" / "experiments.json"
    previous = json.loads(path.read_text())["experiments"] if path.exists() else []
    merged = {r["experiment"]: r for r in previous} | {r["experiment"]: r for r in rows}
    document = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "experiments": [merged[k] for k in EXPERIMENTS if k in merged],
    }
    path.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
