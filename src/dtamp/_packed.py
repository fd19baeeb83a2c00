"""A pytree of constant arrays passed to jitted kernels as one flat buffer per dtype.

The solver's kernels read about 150 small constant arrays (each family's
gather indices, parameters, weight and J^T J targets). Passed as a pytree,
every call checks and hands over each leaf: about 0.3 ms per call on
wall.yaml, a fifth of a cost evaluation. Packed, a call passes a few
buffers, and the kernel slices the leaves back out with static offsets,
which XLA folds into the ops that read them.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

__all__ = ["PackedTree"]


class PackedTree:
    """``tree``'s leaves, concatenated per dtype into device buffers.

    Attributes:
        buffers: One 1-D device array per dtype: what the kernels take.
    """

    def __init__(self, tree: Any):
        leaves, self._treedef = jax.tree_util.tree_flatten(tree)
        groups: dict[str, list[np.ndarray]] = {}
        self._layout: list[tuple[str, int, tuple[int, ...]]] = []
        for leaf in leaves:
            array = np.asarray(leaf)
            parts = groups.setdefault(array.dtype.str, [])
            offset = sum(p.size for p in parts)
            self._layout.append((array.dtype.str, offset, array.shape))
            parts.append(array.reshape(-1))
        self._dtypes = tuple(sorted(groups))
        # jax.device_put, not jnp.asarray: no small executable per shape.
        self.buffers: tuple[jax.Array, ...] = jax.device_put(tuple(np.concatenate(groups[k]) for k in self._dtypes))

    def unpack(self, buffers: tuple[jax.Array, ...]) -> Any:
        """The tree again, from ``buffers`` (inside a traced kernel)."""
        by_dtype = dict(zip(self._dtypes, buffers, strict=True))
        leaves = [
            jax.lax.slice(by_dtype[dtype], (offset,), (offset + int(np.prod(shape)),)).reshape(shape)
            for dtype, offset, shape in self._layout
        ]
        return jax.tree_util.tree_unflatten(self._treedef, leaves)
