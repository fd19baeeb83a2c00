"""Process-wide settings: the XLA CPU flags dtamp adds (``dtamp._config``)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from dtamp._config import XLA_CPU_FLAGS, XLA_FLAGS_RELEASES, _jaxlib_version, flags_apply, xla_flags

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
