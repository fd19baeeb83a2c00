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
* ``start_goal``: objects start at ``start`` and end at ``goal`` (5 mm);
* ``actuated`` (scenes with drawers): a drawer's travel changes (faster than
  1 mm/s, mean over an interval between samples) only while a robot holds its
  handle (handle weight >= 0.5 at either end of the interval), and a
  robot holding a handle has its end effector at it (5 mm);
* ``collision``: no two bodies penetrate deeper than 5 mm at any sample:
  the collision meshes of the written URDFs (as convex hulls, with
  python-fcl) at ``q``, the objects' boxes, the obstacles and the floor
  (see :func:`check_collisions` for the pairs).

:func:`check_document` without ``fk`` and ``collision`` is the quick check
``dtamp solve`` runs on every converged plan.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["CheckFailure", "CheckReport", "check_document", "check_result"]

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

    def worst_failure(self, check: str | None = None) -> CheckFailure | None:
        """The failure (of ``check``, or of any) furthest over its tolerance, relative to it; None if none.

        The first failure in time can be a mild one: a drift between
        evaluation points grows towards the middle of a segment.
        """
        failing = [f for f in self.failures if check is None or f.check == check]
        return max(failing, key=lambda failure: failure.amount / failure.tolerance, default=None)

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


def check_result(directory: str | Path, collisions: bool = True, kinematics: bool = True) -> CheckReport:
    """Check the physics of ``directory/result.json``.

    Args:
        directory: The folder of a result.
        collisions: Also check collisions between the collision meshes
            (:func:`check_collisions`).
        kinematics: Compute the end effectors' poses by forward kinematics
            of the written URDFs and check ``ee_pose`` against them (``fk``).
            False takes ``ee_pose`` as written and skips ``fk``.

    Raises:
        FileNotFoundError: No result.json in the folder.
        ValueError: The file is not a dtamp result.
    """
    directory = Path(directory)
    data = json.loads((directory / "result.json").read_text())
    if data.get("schema") != "dtamp.result/1":
        raise ValueError(f"{directory / 'result.json'}: not a dtamp.result/1 file")
    return check_document(data, directory, collisions=collisions, kinematics=kinematics)


def check_document(
    data: dict[str, Any], directory: str | Path | None = None, collisions: bool = True, kinematics: bool = True
) -> CheckReport:
    """:func:`check_result` of a result.json document already read (or not yet written).

    With ``collisions`` and ``kinematics`` both False it needs no file: it
    checks limits, attachment, resting, start and goal (and drawers) of the
    written samples against the written ``ee_pose``, in a fraction of a
    second. ``dtamp solve`` runs it on every converged plan, since the
    solver's constraints hold at its evaluation points only.

    Args:
        data: The document (``Result.to_dict()`` or a parsed result.json).
        directory: The folder of its URDFs; needed for ``collisions`` and
            ``kinematics``.
        collisions: As in :func:`check_result`.
        kinematics: As in :func:`check_result`.

    Raises:
        ValueError: ``collisions`` or ``kinematics`` without ``directory``.
    """
    if directory is None and (collisions or kinematics):
        raise ValueError("check_document: the collision and kinematics checks read the URDFs; pass their folder")
    directory = Path(directory) if directory is not None else Path()
    times = np.asarray(data["t"])
    checks = (("fk",) if kinematics else ()) + ("limits", "attached", "resting", "start_goal")
    checks += ("actuated",) if data.get("drawers") else ()
    worst: dict[str, float] = {k: 0.0 for k in checks}
    failures: list[CheckFailure] = []

    def record(check: str, subject: str, t: float, amount: float, tolerance: float) -> None:
        worst[check] = max(worst[check], amount)
        if amount > tolerance:
            failures.append(CheckFailure(check, subject, float(t), amount, tolerance))

    ee_world: dict[str, np.ndarray] = {}
    for robot in data["robots"]:
        q = np.asarray(robot["q"])
        reported = np.array([_pose_matrix(pose) for pose in np.asarray(robot["ee_pose"])])
        if kinematics:
            ee_world[robot["name"]] = _forward_kinematics(directory, robot, times, reported, record)
        else:
            ee_world[robot["name"]] = reported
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
            grasp = data["grasps"][key]
            candidates = [_pose_matrix(np.asarray(grasp["object_in_ee"]))]
            choice = np.zeros(len(times), dtype=int)
            gammas = (data.get("grasp_orientation_weights") or {}).get(key)
            if gammas and grasp.get("orientations"):
                # V-D: the grasp in use is the orientation with the largest gamma.
                candidates = [_pose_matrix(np.asarray(o)) for o in grasp["orientations"]]
                choice = np.argmax(np.array([gammas[label] for label in gammas]), axis=0)
            for k in np.flatnonzero(held):
                carried = ee_world[robot["name"]][k] @ candidates[choice[k]]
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
    for drawer in data.get("drawers") or []:
        _check_drawer(data, drawer, ee_world, times, record)
    if collisions:
        worst["collision"], found = check_collisions(directory, data)
        failures.extend(found)
    return CheckReport(worst=worst, failures=failures)


#: A drawer is moving when its travel changes faster than this (m/s).
DRAWER_SPEED = 1e-3


def _forward_kinematics(directory: Path, robot: dict, times: np.ndarray, reported: np.ndarray, record) -> np.ndarray:
    """The end effector's world pose at every sample by yourdfpy, each ``fk``-checked against ``reported``."""
    import yourdfpy

    urdf = yourdfpy.URDF.load(
        str(directory / robot["urdf"]),
        load_meshes=False,
        build_collision_scene_graph=False,
        load_collision_meshes=False,
    )
    names, q = robot["joint_names"], np.asarray(robot["q"])
    mats = np.empty((len(times), 4, 4))
    for k, t in enumerate(times):
        urdf.update_cfg(dict(zip(names, q[k], strict=True)))
        fk = urdf.get_transform(robot["ee_link"], "world")
        error = max(
            float(np.max(np.abs(fk[:3, 3] - reported[k, :3, 3]))),
            float(np.max(np.abs(fk[:3, :3] - reported[k, :3, :3]))),
        )
        record("fk", robot["name"], t, error, FK_TOLERANCE)
        mats[k] = fk
    return mats


def _check_drawer(data: dict, drawer: dict, ee_world: dict, times: np.ndarray, record) -> None:
    """A drawer moves only while a robot holds its handle (weight >= 1/2, hand at the handle within 5 mm)."""
    worst_key = "actuated"
    robot = next(r for r in data["robots"] if r["name"] == drawer["robot"])
    travel = np.asarray(robot["q"])[:, 0]
    # Mean speed over each interval between samples. A central difference at
    # a sample would mix the motion before a release (weights switch exactly
    # at segment boundaries, which are samples) into the sample after it.
    interval_speed = np.abs(np.diff(travel)) / np.diff(times)
    grasps = drawer.get("handle_grasps") or {}
    default = _pose_matrix(np.asarray(drawer["handle_in_ee"]))

    def handle_for(name: str) -> np.ndarray:
        grasp = _pose_matrix(np.asarray(grasps[name])) if name in grasps else default
        return ee_world[robot["name"]] @ grasp

    corners = 0.05 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    weights = {
        key.split("/")[0]: np.asarray(values)
        for key, values in (data.get("handle_weights") or {}).items()
        if key.split("/")[1] == drawer["name"]
    }
    held = np.zeros(len(times), dtype=bool)
    for k in range(len(times)):
        holders = [name for name, w in weights.items() if w[k] >= HOLD_THRESHOLD]
        held[k] = bool(holders)
        for name in holders:
            record(
                worst_key,
                f"{name}/{drawer['name']}",
                times[k],
                _corner_distance(ee_world[name][k], handle_for(name)[k], corners),
                POSE_TOLERANCE,
            )
    # The drawer may move over an interval only if a hand holds it at one of
    # its ends (a grasp or release falls on a sample).
    for k in np.flatnonzero((interval_speed > DRAWER_SPEED) & ~held[:-1] & ~held[1:]):
        record(worst_key, drawer["name"], times[k], float(interval_speed[k]), DRAWER_SPEED)


# ---------------------------------------------------------------------------
# Collisions: the collision meshes of the written URDFs, with python-fcl.

#: Deepest penetration (m) a plan may have between any two bodies.
PENETRATION_TOLERANCE = 5e-3
#: A robot's hand may touch an object while its weight is at least this
#: within one segment (the solver's rule, see docs/method.md).
HAND_CONTACT_WEIGHT = 0.25


def _convex(mesh: Any) -> tuple[Any, np.ndarray]:
    """An fcl convex shape (the convex hull of a trimesh) and its vertices."""
    import fcl

    hull = mesh.convex_hull
    vertices = np.asarray(hull.vertices, dtype=float)
    faces = np.hstack([np.full((len(hull.faces), 1), 3), hull.faces]).astype(np.int64).ravel()
    return fcl.Convex(vertices, len(hull.faces), faces), vertices


def _collision_geometry(element: Any, urdf_dir: Path) -> Any:
    """A trimesh of one URDF collision element in its link frame."""
    import trimesh

    geometry = element.geometry
    if geometry.box is not None:
        mesh = trimesh.creation.box(extents=geometry.box.size)
    elif geometry.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length)
    elif geometry.sphere is not None:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)
    elif geometry.mesh is not None:
        path = Path(geometry.mesh.filename)
        mesh = trimesh.load(str(path if path.is_absolute() else urdf_dir / path), force="mesh")
        if geometry.mesh.scale is not None:
            mesh.apply_scale(geometry.mesh.scale)
    else:
        return None
    origin = element.origin if element.origin is not None else np.eye(4)
    mesh.apply_transform(origin)
    return mesh


@dataclasses.dataclass
class _Body:
    """One collision body of the plan: a robot link, an object or an obstacle."""

    owner: str  # robot name, "object:NAME" or "obstacle:NAME"
    name: str  # link name, or the object/obstacle name
    shape: tuple[Any, np.ndarray]  # fcl shape and its vertices
    group: int = -1  # rigid group within its robot (links joined by fixed joints)
    hand: bool = False


def _robot_bodies(robot: dict[str, Any], directory: Path) -> tuple[list[_Body], Any, dict[int, set[int]]]:
    import yourdfpy

    path = directory / robot["urdf"]
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False)
    joints = {j.child: j for j in urdf.robot.joints}
    # Rigid groups: a link belongs to the group of its parent across fixed joints.
    group_of: dict[str, int] = {}

    def group(link: str) -> int:
        if link not in group_of:
            joint = joints.get(link)
            if joint is None or joint.type != "fixed":
                group_of[link] = len(group_of)
            else:
                group_of[link] = group(joint.parent)
        return group_of[link]

    adjacent: dict[int, set[int]] = {}
    for joint in urdf.robot.joints:
        if joint.type != "fixed":
            a, b = group(joint.parent), group(joint.child)
            adjacent.setdefault(a, set()).add(b)
            adjacent.setdefault(b, set()).add(a)
    hand_groups = {group(robot["ee_link"])}
    # Everything hanging below the end effector's group (fingers) is hand too.
    changed = True
    while changed:
        changed = False
        for joint in urdf.robot.joints:
            if group(joint.parent) in hand_groups and group(joint.child) not in hand_groups:
                hand_groups.add(group(joint.child))
                changed = True
    bodies = []
    for link in urdf.robot.links:
        meshes = [m for m in (_collision_geometry(c, path.parent) for c in link.collisions) if m is not None]
        if not meshes:
            continue
        # One convex shape per collision element keeps links made of several
        # elements (the UR5's written gripper: cylinder + spheres) tight.
        for k, part in enumerate(meshes):
            bodies.append(
                _Body(
                    robot["name"],
                    f"{link.name}#{k}" if len(meshes) > 1 else link.name,
                    _convex(part),
                    group=group(link.name),
                    hand=group(link.name) in hand_groups,
                )
            )
    return bodies, urdf, adjacent


def check_collisions(directory: str | Path, data: dict[str, Any] | None = None) -> tuple[float, list[CheckFailure]]:
    """Deepest penetration between collision meshes over the plan's samples.

    Pairs checked: links of different robots; links of one robot that are
    not rigidly joined, not joined by one joint and not already penetrating
    at t = 0 (the start configuration, fixed by the scene); robot links and
    obstacles, the floor and objects; objects with obstacles and each other.
    A robot's hand (the links rigidly attached to its end effector, and
    below) may touch an object while its weight for it is at least 1/4
    within one segment of the sample, so that grasping is not a collision.

    Returns:
        The deepest penetration (m) and one failure per pair and sample
        deeper than :data:`PENETRATION_TOLERANCE`.
    """
    import fcl
    import trimesh

    directory = Path(directory)
    plan: dict[str, Any] = json.loads((directory / "result.json").read_text()) if data is None else data
    data = plan
    times = np.asarray(data["t"])
    horizon = float(data["horizon"])
    segment = horizon / (int(data["nodes"]) - 1)
    bodies: list[_Body] = []
    robots = []
    for robot in data["robots"]:
        robot_bodies, urdf, adjacent = _robot_bodies(robot, directory)
        robots.append((robot, urdf, list(range(len(bodies), len(bodies) + len(robot_bodies))), adjacent))
        bodies.extend(robot_bodies)
    for obj in data["objects"]:
        bodies.append(_Body(f"object:{obj['name']}", obj["name"], _convex(trimesh.creation.box(extents=obj["size"]))))
    for obstacle in data.get("obstacles") or []:
        shape = _convex(trimesh.creation.box(extents=obstacle["size"]))
        bodies.append(_Body(f"obstacle:{obstacle['name']}", obstacle["name"], shape))
    floors = [s for s in data.get("surfaces") or [] if s.get("extent") is None]
    if floors:
        shape = _convex(trimesh.creation.box(extents=[100.0, 100.0, 1.0]))
        bodies.append(_Body("obstacle:floor", "floor", shape))
    objects = [CollisionObjectState(b) for b in bodies]

    def transforms(k: int) -> None:
        for robot, urdf, indices, _ in robots:
            urdf.update_cfg(dict(zip(robot["joint_names"], robot["q"][k], strict=True)))
            frames: dict[str, np.ndarray] = {}
            for n in indices:
                link = bodies[n].name.split("#")[0]
                if link not in frames:
                    frames[link] = urdf.get_transform(link, "world")
                objects[n].set(frames[link])
        for obj in data["objects"]:
            index = next(n for n, b in enumerate(bodies) if b.owner == f"object:{obj['name']}")
            objects[index].set(_pose_matrix(np.asarray(obj["pose"][k])))
        for n, body in enumerate(bodies):
            if body.owner.startswith("obstacle:") and k == 0:
                if body.name == "floor":
                    pose = np.eye(4)
                    pose[2, 3] = floors[0]["height"] - 0.5
                else:
                    obstacle = next(o for o in data["obstacles"] if o["name"] == body.name)
                    pose = _pose_matrix(np.asarray(obstacle["pose"]))
                objects[n].set(pose)

    holds: dict[tuple[str, str], np.ndarray] = {}
    # Within one segment of a sample where the robot holds the object; the
    # samples of a segment stop one sample short of its end node, so the
    # window is one sample spacing wider.
    window = segment + (float(times[1] - times[0]) if len(times) > 1 else 0.0) + 1e-9
    for robot in data["robots"]:
        for obj in data["objects"]:
            held = np.asarray(data["weights"][f"{robot['name']}/{obj['name']}"]) >= HAND_CONTACT_WEIGHT
            near = np.zeros(len(times), dtype=bool)
            for k in np.flatnonzero(held):
                near |= np.abs(times - times[k]) <= window
            holds[(robot["name"], obj["name"])] = near

    robot_adjacency = {robot["name"]: adjacent for robot, _, _, adjacent in robots}
    pairs = []
    for a in range(len(bodies)):
        for b in range(a + 1, len(bodies)):
            ba, bb = bodies[a], bodies[b]
            if ba.owner.startswith("obstacle:") and bb.owner.startswith("obstacle:"):
                continue
            if ba.owner == bb.owner:
                if ba.owner.startswith(("object:", "obstacle:")):
                    continue
                if ba.group == bb.group or bb.group in robot_adjacency[ba.owner].get(ba.group, set()):
                    continue
            pairs.append((a, b))

    request = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)

    def depth(a: int, b: int) -> float:
        result = fcl.CollisionResult()
        if not fcl.collide(objects[a].fcl, objects[b].fcl, request, result):
            return 0.0
        return max((float(c.penetration_depth) for c in result.contacts), default=0.0)

    transforms(0)
    structural = {
        (a, b) for a, b in pairs if bodies[a].owner == bodies[b].owner and depth(a, b) > PENETRATION_TOLERANCE
    }
    structural |= {
        (a, b)
        for a, b in pairs
        if "obstacle:floor" in (bodies[a].owner, bodies[b].owner)
        and not any(bodies[n].owner.startswith("object:") for n in (a, b))
        and depth(a, b) > PENETRATION_TOLERANCE
    }
    worst, failures = 0.0, []
    reported: set[tuple[int, int]] = set()
    for k, t in enumerate(times):
        transforms(k)
        for a, b in pairs:
            if (a, b) in structural:
                continue
            ba, bb = bodies[a], bodies[b]
            robot_body, object_body = (ba, bb) if bb.owner.startswith("object:") else (bb, ba)
            if robot_body.hand and object_body.owner.startswith("object:") and robot_body.owner in robot_adjacency:
                if holds[(robot_body.owner, object_body.name)][k]:
                    continue
            if not objects[a].near(objects[b]):
                continue
            d = depth(a, b)
            worst = max(worst, d)
            if d > PENETRATION_TOLERANCE and (a, b) not in reported:
                reported.add((a, b))
                subject = f"{_label(ba)} / {_label(bb)}"
                failures.append(CheckFailure("collision", subject, float(t), d, PENETRATION_TOLERANCE))
    return worst, failures


def _label(body: _Body) -> str:
    return body.name if body.owner.startswith(("object:", "obstacle:")) else f"{body.owner}.{body.name}"


class CollisionObjectState:
    """An fcl object with a bounding sphere for a cheap first test."""

    def __init__(self, body: _Body):
        import fcl

        shape, vertices = body.shape
        self.fcl = fcl.CollisionObject(shape, fcl.Transform())
        self.local_center = vertices.mean(axis=0)
        self.radius = float(np.max(np.linalg.norm(vertices - self.local_center, axis=1)))
        self.center = self.local_center

    def set(self, pose: np.ndarray) -> None:
        import fcl

        self.fcl.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        self.center = pose[:3, :3] @ self.local_center + pose[:3, 3]

    def near(self, other: CollisionObjectState) -> bool:
        return float(np.linalg.norm(self.center - other.center)) <= self.radius + other.radius
