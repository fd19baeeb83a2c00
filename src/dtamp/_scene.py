"""Scene files: YAML validated into typed, frozen objects.

Every check reports the file, the field path (``objects[1].goal.position``)
and the reason through :class:`SceneError`; nothing here compiles or solves.
The format is documented in ``docs/scene-format.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
from collections.abc import Collection, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dtamp._robot import RobotModel, RobotModelError, builtin_robot_models, load_robot_model, offset_matrix
from dtamp._rotations import quat_to_matrix_np, rpy_to_matrix_np

__all__ = [
    "DrawerSpec",
    "ObjectSpec",
    "Pose",
    "RobotSpec",
    "Scene",
    "SceneError",
    "SolverSettings",
    "SurfaceSpec",
    "WeightRateLimits",
    "demo_scene_path",
    "load_scene",
    "parse_scene",
]


class SceneError(ValueError):
    """A scene file is invalid.

    Attributes:
        file: The scene file (or ``<string>``).
        field: Dotted path of the offending field, e.g. ``objects[1].size``.
        reason: What is wrong, and what was expected.
    """

    def __init__(self, file: str, field: str, reason: str):
        self.file, self.field, self.reason = file, field, reason
        where = f"{file}: {field}" if field else file
        super().__init__(f"{where}: {reason}")


@dataclasses.dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose: position and 3x3 rotation matrix."""

    position: np.ndarray
    rotation: np.ndarray
    given_as: str = "rpy"  # which key the rotation came from, for error messages

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        out = np.eye(4)
        out[:3, :3] = self.rotation
        out[:3, 3] = self.position
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class RobotSpec:
    """A robot in the scene: its model, where it stands, where it starts."""

    name: str
    model: RobotModel
    mount: Pose
    rest: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSpec:
    """A movable cuboid with its start and goal poses."""

    name: str
    size: np.ndarray
    start: Pose
    goal: Pose

    @property
    def long_axis(self) -> int:
        """Index of the longest local axis (the grasp slides along it)."""
        return int(np.argmax(self.size))


@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceSpec:
    """A horizontal resting surface: the floor (unbounded) or a table top."""

    name: str
    height: float
    center: np.ndarray | None  # xy centre; None for an unbounded plane
    extent: np.ndarray | None  # xy size; None for an unbounded plane

    @property
    def bounded(self) -> bool:
        """Whether the surface has a rectangular footprint."""
        return self.extent is not None


@dataclasses.dataclass(frozen=True, eq=False)
class ObstacleSpec:
    """A fixed box the robots and objects must not penetrate.

    With ``support`` its top face is also a resting surface (a table).
    """

    name: str
    size: np.ndarray
    pose: Pose
    support: bool = False

    @property
    def half(self) -> np.ndarray:
        """Half extents."""
        return 0.5 * self.size


@dataclasses.dataclass(frozen=True)
class CollisionSettings:
    """Collision avoidance (section IV-C): constraint C_collision >= 0.

    ``margin`` is the clearance kept between robots and anything else;
    objects may touch obstacles and each other (``object_margin``).
    """

    enabled: bool = True
    samples_per_segment: int = 11
    margin: float = 0.01
    object_margin: float = 0.0
    self_collision: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class DrawerSpec:
    """A drawer (experiment V-C): robot ``robot`` of the scene, actuated through its handle.

    Attributes:
        name: The drawer's name (also its robot's name).
        robot: Index of its one-joint robot in ``Scene.robots``.
        pose: The cabinet's pose: origin at its bottom centre, x out of the front.
        size: Outer cabinet size (depth, width, height).
        travel: How far the drawer opens (m).
        handle: 4x4 grasp frame of the handle in the cabinet frame, drawer closed.
        contents: Objects that start inside the drawer (held by it at first).
    """

    name: str
    robot: int
    pose: Pose
    size: np.ndarray
    travel: float
    handle: np.ndarray
    contents: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class WeightRateLimits:
    """Bounds on dw_ij/dt (experiment V-E), per second.

    The weights are piecewise constant, so the rate between two segments is
    their difference divided by the segment duration; with ``upper = 0.5``
    and 1 s segments a pick-up takes two steps, 0 -> 0.5 -> 1.
    """

    upper: float
    lower: float


@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    """beta1..beta3 of the paper's objective, plus optional object terms."""

    joint_velocity: float = 1e-2
    joint_acceleration: float = 1e-3
    ee_velocity: float = 1e-2
    object_acceleration: float = 0.0


@dataclasses.dataclass(frozen=True)
class PenaltySettings:
    """Penalty weights: quadratic for equalities, cubic for inequalities.

    When the iterate is stationary with a violation above tolerance both
    weights are multiplied by ``growth`` and the solve continues, until the
    equality weight would pass ``max``.
    """

    equality: float = 1e3
    # Cubic: a violation v costs inequality * v^3, so matching an equality
    # violation of 1e-3 needs a weight 1e3 times larger.
    inequality: float = 1e6
    growth: float = 3.0
    max: float = 1e9
    # End the solve (status violation_stalled) when this many consecutive
    # growths did not halve a violation still above STALL_TOLERANCE_FACTOR
    # times the tolerance; 0 turns it off. See docs/method.md, "Stall stop".
    stall_growths: int = 4


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Gauss-Newton settings and the initialization."""

    max_iterations: int = 300
    step_tolerance: float = 1e-6
    violation_tolerance: float = 1e-3
    cost_tolerance: float = 1e-3
    initial_damping: float = 1e-4
    # Initial w_ij; negative means 1 / max(robots, objects), so that each
    # object's weights sum to at most one and no robot is over capacity.
    initial_weight: float = -1.0
    object_init: str = "linear"  # or "windows" (Fig. 6), "hold_then_goal" (V-A)
    # With collisions on, a linear or windowed object path that runs through
    # an obstacle is raised by A sin(pi u) until it clears it by
    # lift_clearance (m) (dtamp._lift; docs/method.md, Initialization).
    lift_over_obstacles: bool = True
    lift_clearance: float = 0.05
    # "uniform": every w_ij starts at initial_weight (the paper's 0.5);
    # "reach": in each segment an object moves in the initial guess, the
    # robots that can reach it there share it, the others start at 0.
    weight_init: str = "uniform"
    # Grasp offsets delta_ij along the object's long axis: "center" (all 0),
    # or "alternate": robots in scene order at +1/2, -1/2, +1/2... of the
    # offset bound, so that two grippers of a handover start apart.
    grasp_init: str = "center"
    fix_robot_start: bool = True
    # Reject scenes whose start or goal poses no robot can reach (a quick
    # upper bound on each arm's reach, see RobotModel.reach).
    check_reachability: bool = True
    # Iterations run first with object trajectories (and, if set, the
    # weights) frozen, so that robots move towards the objects' initial paths
    # before any weight may collapse (the two-stage initialization of V-B).
    warmup_iterations: int = 15
    warmup_freeze_weights: bool = True
    # "gauss_newton", or "collision_cubic": after the warm-up, every collision
    # row within near_distance (m) of its bound enters the step's model as
    # the cubic penalty of its linearization, minimized by at most
    # model_newton_steps Newton steps (docs/method.md, "Step model").
    step_model: str = "gauss_newton"
    near_distance: float = 0.005
    model_newton_steps: int = 8
    # When the gauss_newton main stage ends at a local minimum of the
    # violation (violation_stalled, constraints_not_satisfied) on a scene
    # with collisions, run the main stage again from the same start with
    # this step model; "none": report the first outcome.
    fallback_step_model: str = "collision_cubic"


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A validated scene, ready for transcription."""

    name: str
    source: str
    horizon: float
    nodes: int
    robots: tuple[RobotSpec, ...]
    objects: tuple[ObjectSpec, ...]
    surfaces: tuple[SurfaceSpec, ...]
    objective: ObjectiveWeights
    penalty: PenaltySettings
    solver: SolverSettings
    obstacles: tuple[ObstacleSpec, ...] = ()
    collision: CollisionSettings = CollisionSettings()
    #: None: the weights may switch within one segment.
    weight_rate: WeightRateLimits | None = None
    #: K grasp orientations about the long axis, theta + k * 2 pi / K, chosen
    #: per segment by the weights gamma_ijk (V-D); 1: the single grasp theta.
    grasp_orientations: int = 1
    #: Drawers; their robots come after the scene's own robots.
    drawers: tuple[DrawerSpec, ...] = ()

    def drawer_of(self, robot: int) -> DrawerSpec | None:
        """The drawer whose robot is ``robot``, or None for an ordinary robot."""
        return next((d for d in self.drawers if d.robot == robot), None)

    @property
    def segments(self) -> int:
        """Number of spline segments, N - 1."""
        return self.nodes - 1

    def replace(self, **changes: Any) -> Scene:
        """A copy with some fields changed (e.g. ``solver=...``)."""
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------------
# Validation helpers: each takes the node, its field path and the file name.


class _Reader:
    def __init__(self, file: str, base_dir: Path):
        self.file = file
        self.base_dir = base_dir

    def fail(self, field: str, reason: str) -> SceneError:
        return SceneError(self.file, field, reason)

    def mapping(self, node: Any, field: str, allowed: set[str], required: Collection[str] = ()) -> dict:
        if not isinstance(node, dict):
            raise self.fail(field, f"expected a mapping, got {_describe(node)}")
        for key in node:
            if not isinstance(key, str):
                raise self.fail(field, f"keys must be strings, got {key!r}")
            if key not in allowed:
                close = difflib.get_close_matches(key, sorted(allowed), n=1)
                hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(sorted(allowed))}"
                raise self.fail(_join(field, key), f"unknown key{hint}")
        for key in sorted(required):
            if key not in node:
                raise self.fail(_join(field, key), "missing required field")
        return node

    def number(self, node: Any, field: str, positive: bool = False, minimum: float | None = None) -> float:
        if isinstance(node, bool) or not isinstance(node, int | float):
            raise self.fail(field, f"expected a number, got {_describe(node)}")
        value = float(node)
        if not math.isfinite(value):
            raise self.fail(field, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.fail(field, f"must be > 0, got {value:g}")
        if minimum is not None and value < minimum:
            raise self.fail(field, f"must be >= {minimum:g}, got {value:g}")
        return value

    def integer(self, node: Any, field: str, minimum: int) -> int:
        if isinstance(node, bool) or not isinstance(node, int):
            raise self.fail(field, f"expected an integer, got {_describe(node)}")
        if node < minimum:
            raise self.fail(field, f"must be >= {minimum}, got {node}")
        return int(node)

    def string(self, node: Any, field: str) -> str:
        if not isinstance(node, str) or not node.strip():
            raise self.fail(field, f"expected a non-empty string, got {_describe(node)}")
        return node

    def boolean(self, node: Any, field: str) -> bool:
        if not isinstance(node, bool):
            raise self.fail(field, f"expected true or false, got {_describe(node)}")
        return node

    def vector(self, node: Any, field: str, length: int, positive: bool = False) -> np.ndarray:
        if not isinstance(node, list | tuple):
            raise self.fail(field, f"expected a list of {length} numbers, got {_describe(node)}")
        if len(node) != length:
            raise self.fail(field, f"expected {length} numbers, got {len(node)}")
        return np.array([self.number(v, f"{field}[{k}]", positive=positive) for k, v in enumerate(node)])

    def pose(self, node: Any, field: str) -> Pose:
        node = self.mapping(node, field, {"position", "rpy", "quaternion"}, {"position"})
        position = self.vector(node["position"], _join(field, "position"), 3)
        if "rpy" in node and "quaternion" in node:
            raise self.fail(field, "give either 'rpy' or 'quaternion', not both")
        if "quaternion" in node:
            quat = self.vector(node["quaternion"], _join(field, "quaternion"), 4)
            with np.errstate(over="ignore"):  # a huge entry: the norm is inf, and the message says so
                norm = float(np.linalg.norm(quat))
            if abs(norm - 1.0) > 1e-3:
                raise self.fail(
                    _join(field, "quaternion"), f"must be a unit quaternion [w, x, y, z], its norm is {norm:.6g}"
                )
            return Pose(position=position, rotation=quat_to_matrix_np(quat / norm), given_as="quaternion")
        if "rpy" in node:
            rotation = rpy_to_matrix_np(self.vector(node["rpy"], _join(field, "rpy"), 3))
        else:
            rotation = np.eye(3)
        return Pose(position=position, rotation=rotation)


def _join(field: str, key: str) -> str:
    return f"{field}.{key}" if field else key


def _describe(node: Any) -> str:
    if node is None:
        return "nothing (null)"
    text = repr(node)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(node).__name__} {text}"


def _unique_names(reader: _Reader, items: list[Any], field: str) -> None:
    seen: dict[str, int] = {}
    for k, item in enumerate(items):
        if item.name in seen:
            raise reader.fail(f"{field}[{k}].name", f"duplicate name '{item.name}' (also {field}[{seen[item.name]}])")
        seen[item.name] = k


def _read_robot(reader: _Reader, node: Any, field: str) -> RobotSpec:
    node = reader.mapping(
        node, field, {"name", "model", "urdf", "flange_link", "ee_offset", "mount", "rest"}, {"name", "mount"}
    )
    name = reader.string(node["name"], _join(field, "name"))
    if ("model" in node) == ("urdf" in node):
        raise reader.fail(field, "give exactly one of 'model' (a built-in robot) or 'urdf' (a file)")
    if "model" in node:
        model_name = reader.string(node["model"], _join(field, "model"))
        known = builtin_robot_models()
        if model_name not in known:
            close = difflib.get_close_matches(model_name, sorted(known), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise reader.fail(
                _join(field, "model"),
                f"unknown robot model '{model_name}' (built in: {', '.join(sorted(known))}){hint}",
            )
        for key in ("flange_link", "ee_offset"):
            if key in node:
                raise reader.fail(_join(field, key), "only allowed with 'urdf'; built-in models define their gripper")
        try:
            model = known[model_name]()
        except RobotModelError as exc:
            raise reader.fail(_join(field, "model"), str(exc)) from None
    else:
        urdf_field = _join(field, "urdf")
        urdf = Path(reader.string(node["urdf"], urdf_field)).expanduser()
        if not urdf.is_absolute():
            urdf = reader.base_dir / urdf
        if not urdf.is_file():
            raise reader.fail(urdf_field, f"URDF file not found: {urdf}")
        if "flange_link" not in node:
            raise reader.fail(_join(field, "flange_link"), "missing required field (the link the gripper is on)")
        flange = reader.string(node["flange_link"], _join(field, "flange_link"))
        offset = np.eye(4)
        if "ee_offset" in node:
            off_field = _join(field, "ee_offset")
            off = reader.mapping(node["ee_offset"], off_field, {"xyz", "rpy"})
            xyz = reader.vector(off.get("xyz", [0, 0, 0]), _join(off_field, "xyz"), 3)
            rpy = reader.vector(off.get("rpy", [0, 0, 0]), _join(off_field, "rpy"), 3)
            offset = offset_matrix(tuple(xyz), tuple(rpy))
        try:
            model = load_robot_model(urdf, flange_link=flange, ee_offset=offset)
        except RobotModelError as exc:
            raise reader.fail(urdf_field, str(exc)) from None
    mount = reader.pose(node["mount"], _join(field, "mount"))
    if "rest" in node:
        rest_field = _join(field, "rest")
        if isinstance(node["rest"], dict):
            # {joint_name: value}; joints not named keep their default rest value.
            rest = model.default_rest.copy()
            for joint, value in node["rest"].items():
                if joint not in model.joint_names:
                    close = difflib.get_close_matches(str(joint), model.joint_names, n=1)
                    hint = f"; did you mean '{close[0]}'?" if close else f"; joints: {', '.join(model.joint_names)}"
                    raise reader.fail(f"{rest_field}.{joint}", f"no joint '{joint}' in the robot's chain{hint}")
                rest[model.joint_names.index(joint)] = reader.number(value, f"{rest_field}.{joint}")
            labels = [f"{rest_field}.{name}" for name in model.joint_names]
        else:
            rest = reader.vector(node["rest"], rest_field, model.dof)
            labels = [f"{rest_field}[{k}]" for k in range(model.dof)]
        for k, (value, lo, hi) in enumerate(zip(rest, model.lower, model.upper, strict=True)):
            if not lo <= value <= hi:
                raise reader.fail(
                    labels[k], f"{value:g} is outside the limits [{lo:g}, {hi:g}] of joint '{model.joint_names[k]}'"
                )
    else:
        rest = model.default_rest.copy()
    return RobotSpec(name=name, model=model, mount=mount, rest=rest)


def _read_object(reader: _Reader, node: Any, field: str) -> ObjectSpec:
    node = reader.mapping(node, field, {"name", "size", "start", "goal"}, {"name", "size", "start", "goal"})
    return ObjectSpec(
        name=reader.string(node["name"], _join(field, "name")),
        size=reader.vector(node["size"], _join(field, "size"), 3, positive=True),
        start=reader.pose(node["start"], _join(field, "start")),
        goal=reader.pose(node["goal"], _join(field, "goal")),
    )


def _read_surface(reader: _Reader, node: Any, field: str) -> SurfaceSpec:
    node = reader.mapping(node, field, {"name", "height", "center", "extent"}, {"name", "height"})
    if ("center" in node) != ("extent" in node):
        raise reader.fail(field, "a bounded surface needs both 'center' and 'extent'; omit both for an unbounded floor")
    center = reader.vector(node["center"], _join(field, "center"), 2) if "center" in node else None
    extent = reader.vector(node["extent"], _join(field, "extent"), 2, positive=True) if "extent" in node else None
    return SurfaceSpec(
        name=reader.string(node["name"], _join(field, "name")),
        height=reader.number(node["height"], _join(field, "height")),
        center=center,
        extent=extent,
    )


#: Integer settings for which 0 means "off"; every other one must be >= 1.
_MAY_BE_ZERO = ("warmup_iterations", "stall_growths")


def _read_dataclass(reader: _Reader, node: Any, field: str, cls: type) -> Any:
    defaults = cls()
    allowed = {f.name for f in dataclasses.fields(cls)}
    node = reader.mapping(node, field, allowed)
    values = {}
    for key, value in node.items():
        default = getattr(defaults, key)
        sub = _join(field, key)
        if isinstance(default, bool):
            values[key] = reader.boolean(value, sub)
        elif isinstance(default, int):
            values[key] = reader.integer(value, sub, minimum=0 if key in _MAY_BE_ZERO else 1)
        elif isinstance(default, float):
            values[key] = reader.number(value, sub, minimum=None if key == "initial_weight" else 0.0)
        else:
            values[key] = reader.string(value, sub)
    result = cls(**values)
    if cls is SolverSettings and result.object_init not in ("hold_then_goal", "linear", "windows"):
        raise reader.fail(_join(field, "object_init"), "must be 'linear', 'windows' or 'hold_then_goal'")
    if cls is SolverSettings and result.weight_init not in ("uniform", "reach"):
        raise reader.fail(_join(field, "weight_init"), "must be 'uniform' or 'reach'")
    if cls is SolverSettings and result.grasp_init not in ("center", "alternate"):
        raise reader.fail(_join(field, "grasp_init"), "must be 'center' or 'alternate'")
    if cls is SolverSettings and result.step_model not in ("gauss_newton", "collision_cubic"):
        raise reader.fail(_join(field, "step_model"), "must be 'gauss_newton' or 'collision_cubic'")
    if cls is SolverSettings and result.fallback_step_model not in ("collision_cubic", "none"):
        raise reader.fail(_join(field, "fallback_step_model"), "must be 'collision_cubic' or 'none'")
    if cls is CollisionSettings and result.samples_per_segment < 2:
        raise reader.fail(_join(field, "samples_per_segment"), "must be >= 2 (both ends of every segment)")
    if cls is SolverSettings and result.initial_weight > 1.0:
        raise reader.fail(_join(field, "initial_weight"), "must be <= 1 (negative: 1 / number of robots)")
    if cls is PenaltySettings:
        for key in ("equality", "inequality"):
            if getattr(result, key) <= 0:
                raise reader.fail(_join(field, key), f"must be > 0, got {getattr(result, key):g}")
        if result.growth <= 1:
            raise reader.fail(_join(field, "growth"), f"must be > 1, got {result.growth:g}")
        if result.max < result.equality:
            raise reader.fail(_join(field, "max"), f"must be >= equality ({result.equality:g}), got {result.max:g}")
    return result


_TOP_KEYS = {
    "name",
    "horizon",
    "nodes",
    "robots",
    "objects",
    "surfaces",
    "obstacles",
    "collision",
    "objective",
    "penalty",
    "solver",
    "weight_rate",
    "grasp_orientations",
    "drawers",
}


def _read_drawers(
    reader: _Reader, node: Any, robots: list[RobotSpec], objects: list[ObjectSpec]
) -> tuple[list[DrawerSpec], list[RobotSpec], list[ObstacleSpec]]:
    """Drawers, their one-joint robots and their cabinets' plates (obstacles)."""
    from dtamp._drawer import drawer_geometry, drawer_model

    if not isinstance(node, list):
        raise reader.fail("drawers", "expected a list of drawers")
    drawers, new_robots, plates = [], [], []
    for k, item in enumerate(node):
        field = f"drawers[{k}]"
        item = reader.mapping(
            item, field, {"name", "pose", "size", "travel", "hold_height"}, {"name", "pose", "size", "travel"}
        )
        name = reader.string(item["name"], _join(field, "name"))
        pose = reader.pose(item["pose"], _join(field, "pose"))
        if abs(pose.rotation[2, 2] - 1.0) > 1e-9:
            raise reader.fail(_join(field, "pose"), "a cabinet must stand upright (rotated about z only)")
        size = reader.vector(item["size"], _join(field, "size"), 3, positive=True)
        if min(size) < 0.15:
            raise reader.fail(_join(field, "size"), f"every side must be at least 0.15 m, got {min(size):g}")
        travel = reader.number(item["travel"], _join(field, "travel"), positive=True)
        if travel > 0.9 * size[0]:
            raise reader.fail(
                _join(field, "travel"), f"must be at most 0.9 x the depth ({0.9 * size[0]:.3g} m), got {travel:g}"
            )
        cabinet = pose.matrix()
        to_cabinet = np.linalg.inv(cabinet)
        starts = {j: to_cabinet @ np.append(obj.start.position, 1.0) for j, obj in enumerate(objects)}
        # The tray's extent does not depend on the hold height.
        probe = drawer_geometry(size, 0.03)
        depth, width, _ = probe.inner
        tray_x = probe.hold_frame[0, 3]
        inside = [
            j
            for j, local in starts.items()
            if abs(local[0] - tray_x) < 0.5 * depth and abs(local[1]) < 0.5 * width and 0 < local[2] < size[2]
        ]
        hold_height = 0.03
        if "hold_height" in item:
            hold_height = reader.number(item["hold_height"], _join(field, "hold_height"), positive=True)
        elif inside:
            obj = objects[inside[0]]
            down = np.argmax(np.abs(obj.start.rotation.T @ np.array([0.0, 0.0, 1.0])))
            hold_height = 0.5 * float(obj.size[down])
        model, geometry = drawer_model(name, size, travel, hold_height)
        for j in inside:
            obj = objects[j]
            rot_local = cabinet[:3, :3].T @ obj.start.rotation
            long_dir = rot_local[:, obj.long_axis]
            local = starts[j]
            expected = geometry.hold_frame[2, 3]
            if abs(abs(long_dir[1]) - 1.0) > 1e-6 or abs(local[2] - expected) > 1e-3:
                raise reader.fail(
                    f"objects[{j}].start",
                    f"object '{obj.name}' starts inside drawer '{name}': it must lie on the tray's floor "
                    f"(z = {expected + pose.position[2]:.4g}) with its long axis across the drawer (the cabinet's y)",
                )
            # The drawer holds it at the tray's centre line; it may sit anywhere along its long axis.
            centre = cabinet @ geometry.hold_frame
            if abs(local[0] - geometry.hold_frame[0, 3]) > 1e-3:
                raise reader.fail(
                    f"objects[{j}].start.position",
                    f"object '{obj.name}' starts inside drawer '{name}': its centre must be on the tray's centre "
                    f"line, {centre[0, 3]:.4g}, {centre[1, 3]:.4g} in x, y (or shifted along the object's long axis)",
                )
        robot = RobotSpec(name=name, model=model, mount=pose, rest=np.zeros(1))
        drawers.append(
            DrawerSpec(
                name=name,
                robot=len(robots) + len(new_robots),
                pose=pose,
                size=size,
                travel=travel,
                handle=geometry.handle_frame,
                contents=tuple(inside),
            )
        )
        new_robots.append(robot)
        for part, (center, part_size) in geometry.cabinet_boxes.items():
            world = cabinet @ np.append(center, 1.0)
            plates.append(
                ObstacleSpec(
                    name=f"{name}_{part}",
                    size=part_size,
                    pose=Pose(position=world[:3], rotation=pose.rotation.copy()),
                    support=part == "top",
                )
            )
    return drawers, new_robots, plates


def _read_weight_rate(reader: _Reader, node: Any) -> WeightRateLimits:
    node = reader.mapping(node, "weight_rate", {"upper", "lower"}, {"upper", "lower"})
    upper = reader.number(node["upper"], "weight_rate.upper", positive=True)
    lower = reader.number(node["lower"], "weight_rate.lower")
    if lower >= 0:
        raise reader.fail("weight_rate.lower", f"must be < 0 (weights must be able to fall), got {lower:g}")
    return WeightRateLimits(upper=upper, lower=lower)


def _read_obstacle(reader: _Reader, node: Any, field: str) -> ObstacleSpec:
    node = reader.mapping(node, field, {"name", "size", "pose", "support"}, {"name", "size", "pose"})
    obstacle = ObstacleSpec(
        name=reader.string(node["name"], _join(field, "name")),
        size=reader.vector(node["size"], _join(field, "size"), 3, positive=True),
        pose=reader.pose(node["pose"], _join(field, "pose")),
        support=reader.boolean(node["support"], _join(field, "support")) if "support" in node else False,
    )
    if obstacle.support and abs(abs(obstacle.pose.rotation[2, 2]) - 1.0) > 1e-9:
        raise reader.fail(_join(field, "pose"), "a support obstacle must be upright (rotated about z only)")
    return obstacle


def _support_surface(obstacle: ObstacleSpec) -> SurfaceSpec:
    """The top face of an upright box as a resting surface (its xy bounding rectangle)."""
    rot = obstacle.pose.rotation
    extent = np.abs(rot[:2, :2]) @ obstacle.size[:2]
    top = obstacle.pose.position[2] + 0.5 * obstacle.size[2]
    return SurfaceSpec(name=obstacle.name, height=float(top), center=obstacle.pose.position[:2].copy(), extent=extent)


def parse_scene(document: Any, file: str = "<string>", base_dir: Path | None = None) -> Scene:
    """Validate a parsed YAML document into a :class:`Scene`.

    Args:
        document: The YAML document (nested dicts and lists).
        file: Name used in error messages.
        base_dir: Folder relative URDF paths are resolved against.

    Raises:
        SceneError: The document is invalid.
    """
    reader = _Reader(file, base_dir or Path.cwd())
    doc = reader.mapping(document, "", _TOP_KEYS, {"horizon", "nodes", "robots", "objects"})
    horizon = reader.number(doc["horizon"], "horizon", positive=True)
    nodes = reader.integer(doc["nodes"], "nodes", minimum=2)
    if not isinstance(doc["robots"], list) or not doc["robots"]:
        raise reader.fail("robots", "expected a non-empty list of robots")
    if not isinstance(doc["objects"], list) or not doc["objects"]:
        raise reader.fail("objects", "expected a non-empty list of objects")
    robots = [_read_robot(reader, r, f"robots[{k}]") for k, r in enumerate(doc["robots"])]
    objects = [_read_object(reader, o, f"objects[{k}]") for k, o in enumerate(doc["objects"])]
    surfaces_node = doc.get("surfaces", [{"name": "floor", "height": 0.0}])
    if not isinstance(surfaces_node, list) or not surfaces_node:
        raise reader.fail("surfaces", "expected a non-empty list of surfaces")
    surfaces = [_read_surface(reader, s, f"surfaces[{k}]") for k, s in enumerate(surfaces_node)]
    obstacles_node = doc.get("obstacles", [])
    if not isinstance(obstacles_node, list):
        raise reader.fail("obstacles", "expected a list of obstacles")
    obstacles = [_read_obstacle(reader, o, f"obstacles[{k}]") for k, o in enumerate(obstacles_node)]
    _unique_names(reader, obstacles, "obstacles")
    drawers: list[DrawerSpec] = []
    if "drawers" in doc:
        drawers, drawer_robots, plates = _read_drawers(reader, doc["drawers"], robots, objects)
        robots += drawer_robots
        obstacles += plates
        _unique_names(reader, obstacles, "obstacles")
    surfaces += [_support_surface(o) for o in obstacles if o.support]
    _unique_names(reader, robots, "robots")
    _unique_names(reader, objects, "objects")
    _unique_names(reader, surfaces, "surfaces")
    if sum(1 for s in surfaces if not s.bounded) > 1:
        raise reader.fail("surfaces", "at most one unbounded surface (the floor) is allowed")
    name = reader.string(doc["name"], "name") if "name" in doc else Path(file).stem
    scene = Scene(
        name=name,
        source=file,
        horizon=horizon,
        nodes=nodes,
        robots=tuple(robots),
        objects=tuple(objects),
        surfaces=tuple(surfaces),
        objective=_read_dataclass(reader, doc.get("objective", {}), "objective", ObjectiveWeights),
        penalty=_read_dataclass(reader, doc.get("penalty", {}), "penalty", PenaltySettings),
        solver=_read_dataclass(reader, doc.get("solver", {}), "solver", SolverSettings),
        obstacles=tuple(obstacles),
        collision=_read_dataclass(reader, doc.get("collision", {}), "collision", CollisionSettings),
        weight_rate=_read_weight_rate(reader, doc["weight_rate"]) if "weight_rate" in doc else None,
        grasp_orientations=reader.integer(doc.get("grasp_orientations", 1), "grasp_orientations", minimum=1),
        drawers=tuple(drawers),
    )
    _check_resting_poses(reader, scene)
    _check_obstacles(reader, scene)
    if scene.solver.check_reachability:
        _check_reachability(reader, scene)
    return scene


def _check_resting_poses(reader: _Reader, scene: Scene) -> None:
    """Start and goal must rest on a surface with a face down (tolerance 1 mm)."""
    from dtamp._geometry import resting_face, surface_height_np

    in_drawer = {j for d in scene.drawers for j in d.contents}
    for k, obj in enumerate(scene.objects):
        for which in ("start", "goal"):
            if which == "start" and k in in_drawer:
                continue  # held by its drawer, checked by _read_drawers
            pose: Pose = getattr(obj, which)
            field = f"objects[{k}].{which}"
            face = resting_face(pose.rotation)
            if face is None:
                raise reader.fail(
                    _join(field, pose.given_as),
                    "the object must rest with a face down (rotate by multiples of 90 degrees)",
                )
            axis, _sign = face
            height = surface_height_np(scene.surfaces, pose.position[:2])
            expected = height + 0.5 * obj.size[axis]
            if abs(pose.position[2] - expected) > 1e-3:
                raise reader.fail(
                    _join(field, "position"),
                    f"z = {pose.position[2]:.4g} does not rest on the surface below (expected z = {expected:.4g}: "
                    f"surface at {height:.4g} plus half the object's height {0.5 * obj.size[axis]:.4g})",
                )


def _check_obstacles(reader: _Reader, scene: Scene) -> None:
    """Starts and goals must not be inside an obstacle, nor robots at rest."""
    from dtamp._collision_np import box_box_penetration

    for k, obj in enumerate(scene.objects):
        for which in ("start", "goal"):
            pose: Pose = getattr(obj, which)
            for obstacle in scene.obstacles:
                depth = box_box_penetration(
                    pose.rotation,
                    pose.position,
                    0.5 * obj.size,
                    obstacle.pose.rotation,
                    obstacle.pose.position,
                    obstacle.half,
                )
                if depth > 1e-3:
                    raise reader.fail(
                        f"objects[{k}].{which}.position",
                        f"object '{obj.name}' is {1000 * depth:.0f} mm inside obstacle '{obstacle.name}' there",
                    )
    if not (scene.collision.enabled and scene.obstacles):
        return
    from dtamp._collision_model import robot_obstacle_penetration

    for k, robot in enumerate(scene.robots):
        for obstacle in scene.obstacles:
            depth, link = robot_obstacle_penetration(robot.model, robot.mount.matrix(), robot.rest, obstacle)
            if depth > 1e-3:
                raise reader.fail(
                    f"robots[{k}].mount",
                    f"robot '{robot.name}' at its rest pose is {1000 * depth:.0f} mm inside obstacle "
                    f"'{obstacle.name}' (link {link})",
                )


def _check_reachability(reader: _Reader, scene: Scene) -> None:
    """Every start and goal must lie within some robot's reach.

    The reach is an upper bound (the sum of the chain's link offsets plus the
    gripper), so a rejected pose is unreachable for certain; an accepted one
    may still be hard to reach.
    """
    for k, obj in enumerate(scene.objects):
        slack = 0.5 * float(np.max(obj.size))  # the grasp may slide along the long axis
        for which in ("start", "goal"):
            position = getattr(obj, which).position
            with np.errstate(over="ignore"):  # a huge position is inf metres away, and rejected as such
                gaps = [float(np.linalg.norm(position - robot.mount.position)) for robot in scene.robots]
            distances = [gap - robot.model.reach() for gap, robot in zip(gaps, scene.robots, strict=True)]
            nearest = int(np.argmin(distances))
            if distances[nearest] > slack:
                robot, gap = scene.robots[nearest], gaps[nearest]
                raise reader.fail(
                    f"objects[{k}].{which}.position",
                    f"no robot can reach object '{obj.name}' there: the nearest robot, '{robot.name}', is "
                    f"{gap:.2f} m away and reaches at most {robot.model.reach():.2f} m "
                    "(set solver.check_reachability: false to solve anyway)",
                )


def load_scene(path: str | Path, overrides: Sequence[str] = ()) -> Scene:
    """Load and validate a scene file.

    Args:
        path: A YAML scene file.
        overrides: ``KEY=VALUE`` changes applied to the document before
            validation: a dotted field path (list items as ``robots[0]``) and
            a YAML value, e.g. ``objective.object_acceleration=0.01``.

    Raises:
        SceneError: The file is missing, not YAML, or invalid (an override
            that cannot be applied is reported as field ``--set KEY``).
    """
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(file, "", f"cannot read the file ({exc.strerror or exc})") from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise SceneError(file, "", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    for override in overrides:
        document = _apply_override(document, override, file)
    return parse_scene(document, file=file, base_dir=path.resolve().parent)


_PATH_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _apply_override(document: Any, override: str, file: str) -> Any:
    """``document`` with ``KEY=VALUE`` applied (a copy; the document is not changed)."""
    key, sep, text = override.partition("=")
    key = key.strip()
    field = f"--set {key}" if key else "--set"
    if not sep or not key:
        raise SceneError(file, field, f"expected KEY=VALUE, got {override!r}")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(file, field, f"VALUE is not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if isinstance(value, str):
        # YAML 1.1 reads "1e10" (no dot, no sign) as a string; on a command line it is a number.
        try:
            value = float(value)
        except ValueError:
            pass
    steps: list[str | int] = []
    for part in key.split("."):
        match = _PATH_PART.match(part)
        if match is None:
            raise SceneError(file, field, f"cannot read the path part {part!r} (use name or name[index])")
        steps.append(match.group(1))
        steps.extend(int(k) for k in re.findall(r"\[(\d+)\]", match.group(2)))
    root = copy.deepcopy(document) if document is not None else {}
    node = root
    for depth, step in enumerate(steps):
        last = depth == len(steps) - 1
        where = "".join(f"[{s}]" if isinstance(s, int) else f".{s}" for s in steps[:depth]).lstrip(".") or "the top"
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                raise SceneError(file, field, f"{where} has no item [{step}]")
        elif not isinstance(node, dict):
            raise SceneError(file, field, f"{where} is not a mapping")
        container: Any = node
        if last:
            container[step] = value
        else:
            if isinstance(step, str) and step not in container:
                container[step] = {}
            node = container[step]
    return root


def demo_scene_path() -> Path:
    """The embedded default scene (two UR5s that must hand a block over)."""
    return Path(str(resources.files("dtamp") / "scenes" / "demo.yaml"))
