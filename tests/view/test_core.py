"""The view's core without Zenoh: wire bytes in, an .rrd file out, read back with rerun's chunk API."""

from __future__ import annotations

from pathlib import Path as FilePath

import numpy as np
import pytest
import rerun as rr
from pyproj import Transformer

from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Intrinsics,
    Keypoints,
    Path,
    Pose,
    encode,
    encode_image,
    keys,
)
from services.view.config import LogOptions
from services.view.core import ViewCore
from tests.view.rrd import map_chunks, map_heights, map_updates, read_rrd, with_column

D = "d1"
EVERY = LogOptions(map_interval_s=0.0, path_interval_s=0.0)
"""No throttling: one mesh per map change, one flown-path log per pose that adds a point."""


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Recording:
    """A ViewCore writing to a file; ``rows()`` closes the file and reads it back."""

    def __init__(self, path: FilePath, opts: LogOptions = EVERY, rec_wrapper=None) -> None:
        self.path = path
        self.rec = rr.RecordingStream("vgf_view_test")
        self.rec.set_sinks(rr.FileSink(str(path)))
        self.clock = Clock()
        target = rec_wrapper(self.rec) if rec_wrapper else self.rec
        self.core = ViewCore(target, D, opts, clock=self.clock)

    def put(self, key: str, msg) -> None:
        self.core.handle(key, msg if isinstance(msg, bytes) else encode(msg))

    def rows(self) -> dict:
        self.core.flush(force=True)
        self.rec.flush()
        self.rec.disconnect()
        return read_rrd(self.path)


@pytest.fixture
def recording(tmp_path):
    return lambda **kw: Recording(tmp_path / "view.rrd", **kw)


def frame(seq: int, encoding: str = "jpeg") -> Frame:
    rgb = np.full((24, 32, 3), seq * 10 % 255, np.uint8)
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    T[:3, 3] = [seq, 2.0, 20.0]
    return Frame(
        drone_id=D, seq=seq, stamp=1000.0 + seq, image=encode_image(rgb, encoding),
        intrinsics=Intrinsics(fx=30.0, fy=30.0, cx=16.0, cy=12.0), world_T_camera=T,
    )  # fmt: skip


def keypoints(seq: int, n: int) -> Keypoints:
    pts = np.c_[np.arange(n), np.full(n, seq), np.ones(n)].astype(np.float32)
    return Keypoints(
        drone_id=D, frame_seq=seq, stamp=1000.0 + seq, points=pts, track_ids=np.arange(n),
        obs_counts=np.ones(n, np.int32), sigma=np.full(n, 0.2, np.float32),
    )  # fmt: skip


def pose(seq: int, x: float, y: float = 0.0) -> Pose:
    return Pose(drone_id=D, seq=seq, x=x, y=y, z=20.0, yaw=0.5, stamp=1000.0 + seq)


def path(seq: int, status: str = "ok", n: int = 3) -> Path:
    wp = np.c_[np.arange(n), np.arange(n) * 2.0, np.full(n, 20.0)] if status == "ok" else np.zeros((0, 3))
    cost = float(n) if status == "ok" else float("inf")
    return Path(
        drone_id=D, goal_id=1, plan_seq=seq, status=status, waypoints=wp, cost=cost, stamp=1000.0 + seq
    )


def tile(
    version: int, row0: int, col0: int, heights, epoch: int = 7, grid=(6, 8), crs=None, **kw
) -> HeightMapTile:
    h = np.asarray(heights, np.float32)
    return HeightMapTile(
        drone_id=D, version=version, epoch=epoch, x0=kw.get("x0", 0.0), y0=kw.get("y0", 0.0), res=2.0,
        grid_rows=grid[0], grid_cols=grid[1], row0=row0, col0=col0, heights=h,
        confidence=np.ones_like(h), stamp=1000.0 + version, crs=crs, frame_seq=kw.get("frame_seq"),
    )  # fmt: skip


def mesh_z(row: dict, shape: tuple[int, int]) -> np.ndarray:
    return np.asarray(row["Mesh3D:vertex_positions"], np.float32)[:, 2].reshape(shape)


def test_every_stream_lands_on_its_entity(recording):
    r = recording()
    for seq in range(1, 6):
        r.put(keys.frame_key(D), frame(seq, "jpeg" if seq % 2 else "rgb8"))
        r.put(keys.keypoints_key(D), keypoints(seq, n=seq + 2))
        r.put(keys.pose_key(D), pose(seq, x=float(seq)))
    r.put(keys.path_key(D), path(1, n=4))
    r.put(keys.goal_key(D), Goal(drone_id=D, goal_id=1, x=50.0, y=60.0, z=20.0))
    prior = np.arange(12, dtype=np.float32).reshape(3, 4)
    r.put(keys.prior_key(D), HeightMap(drone_id=D, version=0, x0=0.0, y0=0.0, res=2.0, heights=prior,
                                       confidence=np.ones_like(prior)))  # fmt: skip
    c = r.core.counters
    rows = r.rows()
    assert len(rows["/world/camera"]) == 5 == c["frames_logged"]
    np.testing.assert_allclose(rows["/world/camera"][-1]["Transform3D:translation"], [[5.0, 2.0, 20.0]])
    images = rows["/world/camera/image"]
    assert (
        len(with_column(images, "EncodedImage:blob")) == 3 and len(with_column(images, "Image:buffer")) == 2
    )
    assert len(with_column(images, "Pinhole:image_from_camera")) == 5
    kp = rows["/world/keypoints"]
    assert [len(row["Points3D:positions"]) for row in kp] == [3, 4, 5, 6, 7]
    assert [row["frame"] for row in kp] == [1, 2, 3, 4, 5]  # the frame timeline
    assert len(rows["/world/drone"]) == 5 and len(rows["/world/drone/heading"]) == 5
    flown = rows["/world/path/flown"]
    assert len(flown) == 5 and len(flown[-1]["LineStrips3D:strips"][0]) == 5
    np.testing.assert_allclose(flown[-1]["LineStrips3D:strips"][0][-1], [5.0, 0.0, 20.0])
    (planned,) = rows["/world/path/planned"]
    np.testing.assert_allclose(planned["LineStrips3D:strips"][0], path(1, n=4).waypoints)
    np.testing.assert_allclose(rows["/world/goal"][0]["Points3D:positions"], [[50.0, 60.0, 20.0]])
    (pm,) = rows["/world/prior"]
    np.testing.assert_allclose(mesh_z(pm, (3, 4)), prior)
    assert rows["/world"][0]["ViewCoordinates:xyz"] is not None
    assert c["bad_messages"] == 0 and c["log_errors"] == 0


def test_tiles_merge_into_the_held_map_and_resend_only_the_chunks_they_touch(recording):
    r = recording(opts=LogOptions(map_interval_s=0.0, path_interval_s=0.0, map_chunk=4))
    grid = (12, 16)  # 3 x 4 chunks of 4 x 4 vertices (plus the shared edge row and column)
    full = np.full(grid, np.nan, np.float32)
    full[:, :8] = 1.0
    r.put(keys.update_key(D), tile(1, 0, 0, full, grid=grid))  # a prior's full tile: the west half known
    r.put(keys.update_key(D), tile(2, 1, 1, np.full((2, 2), 9.0), grid=grid, frame_seq=11))  # one chunk
    r.put(keys.update_key(D), tile(2, 0, 0, np.zeros((0, 0)), grid=grid))  # a moment that changed nothing
    r.put(keys.update_key(D), tile(3, 0, 8, np.full((12, 8), 2.0), grid=grid, frame_seq=12))  # the east half
    c = r.core.counters
    assert c["map_updates"] == 3 and c["tiles_empty"] == 1  # the empty tile draws nothing
    assert c["map_chunks_logged"] == 12 + 1 + 9  # all; the one under the tile; the 3 x 3 east of col 4
    rows = r.rows()
    assert len(map_updates(rows)) == 3
    want = full.copy()
    want[1:3, 1:3] = 9.0
    want[:, 8:] = 2.0
    np.testing.assert_allclose(map_heights(rows, 0.0, 0.0, 2.0, grid), want)
    chunks = map_chunks(rows)
    assert len(chunks) == 12 and len(chunks["/world/map/0_0"]) == 2 and len(chunks["/world/map/2_0"]) == 1
    second = chunks["/world/map/0_0"][1]
    assert second["frame"] == 11 and second.get("Mesh3D:triangle_indices") is None  # known cells unchanged
    # the surface has no gap and no overlap: every 2 x 2 block of cells is two triangles of one chunk
    newest = [
        with_column(rs, "Mesh3D:triangle_indices")[-1]["Mesh3D:triangle_indices"] for rs in chunks.values()
    ]
    assert sum(len(t) for t in newest) == 2 * 11 * 15


def test_the_map_mesh_is_throttled_and_merges_what_came_between(recording):
    r = recording(opts=LogOptions(map_interval_s=1.0))
    for v in range(1, 11):  # ten tiles within the same second: one mesh now, the rest merged later
        r.put(keys.update_key(D), tile(v, v % 6, 0, np.full((1, 8), float(v))))
    assert r.core.counters["map_updates"] == 1
    r.clock.t = 1.5
    r.core.flush()
    assert r.core.counters["map_updates"] == 2
    rows = r.rows()
    z = map_heights(rows, 0.0, 0.0, 2.0, (6, 8))
    np.testing.assert_allclose(z[:, 0], [6.0, 7.0, 8.0, 9.0, 10.0, 5.0])  # the newest tile of each row


def test_stale_tiles_and_a_new_grid(recording):
    r = recording(opts=LogOptions(map_interval_s=0.0, path_interval_s=0.0, map_chunk=4))
    h = np.full((6, 8), 3.0, np.float32)  # 2 x 2 chunks
    r.put(keys.height_key(D), HeightMap(drone_id=D, version=5, epoch=7, x0=0.0, y0=0.0, res=2.0, heights=h,
                                        confidence=np.ones_like(h), stamp=1005.0))  # fmt: skip
    r.put(keys.update_key(D), tile(4, 0, 0, np.full((2, 2), 50.0)))  # older than the full map: dropped
    new_epoch = tile(10, 0, 0, np.full((4, 4), 8.0), epoch=9, grid=(4, 4))  # a restarted mapper, 1 chunk
    r.put(keys.update_key(D), new_epoch)
    c = r.core.counters
    assert (c["maps_taken"], c["tiles_stale"], c["tiles_merged"], c["map_updates"]) == (1, 1, 1, 2)
    rows = r.rows()
    first, second = rows["/world/map/0_0"]
    assert len(first["Mesh3D:vertex_positions"]) == 25 and len(second["Mesh3D:vertex_positions"]) == 16
    for gone in ("0_1", "1_0", "1_1"):  # the old grid's other chunks are cleared
        old, clear = rows[f"/world/map/{gone}"]
        assert clear["time"] == second["time"] and clear.get("Mesh3D:vertex_positions") is None
    np.testing.assert_allclose(map_heights(rows, 0.0, 0.0, 2.0, (6, 8))[:4, :4], np.full((4, 4), 8.0))
    assert np.isnan(map_heights(rows, 0.0, 0.0, 2.0, (6, 8))[4:, 4:]).all()


def test_paths_no_path_clears_and_unchanged_keeps_the_plan(recording):
    r = recording()
    r.put(keys.path_key(D), path(1, n=3))
    unchanged = Path(drone_id=D, goal_id=1, plan_seq=2, status="unchanged", waypoints=np.zeros((0, 3)),
                     cost=float("inf"), stamp=1002.0)  # fmt: skip
    r.put(keys.path_key(D), unchanged)
    r.put(keys.path_key(D), path(3, status="no-path"))
    c = r.core.counters
    assert (c["paths_logged"], c["paths_unchanged"], c["paths_cleared"]) == (1, 1, 1)
    rows = r.rows()["/world/path/planned"]
    assert len(rows) == 2 and len(rows[0]["LineStrips3D:strips"][0]) == 3
    assert rows[1].get("LineStrips3D:strips") is None  # the Clear: the strips are gone from the view


def test_bad_messages_are_counted_logged_and_the_view_goes_on(recording):
    class FailingOn:
        """A recording whose log raises for one entity (a message the logger cannot take)."""

        def __init__(self, rec, entity: str) -> None:
            self.rec, self.entity = rec, entity

        def log(self, entity, *a, **kw):
            if entity == self.entity:
                raise ValueError("rerun refused it")
            return self.rec.log(entity, *a, **kw)

        def __getattr__(self, name):
            return getattr(self.rec, name)

    r = recording(rec_wrapper=lambda rec: FailingOn(rec, "world/goal"))
    r.put(keys.frame_key(D), b"\x00 not msgpack")
    r.put(keys.frame_key(D), pose(1, 0.0))  # a Pose on the frame key
    r.put(keys.pose_key(D), Pose(drone_id="d2", seq=1, x=0.0, y=0.0, z=0.0, yaw=0.0))  # another drone
    r.put("vgf/d1/somewhere", pose(1, 0.0))  # not a key of the view
    r.put(keys.goal_key(D), Goal(drone_id=D, goal_id=1, x=1.0, y=2.0, z=3.0))  # the logger fails
    r.put(keys.pose_key(D), pose(2, 4.0))  # and the view goes on
    r.put(keys.frame_key(D), frame(3))
    c = r.core.counters
    assert c["bad_messages"] == 4 and c["log_errors"] == 1
    assert c["poses_logged"] == 1 and c["frames_logged"] == 1
    rows = r.rows()
    texts = [row["TextLog:text"][0] for row in rows["/info/log"]]
    assert len(texts) == 4 and all(t.startswith("dropped a bad message on ") for t in texts)
    assert "not valid msgpack" in texts[0] and "'d2'" in texts[2]
    assert "/world/goal" not in rows and len(rows["/world/drone"]) == 1


def test_a_map_crs_gives_the_flown_path_in_wgs84(recording):
    r = recording()
    x0, y0 = 500000.0, 5500000.0
    r.put(keys.update_key(D), tile(1, 0, 0, np.zeros((6, 8)), crs="EPSG:32633", x0=x0, y0=y0))
    xs = x0 + np.array([0.0, 10.0, 20.0])
    for i, x in enumerate(xs):
        r.put(keys.pose_key(D), pose(i, x=float(x), y=y0 + 5.0))
    rows = r.rows()
    assert rows["/info/crs"][0]["TextDocument:text"] == ["map CRS: EPSG:32633"]
    lat_lon = np.asarray(rows["/geo/flown"][-1]["GeoLineStrings:line_strings"][0])
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(
        xs, np.full(3, y0 + 5.0)
    )
    np.testing.assert_allclose(lat_lon, np.c_[lat, lon], atol=1e-9)
    assert abs(lat_lon[0, 1] - 15.0) < 1e-9  # UTM 33N's false easting is its central meridian, 15 E
    assert len(rows["/geo/drone"]) == 3


def test_a_map_without_crs_has_no_geo_view(recording):
    r = recording()
    r.put(keys.update_key(D), tile(1, 0, 0, np.zeros((6, 8))))
    r.put(keys.pose_key(D), pose(1, 3.0))
    rows = r.rows()
    assert "/geo/flown" not in rows and rows["/info/crs"][0]["TextDocument:text"] == [
        "map CRS: none (local frame)"
    ]
