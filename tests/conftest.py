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


def finite_difference_jacobian(residual, local, params, eps: float = 1e-6):
    """Central differences of ``residual(local, params)`` in every component of ``local`` (one batched call)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    steps = eps * jnp.eye(local.shape[0])
    batched = jax.jit(jax.vmap(residual, in_axes=(0, None)))
    return np.asarray((batched(local + steps, params) - batched(local - steps, params)).T / (2 * eps))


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

    jax.clear_caches()
