"""Robustness of the chain scenes to small changes: horizon T and the block's lane.

Run by hand: ``python benchmarks/robustness.py``. For chain_2..chain_5 it
solves the scene with T in {7, 8, 10, 11} s and with start and goal moved
5 cm either way across the lane, and reports whether each solve converged
with the k - 1 neighbour handovers.
"""

import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dtamp  # noqa: E402
from dtamp._scene import Pose  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def variants(scene):
    for horizon in (7.0, 8.0, 10.0, 11.0):
        yield f"T={horizon:g}", scene.replace(horizon=horizon)
    block = scene.objects[0]
    for dy in (-0.05, 0.05):
        moved = dataclasses.replace(
            block,
            start=Pose(block.start.position + [0, dy, 0], block.start.rotation),
            goal=Pose(block.goal.position + [0, dy, 0], block.goal.rotation),
        )
        yield f"y{dy:+.2f}", scene.replace(objects=(moved,))


def main() -> None:
    solved = total = 0
    for arms in (2, 3, 4, 5):
        base = dtamp.load_scene(ROOT / "scenes" / "paper" / f"chain_{arms}.yaml")
        for name, scene in variants(base):
            result = dtamp.solve(scene)
            handovers = len(result.handovers)
            ok = result.converged and handovers == arms - 1
            solved += ok
            total += 1
            print(
                f"chain_{arms} {name:6s} {'OK ' if ok else 'BAD'} {result.report.status:26s} "
                f"it {result.report.iterations:4d} solve {result.report.solve_s:.2f} s handovers {handovers}",
                flush=True,
            )
    print(f"{solved} of {total} variants solved", file=sys.stderr)


if __name__ == "__main__":
    main()
