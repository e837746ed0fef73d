"""``vgf view DRONE``: the camera, keypoints, height map and paths of one drone, logged live to Rerun
(or to an ``.rrd`` file).

``config`` (the typed config), ``scene`` (the map as a mesh, the flown path: plain arrays), ``core``
(messages in, Rerun logs out, no Zenoh), ``live`` (the Zenoh subscriptions, the sinks, the command).
A tool: it imports ``proto``, ``common`` and ``services.runtime``, never a service.
"""

from services.view.config import LogOptions, ViewConfig
from services.view.live import LiveView, main_view

__all__ = ["LiveView", "LogOptions", "ViewConfig", "main_view"]
