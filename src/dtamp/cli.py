"""The ``dtamp`` command line.

Exit codes: 0 a valid plan (or a passed check), 1 the solve did not converge
(or the check failed), 2 bad input (the message names file, field, reason),
130 interrupted. A converged plan whose samples between the solver's
evaluation points fail the quick check still exits 0, with a warning on
stderr (:func:`sample_check_warnings`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dtamp._scene import SolverSettings

EXIT_OK, EXIT_INFEASIBLE, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
#: After Ctrl-C, how long an iterating solve gets to stop by itself.
_INTERRUPT_GRACE_S = 0.5


#: What a failed solve's status tells the user to try (printed after its largest violations).
_FAILURE_HINTS = {
    "violation_stalled": (
        "Growing the penalty stopped reducing the violation (penalty.stall_growths): the iterate is a local "
        "minimum of the violation (the five largest are listed above). If the task is feasible, another "
        "initialization (solver.object_init, solver.weight_init, solver.initial_damping) or more nodes "
        "may reach a plan."
    ),
    "constraints_not_satisfied": (
        "The penalty reached penalty.max with a violation above tolerance; a larger penalty.max or another "
        "initialization may help."
    ),
    "max_iterations": "solver.max_iterations was reached; more iterations may converge.",
}


def failure_hints(status: str, worst: list[tuple[str, float]], solver: SolverSettings) -> list[str]:
    """What to try after a failed solve: the status's hint, and the step model when collisions fail.

    ``worst``: (family, largest violation) pairs, largest first.
    """
    hint = _FAILURE_HINTS.get(status)
    if hint is None:
        return []
    hints = [hint]
    collision_first = bool(worst) and "collision" in worst[0][0] and worst[0][1] > solver.violation_tolerance
    # Not when the collision_cubic step already ran, as the fallback after these statuses (dtamp.solve).
    from dtamp._api import FALLBACK_STATUSES

    fell_back = solver.fallback_step_model != "none" and status in FALLBACK_STATUSES
    if collision_first and solver.step_model == "gauss_newton" and not fell_back:
        hints.append(
            "A collision family is the most violated: solver.step_model: collision_cubic gives the steps a "
            "model that sees the obstacles (slower per iteration; docs/method.md, Step model)."
        )
    return hints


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
    from dtamp._transcription import initial_lift

    lines = [f"scene {scene.name}  ({scene.source})", f"  horizon T = {scene.horizon:g} s, nodes N = {scene.nodes}"]
    lines.append("robots:")
    for robot in scene.robots:
        pos = ", ".join(f"{v:.3f}" for v in robot.mount.position)
        lines.append(f"  {robot.name:<14} {robot.model.name:<8} {robot.model.dof} joints  mount at ({pos})")
    lines.append("objects:")
    for j, obj in enumerate(scene.objects):
        size = " x ".join(f"{v:g}" for v in obj.size)
        start = ", ".join(f"{v:.3f}" for v in obj.start.position)
        goal = ", ".join(f"{v:.3f}" for v in obj.goal.position)
        lift = initial_lift(scene, j)
        lifted = f"  initial path lifted {lift:.2f} m over obstacles" if lift > 0.0 else ""
        lines.append(f"  {obj.name:<14} {size} m  start ({start})  goal ({goal}){lifted}")
    lines.append("surfaces:")
    for surface in scene.surfaces:
        where = (
            "unbounded" if not surface.bounded else f"centre {surface.center.tolist()} extent {surface.extent.tolist()}"
        )
        lines.append(f"  {surface.name:<14} height {surface.height:g} m  {where}")
    lines.append(f"variables: {problem.size}")
    lines.append(f"residual rows: {problem.rows}")
    other = "DTAMP_NATIVE=off for the JAX code" if problem.kernels == "native" else "DTAMP_NATIVE: see the README"
    lines.append(f"kernels: {problem.kernels} ({other})")
    lines.append("families:                 kind        instances    rows")
    for name, kind, instances, rows in problem.counts():
        lines.append(f"  {name:<22} {kind:<11} {instances:>9} {rows:>7}")
    return "\n".join(lines)


def _load(path: str, overrides=()):
    from dtamp._scene import SceneError, load_scene

    try:
        return load_scene(path, overrides=overrides), None
    except SceneError as exc:
        return None, str(exc)


def _announce_native_compilation(scene) -> None:
    """Say so before the first solve on a machine spends about a minute compiling the native kernels."""
    from dtamp import _config

    groups = ["blocks", "kinematics"] + (["collisions"] if scene.collision.enabled else [])
    if _config.native_kernels() and not all(_config.native_compiled(group) for group in groups):
        print("compiling the native kernels (once per machine, up to about a minute)", file=sys.stderr)


def _run_solve(
    scene,
    out: Path | None,
    quiet: bool,
    time_limit: float | None,
    force: bool,
    view_port: int | None = None,
    warm_start: Path | None = None,
) -> int:
    from dtamp._api import solve
    from dtamp._transcription import build_problem
    from dtamp._warmstart import WarmStartError, load_warm_start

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

    live: _LiveView | None = None

    def work() -> None:
        nonlocal live
        try:
            # In the worker, once Ctrl-C is handled: it may come as soon as this line shows.
            _announce_native_compilation(scene)
            state["problem"] = build_problem(scene)
            initial = None
            if warm_start is not None:
                initial, taken = load_warm_start(state["problem"], warm_start)
                print(f"warm start from {warm_start}: {', '.join(taken)}", file=sys.stderr)
            progress = _Progress(quiet)
            if view_port is not None:
                live = _LiveView(scene, state["problem"], view_port)
                progress = live.wrap(progress)
            print(f"variables: {state['problem'].size}; compiling (cached after the first run)", file=sys.stderr)
            state["result"] = solve(
                scene,
                problem=state["problem"],
                initial=initial,
                progress=progress,
                should_stop=should_stop,
                notify=lambda line: print(line, file=sys.stderr),
            )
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
        if live is not None:
            live.close()
        if isinstance(state["error"], WarmStartError):
            return _error(str(state["error"]))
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
        for hint in failure_hints(result.report.status, worst, result.scene.solver):
            print(hint, file=sys.stderr)
    target = target_for(result.report.status)
    path = None
    if target is not None:
        path = result.save(target)
        print(f"wrote {path}", file=sys.stderr)
    if result.converged:
        import json

        document = json.loads(path.read_text()) if path is not None else result.to_dict(violations=False)
        for line in sample_check_warnings(document, target):
            print(line, file=sys.stderr)
    code = EXIT_OK if result.converged else EXIT_INFEASIBLE
    if result.report.status == "interrupted":
        code = EXIT_INTERRUPTED
    if live is not None:
        live.finish(result)
    return code


class _LiveView:
    """``solve --view``: the viewer showing the solver's iterate while it optimises.

    The iterate is taken from ``problem.linearize`` (called once per accepted
    iteration), turned into a result.json document by ``Result.to_dict`` and
    shown, at most :data:`LIVE_RATE` times a second, by a thread of its own so
    the solve does not wait for the viewer.
    """

    LIVE_RATE = 4.0

    def __init__(self, scene, problem, port: int):
        import tempfile

        from dtamp._plan import EE_LINK, Result
        from dtamp._transcription import initial_guess

        self.scene, self.problem, self.Result = scene, problem, Result
        self.folder = Path(tempfile.mkdtemp(prefix="dtamp-view-"))
        self.urdf_paths = {}
        for robot in scene.robots:
            relative = f"robots/{robot.name}.urdf"
            robot.model.write_urdf(self.folder / relative, robot.mount.matrix(), EE_LINK)
            self.urdf_paths[robot.name] = relative
        self.lock = threading.Lock()
        self.latest = initial_guess(problem)
        self.history: list = []
        self.shown = -1
        self.updates = 0
        self.update_s = 0.0
        self.stop = threading.Event()
        original = problem.linearize

        def linearize(x, mu):  # the accepted iterate, on every iteration
            with self.lock:
                self.latest = x
            return original(x, mu)

        problem.linearize = linearize
        from dtamp.view import Viewer

        self.viewer = Viewer(self._plan(self.latest, None), port=port, playing=True, title="solving: initial guess")
        print(f"viewer: {self.viewer.url} (the iterate, updated while solving)", file=sys.stderr, flush=True)
        self.thread = threading.Thread(target=self._loop, name="dtamp-live-view", daemon=True)
        self.thread.start()

    def _plan(self, x, report, fast: bool = False):
        import numpy as np

        from dtamp._solver import SolveReport
        from dtamp.resultfile import plan_from_dict

        if report is None:
            report = SolveReport(
                variables=self.problem.size,
                residual_rows=self.problem.rows,
                iterations=len(self.history),
                converged=False,
                status="running",
                compile_s=0.0,
                solve_s=0.0,
                objective=float("nan"),
                cost=float("nan"),
                max_violation={},
                penalty=(self.scene.penalty.equality, self.scene.penalty.inequality),
                history=list(self.history),
                backend="",
                kernels=self.problem.kernels,
            )
        result = self.Result(self.scene, self.problem, x, report)
        if fast:
            # The viewer places links from the URDFs itself; skipping the solver's
            # NumPy forward kinematics for ee_pose makes an update ~10x cheaper.
            result.ee_trajectory = lambda robot, q: np.tile(np.eye(4), (len(q), 1, 1))  # type: ignore[method-assign]
        return plan_from_dict(result.to_dict(self.urdf_paths, violations=False), self.folder)

    def wrap(self, progress):
        def record(it) -> None:
            with self.lock:
                self.history.append(it)
            progress(it)

        return record

    def _loop(self) -> None:
        while not self.stop.wait(1.0 / self.LIVE_RATE):
            with self.lock:
                count, x, last = len(self.history), self.latest, (self.history[-1] if self.history else None)
            if count == self.shown or last is None:
                continue
            start = time.perf_counter()
            status = (
                f"solving: iteration {last.iteration}, objective {last.objective:.4g}, "
                f"max violation {last.max_violation:.2e}"
            )
            self.viewer.update_plan(self._plan(x, None, fast=True), status)
            self.update_s += time.perf_counter() - start
            self.shown, self.updates = count, self.updates + 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        self.viewer.close()

    def finish(self, result) -> None:
        """Show the final plan and keep serving until Ctrl-C."""
        self.stop.set()
        self.thread.join(timeout=2.0)
        state = "converged" if result.converged else f"not converged ({result.report.status})"
        self.viewer.update_plan(self._plan(result.x, result.report), f"final: {state}")
        mean = self.update_s / max(self.updates, 1)
        _serve_until_interrupted(
            f"viewer: {self.updates} updates while solving ({mean * 1000:.0f} ms each); "
            f"showing the final plan at {self.viewer.url} (Ctrl-C to quit)",
            sys.stderr,
        )
        self.viewer.close()


def _serve_until_interrupted(message: str, stream=None) -> None:
    """Print ``message`` (once Ctrl-C is handled), then block until Ctrl-C (SIGINT) or SIGTERM."""
    done = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(message, file=stream or sys.stdout, flush=True)
        while not done.wait(0.2):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _interrupted_before_iterating(scene, problem, target: Path | None) -> int:
    """Ctrl-C while compiling: write the initial iterate (the best so far) and leave at once.

    Interrupted while Numba compiles the native kernels, the worker has no
    problem yet: one is built here with the JAX code (about a second, no
    compiling; the initial iterate does not depend on the kernels).
    """
    from dtamp._plan import Result
    from dtamp._solver import SolveReport
    from dtamp._transcription import build_problem, initial_guess

    print("interrupted before the first iteration (while compiling)", file=sys.stderr)
    if problem is None and target is not None:
        # The worker is left as it is: the process ends below.
        os.environ["DTAMP_NATIVE"] = "off"
        problem = build_problem(scene)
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
            kernels=problem.kernels,
        )
        path = Result(scene, problem, initial_guess(problem), report).save(target, violations=False)
        print(f"wrote {path}", file=sys.stderr)
    sys.stderr.flush()
    sys.stdout.flush()
    # The compiling thread cannot be stopped; leave without waiting for it.
    os._exit(EXIT_INTERRUPTED)


def sample_check_warnings(document: dict, folder: Path | None) -> list[str]:
    """Warnings for a converged plan whose written samples fail the quick check.

    The solver's constraints hold at their evaluation points (three per
    segment for the grasp, eleven for collisions); between them a long,
    fast carry can drift from the gripper. This runs
    :func:`dtamp.check.check_document` without URDF kinematics and meshes
    (a fraction of a second) on the written samples and names the worst
    sample of each failing check. The plan is still reported (exit 0): the
    solve met its tolerances, and ``dtamp check`` is the complete verdict.
    """
    from collections import Counter

    from dtamp.check import check_document

    report = check_document(document, collisions=False, kinematics=False)
    if report.ok:
        return []
    lines = [
        "WARNING: the written plan fails the check of its samples "
        "(the solver's constraints hold at its evaluation points, not always between them):"
    ]
    for check, count in Counter(f.check for f in report.failures).items():  # in the report's order
        worst = report.worst_failure(check)
        assert worst is not None  # the check has failures
        lines.append(f"  {worst.describe()}  (worst of {count} samples)")
    where = str(folder) if folder is not None else "DIR (solve with --out DIR)"
    lines.append(
        "Shorter segments (more nodes) keep the plan closer to its constraints between the points; "
        f"`dtamp check {where}` runs the complete check (URDF kinematics, mesh collisions)."
    )
    return lines


def cmd_solve(args: argparse.Namespace) -> int:
    scene, error = _load(args.scene, args.set or ())
    if error:
        return _error(error)
    return _run_solve(
        scene,
        Path(args.out) if args.out else None,
        args.quiet,
        args.time_limit,
        args.force,
        view_port=args.port if args.view else None,
        warm_start=Path(args.warm_start) if args.warm_start else None,
    )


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
    _announce_native_compilation(scene)
    print(_describe_scene(scene, build_problem(scene)))
    from dtamp._collision_model import describe

    print()
    if scene.collision.enabled:
        print(
            f"collision models (margin {scene.collision.margin:g} m, "
            f"{scene.collision.samples_per_segment} samples per segment):"
        )
        for model in {r.model.name: r.model for r in scene.robots}.values():
            print(f"  {model.name}:")
            print(describe(model))
        for obstacle in scene.obstacles:
            size = " x ".join(f"{v:.3g}" for v in obstacle.size)
            where = ", ".join(f"{v:.3g}" for v in obstacle.pose.position)
            print(f"  obstacle {obstacle.name}: box {size} m at ({where})")
    else:
        print("collision avoidance: off")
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


def _plan_or_error(folder: str):
    from dtamp.resultfile import ResultFileError, load_plan

    try:
        return load_plan(folder), None
    except ResultFileError as exc:
        return None, str(exc)


def _warn_missing_meshes(missing: list[str]) -> None:
    if missing:
        print(
            f"dtamp: warning: {len(missing)} mesh files of the URDFs cannot be read (first: {missing[0]}); "
            "those links are not drawn",
            file=sys.stderr,
        )


def cmd_view(args: argparse.Namespace) -> int:
    from dtamp.resultfile import ResultFileError
    from dtamp.view import Viewer

    plan, error = _plan_or_error(args.dir)
    if error or plan is None:
        return _error(error or "no plan")
    try:
        viewer = Viewer(plan, host=args.host, port=args.port, start_time=args.time, playing=args.play)
    except ResultFileError as exc:
        return _error(str(exc))
    except OSError as exc:
        return _error(f"cannot serve on {args.host}:{args.port}: {exc}")
    _warn_missing_meshes(viewer.scene.missing_meshes)
    if args.open:
        import webbrowser

        webbrowser.open(viewer.url)
    _serve_until_interrupted(f"dtamp view: {Path(args.dir) / 'result.json'} at {viewer.url} (Ctrl-C to stop)")
    viewer.close()
    return EXIT_OK


def cmd_export_html(args: argparse.Namespace) -> int:
    from dtamp.resultfile import ResultFileError
    from dtamp.view import export_html

    plan, error = _plan_or_error(args.dir)
    if error or plan is None:
        return _error(error or "no plan")
    if not args.fps > 0:
        return _error(f"--fps must be positive, got {args.fps}")
    missing: list[str] = []
    try:
        path = export_html(
            plan, Path(args.out) if args.out else Path(args.dir) / "replay.html", fps=args.fps, missing=missing
        )
    except ResultFileError as exc:
        return _error(str(exc))
    _warn_missing_meshes(missing)
    print(f"wrote {path}")
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from dtamp.plots import plot_all
    from dtamp.resultfile import ResultFileError

    plan, error = _plan_or_error(args.dir)
    if error or plan is None:
        return _error(error or "no plan")
    try:
        paths = plot_all(plan, Path(args.out) if args.out else Path(args.dir) / "plots")
    except ResultFileError as exc:
        return _error(str(exc))
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    from dtamp.export import export_trajectories

    plan, error = _plan_or_error(args.dir)
    if error or plan is None:
        return _error(error or "no plan")
    if not (args.rate > 0 and args.rate < 1e6):
        return _error(f"--rate must be a positive number of samples per second, got {args.rate}")
    if not plan.converged:
        print(f"dtamp: warning: {Path(args.dir) / 'result.json'} is not a converged plan", file=sys.stderr)
    if any(not r.exact for r in plan.robots):
        print(
            "dtamp: warning: result.json has no spline nodes (older file); interpolating the samples",
            file=sys.stderr,
        )
    paths = export_trajectories(
        plan, Path(args.out) if args.out else Path(args.dir) / "trajectories", args.rate, args.format
    )
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK


def _port(text: str) -> int:
    """A TCP port number for argparse."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 1..65535, got {port}")
    return port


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
    solve.add_argument(
        "--view", action="store_true", help="show the iterate in the browser viewer while solving (a few updates/s)"
    )
    solve.add_argument(
        "--port", type=_port, default=8080, help="viewer port for --view (default 8080, or the next free)"
    )
    solve.add_argument(
        "--warm-start",
        metavar="DIR",
        help="start from the solution in DIR/result.json (robots and objects matched by name) instead of "
        "the default initialization, e.g. to continue with a changed objective",
    )
    solve.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a scene field before validation, e.g. --set objective.object_acceleration=0.01 "
        "or --set 'robots[0].rest=[0, -1, 1, 0, 0, 0]' (VALUE is YAML; repeatable)",
    )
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

    view = sub.add_parser("view", help="serve the plan of DIR/result.json in the browser (3D, timeline, weights)")
    view.add_argument("dir", help="folder holding result.json")
    view.add_argument("--port", type=_port, default=8080, help="port (default 8080, or the next free one)")
    view.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    view.add_argument("--time", type=float, default=0.0, metavar="S", help="start with the time cursor at S seconds")
    view.add_argument("--play", action="store_true", help="start playing at once")
    view.add_argument("--open", action="store_true", help="also open the page in the default web browser")
    view.set_defaults(func=cmd_view)

    html = sub.add_parser("export-html", help="write a self-contained HTML replay of DIR/result.json")
    html.add_argument("dir", help="folder holding result.json")
    html.add_argument("--out", "-o", help="output .html file or folder (default DIR/replay.html)")
    html.add_argument("--fps", type=float, default=30.0, help="recorded frames per second of plan time (default 30)")
    html.set_defaults(func=cmd_export_html)

    plot = sub.add_parser("plot", help="write PNG plots of DIR/result.json (weights, objective, filmstrip)")
    plot.add_argument("dir", help="folder holding result.json")
    plot.add_argument("--out", "-o", help="output folder (default DIR/plots)")
    plot.set_defaults(func=cmd_plot)

    export = sub.add_parser("export", help="write per-robot joint trajectories and gripper commands for controllers")
    export.add_argument("dir", help="folder holding result.json")
    export.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="samples per second (default 100)")
    export.add_argument("--format", choices=("csv", "json"), default="csv", help="csv, or json (ROS JointTrajectory)")
    export.add_argument("--out", "-o", help="output folder (default DIR/trajectories)")
    export.set_defaults(func=cmd_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dtamp`` command."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:  # Ctrl-C outside the commands' own handling (e.g. while starting up)
        print("dtamp: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`dtamp info SCENE | head`): not an error of
        # ours. Point stdout at devnull so the interpreter's final flush does
        # not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
