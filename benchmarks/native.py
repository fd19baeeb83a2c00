"""Native collision kernels (``DTAMP_NATIVE=on``) against the JAX code, in one process.

For each scene, two problems are built and compiled, one with the native
kernels and one without (``DTAMP_NATIVE`` is read when a problem is built).
Each is solved once (the iterations, statuses and final iterates are
compared: the native kernels should take the same path, to within the
rounding of the linearization's sums). Then
``--rounds`` rounds (default 6) alternate between them: one cost
evaluation's mean over 20 calls at the initial guess and at the solution,
and one steady solve each. The machine's speed swings within minutes, so
the per-round ratio of the two solves is the figure to read.

Also timed, in fresh processes, with the caches filled: importing dtamp and
loading the native kernels (``--process``).

Run by hand, not in CI: ``python benchmarks/native.py [SCENE ...] [--rounds N] [--process]``.
Prints only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["scenes/paper/wall.yaml", "scenes/paper/chain_5.yaml"]


def compare(path: str, rounds: int) -> None:
    import numpy as np

    import dtamp
    from dtamp._transcription import initial_guess

    scene = dtamp.load_scene(ROOT / path)
    penalty = (scene.penalty.equality, scene.penalty.inequality)
    problems, results = {}, {}
    for flag in ("on", "off"):
        os.environ["DTAMP_NATIVE"] = flag
        problems[flag] = dtamp.build_problem(scene)
        problems[flag].compile()
        results[flag] = dtamp.solve(scene, problem=problems[flag])
    os.environ.pop("DTAMP_NATIVE")
    paths = {flag: (r.report.iterations, r.report.status) for flag, r in results.items()}
    difference = float(np.max(np.abs(results["on"].x - results["off"].x)))
    print(f"{path}: native {paths['on']}, JAX {paths['off']}, final iterates differ by at most {difference:.1e}")
    start, solution = initial_guess(problems["on"]), results["off"].x

    def cost_ms(problem, x) -> float:
        total = 0.0
        for _ in range(20):
            problem.discard_reuse(cost=True)
            begin = time.perf_counter()
            problem.cost(x, penalty)
            total += time.perf_counter() - begin
        return 1000 * total / 20

    times: dict[str, dict[str, list[float]]] = {flag: {"start": [], "solution": [], "solve": []} for flag in problems}
    for _ in range(rounds):
        for flag, problem in problems.items():
            times[flag]["start"].append(cost_ms(problem, start))
            times[flag]["solution"].append(cost_ms(problem, solution))
            times[flag]["solve"].append(dtamp.solve(scene, problem=problem).report.solve_s)
    for flag, name in (("on", "native"), ("off", "JAX")):
        t = times[flag]
        costs = statistics.median(t["start"]), statistics.median(t["solution"])
        print(
            f"  {name:6s} cost {costs[0]:.2f} ms (start), {costs[1]:.2f} ms"
            f" (solution); steady solve median {statistics.median(t['solve']):.3f} s, range"
            f" {min(t['solve']):.3f}-{max(t['solve']):.3f}"
        )
    ratios = [a / b for a, b in zip(times["on"]["solve"], times["off"]["solve"], strict=True)]
    print(f"  native / JAX per round: {' '.join(f'{r:.3f}' for r in ratios)}; median {statistics.median(ratios):.3f}")


_IMPORT = "import time; t = time.perf_counter(); import dtamp; {extra}; print(time.perf_counter() - t)"


def process_times(repeat: int = 3) -> None:
    """Seconds to import dtamp, with and without loading the native kernels (fresh processes)."""
    extra = {
        "dtamp only": "pass",
        "with the native kernels": "from dtamp import _collision_native; _collision_native.ensure_registered()",
    }
    for _ in range(repeat):
        for name, code in extra.items():
            out = subprocess.run(
                [sys.executable, "-c", _IMPORT.format(extra=code)], capture_output=True, text=True, check=True
            )
            print(f"  import, {name}: {float(out.stdout):.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=DEFAULT)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--process", action="store_true", help="also time importing and loading the kernels")
    args = parser.parse_args()
    for path in args.scenes:
        compare(path, args.rounds)
    if args.process:
        process_times()


if __name__ == "__main__":
    main()
