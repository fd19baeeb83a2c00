"""A cache of exported (traced and lowered) solver kernels.

JAX's persistent compilation cache skips XLA compilation in a later process,
but JAX must still trace and lower a function to find its cache entry, and
for the solver's kernels that takes about a second. Here the lowered kernels
are stored with ``jax.export``, keyed by everything they depend on: the
dtamp source code, the JAX version and backend, and the problem's structure
and baked-in constants (see ``Problem._kernel_key``). A later process with
the same key deserializes them, and XLA compilation then hits JAX's cache.
Any failure falls back to tracing, so the cache can only cost time.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import jax

from dtamp._config import cache_dir


@lru_cache(maxsize=1)
def _source_digest() -> str:
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def digest(structure: str) -> str:
    """Cache key from a description of the problem's structure."""
    text = "|".join([_source_digest(), jax.__version__, jax.default_backend(), structure])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _folder() -> Path | None:
    base = cache_dir()
    return None if base is None else base / "dtamp-kernels"


def load_or_export(key: str | None, kernels: dict[str, tuple[Callable, tuple]]) -> dict[str, Callable] | None:
    """Exported kernels' ``call`` functions by name, from disk or freshly exported.

    Args:
        key: From ``Problem._kernel_key``; None disables this cache.
        kernels: name -> (jitted function, example arguments).

    Returns:
        None when the cache is disabled or unusable (use the jitted functions).
    """
    folder = _folder()
    if key is None or folder is None:
        return None
    from jax import export

    try:
        paths = {name: folder / f"{key}-{name}.bin" for name in kernels}
        if all(p.is_file() for p in paths.values()):
            return {name: export.deserialize(bytearray(p.read_bytes())).call for name, p in paths.items()}
        folder.mkdir(parents=True, exist_ok=True)
        out = {}
        for name, (function, args) in kernels.items():
            exported = export.export(function)(*args)  # pyright: ignore[reportArgumentType]
            _write_atomic(paths[name], exported.serialize())
            out[name] = exported.call
        return out
    except Exception:  # noqa: BLE001 - a broken cache entry must never break a solve
        return None


def _write_atomic(path: Path, data: bytes | bytearray) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
