"""Independent physics check of a result.json.

Reads only ``DIR/result.json`` and the URDFs written beside it, and shares no
code with the solver: forward kinematics comes from yourdfpy, rotations from
SciPy. A plan passes when

* ``fk``: the written URDF at ``q`` reproduces ``ee_pose`` (1e-6 m / rad);
* ``limits``: every ``q`` lies within the written limits (1e-3 rad);
* ``attached``: while robot i holds object j (w_ij >= 0.5) the object's pose
  equals ``ee_pose * object_in_ee`` (corners within 5 mm);
* ``resting``: while nobody holds an object it lies with a face down on the
  surface under it (5 mm) and does not move (5 mm);
* ``start_goal``: objects start at ``start`` and end at ``goal`` (5 mm).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["CheckFailure", "CheckReport", "check_result"]

FK_TOLERANCE = 1e-6
LIMIT_TOLERANCE = 1e-3
POSE_TOLERANCE = 5e-3
HOLD_THRESHOLD = 0.5


@dataclasses.dataclass(frozen=True)
class CheckFailure:
    """One violated check at one sample."""

    check: str
    subject: str
    t: float
    amount: float
    tolerance: float

    def describe(self) -> str:
        """A line of the report."""
        return f"{self.check:<10} {self.subject:<24} t = {self.t:6.2f} s  {self.amount:.3g} > {self.tolerance:g}"


@dataclasses.dataclass
class CheckReport:
    """Outcome of :func:`check_result`: worst value per check, and failures."""

    worst: dict[str, float]
    failures: list[CheckFailure]

    @property
    def ok(self) -> bool:
        """Whether every check passed."""
        return not self.failures

    def describe(self) -> str:
        """A human-readable report."""
        lines = [f"{name:<10} worst {value:.3g}" for name, value in self.worst.items()]
        if self.failures:
            lines.append(f"{len(self.failures)} failures, first ones:")
            lines.extend("  " + f.describe() for f in self.failures[:20])
        else:
            lines.append("all checks passed")
        return "\n".join(lines)


def _pose_matrix(pose7: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    w, x, y, z = pose7[3:7]
    out[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    out[:3, 3] = pose7[:3]
    return out


def _corners(size: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    return signs * (0.5 * np.asarray(size))


def _corner_distance(a: np.ndarray, b: np.ndarray, corners: np.ndarray) -> float:
    pa = corners @ a[:3, :3].T + a[:3, 3]
    pb = corners @ b[:3, :3].T + b[:3, 3]
    return float(np.max(np.linalg.norm(pa - pb, axis=1)))


def _surface_height(surfaces: list[dict[str, Any]], xy: np.ndarray) -> float:
    best = -np.inf
    for surface in surfaces:
        if surface.get("extent") is None:
            best = max(best, surface["height"])
        elif np.all(np.abs(xy - np.asarray(surface["center"])) <= 0.5 * np.asarray(surface["extent"]) + 1e-9):
            best = max(best, surface["height"])
    return float(best)


def check_result(directory: str | Path) -> CheckReport:
    """Check the physics of ``directory/result.json``.

    Raises:
        FileNotFoundError: No result.json in the folder.
        ValueError: The file is not a dtamp result.
    """
    import yourdfpy

    directory = Path(directory)
    data = json.loads((directory / "result.json").read_text())
    if data.get("schema") != "dtamp.result/1":
        raise ValueError(f"{directory / 'result.json'}: not a dtamp.result/1 file")
    times = np.asarray(data["t"])
    worst: dict[str, float] = {k: 0.0 for k in ("fk", "limits", "attached", "resting", "start_goal")}
    failures: list[CheckFailure] = []

    def record(check: str, subject: str, t: float, amount: float, tolerance: float) -> None:
        worst[check] = max(worst[check], amount)
        if amount > tolerance:
            failures.append(CheckFailure(check, subject, float(t), amount, tolerance))

    ee_world: dict[str, np.ndarray] = {}
    for robot in data["robots"]:
        urdf = yourdfpy.URDF.load(
            str(directory / robot["urdf"]),
            load_meshes=False,
            build_collision_scene_graph=False,
            load_collision_meshes=False,
        )
        names = robot["joint_names"]
        q = np.asarray(robot["q"])
        ee = np.asarray(robot["ee_pose"])
        mats = np.empty((len(times), 4, 4))
        for k, t in enumerate(times):
            urdf.update_cfg(dict(zip(names, q[k], strict=True)))
            fk = urdf.get_transform(robot["ee_link"], "world")
            reported = _pose_matrix(ee[k])
            error = max(
                float(np.max(np.abs(fk[:3, 3] - reported[:3, 3]))), float(np.max(np.abs(fk[:3, :3] - reported[:3, :3])))
            )
            record("fk", robot["name"], t, error, FK_TOLERANCE)
            mats[k] = fk
        ee_world[robot["name"]] = mats
        lower = np.array([-np.inf if v is None else v for v in robot["limits"]["lower"]])
        upper = np.array([np.inf if v is None else v for v in robot["limits"]["upper"]])
        excess = np.maximum(np.maximum(lower - q, q - upper), 0.0).max(axis=1)
        for k in np.flatnonzero(excess > 0):
            record("limits", robot["name"], times[k], float(excess[k]), LIMIT_TOLERANCE)

    surfaces = data.get("surfaces") or [{"name": "floor", "height": 0.0, "extent": None}]
    for obj in data["objects"]:
        name, corners = obj["name"], _corners(np.asarray(obj["size"]))
        poses = np.array([_pose_matrix(p) for p in np.asarray(obj["pose"])])
        record(
            "start_goal",
            name,
            times[0],
            _corner_distance(poses[0], _pose_matrix(np.asarray(obj["start"])), corners),
            POSE_TOLERANCE,
        )
        record(
            "start_goal",
            name,
            times[-1],
            _corner_distance(poses[-1], _pose_matrix(np.asarray(obj["goal"])), corners),
            POSE_TOLERANCE,
        )
        held_any = np.zeros(len(times), dtype=bool)
        for robot in data["robots"]:
            key = f"{robot['name']}/{name}"
            weights = np.asarray(data["weights"][key])
            held = weights >= HOLD_THRESHOLD
            held_any |= held
            object_in_ee = _pose_matrix(np.asarray(data["grasps"][key]["object_in_ee"]))
            for k in np.flatnonzero(held):
                carried = ee_world[robot["name"]][k] @ object_in_ee
                record("attached", key, times[k], _corner_distance(carried, poses[k], corners), POSE_TOLERANCE)
        rest_anchor: np.ndarray | None = None
        for k in range(len(times)):
            if held_any[k]:
                rest_anchor = None
                continue
            pose = poses[k]
            down_local = pose[:3, :3].T @ np.array([0.0, 0.0, -1.0])
            axis = int(np.argmax(np.abs(down_local)))
            face_error = float(
                np.linalg.norm(
                    pose[:3, :3] @ (np.sign(down_local[axis]) * np.eye(3)[axis]) - np.array([0.0, 0.0, -1.0])
                )
            )
            bottom = pose[2, 3] - 0.5 * obj["size"][axis]
            height_error = abs(bottom - _surface_height(surfaces, pose[:2, 3]))
            # A face error is a rotation; measure it as displacement at half the longest side.
            amount = max(height_error, face_error * 0.5 * max(obj["size"]))
            anchor = pose if rest_anchor is None else rest_anchor
            rest_anchor = anchor
            amount = max(amount, _corner_distance(pose, anchor, corners))
            record("resting", name, times[k], amount, POSE_TOLERANCE)
    return CheckReport(worst=worst, failures=failures)
