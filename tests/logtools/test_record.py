"""``vgf record``'s writing side: project messages to an MCAP file of ROS 2 messages, read back with the
mcap library and the mcap_ros2 decoder (what Foxglove reads), and the map kept from tiles."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from common.ros2.msgs import heightmap_layers_from_gridmap
from proto import HeightMap, HeightMapTile, Keypoints, Pose, encode_image
from proto import Path as PathMsg
from proto.messages import Frame, Intrinsics
from services.logtools.frames import mount_transform, quat_to_matrix, rigid
from services.logtools.record import MapKeeper, McapLog, RecordConfig, Recorder


def tile(version, row0, col0, h, w, value, rows=8, cols=10, epoch=5, conf=0.5):
    return HeightMapTile(
        drone_id="d1",
        version=version,
        x0=100.0,
        y0=-20.0,
        res=2.0,
        grid_rows=rows,
        grid_cols=cols,
        row0=row0,
        col0=col0,
        heights=np.full((h, w), value, np.float32),
        confidence=np.full((h, w), conf, np.float32),
        epoch=epoch,
        stamp=1000.0 + version,
    )


def read_mcap(path):
    """{topic: [(schema name, decoded message, log_time, publish_time)]} and the header's profile."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        profile = reader.get_header().profile
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append(
                (schema.name, decoded, message.log_time, message.publish_time)
            )
    assert summary is not None  # finished: summary and index written
    return out, profile


def test_map_keeper_tiles_whole_maps_and_epochs():
    k = MapKeeper("d1")
    k.tile(tile(3, 2, 3, 2, 2, 7.0))  # a partial tile of an unknown grid: the rest unknown
    assert not k.complete and k.version == 3
    hm = k.message()
    assert hm is not None and hm.shape == (8, 10) and np.isnan(hm.heights[0, 0]) and hm.heights[2, 3] == 7.0
    k.tile(tile(4, 0, 0, 1, 1, 9.0))
    whole = HeightMap(
        drone_id="d1",
        version=3,
        x0=100.0,
        y0=-20.0,
        res=2.0,
        heights=np.ones((8, 10), np.float32),
        confidence=np.ones((8, 10), np.float32),
        epoch=5,
    )
    k.whole(whole)  # version 3: the tile of version 4 taken before it is applied again on top
    hm = k.message()
    assert k.complete and k.version == 4 and hm is not None
    assert hm.heights[0, 0] == 9.0 and hm.heights[2, 3] == 1.0 and np.nansum(hm.heights) == 79 + 9
    k.tile(tile(1, 0, 0, 8, 10, 2.0, epoch=4))  # an older mapper epoch: ignored
    assert k.message().heights[5, 5] == 1.0  # type: ignore[union-attr]
    k.tile(tile(1, 0, 0, 6, 6, 3.0, rows=6, cols=6, epoch=6))  # a new epoch's whole grid
    assert k.complete and k.message().shape == (6, 6) and k.version == 1  # type: ignore[union-attr]


def test_recorder_writes_foxglove_readable_ros2_messages(tmp_path):
    path = tmp_path / "out.mcap"
    cfg = RecordConfig(out=str(path), drone="d1", altitude=20.0, margin=2.0, map_every_s=1.0)
    with open(path, "wb") as f:
        log = McapLog(f)
        rec = Recorder(cfg, log)
        rec.handle(tile(1, 0, 0, 8, 10, 5.0), 2000.0)
        assert rec.flush_map(2000.0)
        rec.handle(tile(2, 1, 2, 3, 4, 30.0, conf=1.0), 2000.2)
        assert not rec.flush_map(2000.5)  # within map_every_s
        kp = Keypoints(
            drone_id="d1",
            frame_seq=4,
            points=np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]], np.float32),
            track_ids=np.array([1, 2]),
            obs_counts=np.array([2, 3], np.int32),
            sigma=np.array([0.1, 0.2], np.float32),
            stamp=1999.5,
        )
        rec.handle(kp, 2000.6)
        wps = np.array([[101.0, -19.0, 20.0], [111.0, -19.0, 20.0], [111.0, -5.0, 20.0]])
        rec.handle(
            PathMsg(drone_id="d1", goal_id=1, plan_seq=1, status="ok", waypoints=wps, cost=24.0), 2000.7
        )
        rec.handle(
            PathMsg(
                drone_id="d1",
                goal_id=1,
                plan_seq=1,
                status="unchanged",
                waypoints=np.zeros((0, 3)),
                cost=24.0,
            ),
            2000.8,
        )
        rec.handle(
            Pose(drone_id="d1", seq=4, x=101.0, y=-19.0, z=20.0, yaw=math.pi / 2, stamp=1999.5), 2000.8
        )
        T = rigid(np.eye(3), (101.0, -19.0, 20.0)) @ mount_transform(math.radians(30))
        rgb = np.zeros((24, 32, 3), np.uint8)
        rgb[:, :, 0] = 200
        for enc in ("jpeg", "rgb8"):
            frame = Frame(
                drone_id="d1",
                seq=4,
                image=encode_image(rgb, enc),
                intrinsics=Intrinsics(fx=20.0, fy=21.0, cx=15.5, cy=11.5),
                world_T_camera=T,
                stamp=1999.5,
            )
            rec.handle(frame, 2000.9)
        assert rec.flush_map(2001.1)
        assert not rec.flush_map(2005.0)  # unchanged since
        log.finish()
    msgs, profile = read_mcap(path)
    assert profile == "ros2"
    p = "/vgf/d1/"
    counts = {t[len(p) :]: len(v) for t, v in msgs.items()}
    assert counts == {
        "map/grid_map": 2,
        "map/occupancy": 2,
        "slam/keypoints": 1,
        "plan/path": 1,  # the "unchanged" one is not a new path
        "pose": 1,
        "camera/image/compressed": 2,
        "camera/camera_info": 2,
        "camera/pose": 2,
    }
    # the grid map: the second holds the tile of version 2 on the prior of version 1
    name, gm, log_ns, pub_ns = msgs[p + "map/grid_map"][1]
    assert name == "grid_map_msgs/msg/GridMap" and log_ns == int(2001.1e9) and pub_ns == int(1002e9)
    layers = heightmap_layers_from_gridmap(gm)
    want = np.full((8, 10), 5.0, np.float32)
    want[1:4, 2:6] = 30.0
    assert (layers.x0, layers.y0, layers.res) == (100.0, -20.0, 2.0) and gm.header.frame_id == "map"
    np.testing.assert_array_equal(layers.layers["elevation"], want)
    assert float(layers.layers["confidence"][2, 3]) == 1.0 and float(layers.layers["confidence"][0, 0]) == 0.5
    _, occ, _, _ = msgs[p + "map/occupancy"][1]
    grid = np.asarray(occ.data, np.int8).reshape(occ.info.height, occ.info.width)
    assert (occ.info.width, occ.info.height, occ.info.resolution) == (10, 8, 2.0)
    np.testing.assert_array_equal(grid, np.where(want > 18.0, 100, 0))
    assert (occ.info.origin.position.x, occ.info.origin.position.y) == (100.0, -20.0)
    # keypoints: x, y, z float32
    _, pc, _, pub = msgs[p + "slam/keypoints"][0]
    pts = np.frombuffer(bytes(pc.data), "<f4").reshape(-1, 3)
    np.testing.assert_array_equal(pts, kp.points)
    assert [f.name for f in pc.fields] == ["x", "y", "z"] and pub == int(1999.5e9)
    _, path_msg, _, _ = msgs[p + "plan/path"][0]
    got = [(q.pose.position.x, q.pose.position.y, q.pose.position.z) for q in path_msg.poses]
    np.testing.assert_allclose(got, wps)
    _, pose, _, _ = msgs[p + "pose"][0]
    o = pose.pose.orientation
    np.testing.assert_allclose(
        quat_to_matrix(o.x, o.y, o.z, o.w)[:, 0], [0.0, 1.0, 0.0], atol=1e-9
    )  # facing north
    # the camera: the JPEG as sent, the rgb8 frame as a lossless PNG; its pose the optical frame's
    jpg, png = (m[1] for m in msgs[p + "camera/image/compressed"])
    assert jpg.format == "jpeg" and png.format == "png"
    dec = cv2.imdecode(np.frombuffer(bytes(png.data), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(dec, rgb)
    _, info, _, _ = msgs[p + "camera/camera_info"][0]
    assert (info.width, info.height) == (32, 24) and list(info.k)[:3] == [20.0, 0.0, 15.5]
    _, cam, _, _ = msgs[p + "camera/pose"][0]
    o = cam.pose.orientation
    np.testing.assert_allclose(quat_to_matrix(o.x, o.y, o.z, o.w), T[:3, :3], atol=1e-9)


def test_record_config_checks():
    with pytest.raises(ValueError, match="map_every_s"):
        RecordConfig(out="x.mcap", drone="d1", map_every_s=0.0)
    with pytest.raises(ValueError, match="drone"):
        RecordConfig(out="x.mcap", drone="status")
