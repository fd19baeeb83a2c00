"""Resting orientations of cuboids and the height of the resting surfaces.

A cuboid has six resting orientations ``d``: local axis ``d // 2`` points
down (``-z`` in the world) with sign ``+1`` for even ``d`` and ``-1`` for odd.
The solver needs the surface height to be smooth in x, y, so table tops are
blended into the floor with steep sigmoids (width :data:`EDGE_WIDTH`); the
independent checker uses the exact, discontinuous height field.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from dtamp._scene import SurfaceSpec

RESTING_ORIENTATIONS = 6
#: Sigmoid width (m) used to blend table edges into the floor.
EDGE_WIDTH = 0.005


def resting_axis_sign(d: int) -> tuple[int, float]:
    """Local axis index and sign pointing down in resting orientation ``d``."""
    return d // 2, (1.0 if d % 2 == 0 else -1.0)


def resting_face(rotation: np.ndarray, tol: float = 1e-3) -> tuple[int, float] | None:
    """Which local axis (and sign) points down, or None if no face is down."""
    down_local = rotation.T @ np.array([0.0, 0.0, -1.0])
    axis = int(np.argmax(np.abs(down_local)))
    if abs(abs(down_local[axis]) - 1.0) > tol:
        return None
    return axis, float(np.sign(down_local[axis]))


def resting_index(rotation: np.ndarray) -> int | None:
    """The resting orientation ``d`` of a rotation, or None."""
    face = resting_face(rotation)
    if face is None:
        return None
    axis, sign = face
    return 2 * axis + (0 if sign > 0 else 1)


def surface_height_np(surfaces: Sequence[SurfaceSpec], xy: np.ndarray) -> float:
    """Exact height of the highest surface under ``xy`` (``-inf`` if none)."""
    best = -np.inf
    for surface in surfaces:
        if surface.bounded:
            assert surface.center is not None and surface.extent is not None
            if np.all(np.abs(np.asarray(xy) - surface.center) <= 0.5 * surface.extent + 1e-9):
                best = max(best, surface.height)
        else:
            best = max(best, surface.height)
    return float(best)


def surface_height_params(surfaces: Sequence[SurfaceSpec]) -> dict[str, np.ndarray]:
    """Arrays describing the surfaces for :func:`smooth_surface_height`."""
    floor = [s.height for s in surfaces if not s.bounded]
    tables = [s for s in surfaces if s.bounded]
    base = floor[0] if floor else 0.0
    return {
        "floor": np.array(base),
        "center": np.array([s.center for s in tables]).reshape(-1, 2),
        "half_extent": np.array([0.5 * np.asarray(s.extent) for s in tables]).reshape(-1, 2),
        "rise": np.array([s.height - base for s in tables]).reshape(-1),
    }


def smooth_surface_height(params: dict[str, jax.Array] | dict[str, np.ndarray], xy: jax.Array) -> jax.Array:
    """Floor height plus each table's rise times a smooth footprint indicator."""
    floor = jnp.asarray(params["floor"])
    if params["rise"].shape[0] == 0:
        return floor
    offset = jnp.abs(xy[None, :] - params["center"]) - params["half_extent"]
    inside = jnp.prod(jax.nn.sigmoid(-offset / EDGE_WIDTH), axis=1)
    return floor + jnp.sum(inside * params["rise"])
