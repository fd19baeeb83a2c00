"""Robots: URDF kinematic chains and their forward kinematics in JAX.

A :class:`RobotModel` is the serial chain from the URDF's root link to an
end-effector frame (a flange link plus a fixed gripper offset). Fixed joints
along the chain are folded into the next joint's origin, so forward kinematics
is one small product of transforms that jit, vmap and grad all handle.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import math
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
        rot, pos = mount[:3, :3], mount[:3, 3]
        for k, joint_type in enumerate(self.joint_types):
            origin = self.joint_origins[k]
            pos = pos + rot @ xp.asarray(origin[:3, 3])
            if not np.allclose(origin[:3, :3], np.eye(3)):
                rot = rot @ xp.asarray(origin[:3, :3])
            axis = self.joint_axes[k]
            if joint_type == "prismatic":
                pos = pos + (rot @ xp.asarray(axis)) * q[k]
            else:
                rot = _rotate_about(rot, axis, q[k], xp)
        tail = self.tail
        pos = pos + rot @ xp.asarray(tail[:3, 3])
        if not np.allclose(tail[:3, :3], np.eye(3)):
            rot = rot @ xp.asarray(tail[:3, :3])
        return rot, pos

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
        ET.indent(tree)
        path.parent.mkdir(parents=True, exist_ok=True)
        tree.write(path, encoding="unicode", xml_declaration=True)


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
    return rot @ (xp.asarray(np.eye(3)) + xp.sin(angle) * xp.asarray(k) + (1.0 - xp.cos(angle)) * xp.asarray(k @ k))


def load_robot_model(
    urdf_path: str | Path,
    flange_link: str,
    ee_offset: np.ndarray | None = None,
    name: str | None = None,
    default_rest: np.ndarray | None = None,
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

    Raises:
        RobotModelError: The file is missing or malformed, the link is
            unknown, or the chain has joints dtamp does not support.
    """
    import yourdfpy  # local: heavy import, only needed while loading

    path = Path(urdf_path).expanduser().resolve()
    if not path.is_file():
        raise RobotModelError(f"URDF file not found: {path}")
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
    # The Jaco2 j2s6s200 end-effector frame sits between the finger tips.
    return load_robot_model(
        example_robot_data_dir() / "robots/kinova_description/robots/kinova.urdf",
        flange_link="j2s6s200_end_effector",
        name="kinova",
        default_rest=np.array([0.0, 2.9, 1.3, -2.07, 1.4, 0.0]),
    )


def get_builtin_model(name: str) -> RobotModel:
    """The built-in model ``name`` (raises KeyError when unknown)."""
    return _BUILTIN[name]()
