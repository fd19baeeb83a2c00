"""Browser viewer and static replay of a written plan (reads only result.json and the URDFs).

* :class:`Viewer`: the interactive viewer served by ``dtamp view DIR``;
* :func:`export_html`: the self-contained replay of ``dtamp export-html DIR``.
"""

from dtamp.view._app import Viewer, describe_event
from dtamp.view._draw import OBJECT_COLORS, ROBOT_COLORS, PlanScene, default_camera
from dtamp.view._html import export_html

__all__ = ["OBJECT_COLORS", "ROBOT_COLORS", "PlanScene", "Viewer", "default_camera", "describe_event", "export_html"]
