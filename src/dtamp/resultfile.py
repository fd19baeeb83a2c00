"""Read a written plan: ``DIR/result.json`` and the URDFs beside it.

The downstream layer (viewer, plots, trajectory export) reads plans only
through this module, which depends on NumPy and the result.json contract of
``docs/result-format.md`` and on nothing of the solver. It

* validates the document and names the field that is missing or malformed
  (:class:`ResultFileError`, one line, no traceback needed);
* evaluates the robots' cubic Hermite splines exactly at any time when the
  file has the spline nodes (``node_times``, ``node_q``, ``node_qd``), and
  interpolates the samples otherwise;
* interpolates object poses between samples;
* computes link poses from the written URDFs (its own forward kinematics over
  the joints yourdfpy parses, so meshes can be placed per link).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Capsule",
    "GripperCommand",
    "Kinematics",
    "ObjectTrack",
    "Obstacle",
    "PlanFile",
    "ResultFileError",
    "RobotTrack",
    "gripper_commands",
    "hermite",
    "load_plan",
    "pose_to_matrix",
]

SCHEMA = "dtamp.result/1"
HOLD_THRESHOLD = 0.5


class ResultFileError(ValueError):
    """``result.json`` is missing, not a dtamp result, or lacks a field (the message names it)."""


# --------------------------------------------------------------------------- poses


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] from unit quaternions [..., 4] (w, x, y, z)."""
    q = np.asarray(quat, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a rotation matrix [3, 3]."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def pose_to_matrix(pose: Any) -> np.ndarray:
    """4x4 transform of a pose ``[x, y, z, qw, qx, qy, qz]``."""
    p = np.asarray(pose, dtype=float)
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(p[3:7])
    out[:3, 3] = p[:3]
    return out


def matrix_to_pose(mat: np.ndarray) -> np.ndarray:
    """Pose ``[x, y, z, qw, qx, qy, qz]`` of a 4x4 transform."""
    return np.concatenate([mat[:3, 3], matrix_to_quat(mat[:3, :3])])


# --------------------------------------------------------------------------- splines


def hermite(
    node_times: np.ndarray, values: np.ndarray, rates: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evaluate a cubic Hermite spline exactly.

    Args:
        node_times: [N] increasing node times.
        values: [N, d] values at the nodes.
        rates: [N, d] time derivatives at the nodes.
        times: [K] query times (clamped to the node range).

    Returns:
        ``(x, dx/dt, d2x/dt2)``, each [K, d].
    """
    tn = np.asarray(node_times, dtype=float)
    t = np.clip(np.asarray(times, dtype=float), tn[0], tn[-1])
    seg = np.clip(np.searchsorted(tn, t, side="right") - 1, 0, len(tn) - 2)
    h = (tn[seg + 1] - tn[seg])[:, None]
    s = (t - tn[seg])[:, None] / h
    a, va, b, vb = values[seg], rates[seg] * h, values[seg + 1], rates[seg + 1] * h
    s2, s3 = s * s, s * s * s
    x = (2 * s3 - 3 * s2 + 1) * a + (s3 - 2 * s2 + s) * va + (-2 * s3 + 3 * s2) * b + (s3 - s2) * vb
    dx = ((6 * s2 - 6 * s) * a + (3 * s2 - 4 * s + 1) * va + (-6 * s2 + 6 * s) * b + (3 * s2 - 2 * s) * vb) / h
    ddx = ((12 * s - 6) * a + (6 * s - 4) * va + (-12 * s + 6) * b + (6 * s - 2) * vb) / (h * h)
    return x, dx, ddx


def _interp_rows(t_samples: np.ndarray, rows: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Piecewise linear interpolation of the columns of ``rows`` [K, d]."""
    return np.stack([np.interp(times, t_samples, rows[:, c]) for c in range(rows.shape[1])], axis=1)


# --------------------------------------------------------------------------- reading


class _Reader:
    """Typed field access that names the field on error."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, where: str, why: str) -> ResultFileError:
        return ResultFileError(f"{self.path}: field {where}: {why}")

    def get(self, mapping: Any, key: str, where: str, default: Any = ...) -> Any:
        if not isinstance(mapping, dict):
            raise self.fail(where.rsplit(".", 1)[0] or where, "expected a mapping")
        if key not in mapping:
            if default is not ...:
                return default
            raise self.fail(where, "missing")
        return mapping[key]

    def array(self, value: Any, where: str, shape: tuple[int | None, ...]) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(where, "expected numbers") from None
        if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape, strict=True)):
            want = " x ".join("?" if s is None else str(s) for s in shape)
            raise self.fail(where, f"expected shape {want}, got {' x '.join(map(str, arr.shape)) or 'a scalar'}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(where, "contains a non-finite number")
        return arr


@dataclasses.dataclass(frozen=True)
class Capsule:
    """A collision capsule in a link's frame (``a == b``: a sphere)."""

    link: str
    radius: float
    a: np.ndarray
    b: np.ndarray


@dataclasses.dataclass(frozen=True)
class CollisionBox:
    """A collision box in a link's frame (``pose``: 7, centre and rotation; ``size``: 3)."""

    link: str
    size: np.ndarray
    pose: np.ndarray


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A box obstacle."""

    name: str
    size: np.ndarray
    pose: np.ndarray


@dataclasses.dataclass
class RobotTrack:
    """One robot of a plan."""

    name: str
    model: str
    joint_names: list[str]
    q: np.ndarray  # [K, n] samples
    ee_pose: np.ndarray  # [K, 7]
    mount: np.ndarray  # [7]
    urdf: Path | None
    ee_link: str
    t: np.ndarray  # [K] sample times
    node_times: np.ndarray | None = None
    node_q: np.ndarray | None = None
    node_qd: np.ndarray | None = None
    collision: list[Capsule] = dataclasses.field(default_factory=list)
    #: Box primitives of the collision model (a mobile platform, a drawer's tray).
    collision_boxes: list[CollisionBox] = dataclasses.field(default_factory=list)

    @property
    def exact(self) -> bool:
        """Whether the spline nodes are in the file (exact resampling)."""
        return self.node_times is not None

    def joints_at(self, times: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint positions, velocities and accelerations [len(times), n].

        Exact (the cubic Hermite spline) when the file holds the nodes; else
        piecewise linear in the samples, with finite-difference rates.
        """
        times = np.atleast_1d(np.asarray(times, dtype=float))
        if self.node_times is not None and self.node_q is not None and self.node_qd is not None:
            return hermite(self.node_times, self.node_q, self.node_qd, times)
        q = _interp_rows(self.t, self.q, times)
        qd_samples = np.gradient(self.q, self.t, axis=0)
        qd = _interp_rows(self.t, qd_samples, times)
        qdd = _interp_rows(self.t, np.gradient(qd_samples, self.t, axis=0), times)
        return q, qd, qdd


@dataclasses.dataclass
class ObjectTrack:
    """One object of a plan."""

    name: str
    size: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    pose: np.ndarray  # [K, 7]
    t: np.ndarray

    def pose_at(self, time: float) -> np.ndarray:
        """World pose (7) at ``time``: positions linear, rotations normalized-linear between samples."""
        t = float(np.clip(time, self.t[0], self.t[-1]))
        k = int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2))
        s = (t - self.t[k]) / (self.t[k + 1] - self.t[k])
        a, b = self.pose[k], self.pose[k + 1]
        qa, qb = a[3:], b[3:]
        if qa @ qb < 0:
            qb = -qb
        quat = (1 - s) * qa + s * qb
        quat = quat / np.linalg.norm(quat)
        return np.concatenate([(1 - s) * a[:3] + s * b[:3], quat if quat[0] >= 0 else -quat])


@dataclasses.dataclass(frozen=True)
class GripperCommand:
    """Open or close a robot's gripper at a time (from the plan's events)."""

    t: float
    robot: str
    command: str  # "close" | "open"
    object: str
    event: str  # "pick" | "place" | "handover"


def gripper_commands(events: list[dict[str, Any]]) -> list[GripperCommand]:
    """Gripper commands from events, sorted by time.

    A ``pick`` closes the robot's gripper at its time, a ``place`` opens it;
    a ``handover`` closes the receiving (``to``) robot's gripper and opens
    the giving (``from``) robot's, both at the event's time (the close is
    listed first).
    """
    out: list[GripperCommand] = []
    for e in events:
        t, obj, kind = float(e["t"]), str(e["object"]), str(e["type"])
        if kind == "pick":
            out.append(GripperCommand(t, str(e["robot"]), "close", obj, kind))
        elif kind == "place":
            out.append(GripperCommand(t, str(e["robot"]), "open", obj, kind))
        elif kind == "handover":
            out.append(GripperCommand(t, str(e["to"]), "close", obj, kind))
            out.append(GripperCommand(t, str(e["from"]), "open", obj, kind))
        elif kind in ("open", "close") and "until" in e:
            # A drawer: the gripper closes on its handle, pulls (or pushes), lets go.
            out.append(GripperCommand(t, str(e["robot"]), "close", obj, kind))
            out.append(GripperCommand(float(e["until"]), str(e["robot"]), "open", obj, kind))
    out.sort(key=lambda c: (c.t, c.command != "close"))
    return out


@dataclasses.dataclass
class PlanFile:
    """A plan read from ``DIR/result.json`` (see :func:`load_plan`)."""

    folder: Path
    data: dict[str, Any]
    scene: str
    horizon: float
    t: np.ndarray
    robots: list[RobotTrack]
    objects: list[ObjectTrack]
    surfaces: list[dict[str, Any]]
    weights: dict[str, np.ndarray]
    grasps: dict[str, dict[str, Any]]
    events: list[dict[str, Any]]
    obstacles: list[Obstacle]
    converged: bool

    def weight(self, robot: str, obj: str) -> np.ndarray:
        """Sampled weights w_ij [K]."""
        return self.weights[f"{robot}/{obj}"]

    def weights_at(self, time: float) -> dict[str, float]:
        """Pair key -> weight at ``time`` (the sample at or before it)."""
        k = int(np.clip(np.searchsorted(self.t, time + 1e-9, side="right") - 1, 0, len(self.t) - 1))
        return {key: float(w[k]) for key, w in self.weights.items()}

    def holder(self, obj: str, time: float) -> str | None:
        """The robot holding ``obj`` at ``time`` (largest weight >= 0.5), or None."""
        values = self.weights_at(time)
        best = max(
            ((values.get(f"{r.name}/{obj}", 0.0), r.name) for r in self.robots), default=(0.0, None), key=lambda v: v[0]
        )
        return best[1] if best[0] >= HOLD_THRESHOLD else None

    def object_in_ee(self, robot: str, obj: str, time: float) -> np.ndarray | None:
        """The pose [7] of ``obj`` in ``robot``'s end-effector frame while held at ``time``.

        With grasp orientations (V-D) it is the orientation whose weight gamma
        is largest at the sample at or before ``time``; otherwise the pair's
        single ``object_in_ee``. None when result.json has no grasp for the pair.
        """
        key = f"{robot}/{obj}"
        grasp = self.grasps.get(key) or {}
        orientations = grasp.get("orientations")
        gammas = (self.data.get("grasp_orientation_weights") or {}).get(key)
        if orientations and gammas:
            k = int(np.clip(np.searchsorted(self.t, time + 1e-9, side="right") - 1, 0, len(self.t) - 1))
            values = [float(np.asarray(v)[k]) for v in gammas.values()]
            return np.asarray(orientations[int(np.argmax(values))], dtype=float)
        return None if "object_in_ee" not in grasp else np.asarray(grasp["object_in_ee"], dtype=float)

    def gripper_commands(self) -> list[GripperCommand]:
        """Gripper open/close commands from the events (see :func:`gripper_commands`)."""
        return gripper_commands(self.events)

    def gripper_closed(self, robot: str, time: float) -> bool:
        """Whether ``robot``'s gripper is commanded closed at ``time`` (commands at ``t <= time``)."""
        state = False
        for c in self.gripper_commands():
            if c.robot == robot and c.t <= time + 1e-9:
                state = c.command == "close"
        return state

    @property
    def history(self) -> list[dict[str, Any]]:
        """The solver's per-iteration records (may be empty)."""
        solver = self.data.get("solver") or {}
        return list(solver.get("history") or [])


def load_plan(folder: str | Path) -> PlanFile:
    """Read and validate ``folder/result.json``.

    Raises:
        ResultFileError: The file is missing, is not JSON, is not a
            ``dtamp.result/1`` document, or a field is missing or malformed.
    """
    folder = Path(folder)
    path = folder / "result.json"
    if not path.is_file():
        raise ResultFileError(f"{path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultFileError(f"{path}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ResultFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    return plan_from_dict(data, folder, path)


def plan_from_dict(data: Any, folder: Path, path: Path | None = None) -> PlanFile:
    """Validate a result.json document already in memory (``folder`` resolves URDF paths)."""
    r = _Reader(path or folder / "result.json")
    if not isinstance(data, dict):
        raise ResultFileError(f"{r.path}: not a dtamp result (expected a JSON object)")
    if data.get("schema") != SCHEMA:
        raise ResultFileError(f"{r.path}: field schema: expected {SCHEMA!r}, got {data.get('schema')!r}")
    horizon = float(r.array(r.get(data, "horizon", "horizon"), "horizon", ()))
    t = r.array(r.get(data, "t", "t"), "t", (None,))
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise r.fail("t", "expected at least two increasing times")
    k = len(t)
    robots = []
    raw_robots = r.get(data, "robots", "robots")
    if not isinstance(raw_robots, list):
        raise r.fail("robots", "expected a list")
    for i, raw in enumerate(raw_robots):
        w = f"robots[{i}]"
        names = r.get(raw, "joint_names", f"{w}.joint_names")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise r.fail(f"{w}.joint_names", "expected a list of strings")
        n = len(names)
        urdf = r.get(raw, "urdf", f"{w}.urdf", None)
        track = RobotTrack(
            name=str(r.get(raw, "name", f"{w}.name")),
            model=str(raw.get("model", "")),
            joint_names=list(names),
            q=r.array(r.get(raw, "q", f"{w}.q"), f"{w}.q", (k, n)),
            ee_pose=r.array(r.get(raw, "ee_pose", f"{w}.ee_pose"), f"{w}.ee_pose", (k, 7)),
            mount=r.array(r.get(raw, "mount", f"{w}.mount", [0, 0, 0, 1, 0, 0, 0]), f"{w}.mount", (7,)),
            urdf=None if urdf is None else (folder / str(urdf)),
            ee_link=str(raw.get("ee_link", "dtamp_ee")),
            t=t,
        )
        if "node_q" in raw:
            node_times = r.array(r.get(raw, "node_times", f"{w}.node_times"), f"{w}.node_times", (None,))
            nodes = len(node_times)
            if nodes < 2 or np.any(np.diff(node_times) <= 0):
                raise r.fail(f"{w}.node_times", "expected at least two increasing times")
            track.node_times = node_times
            track.node_q = r.array(raw["node_q"], f"{w}.node_q", (nodes, n))
            track.node_qd = r.array(r.get(raw, "node_qd", f"{w}.node_qd"), f"{w}.node_qd", (nodes, n))
        for c, cap in enumerate(raw.get("collision") or []):
            cw = f"{w}.collision[{c}]"
            if isinstance(cap, dict) and "box" in cap:
                box = cap["box"]
                track.collision_boxes.append(
                    CollisionBox(
                        link=str(r.get(cap, "link", f"{cw}.link")),
                        size=r.array(r.get(box, "size", f"{cw}.box.size"), f"{cw}.box.size", (3,)),
                        pose=r.array(r.get(box, "pose", f"{cw}.box.pose"), f"{cw}.box.pose", (7,)),
                    )
                )
                continue
            track.collision.append(
                Capsule(
                    link=str(r.get(cap, "link", f"{cw}.link")),
                    radius=float(r.array(r.get(cap, "radius", f"{cw}.radius"), f"{cw}.radius", ())),
                    a=r.array(r.get(cap, "a", f"{cw}.a"), f"{cw}.a", (3,)),
                    b=r.array(r.get(cap, "b", f"{cw}.b"), f"{cw}.b", (3,)),
                )
            )
        robots.append(track)
    objects = []
    raw_objects = r.get(data, "objects", "objects")
    if not isinstance(raw_objects, list):
        raise r.fail("objects", "expected a list")
    for j, raw in enumerate(raw_objects):
        w = f"objects[{j}]"
        objects.append(
            ObjectTrack(
                name=str(r.get(raw, "name", f"{w}.name")),
                size=r.array(r.get(raw, "size", f"{w}.size"), f"{w}.size", (3,)),
                start=r.array(r.get(raw, "start", f"{w}.start"), f"{w}.start", (7,)),
                goal=r.array(r.get(raw, "goal", f"{w}.goal"), f"{w}.goal", (7,)),
                pose=r.array(r.get(raw, "pose", f"{w}.pose"), f"{w}.pose", (k, 7)),
                t=t,
            )
        )
    raw_weights = r.get(data, "weights", "weights")
    if not isinstance(raw_weights, dict):
        raise r.fail("weights", "expected a mapping")
    weights = {key: r.array(v, f"weights[{key!r}]", (k,)) for key, v in raw_weights.items()}
    for robot in robots:
        for obj in objects:
            key = f"{robot.name}/{obj.name}"
            if key not in weights:
                raise r.fail(f"weights[{key!r}]", "missing")
    events = r.get(data, "events", "events")
    if not isinstance(events, list):
        raise r.fail("events", "expected a list")
    for e, event in enumerate(events):
        for key in ("type", "t", "object"):
            r.get(event, key, f"events[{e}].{key}")
        extra = ("from", "to") if event["type"] == "handover" else ("robot",)
        for key in extra:
            r.get(event, key, f"events[{e}].{key}")
    obstacles = []
    for o, raw in enumerate(data.get("obstacles") or []):
        w = f"obstacles[{o}]"
        obstacles.append(
            Obstacle(
                name=str(raw.get("name", f"obstacle_{o}")) if isinstance(raw, dict) else f"obstacle_{o}",
                size=r.array(r.get(raw, "size", f"{w}.size"), f"{w}.size", (3,)),
                pose=r.array(r.get(raw, "pose", f"{w}.pose"), f"{w}.pose", (7,)),
            )
        )
    surfaces = data.get("surfaces") or []
    if not isinstance(surfaces, list):
        raise r.fail("surfaces", "expected a list")
    return PlanFile(
        folder=folder,
        data=data,
        scene=str(data.get("scene", "")),
        horizon=horizon,
        t=t,
        robots=robots,
        objects=objects,
        surfaces=surfaces,
        weights=weights,
        grasps=data.get("grasps") or {},
        events=sorted(events, key=lambda e: float(e["t"])),
        obstacles=obstacles,
        converged=bool(data.get("converged", False)),
    )


# --------------------------------------------------------------------------- kinematics


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * cross + (1 - c) * (cross @ cross)


class Kinematics:
    """World poses of every link of a written URDF (parsed by yourdfpy, no meshes loaded).

    Args:
        urdf_path: ``DIR/robots/NAME.urdf``.
        joint_names: The actuated joints, in the column order of ``q``.
    """

    def __init__(self, urdf_path: Path, joint_names: list[str]):
        import yourdfpy

        try:
            self.urdf = yourdfpy.URDF.load(
                str(urdf_path), build_scene_graph=False, build_collision_scene_graph=False, load_meshes=False
            )
        except Exception as exc:  # noqa: BLE001 - yourdfpy raises many kinds
            raise ResultFileError(f"{urdf_path}: cannot be read as a URDF ({exc})") from None
        robot = self.urdf.robot
        self.links = [link.name for link in robot.links]
        children = {j.child for j in robot.joints}
        roots = [name for name in self.links if name not in children]
        if len(roots) != 1:
            raise ResultFileError(f"{urdf_path}: expected one root link, found {roots}")
        self.root = roots[0]
        self.index = {name: c for c, name in enumerate(joint_names)}
        by_parent: dict[str, list[Any]] = {}
        for joint in robot.joints:
            by_parent.setdefault(joint.parent, []).append(joint)
        self._order: list[Any] = []  # joints, parents before children
        stack = [self.root]
        while stack:
            link = stack.pop()
            for joint in by_parent.get(link, []):
                self._order.append(joint)
                stack.append(joint.child)
        missing = [n for n in joint_names if n not in {j.name for j in robot.joints}]
        if missing:
            raise ResultFileError(f"{urdf_path}: joints {missing} of result.json are not in the URDF")

    def link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Link name -> 4x4 world transform (the URDF root is the world) at configuration ``q``."""
        poses = {self.root: np.eye(4)}
        for joint in self._order:
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            motion = np.eye(4)
            value = None
            if joint.name in self.index:
                value = float(q[self.index[joint.name]])
            elif joint.mimic is not None and joint.mimic.joint in self.index:
                value = float(q[self.index[joint.mimic.joint]]) * float(joint.mimic.multiplier or 1.0) + float(
                    joint.mimic.offset or 0.0
                )
            if value is not None and joint.type in ("revolute", "continuous"):
                motion[:3, :3] = _axis_angle(np.asarray(joint.axis, dtype=float), value)
            elif value is not None and joint.type == "prismatic":
                axis = np.asarray(joint.axis, dtype=float)
                motion[:3, 3] = value * axis / np.linalg.norm(axis)
            poses[joint.child] = poses[joint.parent] @ origin @ motion
        return poses
