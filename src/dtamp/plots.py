"""Plots of a written plan (``dtamp plot DIR``), rendered headless with matplotlib (Agg).

* ``weights.png``: the association weights ``w_ij(t)`` per object, events marked;
* ``grasp_weights.png``: grasp-orientation weights gamma (Fig. 11 style), only
  when result.json has ``grasp_orientation_weights`` (see ``docs/result-format.md``);
* ``objective.png``: objective and largest constraint violation per iteration;
* ``filmstrip.png``: the scene at the start and at each event, the robots
  drawn with their URDF visual meshes.

Reads only result.json and the URDFs (through :mod:`dtamp.resultfile`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dtamp.resultfile import Kinematics, PlanFile, pose_to_matrix

__all__ = ["DPI", "FILMSTRIP_PANEL", "filmstrip_times", "plot_all"]

#: Resolution of every figure, and the sizes (inches) that give their pixel sizes.
DPI = 100
WEIGHTS_WIDTH, WEIGHTS_ROW = 10.0, 2.5  # weights.png: 1000 x 250 per object (+ 50)
OBJECTIVE_SIZE = (10.0, 4.0)  # objective.png: 1000 x 400
FILMSTRIP_PANEL = (4.0, 3.0)  # filmstrip.png: 400 x 300 per keyframe, in one row
FILMSTRIP_MAX_FACES = 12000  # per robot, after decimation
MPL_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return color[0] / 255.0, color[1] / 255.0, color[2] / 255.0


def _event_label(event: dict[str, Any]) -> str:
    if event["type"] == "handover":
        return f"handover {event['from']}->{event['to']}"
    return f"{event['type']} {event['robot']}"


def plot_weights(plan: PlanFile, path: Path) -> Path:
    """``weights.png``: one panel per object, one line per robot."""
    from dtamp.view._draw import robot_color

    plt = _pyplot()
    rows = max(len(plan.objects), 1)
    fig, axes = plt.subplots(rows, 1, figsize=(WEIGHTS_WIDTH, WEIGHTS_ROW * rows + 0.5), dpi=DPI, squeeze=False)
    for ax, obj in zip(axes[:, 0], plan.objects, strict=False):
        for i, robot in enumerate(plan.robots):
            ax.plot(plan.t, plan.weight(robot.name, obj.name), color=_rgb(robot_color(i)), lw=2, label=robot.name)
        for event in plan.events:
            if event["object"] == obj.name:
                ax.axvline(float(event["t"]), color="0.4", ls="--", lw=1)
                ax.text(float(event["t"]), 1.12, _event_label(event), fontsize=8, ha="center", va="bottom")
        ax.axhline(0.5, color="0.8", lw=0.8, ls=":")
        ax.set_xlim(0.0, plan.horizon)
        ax.set_ylim(-0.08, 1.3)
        ax.set_ylabel(f"w  ({obj.name})")
        ax.legend(loc="center right", fontsize=8, ncol=min(len(plan.robots), 5))
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(f"{plan.scene}: association weights", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_grasp_weights(plan: PlanFile, path: Path) -> Path | None:
    """``grasp_weights.png`` when result.json has ``grasp_orientation_weights`` (pair key -> label -> K values)."""
    raw = plan.data.get("grasp_orientation_weights")
    if not isinstance(raw, dict) or not raw:
        return None
    plt = _pyplot()
    keys = sorted(raw)
    fig, axes = plt.subplots(
        len(keys), 1, figsize=(WEIGHTS_WIDTH, WEIGHTS_ROW * len(keys) + 0.5), dpi=DPI, squeeze=False
    )
    for ax, key in zip(axes[:, 0], keys, strict=True):
        for c, (label, values) in enumerate(raw[key].items()):  # in the file's order (0, 90, 180, 270 deg)
            ax.plot(plan.t, np.asarray(values, dtype=float), color=MPL_COLORS[c % len(MPL_COLORS)], lw=2, label=label)
        ax.set_xlim(0.0, plan.horizon)
        ax.set_ylim(-0.08, 1.1)
        ax.set_ylabel(key)
        ax.legend(loc="center right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(f"{plan.scene}: grasp-orientation weights", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_objective(plan: PlanFile, path: Path) -> Path:
    """``objective.png``: objective and largest violation against iteration (log scale)."""
    plt = _pyplot()
    history = plan.history
    fig, (left, right) = plt.subplots(1, 2, figsize=OBJECTIVE_SIZE, dpi=DPI)
    if history:
        it = np.array([h["iteration"] for h in history], dtype=float)
        left.semilogy(it, np.maximum([float(h["objective"]) for h in history], 1e-12), color=MPL_COLORS[0], lw=2)
        right.semilogy(it, np.maximum([float(h["max_violation"]) for h in history], 1e-12), color=MPL_COLORS[3], lw=2)
        tolerance = (plan.data.get("solver") or {}).get("tolerance")
        if tolerance:
            right.axhline(float(tolerance), color="0.4", ls="--", lw=1, label="tolerance")
            right.legend(fontsize=8)
        warmup = int((plan.data.get("solver") or {}).get("warmup_iterations") or 0)
        for ax in (left, right):
            if warmup:
                ax.axvspan(0.5, warmup + 0.5, color="0.9", zorder=0)
    else:
        for ax in (left, right):
            ax.text(0.5, 0.5, "no iterations recorded", ha="center", va="center", transform=ax.transAxes)
    left.set_title("objective")
    right.set_title("largest constraint violation")
    for ax in (left, right):
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"{plan.scene}: Gauss-Newton iterations (grey: warm-up)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- filmstrip


def _decimate(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid of ``cell`` metres (merges vertices, drops collapsed faces)."""
    keys = np.floor(vertices / cell).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    new_vertices = vertices[first]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = np.unique(np.sort(f[keep], axis=1), axis=0) if keep.any() else f[keep]
    return new_vertices, f


def _robot_meshes(kin: Kinematics) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Link -> one decimated mesh (link frame) with at most about FILMSTRIP_MAX_FACES faces per robot."""
    from dtamp.view._draw import link_visuals

    per_link = {}
    for link, meshes in link_visuals(kin).items():
        vertices, faces, offset = [], [], 0
        for v, f in meshes:
            vertices.append(v)
            faces.append(f + offset)
            offset += len(v)
        per_link[link] = (np.concatenate(vertices), np.concatenate(faces))
    total = sum(len(f) for _, f in per_link.values())
    cell = 0.004
    out = per_link
    while total > FILMSTRIP_MAX_FACES and cell < 0.1:
        out = {link: _decimate(v, f, cell) for link, (v, f) in per_link.items()}
        total = sum(len(f) for _, f in out.values())
        cell *= 1.5
    return out


def _box(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half = 0.5 * np.asarray(size, dtype=float)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, faces


def filmstrip_times(plan: PlanFile) -> list[tuple[float, str]]:
    """Keyframe times and captions: the start, then each event (events at one time share a frame)."""
    frames: list[tuple[float, str]] = [(0.0, "start")]
    for event in plan.events:
        t = float(event["t"])
        caption = f"{_event_label(event)} ({event['object']})"
        if abs(frames[-1][0] - t) < 1e-9:
            frames[-1] = (t, caption if frames[-1][1] == "start" else f"{frames[-1][1]}; {caption}")
        else:
            frames.append((t, caption))
    return frames


def _shade(triangles: np.ndarray, color: tuple[float, float, float]) -> np.ndarray:
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    norms = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = normals / np.where(norms > 0, norms, 1.0)
    light = np.array([-0.35, -0.6, 0.72])
    light = light / np.linalg.norm(light)
    factor = 0.45 + 0.55 * np.abs(normals @ light)
    return np.clip(np.asarray(color)[None, :] * factor[:, None], 0.0, 1.0)


def plot_filmstrip(plan: PlanFile, path: Path) -> Path:
    """``filmstrip.png``: one 3D panel per keyframe (:func:`filmstrip_times`)."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from dtamp.view._draw import box_edges, object_color, robot_color, scene_bounds

    plt = _pyplot()
    frames = filmstrip_times(plan)
    kins = [Kinematics(Path(r.urdf), r.joint_names) if r.urdf is not None else None for r in plan.robots]
    meshes = [_robot_meshes(k) if k is not None else {} for k in kins]
    lo, hi = scene_bounds(plan)
    lo = np.minimum(lo - 0.35, [np.inf, np.inf, 0.0])
    lo[2] = min(lo[2], min((float(s.get("height", 0.0)) for s in plan.surfaces), default=0.0))
    hi = hi + 0.35
    hi[2] = max(hi[2], lo[2] + 0.9)
    fig = plt.figure(figsize=(FILMSTRIP_PANEL[0] * len(frames), FILMSTRIP_PANEL[1]), dpi=DPI)
    for f, (t, caption) in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), f + 1, projection="3d")
        ax.computed_zorder = False  # floor, then the meshes (depth-sorted among themselves), then outlines
        triangles, colors = [], []
        ee_world: dict[str, np.ndarray] = {}
        for i, (robot, kin) in enumerate(zip(plan.robots, kins, strict=True)):
            if kin is None:
                continue
            poses = kin.link_poses(robot.joints_at([t])[0][0])
            ee_world[robot.name] = poses.get(robot.ee_link, np.eye(4))
            for link, (v, faces) in meshes[i].items():
                world = v @ poses[link][:3, :3].T + poses[link][:3, 3]
                tri = world[faces]
                triangles.append(tri)
                colors.append(_shade(tri, _rgb(robot_color(i))))
        for j, obj in enumerate(plan.objects):
            holder = plan.holder(obj.name, t)
            grasp = plan.grasps.get(f"{holder}/{obj.name}") or {}
            if holder in ee_world and "object_in_ee" in grasp:
                mat = ee_world[holder] @ pose_to_matrix(grasp["object_in_ee"])
            else:
                mat = pose_to_matrix(obj.pose_at(t))
            v, faces = _box(obj.size)
            tri = (v @ mat[:3, :3].T + mat[:3, 3])[faces]
            triangles.append(tri)
            colors.append(_shade(tri, _rgb(object_color(j))))
            goal = pose_to_matrix(obj.goal)
            edges = box_edges(obj.size) @ goal[:3, :3].T + goal[:3, 3]
            ax.add_collection3d(Line3DCollection(edges, colors=[_rgb(object_color(j))], linewidths=1.2, zorder=3))
        for obstacle in plan.obstacles:
            mat = pose_to_matrix(obstacle.pose)
            v, faces = _box(obstacle.size)
            tri = (v @ mat[:3, :3].T + mat[:3, 3])[faces]
            triangles.append(tri)
            colors.append(_shade(tri, (0.55, 0.5, 0.45)))
        if triangles:
            tris = np.concatenate(triangles)
            ax.add_collection3d(Poly3DCollection(tris, facecolors=np.concatenate(colors), edgecolors="none", zorder=2))
        # The floor as a grid at z = 0 (surface heights for table tops).
        for surface in plan.surfaces:
            z = float(surface.get("height", 0.0))
            if surface.get("center") is None:
                xs = np.arange(np.ceil(lo[0] * 4) / 4, hi[0] + 1e-9, 0.25)
                ys = np.arange(np.ceil(lo[1] * 4) / 4, hi[1] + 1e-9, 0.25)
                lines = [[(x, ys[0], z), (x, ys[-1], z)] for x in xs] + [[(xs[0], y, z), (xs[-1], y, z)] for y in ys]
                ax.add_collection3d(Line3DCollection(lines, colors=["0.85"], linewidths=0.6, zorder=0))
            else:
                (cx, cy), (ex, ey) = surface["center"], surface["extent"]
                corners = [
                    [(cx - ex / 2, cy - ey / 2, z), (cx + ex / 2, cy - ey / 2, z), (cx + ex / 2, cy + ey / 2, z)],
                    [(cx - ex / 2, cy - ey / 2, z), (cx + ex / 2, cy + ey / 2, z), (cx - ex / 2, cy + ey / 2, z)],
                ]
                ax.add_collection3d(
                    Poly3DCollection(corners, facecolors=[(0.8, 0.75, 0.68)], edgecolors="none", zorder=1)
                )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo), zoom=1.2)
        ax.view_init(elev=28, azim=-72)
        ax.set_axis_off()
        fig.text((f + 0.5) / len(frames), 0.97, f"t = {t:.2f} s\n{caption}", ha="center", va="top", fontsize=9)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=-0.08, top=0.98, wspace=0.0)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_all(plan: PlanFile, out: str | Path) -> list[Path]:
    """Write every plot of ``plan`` into folder ``out``; returns the files written."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = [plot_weights(plan, folder / "weights.png")]
    grasp = plot_grasp_weights(plan, folder / "grasp_weights.png")
    if grasp is not None:
        written.append(grasp)
    written.append(plot_objective(plan, folder / "objective.png"))
    written.append(plot_filmstrip(plan, folder / "filmstrip.png"))
    return written
