"""A/B of the cost and linearization kernels of two source trees on the same calls.

A change to the kernels alone (not to the solver's arithmetic) must leave
every iterate bitwise the same; its speed is then best measured on exactly
the calls a solve makes, not on whole solves, whose time this machine's
changing speed blurs. This script:

1. solves the scene once with this checkout and records every call the
   solver makes to ``Problem.cost`` and ``Problem.linearize`` (points,
   penalty weights, Armijo bounds), a ``Problem.line_search`` as the cost
   evaluations of its trials up to the accepted one (so that revisions from
   before that kernel replay the same calls);
2. checks out ``--against`` (a git revision, default ``HEAD``) in a
   temporary worktree;
3. replays the recorded calls in fresh processes, this checkout and the
   other alternately (in reversed order every other round), ``--rounds``
   times (default 4): each process builds
   the problem, compiles or loads its kernels, replays once untimed, then
   ``--repeat`` times timed (default 3), and reports the seconds spent in
   the cost and in the linearization (medians over its repeats) and
   digests of the cost totals, of the objective parts the cost evaluations
   also return (only reported), and of the linearizations.

The summary also gives the median over processes of each one's
linearization time over its cost time. This machine's speed moves whole
rounds by more than most changes, and for a change that leaves the cost
kernel as it was, that ratio varies less than the times (docs/method.md,
"Where a linearization's time goes, per family").

Equal digests mean bitwise-equal results. Since the cost became the
line-search kernel's single trial, cost totals and objective parts can
differ from older revisions' in the last bit (the loop's kernel sums them
differently); the linearizations are the same. Run by hand, not in CI:
``python benchmarks/kernels.py SCENE [--against REV] [--rounds N] [--repeat N]``.
Prints one line per process and a summary; nothing is written outside a
temporary folder.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
from pathlib import Path

from _common import child_json

ROOT = Path(__file__).resolve().parents[1]

_RECORD = """
import json, math, sys
import numpy as np
import dtamp
from dtamp._transcription import LINE_SEARCH_FRACTIONS
scene = dtamp.load_scene(sys.argv[1])
problem = dtamp.build_problem(scene)
calls = []
cost, linearize = problem.cost, problem.linearize
def record_cost(x, penalty, near=0.0, bound=math.inf):
    calls.append((0, np.array(x), penalty, near, bound))
    return cost(x, penalty, near, bound)
def record_linearize(x, penalty):
    calls.append((1, np.array(x), penalty, 0.0, math.inf))
    return linearize(x, penalty)
line_search = problem.line_search
def record_line_search(x, step, bounds, penalty, near=0.0, **options):
    # As the cost evaluations of its trials, which any revision can replay
    # (the linearization the solver queues behind it is recorded by
    # record_linearize when the solver reads it).
    result = line_search(x, step, bounds, penalty, near, **options)
    last = result[0] if result[0] >= 0 else len(bounds) - 1
    for k in range(last + 1):
        calls.append((0, np.asarray(x) + LINE_SEARCH_FRACTIONS[k] * np.asarray(step), penalty, near, float(bounds[k])))
    return result
problem.cost, problem.linearize, problem.line_search = record_cost, record_linearize, record_line_search
dtamp.solve(scene, problem=problem)
np.savez(
    sys.argv[2],
    kind=np.array([c[0] for c in calls]),
    x=np.array([c[1] for c in calls]),
    penalty=np.array([c[2] for c in calls], dtype=float),
    near=np.array([c[3] for c in calls], dtype=float),
    bound=np.array([c[4] for c in calls], dtype=float),
)
print(json.dumps({"calls": len(calls)}))
"""

_REPLAY = """
import hashlib, json, statistics, sys, time
import numpy as np
import dtamp
scene = dtamp.load_scene(sys.argv[1])
calls = np.load(sys.argv[2])
problem = dtamp.build_problem(scene)
problem.compile()
def replay():
    spent = [0.0, 0.0]
    # Cost totals, objective parts (only reported), linearizations.
    digests = [hashlib.sha256(), hashlib.sha256(), hashlib.sha256()]
    columns = (calls["kind"], calls["x"], calls["penalty"], calls["near"], calls["bound"])
    for kind, x, penalty, near, bound in zip(*columns):
        penalty = (float(penalty[0]), float(penalty[1]))
        start = time.perf_counter()
        if kind == 0:
            total, objective = problem.cost(x, penalty, float(near), float(bound))
            spent[0] += time.perf_counter() - start
            digests[0].update(repr(total).encode())
            digests[1].update(repr(objective).encode())
        else:
            cost, grad, hess, violations = problem.linearize(x, penalty)
            spent[1] += time.perf_counter() - start
            digests[2].update(repr((cost, sorted(violations.items()))).encode() + grad.tobytes() + hess.tobytes())
    return spent, tuple(d.hexdigest()[:16] for d in digests)
replay()
runs = [replay() for _ in range(int(sys.argv[3]))]
print(json.dumps({
    "cost_s": statistics.median(r[0][0] for r in runs),
    "linearize_s": statistics.median(r[0][1] for r in runs),
    "digests": runs[0][1],
    "digests_agree": len({r[1] for r in runs}) == 1,
}))
"""


def _run(code: str, tree: Path, *args: str) -> dict:
    env = {"PYTHONPATH": str(tree / "src"), "OPENBLAS_NUM_THREADS": "1"}
    return child_json(code, list(args), env, f"a child process in {tree}", cwd=tree)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("scene", help="scene file (path relative to the repository root, or absolute)")
    parser.add_argument("--against", default="HEAD", help="git revision to compare with (default HEAD)")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    scene = str((ROOT / args.scene).resolve())
    with tempfile.TemporaryDirectory(prefix="dtamp-kernels-") as folder:
        calls = str(Path(folder) / "calls.npz")
        other = Path(folder) / "other"
        _run(_RECORD, ROOT, scene, calls)
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(other), args.against], cwd=ROOT, check=True)
        try:
            trees = {"this checkout": ROOT, args.against: other}
            results: dict[str, list[dict]] = {name: [] for name in trees}
            for round_ in range(args.rounds):
                # Each round reverses the order, so neither tree always runs first.
                order = list(trees.items()) if round_ % 2 == 0 else list(trees.items())[::-1]
                for name, tree in order:
                    result = _run(_REPLAY, tree, scene, calls, str(args.repeat))
                    results[name].append(result)
                    print(
                        f"round {round_ + 1} {name:>14s}: cost {result['cost_s']:.3f} s, "
                        f"linearization {result['linearize_s']:.3f} s, digests {' '.join(result['digests'])}",
                        flush=True,
                    )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT, check=False)
    # Equal across processes and trees, and across each process's own repeats.
    repeats_agree = all(r["digests_agree"] for rs in results.values() for r in rs)
    for k, what in enumerate(("cost totals", "objective parts (only reported)", "linearizations")):
        equal = len({r["digests"][k] for rs in results.values() for r in rs}) == 1
        print(f"{what} bitwise equal in every process: {equal and repeats_agree}")
    for name, rs in results.items():
        total = statistics.median(r["cost_s"] + r["linearize_s"] for r in rs)
        # A change to the linearization alone leaves the cost kernel's time a
        # yardstick of the process's speed: the ratio varies less than the times.
        ratio = statistics.median(r["linearize_s"] / r["cost_s"] for r in rs)
        print(
            f"{name:>14s}: cost {statistics.median(r['cost_s'] for r in rs):.3f} s, "
            f"linearization {statistics.median(r['linearize_s'] for r in rs):.3f} s, both {total:.3f} s, "
            f"linearization / cost {ratio:.3f} (medians)"
        )


if __name__ == "__main__":
    main()
