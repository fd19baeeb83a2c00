"""NumPy signed distances for validation and pruning (no JAX, no tracing)."""

from __future__ import annotations

import numpy as np

__all__ = ["box_box_penetration", "box_box_separation"]


def box_box_separation(
    rotation1: np.ndarray,
    center1: np.ndarray,
    half1: np.ndarray,
    rotation2: np.ndarray,
    center2: np.ndarray,
    half2: np.ndarray,
) -> float:
    """Largest separating-axis gap between two boxes: > 0 apart, minus the penetration depth if overlapping."""
    axes = [*rotation1.T, *rotation2.T]
    for u in rotation1.T:
        for v in rotation2.T:
            c = np.cross(u, v)
            n = np.linalg.norm(c)
            if n > 1e-6:
                axes.append(c / n)
    a = np.array(axes)
    gaps = np.abs(a @ (center2 - center1)) - np.abs(a @ rotation1) @ half1 - np.abs(a @ rotation2) @ half2
    return float(gaps.max())


def box_box_penetration(
    rotation1: np.ndarray,
    center1: np.ndarray,
    half1: np.ndarray,
    rotation2: np.ndarray,
    center2: np.ndarray,
    half2: np.ndarray,
) -> float:
    """Penetration depth of two boxes (0 when apart or touching)."""
    return max(0.0, -box_box_separation(rotation1, center1, half1, rotation2, center2, half2))
