"""The browser viewer and the static replay, screenshot in headless Chromium.

Each page is opened with an explicit camera (viser's ``initialCamera*`` URL
parameters) at a moment just before the handover of chain_2, so the test can
project the block and the robots' links to pixels and check their colours
there.
"""

from __future__ import annotations

import colorsys
import json
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dtamp.cli import main
from dtamp.resultfile import Kinematics, load_plan, pose_to_matrix
from dtamp.view import OBJECT_COLORS, ROBOT_COLORS

from .browser import Browser
from .conftest import SCENES

WIDTH, HEIGHT = 1280, 720
FOV = 0.7  # rad
#: Control panel and notifications float over the canvas: keep tested pixels left of this and below the top.
FREE_RIGHT, FREE_TOP = 860, 170


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _hue(color) -> float:
    return colorsys.rgb_to_hsv(*(c / 255.0 for c in color))[0]


def _matches(pixels: np.ndarray, color) -> np.ndarray:
    """Pixels [..., 3] shaded from ``color``: same hue (+-0.05), saturated (the replay renders pale), not dark."""
    rgb = pixels.reshape(-1, 3).astype(float) / 255.0
    mx, mn = rgb.max(axis=1), rgb.min(axis=1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0.0)
    hues = np.array([colorsys.rgb_to_hsv(*p)[0] for p in rgb])
    dh = np.abs(hues - _hue(color))
    dh = np.minimum(dh, 1.0 - dh)
    return ((dh < 0.05) & (sat > 0.18) & (mx > 0.25)).reshape(pixels.shape[:-1])


class Camera:
    """A three.js-style perspective camera (look-at, vertical field of view)."""

    def __init__(self, position, look_at, rect):
        self.position, self.look_at = np.asarray(position, float), np.asarray(look_at, float)
        self.left, self.top, self.width, self.height = rect
        z = self.position - self.look_at
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        self.rot = np.stack([x, np.cross(z, x), z])  # rows: camera axes in world

    def project(self, point) -> tuple[float, float]:
        pc = self.rot @ (np.asarray(point, float) - self.position)
        f = 1.0 / np.tan(FOV / 2)
        aspect = self.width / self.height
        x, y = f / aspect * pc[0] / -pc[2], f * pc[1] / -pc[2]
        return self.left + (x + 1) / 2 * self.width, self.top + (1 - y) / 2 * self.height

    def query(self) -> str:
        fmt = lambda v: ",".join(f"{c:.4f}" for c in v)  # noqa: E731
        return (
            f"initialCameraPosition={fmt(self.position)}&initialCameraLookAt={fmt(self.look_at)}"
            f"&initialCameraUp=0,0,1&initialCameraFov={FOV}"
        )


def _targets(folder: Path):
    """Time just before chain_2's handover, camera, and the world points to check per colour."""
    plan = load_plan(folder)
    handover = next(e for e in plan.events if e["type"] == "handover")
    t = float(handover["t"]) - 0.1
    obj = plan.objects[0]
    holder = plan.holder(obj.name, t)
    robots = {}
    ee = {}
    for i, robot in enumerate(plan.robots):
        kin = Kinematics(Path(robot.urdf), robot.joint_names)
        poses = kin.link_poses(robot.joints_at([t])[0][0])
        ee[robot.name] = poses[robot.ee_link]
        # Points on the axes of the UR5's upper arm and forearm tubes.
        robots[i] = [poses[link] @ np.array([0.0, 0.0, 0.2, 1.0]) for link in ("upper_arm_link", "forearm_link")]
    block = ee[holder] @ pose_to_matrix(plan.grasps[f"{holder}/{obj.name}"]["object_in_ee"])
    half = 0.5 * obj.size
    corners = [
        block @ np.array([sx * half[0], sy * half[1], sz * half[2], 1.0])
        for sx in (-1, 1)
        for sy in (-1, 1)
        for sz in (-1, 1)
    ]
    corners = np.asarray(corners)[:, :3]
    position, look_at = _frame([*corners, *(p[:3] for points in robots.values() for p in points)])
    return plan, t, position, look_at, robots, corners


def _frame(points) -> tuple[np.ndarray, np.ndarray]:
    """A camera from the front-left, above, that keeps every point inside the picture's free part
    (left of the side panel, below the toolbar), as close as that allows."""
    points = np.asarray(points, float)
    look_at = 0.5 * (points.min(axis=0) + points.max(axis=0))
    direction = np.array([0.35, -1.9, 1.1]) / np.linalg.norm([0.35, -1.9, 1.1])
    for distance in np.linspace(1.5, 6.0, 46):
        position = look_at + distance * direction
        camera = Camera(position, look_at, (0, 0, WIDTH, HEIGHT))
        uv = np.array([camera.project(p) for p in points])
        margin = 20
        if (
            uv[:, 0].min() > 5 + margin
            and uv[:, 0].max() < FREE_RIGHT - margin
            and uv[:, 1].min() > FREE_TOP + margin
            and uv[:, 1].max() < HEIGHT - margin
        ):
            break
    return position, look_at


def _check_picture(image: np.ndarray, camera: Camera, robots, corners) -> dict[str, float]:
    """Fractions of block / robot colour where they project (asserts the projections are visible)."""
    out = {}
    uv = np.array([camera.project(c) for c in corners])
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
    assert FREE_TOP < v0 and u1 < FREE_RIGHT and u0 > 0 and v1 < image.shape[0], (u0, v0, u1, v1)
    out["block"] = float(_matches(image[v0 : v1 + 1, u0 : u1 + 1], OBJECT_COLORS[0]).mean())
    for i, points in robots.items():
        for k, point in enumerate(points):
            u, v = (int(round(c)) for c in camera.project(point[:3]))
            assert FREE_TOP < v < image.shape[0] - 5 and 5 < u < FREE_RIGHT, (i, k, u, v)
            out[f"robot{i}_{k}"] = float(_matches(image[v - 4 : v + 5, u - 4 : u + 5], ROBOT_COLORS[i]).mean())
    return out


def _shoot(browser: Browser, url: str, folder: Path, robots, corners, position, look_at, name: str):
    """Load ``url`` and screenshot until the block and every robot are drawn (or 90 s pass); returns the fractions.

    Meshes load one by one: under load the block can be drawn seconds before the robots.
    """
    browser.goto(url)
    browser.wait_for("!!document.querySelector('canvas')")
    camera = Camera(position, look_at, browser.canvas_rect())
    deadline = time.monotonic() + 90
    while True:
        time.sleep(1.0)
        image = browser.screenshot(folder / f"{name}.png")
        fractions = _check_picture(image, camera, robots, corners)
        drawn = fractions["block"] > 0.15 and all(v > 0.3 for k, v in fractions.items() if k.startswith("robot"))
        if drawn or time.monotonic() > deadline:
            return image, fractions


def _assert_drawn(fractions: dict[str, float], image: np.ndarray) -> None:
    assert fractions["block"] > 0.15, fractions
    for key, value in fractions.items():
        if key.startswith("robot"):
            assert value > 0.3, (key, fractions)
    # Not a blank page: the robots' and the block's colours cover a real area.
    for color in (*ROBOT_COLORS[:2], OBJECT_COLORS[0]):
        assert _matches(image[::2, ::2], color).sum() > 50, color


@pytest.fixture(scope="module")
def browser():
    with Browser(WIDTH, HEIGHT) as b:
        yield b


def test_view_draws_robots_and_block_mid_handover(solved, browser, tmp_path):
    _, folder = solved("chain_2")
    plan, t, position, look_at, robots, corners = _targets(folder)
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "dtamp.cli", "view", str(folder), "--port", str(port), "--time", f"{t:.3f}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 120)
        assert ready, "dtamp view printed nothing"
        line = proc.stdout.readline()  # type: ignore[union-attr]
        match = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert match, line
        url = match.group(0)
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read(2000).lower()
        query = f"?{Camera(position, look_at, (0, 0, WIDTH, HEIGHT)).query()}"
        image, fractions = _shoot(browser, url + query, tmp_path, robots, corners, position, look_at, "view")
        _assert_drawn(fractions, image)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    assert code == 0, proc.stderr.read() if proc.stderr else ""
    assert "Traceback" not in (proc.stderr.read() if proc.stderr else "")


def test_static_replay_draws_robots_and_block_mid_handover(solved, browser, tmp_path, capsys):
    _, folder = solved("chain_2")
    plan, t, position, look_at, robots, corners = _targets(folder)
    out = tmp_path / "share" / "replay.html"
    assert main(["export-html", str(folder), "--out", str(out), "--fps", "20"]) == 0
    assert str(out) in capsys.readouterr().out
    html = out.read_text()
    # Self-contained: no script, style or image is loaded from anywhere else.
    assert not re.findall(r"""(?:src|href)\s*=\s*["'](?:https?:)?//""", html)
    # Moved away from the plan folder (the meshes are in the file), opened from disk.
    moved = tmp_path / "elsewhere.html"
    shutil.move(out, moved)
    query = f"?t={t:.3f}&{Camera(position, look_at, (0, 0, WIDTH, HEIGHT)).query()}"
    image, fractions = _shoot(browser, moved.as_uri() + query, tmp_path, robots, corners, position, look_at, "replay")
    _assert_drawn(fractions, image)
    assert browser.evaluate("window.__DTAMP_READY__") is True
    # The overlay lists the events; the playback bar shows the requested time.
    text = browser.evaluate("document.getElementById('dtamp-overlay').innerText")
    assert "handover block: ur5_1 -> ur5_2" in text
    assert abs(float(browser.evaluate("document.querySelector('input.mantine-NumberInput-input').value")) - t) < 0.06


def _with_collision_model(folder: Path, target: Path) -> Path:
    """A copy of the plan with capsules on two links of each robot and a box obstacle."""
    shutil.copytree(folder, target)
    data = json.loads((target / "result.json").read_text())
    for robot in data["robots"]:
        robot["collision"] = [
            {"link": "upper_arm_link", "radius": 0.06, "a": [0, 0, 0], "b": [0, 0, 0.425]},
            {"link": "forearm_link", "radius": 0.05, "a": [0, 0, 0], "b": [0, 0, 0.39]},
            {"link": "wrist_3_link", "radius": 0.05, "a": [0, 0.08, 0], "b": [0, 0.08, 0]},
        ]
    data["obstacles"] = [{"name": "pillar", "size": [0.1, 0.1, 0.5], "pose": [0.6, 0.8, 0.25, 1, 0, 0, 0]}]
    (target / "result.json").write_text(json.dumps(data))
    return target


def test_viewer_controls_events_and_collision_toggle(solved, tmp_path):
    from dtamp.view import Viewer

    _, folder = solved("chain_2")
    plan = load_plan(_with_collision_model(folder, tmp_path / "plan"))
    assert plan.obstacles[0].name == "pillar" and len(plan.robots[0].collision) == 3
    viewer = Viewer(plan, port=_free_port())
    try:
        assert viewer.url.startswith("http://127.0.0.1:")
        # Clicking an event (a button press) pauses and jumps to its time.
        viewer.play()
        viewer._event_buttons[1].value = True
        assert not viewer.playing and viewer.scene.time == pytest.approx(float(plan.events[1]["t"]))
        assert viewer._slider.value == pytest.approx(float(plan.events[1]["t"]))
        # The weights plot's cursor follows the time.
        data = viewer._weight_plots["block"].data
        cursor = np.nonzero(np.isfinite(data[-1]))[0]
        assert len(cursor) == 2 and np.allclose(data[0][cursor], plan.events[1]["t"])
        # The collision toggle shows and hides the capsules.
        assert not viewer._collision.disabled
        capsules = [c for nodes in viewer.scene._robots for c in nodes.capsules]
        assert len(capsules) == 6 and not any(c.visible for c in capsules)
        viewer._collision.value = True
        assert all(c.visible for c in capsules)
        viewer._collision.value = False
        assert not any(c.visible for c in capsules)
        # Moving the slider moves the robots: the end effector follows the plan.
        viewer._slider.value = 3.0
        frame = viewer.scene._robots[0].frames["dtamp_ee"]
        expected = Kinematics(Path(plan.robots[0].urdf), plan.robots[0].joint_names).link_poses(
            plan.robots[0].joints_at([3.0])[0][0]
        )["dtamp_ee"]
        np.testing.assert_allclose(frame.position, expected[:3, 3], atol=1e-6)
    finally:
        viewer.close()
    # Without a collision model the toggle is disabled.
    bare = tmp_path / "bare"
    shutil.copytree(folder, bare)
    data = json.loads((bare / "result.json").read_text())
    for robot in data["robots"]:
        robot.pop("collision", None)
    (bare / "result.json").write_text(json.dumps(data))
    viewer = Viewer(load_plan(bare), port=_free_port())
    try:
        assert viewer._collision.disabled and not viewer.scene.has_collision_model
    finally:
        viewer.close()


def test_view_and_export_html_reject_bad_folders(tmp_path, capsys):
    for command in ("view", "export-html", "plot", "export"):
        assert main([command, str(tmp_path / "missing")]) == 2
        err = capsys.readouterr().err
        assert "result.json: no such file" in err and "Traceback" not in err
    (tmp_path / "result.json").write_text(json.dumps({"schema": "something/else"}))
    assert main(["view", str(tmp_path)]) == 2
    assert "field schema: expected 'dtamp.result/1'" in capsys.readouterr().err


def test_solve_view_shows_the_iterate_while_solving(tmp_path):
    port = _free_port()
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dtamp.cli", "solve", str(SCENES / "paper" / "chain_2.yaml"), "--view"]
        + ["--port", str(port), "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines = []
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            ready, _, _ = select.select([proc.stderr], [], [], 5)
            if not ready:
                continue
            line = proc.stderr.readline()  # type: ignore[union-attr]
            if not line:
                break
            lines.append(line)
            if "updates while solving" in line:
                break
        summary = "".join(lines)
        assert f"viewer: http://127.0.0.1:{port}/" in summary, summary
        match = re.search(r"viewer: (\d+) updates while solving", summary)
        assert match, summary
        assert int(match.group(1)) >= 1
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as response:
            assert response.status == 200
        assert (out / "result.json").exists()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    assert code == 0, "".join(lines)
    assert "handover" in (proc.stdout.read() if proc.stdout else "")


def test_help_of_the_new_commands(capsys):
    for argv in (["view", "--help"], ["export-html", "--help"], ["plot", "--help"], ["export", "--help"]):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 0
        assert "usage: dtamp" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        main(["view", "somewhere", "--port", "99999"])
    assert info.value.code == 2 and "port must be in 1..65535" in capsys.readouterr().err


def test_unreadable_meshes_and_missing_urdf_are_reported(solved, tmp_path, capsys):
    _, folder = solved("chain_2")
    plan_dir = tmp_path / "plan"
    shutil.copytree(folder, plan_dir)
    urdf = plan_dir / "robots" / "ur5_2.urdf"
    urdf.write_text(re.sub(r'filename="[^"]*forearm\.dae"', 'filename="/nonexistent/forearm.dae"', urdf.read_text()))
    assert main(["export-html", str(plan_dir), "--out", str(tmp_path / "r.html"), "--fps", "2"]) == 0
    err = capsys.readouterr().err
    assert "1 mesh files of the URDFs cannot be read (first: /nonexistent/forearm.dae)" in err
    data = json.loads((plan_dir / "result.json").read_text())
    data["robots"][0]["urdf"] = None
    (plan_dir / "result.json").write_text(json.dumps(data))
    assert main(["export-html", str(plan_dir), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err
    assert "field robots[0].urdf: null" in err and "Traceback" not in err
