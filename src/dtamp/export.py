"""Trajectory export for controllers (``dtamp export DIR``).

Per robot, joint positions, velocities and accelerations sampled at a fixed
rate from the plan's cubic Hermite splines (exactly, from the spline nodes in
result.json), and the gripper open/close commands from the events. Two
formats, specified in ``docs/viewer-and-export.md``:

* ``csv``: ``ROBOT.csv`` (one row per sample) and ``ROBOT_gripper.csv`` (one
  row per command);
* ``json``: ``ROBOT.json`` whose ``joint_trajectory`` has the shape of ROS
  ``trajectory_msgs/JointTrajectory`` (ROS 2 field names), plus ``gripper``.

Reads only result.json (through :mod:`dtamp.resultfile`).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dtamp.resultfile import PlanFile, RobotTrack

__all__ = ["FORMATS", "export_trajectories", "sample_times", "trajectory_document"]

FORMATS = ("csv", "json")
SCHEMA = "dtamp.trajectory/1"


def sample_times(horizon: float, rate: float) -> np.ndarray:
    """``0, 1/rate, 2/rate, ...`` up to the horizon, with the horizon itself always last."""
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be a positive number of samples per second, got {rate}")
    count = int(math.floor(horizon * rate + 1e-9))
    times = np.arange(count + 1) / rate
    if horizon - times[-1] > 1e-9:
        times = np.append(times, horizon)
    else:
        times[-1] = horizon
    return times


def _duration(t: float) -> dict[str, int]:
    """ROS 2 ``builtin_interfaces/Duration`` of ``t`` seconds (``nanosec`` in [0, 1e9))."""
    total = int(round(t * 1e9))
    return {"sec": total // 1_000_000_000, "nanosec": total % 1_000_000_000}


def _commands(plan: PlanFile, robot: RobotTrack) -> list[dict[str, Any]]:
    return [
        {"t": c.t, "time_from_start": _duration(c.t), "command": c.command, "object": c.object, "event": c.event}
        for c in plan.gripper_commands()
        if c.robot == robot.name
    ]


def trajectory_document(plan: PlanFile, robot: RobotTrack, times: np.ndarray, rate: float) -> dict[str, Any]:
    """The JSON document of one robot (see ``docs/viewer-and-export.md``)."""
    q, qd, qdd = robot.joints_at(times)
    points = [
        {
            "positions": q[k].tolist(),
            "velocities": qd[k].tolist(),
            "accelerations": qdd[k].tolist(),
            "effort": [],
            "time_from_start": _duration(float(t)),
        }
        for k, t in enumerate(times)
    ]
    return {
        "schema": SCHEMA,
        "scene": plan.scene,
        "robot": robot.name,
        "rate": rate,
        "exact": robot.exact,
        "joint_trajectory": {
            "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "world"},
            "joint_names": list(robot.joint_names),
            "points": points,
        },
        "gripper": _commands(plan, robot),
    }


def _write_csv(plan: PlanFile, robot: RobotTrack, times: np.ndarray, out: Path) -> list[Path]:
    q, qd, qdd = robot.joints_at(times)
    closed = np.array([plan.gripper_closed(robot.name, float(t)) for t in times], dtype=int)
    path = out / f"{robot.name}.csv"
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(
            ["time"]
            + [f"{j}.position" for j in robot.joint_names]
            + [f"{j}.velocity" for j in robot.joint_names]
            + [f"{j}.acceleration" for j in robot.joint_names]
            + ["gripper_closed"]
        )
        for k, t in enumerate(times):
            writer.writerow(
                [repr(float(t))]
                + [repr(float(v)) for v in q[k]]
                + [repr(float(v)) for v in qd[k]]
                + [repr(float(v)) for v in qdd[k]]
                + [int(closed[k])]
            )
    gripper = out / f"{robot.name}_gripper.csv"
    with gripper.open("w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(["time", "command", "object", "event"])
        for c in _commands(plan, robot):
            writer.writerow([repr(float(c["t"])), c["command"], c["object"], c["event"]])
    return [path, gripper]


def export_trajectories(plan: PlanFile, out: str | Path, rate: float, fmt: str = "csv") -> list[Path]:
    """Write every robot's trajectory at ``rate`` Hz in format ``fmt`` into folder ``out``.

    Returns:
        The files written.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    times = sample_times(plan.horizon, rate)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for robot in plan.robots:
        if fmt == "csv":
            written += _write_csv(plan, robot, times, folder)
        else:
            path = folder / f"{robot.name}.json"
            path.write_text(json.dumps(trajectory_document(plan, robot, times, rate), indent=1) + "\n")
            written.append(path)
    return written
