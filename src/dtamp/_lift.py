"""Initial object paths lifted over the obstacles they would pass through.

The ``linear`` and ``windows`` initializations move an object along the
straight line from its start to its goal. When that line runs through an
obstacle (a box between two tables, the side of the table the goal stands
on), the collision rows of the initial guess sit deep inside the obstacle,
where the box-box distance pushes the object out sideways, back towards
its start or on towards its goal, rather than up: the solve stalls in a
local minimum (``scenes/obstacle.yaml`` did, fallback step model included).
So the straight path is raised by ``A sin(pi u)`` over its window
(``u`` from 0 at the start to 1 at the goal), with ``A`` the smallest
amplitude that takes the object over every obstacle it crosses, by
``solver.lift_clearance`` (docs/method.md, Initialization).
"""

from __future__ import annotations

import numpy as np

from dtamp._rotations import rotvec_to_matrix
from dtamp._scene import ObstacleSpec, Scene

#: Points of the straight path at which the crossings are measured.
SAMPLES = 200
#: An object closer than this to an obstacle's top at its start or goal stands on it.
_RESTING = 1e-3
#: A bottom within this of an obstacle's top touches it, not crosses it.
_TOUCH = 1e-9
#: Lifts below this (m) are round-off, not obstacles.
_MIN_LIFT = 1e-6


def _world_box(obstacle: ObstacleSpec) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half extents of the obstacle's world axis-aligned bounding box."""
    rotation = obstacle.pose.rotation
    return obstacle.pose.position, np.abs(rotation) @ obstacle.half


def _extents(rotvecs: np.ndarray, half: np.ndarray) -> np.ndarray:
    """[k, 3] half extents of the object's world bounding box at each rotation vector."""
    return np.array([np.abs(rotvec_to_matrix(r, xp=np)) @ half for r in rotvecs])


def _supports(centre: np.ndarray, extent: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether an object pose (its bounding box) stands on the box's top."""
    top = box[0][2] + box[1][2]
    over = np.all(np.abs(centre[:2] - box[0][:2]) < extent[:2] + box[1][:2])
    return bool(over and abs(centre[2] - extent[2] - top) <= _RESTING)


def _crossing_need(
    scene: Scene, path: np.ndarray, extent: np.ndarray, ends: list[tuple[np.ndarray, np.ndarray]], clearance: float
) -> np.ndarray:
    """[k] how far each point of ``path`` (positions, bounding-box half extents ``extent``) must rise.

    A point crosses an obstacle when their bounding boxes overlap in x and y
    (``clearance`` added) and the object's bottom is below the obstacle's
    top while its top is above the obstacle's bottom (a path under a shelf
    does not cross it). It must then rise until its bottom is ``clearance``
    above that top. An obstacle the object stands on at an end (``ends``:
    centre and half extents of the start and goal) gets no clearance, and its
    top counts as no higher than that end's bottom (validation lets an end
    sink 1 mm into it).
    """
    need = np.zeros(path.shape[0])
    for obstacle in scene.obstacles:
        box = _world_box(obstacle)
        top, bottom = box[0][2] + box[1][2], box[0][2] - box[1][2]
        standing = [c[2] - e[2] for c, e in ends if _supports(c, e, box)]
        margin = 0.0 if standing else clearance
        top = min([top, *standing])
        over = np.all(np.abs(path[:, :2] - box[0][:2]) < extent[:, :2] + box[1][:2] + margin, axis=1)
        # _TOUCH: a bottom level with the top is not inside (round-off of the straight path).
        crossing = over & (path[:, 2] - extent[:, 2] < top - _TOUCH) & (path[:, 2] + extent[:, 2] > bottom + _TOUCH)
        need = np.maximum(need, np.where(crossing, top + margin + extent[:, 2] - path[:, 2], 0.0))
    return need


def _reachable(scene: Scene, points: np.ndarray, slack: float) -> bool:
    """Whether every point is within the sampled workspace of some arm (drawers excluded).

    The workspace of an arm is summarized by the largest distance from its
    root and the largest height over it among its 50,000 sampled end-effector
    positions (``RobotModel.workspace_points``), plus ``slack`` (the object
    may hang half its length from the grasp). That is far tighter than
    ``RobotModel.reach`` (the UR5: 1.16 m against 1.48 m), and a mobile base's
    travel lengthens the distance but not the height.
    """
    inside = np.zeros(points.shape[0], dtype=bool)
    for i, robot in enumerate(scene.robots):
        if scene.drawer_of(i) is not None:
            continue
        cloud = robot.model.workspace_points()
        local = (points - robot.mount.position) @ robot.mount.rotation
        inside |= (np.linalg.norm(local, axis=1) <= np.linalg.norm(cloud, axis=1).max() + slack) & (
            local[:, 2] <= cloud[:, 2].max() + slack
        )
    return bool(inside.all())


def lift_amplitude(scene: Scene, j: int, start: np.ndarray, goal: np.ndarray) -> float:
    """The amplitude ``A`` that takes object j's straight path over the obstacles it crosses.

    Args:
        scene: The scene (its obstacles, robots and ``solver.lift_clearance``).
        j: The object.
        start: Its start pose (position, rotation vector).
        goal: Its goal pose, as interpolated (the rotation vector nearest the start's).

    Returns:
        0 when the straight path crosses no obstacle (:func:`_crossing_need`),
        when collisions are off (the solve ignores obstacles then) or
        ``solver.lift_over_obstacles`` is false, when some point of the
        lifted path would be out of every arm's sampled workspace
        (:func:`_reachable`: an obstacle taller than the robots can lift
        over), or when the lifted path would cross an obstacle the straight
        one passed under (a shelf over a box). The path then stays straight.
    """
    if not (scene.collision.enabled and scene.obstacles and scene.solver.lift_over_obstacles):
        return 0.0
    u = (np.arange(SAMPLES) + 0.5) / SAMPLES
    path = (1 - u)[:, None] * start + u[:, None] * goal
    half = 0.5 * scene.objects[j].size
    extent = _extents(path[:, 3:], half)
    end_extents = _extents(np.array([start[3:], goal[3:]]), half)
    ends = [(start[:3], end_extents[0]), (goal[:3], end_extents[1])]
    need = _crossing_need(scene, path, extent, ends, scene.solver.lift_clearance)
    amplitude = float(np.max(need / np.sin(np.pi * u)))
    if amplitude < _MIN_LIFT:
        return 0.0
    lifted = path[:, :3] + np.outer(amplitude * np.sin(np.pi * u), [0.0, 0.0, 1.0])
    if not _reachable(scene, lifted, 0.5 * float(np.max(scene.objects[j].size))):
        return 0.0
    if np.any(_crossing_need(scene, lifted, extent, ends, 0.0) > 0.0):
        return 0.0
    return amplitude
