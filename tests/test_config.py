"""Process-wide settings: the XLA CPU flags and CPU threads dtamp sets (``dtamp._config``)."""

from __future__ import annotations

import os
import threading

import jax
import jax.numpy as jnp
import pytest

from dtamp._config import (
    CPU_THREADS_DEFAULT,
    XLA_CPU_FLAGS,
    XLA_FLAGS_RELEASES,
    _jaxlib_version,
    cpu_pool_thread_ids,
    cpu_pool_threads,
    cpu_threads,
    flags_apply,
    with_cpu_threads,
    xla_flags,
)

FLAG = "xla_cpu_experimental_ynn_fusion_type"


def test_flags_are_added_for_the_measured_releases_only():
    assert FLAG in XLA_CPU_FLAGS
    release = ".".join(str(part) for part in XLA_FLAGS_RELEASES[0])
    assert xla_flags("", f"{release}.2") == f"--{FLAG}="
    assert xla_flags("--xla_dump_to=/tmp/x", f"{release}.0") == f"--xla_dump_to=/tmp/x --{FLAG}="
    # Other releases, or a version that does not parse: XLA aborts on unknown flags, so none.
    assert xla_flags("", "99.1.0") == ""
    assert xla_flags("--a=1", "dev") == "--a=1"


def test_a_flag_the_user_set_is_kept_and_the_opt_out_adds_none():
    release = ".".join(str(part) for part in XLA_FLAGS_RELEASES[0]) + ".2"
    assert xla_flags(f"--{FLAG}=default", release) == f"--{FLAG}=default"
    assert xla_flags(f"{FLAG}=default", release) == f"{FLAG}=default"
    for off in ("off", "OFF", "0", "none", ""):
        assert xla_flags("--a=1", release, opt_out=off) == "--a=1"
    assert xla_flags("", release, opt_out="on") == f"--{FLAG}="


def test_this_process_compiles_without_ynnpack_fusions():
    """dtamp was imported before any JAX computation, so its flags took effect."""
    text = jax.jit(lambda v: jnp.sum(jnp.maximum(0.0, -v) ** 3)).lower(jnp.ones((99, 96))).compile().as_text() or ""
    if flags_apply(_jaxlib_version()) and os.environ.get("DTAMP_XLA_FLAGS") is None:
        assert f"--{FLAG}=" in os.environ["XLA_FLAGS"]
        assert "ynn_fusion" not in text
    else:
        assert f"--{FLAG}=" not in os.environ.get("XLA_FLAGS", "")


def test_the_cpu_thread_setting_is_parsed_and_a_bad_one_warns():
    assert cpu_threads(None) == CPU_THREADS_DEFAULT
    assert cpu_threads("3") == 3
    for default in ("auto", "AUTO", "0", "off", ""):
        assert cpu_threads(default) is None
    for bad in ("two", "-1", "1.5"):
        with pytest.warns(UserWarning, match="DTAMP_CPU_THREADS"):
            assert cpu_threads(bad) is None


def test_the_client_factory_sees_the_limited_affinity_and_nothing_stays_pinned():
    allowed = os.sched_getaffinity(0)
    seen: dict[str, object] = {}

    def factory():
        seen["cores"] = os.sched_getaffinity(0)
        started = threading.Event()
        release = threading.Event()

        def pool_thread():
            seen["tid"] = threading.get_native_id()
            started.set()
            release.wait()

        worker = threading.Thread(target=pool_thread)
        worker.start()
        started.wait()
        seen["worker"], seen["release"] = worker, release
        return "client"

    assert with_cpu_threads(factory, 1)() == "client"
    worker, release = seen["worker"], seen["release"]
    try:
        assert seen["cores"] == {min(allowed)}
        assert os.sched_getaffinity(0) == allowed
        # A thread the factory started runs on every allowed core again.
        assert os.sched_getaffinity(seen["tid"]) == allowed
    finally:
        release.set()  # pyright: ignore[reportAttributeAccessIssue]
        worker.join()  # pyright: ignore[reportAttributeAccessIssue]


def test_this_process_runs_xla_on_the_configured_cpu_threads():
    """dtamp was imported before any JAX computation, so XLA's CPU pool has its size."""
    jnp.ones(3).block_until_ready()
    cores = len(os.sched_getaffinity(0))
    threads = cpu_threads(os.environ.get("DTAMP_CPU_THREADS"))
    # Where the limit does not apply (another jaxlib release), JAX's default: one per core.
    expected = cores if threads is None or not flags_apply(_jaxlib_version()) else min(threads, cores)
    assert cpu_pool_threads() == expected
    # Nothing stays pinned: the pool's threads may run on every core this thread may.
    for thread in cpu_pool_thread_ids():
        assert os.sched_getaffinity(thread) == os.sched_getaffinity(0)
