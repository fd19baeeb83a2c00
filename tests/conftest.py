"""Shared fixtures: solved chain scenes (solved once per test session)."""

from __future__ import annotations

import os

# Single-threaded BLAS: two threads on two shared cores measured 10x slower.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import dtamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


@pytest.fixture(scope="session")
def solved(tmp_path_factory):
    """Solve a scene once per session; returns (result, folder with result.json)."""
    cache: dict[str, tuple[dtamp.Result, Path]] = {}

    def get(name: str) -> tuple[dtamp.Result, Path]:
        if name not in cache:
            scene = dtamp.load_scene(SCENES / "paper" / f"{name}.yaml")
            result = dtamp.solve(scene)
            folder = tmp_path_factory.mktemp(name)
            result.save(folder)
            cache[name] = (result, folder)
        return cache[name]

    return get


def compiled_batch(fn):
    """``fn`` vmapped over its first axes and compiled.

    Tests evaluate residuals and their derivatives this way, one compiled
    call per family, not instance by instance through JAX's eager dispatch:
    a collision family's residual measured 3-6x slower eagerly than compiled
    (the eager path compiles every operation on its own), which made the
    Jacobian tests the largest part of a cold CI run.
    """
    import jax

    return jax.jit(jax.vmap(fn))


def instances_of(family, x, picks):
    """The gathered variables [K, n] and batched parameters of ``family``'s instances ``picks`` at ``x``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    picks = np.asarray(picks)
    return jnp.asarray(np.asarray(x)[family.indices[picks]]), jax.tree_util.tree_map(
        lambda a: jnp.asarray(a)[picks], family.params
    )


def finite_differences(residual, local, params, eps: float = 1e-6):
    """``residual`` and its central-difference Jacobian at K instances, in one compiled call.

    Args:
        residual: The per-instance residual function.
        local: Gathered variables, [K, n].
        params: The K instances' parameters (batched).
        eps: The difference step.

    Returns:
        The values [K, rows] and the Jacobians [K, rows, n].
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    # Every instance's point and its 2n shifted points in one batch: one
    # compiled residual per family (the program a value check needs anyway).
    local = np.asarray(local)
    count, n = local.shape
    steps = eps * np.eye(n)
    points = np.concatenate([local[:, None, :], local[:, None, :] + steps, local[:, None, :] - steps], axis=1)
    repeated = jax.tree_util.tree_map(lambda a: jnp.repeat(jnp.asarray(a), 2 * n + 1, axis=0), params)
    values = np.asarray(compiled_batch(residual)(jnp.asarray(points.reshape(count * (2 * n + 1), n)), repeated))
    values = values.reshape(count, 2 * n + 1, -1)
    jacobian = (values[:, 1 : n + 1] - values[:, n + 1 :]) / (2 * eps)
    return values[:, 0], np.swapaxes(jacobian, 1, 2)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_kernels():
    """Drop JAX's in-memory executables after each test module.

    The clean-clone CI process crashed inside XLA (serializing a new
    executable for the persistent cache) after about 65 tests that had
    compiled many large kernels; later compiles in a module then read the
    persistent cache instead of keeping every executable alive.
    """
    yield
    import jax

    from dtamp import _kernel_cache

    _kernel_cache.forget_compiled()
    jax.clear_caches()
