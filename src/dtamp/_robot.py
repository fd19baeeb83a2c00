"""Robots: URDF kinematic chains and their forward kinematics in JAX.

A :class:`RobotModel` is the serial chain from the URDF's root link to an
end-effector frame (a flange link plus a fixed gripper offset). Fixed joints
along the chain are folded into the next joint's origin, so forward kinematics
is one small product of transforms that jit, vmap and grad all handle.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from dtamp._rotations import matrix_to_rpy_np, rpy_to_matrix_np

__all__ = [
    "RobotModel",
    "RobotModelError",
    "builtin_robot_models",
    "example_robot_data_dir",
    "load_robot_model",
    "register_robot_model",
]


class RobotModelError(ValueError):
    """A URDF could not be turned into a robot model (message says why)."""


@lru_cache(maxsize=1)
def example_robot_data_dir() -> Path:
    """The ``share/example-robot-data`` folder of the installed PyPI package.

    Found through :mod:`importlib.metadata`, so it works for any install
    location (virtual environments, user installs, wheels in a zip app).
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:  # pragma: no cover
        raise RobotModelError(
            "the Python package 'example-robot-data' is not installed; "
            "run `pip install example-robot-data` to use the built-in robots"
        ) from exc
    for file in dist.files or []:
        parts = Path(str(file)).parts
        # .../share/example-robot-data/robots/... (skip ament_index markers)
        if "example-robot-data" in parts and "robots" in parts:
            idx = parts.index("example-robot-data")
            return Path(str(dist.locate_file(Path(*parts[: idx + 1])))).resolve()
    raise RobotModelError("example-robot-data is installed but has no share/ folder")  # pragma: no cover


def resolve_mesh_filename(filename: str, urdf_dir: Path) -> Path:
    """Resolve a URDF mesh reference (``package://``, ``file://`` or relative)."""
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://") :].partition("/")
        if package == "example-robot-data":
            return example_robot_data_dir() / rest
        # A ROS-style package: look for it among the URDF's ancestors.
        for parent in [urdf_dir, *urdf_dir.parents]:
            if parent.name == package:
                return parent / rest
            if (parent / package).is_dir():
                return parent / package / rest
        return urdf_dir / rest
    if filename.startswith("file://"):
        return Path(filename[len("file://") :])
    path = Path(filename)
    return path if path.is_absolute() else (urdf_dir / path).resolve()


def _origin_matrix(element: ET.Element | None) -> np.ndarray:
    out = np.eye(4)
    if element is None:
        return out
    xyz = [float(v) for v in element.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in element.get("rpy", "0 0 0").split()]
    out[:3, :3] = rpy_to_matrix_np(np.array(rpy))
    out[:3, 3] = xyz
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class RobotModel:
    """A serial kinematic chain from a URDF, ending in an end-effector frame.

    Attributes:
        name: Model name (``ur5``, or the URDF file stem).
        urdf_path: The source URDF.
        root_link: The URDF's root link; the mount pose places it in the world.
        flange_link: The URDF link the gripper is attached to.
        ee_offset: 4x4 transform flange -> end-effector (gripper centre point,
            z pointing out of the gripper along the approach direction).
        joint_names: Actuated joints from root to flange.
        joint_types: ``revolute`` or ``prismatic`` per joint (``continuous``
            is revolute without limits).
        joint_origins: [n, 4, 4] transform from the previous joint's frame to
            this joint's frame at zero position (fixed joints folded in).
        joint_axes: [n, 3] unit joint axes in the joint frame.
        tail: 4x4 from the last joint's frame to the end-effector frame.
        lower: Lower joint limits (``-inf`` where unbounded).
        upper: Upper joint limits (``+inf`` where unbounded).
        default_rest: Rest configuration used when the scene gives none.
        gripper_capsule: ``(radius, z0, z1)``: collision capsule of a gripper
            the URDF lacks, its axis from ``z0`` to ``z1`` along the
            end-effector z axis (m, from the end-effector origin). Written
            into the output URDF as a link ``dtamp_gripper``.
    """

    name: str
    urdf_path: Path
    root_link: str
    flange_link: str
    ee_offset: np.ndarray
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    joint_origins: np.ndarray
    joint_axes: np.ndarray
    tail: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    default_rest: np.ndarray
    gripper_capsule: tuple[float, float, float] | None = None

    @property
    def dof(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    def reach(self) -> float:
        """Upper bound on the distance from the root link to the end effector (m).

        The sum of the lengths of every fixed offset along the chain, gripper
        included; prismatic joints add their largest travel.
        """
        total = float(np.linalg.norm(self.tail[:3, 3]))
        for origin, joint_type, lo, hi in zip(
            self.joint_origins, self.joint_types, self.lower, self.upper, strict=True
        ):
            total += float(np.linalg.norm(origin[:3, 3]))
            if joint_type == "prismatic":
                total += float(max(abs(lo), abs(hi)))
        return total

    def signature(self) -> tuple:
        """Hashable description of the chain; equal chains share compiled code."""
        return (
            self.joint_types,
            self.joint_origins.round(12).tobytes(),
            self.joint_axes.round(12).tobytes(),
            self.tail.round(12).tobytes(),
            # Grouped robots share one set of limit parameters too.
            self.lower.round(12).tobytes(),
            self.upper.round(12).tobytes(),
        )

    def forward_kinematics(self, q: Float[Array, " n"], mount: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
        """World pose of the end-effector frame.

        Args:
            q: Joint positions.
            mount: World pose of the root link.

        Returns:
            The 4x4 homogeneous transform of the end effector in the world.
        """
        rot, pos = self.forward_kinematics_frame(q, mount)
        top = jnp.concatenate([rot, pos[:, None]], axis=1)
        return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)

    def forward_kinematics_frame(
        self, q: Float[Array, " n"] | np.ndarray, mount: Float[Array, "4 4"] | np.ndarray, xp: Any = jnp
    ) -> tuple[Any, Any]:
        """End-effector rotation and position in the world.

        Works on (rotation, position) pairs rather than 4x4 matrices: fewer
        operations to trace, compile and differentiate. ``xp`` is
        ``jax.numpy`` (default) or ``numpy`` (writing results without JAX).
        """
        return self._end_effector(self.body_frames(q, mount, xp)[-1], xp)

    def _end_effector(self, last_body: tuple[Any, Any], xp: Any) -> tuple[Any, Any]:
        rot, pos = last_body
        tail = self.tail
        pos = pos + rot @ xp.asarray(tail[:3, 3])
        if not np.allclose(tail[:3, :3], np.eye(3)):
            rot = rot @ xp.asarray(tail[:3, :3])
        return rot, pos

    def body_frames(
        self, q: Float[Array, " n"] | np.ndarray, mount: Float[Array, "4 4"] | np.ndarray, xp: Any = jnp
    ) -> list[tuple[Any, Any]]:
        """World (rotation, position) of the chain's n + 1 bodies.

        Body 0 is the root link (the mount pose), body k + 1 the child link of
        joint k. Links attached by fixed joints belong to the body above them
        (see :mod:`dtamp._collision_model`).
        """
        return self._chain(q, mount, xp)[0]

    def joint_frames(
        self, q: Float[Array, " n"], mount: Float[Array, "4 4"]
    ) -> tuple[Float[Array, "n 3"], Float[Array, "n 3"], tuple[Any, Any]]:
        """World axis and origin of every joint, and the end-effector frame.

        Joint k turns (or slides) everything after it about its world axis
        through its origin, so these give the Jacobians of points and
        directions fixed to the end effector in closed form
        (:mod:`dtamp.terms._kinematics`) instead of by nested autodiff.
        """
        frames, axes, origins = self._chain(q, mount, jnp)
        return jnp.stack(axes), jnp.stack(origins), self._end_effector(frames[-1], jnp)

    def body_and_joint_frames(
        self, q: Float[Array, " n"], mount: Float[Array, "4 4"]
    ) -> tuple[list[tuple[Any, Any]], Float[Array, "n 3"], Float[Array, "n 3"]]:
        """:meth:`body_frames` with the world axis and origin of every joint (:meth:`joint_frames`)."""
        frames, axes, origins = self._chain(q, mount, jnp)
        return frames, jnp.stack(axes), jnp.stack(origins)

    def _chain(self, q: Any, mount: Any, xp: Any) -> tuple[list[tuple[Any, Any]], list[Any], list[Any]]:
        rot, pos = mount[:3, :3], mount[:3, 3]
        frames, axes, origins = [(rot, pos)], [], []
        for k, joint_type in enumerate(self.joint_types):
            origin = self.joint_origins[k]
            pos = pos + rot @ xp.asarray(origin[:3, 3])
            if not np.allclose(origin[:3, :3], np.eye(3)):
                rot = rot @ xp.asarray(origin[:3, :3])
            axis = self.joint_axes[k]
            axes.append(rot @ xp.asarray(axis))
            origins.append(pos)
            # q[..., k]: one configuration, or (numpy) a batch of them [B, n].
            if joint_type == "prismatic":
                pos = pos + (rot @ xp.asarray(axis)) * q[..., k, None]
            else:
                rot = _rotate_about(rot, axis, q[..., k], xp)
            frames.append((rot, pos))
        return frames, axes, origins

    def workspace_points(self, count: int = 50000, seed: int = 0) -> np.ndarray:
        """[count, 3] end-effector positions, in the root frame, at random joint values.

        Joint values come from :func:`random_configurations` (uniform within
        the limits, a fixed seed, so the result is deterministic). A cloud of reachable points, used to
        tell which robots can reach an object when the association weights
        are initialized (``solver.weight_init: reach``).
        """
        return _workspace_points(self, count, seed)

    def body_reach(self) -> np.ndarray:
        """[n + 1] upper bounds on the distance of each body's origin from the root."""
        out = [0.0]
        for origin, joint_type, lo, hi in zip(
            self.joint_origins, self.joint_types, self.lower, self.upper, strict=True
        ):
            step = float(np.linalg.norm(origin[:3, 3]))
            if joint_type == "prismatic":
                step += float(max(abs(lo), abs(hi)))
            out.append(out[-1] + step)
        return np.array(out)

    def write_urdf(self, path: Path, mount: np.ndarray, ee_link: str) -> None:
        """Write this robot as a standalone URDF.

        The mount pose becomes a fixed joint from a new link ``world`` to the
        root link, the end effector a fixed link ``ee_link`` on the flange,
        and mesh references absolute file paths, so that any URDF library
        reproduces exactly the kinematics the solver used.
        """
        tree = ET.parse(self.urdf_path)
        root = tree.getroot()
        urdf_dir = self.urdf_path.parent
        for mesh in root.iter("mesh"):
            filename = mesh.get("filename")
            if filename:
                mesh.set("filename", str(resolve_mesh_filename(filename, urdf_dir)))
        # Drop transmissions/gazebo tags: they reference nothing we write.
        for tag in ("transmission", "gazebo"):
            for element in list(root.findall(tag)):
                root.remove(element)
        root_link = self.root_link
        if root_link == "world":
            # The URDF already has a root called world (ur_description does):
            # rename it so the mount joint can hang it from our world link.
            root_link = "robot_root"
            for element in root.iter():
                if element.tag in ("link",) and element.get("name") == "world":
                    element.set("name", root_link)
                if element.tag in ("parent", "child") and element.get("link") == "world":
                    element.set("link", root_link)
        root.insert(0, ET.Element("link", {"name": "world"}))
        root.append(_fixed_joint_element("world_to_" + root_link, "world", root_link, mount))
        root.append(ET.Element("link", {"name": ee_link}))
        root.append(
            _fixed_joint_element(self.flange_link + "_to_" + ee_link, self.flange_link, ee_link, self.ee_offset)
        )
        if self.gripper_capsule is not None:
            root.append(_capsule_link("dtamp_gripper", *self.gripper_capsule))
            root.append(_fixed_joint_element(ee_link + "_to_dtamp_gripper", ee_link, "dtamp_gripper", np.eye(4)))
        ET.indent(tree)
        path.parent.mkdir(parents=True, exist_ok=True)
        tree.write(path, encoding="unicode", xml_declaration=True)


def _capsule_link(name: str, radius: float, z0: float, z1: float) -> ET.Element:
    """A link whose geometry is a capsule along z: a cylinder and two spheres."""
    link = ET.Element("link", {"name": name})
    parts = [
        ("cylinder", {"radius": repr(radius), "length": repr(abs(z1 - z0))}, 0.5 * (z0 + z1)),
        ("sphere", {"radius": repr(radius)}, z0),
        ("sphere", {"radius": repr(radius)}, z1),
    ]
    for tag in ("visual", "collision"):
        for shape, attributes, z in parts:
            element = ET.SubElement(link, tag)
            ET.SubElement(element, "origin", {"xyz": f"0 0 {z!r}", "rpy": "0 0 0"})
            geometry = ET.SubElement(element, "geometry")
            ET.SubElement(geometry, shape, attributes)
    return link


def _fixed_joint_element(name: str, parent: str, child: str, transform: np.ndarray) -> ET.Element:
    joint = ET.Element("joint", {"name": name, "type": "fixed"})
    ET.SubElement(joint, "parent", {"link": parent})
    ET.SubElement(joint, "child", {"link": child})
    rpy = matrix_to_rpy_np(transform[:3, :3])
    ET.SubElement(
        joint,
        "origin",
        {
            "xyz": " ".join(repr(float(v)) for v in transform[:3, 3]),
            "rpy": " ".join(repr(float(v)) for v in rpy),
        },
    )
    return joint


def _rotate_about(rot: Any, axis: np.ndarray, angle: Any, xp: Any = jnp) -> Any:
    """``rot @ R(axis, angle)`` for a constant unit axis (Rodrigues, constant K)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    angle = angle[..., None, None]
    return rot @ (xp.asarray(np.eye(3)) + xp.sin(angle) * xp.asarray(k) + (1.0 - xp.cos(angle)) * xp.asarray(k @ k))


def random_configurations(model: RobotModel, count: int, seed: int = 0) -> np.ndarray:
    """[count, dof] joint values drawn uniformly within the limits (continuous joints: +-pi)."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.lower), model.lower, -np.pi)
    hi = np.where(np.isfinite(model.upper), model.upper, np.pi)
    return lo + (hi - lo) * rng.random((count, model.dof))


@lru_cache(maxsize=32)
def _workspace_points(model: RobotModel, count: int, seed: int) -> np.ndarray:
    q = random_configurations(model, count, seed)
    _, position = model.forward_kinematics_frame(q, np.eye(4), xp=np)
    position = np.asarray(position)
    position.setflags(write=False)
    return position


def load_robot_model(
    urdf_path: str | Path,
    flange_link: str,
    ee_offset: np.ndarray | None = None,
    name: str | None = None,
    default_rest: np.ndarray | None = None,
    gripper_capsule: tuple[float, float, float] | None = None,
) -> RobotModel:
    """Build a :class:`RobotModel` from a URDF file.

    The URDF is checked with yourdfpy (so a malformed file fails here, with
    its reason) and the chain root -> ``flange_link`` extracted.

    Args:
        urdf_path: The URDF file.
        flange_link: Link the gripper is attached to.
        ee_offset: 4x4 flange -> end-effector transform (identity if None).
        name: Model name; defaults to the file stem.
        default_rest: Rest configuration; defaults to the joint-range midpoint
            (zero for unbounded joints).
        gripper_capsule: Collision capsule of a gripper missing from the URDF
            (see :class:`RobotModel`).

    Raises:
        RobotModelError: The file is missing or malformed, the link is
            unknown, or the chain has joints dtamp does not support.
    """
    path = Path(urdf_path).expanduser().resolve()
    if not path.is_file():
        raise RobotModelError(f"URDF file not found: {path}")
    # Parsed chains are cached by the file's bytes and the arguments, so a
    # later process skips importing yourdfpy and trimesh (about a second).
    key = _model_cache_key(path, flange_link, ee_offset, name, default_rest, gripper_capsule)
    cached = _read_cached_model(key, path)
    if cached is not None:
        return cached
    model = _parse_robot_model(path, flange_link, ee_offset, name, default_rest, gripper_capsule)
    _write_cached_model(key, model)
    return model


def _model_cache_key(path: Path, *arguments: Any) -> str:
    import hashlib

    digest = hashlib.sha256(path.read_bytes())
    digest.update(repr([str(path), *(np.asarray(a).tolist() if a is not None else None for a in arguments)]).encode())
    digest.update(Path(__file__).read_bytes())
    return digest.hexdigest()[:32]


def _model_cache_file(key: str) -> Path | None:
    from dtamp import _config

    folder = _config.cache_dir()
    return None if folder is None else folder / "dtamp-models" / f"{key}.json"


def _read_cached_model(key: str, path: Path) -> RobotModel | None:
    file = _model_cache_file(key)
    if file is None or not file.is_file():
        return None
    try:
        doc = json.loads(file.read_text())
        return RobotModel(
            name=doc["name"],
            urdf_path=path,
            root_link=doc["root_link"],
            flange_link=doc["flange_link"],
            ee_offset=np.array(doc["ee_offset"], dtype=float),
            joint_names=tuple(doc["joint_names"]),
            joint_types=tuple(doc["joint_types"]),
            joint_origins=np.array(doc["joint_origins"], dtype=float).reshape(-1, 4, 4),
            joint_axes=np.array(doc["joint_axes"], dtype=float).reshape(-1, 3),
            tail=np.array(doc["tail"], dtype=float),
            lower=np.array(doc["lower"], dtype=float),
            upper=np.array(doc["upper"], dtype=float),
            default_rest=np.array(doc["default_rest"], dtype=float),
            gripper_capsule=tuple(doc["gripper_capsule"]) if doc["gripper_capsule"] is not None else None,
        )
    except (OSError, ValueError, KeyError, TypeError):  # a broken entry is parsed again
        return None


def _write_cached_model(key: str, model: RobotModel) -> None:
    file = _model_cache_file(key)
    if file is None:
        return
    doc = {
        "name": model.name,
        "root_link": model.root_link,
        "flange_link": model.flange_link,
        "ee_offset": model.ee_offset.tolist(),
        "joint_names": list(model.joint_names),
        "joint_types": list(model.joint_types),
        "joint_origins": model.joint_origins.tolist(),
        "joint_axes": model.joint_axes.tolist(),
        "tail": model.tail.tolist(),
        "lower": model.lower.tolist(),
        "upper": model.upper.tolist(),
        "default_rest": model.default_rest.tolist(),
        "gripper_capsule": list(model.gripper_capsule) if model.gripper_capsule is not None else None,
    }
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp = file.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc))
        tmp.replace(file)
    except OSError:  # a read-only cache only costs time
        pass


def _parse_robot_model(
    path: Path,
    flange_link: str,
    ee_offset: np.ndarray | None,
    name: str | None,
    default_rest: np.ndarray | None,
    gripper_capsule: tuple[float, float, float] | None,
) -> RobotModel:
    import yourdfpy  # local: heavy import, only needed while parsing

    try:
        urdf = yourdfpy.URDF.load(
            str(path),
            build_scene_graph=False,
            load_meshes=False,
            build_collision_scene_graph=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # yourdfpy raises many types on bad XML
        raise RobotModelError(f"cannot parse URDF {path}: {exc}") from exc

    joint_by_child = {joint.child: joint for joint in urdf.robot.joints}
    links = {link.name for link in urdf.robot.links}
    if flange_link not in links:
        raise RobotModelError(f"link '{flange_link}' is not in {path.name} (links: {', '.join(sorted(links))})")
    roots = [name_ for name_ in links if name_ not in joint_by_child]
    if len(roots) != 1:
        raise RobotModelError(f"{path.name} must have exactly one root link, found {sorted(roots)}")

    chain = []
    link = flange_link
    while link in joint_by_child:
        joint = joint_by_child[link]
        chain.append(joint)
        link = joint.parent
    chain.reverse()

    names, types, origins, axes, lower, upper = [], [], [], [], [], []
    pending = np.eye(4)
    for joint in chain:
        origin = np.asarray(joint.origin if joint.origin is not None else np.eye(4), dtype=float)
        if joint.type == "fixed":
            pending = pending @ origin
            continue
        if joint.mimic is not None:
            raise RobotModelError(f"joint '{joint.name}' in {path.name} is a mimic joint, not supported in the chain")
        if joint.type not in ("revolute", "continuous", "prismatic"):
            raise RobotModelError(f"joint '{joint.name}' in {path.name} has unsupported type '{joint.type}'")
        axis = np.asarray(joint.axis if joint.axis is not None else [1.0, 0.0, 0.0], dtype=float)
        norm = np.linalg.norm(axis)
        if not norm > 0:
            raise RobotModelError(f"joint '{joint.name}' in {path.name} has a zero axis")
        names.append(joint.name)
        types.append("prismatic" if joint.type == "prismatic" else "revolute")
        origins.append(pending @ origin)
        axes.append(axis / norm)
        pending = np.eye(4)
        limit = joint.limit
        if joint.type == "continuous" or limit is None or limit.lower is None or limit.upper is None:
            lower.append(-math.inf)
            upper.append(math.inf)
        else:
            lower.append(float(limit.lower))
            upper.append(float(limit.upper))
    if not names:
        raise RobotModelError(f"the chain to '{flange_link}' in {path.name} has no actuated joint")

    offset = np.eye(4) if ee_offset is None else np.asarray(ee_offset, dtype=float)
    lower_arr, upper_arr = np.array(lower), np.array(upper)
    if default_rest is None:
        mid = np.where(np.isfinite(lower_arr) & np.isfinite(upper_arr), 0.5 * (lower_arr + upper_arr), 0.0)
        default_rest = mid
    return RobotModel(
        name=name or path.stem,
        urdf_path=path,
        root_link=roots[0],
        flange_link=flange_link,
        ee_offset=offset,
        joint_names=tuple(names),
        joint_types=tuple(types),
        joint_origins=np.stack(origins),
        joint_axes=np.stack(axes),
        tail=pending @ offset,
        lower=lower_arr,
        upper=upper_arr,
        default_rest=np.asarray(default_rest, dtype=float),
        gripper_capsule=gripper_capsule,
    )


def offset_matrix(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    """A 4x4 transform from URDF-style xyz and rpy."""
    out = np.eye(4)
    out[:3, :3] = rpy_to_matrix_np(np.array(rpy))
    out[:3, 3] = xyz
    return out


#: Gripper length added beyond the UR5 tool flange (a Robotiq 2F-85-like
#: parallel gripper: the grasp centre sits 0.15 m out along the tool axis).
UR5_GRIPPER_LENGTH = 0.15
#: Its collision capsule: radius 3.5 cm around the tool axis, from the flange
#: to 3.5 cm above the grasp centre (the fingers around a grasped block are
#: not modelled; see docs/method.md).
UR5_GRIPPER_CAPSULE = (0.035, -0.12, -0.07)

_BUILTIN: dict[str, Callable[[], RobotModel]] = {}


def register_robot_model(name: str) -> Callable[[Callable[[], RobotModel]], Callable[[], RobotModel]]:
    """Decorator registering a built-in robot model factory under ``name``.

    Example:
        >>> @register_robot_model("my_arm")
        ... def _my_arm() -> RobotModel:
        ...     return load_robot_model("/path/arm.urdf", flange_link="tool0")
    """

    def decorator(factory: Callable[[], RobotModel]) -> Callable[[], RobotModel]:
        _BUILTIN[name] = lru_cache(maxsize=1)(factory)
        return _BUILTIN[name]

    return decorator


def builtin_robot_models() -> dict[str, Callable[[], RobotModel]]:
    """Names and factories of the registered built-in models."""
    return dict(_BUILTIN)


@register_robot_model("ur5")
def _ur5() -> RobotModel:
    # tool0 of ur_description is wrist_3_link + (0, 0.0823, 0), rpy (-pi/2, 0, 0):
    # its z axis is the flange normal. The gripper extends along that axis.
    return load_robot_model(
        example_robot_data_dir() / "robots/ur_description/urdf/ur5_robot.urdf",
        flange_link="wrist_3_link",
        ee_offset=offset_matrix((0.0, 0.0823 + UR5_GRIPPER_LENGTH, 0.0), (-math.pi / 2, 0.0, 0.0)),
        name="ur5",
        gripper_capsule=UR5_GRIPPER_CAPSULE,
        default_rest=np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0]),
    )


@register_robot_model("panda")
def _panda() -> RobotModel:
    # panda_hand_tcp is Franka's own tool centre point between the fingers.
    return load_robot_model(
        example_robot_data_dir() / "robots/panda_description/urdf/panda.urdf",
        flange_link="panda_hand_tcp",
        name="panda",
        default_rest=np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]),
    )


@register_robot_model("kinova")
def _kinova() -> RobotModel:
    # The Jaco2 j2s6s200 end-effector frame sits between the finger tips, its
    # x axis pointing out of the hand; turn it so that z is the approach axis
    # (dtamp's convention for every gripper).
    return load_robot_model(
        example_robot_data_dir() / "robots/kinova_description/robots/kinova.urdf",
        flange_link="j2s6s200_end_effector",
        ee_offset=offset_matrix((0.0, 0.0, 0.0), (0.0, math.pi / 2, 0.0)),
        name="kinova",
        default_rest=np.array([0.0, 2.9, 1.3, -2.07, 1.4, 0.0]),
    )


def get_builtin_model(name: str) -> RobotModel:
    """The built-in model ``name`` (raises KeyError when unknown)."""
    return _BUILTIN[name]()


#: The omnidirectional platform of the mobile Kinova: footprint, height, and
#: where the arm stands on it (x forward from the platform centre).
MOBILE_PLATFORM_SIZE = (0.5, 0.4, 0.3)
MOBILE_ARM_OFFSET = 0.2
#: Travel of the planar base joints (m) and yaw range (rad).
MOBILE_BASE_TRAVEL = 4.0


def mobile_manipulator_urdf(
    arm: RobotModel,
    path: Path,
    platform_size: tuple[float, float, float] = MOBILE_PLATFORM_SIZE,
    arm_offset: float = MOBILE_ARM_OFFSET,
    travel: float = MOBILE_BASE_TRAVEL,
) -> Path:
    """Write a URDF of ``arm`` on an omnidirectional platform.

    The platform is three ordinary joints from the root link
    ``mobile_base``: prismatic ``base_x`` and ``base_y`` (+-``travel``) and
    revolute ``base_yaw`` (+-2 pi), then a link ``platform`` with a box as
    visual and collision geometry, its bottom on the root's z = 0, and the
    arm's root fixed on its top face, ``arm_offset`` forward of its centre.
    """
    source = ET.parse(arm.urdf_path).getroot()
    robot = ET.Element("robot", {"name": f"{arm.name}_mobile"})
    sx, sy, sz = platform_size

    def joint(name: str, kind: str, parent: str, child: str, axis: str, lo: float, hi: float) -> None:
        element = ET.SubElement(robot, "joint", {"name": name, "type": kind})
        ET.SubElement(element, "parent", {"link": parent})
        ET.SubElement(element, "child", {"link": child})
        ET.SubElement(element, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
        ET.SubElement(element, "axis", {"xyz": axis})
        ET.SubElement(element, "limit", {"lower": repr(lo), "upper": repr(hi), "effort": "100", "velocity": "1"})

    for name in ("mobile_base", "base_x_link", "base_y_link"):
        ET.SubElement(robot, "link", {"name": name})
    joint("base_x", "prismatic", "mobile_base", "base_x_link", "1 0 0", -travel, travel)
    joint("base_y", "prismatic", "base_x_link", "base_y_link", "0 1 0", -travel, travel)
    joint("base_yaw", "revolute", "base_y_link", "platform", "0 0 1", -2 * math.pi, 2 * math.pi)
    platform = ET.SubElement(robot, "link", {"name": "platform"})
    for tag in ("visual", "collision"):
        element = ET.SubElement(platform, tag)
        ET.SubElement(element, "origin", {"xyz": f"0 0 {0.5 * sz!r}", "rpy": "0 0 0"})
        geometry = ET.SubElement(element, "geometry")
        ET.SubElement(geometry, "box", {"size": f"{sx!r} {sy!r} {sz!r}"})
    for element in source:
        if element.tag in ("transmission", "gazebo"):
            continue
        robot.append(element)
    for mesh in robot.iter("mesh"):
        filename = mesh.get("filename")
        if filename:
            mesh.set("filename", str(resolve_mesh_filename(filename, arm.urdf_path.parent)))
    fix = ET.SubElement(robot, "joint", {"name": "platform_to_arm", "type": "fixed"})
    ET.SubElement(fix, "parent", {"link": "platform"})
    ET.SubElement(fix, "child", {"link": arm.root_link})
    ET.SubElement(fix, "origin", {"xyz": f"{arm_offset!r} 0 {sz!r}", "rpy": "0 0 0"})
    return write_urdf_element(robot, path)


def write_urdf_element(robot: ET.Element, path: Path) -> Path:
    """Write a generated ``<robot>`` element to ``path`` atomically (a reader never sees half a file)."""
    tree = ET.ElementTree(robot)
    ET.indent(tree)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tree.write(tmp, encoding="unicode", xml_declaration=True)
    tmp.replace(path)
    return path


@register_robot_model("kinova_mobile")
def _kinova_mobile() -> RobotModel:
    # The Jaco2 on an omnidirectional platform (experiment V-A): base joints
    # x, y, yaw, then the arm's six joints.
    import tempfile

    from dtamp import _config

    arm = get_builtin_model("kinova")
    folder = _config.cache_dir()
    folder = (folder / "robots") if folder is not None else Path(tempfile.mkdtemp(prefix="dtamp-robots-"))
    path = mobile_manipulator_urdf(arm, folder / "kinova_mobile.urdf")
    return load_robot_model(
        path,
        flange_link=arm.flange_link,
        ee_offset=arm.ee_offset,
        name="kinova_mobile",
        # A ready pose: the hand 0.35 m ahead of the arm, 0.35 m above the
        # floor, pointing down, clear of the platform (found by IK). The
        # folded home pose of the fixed arm would have to swing the hand
        # past the platform's front edge to reach the floor.
        default_rest=np.array([0.0, 0.0, 0.0, -1.5428, 3.7756, 0.9851, -3.1416, 2.7905, -0.0039]),
    )
