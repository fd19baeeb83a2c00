"""Malformed scenes: the error names the file, the field and the reason; exit code 2."""

import copy

import pytest
import yaml

import dtamp
from dtamp.cli import main

from .conftest import SCENES

BASE = yaml.safe_load((SCENES / "paper" / "chain_2.yaml").read_text())


def _with(change):
    doc = copy.deepcopy(BASE)
    change(doc)
    return doc


def _set(path, value):
    def change(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return change


def _delete(path):
    def change(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return change


CASES = [
    ("unknown key", _set(["objects", 0, "sise"], [1, 1, 1]), "objects[0].sise", "did you mean 'size'"),
    ("missing field", _delete(["objects", 0, "goal"]), "objects[0].goal", "missing required field"),
    ("wrong type", _set(["horizon"], "long"), "horizon", "expected a number"),
    ("non-finite", _set(["objects", 0, "size", 1], float("nan")), "objects[0].size[1]", "finite"),
    ("size <= 0", _set(["objects", 0, "size", 2], 0.0), "objects[0].size[2]", "must be > 0"),
    (
        "bad quaternion",
        _set(["objects", 0, "goal"], {"position": [1, 0.45, 0.1], "quaternion": [1, 1, 0, 0]}),
        "objects[0].goal.quaternion",
        "unit quaternion",
    ),
    ("duplicate name", _set(["robots", 1, "name"], "ur5_1"), "robots[1].name", "duplicate name"),
    ("unknown model", _set(["robots", 0, "model"], "ur55"), "robots[0].model", "did you mean 'ur5'"),
    (
        "missing urdf",
        lambda d: d["robots"][0].update({"urdf": "nope.urdf", "flange_link": "x"}) or d["robots"][0].pop("model"),
        "robots[0].urdf",
        "not found",
    ),
    (
        "rest outside limits",
        _set(["robots", 0, "rest"], [0, 0, 4.0, 0, 0, 0]),
        "robots[0].rest[2]",
        "outside the limits",
    ),
    ("rest wrong length", _set(["robots", 0, "rest"], [0, 0]), "robots[0].rest", "expected 6 numbers"),
    ("N < 2", _set(["nodes"], 1), "nodes", "must be >= 2"),
    ("T <= 0", _set(["horizon"], 0), "horizon", "must be > 0"),
    (
        "below floor",
        _set(["objects", 0, "start", "position"], [-0.45, 0.45, -0.2]),
        "objects[0].start.position",
        "does not rest on the surface",
    ),
    ("not face down", _set(["objects", 0, "start", "rpy"], [0.3, 0, 0]), "objects[0].start.rpy", "face down"),
    ("empty robots", _set(["robots"], []), "robots", "non-empty list"),
    (
        "unreachable goal",
        _set(["objects", 0, "goal", "position"], [5.0, 0.45, 0.03]),
        "objects[0].goal.position",
        "no robot can reach object 'block'",
    ),
    (
        "unknown joint name",
        _set(["robots", 0, "rest"], {"elbow": 1.0}),
        "robots[0].rest.elbow",
        "did you mean 'elbow_joint'",
    ),
    (
        "rest by name outside limits",
        _set(["robots", 0, "rest"], {"elbow_joint": 4.0}),
        "robots[0].rest.elbow_joint",
        "outside the limits",
    ),
    (
        "malformed urdf",
        lambda d: d["robots"][0].update({"urdf": "bad.urdf", "flange_link": "a"}) or d["robots"][0].pop("model"),
        "robots[0].urdf",
        "cannot parse URDF",
    ),
    ("bad penalty growth", _set(["penalty"], {"growth": 1.0}), "penalty.growth", "must be > 1"),
    ("negative stall growths", _set(["penalty"], {"stall_growths": -1}), "penalty.stall_growths", "must be >= 0"),
    (
        "unknown solver key",
        _set(["solver"], {"max_iteration": 3}),
        "solver.max_iteration",
        "did you mean 'max_iterations'",
    ),
    (
        "start inside an obstacle",
        _set(["obstacles"], [{"name": "crate", "size": [0.3, 0.3, 0.3], "pose": {"position": [-0.45, 0.45, 0.15]}}]),
        "objects[0].start.position",
        "inside obstacle 'crate'",
    ),
    (
        "goal inside an obstacle",
        _set(["obstacles"], [{"name": "post", "size": [0.1, 0.1, 1.0], "pose": {"position": [1.65, 0.45, 0.5]}}]),
        "objects[0].goal.position",
        "inside obstacle 'post'",
    ),
    (
        "robot inside a wall",
        _set(["obstacles"], [{"name": "wall", "size": [0.2, 2.0, 2.0], "pose": {"position": [1.2, 0.0, 1.0]}}]),
        "robots[1].mount",
        "inside obstacle 'wall'",
    ),
    (
        "obstacle size <= 0",
        _set(["obstacles"], [{"name": "w", "size": [0.2, 0.0, 1.0], "pose": {"position": [0.6, -0.8, 0.5]}}]),
        "obstacles[0].size[1]",
        "must be > 0",
    ),
    (
        "tilted support",
        _set(
            ["obstacles"],
            [
                {
                    "name": "t",
                    "size": [0.2, 0.2, 0.2],
                    "pose": {"position": [0.6, -0.8, 0.5], "rpy": [0.3, 0, 0]},
                    "support": True,
                }
            ],
        ),
        "obstacles[0].pose",
        "upright",
    ),
    ("collision samples < 2", _set(["collision"], {"samples_per_segment": 1}), "collision.samples_per_segment", ">= 2"),
    ("weight rate lower >= 0", _set(["weight_rate"], {"upper": 0.5, "lower": 0.1}), "weight_rate.lower", "must be < 0"),
    ("weight rate upper missing", _set(["weight_rate"], {"lower": -0.5}), "weight_rate.upper", "missing required"),
    ("unknown object_init", _set(["solver"], {"object_init": "random"}), "solver.object_init", "'windows'"),
    ("unknown weight_init", _set(["solver"], {"weight_init": "random"}), "solver.weight_init", "'reach'"),
    ("unknown grasp_init", _set(["solver"], {"grasp_init": "ends"}), "solver.grasp_init", "'alternate'"),
]


@pytest.mark.parametrize("label,change,field,reason", CASES, ids=[c[0] for c in CASES])
def test_malformed_scene_names_file_field_reason(label, change, field, reason, tmp_path, capsys):
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(_with(change)))
    (tmp_path / "bad.urdf").write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(dtamp.SceneError) as info:
        dtamp.load_scene(path)
    assert info.value.field == field
    assert reason in info.value.reason
    assert str(path) in str(info.value)
    code = main(["info", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    assert field in err and reason in err and str(path) in err
    assert "Traceback" not in err


def test_not_yaml_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robots: [\n")
    assert main(["solve", str(bad)]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err


@pytest.mark.parametrize(
    "override,field,reason",
    [
        ("objective.joint_velocity", "--set objective.joint_velocity", "expected KEY=VALUE"),
        ("robots[7].rest=[0]", "--set robots[7].rest", "has no item [7]"),
        ("horizon.x=1", "--set horizon.x", "is not a mapping"),
        ("objective.joint_velocity=-1", "objective.joint_velocity", "must be >= 0"),
    ],
)
def test_bad_overrides_name_the_option(override, field, reason, capsys):
    path = SCENES / "paper" / "chain_2.yaml"
    with pytest.raises(dtamp.SceneError) as info:
        dtamp.load_scene(path, overrides=[override])
    assert info.value.field == field and reason in info.value.reason
    assert main(["solve", str(path), "--set", override]) == 2
    err = capsys.readouterr().err
    assert field in err and reason in err and "Traceback" not in err


def test_override_changes_only_the_named_field():
    path = SCENES / "paper" / "chain_2.yaml"
    base = dtamp.load_scene(path)
    changed = dtamp.load_scene(
        path,
        overrides=["objective.object_acceleration=0.5", "robots[1].mount.position=[1.3, 0, 0]", "penalty.max=1e10"],
    )
    assert changed.objective.object_acceleration == 0.5 and base.objective.object_acceleration == 0.0
    assert changed.robots[1].mount.position.tolist() == [1.3, 0.0, 0.0]
    assert changed.objective.joint_velocity == base.objective.joint_velocity
    assert changed.penalty.max == 1e10  # "1e10" is a number here, though YAML 1.1 reads it as a string
