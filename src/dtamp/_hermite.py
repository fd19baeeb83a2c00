"""Cubic Hermite splines: value and time derivative stored at every node.

A segment is given by its ``[a, va, b, vb]`` (start value, start derivative,
end value, end derivative) and its duration ``h``; ``s`` in [0, 1] is the
normalized time inside it. The same formulas serve JAX (inside residuals)
and NumPy (sampling results), through the ``xp`` argument.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def basis(s: Any, xp: Any = np) -> tuple[Any, Any, Any]:
    """Hermite basis weights for value, first and second derivative (in s).

    Returns:
        Three arrays of shape [..., 4]: weights of ``[a, h*va, b, h*vb]``.
    """
    s2 = s * s
    s3 = s2 * s
    value = xp.stack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2], axis=-1)
    first = xp.stack([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s], axis=-1)
    second = xp.stack([12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2], axis=-1)
    return value, first, second


def node_weights(s: Any, h: Any, xp: Any = np) -> tuple[Any, Any]:
    """Weights of a segment's raw rows ``[a, va, b, vb]`` in the value and in
    the time derivative at ``s``: both are linear in the rows, so a Jacobian
    with respect to (value, rate) chains to the rows with these."""
    wv, wd, _ = basis(s, xp)
    scale = xp.asarray([1.0, h, 1.0, h])
    return wv * scale, wd * scale / h


def chain_rows(value_weights: Any, d_value: Any, rate_weights: Any = None, d_rate: Any = None) -> Any:
    """Jacobian with respect to a segment's rows ``[a, va, b, vb]`` (flattened, ``4 d``)
    from the Jacobians ``[m, d]`` with respect to the value and, optionally, the rate
    at the point whose :func:`node_weights` are given."""
    out = d_value[:, None, :] * value_weights[None, :, None]
    if d_rate is not None:
        out = out + d_rate[:, None, :] * rate_weights[None, :, None]
    return out.reshape(out.shape[0], -1)


def evaluate(segment: Any, s: Any, h: Any, xp: Any = np) -> tuple[Any, Any, Any]:
    """Value, time derivative and second time derivative on one segment.

    Args:
        segment: [4, d] rows ``a, va, b, vb``.
        s: Normalized time in [0, 1] (scalar).
        h: Segment duration.
        xp: ``numpy`` or ``jax.numpy``.

    Returns:
        ``(x, dx/dt, d2x/dt2)``, each of shape [d].
    """
    wv, wd, wa = basis(s, xp)
    scaled = xp.stack([segment[0], h * segment[1], segment[2], h * segment[3]])
    return wv @ scaled, (wd @ scaled) / h, (wa @ scaled) / (h * h)


def sample(
    values: np.ndarray, derivatives: np.ndarray, times: np.ndarray, horizon: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample a spline given at N uniform nodes on [0, horizon].

    Args:
        values: [N, d] node values.
        derivatives: [N, d] node time derivatives.
        times: [K] query times in [0, horizon].
        horizon: Duration T.

    Returns:
        ``(x, dx/dt, d2x/dt2)`` each [K, d].
    """
    nodes = values.shape[0]
    h = horizon / (nodes - 1)
    seg = np.clip(np.floor(times / h).astype(int), 0, nodes - 2)
    s = times / h - seg
    wv, wd, wa = basis(s)
    stacked = np.stack([values[seg], h * derivatives[seg], values[seg + 1], h * derivatives[seg + 1]], axis=1)
    x = np.einsum("kc,kcd->kd", wv, stacked)
    dx = np.einsum("kc,kcd->kd", wd, stacked) / h
    ddx = np.einsum("kc,kcd->kd", wa, stacked) / (h * h)
    return x, dx, ddx
