"""``vgf view`` as a process over real Zenoh (a router on a free localhost port, multicast scouting off):
a test client plays a short flight's messages and answers the map query as the mapper would; the
view's .rrd is read back with rerun's chunk API and holds exactly what was put."""

from __future__ import annotations

import time

import numpy as np
import pytest

from proto import Frame, Goal, HeightMap, HeightMapTile, Intrinsics, Keypoints, Path, Pose, encode_image, keys
from services.runtime.service import Service
from services.view import main_view
from tests.conftest import client_config, start_router, wait_until
from tests.view.rrd import map_chunks, map_heights, map_updates, read_rrd, with_column

pytestmark = pytest.mark.integration

D = "d1"
N = 12
"""Moments of the played flight: a frame, its keypoints, a tile and a pose each; a path every other."""
GRID = (N, 10)


def flight(seq: int) -> dict[str, object]:
    """The messages of moment ``seq`` (1..N) by key: the drone flies east 3 m a moment at 20 m."""
    x = 3.0 * seq
    stamp = 2000.0 + seq
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    T[:3, 3] = [x, 5.0, 20.0]
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, : seq * 5] = 200
    n = 5 + seq
    pts = np.c_[np.full(n, x), np.arange(n), np.zeros(n)].astype(np.float32)
    row = np.full((1, GRID[1]), float(seq), np.float32)
    out: dict[str, object] = {
        keys.frame_key(D): Frame(
            drone_id=D, seq=seq, stamp=stamp, image=encode_image(rgb, "jpeg"), world_T_camera=T,
            intrinsics=Intrinsics(fx=60.0, fy=60.0, cx=32.0, cy=24.0),
        ),
        keys.keypoints_key(D): Keypoints(
            drone_id=D, frame_seq=seq, stamp=stamp, points=pts, track_ids=np.arange(n),
            obs_counts=np.ones(n, np.int32), sigma=np.full(n, 0.1, np.float32),
        ),
        keys.update_key(D): HeightMapTile(
            drone_id=D, version=1 + seq, epoch=3, x0=0.0, y0=0.0, res=2.0, grid_rows=GRID[0],
            grid_cols=GRID[1], row0=seq - 1, col0=0, heights=row, confidence=np.ones_like(row),
            frame_seq=seq, frame_stamp=stamp, stamp=stamp,
        ),
        keys.pose_key(D): Pose(drone_id=D, seq=seq, x=x, y=5.0, z=20.0, yaw=0.0, stamp=stamp),
    }  # fmt: skip
    if seq % 2 == 0:
        wp = np.c_[np.linspace(x, 60.0, seq), np.full(seq, 5.0), np.full(seq, 20.0)]
        out[keys.path_key(D)] = Path(
            drone_id=D, goal_id=1, plan_seq=seq, status="ok", waypoints=wp, cost=60.0 - x, stamp=stamp
        )
    return out


def the_map() -> HeightMap:
    """What the stand-in mapper answers on map/height: version 1 of epoch 3, all 0 m."""
    h = np.zeros(GRID, np.float32)
    return HeightMap(drone_id=D, version=1, epoch=3, x0=0.0, y0=0.0, res=2.0, heights=h,
                     confidence=np.ones_like(h), stamp=2000.0)  # fmt: skip


def counts(rows: dict) -> dict[str, int]:
    return {
        "frames": len(rows.get("/world/camera", [])),
        "images": len(with_column(rows.get("/world/camera/image", []), "EncodedImage:blob")),
        "keypoints": len(rows.get("/world/keypoints", [])),
        "maps": len(map_updates(rows)),
        "poses": len(rows.get("/world/drone", [])),
        "paths": len(rows.get("/world/path/planned", [])),
        "goals": len(rows.get("/world/goal", [])),
    }


EXPECTED = {"frames": N, "images": N, "keypoints": N, "maps": 1 + N, "poses": N, "paths": N // 2, "goals": 1}
"""One mesh for the queried map and one per tile (no throttling in the test), one row per message."""


def test_vgf_view_logs_a_played_flight_to_an_rrd_and_stops_on_sigterm(spawn, tmp_path):
    endpoint = start_router(spawn)
    out = tmp_path / "view.rrd"
    with Service(client_config(endpoint, "mapper-standin", "t0")) as svc:
        svc.declare_queryable(keys.height_key(D), lambda key, params: the_map())
        view = spawn(
            ["-m", "services.cli", "view", D, "--connect", endpoint, "--save", str(out),
             "--log.map-interval-s", "0", "--log.path-interval-s", "0", "--log-level", "WARNING"],
            ready=f"vgf view {D}: following",
        )  # fmt: skip
        for key in [*flight(2), keys.goal_key(D)]:
            assert svc.wait_matching(key, timeout=20.0), f"the view never subscribed to {key}"
        svc.publish(keys.goal_key(D), Goal(drone_id=D, goal_id=1, x=60.0, y=5.0, z=20.0, stamp=2000.0))
        for seq in range(1, N + 1):
            for key, msg in flight(seq).items():
                svc.publish(key, msg)
            time.sleep(0.05)
        svc.publish_raw(keys.pose_key(D), b"\xc1 not a message")  # a bad one: counted, the view goes on
        # the file grows while the view runs: wait until it holds everything, then stop the view
        growing = lambda: counts(read_rrd(out, complete=False))  # noqa: E731
        assert wait_until(lambda: growing() == EXPECTED, timeout=30.0, poll=0.3), growing()
    assert view.terminate(timeout=20.0) == 0, view.log_text()[-3000:]
    summary = view.wait_for(f"vgf view {D}:", timeout=5.0)
    assert f"{N} frames" in summary and f"{1 + N} map meshes" in summary and "1 bad messages" in summary

    rows = read_rrd(out)  # the finished file (with its footer: a truncated one fails here)
    assert counts(rows) == EXPECTED
    z = map_heights(rows, 0.0, 0.0, 2.0, GRID)
    np.testing.assert_array_equal(
        z, np.repeat(np.arange(1, N + 1.0)[:, None], GRID[1], 1)
    )  # every tile merged
    assert [r["frame"] for r in rows["/world/map/0_0"][1:]] == list(range(1, N + 1))
    flown = rows["/world/path/flown"][-1]["LineStrips3D:strips"][0]
    np.testing.assert_allclose(np.asarray(flown)[:, 0], 3.0 * np.arange(1, N + 1))  # every pose, in order
    last_plan = rows["/world/path/planned"][-1]["LineStrips3D:strips"][0]
    assert len(last_plan) == N  # the last path's waypoints
    kp = rows["/world/keypoints"]
    assert [len(r["Points3D:positions"]) for r in kp] == [5 + s for s in range(1, N + 1)]
    (bad,) = rows["/info/log"]
    assert bad["TextLog:text"][0].startswith(f"dropped a bad message on {keys.pose_key(D)}")


def test_vgf_view_stops_after_its_duration_with_a_complete_file(spawn, tmp_path):
    endpoint = start_router(spawn)
    out = tmp_path / "short.rrd"
    view = spawn(
        ["-m", "services.cli", "view", D, "--connect", endpoint, "--save", str(out), "--duration", "1.5",
         "--no-query-map"],
        ready=f"vgf view {D}: following",
    )  # fmt: skip
    assert view.popen.wait(30) == 0
    rows = read_rrd(out)
    assert rows["/world"][0]["ViewCoordinates:xyz"] is not None and not map_chunks(rows)


@pytest.mark.parametrize(
    "argv, error",
    [
        ([D], "say where to log"),
        ([D, "--save", "out.png"], "must name an .rrd file"),
        ([D, "--viewer", "http://x:9876"], "rerun:// or rerun+http"),
        (["bad id!", "--save", "x.rrd"], "not a valid"),
        ([D, "--save", "x.rrd", "--log.image-every", "0"], "image_every must be >= 1"),
    ],
)
def test_bad_options_exit_2_before_any_session(argv, error, capsys):
    with pytest.raises(SystemExit) as e:
        main_view(argv)
    assert e.value.code == 2 and error in capsys.readouterr().err
