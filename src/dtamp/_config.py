"""Process-wide JAX settings: float64, a persistent compilation cache, XLA CPU flags and threads.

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

XLA runs a CPU kernel's operations on a thread pool with one thread per core
that the thread creating JAX's CPU client may use. The solver's kernels are
thousands of operations of a few microseconds each, and handing them between
threads costs more than it gains: in the second of two rounds on this
project's 2-core machine, steady solves of the V-A scenes, two_blocks.yaml
and the demo were 8-15% faster with one thread, chain_3 and drawer.yaml
even, chain_5 and three_blocks.yaml 23% and 16% slower (in the first round
chain_5 was 19% faster; the rounds differed by more than that:
docs/method.md, "CPU threads"). So when JAX creates its CPU client, dtamp
sizes that pool to :data:`CPU_THREADS_DEFAULT` threads
(``DTAMP_CPU_THREADS``: a number, at most one per core, or ``auto`` for
JAX's one per core). XLA reads the pool size from the creating thread's CPU
affinity, so the client is created with that thread limited to the first
cores allowed; the thread and every thread created meanwhile get the full
affinity back, so nothing stays pinned. Like the flags, only for jaxlib
releases where this was measured, on Linux, and only if the CPU backend has
not started yet.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

#: XLA flags dtamp adds, and the jaxlib (major, minor) releases they are known to.
XLA_CPU_FLAGS: dict[str, str] = {"xla_cpu_experimental_ynn_fusion_type": ""}
XLA_FLAGS_RELEASES: tuple[tuple[int, int], ...] = ((0, 10),)
#: Threads of XLA's CPU pool unless ``DTAMP_CPU_THREADS`` says otherwise.
CPU_THREADS_DEFAULT = 1


def cache_dir() -> Path | None:
    """The compilation cache folder, or None when disabled."""
    configured = os.environ.get("DTAMP_CACHE_DIR")
    if configured is not None:
        return None if configured.lower() in ("", "off", "0", "none") else Path(configured).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dtamp" / "jax"


def native_kernels() -> bool:
    """Whether the solver's kernels call dtamp's native CPU kernels (:mod:`dtamp._native`).

    By default (``DTAMP_NATIVE`` unset, empty or ``auto``) they do, on the
    CPU backend, wherever Numba imports (a dependency of dtamp; wheels for
    Linux, macOS and Windows): a steady solve, a process with its caches
    warm and a machine's first solve were all measured faster with them
    (docs/method.md, "Native kernels by default"). ``DTAMP_NATIVE=off`` (or
    ``0``, ``false``, ``no``, ``none``) runs the JAX code, which stays the reference
    the native kernels are tested against, and which other backends run
    anyway. ``DTAMP_NATIVE=on`` (or ``1``, ``true``, ``yes``) asks for them
    explicitly: without Numba a warning says so and the JAX code runs.
    Either way the costs are the same. Any other value warns, naming the
    variable, and counts as ``auto``.
    """
    value = os.environ.get("DTAMP_NATIVE", "").strip().lower()
    if value in _OFF:
        return False
    if value not in _ON and value not in ("", "auto"):
        _warn_once(f"DTAMP_NATIVE={value!r}: expected auto, on or off; using auto")
    if jax.default_backend() != "cpu":
        return False
    problem = _numba_problem()
    if problem is not None:
        if value in _ON or problem != "not installed":
            _warn_once(f"DTAMP_NATIVE: Numba {problem}: the solver's kernels run in JAX")
        return False
    return True


@functools.cache
def _numba_problem() -> str | None:
    """Why Numba cannot serve the native kernels (not installed, or failing to import), or None."""
    if importlib.util.find_spec("numba") is None:
        return "not installed"
    try:
        import numba
    except Exception as exc:  # a broken install must not stop a solve that can run in JAX
        return f"does not import ({type(exc).__name__}: {exc})"
    try:
        # The kernels are cached functions of this package's modules: Numba
        # refuses to define one where it finds no cache folder it can write
        # (this package's folder, NUMBA_CACHE_DIR, the user's cache).
        numba.njit(cache=True)(_cache_probe)
    except RuntimeError as exc:
        return f"cannot cache the kernels ({exc}; set NUMBA_CACHE_DIR to a writable folder)"
    return None


def _cache_probe() -> int:
    """A function defined here, beside the native kernels, to ask Numba whether it can cache them."""
    return 0


#: The modules each group of native kernels compiles (Numba caches each by its source file).
NATIVE_GROUPS: dict[str, tuple[str, ...]] = {
    "blocks": ("_native", "_block_native"),
    "kinematics": ("_native", "_collision_native", "_kinematic_native"),
    "collisions": ("_native", "_collision_native", "_collision_native_jacobian"),
}


def _native_stamp(group: str) -> Path | None:
    """The file that says Numba's cache holds ``group``'s kernels as their sources are now.

    Named after what Numba's cache depends on: its release, the Python
    release, ``NUMBA_CACHE_DIR`` and each module's size and modification
    time. None when dtamp's cache is off (nothing is recorded then).
    """
    folder = cache_dir()
    if folder is None:
        return None
    import hashlib
    import importlib.metadata
    import sys

    try:
        here = Path(__file__).parent
        # The folder too: two environments with the same release have their own caches.
        parts = [importlib.metadata.version("numba"), sys.version, os.environ.get("NUMBA_CACHE_DIR", ""), str(here)]
        for module in NATIVE_GROUPS[group]:
            stat = (here / f"{module}.py").stat()
            parts.append(f"{module}:{stat.st_size}:{stat.st_mtime_ns}")
    except (importlib.metadata.PackageNotFoundError, OSError):
        return None
    digest = hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]
    return folder / f"native-{group}-{digest}"


def native_compiled(group: str) -> bool:
    """Whether ``group``'s native kernels were compiled on this machine before (False: about a minute to
    compile them all; True also when dtamp's cache is off, where nothing is recorded)."""
    stamp = _native_stamp(group)
    try:
        return stamp is None or stamp.exists()
    except OSError:  # a folder that cannot be read: say nothing
        return True


def record_native_compiled(group: str) -> None:
    """Record that ``group``'s native kernels are now in Numba's cache (see :func:`native_compiled`)."""
    stamp = _native_stamp(group)
    if stamp is not None:
        with contextlib.suppress(OSError):  # a stamp is a courtesy: never fail a solve for it
            if not stamp.exists():
                stamp.parent.mkdir(parents=True, exist_ok=True)
                stamp.touch()


_ON = ("on", "1", "true", "yes")
_OFF = ("off", "0", "false", "no", "none")
_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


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


def cpu_threads(setting: str | None) -> int | None:
    """The CPU pool size ``DTAMP_CPU_THREADS`` asks for; None: JAX's default (one thread per core).

    A value that is not a positive integer (or ``auto``, ``0``, ``off``)
    warns, naming the variable, and leaves JAX's default.
    """
    if setting is None:
        return CPU_THREADS_DEFAULT
    text = setting.strip().lower()
    if text in ("", "0", "auto", "off", "none"):
        return None
    try:
        threads = int(text)
    except ValueError:
        threads = 0
    if threads < 1:
        warnings.warn(
            f"DTAMP_CPU_THREADS={setting!r}: expected a positive number of threads or 'auto'; using JAX's default",
            stacklevel=2,
        )
        return None
    return threads


def _thread_ids() -> set[int] | None:
    """This process's thread ids, or None where ``/proc`` cannot tell."""
    try:
        return {int(name) for name in os.listdir("/proc/self/task")}
    except (OSError, ValueError):
        return None


def with_cpu_threads(factory: Callable[[], Any], threads: int) -> Callable[[], Any]:
    """``factory`` (JAX's CPU client factory) creating a client whose pool has ``threads`` threads.

    XLA sizes the pool from the CPU affinity of the thread that creates the
    client: that thread is limited to the first ``threads`` cores it may use
    while it does, then it and every thread started meanwhile (in this
    process, by any thread) get that thread's affinity back. Where the
    affinity or ``/proc`` cannot be read or set, the factory runs as it is:
    the pool's size costs speed, a failed client would cost the backend.
    """

    def create() -> Any:
        try:
            allowed = os.sched_getaffinity(0)
        except OSError:
            return factory()
        before = _thread_ids()
        if threads >= len(allowed) or before is None:
            return factory()
        try:
            os.sched_setaffinity(0, sorted(allowed)[:threads])
        except OSError:
            return factory()
        try:
            return factory()
        finally:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, allowed)
            # Until no new thread appears: one started meanwhile may have started another.
            restored: set[int] = set()
            for _ in range(16):
                started = (_thread_ids() or set()) - before - restored
                if not started:
                    break
                for thread in started:
                    with contextlib.suppress(OSError):
                        os.sched_setaffinity(thread, allowed)
                restored |= started

    return create


def cpu_pool_thread_ids() -> list[int]:
    """Ids of XLA's CPU pool threads (named ``tf_XLAEigen``); empty before the backend starts or without ``/proc``."""
    found = []
    for thread in sorted(_thread_ids() or ()):
        with contextlib.suppress(OSError):
            if Path(f"/proc/self/task/{thread}/comm").read_text().strip() == "tf_XLAEigen":
                found.append(thread)
    return found


def cpu_pool_threads() -> int:
    """Threads in XLA's CPU pool now (0 before the backend starts, or where ``/proc`` cannot tell)."""
    return len(cpu_pool_thread_ids())


def _limit_cpu_threads(setting: str | None) -> None:
    """Wrap JAX's CPU client factory so that its pool has the size ``DTAMP_CPU_THREADS`` (``setting``) asks for."""
    threads = cpu_threads(setting)
    if threads is None or not hasattr(os, "sched_setaffinity") or not flags_apply(_jaxlib_version()):
        return
    from jax._src import xla_bridge

    registration = getattr(xla_bridge, "_backend_factories", {}).get("cpu")
    if registration is None:
        return
    if xla_bridge.backends_are_initialized():
        if setting is not None:
            warnings.warn(
                "DTAMP_CPU_THREADS is ignored: JAX's CPU backend started before dtamp was imported",
                stacklevel=2,
            )
        return
    if getattr(registration.factory, "_dtamp_threads", None) is None:
        wrapped = with_cpu_threads(registration.factory, threads)
        wrapped._dtamp_threads = threads  # pyright: ignore[reportFunctionMemberAccess]
        registration.factory = wrapped


def configure() -> None:
    """Apply the settings (idempotent).

    The XLA flags and the CPU pool size take effect only if JAX has not
    started its CPU backend yet (dtamp is imported before any JAX
    computation); otherwise they are ignored, which costs speed, not results.
    """
    flags = xla_flags(os.environ.get("XLA_FLAGS", ""), _jaxlib_version(), os.environ.get("DTAMP_XLA_FLAGS"))
    if flags:
        os.environ["XLA_FLAGS"] = flags
    jax.config.update("jax_enable_x64", True)
    _limit_cpu_threads(os.environ.get("DTAMP_CPU_THREADS"))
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
