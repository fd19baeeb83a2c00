"""Honest failures: unsolvable scenes, interrupts, time limits."""

import dataclasses
import json
import os
import signal
import subprocess
import sys

import pytest
import yaml

from dtamp import _config

from .conftest import SCENES


def _unreachable_scene(tmp_path):
    doc = yaml.safe_load((SCENES / "paper" / "chain_1.yaml").read_text())
    doc["objects"][0]["goal"]["position"] = [3.0, 0.45, 0.03]  # 3 m from the only arm
    doc.setdefault("solver", {})["max_iterations"] = 60
    doc["collision"] = {"enabled": False}  # not what is tested; saves compiling and solving time
    path = tmp_path / "unreachable.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path, doc


def _dtamp(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "dtamp.cli", *args], capture_output=True, text=True, **kwargs)


def test_unreachable_goal_is_rejected_by_validation(tmp_path):
    path, _ = _unreachable_scene(tmp_path)
    proc = _dtamp("solve", str(path), timeout=300)
    assert proc.returncode == 2
    assert "objects[0].goal.position" in proc.stderr and "no robot can reach object 'block'" in proc.stderr
    assert "ur5_1" in proc.stderr and "Traceback" not in proc.stderr


def test_unsolvable_scene_fails_honestly(tmp_path):
    path, doc = _unreachable_scene(tmp_path)
    doc["solver"]["check_reachability"] = False
    path.write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    proc = _dtamp("solve", str(path), "--out", str(out), timeout=600)
    assert proc.returncode == 1, proc.stderr
    assert "NO VALID PLAN" in proc.stderr
    # The status's hint follows the violations (this solve ends on its 60 iterations).
    assert "solver.max_iterations was reached" in proc.stderr.split("NO VALID PLAN")[1]
    assert "plan:" not in proc.stdout
    data = json.loads((out / "result.json").read_text())
    assert data["converged"] is False and data["valid"] is False
    assert data["violations"], "a failed solve lists its violations"
    amounts = [v["amount"] for v in data["violations"]]
    assert amounts == sorted(amounts, reverse=True)
    assert max(amounts) > data["solver"]["tolerance"]
    assert any("block" in v["subject"] for v in data["violations"])


def test_failure_hints_suggest_the_step_model_for_collisions():
    from dtamp._scene import SolverSettings
    from dtamp.cli import failure_hints

    default = dataclasses.replace(SolverSettings(), fallback_step_model="none")
    stalled = failure_hints("violation_stalled", [("robot_collision", 0.02), ("position", 0.01)], default)
    assert len(stalled) == 2 and "solver.step_model: collision_cubic" in stalled[1]
    # Not when the fallback already ran that step model (the default setting).
    assert len(failure_hints("violation_stalled", [("robot_collision", 0.02)], SolverSettings())) == 1
    # But after a status that does not fall back (max_iterations), the hint stays.
    assert len(failure_hints("max_iterations", [("robot_collision", 0.02)], SolverSettings())) == 2
    # Not when another family is the worst, when it is already on, or when the solve converged.
    assert len(failure_hints("violation_stalled", [("position", 0.02), ("robot_collision", 0.01)], default)) == 1
    on = dataclasses.replace(default, step_model="collision_cubic")
    assert len(failure_hints("constraints_not_satisfied", [("robot_collision", 0.02)], on)) == 1
    assert failure_hints("converged", [("robot_collision", 0.0)], default) == []


def test_stall_rule():
    from dtamp._solver import _stalled

    tolerance = 1e-3
    # Four growths that did not halve a violation far above tolerance: stalled.
    assert _stalled([0.2, 0.2, 0.19, 0.19], 0.15, 4, tolerance)
    # Halved over the last four growths, too few growths yet, near tolerance, or off: not stalled.
    assert not _stalled([0.2, 0.2, 0.19, 0.19], 0.09, 4, tolerance)
    assert not _stalled([0.2, 0.2, 0.19], 0.19, 4, tolerance)
    assert not _stalled([1.4e-3, 1.4e-3, 1.3e-3, 1.3e-3], 1.2e-3, 4, tolerance)
    assert not _stalled([0.2, 0.2, 0.19, 0.19], 0.19, 0, tolerance)


def test_stalled_solve_ends_before_the_penalty_limit(tmp_path):
    """An unreachable goal: the stall stop ends the solve sooner, with its own status."""
    import dataclasses

    import dtamp

    path, doc = _unreachable_scene(tmp_path)
    doc["solver"].update(check_reachability=False, max_iterations=300)
    path.write_text(yaml.safe_dump(doc))
    scene = dtamp.load_scene(path)
    problem = dtamp.build_problem(scene)
    stalled = dtamp.solve(scene, problem=problem).report
    off = scene.replace(penalty=dataclasses.replace(scene.penalty, stall_growths=0))
    limit = dtamp.solve(off, problem=problem).report
    assert stalled.status == "violation_stalled" and not stalled.converged
    # Without collisions the fallback step model has nothing to model: one run.
    assert len(stalled.attempts) == 1
    assert limit.status == "constraints_not_satisfied" and limit.penalty[0] > stalled.penalty[0]
    assert stalled.iterations < limit.iterations
    # The stop gave up only what the remaining growths could not buy.
    assert limit.largest_violation > 0.5 * stalled.largest_violation > 5 * scene.solver.violation_tolerance


EARLIER = '{"earlier": true}\n'


#: The failure tests are about the solver's and the CLI's behaviour, not collisions.
NO_COLLISIONS = ("--set", "collision.enabled=false")


def _interrupt_solve(tmp_path, scene: str, wait_for: str, *options: str, **env_extra):
    """Start `dtamp solve SCENE --force` over an earlier result, send SIGINT once stderr shows
    ``wait_for``; returns the output folder, the exit code and the rest of stderr."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text(EARLIER)
    env = dict(os.environ, PYTHONUNBUFFERED="1", **env_extra)
    command = [sys.executable, "-m", "dtamp.cli", "solve", str(SCENES / "paper" / scene), "--out", str(out), "--force"]
    command += options
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stderr is not None
    for line in proc.stderr:
        if wait_for in line:
            break
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    return out, proc.returncode, rest


def test_sigint_keeps_earlier_result_and_writes_interrupted_iterate(tmp_path):
    out, code, rest = _interrupt_solve(tmp_path, "chain_5.yaml", "iter", *NO_COLLISIONS)  # once it is iterating
    assert code == 130, rest
    assert (out / "result.json").read_text() == EARLIER  # untouched
    data = json.loads((out / "interrupted" / "result.json").read_text())
    assert data["converged"] is False and data["solver"]["status"] == "interrupted"
    assert data["solver"]["iterations"] >= 1


def test_time_limit_ends_the_solve_with_the_best_iterate(tmp_path):
    out = tmp_path / "out"
    proc = _dtamp(
        "solve",
        str(SCENES / "paper" / "chain_3.yaml"),
        "--out",
        str(out),
        "--time-limit",
        "0.05",
        *NO_COLLISIONS,
        timeout=600,
    )
    assert proc.returncode == 1
    data = json.loads((out / "result.json").read_text())
    assert data["solver"]["status"] == "time_limit" and data["converged"] is False


_TRAP_SCRIPT = """
import sys
import jax.numpy as jnp
import numpy as np
import dtamp

scene = dtamp.load_scene(sys.argv[1], overrides=["collision.enabled=false"])
scene = scene.replace(solver=scene.solver.__class__(max_iterations=15, warmup_iterations=0))

def trap(ctx):
    index = ctx.layout.weight[0, 0, 4]
    return [
        dtamp.ResidualFamily(
            name="trap",
            kind="objective",
            residual=lambda local, p: jnp.concatenate([10.0 * (local - 2.0), jnp.log(1.5 - local)]),
            indices=np.array([[index]]),
            params={"unused": np.zeros(1)},
        )
    ]

seen = []
result = dtamp.solve(scene, extra_terms=[trap], progress=lambda it: seen.append(it.cost))
print("finite", bool(np.all(np.isfinite(result.x)) and np.all(np.isfinite(seen)) and seen))
print("weight", float(result.x[result.problem.layout.weight[0, 0, 4]]))
"""


def test_non_finite_trial_steps_never_reach_the_iterate():
    """A term that is NaN beyond w = 1.5 while pulling w towards 2: steps into it are rejected.

    Run in a fresh process: in the long test process, XLA's serialization of
    this kernel for the persistent cache crashed (a user term is compiled
    without dtamp's exported-kernel cache); alone it does not.
    """
    proc = subprocess.run(
        [sys.executable, "-c", _TRAP_SCRIPT, str(SCENES / "paper" / "chain_1.yaml")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = dict(line.split(" ", 1) for line in proc.stdout.splitlines() if " " in line)
    assert lines["finite"] == "True"
    assert float(lines["weight"]) < 1.5


def test_two_processes_write_the_same_result(tmp_path):
    """Determinism: same scene and settings, two processes, same result.json apart from timings."""
    outputs = []
    for name in ("a", "b"):
        out = tmp_path / name
        proc = _dtamp(
            "solve", str(SCENES / "paper" / "chain_1.yaml"), "--out", str(out), "-q", *NO_COLLISIONS, timeout=600
        )
        assert proc.returncode == 0, proc.stderr
        data = json.loads((out / "result.json").read_text())
        for key in ("compile_s", "solve_s"):
            data["solver"].pop(key)
        for attempt in data["solver"]["attempts"]:
            attempt.pop("solve_s")
        outputs.append(data)
    assert outputs[0] == outputs[1]


@pytest.mark.parametrize("during", ["xla", "numba"])
def test_sigint_while_compiling_exits_promptly_with_the_initial_iterate(tmp_path, during):
    """Ctrl-C during a cold JIT compilation (XLA's, or Numba's of the native kernels on a machine's
    first run, before the problem exists): the initial iterate is written, nothing earlier is lost."""
    env = {"DTAMP_CACHE_DIR": str(tmp_path / "cold-cache")}
    if during == "numba":
        if not _config.native_kernels():
            pytest.skip("no native kernels here (another backend)")
        env.update(NUMBA_CACHE_DIR=str(tmp_path / "cold-numba"), DTAMP_NATIVE="on")
    wait_for = "compiling the native kernels" if during == "numba" else "compiling (cached"
    out, code, rest = _interrupt_solve(tmp_path, "chain_3.yaml", wait_for, **env)
    assert code == 130, rest
    assert "interrupted before the first iteration" in rest
    assert (out / "result.json").read_text() == EARLIER
    data = json.loads((out / "interrupted" / "result.json").read_text())
    assert data["solver"]["status"] == "interrupted" and data["solver"]["iterations"] == 0
    assert data["converged"] is False and len(data["robots"]) == 3
