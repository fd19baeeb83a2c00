"""The ``dtamp`` command line.

Exit codes: 0 a valid plan (or a passed check), 1 the solve did not converge
(or the check failed), 2 bad input (the message names file, field, reason),
130 interrupted.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_INFEASIBLE, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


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

    if out is not None and out.exists() and any(out.iterdir()) and not force:
        return _error(f"{out} exists and is not empty; pass --force to overwrite it")
    earlier = out is not None and (out / "result.json").exists()
    interrupted = {"flag": False}

    def on_sigint(signum, frame):  # noqa: ARG001
        interrupted["flag"] = True

    previous = signal.signal(signal.SIGINT, on_sigint)
    deadline = None if time_limit is None else time.perf_counter() + time_limit

    def should_stop() -> str | None:
        if interrupted["flag"]:
            return "interrupted"
        if deadline is not None and time.perf_counter() > deadline:
            return "time_limit"
        return None

    print(f"solving {scene.name}: {len(scene.robots)} robots, {len(scene.objects)} objects", file=sys.stderr)
    try:
        result = solve(scene, progress=_Progress(quiet), should_stop=should_stop)
    finally:
        signal.signal(signal.SIGINT, previous)
    print(f"variables: {result.report.variables}", file=sys.stderr)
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
    if out is not None:
        target = out
        if result.report.status in ("interrupted", "time_limit") and earlier:
            # A stopped solve never replaces a finished one: keep it beside.
            target = out / "interrupted"
        path = result.save(target)
        print(f"wrote {path}", file=sys.stderr)
    if result.report.status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_OK if result.converged else EXIT_INFEASIBLE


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
