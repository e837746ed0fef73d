"""The view's core: one drone's messages in, Rerun logs out (no Zenoh here: the caller hands it the
key and the payload of every sample, so tests drive it with bytes and a file recording).

Entities (world frame: x east, y north, z up, metres; ``world`` is declared right-handed z-up):

==================== ================= ============================================================
entity               archetype         from
==================== ================= ============================================================
world/camera         Transform3D       Frame ``world_T_camera`` (camera to world)
world/camera/image   Pinhole + image   Frame ``intrinsics`` and ``image`` (JPEG/PNG as sent, rgb8 raw)
world/keypoints      Points3D          Keypoints ``points`` (world), one log per message
world/map/<i>_<j>    Mesh3D            the mapper's map, one mesh per square chunk: ``map/height``
                                       replies and ``map/update`` tiles merged into it; a tile
                                       re-sends the chunks it touched (:mod:`services.view.scene`)
world/prior          Mesh3D            a prior put on ``map/prior`` (the client's map)
world/drone          Points3D          Pose x, y, z (and world/drone/heading, Arrows3D, its yaw)
world/path/flown     LineStrips3D      the poses so far (:class:`services.view.scene.FlownPath`)
world/path/planned   LineStrips3D      Path ``waypoints`` (cleared on ``no-path``; ``unchanged``
                                       keeps the last one)
world/goal           Points3D          Goal x, y, z
geo/flown, geo/drone GeoLineStrings,   the flown path and the drone in WGS 84, when the map has a
                     GeoPoints         ``crs`` (pyproj), for Rerun's map view
info/crs             TextDocument      the map's CRS, when it has or changes one
info/log             TextLog           bad messages (rate-limited, as the Python log)
==================== ================= ============================================================

Timelines: ``time`` (the message's ``stamp``, Unix seconds) on everything; ``frame`` (the frame seq)
on frames, keypoints and the tiles a frame made.

A message that does not decode, names another drone or fails to log is counted (``bad_messages``,
``log_errors``), logged (rate-limited) and dropped; the view goes on.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
from pyproj import Transformer

from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Keypoints,
    Message,
    Path,
    Pose,
    ProtoError,
    decode,
    keys,
)
from services.runtime.log import RateLimitedLog
from services.view.config import LogOptions
from services.view.scene import FlownPath, chunk_boxes, chunks_touching, grid_arrays, height_mesh

log = logging.getLogger("vgf.view")

CAMERA_PLANE_M = 5.0
"""Distance of the drawn image plane from the camera, metres (the frustum's length in the 3D view)."""
KEYPOINT_RGB = (255, 140, 0)
GOAL_RGB = (230, 30, 30)
DRONE_RGB = (30, 120, 255)
PLANNED_RGB = (255, 255, 255)
FLOWN_RGB = (30, 120, 255)
MAP_ENTITY = "world/map"
PRIOR_ENTITY = "world/prior"


def stream_types(drone: str) -> dict[str, tuple[str, type[Message]]]:
    """Key -> (stream name, message type) of everything the view follows for ``drone``."""
    return {
        keys.frame_key(drone): ("frame", Frame),
        keys.keypoints_key(drone): ("keypoints", Keypoints),
        keys.update_key(drone): ("tile", HeightMapTile),
        keys.height_key(drone): ("map", HeightMap),
        keys.prior_key(drone): ("prior", HeightMap),
        keys.pose_key(drone): ("pose", Pose),
        keys.path_key(drone): ("path", Path),
        keys.goal_key(drone): ("goal", Goal),
    }


@dataclass
class HeldMap:
    """The view's copy of a height map: the grid and its heights (tiles are merged into it)."""

    heights: np.ndarray
    """float32 (H, W) metres, NaN unknown."""
    x0: float
    y0: float
    res: float
    epoch: int = 0
    version: int = 0
    crs: str = ""
    stamp: float = 0.0
    """``stamp`` of the newest message merged (the time the next mesh is logged at)."""
    frame_seq: int | None = None
    dirty: bool = True
    """Something changed since the last mesh."""
    dirty_box: tuple[int, int, int, int] | None = None
    """Map cells ``(r0, r1, c0, c1)`` changed since the last mesh; None with ``dirty``: all of them."""
    top: float = 0.0
    """Height of the brightest colour of the chunks logged (auto: raised, all re-sent, when exceeded)."""
    vertex_shape: tuple[int, int] | None = None
    """Vertex grid of the chunks logged (None: none logged yet for this grid)."""
    triangles: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    """The triangles last logged per chunk (they follow which cells are known; re-sent on a change)."""

    def touch(self, r0: int, r1: int, c0: int, c1: int) -> None:
        """Cells ``r0:r1, c0:c1`` changed."""
        if self.dirty and self.dirty_box is None:
            return  # all of it is to be sent already
        b = self.dirty_box if self.dirty else None
        self.dirty_box = (
            (r0, r1, c0, c1) if b is None else (min(b[0], r0), max(b[1], r1), min(b[2], c0), max(b[3], c1))
        )
        self.dirty = True

    def same_grid(self, t: HeightMapTile) -> bool:
        return (self.x0, self.y0, self.res, self.heights.shape) == (
            t.x0,
            t.y0,
            t.res,
            (t.grid_rows, t.grid_cols),
        )


class ViewCore:
    """Decodes one drone's samples and logs them to a Rerun recording (module docstring).

    Args:
        rec: the recording (its sinks: a file, a viewer).
        drone: the drone id followed.
        opts: what to log and how often.
        clock: monotonic seconds (throttling of the map and the flown path).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        drone: str,
        opts: LogOptions | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rec = rec
        self.drone = drone
        self.opts = opts or LogOptions()
        self.clock = clock
        self.streams = stream_types(drone)
        self.counters: Counter[str] = Counter()
        self.map: HeldMap | None = None
        self.flown = FlownPath(self.opts.path_min_step_m)
        self._flown_logged_at = -np.inf
        self._flown_dirty = False
        self._flown_stamp = 0.0
        self._map_logged_at = -np.inf
        self._map_entities: set[str] = set()
        self._frames = 0
        self._geo: Transformer | None = None
        self._geo_crs: str | None = None
        self._ratelog = RateLimitedLog(log, period_s=2.0)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------------------ input
    def handle(self, key: str, payload: bytes) -> None:
        """One sample: decode, log (or count and drop). Never raises for bad input."""
        got = self.streams.get(key)
        if got is None:
            self._bad(key, "not a key of this view")
            return
        stream, msg_type = got
        self.counters[f"received_{stream}"] += 1
        try:
            msg = decode(payload, msg_type)
        except ProtoError as e:
            self._bad(key, str(e))
            return
        drone = getattr(msg, "drone_id", None)
        if drone != self.drone:
            self._bad(key, f"drone_id {drone!r} != the key's {self.drone!r}")
            return
        self.handle_message(stream, msg)

    def handle_message(self, stream: str, msg: Message) -> None:
        """A decoded message of ``stream`` (a name of :func:`stream_types`)."""
        try:
            self.rec.reset_time()
            self.rec.set_time("time", timestamp=float(getattr(msg, "stamp", 0.0)))
            getattr(self, f"_on_{stream}")(msg)
        except Exception as e:  # noqa: BLE001 - a message the logger chokes on must not stop the view
            self.counters["log_errors"] += 1
            self._ratelog.warning(f"log:{stream}", "could not log a %s: %r", stream, e)
        self.flush()

    def flush(self, force: bool = False) -> None:
        """Log what is throttled (the map mesh, the flown path) when its interval has passed (or now)."""
        now = self.clock()
        try:
            m = self.map
            if m is not None and m.dirty and (force or now - self._map_logged_at >= self.opts.map_interval_s):
                self._map_logged_at = now
                self._log_map(m)
            if self._flown_dirty and (force or now - self._flown_logged_at >= self.opts.path_interval_s):
                self._flown_logged_at = now
                self._log_flown()
        except Exception as e:  # noqa: BLE001 - as in handle_message
            self.counters["log_errors"] += 1
            self._ratelog.warning("log:flush", "could not log the map or the flown path: %r", e)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def _bad(self, key: str, reason: str) -> None:
        self.counters["bad_messages"] += 1
        self._ratelog.warning(f"bad:{key}", "dropped a bad message on %s: %s", key, reason)
        try:
            self.rec.reset_time()
            self.rec.log("info/log", rr.TextLog(f"dropped a bad message on {key}: {reason}", level="WARN"))
        except Exception:  # noqa: BLE001 - the count and the Python log above already say it
            pass

    # ------------------------------------------------------------------------------ streams
    def _on_frame(self, f: Frame) -> None:
        self._frames += 1
        if (self._frames - 1) % self.opts.image_every:
            self.counters["frames_skipped"] += 1
            return
        self.rec.set_time("frame", sequence=f.seq)
        T = f.world_T_camera
        self.rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        k, img = f.intrinsics, f.image
        self.rec.log(
            "world/camera/image",
            rr.Pinhole(
                focal_length=[k.fx, k.fy],
                principal_point=[k.cx, k.cy],
                width=img.width,
                height=img.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=CAMERA_PLANE_M,
            ),
        )
        if img.encoding == "rgb8":
            pixels = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
            self.rec.log("world/camera/image", rr.Image(pixels, color_model="RGB"))
        else:
            media = "image/jpeg" if img.encoding == "jpeg" else "image/png"
            self.rec.log("world/camera/image", rr.EncodedImage(contents=img.data, media_type=media))
        self.counters["frames_logged"] += 1

    def _on_keypoints(self, kp: Keypoints) -> None:
        self.rec.set_time("frame", sequence=kp.frame_seq)
        self.rec.log(
            "world/keypoints",
            rr.Points3D(kp.points, radii=self.opts.keypoint_radius_m, colors=KEYPOINT_RGB),
        )
        self.counters["keypoints_logged"] += 1
        self.counters["keypoint_points"] += len(kp)

    def _on_tile(self, t: HeightMapTile) -> None:
        m = self.map
        if m is not None and (t.epoch, t.version) < (m.epoch, m.version) and m.same_grid(t):
            self.counters["tiles_stale"] += 1  # already in the full map the view holds
            return
        if m is None or not m.same_grid(t) or t.epoch != m.epoch:
            m = self.map = HeldMap(
                heights=np.full((t.grid_rows, t.grid_cols), np.nan, np.float32), x0=t.x0, y0=t.y0, res=t.res
            )
        m.epoch, m.version, m.stamp = t.epoch, max(m.version, t.version), t.stamp
        self._take_crs(m, t.crs or "")
        h, w = t.heights.shape
        if h and w:
            m.heights[t.row0 : t.row0 + h, t.col0 : t.col0 + w] = t.heights
            m.frame_seq = t.frame_seq
            m.touch(t.row0, t.row0 + h, t.col0, t.col0 + w)
            self.counters["tiles_merged"] += 1
        else:
            self.counters["tiles_empty"] += 1

    def _on_map(self, hm: HeightMap) -> None:
        """A whole map (a ``map/height`` reply): replaces the held one unless older."""
        m = self.map
        if m is not None and (hm.epoch or 0, hm.version) < (m.epoch, m.version):
            self.counters["maps_stale"] += 1
            return
        self.map = HeldMap(
            heights=hm.heights.copy(), x0=hm.x0, y0=hm.y0, res=hm.res, epoch=hm.epoch or 0,
            version=hm.version, stamp=hm.stamp,
        )  # fmt: skip
        self._take_crs(self.map, hm.crs or "")
        self.counters["maps_taken"] += 1

    def _on_prior(self, hm: HeightMap) -> None:
        mesh = height_mesh(hm.heights, hm.x0, hm.y0, hm.res, self.opts.map_max_cells, self.opts.map_top_m)
        self.rec.log(
            PRIOR_ENTITY,
            rr.Mesh3D(
                vertex_positions=mesh.positions,
                triangle_indices=mesh.triangles,
                vertex_normals=mesh.normals,
                vertex_colors=mesh.colors,
            ),
        )
        self.counters["prior_logged"] += 1

    def _on_pose(self, p: Pose) -> None:
        self.rec.log("world/drone", rr.Points3D([[p.x, p.y, p.z]], radii=0.8, colors=DRONE_RGB))
        heading = [[np.cos(p.yaw) * 4.0, np.sin(p.yaw) * 4.0, 0.0]]
        self.rec.log("world/drone/heading", rr.Arrows3D(origins=[[p.x, p.y, p.z]], vectors=heading))
        self.counters["poses_logged"] += 1
        if self.flown.add(p.x, p.y, p.z):
            self._flown_dirty = True
            self._flown_stamp = p.stamp

    def _on_path(self, path: Path) -> None:
        if path.status == "unchanged":
            self.counters["paths_unchanged"] += 1
            return
        if path.status == "no-path":
            self.rec.log("world/path/planned", rr.Clear(recursive=False))
            self.counters["paths_cleared"] += 1
            return
        self.rec.log("world/path/planned", rr.LineStrips3D([path.waypoints], radii=0.4, colors=PLANNED_RGB))
        self.counters["paths_logged"] += 1
        self.counters["path_points"] += int(path.waypoints.shape[0])

    def _on_goal(self, g: Goal) -> None:
        self.rec.log("world/goal", rr.Points3D([[g.x, g.y, g.z]], radii=1.5, colors=GOAL_RGB))
        self.counters["goals_logged"] += 1

    # ------------------------------------------------------------------------------ throttled logs
    def _log_map(self, m: HeldMap) -> None:
        """The chunks of the held map that changed since the last mesh (all of them for a new grid or
        a colour scale raised), each as a Mesh3D at ``world/map/<i>_<j>``."""
        self.rec.reset_time()
        self.rec.set_time("time", timestamp=m.stamp or time.time())
        if m.frame_seq is not None:
            self.rec.set_time("frame", sequence=m.frame_seq)
        o = self.opts
        top = o.map_top_m
        if top <= 0:  # auto: a round height above the highest cell, raised (all re-sent) when exceeded
            highest = float(np.nanmax(m.heights)) if np.isfinite(m.heights).any() else 0.0
            if highest > m.top or m.top == 0.0:
                m.top = max(10.0, 10.0 * np.ceil(highest / 10.0))
                m.dirty_box = None
            top = m.top
        arrays = grid_arrays(m.heights, m.x0, m.y0, m.res, o.map_max_cells, top)
        boxes = chunk_boxes(arrays.shape, o.map_chunk)
        entities = {ij: f"{MAP_ENTITY}/{ij[0]}_{ij[1]}" for ij in boxes}
        if m.dirty_box is None or arrays.shape != m.vertex_shape:
            for gone in self._map_entities - set(entities.values()):  # a new grid: the old chunks go
                self.rec.log(gone, rr.Clear(recursive=False))
            self._map_entities = set(entities.values())
            todo = list(boxes)
            m.triangles.clear()
        else:
            k = arrays.block
            r0, r1, c0, c1 = m.dirty_box
            todo = chunks_touching(boxes, (r0 // k, -(-r1 // k)), (c0 // k, -(-c1 // k)))
        for ij in todo:
            mesh = arrays.mesh(boxes[ij])
            old = m.triangles.get(ij)
            if old is None or not np.array_equal(old, mesh.triangles):
                archetype = rr.Mesh3D(
                    vertex_positions=mesh.positions,
                    triangle_indices=mesh.triangles,
                    vertex_normals=mesh.normals,
                    vertex_colors=mesh.colors,
                )
                m.triangles[ij] = mesh.triangles
                self.counters["map_triangle_updates"] += 1
            else:
                archetype = rr.Mesh3D.from_fields(
                    vertex_positions=mesh.positions, vertex_normals=mesh.normals, vertex_colors=mesh.colors
                )
            self.rec.log(entities[ij], archetype)
        m.vertex_shape = arrays.shape
        m.dirty, m.dirty_box = False, None
        self.counters["map_updates"] += 1
        self.counters["map_chunks_logged"] += len(todo)

    def _log_flown(self) -> None:
        self.rec.reset_time()
        self.rec.set_time("time", timestamp=self._flown_stamp)
        pts = self.flown.array()
        self.rec.log("world/path/flown", rr.LineStrips3D([pts], radii=0.3, colors=FLOWN_RGB))
        self._flown_dirty = False
        self.counters["flown_logged"] += 1
        if self._geo is not None and len(pts):
            lon, lat = self._geo.transform(pts[:, 0], pts[:, 1])
            lat_lon = np.c_[lat, lon]
            self.rec.log("geo/flown", rr.GeoLineStrings(lat_lon=[lat_lon], radii=rr.Radius.ui_points(3.0)))
            self.rec.log("geo/drone", rr.GeoPoints(lat_lon=lat_lon[-1:], radii=rr.Radius.ui_points(8.0)))
            self.counters["geo_logged"] += 1

    def _take_crs(self, m: HeldMap, crs: str) -> None:
        """The map's CRS: said once in info/crs, and the WGS 84 projection of the geo entities made."""
        m.crs = crs
        if crs == self._geo_crs:
            return
        self._geo_crs = crs
        self._geo = None
        self.rec.log("info/crs", rr.TextDocument(f"map CRS: {crs}" if crs else "map CRS: none (local frame)"))
        if not crs:
            return
        try:
            self._geo = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        except Exception as e:  # noqa: BLE001 - pyproj.exceptions.CRSError and PROJ's own: no geo view
            self.counters["crs_unknown"] += 1
            self._ratelog.warning(
                "crs", "the map's CRS %r is unknown to pyproj (%r): no geo view", crs[:60], e
            )
