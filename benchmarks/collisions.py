"""Cost of collision avoidance: per-iteration time and solve time, with and without.

For each scene (chain_5 and the V-A scenes by default), in one process: build
the problem with collisions on and off, compile, then time

* ``linearize_ms``: one evaluation of residuals, Jacobians, J^T r and J^T J
  (the bulk of a Gauss-Newton iteration) at the initial guess, mean of 20,
  and ``linearize_at_solution_ms`` the same at the solution; as in the
  solver, the cost was evaluated at that point first, and the collision
  families' violated sample times come from it;
* ``cost_ms``: one cost evaluation (the line search), mean of 20;
* ``solve_s``: steady-state solves (after a first solve that compiles),
  ``REPEAT`` of them (``--repeat N``): their median, with ``solve_min_s``,
  ``solve_max_s`` and every time in ``solve_times_s``, since this machine's
  speed swings by a third within minutes; ``iterations`` and ``status`` (the
  same in every solve, checked); ``per_iteration_ms`` = median solve_s /
  iterations;
* inside one more steady solve, every call timed: ``solve_linearizations`` and
  ``solve_cost_evaluations`` (the solver's
  evaluations at the start and end of the solve, and a linearization's own
  one at a point the cost was not evaluated at, which is then also inside
  that linearization's time), their mean and largest times
  (``solve_linearize_ms``, ``solve_linearize_max_ms``, ``solve_cost_ms``),
  so that the iterates with many pairs in contact count as often as the
  solve meets them; and ``solve_line_searches`` / ``solve_line_search_ms``,
  the line search's calls (each all its trials in one kernel call,
  ``Problem.line_search``).

Run by hand, not in CI: ``python benchmarks/collisions.py [SCENE ...] [--repeat N] [--set KEY=VALUE ...]``.
Writes ``benchmarks/collisions.json`` only for the default scenes and
without ``--set`` (which changes a scene field of every solve, e.g.
``--set solver.step_model=collision_cubic``); other runs print only.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dtamp import Scene

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["scenes/paper/chain_5.yaml", "scenes/paper/wall.yaml", "scenes/paper/no_wall.yaml"]
#: Steady solves timed per scene and setting (the median is reported).
REPEAT = 5


def measure(path: str, scene: Scene, collisions: bool, repeat: int = REPEAT) -> dict:
    """The row of ``scene`` (read from ``path``) with collisions on or off."""
    import numpy as np

    import dtamp
    from dtamp._transcription import initial_guess

    if not collisions:
        from _common import without_collisions

        scene = without_collisions(scene)
    problem = dtamp.build_problem(scene)
    compile_s = problem.compile()
    x = initial_guess(problem)
    penalty = (scene.penalty.equality, scene.penalty.inequality)
    dtamp.solve(scene, problem=problem)
    # Plain steady solves first: the timed one below wraps every call.
    times, paths = [], set()
    for _ in range(repeat):
        steady = dtamp.solve(scene, problem=problem)
        times.append(steady.report.solve_s)
        paths.add((steady.report.iterations, steady.report.status))
    solve_s = float(np.median(times))
    timed: dict[str, list[float]] = {"linearize": [], "cost": [], "line_search": []}

    def timer(name: str, kind: str):
        call = getattr(problem, name)

        def timed_call(*args, **kwargs):
            start = time.perf_counter()
            out = call(*args, **kwargs)
            timed[kind].append(1000 * (time.perf_counter() - start))
            return out

        setattr(problem, name, timed_call)

    # The step model's solver linearizes by linearize_with_near_rows instead.
    names = {
        "linearize": "linearize",
        "linearize_with_near_rows": "linearize",
        "cost": "cost",
        "line_search": "line_search",
    }
    for name, kind in names.items():
        timer(name, kind)
    try:
        result = dtamp.solve(scene, problem=problem)
    finally:
        for name in names:
            delattr(problem, name)
    report = result.report
    paths.add((report.iterations, report.status))
    if len(paths) > 1:
        raise SystemExit(f"{path}: the steady solves differ (iterations, status): {sorted(paths)}")

    def mean_ms(fn, point, cost: bool) -> float:
        # Each call evaluates anew: a repeated call at one point would
        # return the last numbers again (Problem.discard_reuse). The
        # linearization keeps the cost evaluation there, as in the solver.
        problem.cost(point, penalty)
        total = 0.0
        for _ in range(20):
            problem.discard_reuse(cost=cost)
            start = time.perf_counter()
            fn(point, penalty)
            total += time.perf_counter() - start
        return total / 20 * 1000

    linearize_ms, cost_ms = mean_ms(problem.linearize, x, False), mean_ms(problem.cost, x, True)
    # Collision Jacobians are taken only where a pair is violated (an active
    # set), so the linearization costs less near a solution than at the start.
    linearize_solution_ms = mean_ms(problem.linearize, result.x, False)
    return {
        "scene": path,
        "collisions": collisions,
        "variables": problem.size,
        "rows": problem.rows,
        "hessian_nnz": problem.hessian_nnz,
        "compile_s": round(compile_s, 2),
        "linearize_ms": round(linearize_ms, 2),
        "linearize_at_solution_ms": round(linearize_solution_ms, 2),
        "cost_ms": round(cost_ms, 2),
        "solve_s": round(solve_s, 3),
        "solve_min_s": round(min(times), 3),
        "solve_max_s": round(max(times), 3),
        "solve_times_s": [round(t, 3) for t in times],
        "iterations": report.iterations,
        "per_iteration_ms": round(1000 * solve_s / max(report.iterations, 1), 2),
        "solve_linearizations": len(timed["linearize"]),
        "solve_linearize_ms": round(float(np.mean(timed["linearize"])), 2),
        "solve_linearize_max_ms": round(float(np.max(timed["linearize"])), 2),
        "solve_cost_evaluations": len(timed["cost"]),
        "solve_cost_ms": round(float(np.mean(timed["cost"])), 2),
        "solve_line_searches": len(timed["line_search"]),
        "solve_line_search_ms": round(float(np.mean(timed["line_search"])), 2),
        "status": report.status,
        "max_violation": float(max(report.max_violation.values(), default=0.0)),
        "events": [e.describe() for e in result.events],
        "finite": bool(np.isfinite(report.cost)),
    }


def main() -> None:
    import argparse

    import dtamp

    # The docstring's first sentence (it wraps over two lines).
    parser = argparse.ArgumentParser(description=" ".join((__doc__ or "").split("\n\n")[0].split()))
    parser.add_argument("scenes", nargs="*", default=DEFAULT, help="scene files, relative to the repository root")
    parser.add_argument("--repeat", type=int, default=REPEAT, help=f"steady solves per setting (default {REPEAT})")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="change a scene field"
    )
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat: expected a whole number of solves >= 1, got {args.repeat}")
    scenes, overrides, repeat = list(args.scenes), list(args.overrides), args.repeat
    # Every scene read before the first (long) measurement, so that a bad one fails at once.
    try:
        loaded = [(path, dtamp.load_scene(ROOT / path, overrides=overrides)) for path in scenes]
    except dtamp.SceneError as exc:
        raise SystemExit(str(exc)) from None
    rows = []
    for path, scene in loaded:
        for collisions in (False, True):
            row = measure(path, scene, collisions, repeat)
            rows.append(row)
            print(
                f"{path:32s} collisions {'on ' if collisions else 'off'} rows {row['rows']:6d} "
                f"linearize {row['linearize_ms']:7.2f} / {row['linearize_at_solution_ms']:7.2f} ms  "
                f"cost {row['cost_ms']:6.2f} ms  "
                f"solve {row['solve_s']:6.2f} s ({row['solve_min_s']:.2f}-{row['solve_max_s']:.2f}, {repeat} solves)  "
                f"{row['iterations']:4d} it  {row['per_iteration_ms']:6.1f} ms/it  "
                f"{row['status']}; in the solve: {row['solve_linearizations']} linearizations "
                f"{row['solve_linearize_ms']:.2f} ms (at most {row['solve_linearize_max_ms']:.2f}), "
                f"{row['solve_cost_evaluations']} costs {row['solve_cost_ms']:.2f} ms, "
                f"{row['solve_line_searches']} line searches {row['solve_line_search_ms']:.2f} ms",
                flush=True,
            )
    # The committed baseline holds every default scene measured in one run on
    # one machine: a run on some scenes, or with changed fields, prints only.
    if not overrides and list(scenes) == list(DEFAULT):
        from _common import cpu_model

        from dtamp._config import cpu_pool_threads, native_kernels

        out = {
            # The day and hour too: this machine's speed swings within a day.
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": platform.platform(),
            "cpu": cpu_model(),
            "python": sys.version.split()[0],
            "xla_cpu_threads": cpu_pool_threads(),
            # DTAMP_NATIVE: the native kernels (the default on the CPU) or the JAX code.
            "native_kernels": native_kernels(),
            "rows": rows,
        }
        (ROOT / "benchmarks" / "collisions.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
