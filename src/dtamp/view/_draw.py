"""Draw a plan into a viser scene and move it to any time.

One :class:`PlanScene` serves the live viewer (``dtamp view``), the live
progress of ``dtamp solve --view`` and the static replay (``dtamp
export-html``, which records the same scene updates frame by frame).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from dtamp.resultfile import Kinematics, PlanFile, ResultFileError, matrix_to_quat, pose_to_matrix

__all__ = [
    "CAMERA_FOV",
    "OBJECT_COLORS",
    "ROBOT_COLORS",
    "PlanScene",
    "default_camera",
    "new_server",
    "object_color",
    "robot_color",
    "stop_server",
]

#: Robot mesh colours (RGB 0-255), by robot index: saturated and far apart in hue.
ROBOT_COLORS: tuple[tuple[int, int, int], ...] = (
    (40, 100, 230),  # blue
    (20, 170, 70),  # green
    (150, 60, 210),  # purple
    (0, 170, 190),  # teal
    (190, 160, 0),  # olive
)
#: Object colours, by object index.
OBJECT_COLORS: tuple[tuple[int, int, int], ...] = (
    (255, 80, 0),  # orange
    (235, 0, 130),  # magenta
    (255, 200, 0),  # yellow
    (210, 20, 20),  # red
)
OBSTACLE_COLOR = (120, 110, 100)
TABLE_COLOR = (185, 170, 150)
CAPSULE_COLOR = (255, 40, 40)
#: Finger gap (m) when the gripper holds nothing it knows of, and how much wider it opens.
DEFAULT_GRIP = 0.06
OPEN_EXTRA = 0.05
#: Strength of the image-based ambient light (viser's default is 1).
ENVIRONMENT_INTENSITY = 0.35
#: Vertical field of view of the initial camera (rad).
CAMERA_FOV = math.radians(50.0)


def new_server(host: str, port: int) -> Any:
    """A ``viser.ViserServer`` on ``host:port`` (the next free port if taken), without its banner."""
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host=host, port=port, label="dtamp", verbose=False)


def stop_server(server: Any) -> None:
    """Stop a server made by :func:`new_server`, quietly."""
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def robot_color(index: int) -> tuple[int, int, int]:
    """Colour of the robot at ``index`` in ``robots``."""
    return ROBOT_COLORS[index % len(ROBOT_COLORS)]


def object_color(index: int) -> tuple[int, int, int]:
    """Colour of the object at ``index`` in ``objects``."""
    return OBJECT_COLORS[index % len(OBJECT_COLORS)]


def _darker(color: tuple[int, int, int], factor: float = 0.6) -> tuple[int, int, int]:
    r, g, b = color
    return int(r * factor), int(g * factor), int(b * factor)


@functools.lru_cache(maxsize=64)
def _load_mesh(filename: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of a mesh file (None if it cannot be read)."""
    import trimesh

    try:
        mesh = trimesh.load(filename, force="mesh")
    except Exception:  # noqa: BLE001 - any unreadable mesh is skipped, not fatal
        return None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return None
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64)


def link_visuals(kin: Kinematics, missing: list[str] | None = None) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Link name -> visual meshes (vertices in the link frame, faces) of a parsed URDF.

    Mesh files that cannot be read are skipped and, if ``missing`` is given,
    appended to it.
    """
    import trimesh

    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for link in kin.urdf.robot.links:
        for visual in link.visuals:
            geometry = visual.geometry
            mesh: tuple[np.ndarray, np.ndarray] | None = None
            if geometry is None:
                continue
            if geometry.mesh is not None and geometry.mesh.filename:
                loaded = _load_mesh(str(geometry.mesh.filename))
                if loaded is None and missing is not None:
                    missing.append(str(geometry.mesh.filename))
                if loaded is not None:
                    scale = 1.0 if geometry.mesh.scale is None else np.asarray(geometry.mesh.scale, dtype=float)
                    mesh = (loaded[0] * scale, loaded[1])
            elif geometry.box is not None:
                prim = trimesh.creation.box(extents=np.asarray(geometry.box.size, dtype=float))
                mesh = (np.asarray(prim.vertices), np.asarray(prim.faces))
            elif geometry.cylinder is not None:
                prim = trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length)
                mesh = (np.asarray(prim.vertices), np.asarray(prim.faces))
            elif geometry.sphere is not None:
                prim = trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)
                mesh = (np.asarray(prim.vertices), np.asarray(prim.faces))
            if mesh is None:
                continue
            origin = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=float)
            vertices = mesh[0] @ origin[:3, :3].T + origin[:3, 3]
            out.setdefault(link.name, []).append((vertices, mesh[1]))
    return out


def capsule_mesh(a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A capsule (sphere when ``a == b``) between points ``a`` and ``b``, as vertices and faces."""
    import trimesh

    axis = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        prim = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        return np.asarray(prim.vertices) + a, np.asarray(prim.faces)
    prim = trimesh.creation.capsule(height=length, radius=radius, count=[12, 12])
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z], axis=1)
    return np.asarray(prim.vertices) @ rot.T + 0.5 * (np.asarray(a) + np.asarray(b)), np.asarray(prim.faces)


def box_edges(size: np.ndarray) -> np.ndarray:
    """[12, 2, 3] edges of a box of ``size`` centred at the origin."""
    half = 0.5 * np.asarray(size, dtype=float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float) * half
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(corners[i] != corners[j]) == 1:
                edges.append([corners[i], corners[j]])
    return np.asarray(edges)


def scene_bounds(plan: PlanFile) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box around mounts, objects' start/goal and end-effector paths."""
    points = [r.mount[:3] for r in plan.robots]
    points += [o.start[:3] for o in plan.objects] + [o.goal[:3] for o in plan.objects]
    points += [p for r in plan.robots for p in r.ee_pose[:, :3]]
    points += [o.pose[:3] for o in plan.obstacles]
    pts = np.asarray(points) if points else np.zeros((1, 3))
    return pts.min(axis=0), pts.max(axis=0)


def default_camera(plan: PlanFile, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at point that frame the whole scene from the front (-y), above.

    ``shift`` moves the camera right by that fraction of the scene's width, so
    the scene sits left of a control panel on the right.
    """
    lo, hi = scene_bounds(plan)
    center = 0.5 * (lo + hi)
    center[2] = max(0.3, center[2])
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
    center[0] += shift * span
    return center + np.array([0.0, -0.9 * span - 0.5, 0.55 * span + 0.5]), center


def set_initial_camera(server: Any, plan: PlanFile, shift: float = 0.0) -> None:
    """Initial camera of every client: :func:`default_camera`, z up, :data:`CAMERA_FOV`."""
    position, look_at = default_camera(plan, shift)
    server.initial_camera.position = tuple(float(v) for v in position)
    server.initial_camera.look_at = tuple(float(v) for v in look_at)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.fov = CAMERA_FOV


@dataclasses.dataclass
class _RobotNodes:
    kin: Kinematics
    frames: dict[str, Any]
    fingers: list[Any]
    capsules: list[Any]
    grip: dict[str, float]  # object -> closed finger gap


class PlanScene:
    """The 3D scene of a plan in a viser server, movable in time.

    Args:
        server: A ``viser.ViserServer``.
        plan: The plan to draw.
    """

    def __init__(self, server: Any, plan: PlanFile):
        self.server = server
        self.plan = plan
        self.time = 0.0
        self.show_collision = False
        #: Mesh files of the URDFs that could not be read (those links are not drawn).
        self.missing_meshes: list[str] = []
        self._robots: list[_RobotNodes] = []
        self._objects: list[Any] = []
        self._build()

    # ----------------------------------------------------------------- building

    def _build(self) -> None:
        scene = self.server.scene
        plan = self.plan
        scene.set_up_direction("+z")
        self.configure_lighting()
        lo, hi = scene_bounds(plan)
        center = 0.5 * (lo + hi)
        size = float(max(hi[0] - lo[0], hi[1] - lo[1]) + 1.2)
        for s, surface in enumerate(plan.surfaces):
            height = float(surface.get("height", 0.0))
            if surface.get("center") is None or surface.get("extent") is None:
                scene.add_grid(
                    f"/surfaces/{s}",
                    width=size,
                    height=size,
                    cell_size=0.1,
                    section_size=0.5,
                    position=(float(center[0]), float(center[1]), height - 1e-3),
                    plane_color=(245, 245, 245),
                    plane_opacity=0.6,
                )
            else:
                cx, cy = surface["center"]
                ex, ey = surface["extent"]
                scene.add_box(
                    f"/surfaces/{s}",
                    dimensions=(float(ex), float(ey), 0.02),
                    color=TABLE_COLOR,
                    position=(float(cx), float(cy), height - 0.01),
                )
        for o, obstacle in enumerate(plan.obstacles):
            mat = pose_to_matrix(obstacle.pose)
            scene.add_box(
                f"/obstacles/{o}",
                dimensions=tuple(float(v) for v in obstacle.size),
                color=OBSTACLE_COLOR,
                opacity=0.85,
                wxyz=tuple(matrix_to_quat(mat[:3, :3])),
                position=tuple(mat[:3, 3]),
            )
        for j, obj in enumerate(plan.objects):
            color = object_color(j)
            goal = pose_to_matrix(obj.goal)
            scene.add_line_segments(
                f"/goals/{obj.name}",
                points=box_edges(obj.size),
                colors=color,
                thickness=2.5,
                thickness_units="screen",
                wxyz=tuple(matrix_to_quat(goal[:3, :3])),
                position=tuple(goal[:3, 3]),
            )
            self._objects.append(
                scene.add_box(f"/objects/{obj.name}", dimensions=tuple(float(v) for v in obj.size), color=color)
            )
        for i, robot in enumerate(plan.robots):
            self._robots.append(self._build_robot(i, robot))

    def _build_robot(self, index: int, robot: Any) -> _RobotNodes:
        scene = self.server.scene
        if robot.urdf is None:
            raise ResultFileError(f"{self.plan.folder / 'result.json'}: field robots[{index}].urdf: null (no URDF)")
        kin = Kinematics(Path(robot.urdf), robot.joint_names)
        color = robot_color(index)
        base = f"/robots/{robot.name}"
        frames = {link: scene.add_frame(f"{base}/{link}", show_axes=False) for link in kin.links}
        for link, meshes in link_visuals(kin, self.missing_meshes).items():
            for v, (vertices, faces) in enumerate(meshes):
                scene.add_mesh_simple(f"{base}/{link}/visual_{v}", vertices, faces, color=color)
        # A simple parallel gripper at the end effector (z: approach, fingers close along y).
        ee = f"{base}/{robot.ee_link}"
        dark = _darker(color)
        if robot.ee_link in frames:
            scene.add_box(f"{ee}/stem", dimensions=(0.04, 0.04, 0.06), color=dark, position=(0.0, 0.0, -0.12))
            scene.add_box(f"{ee}/palm", dimensions=(0.03, 0.16, 0.025), color=dark, position=(0.0, 0.0, -0.08))
        fingers = [
            scene.add_box(f"{ee}/finger_{side}", dimensions=(0.022, 0.012, 0.08), color=dark)
            for side in ("left", "right")
        ]
        capsules = []
        for c, capsule in enumerate(robot.collision):
            if capsule.link not in frames:
                continue
            vertices, faces = capsule_mesh(capsule.a, capsule.b, capsule.radius)
            capsules.append(
                scene.add_mesh_simple(
                    f"{base}/{capsule.link}/collision_{c}",
                    vertices,
                    faces,
                    color=CAPSULE_COLOR,
                    opacity=0.45,
                    visible=self.show_collision,
                    cast_shadow=False,
                )
            )
        grip = {}
        for obj in self.plan.objects:
            g = self.plan.grasps.get(f"{robot.name}/{obj.name}") or {}
            if "object_in_ee" in g:
                rot = pose_to_matrix(g["object_in_ee"])[:3, :3]
                grip[obj.name] = float(np.abs(rot[1]) @ obj.size)
        return _RobotNodes(kin, frames, fingers, capsules, grip)

    def configure_lighting(self) -> None:
        """Less ambient image light than viser's default, which keeps the colours saturated."""
        self.server.scene.configure_environment_map(environment_intensity=ENVIRONMENT_INTENSITY)

    # ----------------------------------------------------------------- updating

    @property
    def has_collision_model(self) -> bool:
        """Whether result.json carries robot collision capsules."""
        return any(r.capsules for r in self._robots)

    def set_collision_visible(self, visible: bool) -> None:
        """Show or hide the robots' collision capsules."""
        self.show_collision = bool(visible)
        with self.server.atomic():
            for nodes in self._robots:
                for capsule in nodes.capsules:
                    capsule.visible = self.show_collision

    def set_plan(self, plan: PlanFile) -> None:
        """Replace the plan (same robots and objects, e.g. a newer iterate) and redraw."""
        self.plan = plan
        self.set_time(self.time)

    def set_time(self, t: float) -> None:
        """Move robots, grippers and objects to time ``t``."""
        plan = self.plan
        self.time = float(np.clip(t, 0.0, plan.horizon))
        ee_world: dict[str, np.ndarray] = {}
        with self.server.atomic():
            for robot, nodes in zip(plan.robots, self._robots, strict=True):
                q = robot.joints_at([self.time])[0][0]
                poses = nodes.kin.link_poses(q)
                for link, frame in nodes.frames.items():
                    mat = poses[link]
                    frame.wxyz = matrix_to_quat(mat[:3, :3])
                    frame.position = mat[:3, 3]
                if robot.ee_link in poses:
                    ee_world[robot.name] = poses[robot.ee_link]
                held = [o.name for o in plan.objects if plan.holder(o.name, self.time) == robot.name]
                closed = plan.gripper_closed(robot.name, self.time)
                gap = min((nodes.grip.get(name, DEFAULT_GRIP) for name in held), default=DEFAULT_GRIP)
                gap = gap + (0.0 if closed else OPEN_EXTRA)
                for side, finger in zip((1.0, -1.0), nodes.fingers, strict=True):
                    finger.position = (0.0, side * (0.5 * gap + 0.006), -0.03)
            for obj, node in zip(plan.objects, self._objects, strict=True):
                holder = plan.holder(obj.name, self.time)
                in_ee = plan.object_in_ee(holder, obj.name, self.time) if holder in ee_world else None
                if holder is not None and in_ee is not None:
                    mat = ee_world[holder] @ pose_to_matrix(in_ee)
                else:
                    mat = pose_to_matrix(obj.pose_at(self.time))
                node.wxyz = matrix_to_quat(mat[:3, :3])
                node.position = mat[:3, 3]
