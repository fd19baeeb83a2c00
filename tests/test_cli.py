import json
import subprocess
import sys

import pytest

from dtamp.cli import build_parser, main

from .conftest import SCENES


def test_help_everywhere(capsys):
    for argv in (["--help"], ["solve", "--help"], ["demo", "--help"], ["info", "--help"], ["check", "--help"]):
        with pytest.raises(SystemExit) as info:
            build_parser().parse_args(argv)
        assert info.value.code == 0
        assert "usage: dtamp" in capsys.readouterr().out


def test_info_prints_variables_and_families(capsys):
    assert main(["info", str(SCENES / "paper" / "chain_2.yaml")]) == 0
    out = capsys.readouterr().out
    assert "variables: 436" in out
    for name in ("position", "velocity", "resting", "capacity", "joint_limits"):
        assert name in out
    assert "ur5_1" in out and "block" in out
    from dtamp import _config

    assert f"kernels: {'native' if _config.native_kernels() else 'jax'}" in out


def test_demo_command_hands_over(tmp_path):
    """`dtamp demo` in a fresh process: a handover plan, result written, check passes."""
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "dtamp.cli", "demo", "--out", str(out)], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    assert "handover" in proc.stdout and "left -> right" in proc.stdout
    assert "iter" in proc.stderr and "variables: 436" in proc.stderr
    assert "WARNING" not in proc.stderr  # its samples pass the quick check after the solve
    data = json.loads((out / "result.json").read_text())
    assert data["converged"] and [e["type"] for e in data["events"]] == ["pick", "handover", "place"]
    assert main(["check", str(out)]) == 0
    # An existing result is not overwritten without --force.
    assert main(["demo", "--out", str(out)]) == 2


def test_info_into_a_closed_pipe_is_not_an_error(monkeypatch, capsys):
    """`dtamp info SCENE | head -1`: the reader leaves early; no traceback, exit code 0."""
    import io
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    broken = io.TextIOWrapper(io.FileIO(write_end, "w"), write_through=True)
    monkeypatch.setattr("sys.stdout", broken)
    try:
        code = main(["info", str(SCENES / "paper" / "chain_1.yaml")])
    finally:
        monkeypatch.undo()
        # Close the descriptor now: left to the garbage collector, the
        # wrapper would close whatever file reuses that number by then.
        broken.close()
    assert code == 0
    assert "Traceback" not in capsys.readouterr().err
