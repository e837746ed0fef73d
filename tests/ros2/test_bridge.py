"""``vgf ros2`` as a real process over real Zenoh (a Python router on a free 127.0.0.1 port, multicast
scouting off). The test plays the ROS 2 side the way an rmw_zenoh node does: it encodes with
mcap_ros2 (a second CDR implementation), puts on rmw_zenoh data keys with rmw_zenoh attachments,
reads the bridge's liveliness tokens and decodes what the bridge publishes."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
import zenoh
import zenoh.ext

from common.ros2 import rmw
from common.ros2 import types as T
from proto import Frame, Goal, HeightMap, HeightMapTile, Keypoints, Path, Pose, Status, decode, encode, keys
from services.runtime.delivery import declare_publisher
from sim import render
from tests.conftest import wait_until
from tests.ros2 import schemas as S

pytestmark = [pytest.mark.integration, pytest.mark.slow]

D = "d1"
INSTANCE = "b1"
PITCH_DEG = 30.0
ALTITUDE = 25.0
TYPES = {
    "/camera/image_raw": "sensor_msgs/msg/Image",
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/goal_pose": "geometry_msgs/msg/PoseStamped",
    "/vgf/grid_map": "grid_map_msgs/msg/GridMap",
    "/vgf/occupancy": "nav_msgs/msg/OccupancyGrid",
    "/vgf/path": "nav_msgs/msg/Path",
    "/vgf/keypoints": "sensor_msgs/msg/PointCloud2",
}


@pytest.fixture
def bridge(zenoh_router, spawn):
    proc = spawn(
        [
            "-m", "services.cli", "ros2", "--runtime.connect", zenoh_router, "--runtime.drone-id", D,
            "--runtime.instance", INSTANCE, "--runtime.log-level", "WARNING", "--map-period-s", "0.2",
            "--map-query-s", "0", "--camera.pose-frame", "base", "--camera.pitch-deg", str(PITCH_DEG),
            "--flight-altitude", str(ALTITUDE),
        ],
        ready="ready",
        timeout=60.0,
    )  # fmt: skip
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{zenoh_router}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    session = zenoh.open(conf)
    try:
        yield proc, session
    finally:
        session.close()


class RosPeer:
    """The ROS 2 side: publishers with rmw_zenoh attachments, and sample collectors."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.pubs: dict[str, tuple[zenoh.Publisher, bytes]] = {}
        self.seq = 0
        self.got: dict[str, list[tuple[bytes, bytes | None]]] = {}
        self.subs: list = []

    def put(self, topic: str, payload: bytes) -> None:
        if topic not in self.pubs:
            pub = self.session.declare_publisher(rmw.topic_key(0, topic, TYPES[topic]))
            self.pubs[topic] = (pub, rmw.entity_gid(f"test{topic}"))
        pub, gid = self.pubs[topic]
        self.seq += 1
        pub.put(payload, attachment=rmw.attachment(self.seq, time.time_ns(), gid))

    def listen(self, topic: str) -> None:
        box = self.got.setdefault(topic, [])

        def on(sample: zenoh.Sample) -> None:
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            box.append((sample.payload.to_bytes(), att))

        self.subs.append(self.session.declare_subscriber(rmw.topic_key(0, topic, TYPES[topic]), on))


def body(x, y, z, yaw):
    Tb = np.eye(4)
    Tb[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    Tb[:3, 3] = (x, y, z)
    return Tb


def pose_cdr(Tb, t, frame="map"):
    return S.encode(TYPES["/pose"], {"header": S.header_dict(t, frame), "pose": S.pose_dict(Tb)})


def info_cdr(t):
    return S.encode(TYPES["/camera/camera_info"], {
        "header": S.header_dict(t, "camera_optical_frame"), "height": 24, "width": 32,
        "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": [40.0, 0, 15.5, 0, 41.0, 11.5, 0, 0, 1],
        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "width": 0, "height": 0, "do_rectify": False},
    })  # fmt: skip


def image_cdr(t, rgb):
    return S.encode(TYPES["/camera/image_raw"], {
        "header": S.header_dict(t, "camera_optical_frame"), "height": 24, "width": 32, "encoding": "rgb8",
        "is_bigendian": 0, "step": 96, "data": rgb.tobytes(),
    })  # fmt: skip


def collect(session, key, msg_type):
    box: list = []
    sub = session.declare_subscriber(key, lambda s: box.append(decode(s.payload.to_bytes(), msg_type)))
    return box, sub


def status(session) -> Status:
    replies = [r.ok for r in session.get(keys.status_key("ros2", INSTANCE), timeout=3.0) if r.ok is not None]
    assert replies, "the bridge does not answer its status"
    return decode(replies[0].payload.to_bytes(), Status)


def test_ros_graph_sees_the_bridge(bridge):
    _, session = bridge
    tokens: list[str] = []
    sub = session.liveliness().declare_subscriber(
        "@ros2_lv/0/**", lambda s: tokens.append(str(s.key_expr)), history=True
    )
    assert wait_until(lambda: len(tokens) >= 1 + 4 + 5, timeout=20.0), tokens  # node, 4 MP, 5 MS
    time.sleep(0.5)  # nothing more comes
    sub.undeclare()
    parsed = [rmw.parse_token(t) for t in tokens]
    nodes = [p for p in parsed if p.kind == "NN"]
    assert len(nodes) == 1
    node = nodes[0]
    assert (node.node_name, node.namespace, node.node_id, node.entity_id) == ("vgf_bridge", "/", "0", "0")
    zid = node.zid
    assert len(zid) <= 32 and all(c in "0123456789abcdef" for c in zid)
    ents = {(p.kind, p.topic): p for p in parsed if p.kind != "NN"}
    assert set(ents) == {
        ("MP", "/vgf/grid_map"), ("MP", "/vgf/occupancy"), ("MP", "/vgf/path"), ("MP", "/vgf/keypoints"),
        ("MS", "/camera/image_raw"), ("MS", "/camera/image_raw/compressed"), ("MS", "/camera/camera_info"),
        ("MS", "/pose"), ("MS", "/goal_pose"),
    }  # fmt: skip
    assert len(tokens) == 10
    for (_, topic), p in ents.items():
        assert p.zid == zid and p.node_name == "vgf_bridge" and p.node_id == "0"
        if topic in TYPES:
            assert p.typename == TYPES[topic] and p.type_hash == T.type_hash(TYPES[topic])
    assert len({p.entity_id for p in ents.values()}) == len(ents)  # one id per entity
    assert ents[("MP", "/vgf/grid_map")].qos == rmw.Qos(durability="transient_local", depth=1)
    assert ents[("MP", "/vgf/path")].qos == rmw.Qos()


def test_ros_camera_pose_and_goal_become_project_messages(bridge):
    proc, session = bridge
    ros = RosPeer(session)
    frames, s1 = collect(session, keys.frame_key(D), Frame)
    poses, s2 = collect(session, keys.pose_key(D), Pose)
    goals, s3 = collect(session, keys.goal_key(D), Goal)
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :, 0] = np.arange(32, dtype=np.uint8)[None, :] * 8
    rgb[:, :, 2] = 200
    t = 1000.0
    deadline = time.monotonic() + 30.0
    while not frames and time.monotonic() < deadline:  # samples put before the routes exist are lost
        t += 0.25
        ros.put("/camera/camera_info", info_cdr(t))
        ros.put("/pose", pose_cdr(body(10.0, 20.0, ALTITUDE, 0.5), t - 0.02))
        ros.put("/camera/image_raw", image_cdr(t, rgb))
        time.sleep(0.2)
    assert frames, proc.log_text()[-2000:]
    f = frames[0]
    np.testing.assert_allclose(
        f.world_T_camera, render.camera_pose(10.0, 20.0, ALTITUDE, 0.5, math.radians(PITCH_DEG)), atol=1e-9
    )
    np.testing.assert_allclose(f.drone_pose, [10.0, 20.0, ALTITUDE, 0.5], atol=1e-9)
    assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == (40.0, 41.0, 15.5, 11.5)
    assert f.image.encoding == "rgb8" and (f.image.width, f.image.height) == (32, 24)
    np.testing.assert_array_equal(np.frombuffer(f.image.data, np.uint8).reshape(24, 32, 3), rgb)
    assert f.stamp == pytest.approx(round(f.stamp * 4) / 4) and f.stamp > 1000.0
    assert wait_until(lambda: bool(poses))
    p = poses[0]
    assert (p.x, p.y, p.z) == (10.0, 20.0, ALTITUDE) and p.yaw == pytest.approx(0.5)

    deadline = time.monotonic() + 20.0
    while not goals and time.monotonic() < deadline:
        ros.put("/goal_pose", pose_cdr(body(120.0, -35.0, 0.0, 1.0), 2000.0))
        time.sleep(0.3)
    assert goals
    g = goals[0]
    assert (g.x, g.y, g.z, g.stamp) == (120.0, -35.0, ALTITUDE, 2000.0)

    # bad input: garbage CDR, a pose in another frame; refused, counted, and the bridge goes on
    before = status(session).counters
    ros.put("/camera/image_raw", b"\x00\x01\x00\x00garbage")
    ros.put("/pose", pose_cdr(body(0.0, 0.0, 1.0, 0.0), t + 1.0, frame="odom"))
    assert wait_until(lambda: status(session).counters.get("wrong_frame", 0) >= 1, timeout=10.0)
    after = status(session).counters
    assert after["decode_errors"] >= before.get("decode_errors", 0) + 1
    assert after["rejected"] >= before.get("rejected", 0) + 1
    n = len(frames)
    ros.put("/pose", pose_cdr(body(11.0, 20.0, ALTITUDE, 0.5), t + 2.0))
    ros.put("/camera/image_raw", image_cdr(t + 2.0, rgb))
    assert wait_until(lambda: len(frames) > n, timeout=10.0)
    assert frames[-1].world_T_camera[0, 3] == pytest.approx(11.0)

    # a JPEG on the compressed topic travels as it is
    ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]))
    n = len(frames)
    ros.put("/pose", pose_cdr(body(12.0, 20.0, ALTITUDE, 0.5), t + 3.0))
    ros.put("/camera/image_raw/compressed", S.encode(TYPES["/camera/image_raw/compressed"], {
        "header": S.header_dict(t + 3.0, "camera_optical_frame"), "format": "jpeg", "data": jpg.tobytes(),
    }))  # fmt: skip
    assert wait_until(lambda: len(frames) > n, timeout=10.0)
    assert (frames[-1].image.encoding, frames[-1].image.data) == ("jpeg", jpg.tobytes())
    assert frames[-1].world_T_camera[0, 3] == pytest.approx(12.0)
    assert proc.popen.poll() is None
    for s in (s1, s2, s3):
        s.undeclare()


def test_project_map_path_and_keypoints_reach_ros(bridge):
    proc, session = bridge
    ros = RosPeer(session)
    for topic in ("/vgf/grid_map", "/vgf/occupancy", "/vgf/path", "/vgf/keypoints"):
        ros.listen(topic)
    heights = np.full((6, 8), 5.0, np.float32)
    heights[2:4, 5:7] = 40.0  # a 2 x 2 block of 40 m buildings
    heights[0, 0] = np.nan
    conf = np.where(np.isnan(heights), 0.0, 0.8).astype(np.float32)
    tile = HeightMapTile(
        drone_id=D, version=4, epoch=1, x0=-20.0, y0=30.0, res=2.0, grid_rows=6, grid_cols=8, row0=0, col0=0,
        heights=heights, confidence=conf, stamp=1500.0,
    )  # fmt: skip
    wps = [[-19.0, 31.0, ALTITUDE], [-9.0, 31.0, ALTITUDE], [-9.0, 41.0, ALTITUDE]]
    path = Path(drone_id=D, goal_id=1, plan_seq=2, status="ok", cost=20.0, stamp=1501.0, waypoints=wps)
    kp = Keypoints(drone_id=D, frame_seq=3, points=[[1.0, 2.0, 3.0], [-4.0, 5.5, 6.0]], track_ids=[1, 2],
                   obs_counts=[2, 3], sigma=[0.1, 0.2], stamp=1502.0)  # fmt: skip
    pubs = {
        k: declare_publisher(session, k)
        for k in (keys.update_key(D), keys.path_key(D), keys.keypoints_key(D))
    }
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not all(ros.got[t] for t in ros.got):
        pubs[keys.update_key(D)].put(encode(tile))
        pubs[keys.path_key(D)].put(encode(path))
        pubs[keys.keypoints_key(D)].put(encode(kp))
        time.sleep(0.3)
    assert all(ros.got[t] for t in ros.got), (
        {t: len(v) for t, v in ros.got.items()},
        proc.log_text()[-2000:],
    )

    gm = S.decode(TYPES["/vgf/grid_map"], ros.got["/vgf/grid_map"][0][0])
    assert gm.header.frame_id == "map" and gm.layers == ["elevation", "confidence"]
    assert (gm.info.resolution, gm.info.length_x, gm.info.length_y) == (2.0, 16.0, 12.0)
    assert (gm.info.pose.position.x, gm.info.pose.position.y) == (-12.0, 36.0)
    elev = np.asarray(gm.data[0].data)
    assert int((elev == 40.0).sum()) == 4 and int(np.isnan(elev).sum()) == 1
    # each 40 m value sits (grid_map index -> position) over a building cell of the tile
    for k in np.flatnonzero(elev == 40.0):
        i, j = k % 8, k // 8
        x = gm.info.pose.position.x + 8.0 - (i + 0.5) * 2.0
        y = gm.info.pose.position.y + 6.0 - (j + 0.5) * 2.0
        assert heights[math.floor((y - 30.0) / 2.0), math.floor((x + 20.0) / 2.0)] == 40.0

    og = S.decode(TYPES["/vgf/occupancy"], ros.got["/vgf/occupancy"][0][0])
    data = np.asarray(og.data).reshape(6, 8)
    assert (og.info.width, og.info.height, og.info.origin.position.x, og.info.origin.position.y) == (
        8,
        6,
        -20.0,
        30.0,
    )
    assert int((data == 100).sum()) == 4 and data[2:4, 5:7].min() == 100
    assert int((data == -1).sum()) == 1 and data[0, 0] == -1 and int((data == 0).sum()) == 43

    rp = S.decode(TYPES["/vgf/path"], ros.got["/vgf/path"][0][0])
    assert [(q.pose.position.x, q.pose.position.y, q.pose.position.z) for q in rp.poses] == [
        (-19.0, 31.0, ALTITUDE), (-9.0, 31.0, ALTITUDE), (-9.0, 41.0, ALTITUDE)
    ]  # fmt: skip
    assert (rp.header.stamp.sec, rp.header.frame_id) == (1501, "map")

    pc = S.decode(TYPES["/vgf/keypoints"], ros.got["/vgf/keypoints"][0][0])
    assert [f.name for f in pc.fields] == ["x", "y", "z"] and pc.point_step == 12 and pc.width == 2
    np.testing.assert_array_equal(np.frombuffer(bytes(pc.data), "<f4").reshape(2, 3), kp.points)

    # every sample carries the rmw_zenoh attachment: sequence from 1 per publisher, a gid per publisher
    gids = {}
    for topic, samples in ros.got.items():
        atts = [rmw.parse_attachment(a) for _, a in samples if a is not None]
        assert len(atts) == len(samples)
        seqs = [a.sequence_number for a in atts]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] >= 1
        assert abs(atts[0].source_timestamp_ns / 1e9 - time.time()) < 60
        gids[topic] = {a.gid for a in atts}
    assert all(len(g) == 1 for g in gids.values()) and len(set().union(*gids.values())) == 4

    # transient local: a subscriber that joins late still gets the last map (advanced publisher cache),
    # declared with the options rmw_zenoh gives a RELIABLE + TRANSIENT_LOCAL subscription
    late: list[bytes] = []
    adv = zenoh.ext.declare_advanced_subscriber(
        session, rmw.topic_key(0, "/vgf/grid_map", TYPES["/vgf/grid_map"]),
        lambda s: late.append(s.payload.to_bytes()),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        subscriber_detection=True,
    )  # fmt: skip
    assert wait_until(lambda: bool(late), timeout=10.0)
    assert S.decode(TYPES["/vgf/grid_map"], late[0]).info.length_x == 16.0
    adv.undeclare()


def test_a_bridge_without_a_map_asks_the_mapper_for_it(zenoh_router, spawn):
    """Started after the mapper, the bridge gets the whole map from ``map/height`` and publishes it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{zenoh_router}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    heights = np.arange(12, dtype=np.float32).reshape(3, 4) * 10.0
    hm = HeightMap(drone_id=D, version=9, epoch=2, x0=0.0, y0=0.0, res=5.0, heights=heights,
                   confidence=np.ones((3, 4), np.float32), stamp=50.0)  # fmt: skip
    asked: list[str] = []

    def on_query(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(keys.height_key(D), encode(hm))

    queryable = session.declare_queryable(keys.height_key(D), on_query)
    ros = RosPeer(session)
    ros.listen("/vgf/occupancy")
    try:
        spawn(
            ["-m", "services.cli", "ros2", "--runtime.connect", zenoh_router, "--runtime.drone-id", D,
             "--runtime.instance", "b2", "--runtime.log-level", "WARNING", "--map-query-s", "0.5",
             "--flight-altitude", "60", "--occupancy-margin", "5", "--no-latched-maps"],
            ready="ready", timeout=60.0,
        )  # fmt: skip
        assert wait_until(lambda: bool(ros.got["/vgf/occupancy"]), timeout=20.0)
        og = S.decode(TYPES["/vgf/occupancy"], ros.got["/vgf/occupancy"][0][0])
        data = np.asarray(og.data).reshape(3, 4)
        assert (og.info.resolution, og.info.width, og.info.height) == (5.0, 4, 3)
        assert data.tolist() == [[0, 0, 0, 0], [0, 0, 100, 100], [100, 100, 100, 100]]  # above 55 m
        assert asked and all(k == keys.height_key(D) for k in asked)
        n = len(asked)
        time.sleep(1.5)
        assert len(asked) == n  # once it holds a map it stops asking
    finally:
        queryable.undeclare()
        session.close()
