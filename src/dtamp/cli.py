"""The ``dtamp`` command line.

Exit codes: 0 a valid plan (or a passed check), 1 the solve did not converge
(or the check failed), 2 bad input (the message names file, field, reason),
130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from pathlib import Path

EXIT_OK, EXIT_INFEASIBLE, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
#: After Ctrl-C, how long an iterating solve gets to stop by itself.
_INTERRUPT_GRACE_S = 0.5


def _error(message: str) -> int:
    print(f"dtamp: error: {message}", file=sys.stderr)
    return EXIT_INPUT


class _Progress:
    """Prints at most ~10 iteration lines a second (always the first ones)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.last = 0.0

    def __call__(self, record) -> None:
        now = time.perf_counter()
        if self.quiet or (record.iteration > 5 and now - self.last < 0.1):
            return
        self.last = now
        print(
            f"  iter {record.iteration:4d}  cost {record.cost:11.4e}  objective {record.objective:10.4e}  "
            f"max violation {record.max_violation:9.2e}  step {record.step:8.1e}  penalty {record.penalty:7.0e}",
            file=sys.stderr,
            flush=True,
        )


def _describe_scene(scene, problem) -> str:
    lines = [f"scene {scene.name}  ({scene.source})", f"  horizon T = {scene.horizon:g} s, nodes N = {scene.nodes}"]
    lines.append("robots:")
    for robot in scene.robots:
        pos = ", ".join(f"{v:.3f}" for v in robot.mount.position)
        lines.append(f"  {robot.name:<14} {robot.model.name:<8} {robot.model.dof} joints  mount at ({pos})")
    lines.append("objects:")
    for obj in scene.objects:
        size = " x ".join(f"{v:g}" for v in obj.size)
        start = ", ".join(f"{v:.3f}" for v in obj.start.position)
        goal = ", ".join(f"{v:.3f}" for v in obj.goal.position)
        lines.append(f"  {obj.name:<14} {size} m  start ({start})  goal ({goal})")
    lines.append("surfaces:")
    for surface in scene.surfaces:
        where = (
            "unbounded" if not surface.bounded else f"centre {surface.center.tolist()} extent {surface.extent.tolist()}"
        )
        lines.append(f"  {surface.name:<14} height {surface.height:g} m  {where}")
    lines.append(f"variables: {problem.size}")
    lines.append(f"residual rows: {problem.rows}")
    lines.append("families:                 kind        instances    rows")
    for name, kind, instances, rows in problem.counts():
        lines.append(f"  {name:<22} {kind:<11} {instances:>9} {rows:>7}")
    return "\n".join(lines)


def _load(path: str):
    from dtamp._scene import SceneError, load_scene

    try:
        return load_scene(path), None
    except SceneError as exc:
        return None, str(exc)


def _run_solve(scene, out: Path | None, quiet: bool, time_limit: float | None, force: bool) -> int:
    from dtamp._api import solve
    from dtamp._transcription import build_problem

    if out is not None and out.exists() and any(out.iterdir()) and not force:
        return _error(f"{out} exists and is not empty; pass --force to overwrite it")
    earlier = out is not None and (out / "result.json").exists()
    interrupted = threading.Event()

    def on_sigint(signum, frame):  # noqa: ARG001
        interrupted.set()

    deadline = None if time_limit is None else time.perf_counter() + time_limit

    def should_stop() -> str | None:
        if interrupted.is_set():
            return "interrupted"
        if deadline is not None and time.perf_counter() > deadline:
            return "time_limit"
        return None

    def target_for(status: str) -> Path | None:
        if out is None:
            return None
        # A stopped solve never replaces a finished one: keep it beside.
        return out / "interrupted" if status in ("interrupted", "time_limit") and earlier else out

    print(f"solving {scene.name}: {len(scene.robots)} robots, {len(scene.objects)} objects", file=sys.stderr)
    # The solve runs in a worker thread so that Ctrl-C is handled within a
    # second even while XLA compiles (a C++ call Python cannot interrupt).
    state: dict = {}

    def work() -> None:
        try:
            state["problem"] = build_problem(scene)
            print(f"variables: {state['problem'].size}; compiling (cached after the first run)", file=sys.stderr)
            state["result"] = solve(scene, problem=state["problem"], progress=_Progress(quiet), should_stop=should_stop)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            state["error"] = exc

    previous = signal.signal(signal.SIGINT, on_sigint)
    worker = threading.Thread(target=work, name="dtamp-solve", daemon=True)
    try:
        worker.start()
        while worker.is_alive():
            worker.join(0.05)
            if interrupted.is_set():
                worker.join(_INTERRUPT_GRACE_S)  # an iterating solve stops at once
                if worker.is_alive():
                    return _interrupted_before_iterating(scene, state.get("problem"), target_for("interrupted"))
    finally:
        signal.signal(signal.SIGINT, previous)
    if "error" in state:
        raise state["error"]
    result = state["result"]
    print(result.summary(), file=sys.stderr)
    worst = sorted(result.report.max_violation.items(), key=lambda kv: -kv[1])
    print("largest violation per family: " + ", ".join(f"{k} {v:.1e}" for k, v in worst), file=sys.stderr)
    if result.converged:
        print("plan:")
        print(result.timeline())
    else:
        print("NO VALID PLAN: the solve did not reach a feasible solution.", file=sys.stderr)
        for detail in result.problem.violation_details(result.x)[:5]:
            when = "" if detail["t"] is None else f"t = {detail['t']:6.2f} s"
            print(
                f"  {detail['family']:<16} {detail['subject']:<24} {when:<12}  violation {detail['amount']:.3g}",
                file=sys.stderr,
            )
    target = target_for(result.report.status)
    if target is not None:
        path = result.save(target)
        print(f"wrote {path}", file=sys.stderr)
    if result.report.status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_OK if result.converged else EXIT_INFEASIBLE


def _interrupted_before_iterating(scene, problem, target: Path | None) -> int:
    """Ctrl-C while compiling: write the initial iterate (the best so far) and leave at once."""
    from dtamp._plan import Result
    from dtamp._solver import SolveReport
    from dtamp._transcription import initial_guess

    print("interrupted before the first iteration (while compiling)", file=sys.stderr)
    if problem is not None and target is not None:
        report = SolveReport(
            variables=problem.size,
            residual_rows=problem.rows,
            iterations=0,
            converged=False,
            status="interrupted",
            compile_s=0.0,
            solve_s=0.0,
            objective=float("nan"),
            cost=float("nan"),
            max_violation={},
            penalty=(scene.penalty.equality, scene.penalty.inequality),
            history=[],
            backend="",
        )
        path = Result(scene, problem, initial_guess(problem), report).save(target, violations=False)
        print(f"wrote {path}", file=sys.stderr)
    sys.stderr.flush()
    sys.stdout.flush()
    # The compiling thread cannot be stopped; leave without waiting for it.
    os._exit(EXIT_INTERRUPTED)


def cmd_solve(args: argparse.Namespace) -> int:
    scene, error = _load(args.scene)
    if error:
        return _error(error)
    return _run_solve(scene, Path(args.out) if args.out else None, args.quiet, args.time_limit, args.force)


def cmd_demo(args: argparse.Namespace) -> int:
    from dtamp._scene import demo_scene_path

    scene, error = _load(str(demo_scene_path()))
    if error:  # pragma: no cover - the embedded scene is tested
        return _error(error)
    return _run_solve(scene, Path(args.out) if args.out else None, args.quiet, None, args.force)


def cmd_info(args: argparse.Namespace) -> int:
    from dtamp._transcription import build_problem

    scene, error = _load(args.scene)
    if error or scene is None:
        return _error(error or "no scene")
    print(_describe_scene(scene, build_problem(scene)))
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    from dtamp.check import check_result

    folder = Path(args.dir)
    if not (folder / "result.json").is_file():
        return _error(f"{folder / 'result.json'}: no such file")
    try:
        report = check_result(folder)
    except (ValueError, KeyError) as exc:
        return _error(f"{folder / 'result.json'}: {exc}")
    print(report.describe())
    return EXIT_OK if report.ok else EXIT_INFEASIBLE


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="dtamp", description="Differentiable task assignment and motion planning for pick-and-place."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    solve = sub.add_parser("solve", help="solve a scene file and write DIR/result.json")
    solve.add_argument("scene", help="scene YAML file")
    solve.add_argument("--out", "-o", help="output folder for result.json and the robots' URDFs")
    solve.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    solve.add_argument("--time-limit", type=float, metavar="S", help="stop after S seconds, keeping the best iterate")
    solve.add_argument("--quiet", "-q", action="store_true", help="no per-iteration progress")
    solve.set_defaults(func=cmd_solve)

    demo = sub.add_parser("demo", help="solve the embedded two-UR5 handover scene and print the plan")
    demo.add_argument("--out", "-o", help="also write the result to this folder")
    demo.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    demo.add_argument("--quiet", "-q", action="store_true", help="no per-iteration progress")
    demo.set_defaults(func=cmd_demo)

    info = sub.add_parser("info", help="print robots, objects, variables and constraint families of a scene")
    info.add_argument("scene", help="scene YAML file")
    info.set_defaults(func=cmd_info)

    check = sub.add_parser("check", help="independently check the physics of DIR/result.json")
    check.add_argument("dir", help="folder holding result.json")
    check.set_defaults(func=cmd_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dtamp`` command."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
