"""Robustness of the paper scenes to small changes.

Run by hand: ``python benchmarks/robustness.py [chains] [va] [fig4] [--set KEY=VALUE ...] [--check]``
(chains and va by default; ``--set`` changes a scene field of every variant,
e.g. ``--set solver.step_model=collision_cubic``; ``--check`` also writes
each converged chains or va variant to a temporary folder and runs
``dtamp check`` on it, and a variant counts as solved only if that passes).
Each line names the main-stage runs when the fallback step model ran
(``solver.fallback_step_model``).

* chains: chain_2..chain_5 with T in {7, 8, 10, 11} s and with start and
  goal moved 5 cm either way across the lane; a variant is solved when it
  converges with the k - 1 neighbour handovers.
* va: the V-A scenes (wall.yaml, no_wall.yaml) with ``solver.initial_damping``
  changed by +-0.1% and +-1%, the block's start moved 1 cm along x or y,
  and its start turned by +-1 microradian about the vertical;
  a variant is solved when it converges with the paper's plan (wall: the UR5
  picks and hands over to the Kinova; no wall: the Kinova alone).
* fig4: two_blocks.yaml as shipped and with either block's start and goal
  moved 5 cm along y, or block_2's start and goal each moved 10 cm along x
  towards or away from each other (its travel 20 cm shorter or longer):
  each is solved, then continued from that solution with
  ``objective.object_acceleration=1.0`` (Fig. 4), and also solved with
  that objective from the scene's initialization. Reported: whether each
  solve's time windows (pick and place times per block) differ from the
  first solve's.
"""

import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import dtamp  # noqa: E402
from dtamp._rotations import rpy_to_matrix_np  # noqa: E402
from dtamp._scene import Pose  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def chain_variants(scene):
    for horizon in (7.0, 8.0, 10.0, 11.0):
        yield f"T={horizon:g}", scene.replace(horizon=horizon)
    for dy in (-0.05, 0.05):
        yield f"y{dy:+.2f}", scene.replace(objects=_moved(scene.objects, 0, [0.0, dy, 0.0], 0.0))


def va_variants(scene):
    for factor in (0.99, 0.999, 1.001, 1.01):
        solver = dataclasses.replace(scene.solver, initial_damping=scene.solver.initial_damping * factor)
        yield f"damping x{factor:g}", scene.replace(solver=solver)
    block = scene.objects[0]
    for axis, delta in ((0, -0.01), (0, 0.01), (1, -0.01), (1, 0.01)):
        offset = [0.0, 0.0, 0.0]
        offset[axis] = delta
        moved = dataclasses.replace(block, start=Pose(block.start.position + offset, block.start.rotation))
        yield f"start {'xy'[axis]}{delta:+.2f}", scene.replace(objects=(moved,))
    for yaw in (-1e-6, 1e-6):
        # Turned by a microradian about the vertical: no longer exactly
        # aligned with the wall (docs/experiments.md, V-A).
        yawed = rpy_to_matrix_np(np.array([0.0, 0.0, yaw])) @ block.start.rotation
        turned = dataclasses.replace(block, start=Pose(block.start.position, yawed))
        yield f"start yaw{yaw:+.0e}", scene.replace(objects=(turned,))


def fig4_variants(scene):
    yield "as shipped", scene
    for j in (0, 1):
        for dy in (-0.05, 0.05):
            yield f"block_{j + 1} y{dy:+.2f}", scene.replace(objects=_moved(scene.objects, j, [0.0, dy, 0.0], 0.0))
    for dx in (-0.1, 0.1):
        # block_2's start and goal closer together (dx < 0) or further apart.
        yield f"block_2 span{2 * dx:+.1f}", scene.replace(objects=_moved(scene.objects, 1, [-dx, 0.0, 0.0], 2 * dx))


def _moved(objects, j, offset, widen):
    """Objects with object j's start and goal moved by ``offset``, and its goal by ``widen`` more along x."""
    block = objects[j]
    moved = dataclasses.replace(
        block,
        start=Pose(block.start.position + offset, block.start.rotation),
        goal=Pose(block.goal.position + offset + [widen, 0.0, 0.0], block.goal.rotation),
    )
    return tuple(moved if k == j else o for k, o in enumerate(objects))


def _windows(result) -> tuple:
    """Per object, the times of its picks and places."""
    return tuple(
        tuple((e.type, e.t) for e in result.events if e.object == obj.name and e.type in ("pick", "place"))
        for obj in result.scene.objects
    )


def _paper_plan(result, with_wall: bool) -> bool:
    """The V-A plan of the paper: who picks first, and the handover."""
    events = result.events
    picks = [e for e in events if e.type == "pick"]
    if not picks or events[-1].type != "place" or events[-1].robot != "kinova":
        return False
    pairs = [(e.source, e.target) for e in result.handovers]
    if with_wall:
        return picks[0].robot == "ur5" and pairs == [("ur5", "kinova")]
    return {e.robot for e in events} == {"kinova"} and not pairs


#: Scene fields changed in every variant (``--set``).
OVERRIDES: list[str] = []
#: Whether converged variants must also pass ``dtamp check`` (``--check``).
CHECK = False


def _checked(result) -> str:
    """``dtamp check`` of a converged result, written to a temporary folder: '' when it passes."""
    import tempfile

    from dtamp.check import check_result

    with tempfile.TemporaryDirectory() as folder:
        result.save(folder)
        report = check_result(folder)
        worst = report.worst_failure()
        return "" if worst is None else f"{len(report.failures)} failures, worst {worst.describe()}"


def _sweep(names, variants, is_solved) -> tuple[int, int]:
    """Solve every variant of every scene; ``is_solved(name, result)`` judges the outcome."""
    solved = total = 0
    for name in names:
        base = dtamp.load_scene(ROOT / "scenes" / "paper" / f"{name}.yaml", overrides=OVERRIDES)
        for label, scene in variants(base):
            result = dtamp.solve(scene)
            ok = result.converged and is_solved(name, result)
            failed_check = _checked(result) if CHECK and ok else ""
            ok = ok and not failed_check
            solved += ok
            total += 1
            plan = ", ".join(
                f"handover {e.source}->{e.target}" if e.type == "handover" else f"{e.type} {e.robot}"
                for e in result.events
            )
            runs = f" [{result.report.runs()}]" if result.report.runs() else ""
            print(
                f"{name:7s} {label:15s} {'OK ' if ok else 'BAD'} {result.report.status:26s} "
                f"it {result.report.iterations:4d} solve {result.report.solve_s:.2f} s  {plan}{runs}"
                + (f"  check FAILED: {failed_check}" if failed_check else ""),
                flush=True,
            )
    return solved, total


def chains() -> tuple[int, int]:
    def k_minus_one_handovers(name, result):
        return len(result.handovers) == int(name.split("_")[1]) - 1

    return _sweep([f"chain_{arms}" for arms in (2, 3, 4, 5)], chain_variants, k_minus_one_handovers)


def va() -> tuple[int, int]:
    return _sweep(["wall", "no_wall"], va_variants, lambda name, result: _paper_plan(result, name == "wall"))


def _outcome(result, first) -> str:
    same = "same windows" if _windows(result) == _windows(first) else f"other windows {_windows(result)}"
    return f"{result.report.status}, {same}, objective {result.report.objective:.3f}"


def fig4() -> tuple[int, int]:
    """Variants whose continuation with f_a changed the time windows, of those whose first solve converged."""
    changed = total = 0
    base = dtamp.load_scene(ROOT / "scenes" / "paper" / "two_blocks.yaml", overrides=OVERRIDES)
    for label, scene in fig4_variants(base):
        first = dtamp.solve(scene)
        with_accelerations = scene.replace(objective=dataclasses.replace(scene.objective, object_acceleration=1.0))
        continued = dtamp.solve(with_accelerations, initial=first.x)
        scratch = dtamp.solve(with_accelerations)
        if first.converged:
            total += 1
            changed += continued.converged and _windows(continued) != _windows(first)

        print(
            f"{label:15s} first {first.report.status} {_windows(first)}; "
            f"continued: {_outcome(continued, first)}; from the start: {_outcome(scratch, first)}",
            flush=True,
        )
    return changed, total


def main(argv: list[str]) -> None:
    # Each part counts its variants that meet its criterion, named here.
    parts = {
        "chains": (chains, "solved"),
        "va": (va, "solved"),
        "fig4": (fig4, "with windows changed by the continuation"),
    }
    from _common import pop_overrides

    OVERRIDES.extend(pop_overrides(argv))
    global CHECK
    CHECK = "--check" in argv
    argv = [a for a in argv if a != "--check"]
    for part in argv or ["chains", "va"]:
        if part not in parts:
            sys.exit(f"unknown part {part!r}: choose from {', '.join(parts)}")
        run, criterion = parts[part]
        met, total = run()
        print(f"{part}: {met} of {total} variants {criterion}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
