"""The interactive browser viewer (``dtamp view``, ``dtamp solve --view``).

A viser server on 127.0.0.1 draws the plan (:class:`PlanScene`) and adds the
controls: a time slider, play/pause, speed, the events (a click jumps to the
event's time), the association weights plotted with a cursor at the current
time, the solver's objective per iteration, and a toggle for the collision
model.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from dtamp.resultfile import PlanFile
from dtamp.view._draw import PlanScene, new_server, robot_color, set_initial_camera, stop_server

__all__ = ["Viewer", "describe_event"]

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
#: Playback frame rate (Hz) and the most plot-cursor updates a second.
FRAME_RATE = 30.0
PLOT_RATE = 8.0


def describe_event(event: dict[str, Any]) -> str:
    """One line for an event, e.g. ``7.00 s handover block: left -> right``."""
    t = float(event["t"])
    if event["type"] == "handover":
        return f"{t:5.2f} s  handover {event['object']}: {event['from']} -> {event['to']}"
    return f"{t:5.2f} s  {event['type']} {event['object']} by {event['robot']}"


def _hex(color: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*color)


def weights_plot_data(plan: PlanFile, obj: str, cursor: float) -> tuple[np.ndarray, ...]:
    """uPlot data for one object's weights with a vertical cursor line at ``cursor``.

    The cursor time is inserted twice into the sample times; a last series is
    0 and 1 there and NaN (a gap) elsewhere, which draws the vertical line.
    """
    t = plan.t
    k = int(np.searchsorted(t, cursor, side="right"))
    x = np.concatenate([t[:k], [cursor, cursor], t[k:]])
    series = []
    for robot in plan.robots:
        w = plan.weight(robot.name, obj)
        at = w[max(k - 1, 0)]
        series.append(np.concatenate([w[:k], [at, at], w[k:]]))
    line = np.full(len(x), np.nan)
    line[k], line[k + 1] = 0.0, 1.0
    return (x, *series, line)


class Viewer:
    """A running viewer of one plan.

    Args:
        plan: The plan to show.
        host: Address to serve on.
        port: Port (the next free one is taken if it is in use).
        start_time: Initial time of the cursor (s).
        playing: Start playing at once.
        title: Extra status line shown above the controls.
    """

    def __init__(
        self,
        plan: PlanFile,
        host: str = "127.0.0.1",
        port: int = 8080,
        start_time: float = 0.0,
        playing: bool = False,
        title: str | None = None,
    ):
        self.server = new_server(host, port)
        self.server.gui.configure_theme(control_width="medium", show_share_button=False, show_logo=False)
        set_initial_camera(self.server, plan, shift=0.15)  # the scene left of the control panel
        self.plan = plan
        self.scene = PlanScene(self.server, plan)
        self.playing = playing
        self._lock = threading.RLock()
        self._plot_time = -1.0
        self._plot_stamp = 0.0
        self._event_buttons: list[Any] = []
        self._stop = threading.Event()
        self._build_gui(title)
        self.set_time(start_time)
        self._thread = threading.Thread(target=self._play_loop, name="dtamp-view-playback", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The address of the viewer page."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}/"

    # ----------------------------------------------------------------- GUI

    def _build_gui(self, title: str | None) -> None:
        gui = self.server.gui
        plan = self.plan
        self._status = gui.add_markdown(self._status_text(title))
        self._slider = gui.add_slider("time (s)", min=0.0, max=plan.horizon, step=0.01, initial_value=0.0)
        self._slider.on_update(lambda _: self._on_slider())
        self._play = gui.add_button("Pause" if self.playing else "Play")
        self._play.on_click(lambda _: self.toggle_play())
        self._speed = gui.add_dropdown("speed", SPEEDS, initial_value="1x")
        self._loop = gui.add_checkbox("loop", initial_value=True)
        self._collision = gui.add_checkbox(
            "collision model",
            initial_value=False,
            disabled=not self.scene.has_collision_model,
            hint="robot collision capsules from result.json"
            if self.scene.has_collision_model
            else "result.json has no collision model",
        )
        self._collision.on_update(lambda _: self.scene.set_collision_visible(self._collision.value))
        self._events_folder = gui.add_folder("Events")
        self._build_events()
        self._weights_folder = gui.add_folder("Association weights")
        self._weight_plots = {}
        with self._weights_folder:
            for obj in plan.objects:
                series: list[dict[str, Any]] = [{"label": "t (s)"}]
                series += [
                    {"label": f"{r.name}/{obj.name}", "stroke": _hex(robot_color(i)), "width": 2}
                    for i, r in enumerate(plan.robots)
                ]
                series.append({"label": "now", "stroke": "#333333", "width": 1, "auto": False, "spanGaps": False})
                self._weight_plots[obj.name] = gui.add_uplot(
                    data=weights_plot_data(plan, obj.name, 0.0),
                    series=tuple(series),  # pyright: ignore[reportArgumentType]
                    title=f"w(t) for {obj.name}",
                    scales={"x": {"time": False}, "y": {"range": (-0.05, 1.1)}},  # pyright: ignore[reportArgumentType]
                    aspect=2.0,
                )
        self._solver_folder = gui.add_folder("Solver", expand_by_default=False)
        with self._solver_folder:
            self._objective_plot = gui.add_uplot(
                data=self._objective_data(plan.history),
                series=(
                    {"label": "iteration"},
                    {"label": "objective", "stroke": "#1f77b4", "width": 2},
                    {"label": "max violation", "stroke": "#d62728", "width": 2},
                ),  # pyright: ignore[reportArgumentType]
                title="objective and largest violation",
                scales={"x": {"time": False}, "y": {"distr": 3}},  # pyright: ignore[reportArgumentType]
                aspect=2.0,
            )

    def _status_text(self, title: str | None) -> str:
        plan = self.plan
        state = "converged" if plan.converged else "**not converged**"
        lines = [f"**{plan.scene}**: {len(plan.robots)} robots, {len(plan.objects)} objects, {state}"]
        if title:
            lines.append(title)
        return "  \n".join(lines)

    def _build_events(self) -> None:
        for button in self._event_buttons:
            button.remove()
        self._event_buttons = []
        with self._events_folder:
            if not self.plan.events:
                self._event_buttons.append(self.server.gui.add_markdown("(no events)"))
            for event in self.plan.events:
                button = self.server.gui.add_button(describe_event(event))
                button.on_click(lambda _, t=float(event["t"]): self.jump(t))
                self._event_buttons.append(button)

    @staticmethod
    def _objective_data(history: list[dict[str, Any]]) -> tuple[np.ndarray, ...]:
        if not history:
            return (np.zeros(0), np.zeros(0), np.zeros(0))
        it = np.array([h["iteration"] for h in history], dtype=float)
        obj = np.array([max(float(h["objective"]), 1e-12) for h in history])
        viol = np.array([max(float(h["max_violation"]), 1e-12) for h in history])
        return it, obj, viol

    # ----------------------------------------------------------------- control

    def _on_slider(self) -> None:
        with self._lock:
            self.scene.set_time(float(self._slider.value))
            if not self.playing:
                self._update_plots(force=True)

    def set_time(self, t: float) -> None:
        """Move the time cursor to ``t`` (s)."""
        t = float(np.clip(t, 0.0, self.plan.horizon))
        with self._lock:
            if abs(self._slider.value - t) < 1e-12:
                self.scene.set_time(t)
                self._update_plots(force=True)
            else:
                self._slider.value = t

    def jump(self, t: float) -> None:
        """Pause and move to ``t`` (an event's time)."""
        self.pause()
        self.set_time(t)

    def play(self) -> None:
        """Start playing from the cursor."""
        self.playing = True
        self._play.label = "Pause"

    def pause(self) -> None:
        """Stop playing."""
        self.playing = False
        self._play.label = "Play"

    def toggle_play(self) -> None:
        """Play if paused, pause if playing."""
        if self.playing:
            self.pause()
        else:
            self.play()

    def _update_plots(self, force: bool = False) -> None:
        now = time.perf_counter()
        t = self.scene.time
        if t == self._plot_time or (not force and now - self._plot_stamp < 1.0 / PLOT_RATE):
            return
        self._plot_time, self._plot_stamp = t, now
        for obj, plot in self._weight_plots.items():
            plot.data = weights_plot_data(self.plan, obj, t)

    def _play_loop(self) -> None:
        last = time.perf_counter()
        while not self._stop.wait(1.0 / FRAME_RATE):
            now = time.perf_counter()
            dt, last = now - last, now
            with self._lock:
                if self.playing:
                    t = self.scene.time + dt * float(str(self._speed.value).rstrip("x"))
                    if t > self.plan.horizon:
                        if self._loop.value:
                            t = 0.0
                        else:
                            t = self.plan.horizon
                            self.pause()
                    self._slider.value = round(t, 4)
                self._update_plots()

    # ----------------------------------------------------------------- live

    def update_plan(self, plan: PlanFile, status: str | None = None) -> None:
        """Show a newer plan of the same scene (a solver iterate)."""
        with self._lock:
            events_changed = [describe_event(e) for e in plan.events] != [describe_event(e) for e in self.plan.events]
            self.plan = plan
            with self.server.atomic():
                self.scene.set_plan(plan)
                self._status.content = self._status_text(status)
                if events_changed:
                    self._build_events()
                self._plot_time = -1.0
                self._update_plots(force=True)
                self._objective_plot.data = self._objective_data(plan.history)

    def close(self) -> None:
        """Stop playing and shut the server down."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        stop_server(self.server)
