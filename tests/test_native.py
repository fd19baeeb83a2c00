"""The native (Numba, XLA FFI) collision kernels (``DTAMP_NATIVE=on``) against their JAX reference."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import dtamp
from dtamp import _collision_native, _config
from dtamp._transcription import initial_guess
from dtamp.terms import collision as collision_terms

REPO = Path(__file__).resolve().parents[1]
THRESHOLD = 0.01


def _rotations(rng, count: int) -> np.ndarray:
    return Rotation.random(count, random_state=rng).as_matrix().reshape(count, 9)


def _pairs(kernel: str, rng, instances: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """[I, P, k] geometry and [P, c] constants of random pairs, many of them in contact."""
    shape = (instances, count)

    def points(k):
        return rng.normal(size=(*shape, k)) * 0.25

    def rotations():
        return _rotations(rng, instances * count).reshape(*shape, 9)

    if kernel == "cc":
        geometry = points(12)
        # Spheres (a == b) and parallel axes among them.
        geometry[:, ::7, 3:6] = geometry[:, ::7, 0:3]
        geometry[:, 1::7, 9:12] = geometry[:, 1::7, 6:9] + (geometry[:, 1::7, 3:6] - geometry[:, 1::7, 0:3])
        radii = rng.uniform(0.01, 0.1, (count, 2))
        # The half lengths are rigid-body constants: here those of the first sample.
        half = 0.5 * np.stack(
            [
                np.linalg.norm(geometry[0, :, 3:6] - geometry[0, :, 0:3], axis=-1),
                np.linalg.norm(geometry[0, :, 9:12] - geometry[0, :, 6:9], axis=-1),
            ],
            axis=1,
        )
        geometry[1:, :, 3:6] = geometry[1:, :, 0:3] + (geometry[0, :, 3:6] - geometry[0, :, 0:3])
        geometry[1:, :, 9:12] = geometry[1:, :, 6:9] + (geometry[0, :, 9:12] - geometry[0, :, 6:9])
        return geometry, np.concatenate([radii, half], axis=1)
    if kernel == "cb":
        geometry = np.concatenate([points(6), rotations(), points(3)], axis=-1)
        return geometry, np.c_[rng.uniform(0.01, 0.1, count), rng.uniform(0.02, 0.3, (count, 3))]
    if kernel == "bb":
        geometry = np.concatenate([rotations(), points(3), rotations(), points(3)], axis=-1)
        return geometry, rng.uniform(0.02, 0.3, (count, 6))
    if kernel == "cf":
        return points(6), np.c_[rng.uniform(0.01, 0.1, count), rng.normal(size=count) * 0.1]
    geometry = np.concatenate([rotations(), points(3)], axis=-1)
    return geometry, np.c_[rng.uniform(0.02, 0.3, (count, 3)), rng.normal(size=count) * 0.1]


def _exact(kernel: str, geometry: np.ndarray, constants: np.ndarray) -> np.ndarray:
    fn = collision_terms._KERNELS[kernel]
    out = jax.jit(jax.vmap(jax.vmap(fn), in_axes=(0, None)))(jnp.asarray(geometry), jnp.asarray(constants))
    return np.asarray(out).reshape(geometry.shape[0], -1)


@pytest.mark.parametrize("kernel", _collision_native.KERNELS)
def test_native_pair_values_equal_the_jax_distances(kernel):
    """Exact where a pair is near; elsewhere a lower bound that clears the threshold; switched pairs ignored."""
    rng = np.random.default_rng(3)
    instances, count = 40, 60
    geometry, constants = _pairs(kernel, rng, instances, count)
    width = geometry.shape[2]
    flat = geometry.reshape(instances, count * width)
    gather = np.arange(count * width).reshape(count, width)
    switched = rng.uniform(size=count) < 0.3
    factor = np.where(rng.uniform(size=instances) < 0.3, 0.0, 1.0)
    _collision_native.ensure_registered()
    native = jax.jit(
        lambda g, f: collision_terms._native_values(kernel, g, gather, jnp.asarray(constants), switched, f, THRESHOLD)
    )
    out = np.asarray(native(jnp.asarray(flat), jnp.asarray(factor)))
    exact = _exact(kernel, geometry, constants)
    assert out.shape == exact.shape
    if kernel in ("cf", "bf"):
        np.testing.assert_allclose(out, exact, rtol=0, atol=1e-14)
        return
    near = exact <= THRESHOLD + 1e-6
    if kernel in ("cb", "bb"):
        # The JAX broad phase: the same bounds, thresholds and ignored (switched-off) pairs.
        ignored = switched[None, :] & (factor[:, None] == 0.0)
        reference = collision_terms._culled_distances(
            kernel, jnp.asarray(geometry), jnp.asarray(constants), THRESHOLD, jnp.asarray(ignored)
        )
        np.testing.assert_allclose(out, reference, rtol=0, atol=1e-13)
        np.testing.assert_array_equal(out[ignored], THRESHOLD)
        near &= ~ignored
    else:
        # Capsule pairs (exact in the JAX path): a lower bound stands in only where it clears the threshold.
        bounded = np.abs(out - exact) > 1e-13
        assert bounded.sum() > 20
        assert np.all(out[bounded] > THRESHOLD + 1e-6)
        assert np.all(out[bounded] <= exact[bounded] + 1e-12)
    # Every pair within the threshold is computed exactly, and there are such pairs.
    assert near.sum() > 20
    np.testing.assert_allclose(out[near], exact[near], rtol=0, atol=1e-13)


def test_native_robot_tables_equal_the_jax_forward_kinematics(monkeypatch):
    """wall.yaml's robots: the Kinova's prismatic base joints and box platform, the Panda's capsules."""
    monkeypatch.setenv("DTAMP_NATIVE", "on")
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    x = initial_guess(problem) + np.random.default_rng(0).normal(size=problem.size) * 0.3
    tables = {table.key: table for family in problem.families for table, _ in family.shared}
    assert len(tables) == 2
    for table in tables.values():
        assert table.batch_function is not None
        local = jnp.asarray(x)[table.indices]
        params = jax.tree_util.tree_map(jnp.asarray, table.params)
        reference = jax.jit(jax.vmap(table.function))(local, params)
        native = jax.jit(table.batch_function)(local, params)
        np.testing.assert_allclose(native, reference, rtol=0, atol=1e-13)


def test_native_cost_equals_the_jax_cost(monkeypatch):
    """Cost, gradient and Hessian at a point with many pairs in contact, native kernels on and off.

    The linearization differentiates the instances the cost evaluation found
    violated, so equal gradients also mean equal active sets.
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    penalty = (scene.penalty.equality, scene.penalty.inequality)
    out = []
    for flag in ("on", "off"):
        monkeypatch.setenv("DTAMP_NATIVE", flag)
        problem = dtamp.build_problem(scene)
        x = initial_guess(problem) + np.random.default_rng(1).normal(size=problem.size) * 0.2
        cost = problem.cost(x, penalty)
        total, gradient, hessian, violations = problem.linearize(x, penalty)
        out.append((cost, total, gradient, hessian, violations))
    (native, reference) = out
    np.testing.assert_allclose(native[0], reference[0], rtol=1e-12)
    np.testing.assert_allclose(native[1], reference[1], rtol=1e-12)
    np.testing.assert_allclose(native[2], reference[2], rtol=1e-10, atol=1e-10 * np.abs(reference[2]).max())
    np.testing.assert_allclose(native[3], reference[3], rtol=1e-10, atol=1e-10 * np.abs(reference[3]).max())
    assert native[4] == pytest.approx(reference[4], rel=1e-12)
    assert reference[4]["environment_collision"] > 0


def test_native_kernels_are_opt_in(monkeypatch):
    monkeypatch.delenv("DTAMP_NATIVE", raising=False)
    assert not _config.native_kernels()
    monkeypatch.setenv("DTAMP_NATIVE", "off")
    assert not _config.native_kernels()
    monkeypatch.setenv("DTAMP_NATIVE", "on")
    assert _config.native_kernels() == (jax.default_backend() == "cpu")
    # Asked for without Numba: a warning, and the JAX code.
    real = _config.importlib.util.find_spec
    monkeypatch.setattr(_config.importlib.util, "find_spec", lambda name: None if name == "numba" else real(name))
    monkeypatch.setattr(_config, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="Numba is not installed"):
        assert not _config.native_kernels()
