"""The typed config of ``vgf view`` (parsed with :func:`common.configcli.parse_config`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from proto.keys import validate_drone_id

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
"""Where a Rerun viewer started with ``rerun`` listens (its gRPC proxy)."""


@dataclass(kw_only=True)
class LogOptions:
    """What is logged to Rerun, and how often."""

    image_every: int = 1
    """Log every n-th camera frame's image and camera (1: all of them)."""
    map_interval_s: float = 0.5
    """Least seconds between two logs of the height-map mesh; the tiles in between are merged into
    the next one (0: one mesh per tile or full map)."""
    map_max_cells: int = 65536
    """Most mesh vertices: a larger map is drawn max-pooled over square blocks of cells."""
    map_chunk: int = 64
    """Vertices per side of one chunk of the map mesh (a tile re-sends only the chunks it touched)."""
    map_top_m: float = 0.0
    """Height of the brightest map colour, metres (0: a round height above the highest cell, raised
    when a cell exceeds it)."""
    path_min_step_m: float = 0.5
    """The flown path takes a pose only when it is this far (metres) from the last point taken."""
    path_interval_s: float = 0.5
    """Least seconds between two logs of the flown path (a line strip of all its points; 0: every pose
    that added a point). The drone's own position is logged at every pose."""
    keypoint_radius_m: float = 0.3
    """Radius of a drawn keypoint, metres."""

    def __post_init__(self) -> None:
        if self.image_every < 1:
            raise ValueError(f"LogOptions.image_every must be >= 1, got {self.image_every}")
        if self.map_max_cells < 4:
            raise ValueError(f"LogOptions.map_max_cells must be >= 4, got {self.map_max_cells}")
        if self.map_chunk < 1:
            raise ValueError(f"LogOptions.map_chunk must be >= 1, got {self.map_chunk}")
        for name in ("map_interval_s", "map_top_m", "path_min_step_m", "path_interval_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"LogOptions.{name} must be >= 0, got {getattr(self, name)}")
        if self.keypoint_radius_m <= 0:
            raise ValueError(f"LogOptions.keypoint_radius_m must be > 0, got {self.keypoint_radius_m}")


@dataclass(kw_only=True)
class ViewConfig:
    """``vgf view DRONE``: one drone's camera, keypoints, height map, poses and paths, live in Rerun."""

    drone: str = field(metadata={"positional": True})
    """The drone id (the ``<drone>`` of the keys)."""
    connect: str = DEFAULT_CONNECT
    """Zenoh router endpoint to join (client mode), as every vgf command."""
    zenoh_config: str = ""
    """Zenoh json5 file (credentials, TLS) instead of --connect."""
    spawn: bool = False
    """Start a Rerun viewer on this machine and stream to it."""
    viewer: str = ""
    """Stream to a running Rerun viewer at this URL (e.g. rerun+http://127.0.0.1:9876/proxy)."""
    save: str = ""
    """Write the recording to this .rrd file (open it later with `rerun FILE.rrd`)."""
    duration: float = 0.0
    """Seconds to run, then stop; 0: until SIGINT / SIGTERM."""
    query_map: bool = True
    """Ask the mapper for the drone's whole map at start (vgf/<drone>/map/height), then follow its tiles."""
    queue: int = 512
    """Most received messages waiting for the logging thread; beyond it new ones are dropped (counted)."""
    app_id: str = "vgf_view"
    """Rerun application id of the recording."""
    log: LogOptions = field(default_factory=LogOptions)
    """What is logged, and how often."""
    log_level: str = "INFO"
    """Python logging level."""

    def __post_init__(self) -> None:
        validate_drone_id(self.drone)  # the one rule (proto.keys), at the edge
        if not (self.spawn or self.viewer or self.save):
            raise ValueError("ViewConfig: say where to log: --spawn, --viewer URL and/or --save FILE.rrd")
        if self.save and not self.save.endswith(".rrd"):
            raise ValueError(f"ViewConfig.save must name an .rrd file, got {self.save!r}")
        if self.viewer and not self.viewer.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(
                f"ViewConfig.viewer must be a rerun:// or rerun+http(s):// URL, got {self.viewer!r}"
            )
        if self.duration < 0:
            raise ValueError(f"ViewConfig.duration must be >= 0, got {self.duration}")
        if self.queue < 1:
            raise ValueError(f"ViewConfig.queue must be >= 1, got {self.queue}")
