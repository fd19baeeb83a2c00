"""Constant arrays packed into one buffer per dtype for the kernels (``dtamp._packed``)."""

from __future__ import annotations

import jax
import numpy as np

from dtamp._packed import PackedTree


def test_packed_tree_gives_back_every_leaf_inside_a_kernel():
    rng = np.random.default_rng(0)
    tree = (
        {"indices": rng.integers(0, 100, (7, 5)).astype(np.int32), "mount": rng.normal(size=(4, 4))},
        [np.float64(2.5), np.zeros((0, 3)), rng.normal(size=(2, 3, 4))],
        (np.arange(6, dtype=np.int32), np.array([True, False, True])),
    )
    packed = PackedTree(tree)
    # Three dtypes (float64, int32, bool): three buffers, whatever the number of leaves.
    assert len(packed.buffers) == 3
    out = jax.jit(packed.unpack)(packed.buffers)
    expected, treedef = jax.tree_util.tree_flatten(tree)
    got, got_def = jax.tree_util.tree_flatten(out)
    assert got_def == treedef
    for a, b in zip(got, expected, strict=True):
        assert a.shape == np.shape(b) and a.dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
