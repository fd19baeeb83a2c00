"""Process-wide JAX settings: float64, and a persistent compilation cache.

The cache lives in ``$DTAMP_CACHE_DIR`` or else ``$XDG_CACHE_HOME/dtamp/jax``
(``~/.cache/dtamp/jax``); set ``DTAMP_CACHE_DIR=off`` to disable it. JAX only
writes entries that took longer than its minimum compile time to build, so
that minimum is set to zero: the solver's kernels are many small programs.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def cache_dir() -> Path | None:
    """The compilation cache folder, or None when disabled."""
    configured = os.environ.get("DTAMP_CACHE_DIR")
    if configured is not None:
        return None if configured.lower() in ("", "off", "0", "none") else Path(configured).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dtamp" / "jax"


def configure() -> None:
    """Apply the settings (idempotent)."""
    jax.config.update("jax_enable_x64", True)
    folder = cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: run without a cache rather than fail
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


configure()
