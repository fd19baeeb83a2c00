"""Process-wide JAX settings: float64, a persistent compilation cache, XLA CPU flags.

The cache lives in ``$DTAMP_CACHE_DIR`` or else ``$XDG_CACHE_HOME/dtamp/jax``
(``~/.cache/dtamp/jax``); set ``DTAMP_CACHE_DIR=off`` to disable it. JAX only
writes entries that took longer than its minimum compile time to build, so
that minimum is set to zero: the solver's kernels are many small programs.

XLA's CPU compiler hands some reductions and dots to YNNPACK fusions, made
for large tensors; on the solver's small float64 batches they are slower
than XLA's own loops (docs/method.md, "Kernel calls"), so dtamp turns them
off through ``XLA_FLAGS`` before JAX starts its backend
(:data:`XLA_CPU_FLAGS`). A flag already in ``XLA_FLAGS`` is left as the
user set it; ``DTAMP_XLA_FLAGS=off`` adds none. Only jaxlib releases the
flags were measured on get them: XLA aborts the process on a flag it does
not know, and these are experimental.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

#: XLA flags dtamp adds, and the jaxlib (major, minor) releases they are known to.
XLA_CPU_FLAGS: dict[str, str] = {"xla_cpu_experimental_ynn_fusion_type": ""}
XLA_FLAGS_RELEASES: tuple[tuple[int, int], ...] = ((0, 10),)


def cache_dir() -> Path | None:
    """The compilation cache folder, or None when disabled."""
    configured = os.environ.get("DTAMP_CACHE_DIR")
    if configured is not None:
        return None if configured.lower() in ("", "off", "0", "none") else Path(configured).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dtamp" / "jax"


def xla_flags(current: str, jaxlib_version: str, opt_out: str | None = None) -> str:
    """``XLA_FLAGS`` with :data:`XLA_CPU_FLAGS` added where ``current`` does not set them.

    Args:
        current: The environment's ``XLA_FLAGS``.
        jaxlib_version: The installed jaxlib's version; other releases get no flags.
        opt_out: ``DTAMP_XLA_FLAGS``; ``off`` (or ``0``, ``none``, empty) adds none.
    """
    if opt_out is not None and opt_out.lower() in ("", "off", "0", "none"):
        return current
    if not flags_apply(jaxlib_version):
        return current
    present = {item.lstrip("-").split("=", 1)[0] for item in current.split()}
    added = [f"--{name}={value}" for name, value in XLA_CPU_FLAGS.items() if name not in present]
    return " ".join([current, *added]).strip()


def flags_apply(jaxlib_version: str) -> bool:
    """Whether :data:`XLA_CPU_FLAGS` are known to this jaxlib release (a version that does not parse: no)."""
    try:
        release = tuple(int(part) for part in jaxlib_version.split(".")[:2])
    except ValueError:
        return False
    return release in XLA_FLAGS_RELEASES


def _jaxlib_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxlib")
    except PackageNotFoundError:
        return ""


def configure() -> None:
    """Apply the settings (idempotent).

    The XLA flags take effect only if JAX has not started its CPU backend
    yet (dtamp is imported before any JAX computation); otherwise they are
    ignored, which costs speed, not results.
    """
    flags = xla_flags(os.environ.get("XLA_FLAGS", ""), _jaxlib_version(), os.environ.get("DTAMP_XLA_FLAGS"))
    if flags:
        os.environ["XLA_FLAGS"] = flags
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
