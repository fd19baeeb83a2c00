"""``dtamp plot``: PNG files of the expected size, not blank; the filmstrip shows the robots."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from PIL import Image

from dtamp.cli import main
from dtamp.plots import DPI, FILMSTRIP_PANEL, filmstrip_times, plot_grasp_weights
from dtamp.resultfile import load_plan
from dtamp.view import OBJECT_COLORS, ROBOT_COLORS


def _hue_mask(image: np.ndarray, color, tol: float = 0.05) -> np.ndarray:
    rgb = image.reshape(-1, 3).astype(float) / 255.0
    hsv = np.array([colorsys.rgb_to_hsv(*p) for p in rgb])
    target = colorsys.rgb_to_hsv(*(c / 255.0 for c in color))[0]
    dh = np.abs(hsv[:, 0] - target)
    dh = np.minimum(dh, 1 - dh)
    return ((dh < tol) & (hsv[:, 1] > 0.35) & (hsv[:, 2] > 0.2)).reshape(image.shape[:2])


def _image(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture(scope="module")
def plotted(solved, tmp_path_factory):
    """``dtamp plot`` run once: (plan folder, plots folder, what it printed)."""
    import contextlib
    import io

    _, folder = solved("chain_2")
    out = tmp_path_factory.mktemp("plots")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["plot", str(folder), "--out", str(out)]) == 0
    return folder, out, printed.getvalue()


def test_plot_writes_every_figure(plotted):
    folder, out, printed = plotted
    plan = load_plan(folder)
    frames = filmstrip_times(plan)
    assert [c for _, c in frames][0] == "start" and len(frames) == 1 + len(plan.events)
    sizes = {
        "weights.png": (1000, 250 * len(plan.objects) + 50),
        "objective.png": (1000, 400),
        "filmstrip.png": (int(FILMSTRIP_PANEL[0] * DPI) * len(frames), int(FILMSTRIP_PANEL[1] * DPI)),
    }
    for name, size in sizes.items():
        assert str(out / name) in printed
        image = _image(out / name)
        assert (image.shape[1], image.shape[0]) == size, name
        # Not blank: many distinct colours, and a good part of the picture is not white.
        assert len(np.unique(image.reshape(-1, 3)[::7], axis=0)) > 50, name
        assert (image.min(axis=2) < 200).mean() > 0.01, name
    assert not (out / "grasp_weights.png").exists()  # chain_2 has no grasp-orientation weights
    # Weights: both robots' line colours appear.
    weights = _image(out / "weights.png")[::2, ::2]
    for color in ROBOT_COLORS[:2]:
        assert _hue_mask(weights, color).sum() > 100


def test_filmstrip_shows_the_robots_in_every_frame(plotted):
    folder, out, _ = plotted
    plan = load_plan(folder)
    image = _image(out / "filmstrip.png")
    width = int(FILMSTRIP_PANEL[0] * DPI)
    frames = filmstrip_times(plan)
    for f in range(len(frames)):
        panel = image[:, f * width : (f + 1) * width][::2, ::2]
        for i, color in enumerate(ROBOT_COLORS[: len(plan.robots)]):
            assert _hue_mask(panel, color).sum() > 150, (f, i)
        assert _hue_mask(panel, OBJECT_COLORS[0]).sum() > 5, f
    # The two robots are where they are mounted: the first's colour left of the second's.
    first = np.nonzero(_hue_mask(image[:, :width], ROBOT_COLORS[0]))[1].mean()
    second = np.nonzero(_hue_mask(image[:, :width], ROBOT_COLORS[1]))[1].mean()
    assert first < second


def test_grasp_orientation_weights_when_present(solved, tmp_path):
    _, folder = solved("chain_2")
    plan = load_plan(folder)
    assert plot_grasp_weights(plan, tmp_path / "none.png") is None
    k = len(plan.t)
    ramp = np.linspace(0.0, 1.0, k)
    plan.data["grasp_orientation_weights"] = {"ur5_1/block": {"top": ramp.tolist(), "side": (1 - ramp).tolist()}}
    path = plot_grasp_weights(plan, tmp_path / "grasp_weights.png")
    assert path is not None
    image = _image(path)
    assert image.shape[:2] == (300, 1000)
    assert (image.min(axis=2) < 200).mean() > 0.01


def test_plot_rejects_a_missing_result(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "result.json: no such file" in err and "Traceback" not in err
