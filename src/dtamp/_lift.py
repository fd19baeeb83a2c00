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


def lift_amplitude(scene: Scene, j: int, start: np.ndarray, goal: np.ndarray) -> float:
    """The amplitude ``A`` that takes object j's straight path over the obstacles it crosses.

    Args:
        scene: The scene (its obstacles, robots and ``solver.lift_clearance``).
        j: The object.
        start: Its start pose (position, rotation vector).
        goal: Its goal pose, as interpolated (the rotation vector nearest the start's).

    Returns:
        0 when the straight path crosses no obstacle, when collisions are
        off (the solve ignores obstacles then), or when some point of the
        lifted path would be out of every robot's reach (an obstacle taller
        than the robots can lift over: the path stays straight).

    An obstacle is crossed at a point of the path where the object's
    bounding box overlaps the obstacle's in x and y (with the clearance
    added) and the object's bottom is below the obstacle's top while its
    top is above the obstacle's bottom (a path under a shelf is not
    crossed). The object must then be lifted until its bottom is the
    clearance above that top. An obstacle the object stands on at its start
    or goal (a table) gets no clearance, so that the path may meet its top
    at the ends.
    """
    clearance = scene.solver.lift_clearance
    if not (scene.collision.enabled and scene.obstacles and scene.solver.lift_over_obstacles):
        return 0.0
    u = (np.arange(SAMPLES) + 0.5) / SAMPLES
    path = (1 - u)[:, None] * start + u[:, None] * goal
    half = 0.5 * scene.objects[j].size
    extent = _extents(path[:, 3:], half)
    end_extents = _extents(np.array([start[3:], goal[3:]]), half)
    need = np.zeros(SAMPLES)
    for obstacle in scene.obstacles:
        box = _world_box(obstacle)
        standing = any(_supports(p[:3], e, box) for p, e in zip((start, goal), end_extents, strict=True))
        margin = 0.0 if standing else clearance
        over = np.all(np.abs(path[:, :2] - box[0][:2]) < extent[:, :2] + box[1][:2] + margin, axis=1)
        top, bottom = box[0][2] + box[1][2], box[0][2] - box[1][2]
        crossing = over & (path[:, 2] - extent[:, 2] < top) & (path[:, 2] + extent[:, 2] > bottom)
        need = np.maximum(need, np.where(crossing, top + margin + extent[:, 2] - path[:, 2], 0.0))
    amplitude = float(np.max(need / np.sin(np.pi * u)))
    if amplitude <= 0.0:
        return 0.0
    lifted = path[:, :3] + np.outer(amplitude * np.sin(np.pi * u), [0.0, 0.0, 1.0])
    arms = [r for i, r in enumerate(scene.robots) if scene.drawer_of(i) is None]
    for point in lifted:
        if not any(np.linalg.norm(point - r.mount.position) <= r.model.reach() for r in arms):
            return 0.0
    return amplitude
