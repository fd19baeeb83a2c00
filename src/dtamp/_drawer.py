"""Drawers (experiment V-C): a body that is both an object and a manipulator.

A drawer is declared in the scene by its cabinet (outer size and pose, the
local x axis pointing out of the front), its travel and its handle. dtamp
turns it into

* a one-joint robot (``RobotSpec``): a prismatic joint ``NAME_travel`` along
  the cabinet's x, in [0, travel], rest 0 (closed), whose links are the
  tray (bottom, front panel with the handle, back and side walls, each a box
  with collision geometry). Its end-effector frame is the tray centre at
  ``hold_height`` above the bottom, z down and x across the tray, so a block
  lying across the tray is "held" by the drawer exactly like a gripper holds
  it (grasp offset delta along the block, angle theta), with its association
  weight w_drawer,block;
* the cabinet's plates as scene obstacles (top, two sides, back); the top is a
  support surface, so objects can be put on the cabinet;
* a handle frame on the front panel: robot i actuates the drawer through the
  handle weight w_id, with the position constraint w_id (f_i - h_d) = 0 and
  the velocity constraint dh_d/dt - sum_i w_id df_i/dt = 0 (terms/drawer.py):
  the drawer moves only while a robot holds its handle.

The geometry is generated, not tuned: wall thickness 2 cm, 1.5 cm clearance
between the tray and the cabinet on every side (more than the default
collision margin of 1 cm), a handle bar 10 cm in front of the front panel so
that a gripper holding it keeps clear of the panel and the cabinet.
"""

from __future__ import annotations

import dataclasses
import hashlib
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from dtamp import _config
from dtamp._robot import RobotModel, load_robot_model, write_urdf_element

__all__ = ["DrawerGeometry", "drawer_geometry", "drawer_model"]

WALL = 0.02
CLEARANCE = 0.015
#: Height of the tray's back and side walls above its bottom plate.
TRAY_WALL_HEIGHT = 0.04
#: The handle's grasp point in front of the front panel (m): a gripper holding it
#: keeps clear of the panel and the cabinet.
HANDLE_STANDOFF = 0.10


@dataclasses.dataclass(frozen=True)
class DrawerGeometry:
    """Boxes of one drawer in the cabinet frame (x out of the front, z up, origin on the cabinet's bottom centre).

    Attributes:
        tray_boxes: name -> (center [3], size [3]) of the tray's parts at travel 0.
        cabinet_boxes: name -> (center, size) of the cabinet's plates.
        hold_frame: 4x4 tray frame that holds objects (z down, x across the tray).
        handle_frame: 4x4 grasp frame of the handle at travel 0 (z into the front, x along the bar).
        inner: Inner size of the tray (depth, width) and the bottom's top height.
    """

    tray_boxes: dict[str, tuple[np.ndarray, np.ndarray]]
    cabinet_boxes: dict[str, tuple[np.ndarray, np.ndarray]]
    hold_frame: np.ndarray
    handle_frame: np.ndarray
    inner: tuple[float, float, float]


def drawer_geometry(size: np.ndarray, hold_height: float, handle_height: float | None = None) -> DrawerGeometry:
    """The boxes of a cabinet of outer ``size`` (depth, width, height) with one drawer."""
    depth, width, height = (float(v) for v in size)
    cabinet = {
        "top": (np.array([0.0, 0.0, height - 0.5 * WALL]), np.array([depth, width, WALL])),
        "left": (np.array([0.0, 0.5 * (width - WALL), 0.5 * (height - WALL)]), np.array([depth, WALL, height - WALL])),
        "right": (
            np.array([0.0, -0.5 * (width - WALL), 0.5 * (height - WALL)]),
            np.array([depth, WALL, height - WALL]),
        ),
        "back": (
            np.array([-0.5 * (depth - WALL), 0.0, 0.5 * (height - WALL)]),
            np.array([WALL, width - 2 * WALL, height - WALL]),
        ),
    }
    # The tray fills the opening less the clearance on every side.
    tray_width = width - 2 * WALL - 2 * CLEARANCE
    front_height = height - WALL - 2 * CLEARANCE
    tray_depth = depth - WALL - CLEARANCE  # front panel flush with the cabinet front
    back_x, front_x = 0.5 * depth - tray_depth, 0.5 * depth
    bottom_z = CLEARANCE
    mid_x = 0.5 * (back_x + front_x)
    tray = {
        "bottom": (np.array([mid_x, 0.0, bottom_z + 0.5 * WALL]), np.array([tray_depth, tray_width, WALL])),
        "front": (
            np.array([front_x - 0.5 * WALL, 0.0, bottom_z + 0.5 * front_height]),
            np.array([WALL, tray_width, front_height]),
        ),
        "back_wall": (
            np.array([back_x + 0.5 * WALL, 0.0, bottom_z + WALL + 0.5 * TRAY_WALL_HEIGHT]),
            np.array([WALL, tray_width, TRAY_WALL_HEIGHT]),
        ),
        "left_wall": (
            np.array([mid_x, 0.5 * (tray_width - WALL), bottom_z + WALL + 0.5 * TRAY_WALL_HEIGHT]),
            np.array([tray_depth - 2 * WALL, WALL, TRAY_WALL_HEIGHT]),
        ),
        "right_wall": (
            np.array([mid_x, -0.5 * (tray_width - WALL), bottom_z + WALL + 0.5 * TRAY_WALL_HEIGHT]),
            np.array([tray_depth - 2 * WALL, WALL, TRAY_WALL_HEIGHT]),
        ),
    }
    floor_top = bottom_z + WALL
    hold = np.eye(4)
    # z down, x across the tray (world y of the cabinet), y = z cross x.
    hold[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    hold[:3, 3] = [mid_x, 0.0, floor_top + hold_height]
    handle = np.eye(4)
    # z towards the cabinet (-x), x along the bar (y), y = z cross x = -z of the cabinet.
    handle[:3, :3] = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    handle_z = bottom_z + 0.5 * front_height if handle_height is None else handle_height
    handle[:3, 3] = [front_x + HANDLE_STANDOFF, 0.0, handle_z]
    return DrawerGeometry(
        tray_boxes=tray,
        cabinet_boxes=cabinet,
        hold_frame=hold,
        handle_frame=handle,
        inner=(tray_depth - 2 * WALL, tray_width - 2 * WALL, floor_top),
    )


def _box_link(robot: ET.Element, name: str, center: np.ndarray, size: np.ndarray, collision: bool = True) -> None:
    link = ET.SubElement(robot, "link", {"name": name})
    for tag in ("visual", "collision") if collision else ("visual",):
        element = ET.SubElement(link, tag)
        ET.SubElement(element, "origin", {"xyz": " ".join(repr(float(v)) for v in center), "rpy": "0 0 0"})
        geometry = ET.SubElement(element, "geometry")
        ET.SubElement(geometry, "box", {"size": " ".join(repr(float(v)) for v in size)})


def _fixed(robot: ET.Element, name: str, parent: str, child: str) -> None:
    joint = ET.SubElement(robot, "joint", {"name": name, "type": "fixed"})
    ET.SubElement(joint, "parent", {"link": parent})
    ET.SubElement(joint, "child", {"link": child})
    ET.SubElement(joint, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})


def drawer_urdf(name: str, geometry: DrawerGeometry, travel: float, path: Path) -> Path:
    """Write the drawer's URDF: root ``cabinet``, prismatic ``NAME_travel``, link ``tray`` and its parts.

    The cabinet's plates are not in the URDF (they are scene obstacles);
    each tray part is its own link (one box each), fixed to ``tray``.
    """
    robot = ET.Element("robot", {"name": name})
    ET.SubElement(robot, "link", {"name": "cabinet"})
    ET.SubElement(robot, "link", {"name": "tray"})
    joint = ET.SubElement(robot, "joint", {"name": f"{name}_travel", "type": "prismatic"})
    ET.SubElement(joint, "parent", {"link": "cabinet"})
    ET.SubElement(joint, "child", {"link": "tray"})
    ET.SubElement(joint, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
    ET.SubElement(joint, "axis", {"xyz": "1 0 0"})
    ET.SubElement(joint, "limit", {"lower": "0.0", "upper": repr(float(travel)), "effort": "100", "velocity": "1"})
    for part, (center, size) in geometry.tray_boxes.items():
        _box_link(robot, f"tray_{part}", center, size)
        _fixed(robot, f"tray_to_{part}", "tray", f"tray_{part}")
    # The handle: drawn, no collision geometry (the gripper closes on it).
    handle = geometry.handle_frame[:3, 3]
    _box_link(
        robot,
        "handle",
        handle - np.array([0.5 * HANDLE_STANDOFF, 0.0, 0.0]),
        np.array([HANDLE_STANDOFF, 0.12, 0.02]),
        False,
    )
    _fixed(robot, "tray_to_handle", "tray", "handle")
    return write_urdf_element(robot, path)


def drawer_model(name: str, size: np.ndarray, travel: float, hold_height: float) -> tuple[RobotModel, DrawerGeometry]:
    """The drawer's one-joint robot model (URDF in the dtamp cache) and its geometry."""
    geometry = drawer_geometry(size, hold_height)
    key = hashlib.sha256(repr((name, np.round(size, 9).tolist(), travel, hold_height)).encode()).hexdigest()[:12]
    folder = _config.cache_dir()
    folder = (folder / "robots") if folder is not None else Path(tempfile.mkdtemp(prefix="dtamp-robots-"))
    path = drawer_urdf(name, geometry, travel, folder / f"drawer_{key}.urdf")
    model = load_robot_model(
        path, flange_link="tray", ee_offset=geometry.hold_frame, name="drawer", default_rest=np.zeros(1)
    )
    return model, geometry
