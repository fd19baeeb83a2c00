"""Steady solves with XLA's CPU pool at one thread and at JAX's default (one per core).

The pool size is fixed when JAX creates its CPU client, so every measurement
runs in a fresh process (``DTAMP_CPU_THREADS=1`` or ``auto``), the two
alternately, ``--rounds`` times (default 2) per scene: a first solve that
compiles or loads the kernels, then ``--repeat`` steady solves (default 3),
their median. The iterations are checked to be the same in every process.

Run by hand, not in CI: ``python benchmarks/threads.py [SCENE ...] [--rounds N] [--repeat N]``
(scene paths relative to the repository root).
Prints one line per process and a summary per scene; nothing is written.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from _common import child_json

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [
    "scenes/paper/wall.yaml",
    "scenes/paper/no_wall.yaml",
    "scenes/paper/chain_5.yaml",
    "scenes/paper/drawer.yaml",
    "scenes/paper/two_blocks.yaml",
    "src/dtamp/scenes/demo.yaml",
    "scenes/paper/chain_3.yaml",
    "scenes/paper/three_blocks.yaml",
]
SETTINGS = ("auto", "1")

_CHILD = """
import json, sys, time
import dtamp
from dtamp._config import cpu_pool_threads
scene = dtamp.load_scene(sys.argv[1])
problem = dtamp.build_problem(scene)
dtamp.solve(scene, problem=problem)
times = []
for _ in range(int(sys.argv[2])):
    start = time.perf_counter()
    result = dtamp.solve(scene, problem=problem)
    times.append(time.perf_counter() - start)
print(json.dumps({"threads": cpu_pool_threads(), "iterations": result.report.iterations, "times": times}))
"""


def measure(scene: str, setting: str, repeat: int) -> dict:
    env = {"DTAMP_CPU_THREADS": setting, "OPENBLAS_NUM_THREADS": "1"}
    return child_json(_CHILD, [str(ROOT / scene), str(repeat)], env, f"{scene} with DTAMP_CPU_THREADS={setting}")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=DEFAULT)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if args.rounds < 1 or args.repeat < 1:
        raise SystemExit("--rounds and --repeat must be at least 1")
    for scene in args.scenes:
        medians: dict[str, list[float]] = {setting: [] for setting in SETTINGS}
        iterations = set()
        for _ in range(args.rounds):
            for setting in SETTINGS:
                row = measure(scene, setting, args.repeat)
                medians[setting].append(statistics.median(row["times"]))
                iterations.add(row["iterations"])
                times = " ".join(f"{t:.3f}" for t in row["times"])
                print(f"{scene:34s} DTAMP_CPU_THREADS={setting:4s} pool {row['threads']}  {times}", flush=True)
        if len(iterations) != 1:
            raise SystemExit(f"{scene}: the iterations differ between processes: {sorted(iterations)}")
        default, one = (", ".join(f"{m:.2f}" for m in medians[s]) for s in SETTINGS)
        print(f"{scene:34s} {iterations.pop()} it; medians s, JAX default: {default}; one thread: {one}", flush=True)


if __name__ == "__main__":
    main()
