"""A cache of exported (traced and lowered) solver kernels.

JAX's persistent compilation cache skips XLA compilation in a later process,
but JAX must still trace and lower a function to find its cache entry, and
for the solver's kernels that takes about a second. Here the lowered kernels
are stored with ``jax.export``, keyed by everything they depend on: the
dtamp source code, the JAX version and backend, and the problem's structure
and baked-in constants (see ``Problem._kernel_key``). A later process with
the same key deserializes them, and XLA compilation then hits JAX's cache.
Any failure falls back to tracing, so the cache can only cost time.

Two more things are kept by the same key. The row count of every family's
instances (``jax.eval_shape`` of each residual: about 1.8 s of building
wall.yaml's problem) is stored next to the kernels. And within one process
the jitted kernels of the last few keys are remembered, so that a second
problem of the same structure (a parameter sweep, ``benchmarks/robustness.py``,
the test suite) neither loads nor compiles them again: loading wall.yaml's two
executables from JAX's cache took about 1.6 s of a 2.2 s ``Problem.compile``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import jax

from dtamp._config import cache_dir, native_kernels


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
    # Whether the kernels call dtamp's native targets (``DTAMP_NATIVE``, Numba installed).
    native = str(native_kernels())
    text = "|".join([_source_digest(), jax.__version__, jax.default_backend(), native, structure])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _native_targets() -> list[str]:
    if not native_kernels():
        return []
    from dtamp import _block_native, _collision_native, _kinematic_native

    return [*_collision_native.TARGETS, *_block_native.TARGETS, *_kinematic_native.TARGETS]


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
            # dtamp's own FFI targets (dtamp._native): registered in every process
            # before its kernels run, so safe to serialize.
            checks = [export.DisabledSafetyCheck.custom_call(t) for t in _native_targets()]
            exported = export.export(function, disabled_checks=checks)(*args)  # pyright: ignore[reportArgumentType]
            _write_atomic(paths[name], exported.serialize())
            out[name] = exported.call
        return out
    except Exception:  # noqa: BLE001 - a broken cache entry must never break a solve
        return None


#: Jitted kernels compiled in this process, by cache folder and key, the
#: most recently used last. Each holds its executables after the problems
#: that made them are gone, so only a few are kept.
_COMPILED: OrderedDict[tuple[str, str], Any] = OrderedDict()
COMPILED_KEPT = 4
#: Row counts per family by cache folder and key (what :func:`row_counts` read or counted).
_ROWS: dict[tuple[str, str], tuple[int, ...]] = {}


def _entry(key: str, folder: Path | None) -> tuple[str, str]:
    """What the in-process caches are keyed by: the cache folder (:func:`_folder`) as well as the
    key, so that a process that changes ``DTAMP_CACHE_DIR`` still writes its entries there."""
    return str(folder), key


def compiled(key: str | None) -> Any | None:
    """The kernels :func:`remember_compiled` kept for ``key`` in this process (None: not kept)."""
    if key is None:
        return None
    entry = _entry(key, _folder())
    value = _COMPILED.get(entry)
    if value is not None:
        _COMPILED.move_to_end(entry)
    return value


def remember_compiled(key: str | None, value: Any) -> None:
    """Keep ``value`` (a problem's jitted kernels) for later problems with ``key``."""
    if key is None:
        return
    entry = _entry(key, _folder())
    _COMPILED[entry] = value
    _COMPILED.move_to_end(entry)
    while len(_COMPILED) > COMPILED_KEPT:
        _COMPILED.popitem(last=False)


def forget_compiled() -> None:
    """Drop the kernels kept in this process (their executables are freed with the last problem using them)."""
    _COMPILED.clear()


def row_counts(key: str | None, families: int, count: Callable[[], Sequence[int]]) -> tuple[int, ...]:
    """The rows per instance of each of ``families`` families, read back by ``key`` or counted by ``count()``.

    The kernels' shapes follow from these counts, so the key that identifies
    the kernels identifies them too. A missing, unreadable or malformed entry
    (not ``families`` whole numbers) is counted again and stored; ``key``
    None (user terms) is always counted.
    """
    if key is None:
        return tuple(int(n) for n in count())
    folder = _folder()
    entry = _entry(key, folder)
    if entry in _ROWS and len(_ROWS[entry]) == families:
        return _ROWS[entry]
    path = None if folder is None else folder / f"{key}-rows.json"
    rows: tuple[int, ...] | None = None
    if path is not None and path.is_file():
        try:
            stored = json.loads(path.read_text())
            if (
                isinstance(stored, list)
                and len(stored) == families
                and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in stored)
            ):
                rows = tuple(stored)
        except (OSError, ValueError):
            pass  # unreadable: counted again below
    if rows is None:
        rows = tuple(int(n) for n in count())
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                _write_atomic(path, json.dumps(list(rows)).encode())
            except OSError:
                pass  # an unwritable cache only costs the count next time
    _ROWS[entry] = rows
    return rows


def _write_atomic(path: Path, data: bytes | bytearray) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
