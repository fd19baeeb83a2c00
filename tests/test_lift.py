"""Initial object paths lifted over the obstacles they cross (``solver.lift_over_obstacles``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

import dtamp
from dtamp._lift import lift_amplitude
from dtamp._scene import ObstacleSpec, Pose
from dtamp._transcription import _object_ends, initial_guess
from dtamp.check import check_result
from dtamp.cli import _describe_scene

from .conftest import SCENES, compiled_batch


def _ends(scene, j=0):
    return _object_ends(scene.objects[j])


def _with_box(scene, position, size, support=False):
    """The scene with one box obstacle instead of its own. ``support`` marks the box a table for
    the lift's rule, but adds no resting surface (that is built when a scene file is loaded):
    enough for the initial guess and its collision rows, not for a solve."""
    pose = Pose(np.asarray(position, dtype=float), np.eye(3))
    box = ObstacleSpec("box", np.asarray(size, dtype=float), pose, support)
    return scene.replace(obstacles=(box,))


def _object_obstacle_rows(scene):
    """The object-environment collision rows (distance minus margin) at the initial guess, [instances, rows]."""
    problem = dtamp.build_problem(scene)
    x = initial_guess(problem)
    family = next(f for f in problem.families if f.name == "object_environment_collision")
    return np.asarray(compiled_batch(family.residual)(x[family.indices], family.params)), problem, x


def test_the_lifted_path_clears_the_box_the_straight_path_runs_through():
    scene = dtamp.load_scene(SCENES / "obstacle.yaml")
    straight = scene.replace(solver=dataclasses.replace(scene.solver, lift_over_obstacles=False))
    rows_straight, _, _ = _object_obstacle_rows(straight)
    rows_lifted, problem, x = _object_obstacle_rows(scene)
    # Straight through the 0.25 m box: the block is deep inside it mid-way.
    assert rows_straight[:, 0].min() < -0.05
    # Lifted: every sampled row (box and floor) is clear, the box by about the clearance at the crossing.
    assert rows_lifted.min() >= -1e-9
    amplitude = lift_amplitude(scene, 0, *_ends(scene))
    heights = x[problem.layout.pose[0][:, 2]]
    u = np.linspace(0.0, 1.0, scene.nodes)
    np.testing.assert_allclose(heights, scene.objects[0].start.position[2] + amplitude * np.sin(np.pi * u), atol=1e-12)
    # The box's top is 0.25 m; the block (3 cm half height) crosses it 5 cm above.
    assert 0.30 <= amplitude < 0.5
    # dtamp info says so, and only when it happens.
    assert f"initial path lifted {amplitude:.2f} m over obstacles" in _describe_scene(scene, problem)
    assert "lifted" not in _describe_scene(straight, problem)


def test_no_lift_without_a_crossing_with_collisions_off_or_out_of_reach():
    scene = dtamp.load_scene(SCENES / "obstacle.yaml")
    ends = _ends(scene)
    assert lift_amplitude(scene, 0, *ends) > 0.0
    # Off the path (1 m further out in x): nothing is crossed.
    assert lift_amplitude(_with_box(scene, [1.55, 0.0, 0.125], [0.3, 0.1, 0.25]), 0, *ends) == 0.0
    # Under a shelf (its bottom above the block's top): not crossed either.
    assert lift_amplitude(_with_box(scene, [0.55, 0.0, 0.5], [0.3, 0.1, 0.1]), 0, *ends) == 0.0
    # Collisions off: the solve ignores obstacles, and so does the initialization.
    off = scene.replace(collision=dataclasses.replace(scene.collision, enabled=False))
    assert lift_amplitude(off, 0, *ends) == 0.0
    # A 3 m wall: the lifted path would leave the UR5's reach, so the path stays straight.
    assert lift_amplitude(_with_box(scene, [0.55, 0.0, 1.5], [0.3, 0.1, 3.0]), 0, *ends) == 0.0
    # A box 9.5 cm from the start: the sine would rise 1.24 m, 1.39 m from the UR5's base, beyond
    # its sampled workspace (1.16 m, plus half the block); the sum of its links
    # (RobotModel.reach, 1.48 m) would have allowed it.
    near = _with_box(scene, [0.55, -0.125, 0.125], [0.3, 0.1, 0.25])
    assert scene.robots[0].model.reach() > np.hypot(0.55, 0.03 + 1.24)
    assert lift_amplitude(near, 0, *ends) == 0.0
    # A shelf over the box: the lift would run into it, so the path stays straight.
    shelf = ObstacleSpec("shelf", np.array([0.3, 0.3, 0.02]), Pose(np.array([0.55, 0.0, 0.45]), np.eye(3)))
    boxed = scene.replace(obstacles=(*scene.obstacles, shelf))
    assert lift_amplitude(boxed, 0, *ends) == 0.0
    # Sliding along the table it stands on (start and goal on its top): nothing to lift over.
    obj = scene.objects[0]
    on_table = dataclasses.replace(
        obj,
        start=Pose(obj.start.position + [0.0, 0.1, 0.2], obj.start.rotation),
        goal=Pose(obj.goal.position + [0.0, -0.1, 0.2], obj.goal.rotation),
    )
    table = _with_box(scene, [0.55, 0.0, 0.1], [0.3, 0.6, 0.2], support=True).replace(objects=(on_table,))
    assert lift_amplitude(table, 0, *_ends(table)) == 0.0


def test_a_table_the_goal_stands_on_gets_no_clearance():
    """From the floor onto a table: the path rises over the table's edge and meets its top at the goal."""
    scene = dtamp.load_scene(SCENES / "obstacle.yaml")
    obj = scene.objects[0]
    # A table 0.2 m high under the goal; the block's centre ends 3 cm above its top.
    goal = Pose(obj.goal.position + [0.0, 0.0, 0.2], obj.goal.rotation)
    scene = _with_box(scene, [0.55, 0.3, 0.1], [0.3, 0.3, 0.2], support=True)
    scene = scene.replace(objects=(dataclasses.replace(obj, goal=goal),))
    amplitude = lift_amplitude(scene, 0, *_ends(scene))
    assert 0.0 < amplitude < 0.2
    rows, _, _ = _object_obstacle_rows(scene)
    straight, _, _ = _object_obstacle_rows(
        scene.replace(solver=dataclasses.replace(scene.solver, lift_over_obstacles=False))
    )
    # Straight, the block runs into the table's side; lifted, it meets the top
    # only as it lands, within the violation tolerance (the smooth box-box
    # distance reads the touching faces at the goal as -0.66 mm).
    assert straight[:, 0].min() < -0.01
    assert rows[:, 0].min() > -1e-3


def test_obstacle_scene_lifts_the_block_over_the_box_and_passes_the_check(tmp_path):
    """The shipped example: the straight path through the box stalled (violation_stalled, fallback included)."""
    scene = dtamp.load_scene(SCENES / "obstacle.yaml")
    assert scene.collision.enabled and scene.solver.lift_over_obstacles
    result = dtamp.solve(scene)
    assert result.report.converged, result.report.status
    assert [(e.type, e.robot) for e in result.events] == [("pick", "arm"), ("place", "arm")]
    result.save(tmp_path)
    report = check_result(tmp_path)
    assert report.ok, report.describe()
    # Over the box, not around it: wherever the block is level with the box in y
    # (|y| < 0.05 + 0.03 m), its bottom is above the box's top (0.25 m).
    data = json.loads((tmp_path / "result.json").read_text())
    pose = np.array(data["objects"][0]["pose"])
    level = np.abs(pose[:, 1]) < 0.08
    assert level.any() and np.all(pose[level, 2] - 0.03 > 0.25 - 5e-3)
