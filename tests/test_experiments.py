"""The experiments of section V beyond the chains: outcome asserted from result.json and the plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

import dtamp
from dtamp.check import check_result
from dtamp.cli import main

from .conftest import SCENES


def _load(folder):
    return json.loads((folder / "result.json").read_text())


def _speed(data, obj: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.array(data["t"])
    position = np.array(data["objects"][obj]["pose"])[:, :3]
    return t, np.linalg.norm(np.gradient(position, t, axis=0), axis=1)


def test_weight_rate_limits_slow_the_handover(solved):
    """V-E: |dw/dt| <= 1/2 per second and the block still whenever its weights sum to less than one."""
    result, folder = solved("slow_handover")
    assert result.converged
    data = _load(folder)
    h = data["horizon"] / (data["nodes"] - 1)
    segment_weights = np.array([data["segment_weights"][k] for k in ("ur5_1/block", "ur5_2/block")])
    rates = np.diff(segment_weights, axis=1) / h
    assert rates.max() <= 0.5 + 2e-3 and rates.min() >= -0.5 - 2e-3
    # Without the limit the weights jump 0 -> 1 in one segment; here every switch takes two.
    assert np.abs(np.diff(segment_weights, axis=1)).max() < 0.6
    total = segment_weights.sum(axis=0)
    partial = np.flatnonzero(total < 0.99)
    assert partial.size >= 1
    t, speed = _speed(data, 0)
    position = np.array(data["objects"][0]["pose"])[:, :3]
    for k in partial:
        inside = (t >= k * h) & (t <= (k + 1) * h)
        moved = np.linalg.norm(position[inside] - position[inside][0], axis=1).max()
        assert moved < 5e-3, (k, moved)
    kinds = [(e.type, e.robot or e.source) for e in result.events]
    assert kinds[0] == ("pick", "ur5_1") and ("handover", "ur5_1") in kinds and kinds[-1] == ("place", "ur5_2")
    report = check_result(folder)
    assert report.ok, report.describe()


def test_warm_start_continues_with_object_accelerations(solved, tmp_path, capsys):
    """Fig. 4: solve, then continue from result.json with f_a(p_j) added: block_2's window grows."""
    first, folder = solved("two_blocks")
    assert first.converged
    assert check_result(folder).ok
    # One robot, two blocks: it never holds both at once.
    weights = np.array([_load(folder)["weights"][f"ur5/block_{k}"] for k in (1, 2)])
    assert (weights.min(axis=0) < 0.05).all()
    out = tmp_path / "fa"
    code = main(
        [
            "solve",
            str(SCENES / "paper" / "two_blocks.yaml"),
            "--warm-start",
            str(folder),
            "--set",
            "objective.object_acceleration=1.0",
            "--out",
            str(out),
            "-q",
        ]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    assert "warm start from" in err and "robot ur5" in err and "object block_2" in err
    second = _load(out)
    assert second["converged"] and check_result(out).ok
    # Continuing from a converged solution takes far fewer iterations than the first solve.
    assert second["solver"]["iterations"] < first.report.iterations
    # The schedule follows the objective: block_2, the block that moved fastest, is
    # picked a segment earlier and carried over three segments instead of two.
    before, after = _windows(_load(folder)["events"]), _windows(second["events"])
    assert after["block_1"] == before["block_1"]
    assert after["block_2"][0] < before["block_2"][0] and after["block_2"][1] == before["block_2"][1]
    # The new term does its work: both blocks accelerate less than in the first solution.
    for k in (0, 1):
        before_k = _acceleration_integral(_load(folder), k)
        after_k = _acceleration_integral(second, k)
        assert after_k < 0.95 * before_k, (k, before_k, after_k)


def _windows(events: list[dict]) -> dict[str, tuple[float, float]]:
    """Per object, the times of its pick and of its place, from events in their result.json form."""
    picks = {e["object"]: e["t"] for e in events if e["type"] == "pick"}
    places = {e["object"]: e["t"] for e in events if e["type"] == "place"}
    return {name: (picks[name], places[name]) for name in picks}


def _result_windows(result: dtamp.Result) -> dict[str, tuple[float, float]]:
    return _windows([e.to_dict() for e in result.events])


def test_object_accelerations_in_the_objective_change_the_schedule(solved):
    """Fig. 4: continued from the first solution or solved from the scene's initialization, the plan with
    f_a(p_j) gives block_2 the longer window; both reach the same plan, the continuation in fewer iterations.

    Only in some geometries does the continuation leave the first schedule
    (docs/experiments.md, ``benchmarks/robustness.py fig4``); this scene is one.
    """
    first, _ = solved("two_blocks")
    scene = dtamp.load_scene(SCENES / "paper" / "two_blocks.yaml", overrides=["objective.object_acceleration=1.0"])
    from_start = dtamp.solve(scene)
    continued = dtamp.solve(scene, initial=first.x, problem=from_start.problem)
    assert from_start.converged and continued.converged
    before = _result_windows(first)
    assert set(before) == {"block_1", "block_2"}
    assert _result_windows(continued) == _result_windows(from_start) != before
    after = _result_windows(continued)
    assert after["block_2"][1] - after["block_2"][0] > before["block_2"][1] - before["block_2"][0]
    np.testing.assert_allclose(continued.report.objective, from_start.report.objective, rtol=0.01)
    assert continued.report.iterations < from_start.report.iterations


def _acceleration_integral(data, obj: int) -> float:
    t = np.array(data["t"])
    position = np.array(data["objects"][obj]["pose"])[:, :3]
    acceleration = np.gradient(np.gradient(position, t, axis=0), t, axis=0)
    return float(np.trapezoid((acceleration**2).sum(axis=1), t))


def test_warm_start_resamples_to_other_node_counts(solved):
    """A result with N = 10 seeds a scene with N = 19: the splines are resampled exactly."""
    from dtamp._warmstart import load_warm_start

    result, folder = solved("two_blocks")
    finer = dtamp.load_scene(SCENES / "paper" / "two_blocks.yaml", overrides=["nodes=19"])
    problem = dtamp.build_problem(finer)
    x, taken = load_warm_start(problem, folder)
    assert taken == ["robot ur5", "object block_1", "object block_2"]
    times = np.linspace(0.0, finer.horizon, 37)
    seeded = dtamp.Result(finer, problem, x, result.report)
    for robot in range(len(finer.robots)):
        np.testing.assert_allclose(
            seeded.joint_trajectory(robot, times[::2])[0], result.joint_trajectory(robot, times[::2])[0], atol=1e-9
        )
    coarse_w = result.weights_at(times[1::2])
    np.testing.assert_allclose(seeded.weights_at(times[1::2]), coarse_w, atol=1e-12)


@pytest.mark.parametrize(
    "setup,field,reason",
    [
        (lambda d: None, "result.json", "no such file"),
        (lambda d: (d / "result.json").write_text("{not json"), "result.json", "not a readable JSON file"),
        (lambda d: (d / "result.json").write_text('{"schema": "other"}'), "schema", "not a dtamp result file"),
    ],
)
def test_bad_warm_start_is_a_clear_error(setup, field, reason, tmp_path, capsys):
    folder = tmp_path / "seed"
    folder.mkdir()
    setup(folder)
    out = tmp_path / "out"
    code = main(["solve", str(SCENES / "paper" / "chain_1.yaml"), "--warm-start", str(folder), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert field in err and reason in err and "Traceback" not in err
    assert not (out / "result.json").exists()


def test_warm_start_rejects_a_robot_with_other_joints(solved, tmp_path, capsys):
    _, folder = solved("two_blocks")
    data = _load(folder)
    data["robots"][0]["node_q"] = [row[:5] for row in data["robots"][0]["node_q"]]
    seed = tmp_path / "seed"
    seed.mkdir()
    (seed / "result.json").write_text(json.dumps(data))
    code = main(["solve", str(SCENES / "paper" / "two_blocks.yaml"), "--warm-start", str(seed), "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "robots[0].node_q" in err and "has 5 joints there, 6 in the scene" in err


def test_grasp_orientations_turn_the_block_over(solved):
    """V-D: the face that is up at the start is down at the end; gamma is in result.json and sums to one."""
    result, folder = solved("reorient")
    assert result.converged
    data = _load(folder)
    from dtamp.resultfile import pose_to_matrix

    pose = data["objects"][0]["pose"]
    start, end = pose_to_matrix(pose[0])[:3, :3], pose_to_matrix(pose[-1])[:3, :3]
    up_face = int(np.argmax(np.abs(start.T @ np.array([0.0, 0.0, 1.0]))))
    sign = np.sign((start.T @ np.array([0.0, 0.0, 1.0]))[up_face])
    assert (end @ (sign * np.eye(3)[up_face]))[2] < -0.99  # the same face now points down
    gammas = data["grasp_orientation_weights"]
    assert set(gammas) == {"ur5_1/block", "ur5_2/block"}
    for key, per_orientation in gammas.items():
        assert len(per_orientation) == 4
        total = np.sum([np.asarray(v) for v in per_orientation.values()], axis=0)
        np.testing.assert_allclose(total, 1.0, atol=2e-3, err_msg=key)
        assert len(data["grasps"][key]["orientations"]) == 4
    # Both robots carry the block (a half turn needs a regrasp or a handover).
    carriers = {e.robot or e.target for e in result.events if e.type in ("pick", "handover")}
    assert carriers == {"ur5_1", "ur5_2"}
    report = check_result(folder)
    assert report.ok, report.describe()


def test_result_reader_accepts_box_collision_primitives(solved, tmp_path):
    """Mobile platforms and drawer trays are boxes in the collision model; the viewer's reader keeps them."""
    from dtamp.resultfile import load_plan

    _, folder = solved("two_blocks")
    data = _load(folder)
    box = {"link": "base_link", "box": {"size": [0.5, 0.4, 0.3], "pose": [0, 0, 0.15, 1, 0, 0, 0]}}
    data["robots"][0]["collision"].append(box)
    seed = tmp_path / "boxes"
    seed.mkdir()
    (seed / "result.json").write_text(json.dumps(data))
    (seed / "robots").symlink_to(folder / "robots")
    plan = load_plan(seed)
    (boxes,) = [r.collision_boxes for r in plan.robots]
    assert len(boxes) == 1 and boxes[0].size.tolist() == [0.5, 0.4, 0.3]
    assert len(plan.robots[0].collision) == len(data["robots"][0]["collision"]) - 1


def test_drawer_is_opened_before_the_block_is_taken_out(solved):
    """V-C: the robot opens the drawer, then takes the block out and puts it on the table."""
    result, folder = solved("drawer")
    assert result.converged
    data = _load(folder)
    from dtamp.resultfile import pose_to_matrix

    kinds = [(e.type, e.object, e.robot, e.source) for e in result.events]
    assert kinds[0] == ("open", "drawer", "ur5", None)
    assert kinds[1:] == [("pick", "block", "ur5", "drawer"), ("place", "block", "ur5", None)]
    opened, pick = result.events[0], result.events[1]
    assert opened.until is not None and opened.until <= pick.t
    t = np.array(data["t"])
    drawer = next(r for r in data["robots"] if r["name"] == "drawer")
    travel = np.array(drawer["q"])[:, 0]
    # Open far enough for the block to clear the cabinet's top before it is lifted.
    assert travel[np.searchsorted(t, pick.t)] >= 0.2
    # Until the pick the block rides in the tray: fixed in the drawer's frame.
    before = t <= pick.t - 1e-9
    tray = [pose_to_matrix(p) for p in np.array(drawer["ee_pose"])[before]]
    block = [pose_to_matrix(p) for p in np.array(data["objects"][0]["pose"])[before]]
    in_tray = np.array([np.linalg.inv(a) @ b for a, b in zip(tray, block, strict=True)])
    assert np.abs(in_tray[:, :3, 3] - in_tray[0, :3, 3]).max() < 5e-3
    # ... and it moves with the drawer (it is carried out, not left behind).
    moved = np.linalg.norm(np.array(data["objects"][0]["pose"])[:, :3] - data["objects"][0]["start"][:3], axis=1)
    assert moved[before].max() >= 0.2
    # At the end: out of the drawer, resting on the table at its goal.
    end = np.array(data["objects"][0]["pose"][-1][:3])
    np.testing.assert_allclose(end, data["objects"][0]["goal"][:3], atol=1e-2)
    assert np.array(data["weights"]["drawer/block"])[-1] < 0.05
    report = check_result(folder)
    assert report.ok, report.describe()


def test_actuated_check_fails_for_a_drawer_moving_on_its_own(solved, tmp_path):
    """The drawer check can fail: the same plan with the hand's handle weight removed."""
    import shutil

    _, folder = solved("drawer")
    data = _load(folder)
    copy = tmp_path / "unheld"
    shutil.copytree(folder, copy)
    data["handle_weights"] = {key: [0.0] * len(values) for key, values in data["handle_weights"].items()}
    (copy / "result.json").write_text(json.dumps(data))
    report = check_result(copy)
    assert not report.ok
    failing = {(f.check, f.subject) for f in report.failures}
    assert ("actuated", "drawer") in failing
    # A weight claiming the hand holds the handle the whole time fails too: the hand leaves it.
    data["handle_weights"] = {key: [1.0] * len(values) for key, values in data["handle_weights"].items()}
    (copy / "result.json").write_text(json.dumps(data))
    failing = {(f.check, f.subject) for f in check_result(copy).failures}
    assert ("actuated", "ur5/drawer") in failing


def test_plan_file_gives_the_grasp_orientation_in_use(solved):
    """The viewer draws a held V-D block from PlanFile.object_in_ee: it must follow gamma."""
    from dtamp.resultfile import load_plan, pose_to_matrix

    _, folder = solved("reorient")
    plan = load_plan(folder)
    used = set()
    for robot in plan.robots:
        for k, time in enumerate(plan.t):
            obj = plan.objects[0]
            if plan.holder(obj.name, float(time)) != robot.name:
                continue
            in_ee = plan.object_in_ee(robot.name, obj.name, float(time))
            assert in_ee is not None
            if not np.allclose(in_ee, plan.grasps[f"{robot.name}/{obj.name}"]["object_in_ee"]):
                used.add(robot.name)
            drawn = pose_to_matrix(robot.ee_pose[k]) @ pose_to_matrix(in_ee)
            actual = pose_to_matrix(obj.pose[k])
            assert np.linalg.norm(drawn[:3, 3] - actual[:3, 3]) < 5e-3
            assert np.abs(drawn[:3, :3] - actual[:3, :3]).max() < 2e-2
    # Some held samples use an orientation other than the first (k = 0), so
    # drawing with the pair's single object_in_ee would be wrong there.
    assert used


def _first_pick_and_handovers(result):
    picks = [e for e in result.events if e.type == "pick"]
    handovers = [e for e in result.events if e.type == "handover"]
    return picks[0], handovers


@pytest.mark.parametrize(
    "scene_name, first_picker, handover",
    [("wall", "ur5", ("ur5", "kinova")), ("no_wall", "kinova", None)],
)
def test_the_wall_decides_who_carries_the_block(solved, scene_name, first_picker, handover):
    """V-A: with the wall the UR5 picks and hands over to the Kinova; without it the Kinova works alone."""
    result, folder = solved(scene_name)
    assert result.converged
    pick, handovers = _first_pick_and_handovers(result)
    assert pick.robot == first_picker
    if handover is None:
        assert not handovers
        assert {e.robot for e in result.events} == {"kinova"}
    else:
        assert [(e.source, e.target) for e in handovers] == [handover]
    last = result.events[-1]
    assert last.type == "place" and last.robot == "kinova"
    data = _load(folder)
    obj = data["objects"][0]
    np.testing.assert_allclose(obj["pose"][-1][:3], obj["goal"][:3], atol=1e-2)
    report = check_result(folder)
    assert report.ok, report.describe()
    assert report.worst["collision"] <= 5e-3


def test_three_blocks_four_arms(solved):
    """V-B: every block at its goal, handed from a near arm to a far arm, no robot holding two at once."""
    result, folder = solved("three_blocks")
    assert result.converged, result.report.status
    data = _load(folder)
    for obj in data["objects"]:
        final = np.array(obj["pose"][-1])
        assert np.linalg.norm(final[:3] - np.array(obj["goal"][:3])) < 2e-3, obj["name"]
    robots = [r["name"] for r in data["robots"]]
    for robot in robots:
        held = np.array([data["weights"][f"{robot}/{obj['name']}"] for obj in data["objects"]])
        assert held.sum(axis=0).max() <= 1.0 + 2e-3, robot
        assert ((held >= 0.5).sum(axis=0) <= 1).all(), robot
    # The start area is reached only by ur5_1 / ur5_2 and the goal area only by ur5_3 / ur5_4.
    for name in ("block_1", "block_2", "block_3"):
        events = [e for e in result.events if e.object == name]
        assert events[0].type == "pick" and events[0].robot in ("ur5_1", "ur5_2"), events
        assert events[-1].type == "place" and events[-1].robot in ("ur5_3", "ur5_4"), events
        assert any(e.type == "handover" for e in events), events
    report = check_result(folder)
    assert report.ok, report.describe()
