"""Plans: discrete events from the association weights, and result.json.

The weights w_ij are piecewise constant on segments. Robot i *holds* object j
on a segment when w_ij >= 0.5. Following the holders of each object segment by
segment gives the events: nobody -> i is a ``pick`` by i at the start of the
segment, i -> nobody a ``place``, i -> i' (possibly through a segment where
both hold it, the weights sharing the object) a ``handover``. An object still
held on the last segment is placed at T. The file format is documented in
``docs/result-format.md``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dtamp import _hermite
from dtamp._collision_model import collision_model
from dtamp._rotations import matrix_to_pose_np, rotvec_to_matrix
from dtamp._scene import Scene
from dtamp._solver import SolveReport
from dtamp._transcription import Problem
from dtamp.terms._common import axis_rotation
from dtamp.terms.grasp import grasp_in_object_np, orientation_angles

__all__ = ["Event", "Result", "extract_events", "write_json_atomic"]

SCHEMA = "dtamp.result/1"
#: Samples per segment written to result.json.
SAMPLES_PER_SEGMENT = 20
HOLD_THRESHOLD = 0.5
EE_LINK = "dtamp_ee"


@dataclasses.dataclass(frozen=True)
class Event:
    """One discrete action of the plan."""

    type: str  # "pick" | "place" | "handover" | "open" | "close"
    t: float
    object: str
    robot: str | None = None
    source: str | None = None  # handover: from
    target: str | None = None  # handover: to
    until: float | None = None  # open / close: when the robot lets go of the handle

    def to_dict(self) -> dict[str, Any]:
        """The result.json form."""
        out: dict[str, Any] = {"type": self.type, "t": self.t, "object": self.object}
        if self.type == "handover":
            out["from"], out["to"] = self.source, self.target
        else:
            out["robot"] = self.robot
            if self.source:
                out["from"] = self.source  # picked out of a drawer
            if self.target:
                out["into"] = self.target  # placed into a drawer
            if self.until is not None:
                out["until"] = self.until
        return out

    def describe(self) -> str:
        """One timeline line."""
        if self.type == "handover":
            return f"t = {self.t:6.2f} s  handover  {self.object}: {self.source} -> {self.target}"
        if self.type in ("open", "close"):
            return (
                f"t = {self.t:6.2f} s  {self.type:<8}  {self.object} by {self.robot} (handle until {self.until:.2f} s)"
            )
        where = ""
        if self.type == "pick" and self.source:
            where = f" (out of {self.source})"
        elif self.type == "place" and self.target:
            where = f" (into {self.target})"
        return f"t = {self.t:6.2f} s  {self.type:<8}  {self.object} by {self.robot}{where}"


def extract_events(
    weights: np.ndarray, horizon: float, robots: list[str], objects: list[str], threshold: float = HOLD_THRESHOLD
) -> list[Event]:
    """Events from segment weights ``[robots, objects, segments]``."""
    _, n_objects, n_segments = weights.shape
    h = horizon / n_segments
    events: list[Event] = []
    for j in range(n_objects):
        holder: int | None = None
        for k in range(n_segments):
            holding = [i for i in np.argsort(-weights[:, j, k]) if weights[i, j, k] >= threshold]
            t = k * h
            if holder is not None and holder in holding:
                continue
            if not holding:
                if holder is not None:
                    events.append(Event("place", t, objects[j], robot=robots[holder]))
                holder = None
                continue
            new = int(holding[0])
            if holder is None:
                events.append(Event("pick", t, objects[j], robot=robots[new]))
            else:
                events.append(Event("handover", t, objects[j], source=robots[holder], target=robots[new]))
            holder = new
        if holder is not None:
            events.append(Event("place", horizon, objects[j], robot=robots[holder]))
    events.sort(key=lambda e: (e.t, e.object))
    return events


def drawer_events(
    events: list[Event],
    handle_weights: np.ndarray,
    travel: np.ndarray,
    horizon: float,
    actuators: list[str],
    drawers: list[str],
    threshold: float = HOLD_THRESHOLD,
) -> list[Event]:
    """Events with the drawers (V-C) read as such.

    A drawer is a robot to the solver; in the plan, taking an object from a
    drawer is a ``pick`` (``source`` the drawer), giving it to one a
    ``place`` (``target`` the drawer); a drawer holding its contents at the
    start or the end is no event. Each stretch of segments in which a robot
    holds a handle (weight >= 1/2) is an ``open`` (or ``close``) event of
    that drawer (``object``) by the robot, at the stretch's start, when the
    travel grew (shrank) during it.

    Args:
        events: From :func:`extract_events` (drawers among the robots).
        handle_weights: [actuators, drawers, segments].
        travel: [drawers, N] drawer travel at the nodes.
    """
    names = set(drawers)
    out: list[Event] = []
    for e in events:
        if e.type == "pick" and e.robot in names:
            continue  # in the drawer from the start
        if e.type == "place" and e.robot in names:
            continue  # left in the drawer at the end
        if e.type == "handover" and e.source in names:
            out.append(Event("pick", e.t, e.object, robot=e.target, source=e.source))
        elif e.type == "handover" and e.target in names:
            out.append(Event("place", e.t, e.object, robot=e.source, target=e.target))
        else:
            out.append(e)
    segments = handle_weights.shape[2]
    h = horizon / segments
    for i, actuator in enumerate(actuators):
        for d, drawer in enumerate(drawers):
            held = handle_weights[i, d] >= threshold
            k = 0
            while k < segments:
                if not held[k]:
                    k += 1
                    continue
                end = k
                while end + 1 < segments and held[end + 1]:
                    end += 1
                change = travel[d, end + 1] - travel[d, k]
                if abs(change) > 1e-3:
                    kind = "open" if change > 0 else "close"
                    out.append(Event(kind, k * h, drawer, robot=actuator, until=(end + 1) * h))
                k = end + 1
    out.sort(key=lambda e: (e.t, e.object))
    return out


def _json_safe(value: Any) -> Any:
    """Non-finite floats become null (JSON has no NaN or infinity)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename (never half a file)."""
    data = _json_safe(data)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(data, handle, indent=1, allow_nan=False)
            handle.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _finite_or_none(values: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in values]


class Result:
    """A solved (or failed) plan: the iterate, the solver report, the events.

    Attributes:
        scene: The scene that was solved.
        problem: Its transcription.
        x: The final iterate.
        report: What the solver did.
        events: The discrete plan.
    """

    def __init__(self, scene: Scene, problem: Problem, x: np.ndarray, report: SolveReport):
        self.scene, self.problem, self.x, self.report = scene, problem, np.asarray(x), report
        layout = problem.layout
        self.segment_weights = self.x[layout.weight]
        self.events = extract_events(
            self.segment_weights,
            scene.horizon,
            [r.name for r in scene.robots],
            [o.name for o in scene.objects],
        )
        if scene.drawers:
            self.events = drawer_events(
                self.events,
                self.x[layout.handle_weight],
                np.stack([self.x[layout.joint[d.robot]][:, 0] for d in scene.drawers]),
                scene.horizon,
                [r.name for r in scene.robots[: layout.actuators]],
                [d.name for d in scene.drawers],
            )

    @property
    def converged(self) -> bool:
        """Whether the solve converged with every constraint within tolerance."""
        return self.report.converged

    @property
    def handovers(self) -> list[Event]:
        """The handover events."""
        return [e for e in self.events if e.type == "handover"]

    def sample_times(self) -> np.ndarray:
        """The K sample times of result.json (20 per segment, both ends)."""
        return np.linspace(0.0, self.scene.horizon, SAMPLES_PER_SEGMENT * self.scene.segments + 1)

    def joint_trajectory(self, robot: int, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint positions, velocities, accelerations of a robot at ``times``."""
        layout = self.problem.layout
        return _hermite.sample(self.x[layout.joint[robot]], self.x[layout.joint_rate[robot]], times, self.scene.horizon)

    def object_trajectory(self, obj: int, times: np.ndarray) -> np.ndarray:
        """Object poses [K, 7] at ``times``."""
        layout = self.problem.layout
        poses, _, _ = _hermite.sample(
            self.x[layout.pose[obj]], self.x[layout.pose_rate[obj]], times, self.scene.horizon
        )
        mats = np.tile(np.eye(4), (len(times), 1, 1))
        for k, pose in enumerate(poses):
            mats[k, :3, :3] = rotvec_to_matrix(pose[3:], xp=np)
            mats[k, :3, 3] = pose[:3]
        return matrix_to_pose_np(mats)

    def ee_trajectory(self, robot: int, q: np.ndarray) -> np.ndarray:
        """End-effector poses [K, 4, 4] for joint samples ``q`` (NumPy, no JAX)."""
        spec = self.scene.robots[robot]
        mount = spec.mount.matrix()
        out = np.tile(np.eye(4), (len(q), 1, 1))
        for k, values in enumerate(q):
            out[k, :3, :3], out[k, :3, 3] = spec.model.forward_kinematics_frame(values, mount, xp=np)
        return out

    def _segment_of(self, times: np.ndarray) -> np.ndarray:
        h = self.scene.horizon / self.scene.segments
        return np.clip(np.floor(times / h + 1e-9).astype(int), 0, self.scene.segments - 1)

    def weights_at(self, times: np.ndarray) -> np.ndarray:
        """w_ij at ``times`` [robots, objects, K] (right-continuous, last segment at T)."""
        return self.segment_weights[:, :, self._segment_of(times)]

    def orientation_weights_at(self, times: np.ndarray) -> np.ndarray:
        """gamma_ijk at ``times`` [robots, objects, K, orientations]; empty last axis without V-D."""
        return self.x[self.problem.layout.orientation][:, :, self._segment_of(times)]

    def timeline(self) -> str:
        """The plan as text, one event per line."""
        if not self.events:
            return "(no events: no object is picked up)"
        return "\n".join(e.describe() for e in self.events)

    def summary(self) -> str:
        """Status line of the solve."""
        rep = self.report
        state = "converged" if rep.converged else f"NOT converged ({rep.status})"
        runs = f" (main stage run with {rep.runs()})" if rep.runs() else ""
        return (
            f"{state}: {rep.iterations} iterations, largest violation {rep.largest_violation:.2e}, "
            f"objective {rep.objective:.4g}, compile {rep.compile_s:.2f} s, solve {rep.solve_s:.2f} s{runs}"
        )

    def to_dict(self, urdf_paths: dict[str, str] | None = None, violations: bool = True) -> dict[str, Any]:
        """The result.json document (``urdf`` fields as given in ``urdf_paths``).

        ``violations=False`` leaves the per-instance violation list empty
        (it evaluates every residual, too slow for an emergency write).
        """
        scene, layout = self.scene, self.problem.layout
        times = self.sample_times()
        robots = []
        node_times = np.linspace(0.0, scene.horizon, scene.nodes).tolist()
        for i, robot in enumerate(scene.robots):
            q, _, _ = self.joint_trajectory(i, times)
            ee = self.ee_trajectory(i, q)
            robots.append(
                {
                    "name": robot.name,
                    "model": robot.model.name,
                    "urdf": (urdf_paths or {}).get(robot.name),
                    "joint_names": list(robot.model.joint_names),
                    "q": q.tolist(),
                    "ee_link": EE_LINK,
                    "ee_pose": matrix_to_pose_np(ee).tolist(),
                    "limits": {
                        "lower": _finite_or_none(robot.model.lower),
                        "upper": _finite_or_none(robot.model.upper),
                    },
                    "mount": matrix_to_pose_np(robot.mount.matrix()).tolist(),
                    # The cubic Hermite spline itself (exact resampling, docs/result-format.md).
                    "node_times": node_times,
                    "node_q": self.x[layout.joint[i]].tolist(),
                    "node_qd": self.x[layout.joint_rate[i]].tolist(),
                    "collision": collision_model(robot.model).to_list(),
                }
            )
        objects = [
            {
                "name": obj.name,
                "size": obj.size.tolist(),
                "start": matrix_to_pose_np(obj.start.matrix()).tolist(),
                "goal": matrix_to_pose_np(obj.goal.matrix()).tolist(),
                "pose": self.object_trajectory(j, times).tolist(),
                # The spline and the resting weights themselves (warm starts, exact resampling).
                "node_pose": self.x[layout.pose[j]].tolist(),
                "node_pose_rate": self.x[layout.pose_rate[j]].tolist(),
                "segment_rest": self.x[layout.rest[j]].tolist(),
            }
            for j, obj in enumerate(scene.objects)
        ]
        weights_k = self.weights_at(times)
        gamma_k = self.orientation_weights_at(times)
        angles = orientation_angles(gamma_k.shape[-1])
        weights, grasps, orientation_weights = {}, {}, {}
        for i, robot in enumerate(scene.robots):
            for j, obj in enumerate(scene.objects):
                key = f"{robot.name}/{obj.name}"
                weights[key] = weights_k[i, j].tolist()
                delta, theta = float(self.x[layout.delta[i, j]]), float(self.x[layout.theta[i, j]])
                object_in_ee = np.linalg.inv(grasp_in_object_np(delta, theta, obj))
                grasps[key] = {"delta": delta, "theta": theta, "object_in_ee": matrix_to_pose_np(object_in_ee).tolist()}
                if gamma_k.shape[-1]:
                    # One grasp per orientation k (theta + angle_k); gamma says which is in use when.
                    grasps[key]["orientations"] = [
                        matrix_to_pose_np(np.linalg.inv(grasp_in_object_np(delta, theta + a, obj))).tolist()
                        for a in angles
                    ]
                    orientation_weights[key] = {
                        f"{np.degrees(a):.0f} deg": gamma_k[i, j, :, k].tolist() for k, a in enumerate(angles)
                    }
        rep = self.report
        return {
            "schema": SCHEMA,
            "scene": scene.name,
            "horizon": scene.horizon,
            "nodes": scene.nodes,
            "t": times.tolist(),
            "robots": robots,
            "objects": objects,
            "surfaces": [
                {
                    "name": s.name,
                    "height": s.height,
                    "center": None if s.center is None else s.center.tolist(),
                    "extent": None if s.extent is None else s.extent.tolist(),
                }
                for s in scene.surfaces
            ],
            "obstacles": [
                {
                    "name": o.name,
                    "size": o.size.tolist(),
                    "pose": matrix_to_pose_np(o.pose.matrix()).tolist(),
                    "support": o.support,
                }
                for o in scene.obstacles
            ],
            "collision": dataclasses.asdict(scene.collision),
            "weights": weights,
            "segment_weights": {
                f"{r.name}/{o.name}": self.segment_weights[i, j].tolist()
                for i, r in enumerate(scene.robots)
                for j, o in enumerate(scene.objects)
            },
            "grasps": grasps,
            "grasp_orientation_weights": orientation_weights,
            "drawers": [self._drawer_entry(d) for d in scene.drawers],
            "handle_weights": {
                f"{scene.robots[i].name}/{d.name}": self.x[layout.handle_weight[i, n]][self._segment_of(times)].tolist()
                for i in range(layout.actuators)
                for n, d in enumerate(scene.drawers)
            },
            "events": [e.to_dict() for e in self.events],
            "converged": rep.converged,
            "valid": rep.converged,
            "solver": {
                "variables": rep.variables,
                "residual_rows": rep.residual_rows,
                "iterations": rep.iterations,
                "warmup_iterations": rep.warmup_iterations,
                "converged": rep.converged,
                "status": rep.status,
                "compile_s": rep.compile_s,
                "solve_s": rep.solve_s,
                "objective": rep.objective,
                "cost": rep.cost,
                "max_violation": rep.max_violation,
                "tolerance": scene.solver.violation_tolerance,
                "penalty": list(rep.penalty),
                "backend": rep.backend,
                "kernels": rep.kernels,
                "step_model": rep.step_model,
                "attempts": [dataclasses.asdict(a) for a in rep.attempts],
                "history": [dataclasses.asdict(h) for h in rep.history],
            },
            "violations": [] if rep.converged or not violations else self.problem.violation_details(self.x)[:50],
            "variables": {"x": self.x.tolist()},
        }

    def _drawer_entry(self, drawer) -> dict[str, Any]:
        """A drawer in result.json: its robot, travel, and the handle in the robot's end-effector frame."""
        robot = self.scene.robots[drawer.robot]
        hold = robot.model.ee_offset  # tray -> end effector; the tray moves with the handle
        layout, d = self.problem.layout, self.scene.drawers.index(drawer)
        grasps = {}
        for i in range(layout.actuators):
            turn = np.eye(4)
            turn[:3, :3] = axis_rotation(np.array([1.0, 0.0, 0.0]), float(self.x[layout.handle_angle[i, d]]), xp=np)
            grasps[self.scene.robots[i].name] = matrix_to_pose_np(np.linalg.inv(hold) @ drawer.handle @ turn).tolist()
        return {
            "name": drawer.name,
            "robot": robot.name,
            "travel": drawer.travel,
            "size": drawer.size.tolist(),
            "pose": matrix_to_pose_np(drawer.pose.matrix()).tolist(),
            "handle_in_ee": matrix_to_pose_np(np.linalg.inv(hold) @ drawer.handle).tolist(),
            "handle_grasps": grasps,
        }

    def save(self, out_dir: str | Path, violations: bool = True) -> Path:
        """Write ``out_dir/result.json`` and one URDF per robot; returns the JSON path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        urdf_paths = {}
        for robot in self.scene.robots:
            relative = f"robots/{robot.name}.urdf"
            robot.model.write_urdf(out / relative, robot.mount.matrix(), EE_LINK)
            urdf_paths[robot.name] = relative
        path = out / "result.json"
        write_json_atomic(path, self.to_dict(urdf_paths, violations=violations))
        return path
