"""End-to-end solves of the chain scenes, checked from result.json alone."""

import json

import numpy as np
import pytest
import yourdfpy
from scipy.spatial.transform import Rotation

from dtamp import _config
from dtamp.check import check_document, check_result
from dtamp.cli import sample_check_warnings


def _matrix(pose7):
    out = np.eye(4)
    w, x, y, z = pose7[3:]
    out[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    out[:3, 3] = pose7[:3]
    return out


@pytest.mark.parametrize("arms", [2, 3])
def test_chain_plan_has_neighbour_handovers(solved, arms):
    result, folder = solved(f"chain_{arms}")
    assert result.converged, result.summary()
    assert result.report.largest_violation <= 1e-3
    data = json.loads((folder / "result.json").read_text())
    assert data["schema"] == "dtamp.result/1" and data["converged"] is True
    # The kernels that produced it: the native ones by default on the CPU.
    assert data["solver"]["kernels"] == result.problem.kernels == ("native" if _config.native_kernels() else "jax")
    events = data["events"]
    handovers = [e for e in events if e["type"] == "handover"]
    assert len(handovers) == arms - 1
    # Each handover passes the block to the next arm on the line, in time order.
    for k, event in enumerate(handovers):
        assert (event["from"], event["to"]) == (f"ur5_{k + 1}", f"ur5_{k + 2}")
    assert [e["type"] for e in events][0] == "pick" and events[0]["robot"] == "ur5_1"
    assert events[-1]["type"] == "place" and events[-1]["robot"] == f"ur5_{arms}"
    times = [e["t"] for e in events]
    assert times == sorted(times)
    # The block ends at its goal.
    block = data["objects"][0]
    np.testing.assert_allclose(block["pose"][-1][:3], block["goal"][:3], atol=2e-3)


@pytest.mark.parametrize("arms", [2, 3])
def test_plan_physics_from_result_json_alone(solved, arms):
    _, folder = solved(f"chain_{arms}")
    data = json.loads((folder / "result.json").read_text())
    times = np.asarray(data["t"])
    segments = data["nodes"] - 1
    assert times[0] == 0.0 and times[-1] == data["horizon"]
    assert len(times) >= 20 * segments + 1
    ee = {}
    for robot in data["robots"]:
        urdf = yourdfpy.URDF.load(str(folder / robot["urdf"]), load_meshes=False, load_collision_meshes=False)
        mats = []
        for q, pose in zip(robot["q"], robot["ee_pose"], strict=True):
            urdf.update_cfg(dict(zip(robot["joint_names"], q, strict=True)))
            fk = urdf.get_transform(robot["ee_link"], "world")
            np.testing.assert_allclose(fk, _matrix(pose), atol=1e-6)
            mats.append(fk)
        ee[robot["name"]] = np.array(mats)
    block = data["objects"][0]
    poses = np.array([_matrix(p) for p in block["pose"]])
    speed = np.linalg.norm(np.gradient(poses[:, :3, 3], times, axis=0), axis=1)
    moving = speed > 1e-3
    assert moving.sum() > 20  # the block does travel
    total = np.zeros(len(times))
    for robot in data["robots"]:
        key = f"{robot['name']}/{block['name']}"
        weights = np.asarray(data["weights"][key])
        total += weights
        object_in_ee = _matrix(data["grasps"][key]["object_in_ee"])
        for k in np.flatnonzero(moving & (weights >= 0.5)):
            carried = ee[robot["name"]][k] @ object_in_ee
            assert np.linalg.norm(carried[:3, 3] - poses[k, :3, 3]) < 5e-3
            # Orientation: points 0.1 m out along each axis within 5 mm.
            assert np.abs(carried[:3, :3] - poses[k, :3, :3]).max() * 0.1 < 5e-3
    free = total < 0.5
    assert free.any()
    for k in np.flatnonzero(free):
        down_local = poses[k, :3, :3].T @ np.array([0, 0, -1.0])
        axis = int(np.argmax(np.abs(down_local)))
        assert abs(abs(down_local[axis]) - 1.0) < 1e-3  # a face down
        bottom = poses[k, 2, 3] - 0.5 * block["size"][axis]
        assert abs(bottom - 0.0) < 5e-3  # on the floor
    # The packaged independent checker agrees.
    assert check_result(folder).ok


def test_moving_object_weights_sum_to_one(solved):
    """IV-E: wherever the block moves, its weights sum to one (the 1-D manifold)."""
    result, _ = solved("chain_3")
    times = result.sample_times()
    poses = result.object_trajectory(0, times)
    speed = np.linalg.norm(np.gradient(poses[:, :3], times, axis=0), axis=1)
    total = result.weights_at(times)[:, 0, :].sum(axis=0)
    moving = speed > 0.02
    assert moving.any()
    np.testing.assert_allclose(total[moving], 1.0, atol=2e-2)


def test_checker_detects_a_broken_plan(solved, tmp_path):
    """The independent check can fail: move the block off the gripper mid-plan."""
    _, folder = solved("chain_2")
    data = json.loads((folder / "result.json").read_text())
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "robots").symlink_to(folder / "robots")
    mid = len(data["t"]) // 2
    data["objects"][0]["pose"][mid][2] += 0.05
    (broken / "result.json").write_text(json.dumps(data))
    report = check_result(broken)
    assert not report.ok
    assert {f.check for f in report.failures} & {"attached", "resting"}
    # And a joint pushed outside its limits.
    data["robots"][0]["q"][mid][2] = 4.0
    (broken / "result.json").write_text(json.dumps(data))
    assert "limits" in {f.check for f in check_result(broken).failures}


def test_quick_check_after_a_solve_finds_what_the_file_check_finds(solved, tmp_path):
    """The check of a document without URDFs (run by `dtamp solve` on every converged plan)
    reports the file check's failures but fk, and the solve's warning names them."""
    _, folder = solved("chain_2")
    data = json.loads((folder / "result.json").read_text())
    assert check_document(data, collisions=False, kinematics=False).ok
    assert sample_check_warnings(data, folder) == []
    with pytest.raises(ValueError, match="URDFs"):
        check_document(data)
    mid = len(data["t"]) // 2
    data["objects"][0]["pose"][mid][2] += 0.05
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "robots").symlink_to(folder / "robots")
    (broken / "result.json").write_text(json.dumps(data))
    full = check_result(broken, collisions=False).failures
    quick = check_document(data, collisions=False, kinematics=False).failures
    assert quick and {f.check for f in quick} <= {"attached", "resting"}
    assert [(f.check, f.subject, f.t) for f in quick] == [(f.check, f.subject, f.t) for f in full]
    # The written ee_pose is the URDF's forward kinematics to 1e-6 (the fk check).
    np.testing.assert_allclose([f.amount for f in quick], [f.amount for f in full], atol=1e-5)
    warning = sample_check_warnings(data, broken)
    assert warning[0].startswith("WARNING") and str(broken) in warning[-1]
    assert [line.split()[0] for line in warning[1:-1]] == list(dict.fromkeys(f.check for f in quick))
    # A joint outside its limits (ee_pose left as written: the quick check trusts it).
    data["robots"][0]["q"][mid][2] = 4.0
    assert "limits" in {f.check for f in check_document(data, collisions=False, kinematics=False).failures}
    assert any(line.split()[0] == "limits" for line in sample_check_warnings(data, None)[1:-1])


def test_same_scene_same_solution():
    """Solving twice gives bit-identical iterates (no timing-dependent choices)."""
    import dtamp

    from .conftest import SCENES

    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml")
    problem = dtamp.build_problem(scene)
    first = dtamp.solve(scene, problem=problem)
    second = dtamp.solve(scene, problem=problem)
    assert first.converged
    np.testing.assert_array_equal(first.x, second.x)
    assert [e.to_dict() for e in first.events] == [e.to_dict() for e in second.events]
