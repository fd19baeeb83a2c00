"""Static replay: one self-contained HTML file that plays a plan with no Python running.

The plan's scene (:class:`PlanScene`) is recorded frame by frame with viser's
scene serializer and embedded, with viser's prebuilt web client, into a
single HTML file (``StateSerializer.as_html``). It plays from disk
(``file://``) or from any static file server. The client's playback bar has
play/pause, a time slider and the speed; one second of recording is one
second of plan time. dtamp adds a small overlay: the events (a click jumps
to the event) and the association weights with a cursor at the current time,
and the URL parameter ``?t=SECONDS`` starts the replay paused at that time.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np

from dtamp.resultfile import PlanFile
from dtamp.view._draw import PlanScene, new_server, robot_color, set_initial_camera, stop_server

__all__ = ["export_html"]

_OVERLAY = r"""
<style>
#dtamp-overlay{position:fixed;right:10px;top:10px;z-index:5;background:#fff;
 font:12px/1.35 system-ui,sans-serif;color:#222;padding:6px 8px;border-radius:6px;
 border:1px solid #ccc;max-width:360px}
#dtamp-overlay b{font-size:13px}#dtamp-overlay a{color:#1c5fd1;cursor:pointer;text-decoration:none}
#dtamp-overlay a:hover{text-decoration:underline}#dtamp-overlay svg{display:block;margin-top:4px}
</style>
<script>
(function(){
const PLAN = __PLAN__;
function input(){ return document.querySelector('input.mantine-NumberInput-input'); }
function setTime(t){
  const el = input(); if(!el) return false;
  const setter = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set;
  setter.call(el, String(t)); el.dispatchEvent(new Event('input', {bubbles:true}));
  return true;
}
window.dtampSetTime = setTime;
function build(){
  const box = document.createElement('div'); box.id = 'dtamp-overlay';
  let html = '<b>' + PLAN.title + '</b><div>' + PLAN.status + '</div>';
  for(const e of PLAN.events){ html += '<div><a data-t="' + e.t + '">' + e.text + '</a></div>'; }
  const W = 340, H = 90, T = PLAN.horizon;
  const X = t => 4 + (W - 8) * t / T, Y = w => H - 6 - (H - 14) * Math.min(Math.max(w, -0.05), 1.1) / 1.1;
  for(const obj of PLAN.weights){
    let svg = '<svg width="'+W+'" height="'+H+'">';
    svg += '<rect x="0" y="0" width="'+W+'" height="'+H+'" fill="#fafafa" stroke="#ccc"/>';
    svg += '<line x1="4" x2="'+(W-4)+'" y1="'+Y(0.5)+'" y2="'+Y(0.5)+'" stroke="#ddd" stroke-dasharray="3,3"/>';
    for(const s of obj.series){
      const pts = s.w.map((w, k) => X(PLAN.t[k]).toFixed(1) + ',' + Y(w).toFixed(1)).join(' ');
      svg += '<polyline fill="none" stroke="' + s.color + '" stroke-width="2" points="' + pts + '"/>';
    }
    svg += '<line class="dtamp-cursor" x1="4" x2="4" y1="2" y2="'+(H-2)+'" stroke="#222"/>';
    svg += '<text x="6" y="12" font-size="10" fill="#555">w(t) ' + obj.name + ': ' +
      obj.series.map(s => '<tspan fill="' + s.color + '">' + s.label + '</tspan>').join(' ') + '</text></svg>';
    html += svg;
  }
  box.innerHTML = html;
  document.body.appendChild(box);
  box.querySelectorAll('a[data-t]').forEach(a => a.addEventListener('click', () => setTime(parseFloat(a.dataset.t))));
  setInterval(() => {
    const el = input(); if(!el) return;
    const t = parseFloat(el.value); if(!isFinite(t)) return;
    box.querySelectorAll('.dtamp-cursor').forEach(l => { l.setAttribute('x1', X(t)); l.setAttribute('x2', X(t)); });
  }, 100);
}
const start = new URLSearchParams(window.location.search).get('t');
const wait = setInterval(() => {
  if(!input()) return;
  clearInterval(wait);
  build();
  if(start !== null && isFinite(parseFloat(start))){
    setTime(parseFloat(start));
    // The client applies the recorded frames up to t on its next tick.
    setTimeout(() => { setTime(parseFloat(start)); window.__DTAMP_READY__ = true; }, 300);
  } else { window.__DTAMP_READY__ = true; }
}, 50);
})();
</script>
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _overlay(plan: PlanFile) -> str:
    from dtamp.view._app import describe_event

    step = max(1, len(plan.t) // 200)
    data = {
        "title": plan.scene,
        "status": "converged" if plan.converged else "not converged",
        "horizon": plan.horizon,
        "t": [round(float(v), 4) for v in plan.t[::step]],
        "events": [{"t": float(e["t"]), "text": describe_event(e)} for e in plan.events],
        "weights": [
            {
                "name": obj.name,
                "series": [
                    {
                        "label": r.name,
                        "color": "#{:02x}{:02x}{:02x}".format(*robot_color(i)),
                        "w": [round(float(v), 4) for v in plan.weight(r.name, obj.name)[::step]],
                    }
                    for i, r in enumerate(plan.robots)
                ],
            }
            for obj in plan.objects
        ],
    }
    # JSON inside a script element: "</" must not close it.
    return _OVERLAY.replace("__PLAN__", json.dumps(data).replace("</", "<\\/"))


def export_html(plan: PlanFile, out: str | Path, fps: float = 30.0, missing: list[str] | None = None) -> Path:
    """Write the replay of ``plan`` to ``out`` (an ``.html`` file, or a folder for ``index.html``).

    Args:
        plan: The plan (from :func:`dtamp.resultfile.load_plan`).
        out: Output file, or folder (then ``out/index.html``).
        fps: Recorded frames per second of plan time.
        missing: If given, mesh files that could not be read are appended to it.

    Returns:
        The path of the HTML file.
    """
    path = Path(out)
    if path.suffix.lower() not in (".html", ".htm"):
        path = path / "index.html"
    server = new_server("127.0.0.1", _free_port())
    try:
        set_initial_camera(server, plan)
        scene = PlanScene(server, plan)
        if missing is not None:
            missing.extend(scene.missing_meshes)
        scene.set_time(0.0)
        serializer = server.get_scene_serializer()
        frames = max(2, int(np.ceil(plan.horizon * fps)) + 1)
        times = np.linspace(0.0, plan.horizon, frames)
        for k, t in enumerate(times):
            if k:
                serializer.insert_sleep(float(times[k] - times[k - 1]))
            scene.set_time(float(t))
        html = serializer.as_html()
    finally:
        stop_server(server)
    head_end = html.index("</head>")
    html = html[:head_end] + _overlay(plan) + html[head_end:]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(html, encoding="utf-8")
    return path
