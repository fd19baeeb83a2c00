"""Native kernels (the default, ``DTAMP_NATIVE=on``) against the JAX code (``DTAMP_NATIVE=off``).

For each scene, two problems are built and compiled, one with the native
kernels and one without (``DTAMP_NATIVE`` is read when a problem is built).
Each is solved once (the iterations, statuses and final iterates are
compared: the native kernels should take the same path, to within the
rounding of the linearization's sums). Then
``--rounds`` rounds (default 6) alternate between them: one cost
evaluation's mean over 20 calls at the initial guess and at the solution,
and one steady solve each. The machine's speed swings within minutes, so
the per-round ratio of the two solves is the figure to read.

Instead, ``--process`` times whole processes (import dtamp, load the
scene, solve it once: one command-line solve), native and JAX alternately,
with the caches filled by one untimed process each; ``--fresh`` times one
process each with empty JAX and Numba caches (a machine's first solve).

Run by hand, not in CI: ``python benchmarks/native.py [SCENE ...] [--rounds N] [--process | --fresh]``.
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
    previous = os.environ.get("DTAMP_NATIVE")
    for flag in ("on", "off"):
        os.environ["DTAMP_NATIVE"] = flag
        problems[flag] = dtamp.build_problem(scene)
        problems[flag].compile()
        results[flag] = dtamp.solve(scene, problem=problems[flag])
    if previous is None:
        os.environ.pop("DTAMP_NATIVE")
    else:
        os.environ["DTAMP_NATIVE"] = previous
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


_PROCESS = (
    "import time; t = time.perf_counter(); import dtamp; "
    "r = dtamp.solve(dtamp.load_scene({path!r})); print(time.perf_counter() - t, r.report.status)"
)


def process_seconds(path: str, flag: str, caches: str | None) -> float:
    """One process's seconds to import dtamp and solve ``path`` once (``DTAMP_NATIVE=flag``).

    ``caches``: a folder for empty JAX and Numba caches, emptied first; None: the usual caches.
    """
    env = dict(os.environ, DTAMP_NATIVE=flag)
    if caches is not None:
        subprocess.run(["rm", "-rf", f"{caches}/jax", f"{caches}/numba"], check=True)
        env.update(DTAMP_CACHE_DIR=f"{caches}/jax", NUMBA_CACHE_DIR=f"{caches}/numba")
    code = _PROCESS.format(path=str(ROOT / path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{path} (DTAMP_NATIVE={flag}) failed:\n{out.stderr[-2000:]}")
    return float(out.stdout.split()[-2])


def process_times(paths: list[str], repeat: int, fresh: bool) -> None:
    """Seconds a fresh process takes to import dtamp and solve each scene once, native and JAX.

    With ``fresh``, every process starts with empty JAX and Numba caches (a
    machine's first solve); otherwise it uses the usual caches, filled by
    one untimed process per setting first (every later command-line solve).
    """
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        caches = folder if fresh else None
        for path in paths:
            times: dict[str, list[float]] = {"on": [], "off": []}
            if not fresh:
                for flag in times:
                    process_seconds(path, flag, None)
            for _ in range(repeat):
                for flag in times:
                    times[flag].append(process_seconds(path, flag, caches))
            state = "empty caches" if fresh else "caches filled"
            for flag, name in (("on", "native"), ("off", "JAX")):
                print(f"  {path}, {state}, {name}: process " + ", ".join(f"{t:.2f}" for t in times[flag]) + " s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=DEFAULT)
    parser.add_argument("--rounds", type=int, default=6)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--process", action="store_true", help="time whole processes instead, caches filled")
    mode.add_argument("--fresh", action="store_true", help="time one whole process each instead, caches empty")
    args = parser.parse_args()
    if args.process or args.fresh:
        process_times(args.scenes, repeat=1 if args.fresh else args.rounds, fresh=args.fresh)
        return
    for path in args.scenes:
        compare(path, args.rounds)


if __name__ == "__main__":
    main()
