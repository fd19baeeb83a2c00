"""Table I of the paper, side by side: the chain scenes with 1..5 UR5s.

For every scene, three measurements, each in a fresh Python process:

* ``first_run_s``: a cold process with an empty compilation cache: import,
  load, build, compile and solve (what a new user sees the first time);
* ``cached_run_s``: the same in a second process, with the persistent
  compilation cache filled by the first;
* ``solve_s``: steady state, the mean of four solves in one process after a
  warm-up solve (the paper also averages four runs; its times include
  rendering).

Run by hand, not in CI: ``python benchmarks/table1.py`` (add ``--quick`` for a
single steady-state repetition). Writes ``benchmarks/table1.json``. The paper's
Table I is measured with collision avoidance off (it concerns the task and
motion transcription); ``--collisions`` keeps it on and writes
``benchmarks/table1_collisions.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {1: (9.2, 305), 2: (20.3, 436), 3: (28.5, 567), 4: (36.5, 698), 5: (46.3, 829)}


def worker(arms: int, repeats: int) -> dict:
    """Runs inside the measured process: solve once (timed from process start), then repeat."""
    start = float(os.environ["DTAMP_BENCH_START"])
    import dtamp

    scene = dtamp.load_scene(ROOT / "scenes" / "paper" / f"chain_{arms}.yaml")
    if os.environ.get("DTAMP_BENCH_COLLISIONS") == "off":
        from _common import without_collisions

        scene = without_collisions(scene)
    problem = dtamp.build_problem(scene)
    result = dtamp.solve(scene, problem=problem)
    first = time.time() - start
    report = result.report
    solves = []
    for _ in range(repeats):
        again = dtamp.solve(scene, problem=problem)
        solves.append(again.report.solve_s)
    return {
        "arms": arms,
        "variables": problem.size,
        "iterations": report.iterations,
        "converged": report.converged,
        "handovers": len(result.handovers),
        "largest_violation": report.largest_violation,
        "objective": report.objective,
        "compile_s": report.compile_s,
        "process_s": first,
        "solve_s": sum(solves) / len(solves) if solves else report.solve_s,
        "solve_runs_s": solves,
        "backend": report.backend,
    }


def run_process(arms: int, repeats: int, cache: str, collisions: bool = True) -> dict:
    env = dict(
        os.environ,
        DTAMP_CACHE_DIR=cache,
        OPENBLAS_NUM_THREADS="1",
        DTAMP_BENCH_START=repr(time.time()),
        DTAMP_BENCH_COLLISIONS="on" if collisions else "off",
    )
    proc = subprocess.run(
        [sys.executable, __file__, "--worker", str(arms), "--repeats", str(repeats)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--quick", action="store_true", help="one steady-state repetition")
    parser.add_argument("--arms", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    parser.add_argument("--out", default=None, help="default: benchmarks/table1.json (table1_collisions.json with)")
    parser.add_argument(
        "--collisions", action="store_true", help="keep collision avoidance on (the scenes' default); off otherwise"
    )
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.repeats)))
        return
    repeats = 1 if args.quick else args.repeats
    rows = []
    for arms in args.arms:
        with tempfile.TemporaryDirectory() as cache:
            cold = run_process(arms, 0, cache, args.collisions)
            warm = run_process(arms, repeats, cache, args.collisions)
        row = {
            **warm,
            "first_run_s": cold["process_s"],
            "first_compile_s": cold["compile_s"],
            "cached_run_s": warm["process_s"],
            "paper_wall_s": PAPER[arms][0],
            "paper_variables": PAPER[arms][1],
        }
        rows.append(row)
        print(
            f"arms {arms}: {row['variables']} vars (paper {row['paper_variables']}), {row['iterations']} it, "
            f"solve {row['solve_s']:.2f} s (paper {row['paper_wall_s']} s), first run {row['first_run_s']:.1f} s, "
            f"cached {row['cached_run_s']:.1f} s, violation {row['largest_violation']:.1e}, "
            f"{row['handovers']} handovers",
            file=sys.stderr,
            flush=True,
        )
    header = (
        "| arms | variables (paper) | iterations | handovers | solve s (paper) | first run s | cached run s |"
        " largest violation |\n|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    for r in rows:
        lines.append(
            f"| {r['arms']} | {r['variables']} ({r['paper_variables']}) | {r['iterations']} | {r['handovers']} | "
            f"{r['solve_s']:.2f} ({r['paper_wall_s']}) | {r['first_run_s']:.1f} | {r['cached_run_s']:.1f} | "
            f"{r['largest_violation']:.1e} |"
        )
    table = "\n".join(lines)
    print(table)
    meta = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_implementation()} "
        f"{platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
        "repeats": repeats,
        "collisions": args.collisions,
    }
    out = args.out or str(ROOT / "benchmarks" / ("table1_collisions.json" if args.collisions else "table1.json"))
    Path(out).write_text(json.dumps({"meta": meta, "rows": rows, "markdown": table}, indent=1) + "\n")


if __name__ == "__main__":
    main()
