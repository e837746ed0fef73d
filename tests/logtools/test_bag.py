"""Reading ROS 2 bags for ``vgf replay``: topics found by type, poses interpolated at the image stamps,
the camera mount (tf, pitch, pose), NED worlds, images resized with their intrinsics, priors loaded.

Each bag is a simulated flight (``tests/logtools/flights.py``) written with rosbags' writer; an image's
true camera pose is known, so every Frame's ``world_T_camera`` is checked against it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.geotiff import write_geotiff
from proto import decode, decode_image, encode
from proto.messages import Frame
from services.logtools import main_replay
from services.logtools.bag import Bag, BagError, select_topics
from services.logtools.replay import CameraConfig, FrameMaker, ReplayConfig, WorldConfig, load_prior
from sim import render
from tests.logtools.flights import T0, write_bag


def frames_of(path, **cfg_kw):
    """Every (Frame, Pose, true world_T_camera time) the replay would send, and the maker."""
    cfg = ReplayConfig(log=str(path), **cfg_kw)
    out = []
    with Bag(path, cfg.image_topic, cfg.info_topic, cfg.pose_topic) as bag:
        bag.load(cfg.camera.body_frame, cfg.tf_world_frame)
        maker = FrameMaker(cfg, bag)
        for i, img in enumerate(bag.images()):
            made = maker.make(img, i + 1, img.t, 7)
            assert made is not None
            out.append((*made, img.t - T0))
    return out, maker


def pose_error(frames, flight) -> float:
    return max(float(np.abs(f.world_T_camera - flight.camera(t)).max()) for f, _, t in frames)


def test_mcap_compressed_posestamped_tf(tmp_path, city_episode, flight):
    city, _ = city_episode
    bag = write_bag(tmp_path / "flight", city, flight, storage="mcap", image="compressed", pose="pose")
    frames, maker = frames_of(bag)
    assert len(frames) == 30 and [f.seq for f, _, _ in frames] == list(range(1, 31))
    assert maker.mounts["camera_optical_frame"][0] == "tf"  # base_link -> camera_link -> optical
    assert pose_error(frames, flight) < 1e-5  # interpolated 3 ms after a logged pose
    f, p, t = frames[10]
    truth = flight.body(t)
    yaw = flight.heading + flight.yaw_rate * t
    assert (p.x, p.y, p.z) == pytest.approx(tuple(truth[:3, 3]), abs=1e-6)
    assert p.yaw == pytest.approx(yaw, abs=1e-6) and f.drone_pose[3] == pytest.approx(yaw, abs=1e-6)
    fx, fy, cx, cy = flight.intrinsics()
    i = f.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy) == pytest.approx((fx, fy, cx, cy))
    # a 224 x 224 JPEG goes out as recorded, byte for byte, and shows the scene at the true pose
    assert f.image.encoding == "jpeg" and (f.image.width, f.image.height) == (224, 224)
    want, _ = render.render(city, flight.camera(t), np.array([fx, fy, cx, cy], np.float32), 224, 224)
    got = decode_image(f.image)
    assert float(np.abs(got.astype(float) - want.astype(float)).mean()) < 3.0
    # what goes on the wire decodes to the same frame
    again = decode(encode(f), Frame)
    np.testing.assert_array_equal(again.world_T_camera, f.world_T_camera)
    assert again.session == 7 and again.stamp == pytest.approx(T0 + t)


def test_sqlite3_raw_bgr_odometry_resized(tmp_path, city_episode, flight):
    city, _ = city_episode
    big = dataclasses.replace(flight, size=(320, 240), duration_s=1.0)
    bag = write_bag(tmp_path / "flight", city, big, storage="sqlite3", image="raw", pose="odom")
    frames, maker = frames_of(bag)
    assert len(frames) == 10 and maker.mounts["camera_optical_frame"][0] == "tf"
    assert pose_error(frames, big) < 1e-5
    f, _, t = frames[3]
    assert (f.image.width, f.image.height) == (224, 224)
    fx, fy, cx, cy = big.intrinsics()
    i = f.intrinsics
    sx, sy = 224 / 320, 224 / 240
    assert (i.fx, i.fy) == pytest.approx((fx * sx, fy * sy))
    assert (i.cx, i.cy) == pytest.approx(((cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5))
    # the resized image is the scene seen with the scaled intrinsics (colours in RGB order, not BGR)
    want, _ = render.render(city, big.camera(t), np.array([i.fx, i.fy, i.cx, i.cy], np.float32), 224, 224)
    got = decode_image(f.image).astype(float)
    err = float(np.abs(got - want).mean())
    swapped = float(np.abs(got[:, :, ::-1] - want).mean())
    assert err < 8.0 and err < swapped


def test_mount_pitch_pose_and_ned_world(tmp_path, city_episode, flight):
    city, _ = city_episode
    short = dataclasses.replace(flight, duration_s=0.5)
    plain = write_bag(tmp_path / "plain", city, short, tf=False)
    # without /tf_static: the pitched mount of the options; the replay's default (30 deg) is not the
    # flight's camera (35 deg) and gets the pose wrong by metres of view, the right one does not
    frames, maker = frames_of(plain)
    assert maker.mounts["camera_optical_frame"][0] == "pitch" and pose_error(frames, short) > 0.05
    cam = CameraConfig(pitch_deg=math.degrees(short.pitch), xyz=list(short.camera_xyz))
    frames, _ = frames_of(plain, camera=cam)
    assert pose_error(frames, short) < 1e-5
    # the poses of the optical frame itself
    cam_bag = write_bag(tmp_path / "cam", city, short, tf=False, pose="camera")
    frames, maker = frames_of(cam_bag, camera=CameraConfig(mount="pose"))
    assert maker.mounts["camera_optical_frame"][0] == "pose" and pose_error(frames, short) < 1e-5
    # NED world, FRD body, zero at a take-off point 12 m above the ground, brought back by the offset
    ned = dataclasses.replace(short, ground_z=-12.0)
    ned_bag = write_bag(tmp_path / "ned", city, ned, world="ned", storage="sqlite3")
    frames, _ = frames_of(ned_bag, world=WorldConfig(convention="ned", offset=[0.0, 0.0, 12.0]))
    assert pose_error(frames, ned) < 1e-5
    assert frames[0][1].z == pytest.approx(ned.altitude, abs=1e-6)
    with pytest.raises(BagError, match="does not connect"):
        frames_of(plain, camera=CameraConfig(mount="tf"))


def test_poses_from_tf_through_map_odom_base_link(tmp_path, city_episode, flight):
    city, _ = city_episode
    short = dataclasses.replace(flight, duration_s=1.2)
    bag = write_bag(tmp_path / "tf", city, short, pose="tf", storage="sqlite3")
    frames, maker = frames_of(bag)  # no pose topic: /tf, the body in the root of its tree (map)
    assert maker.poses.frame_id == "map" and maker.poses.child_frame_id == "base_link"
    assert maker.mounts["camera_optical_frame"][0] == "tf" and pose_error(frames, short) < 1e-5
    # in the odometry frame instead: the map -> odom offset is not applied
    frames, maker = frames_of(bag, tf_world_frame="odom")
    assert maker.poses.frame_id == "odom" and pose_error(frames, short) > 1.0
    with pytest.raises(BagError, match="does not connect 'base_link' to 'world'"):
        frames_of(bag, tf_world_frame="world")
    with pytest.raises(BagError, match="no moving transform above 'camera_link'"):
        frames_of(bag, camera=CameraConfig(body_frame="camera_link"), tf_world_frame="base_link")


def test_topics_found_by_type_or_named(tmp_path, city_episode, flight):
    city, _ = city_episode
    short = dataclasses.replace(flight, duration_s=0.3)
    bag = write_bag(tmp_path / "two", city, short, image="raw", extra_image_topic=True)
    with pytest.raises(BagError, match="several image topics.*--image-topic"):
        Bag(bag)
    with Bag(bag, image="/cam/image_raw") as b:
        assert (b.topics.image, b.topics.info, b.topics.pose) == (
            "/cam/image_raw",
            "/cam/camera_info",
            "/drone/pose",
        )
        assert b.n_images == 3
    with pytest.raises(BagError, match="no topic '/nope'"):
        Bag(bag, image="/nope")
    with pytest.raises(BagError, match="type sensor_msgs/msg/CameraInfo"):
        Bag(bag, image="/cam/camera_info")
    # the CameraInfo beside a compressed camera, a compressed camera preferred to its raw twin
    avail = {
        "/a/image_raw": "sensor_msgs/msg/Image",
        "/a/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/a/camera_info": "sensor_msgs/msg/CameraInfo",
        "/b/camera_info": "sensor_msgs/msg/CameraInfo",
        "/odom": "nav_msgs/msg/Odometry",
        "/pose": "geometry_msgs/msg/PoseStamped",
    }
    t = select_topics(avail)
    assert (t.image, t.info, t.pose, t.pose_type) == (
        "/a/image_raw/compressed",
        "/a/camera_info",
        "/pose",
        "geometry_msgs/msg/PoseStamped",
    )
    only_tf = select_topics({"/a/image": "sensor_msgs/msg/Image", "/tf": "tf2_msgs/msg/TFMessage"})
    assert (only_tf.pose, only_tf.info) == ("/tf", "")
    with pytest.raises(BagError, match="no sensor_msgs/Image"):
        select_topics({"/odom": "nav_msgs/msg/Odometry"})
    with pytest.raises(BagError, match=r"several image topics \(/a/image_raw/compressed, /c/image\)"):
        select_topics({**avail, "/c/image": "sensor_msgs/msg/Image"})  # two cameras, not twins
    with pytest.raises(BagError, match="several pose topics"):
        select_topics({**avail, "/pose2": "geometry_msgs/msg/PoseStamped"})


def test_intrinsics_option_without_camera_info(tmp_path, city_episode, flight):
    city, _ = city_episode
    short = dataclasses.replace(flight, duration_s=0.2)
    bag = write_bag(tmp_path / "b", city, short)
    cfg = ReplayConfig(log=str(bag), info_topic="")
    with Bag(bag) as b:
        b.load()
        b.camera = None  # as if the bag had none
        with pytest.raises(BagError, match="--camera.intrinsics"):
            FrameMaker(cfg, b)
        cfg2 = ReplayConfig(log=str(bag), camera=CameraConfig(intrinsics=[100.0, 100.0, 111.5, 111.5]))
        f, _ = FrameMaker(cfg2, b).make(next(b.images()), 1, 1.0, 1)  # type: ignore[misc]
        assert f.intrinsics.fx == 100.0


def test_load_prior_npz_and_geotiff(tmp_path, city_episode):
    _, ep = city_episode
    np.savez(tmp_path / "p.npz", heights=ep.prior, origin=np.array(ep.origin), res=ep.res)
    write_geotiff(tmp_path / "p.tif", ep.prior, ep.origin, ep.res, crs="EPSG:32633")
    write_geotiff(tmp_path / "deg.tif", ep.prior, ep.origin, ep.res, crs="EPSG:4326")
    a = load_prior(tmp_path / "p.npz", "d1")
    b = load_prior(tmp_path / "p.tif", "d1")
    for m in (a, b):
        np.testing.assert_array_equal(m.heights, ep.prior)
        assert (m.x0, m.y0, m.res) == (ep.origin[0], ep.origin[1], ep.res)
    assert a.prior_id == b.prior_id  # the same heights, the same id
    assert a.crs is None and b.crs == "EPSG:32633"
    with pytest.raises(ValueError, match="degree|geographic"):
        load_prior(tmp_path / "deg.tif", "d1")
    assert load_prior(tmp_path / "p.npz", "d1", prior_id=5).prior_id == 5
    with pytest.raises(FileNotFoundError):
        load_prior(tmp_path / "none.tif", "d1")


def test_vgf_replay_refuses_a_bag_it_cannot_use(tmp_path, city_episode, flight, capsys):
    assert main_replay([str(tmp_path / "none.mcap")]) == 2
    assert "no bag at" in capsys.readouterr().err
    city, _ = city_episode
    bag = write_bag(
        tmp_path / "two", city, dataclasses.replace(flight, duration_s=0.2), extra_image_topic=True
    )
    assert main_replay([str(bag), "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "several image topics" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # a bad option: argparse's status 2
        main_replay([str(bag), "--rate", "0"])
    assert e.value.code == 2 and "rate must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize("image", ["compressed", "raw"])
def test_an_image_that_cannot_be_read_is_skipped_and_counted(tmp_path, city_episode, flight, image):
    city, _ = city_episode
    short = dataclasses.replace(flight, duration_s=0.6)
    bag = write_bag(tmp_path / "b", city, short, image=image, corrupt=(2,))
    with Bag(bag) as b:
        b.load()
        stamps = [round(img.t - T0, 3) for img in b.images()]
        assert b.bad_images == 1 and len(stamps) == 5
        assert round(short.image_times()[2], 3) not in stamps


def test_images_of_a_part_of_the_bag(tmp_path, city_episode, flight):
    city, _ = city_episode
    bag = write_bag(tmp_path / "b", city, flight)
    with Bag(bag) as b:
        assert b.n_images == 30 and b.duration_s == pytest.approx(3.52, abs=0.01)  # /tf_static 0.5 s early
        ts = [img.t - T0 for img in b.images(start_s=1.5, end_s=2.5)]  # from the bag's start (T0 - 0.5)
    assert ts == pytest.approx([1.003 + 0.1 * k for k in range(10)], abs=1e-6)
