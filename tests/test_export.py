"""Trajectory export (``dtamp export``) and the result.json reader it uses."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

from dtamp import _hermite
from dtamp.cli import main
from dtamp.export import sample_times
from dtamp.resultfile import ResultFileError, hermite, load_plan


def _read_csv(path):
    with path.open() as handle:
        rows = list(csv.reader(handle))
    return rows[0], rows[1:]


def test_hermite_matches_the_solver_spline():
    rng = np.random.default_rng(0)
    values, rates = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    times = np.concatenate([rng.uniform(0, 4.5, 50), [0.0, 0.75, 4.5]])
    for ours, theirs in zip(
        hermite(np.linspace(0, 4.5, 7), values, rates, times), _hermite.sample(values, rates, times, 4.5), strict=True
    ):
        np.testing.assert_allclose(ours, theirs, atol=1e-12)


def test_sample_times_end_at_the_horizon():
    np.testing.assert_allclose(sample_times(1.0, 4), [0, 0.25, 0.5, 0.75, 1.0])
    assert sample_times(1.1, 4)[-1] == 1.1 and len(sample_times(1.1, 4)) == 6
    with pytest.raises(ValueError):
        sample_times(1.0, 0)


def test_csv_at_result_times_matches_result_json(solved, tmp_path, capsys):
    _, folder = solved("chain_2")
    plan = load_plan(folder)
    assert all(r.exact for r in plan.robots)
    rate = (len(plan.t) - 1) / plan.horizon  # the result's own sample times
    out = tmp_path / "csv"
    assert main(["export", str(folder), "--rate", repr(rate), "--format", "csv", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for robot in plan.robots:
        assert str(out / f"{robot.name}.csv") in printed
        header, rows = _read_csv(out / f"{robot.name}.csv")
        n = len(robot.joint_names)
        assert header[0] == "time" and header[1] == f"{robot.joint_names[0]}.position"
        assert header[1 + n] == f"{robot.joint_names[0]}.velocity" and header[-1] == "gripper_closed"
        data = np.array([[float(v) for v in row] for row in rows])
        np.testing.assert_allclose(data[:, 0], plan.t, atol=1e-9)
        assert np.abs(data[:, 1 : 1 + n] - robot.q).max() < 1e-6


def test_velocities_and_accelerations_are_derivatives(solved, tmp_path):
    _, folder = solved("chain_2")
    out = tmp_path / "json"
    assert main(["export", str(folder), "--rate", "1000", "--format", "json", "--out", str(out)]) == 0
    plan = load_plan(folder)
    for robot in plan.robots:
        doc = json.loads((out / f"{robot.name}.json").read_text())
        points = doc["joint_trajectory"]["points"]
        t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"] for p in points])
        q = np.array([p["positions"] for p in points])
        qd = np.array([p["velocities"] for p in points])
        qdd = np.array([p["accelerations"] for p in points])
        assert len(t) == 9001 and t[-1] == pytest.approx(plan.horizon)
        # Central differences at interior samples, away from the nodes where the
        # accelerations of a cubic Hermite spline jump (there the error is dt * jump).
        h = plan.horizon / (len(robot.node_times) - 1)
        away = np.abs((t[1:-1] / h) - np.round(t[1:-1] / h)) * h > 2e-3
        fd = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
        assert np.abs(fd - qd[1:-1])[away].max() < 1e-5 * max(1.0, np.abs(qd).max())
        fd2 = (qd[2:] - qd[:-2]) / (t[2:] - t[:-2])[:, None]
        assert np.abs(fd2 - qdd[1:-1])[away].max() < 1e-3 * max(1.0, np.abs(qdd).max())


def _to_ros(typestore, typename, value):
    """Build a rosbags message from its JSON form, refusing unknown or missing fields."""
    consts, fields = typestore.fielddefs[typename]
    assert isinstance(value, dict) and set(value) == {name for name, _ in fields}, (typename, sorted(value))
    kwargs = {}
    for name, (kind, detail) in fields:
        item = value[name]
        if kind.name == "NAME":
            kwargs[name] = _to_ros(typestore, detail, item)
        elif kind.name == "SEQUENCE" and detail[0][0].name == "NAME":
            kwargs[name] = [_to_ros(typestore, detail[0][1], v) for v in item]
        elif kind.name == "SEQUENCE" and detail[0][1][0] == "float64":
            kwargs[name] = np.asarray(item, dtype=np.float64)
        elif kind.name == "SEQUENCE":
            assert all(isinstance(v, str) for v in item)
            kwargs[name] = list(item)
        else:
            py = {"int32": int, "uint32": int, "string": str}[detail[0]]
            assert isinstance(item, py), (typename, name, item)
            kwargs[name] = item
    return typestore.types[typename](**kwargs)


def test_joint_trajectory_json_round_trips_through_ros_parser(solved, tmp_path):
    from rosbags.typesys import Stores, get_typestore

    _, folder = solved("chain_2")
    out = tmp_path / "ros"
    assert main(["export", str(folder), "--rate", "50", "--format", "json", "--out", str(out)]) == 0
    store = get_typestore(Stores.ROS2_HUMBLE)
    name = "trajectory_msgs/msg/JointTrajectory"
    plan = load_plan(folder)
    for robot in plan.robots:
        doc = json.loads((out / f"{robot.name}.json").read_text())
        assert doc["schema"] == "dtamp.trajectory/1" and doc["robot"] == robot.name and doc["rate"] == 50
        msg = _to_ros(store, name, doc["joint_trajectory"])
        back = store.deserialize_cdr(store.serialize_cdr(msg, name), name)
        assert list(back.joint_names) == robot.joint_names
        assert len(back.points) == int(plan.horizon * 50) + 1
        for point, original in zip(back.points, doc["joint_trajectory"]["points"], strict=True):
            np.testing.assert_array_equal(point.positions, original["positions"])
            np.testing.assert_array_equal(point.velocities, original["velocities"])
            np.testing.assert_array_equal(point.accelerations, original["accelerations"])
            ts = original["time_from_start"]
            assert (point.time_from_start.sec, point.time_from_start.nanosec) == (ts["sec"], ts["nanosec"])
            assert 0 <= ts["nanosec"] < 1_000_000_000
        assert dataclasses.is_dataclass(back)


def test_gripper_commands_follow_the_events(solved, tmp_path):
    _, folder = solved("chain_2")
    plan = load_plan(folder)
    assert [e["type"] for e in plan.events] == ["pick", "handover", "place"]
    pick, handover, place = (float(e["t"]) for e in plan.events)
    out = tmp_path / "csv"
    assert main(["export", str(folder), "--rate", "10", "--out", str(out)]) == 0
    expected = {
        "ur5_1": [(pick, "close", "pick"), (handover, "open", "handover")],
        "ur5_2": [(handover, "close", "handover"), (place, "open", "place")],
    }
    for robot, commands in expected.items():
        header, rows = _read_csv(out / f"{robot}_gripper.csv")
        assert header == ["time", "command", "object", "event"]
        assert [(float(r[0]), r[1], r[3]) for r in rows] == commands and {r[2] for r in rows} == {"block"}
        header, rows = _read_csv(out / f"{robot}.csv")
        times = np.array([float(r[0]) for r in rows])
        closed = np.array([int(r[-1]) for r in rows])
        start, end = commands[0][0], commands[1][0]
        np.testing.assert_array_equal(closed, ((times >= start - 1e-9) & (times < end - 1e-9)).astype(int))


def test_export_rejects_bad_input(tmp_path, capsys, solved):
    assert main(["export", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert "result.json: no such file" in err and "Traceback" not in err
    (tmp_path / "result.json").write_text("{not json")
    assert main(["export", str(tmp_path)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    _, folder = solved("chain_2")
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    data = json.loads((broken / "result.json").read_text())
    del data["robots"][1]["q"]
    (broken / "result.json").write_text(json.dumps(data))
    assert main(["export", str(broken)]) == 2
    assert "field robots[1].q: missing" in capsys.readouterr().err
    data["robots"][1]["q"] = [[0.0]]
    (broken / "result.json").write_text(json.dumps(data))
    with pytest.raises(ResultFileError, match=r"robots\[1\]\.q: expected shape 181 x 6"):
        load_plan(broken)
    assert main(["export", str(folder), "--rate", "0"]) == 2
    assert "--rate" in capsys.readouterr().err


def test_older_result_without_nodes_is_interpolated(solved, tmp_path):
    _, folder = solved("chain_2")
    old = tmp_path / "old"
    shutil.copytree(folder, old)
    data = json.loads((old / "result.json").read_text())
    for robot in data["robots"]:
        for key in ("node_times", "node_q", "node_qd"):
            del robot[key]
    (old / "result.json").write_text(json.dumps(data))
    plan = load_plan(old)
    robot = plan.robots[0]
    assert not robot.exact
    q, _, _ = robot.joints_at(plan.t)
    np.testing.assert_allclose(q, robot.q, atol=1e-12)
