"""Continue a solve from a written result.json (``dtamp solve --warm-start DIR``).

The file's spline nodes, segment weights and grasp parameters are matched to
the new scene *by name*: robots and objects present in both take the file's
trajectories, new ones keep the default initialization, so the objective,
penalties, obstacles and even the horizon or the number of nodes may change
between the two solves. Splines are resampled exactly when the node times
differ (time scaled by the ratio of the horizons); piecewise-constant
weights are read at the new segments' midpoints.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dtamp import _hermite
from dtamp._transcription import Problem, initial_guess

__all__ = ["WarmStartError", "initial_from_result", "load_warm_start"]


class WarmStartError(ValueError):
    """A result.json cannot seed this scene; names the file, field and reason."""

    def __init__(self, file: str, field: str, reason: str):
        self.file, self.field, self.reason = file, field, reason
        super().__init__(f"{file}: {field}: {reason}" if field else f"{file}: {reason}")


def load_warm_start(problem: Problem, folder: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read ``folder/result.json`` (or a result.json path) and seed ``problem``.

    Returns:
        The initial iterate and one line per robot or object taken from the file.

    Raises:
        WarmStartError: The file is missing, unreadable or does not fit.
    """
    path = Path(folder)
    if path.is_dir():
        path = path / "result.json"
    if not path.is_file():
        raise WarmStartError(str(path), "", "no such file")
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WarmStartError(str(path), "", f"not a readable JSON file ({exc})") from None
    return initial_from_result(problem, document, str(path))


def _array(document: Any, field: str, file: str, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        value = np.asarray(document, dtype=float)
    except (TypeError, ValueError):
        raise WarmStartError(file, field, "expected an array of numbers") from None
    if value.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(value.shape, shape, strict=False)
    ):
        expected = " x ".join("?" if s is None else str(s) for s in shape)
        raise WarmStartError(file, field, f"expected shape {expected}, got {' x '.join(map(str, value.shape))}")
    if not np.all(np.isfinite(value)):
        raise WarmStartError(file, field, "contains non-finite values")
    return value


def _resample_nodes(values: np.ndarray, rates: np.ndarray, old_horizon: float, horizon: float, nodes: int):
    """Values and rates at ``nodes`` uniform times on [0, horizon] of a spline on [0, old_horizon]."""
    scale = old_horizon / horizon
    times = np.linspace(0.0, old_horizon, nodes)
    x, dx, _ = _hermite.sample(values, rates, times, old_horizon)
    return x, dx * scale


def _resample_segments(values: np.ndarray, segments: int) -> np.ndarray:
    """Piecewise-constant ``values`` [S0, ...] read at the midpoints of ``segments`` new segments.

    In normalized time t / T the two horizons map onto each other.
    """
    old_segments = values.shape[0]
    midpoints = (np.arange(segments) + 0.5) / segments
    index = np.clip(np.floor(midpoints * old_segments).astype(int), 0, old_segments - 1)
    return values[index]


def initial_from_result(problem: Problem, document: dict, file: str = "result.json") -> tuple[np.ndarray, list[str]]:
    """The initial iterate for ``problem`` from a parsed result.json document."""
    if not isinstance(document, dict) or not str(document.get("schema", "")).startswith("dtamp.result/"):
        raise WarmStartError(file, "schema", "not a dtamp result file")
    scene, layout = problem.scene, problem.layout
    x = initial_guess(problem)
    taken: list[str] = []
    try:
        old_horizon = float(document["horizon"])
        old_nodes = int(document["nodes"])
    except (KeyError, TypeError, ValueError):
        raise WarmStartError(file, "horizon", "missing horizon or nodes") from None
    if old_nodes < 2 or not old_horizon > 0:
        raise WarmStartError(file, "nodes", f"needs at least two nodes and a positive horizon, got {old_nodes}")
    nodes, horizon, segments = scene.nodes, scene.horizon, scene.segments

    robots = {r.get("name"): (k, r) for k, r in enumerate(document.get("robots") or []) if isinstance(r, dict)}
    for i, robot in enumerate(scene.robots):
        if robot.name not in robots:
            continue
        k, entry = robots[robot.name]
        field = f"robots[{k}]"
        if "node_q" not in entry or "node_qd" not in entry:
            raise WarmStartError(file, f"{field}.node_q", "missing (the file predates spline nodes; solve again)")
        dof = robot.model.dof
        q = _array(entry["node_q"], f"{field}.node_q", file, (old_nodes, None))
        if q.shape[1] != dof:
            raise WarmStartError(
                file, f"{field}.node_q", f"robot '{robot.name}' has {q.shape[1]} joints there, {dof} in the scene"
            )
        qd = _array(entry["node_qd"], f"{field}.node_qd", file, (old_nodes, dof))
        x[layout.joint[i]], x[layout.joint_rate[i]] = _resample_nodes(q, qd, old_horizon, horizon, nodes)
        taken.append(f"robot {robot.name}")

    objects = {o.get("name"): (k, o) for k, o in enumerate(document.get("objects") or []) if isinstance(o, dict)}
    for j, obj in enumerate(scene.objects):
        if obj.name not in objects:
            continue
        k, entry = objects[obj.name]
        field = f"objects[{k}]"
        if "node_pose" not in entry or "node_pose_rate" not in entry:
            raise WarmStartError(file, f"{field}.node_pose", "missing (the file predates spline nodes; solve again)")
        pose = _array(entry["node_pose"], f"{field}.node_pose", file, (old_nodes, 6))
        rate = _array(entry["node_pose_rate"], f"{field}.node_pose_rate", file, (old_nodes, 6))
        x[layout.pose[j]], x[layout.pose_rate[j]] = _resample_nodes(pose, rate, old_horizon, horizon, nodes)
        if "segment_rest" in entry:
            rest = _array(entry["segment_rest"], f"{field}.segment_rest", file, (old_nodes - 1, None))
            if rest.shape[1] == layout.rest[j].shape[1]:
                x[layout.rest[j]] = _resample_segments(rest, segments)
        taken.append(f"object {obj.name}")

    segment_weights = document.get("segment_weights") or {}
    grasps = document.get("grasps") or {}
    for i, robot in enumerate(scene.robots):
        for j, obj in enumerate(scene.objects):
            key = f"{robot.name}/{obj.name}"
            if key in segment_weights:
                w = _array(segment_weights[key], f"segment_weights.{key}", file, (old_nodes - 1,))
                x[layout.weight[i, j]] = _resample_segments(w, segments)
            grasp = grasps.get(key)
            if isinstance(grasp, dict) and "delta" in grasp and "theta" in grasp:
                x[layout.delta[i, j]] = float(_array(grasp["delta"], f"grasps.{key}.delta", file, ()))
                x[layout.theta[i, j]] = float(_array(grasp["theta"], f"grasps.{key}.theta", file, ()))
    if not taken:
        raise WarmStartError(file, "robots", "no robot or object of the scene is in the file (names must match)")
    return x, taken
