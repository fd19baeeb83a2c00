"""Collision models of robots, fitted to their URDF collision geometry.

Every link with ``<collision>`` geometry gets one primitive, expressed in the
frame of the chain *body* it moves with (body 0 is the root link, body k + 1
the child of chain joint k; links hanging from fixed joints, or from joints
off the chain taken at zero, belong to the body above them):

* a link whose only collision geometry is a ``<box>`` keeps that box (the
  mobile platform);
* every other link gets the smallest capsule found around the principal axis
  of its collision vertices (meshes, boxes, cylinders and spheres sampled):
  the radius is the largest distance of a vertex from the axis, the end
  points are pulled in as far as every vertex stays inside. The capsule
  contains all the collision vertices.

Self-collision pairs follow the usual rule of MoveIt's setup assistant:
primitives on the same or on adjacent bodies are never checked, nor pairs in
collision at the robot's default rest pose or in at least 95% of 400 random
configurations (structural overlaps such as a shoulder housing and its
upper arm). The fit and the pairs are cached per URDF in the dtamp cache
folder (``dtamp-collision/``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from dtamp import _config
from dtamp._robot import RobotModel, random_configurations, resolve_mesh_filename
from dtamp._rotations import matrix_to_pose_np, rpy_to_matrix_np

__all__ = ["CollisionModel", "collision_model"]

_FIT_VERSION = 4
#: Random configurations used to find self-collision pairs that always collide.
_SELF_SAMPLES = 400
#: Pairs closer than this at the rest pose (or in 95% of the samples) are
#: not checked: it is the default ``collision.margin``.
_SELF_MARGIN = 0.01


@dataclasses.dataclass(frozen=True, eq=False)
class CollisionModel:
    """Primitives of one robot, attached to the bodies of its chain.

    Attributes:
        capsule_link: URDF link of each capsule.
        capsule_body: Chain body of each capsule.
        capsule_a, capsule_b: [C, 3] end points in the body frame.
        capsule_radius: [C] radii.
        capsule_in_link: [C, 2, 3] end points in the link's own frame.
        box_link, box_body: As for capsules.
        box_rotation: [B, 3, 3], box_center: [B, 3] pose in the body frame.
        box_half: [B, 3] half extents.
        box_in_link: [B, 4, 4] pose in the link's own frame.
        self_pairs: Pairs of primitive ids checked against each other; a
            primitive id is ``("capsule", k)`` or ``("box", k)``.
    """

    capsule_link: tuple[str, ...]
    capsule_body: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_radius: np.ndarray
    capsule_in_link: np.ndarray
    box_link: tuple[str, ...]
    box_body: np.ndarray
    box_rotation: np.ndarray
    box_center: np.ndarray
    box_half: np.ndarray
    box_in_link: np.ndarray
    self_pairs: tuple[tuple[tuple[str, int], tuple[str, int]], ...]

    def digest(self) -> str:
        """Hash of the primitives as the kernels use them (bodies, poses, sizes, self pairs).

        Part of the compiled kernels' cache key: the capsules' end points and
        the boxes' poses are baked into the robots' world geometry, and a URDF
        edited in place (another collision mesh, the same chain) must not load
        kernels of the old fit.
        """
        digest = hashlib.sha256(repr((self.capsule_link, self.box_link, self.self_pairs)).encode())
        for array in (
            self.capsule_body,
            self.capsule_a,
            self.capsule_b,
            self.capsule_radius,
            self.box_body,
            self.box_rotation,
            self.box_center,
            self.box_half,
        ):
            digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
        return digest.hexdigest()[:16]

    @property
    def primitives(self) -> list[tuple[str, int]]:
        """Every primitive id, capsules first."""
        return [("capsule", k) for k in range(len(self.capsule_link))] + [("box", k) for k in range(len(self.box_link))]

    def body_of(self, prim: tuple[str, int]) -> int:
        """The chain body a primitive moves with."""
        kind, k = prim
        return int(self.capsule_body[k] if kind == "capsule" else self.box_body[k])

    def bound(self, prim: tuple[str, int], body_reach: np.ndarray) -> float:
        """Upper bound on the distance of any point of the primitive from the root."""
        kind, k = prim
        if kind == "capsule":
            extent = max(np.linalg.norm(self.capsule_a[k]), np.linalg.norm(self.capsule_b[k])) + self.capsule_radius[k]
            return float(body_reach[self.capsule_body[k]] + extent)
        extent = np.linalg.norm(self.box_center[k]) + np.linalg.norm(self.box_half[k])
        return float(body_reach[self.box_body[k]] + extent)

    def world(self, frames: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
        """World geometry (NumPy) for the body frames of :meth:`RobotModel.body_frames`."""
        rot = np.stack([np.asarray(r) for r, _ in frames])
        pos = np.stack([np.asarray(p) for _, p in frames])
        cb, bb = self.capsule_body, self.box_body
        return {
            "a": np.einsum("kij,kj->ki", rot[cb], self.capsule_a) + pos[cb],
            "b": np.einsum("kij,kj->ki", rot[cb], self.capsule_b) + pos[cb],
            "box_rotation": rot[bb] @ self.box_rotation,
            "box_center": np.einsum("kij,kj->ki", rot[bb], self.box_center) + pos[bb],
        }

    def to_list(self) -> list[dict]:
        """JSON description in link frames (what ``result.json`` and ``dtamp info`` show)."""
        out: list[dict] = []
        for k, link in enumerate(self.capsule_link):
            a, b = self.capsule_in_link[k]
            out.append({"link": link, "radius": float(self.capsule_radius[k]), "a": a.tolist(), "b": b.tolist()})
        for k, link in enumerate(self.box_link):
            pose = self.box_in_link[k]
            out.append({"link": link, "box": {"size": (2 * self.box_half[k]).tolist(), "pose": _pose7(pose)}})
        return out


def _pose7(matrix: np.ndarray) -> list[float]:
    return matrix_to_pose_np(matrix).tolist()


def _origin(element: ET.Element | None) -> np.ndarray:
    out = np.eye(4)
    if element is None:
        return out
    out[:3, :3] = rpy_to_matrix_np(np.array([float(v) for v in element.get("rpy", "0 0 0").split()]))
    out[:3, 3] = [float(v) for v in element.get("xyz", "0 0 0").split()]
    return out


def _geometry_points(geometry: ET.Element, urdf_dir: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices of one collision geometry in its own frame; the half extents if it is a box."""
    child = next(iter(geometry), None)
    if child is None:
        return np.zeros((0, 3)), None
    if child.tag == "box":
        half = 0.5 * np.array([float(v) for v in child.get("size", "0 0 0").split()])
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        return corners, half
    if child.tag == "sphere":
        r = float(child.get("radius", "0"))
        return _sphere_points(r), None
    if child.tag == "cylinder":
        r, length = float(child.get("radius", "0")), float(child.get("length", "0"))
        angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        ring = np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1)
        return np.concatenate([np.column_stack([ring, np.full(32, z)]) for z in (-0.5 * length, 0.5 * length)]), None
    if child.tag == "mesh":
        import trimesh

        path = resolve_mesh_filename(child.get("filename", ""), urdf_dir)
        scale = np.array([float(v) for v in child.get("scale", "1 1 1").split()])
        mesh: Any = trimesh.load(str(path), force="mesh")
        return np.asarray(mesh.vertices, dtype=float) * scale, None
    return np.zeros((0, 3)), None


def _sphere_points(radius: float) -> np.ndarray:
    golden = np.pi * (3.0 - np.sqrt(5.0))
    k = np.arange(64)
    z = 1 - 2 * (k + 0.5) / 64
    rho = np.sqrt(1 - z * z)
    return radius * np.column_stack([rho * np.cos(golden * k), rho * np.sin(golden * k), z])


def fit_capsule(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule containing ``points``: end points and radius."""
    center = points.mean(axis=0)
    if len(points) < 2:
        return center, center, 0.0
    _, _, vt = np.linalg.svd(points - center, full_matrices=False)
    axis = vt[0]
    # Centre the axis in the cross-section: the middle of the bounding
    # rectangle of the points projected on the plane normal to the axis.
    perp = vt[1:3]
    across = (points - center) @ perp.T
    center = center + perp.T @ (0.5 * (across.min(axis=0) + across.max(axis=0)))
    s = (points - center) @ axis
    d = np.linalg.norm(points - center - s[:, None] * axis, axis=1)
    radius = float(d.max())
    slack = np.sqrt(np.maximum(radius**2 - d**2, 0.0))
    hi = float(np.max(s - slack))
    lo = float(np.min(s + slack))
    if lo > hi:
        lo = hi = 0.5 * (lo + hi)
    return center + lo * axis, center + hi * axis, radius


def _chain_bodies(root: ET.Element, model: RobotModel) -> tuple[dict[str, tuple[int, np.ndarray]], list[str]]:
    """Each link's chain body and its pose in that body's frame (chain joints at zero)."""
    joints = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
    body_links = [model.root_link]
    by_name = {j.get("name"): j for j in root.findall("joint")}
    for name in model.joint_names:
        body_links.append(by_name[name].find("child").get("link"))  # type: ignore[union-attr]
    body_index = {link: k for k, link in enumerate(body_links)}
    result: dict[str, tuple[int, np.ndarray]] = {}
    for link in root.findall("link"):
        name = link.get("name", "")
        transform = np.eye(4)
        current = name
        while current not in body_index and current in joints:
            joint = joints[current]
            transform = _origin(joint.find("origin")) @ transform
            current = joint.find("parent").get("link")  # type: ignore[union-attr]
        if current in body_index:
            result[name] = (body_index[current], transform)
    return result, body_links


def _fit(model: RobotModel) -> dict:
    root = ET.parse(model.urdf_path).getroot()
    urdf_dir = model.urdf_path.parent
    bodies, _ = _chain_bodies(root, model)
    capsules, boxes = [], []
    for link in root.findall("link"):
        name = link.get("name", "")
        if name not in bodies:
            continue
        body, link_in_body = bodies[name]
        elements = link.findall("collision")
        if not elements:
            continue
        parts = []
        for element in elements:
            geometry = element.find("geometry")
            if geometry is None:
                continue
            points, half = _geometry_points(geometry, urdf_dir)
            parts.append((_origin(element.find("origin")), points, half))
        if len(parts) == 1 and parts[0][2] is not None:
            origin, _, half = parts[0]
            boxes.append(
                {
                    "link": name,
                    "body": body,
                    "in_body": (link_in_body @ origin).tolist(),
                    "in_link": origin.tolist(),
                    "half": half.tolist(),
                }
            )
            continue
        points = np.concatenate([(o[:3, :3] @ p.T).T + o[:3, 3] for o, p, _ in parts if len(p)], axis=0)
        a, b, radius = fit_capsule(points)
        rot, shift = link_in_body[:3, :3], link_in_body[:3, 3]
        capsules.append(
            {
                "link": name,
                "body": body,
                "a": (rot @ a + shift).tolist(),
                "b": (rot @ b + shift).tolist(),
                "radius": radius,
                "in_link": [a.tolist(), b.tolist()],
            }
        )
    if model.gripper_capsule is not None:
        # The gripper hangs from the flange: its capsule in the flange body.
        flange_body, flange_in_body = bodies[model.flange_link]
        radius, z0, z1 = model.gripper_capsule
        ee = flange_in_body @ model.ee_offset
        ends = [ee[:3, :3] @ np.array([0.0, 0.0, z]) + ee[:3, 3] for z in (z0, z1)]
        capsules.append(
            {
                "link": "dtamp_gripper",
                "body": flange_body,
                "a": ends[0].tolist(),
                "b": ends[1].tolist(),
                "radius": float(radius),
                "in_link": [[0.0, 0.0, z0], [0.0, 0.0, z1]],
            }
        )
    # Drop token geometry (ur_description's 1 cm ee_link cube): it guards nothing.
    capsules = [c for c in capsules if c["radius"] + 0.5 * np.linalg.norm(np.subtract(c["a"], c["b"])) >= 0.01]
    boxes = [b for b in boxes if np.linalg.norm(b["half"]) >= 0.01]
    return {"capsules": capsules, "boxes": boxes}


def _build(model: RobotModel, fit: dict, self_pairs: list | None) -> CollisionModel:
    caps, boxes = fit["capsules"], fit["boxes"]
    in_body = np.array([b["in_body"] for b in boxes]).reshape(-1, 4, 4)
    cm = CollisionModel(
        capsule_link=tuple(c["link"] for c in caps),
        capsule_body=np.array([c["body"] for c in caps], dtype=int),
        capsule_a=np.array([c["a"] for c in caps]).reshape(-1, 3),
        capsule_b=np.array([c["b"] for c in caps]).reshape(-1, 3),
        capsule_radius=np.array([c["radius"] for c in caps]),
        capsule_in_link=np.array([c["in_link"] for c in caps]).reshape(-1, 2, 3),
        box_link=tuple(b["link"] for b in boxes),
        box_body=np.array([b["body"] for b in boxes], dtype=int),
        box_rotation=in_body[:, :3, :3],
        box_center=in_body[:, :3, 3],
        box_half=np.array([b["half"] for b in boxes]).reshape(-1, 3),
        box_in_link=np.array([b["in_link"] for b in boxes]).reshape(-1, 4, 4),
        self_pairs=(),
    )
    if self_pairs is None:
        self_pairs = _select_self_pairs(model, cm)
    pairs = tuple((tuple(p), tuple(q)) for p, q in self_pairs)
    return dataclasses.replace(cm, self_pairs=pairs)  # type: ignore[arg-type]


def primitive_distance_np(geom1: dict, p1: tuple[str, int], geom2: dict, p2: tuple[str, int], cm1, cm2) -> float:
    """Approximate signed distance between two world primitives (NumPy, for pruning and tests)."""
    pts1, r1 = _primitive_samples(geom1, p1, cm1)
    pts2, r2 = _primitive_samples(geom2, p2, cm2)
    if p2[0] == "box":
        rot, center, half = geom2["box_rotation"][p2[1]], geom2["box_center"][p2[1]], cm2.box_half[p2[1]]
        return float(np.min(point_box_distance_np(pts1, rot, center, half)) - r1)
    if p1[0] == "box":
        rot, center, half = geom1["box_rotation"][p1[1]], geom1["box_center"][p1[1]], cm1.box_half[p1[1]]
        return float(np.min(point_box_distance_np(pts2, rot, center, half)) - r2)
    return float(np.min(np.linalg.norm(pts1[:, None] - pts2[None], axis=-1)) - r1 - r2)


def _primitive_samples(geom: dict, prim: tuple[str, int], cm: CollisionModel) -> tuple[np.ndarray, float]:
    kind, k = prim
    if kind == "capsule":
        t = np.linspace(0.0, 1.0, 24)[:, None]
        return geom["a"][k] + t * (geom["b"][k] - geom["a"][k]), float(cm.capsule_radius[k])
    grid = np.linspace(-1.0, 1.0, 5)
    local = np.array([[x, y, z] for x in grid for y in grid for z in grid]) * cm.box_half[k]
    return local @ geom["box_rotation"][k].T + geom["box_center"][k], 0.0


def point_box_distance_np(points: np.ndarray, rotation: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distances of points to a box (NumPy)."""
    local = (points - center) @ rotation
    q = np.abs(local) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _select_self_pairs(model: RobotModel, cm: CollisionModel) -> list:
    prims = cm.primitives
    candidates = [(p, q) for a, p in enumerate(prims) for q in prims[a + 1 :] if abs(cm.body_of(p) - cm.body_of(q)) > 1]
    if not candidates:
        return []
    mount = np.eye(4)
    configs = [model.default_rest, *random_configurations(model, _SELF_SAMPLES)]
    hits = np.zeros(len(candidates))
    at_rest = np.zeros(len(candidates), bool)
    for c, q in enumerate(configs):
        geom = cm.world(model.body_frames(q, mount, xp=np))
        for k, (p1, p2) in enumerate(candidates):
            colliding = primitive_distance_np(geom, p1, geom, p2, cm, cm) < _SELF_MARGIN
            if c == 0:
                at_rest[k] = colliding
            else:
                hits[k] += colliding
    keep = (~at_rest) & (hits < 0.95 * _SELF_SAMPLES)
    return [list(map(list, pair)) for pair, k in zip(candidates, keep, strict=True) if k]


_MEMORY: dict[tuple, CollisionModel] = {}


_MESHES: dict[tuple[str, str], list[Path]] = {}


def _collision_meshes(model: RobotModel, text: bytes) -> list[Path]:
    """The mesh files the URDF's collision elements reference (parsed once per URDF text)."""
    memo = (str(model.urdf_path), hashlib.sha256(text).hexdigest())
    if memo not in _MESHES:
        root = ET.fromstring(text)
        names = [m.get("filename", "") for m in root.iterfind("link/collision/geometry/mesh")]
        _MESHES[memo] = [resolve_mesh_filename(n, model.urdf_path.parent) for n in names]
    return _MESHES[memo]


def _fit_key(model: RobotModel, text: bytes) -> str:
    """What a fit depends on: the URDF, the collision meshes it reads (by size and
    modification time, so that an edited mesh is fitted again), the chain's ends,
    the gripper capsule and the end-effector offset it hangs from, the rest pose
    and this module's code."""
    meshes = []
    for path in _collision_meshes(model, text):
        try:
            stat = path.stat()
            meshes.append((str(path), stat.st_size, stat.st_mtime_ns))
        except OSError:
            meshes.append((str(path), None, None))
    described = (
        model.root_link,
        model.flange_link,
        model.joint_names,
        model.gripper_capsule,
        np.asarray(model.ee_offset).round(12).tolist(),
        # Self pairs that collide at the rest pose are dropped.
        np.asarray(model.default_rest).round(12).tolist(),
        meshes,
        _FIT_VERSION,
    )
    # The fitting code itself, as the parsed-model cache keys by its module.
    return hashlib.sha256(text + repr(described).encode() + Path(__file__).read_bytes()).hexdigest()[:24]


def collision_model(model: RobotModel) -> CollisionModel:
    """The fitted collision model of a robot (cached in memory and on disk, see :func:`_fit_key`)."""
    text = model.urdf_path.read_bytes()
    key = _fit_key(model, text)
    memo = (str(model.urdf_path), key)
    if memo in _MEMORY:
        return _MEMORY[memo]
    cache = _config.cache_dir()
    path = cache / "dtamp-collision" / f"{model.name}-{key}.json" if cache is not None else None
    stored = None
    if path is not None and path.is_file():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            stored = None
    if stored is not None:
        result = _build(model, stored["fit"], stored["self_pairs"])
    else:
        fit = _fit(model)
        result = _build(model, fit, None)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp")
                tmp.write_text(json.dumps({"fit": fit, "self_pairs": [list(map(list, p)) for p in result.self_pairs]}))
                tmp.replace(path)
            except OSError:
                pass
    _MEMORY[memo] = result
    return result


def describe(model: RobotModel) -> str:
    """Human-readable summary for ``dtamp info``."""
    cm = collision_model(model)
    lines = []
    for k, link in enumerate(cm.capsule_link):
        a, b = cm.capsule_in_link[k]
        length = float(np.linalg.norm(b - a))
        lines.append(f"    capsule {link:<28} radius {cm.capsule_radius[k]:.3f} m, length {length:.3f} m")
    for k, link in enumerate(cm.box_link):
        size = " x ".join(f"{v:.3f}" for v in 2 * cm.box_half[k])
        lines.append(f"    box     {link:<28} {size} m")
    lines.append(f"    {len(cm.self_pairs)} self-collision pairs")
    return "\n".join(lines)


def robot_obstacle_penetration(model: RobotModel, mount: np.ndarray, q: np.ndarray, obstacle) -> tuple[float, str]:
    """Deepest penetration (m, 0 if none) of a robot at ``q`` into a box obstacle, and the link."""
    cm = collision_model(model)
    geom = cm.world(model.body_frames(q, mount, xp=np))
    box = {"box_rotation": obstacle.pose.rotation[None], "box_center": obstacle.pose.position[None]}
    holder = dataclasses.replace(cm, box_half=obstacle.half[None])
    worst, link = 0.0, ""
    for prim in cm.primitives:
        d = primitive_distance_np(geom, prim, box, ("box", 0), cm, holder)
        if -d > worst:
            worst = -d
            link = cm.capsule_link[prim[1]] if prim[0] == "capsule" else cm.box_link[prim[1]]
    return worst, link
