"""``vgf replay`` into the real services and ``vgf record`` out of them, every one its own process over
real Zenoh (a router on a free 127.0.0.1 port, multicast scouting off).

A simulated flight (``tests/logtools/flights.py``) is written as a ROS 2 bag and replayed into SLAM,
the mapper (the identity stand-in model, ``tests/integration/models.py``: the fused map stays the
prior, an oracle) and the planner, while ``vgf record`` writes the drone's streams to an MCAP file that
is read back. What is checked: every frame mapped, the prior and the goal confirmed, the map the prior,
SLAM's keypoints those of the true camera poses (the frame conventions right), the path to the goal recorded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from common.geotiff import write_geotiff
from common.ros2.msgs import heightmap_layers_from_gridmap, occupancy_values
from proto import decode_image
from services.launcher import Launcher
from services.logtools.bag import Bag
from services.logtools.frames import mount_transform
from services.logtools.replay import FrameMaker, ReplayConfig
from services.slam.config import SlamNodeConfig
from services.slam.core import SlamCore
from tests.conftest import ROOT, child_env
from tests.integration.models import identity_vgf_onnx, loop_stack_config
from tests.logtools.conftest import ALTITUDE
from tests.logtools.flights import T0, write_bag

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """Router + SLAM (d1) + mapper (identity model, keypoint floor off) + planner, each a process."""
    tmp = tmp_path_factory.mktemp("stack")
    model = identity_vgf_onnx(tmp / "identity.onnx")
    launcher = Launcher(loop_stack_config(tmp, model, ALTITUDE))
    try:
        launcher.start()
        yield launcher
    finally:
        launcher.stop()


def vgf(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def run_replay(stack, *args: str, timeout: float = 120.0) -> dict:
    proc = subprocess.run(
        vgf("replay", *args, "--connect", stack.cfg.endpoint, "--json", "--no-progress"),
        cwd=ROOT,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, f"rc={proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def read_mcap(path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2" and reader.get_summary() is not None
        for _, channel, _, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(decoded)
    return out


def slam_points(bag, camera_at) -> list[np.ndarray]:
    """SLAM's keypoints (float (N, 3) per frame, the service's default tracker) of the bag's images, as
    the replay sends them, tracked with the camera pose ``camera_at(t)`` (seconds after T0)."""
    cfg = ReplayConfig(log=str(bag))
    core = SlamCore(SlamNodeConfig().tracker)
    out = []
    with Bag(bag) as b:
        b.load()
        maker = FrameMaker(cfg, b)
        for i, img in enumerate(b.images()):
            made = maker.make(img, i + 1, img.t, 1)
            assert made is not None
            f = made[0]
            i_ = f.intrinsics
            dp = f.drone_pose
            assert dp is not None
            res = core.process(
                decode_image(f.image),
                np.array([i_.fx, i_.fy, i_.cx, i_.cy]),
                camera_at(img.t - T0),
                (float(dp[0]), float(dp[1]), float(dp[3])),
            )
            out.append(res.world[res.valid].astype(np.float64))
    return out


def cloud_distance(got: list[np.ndarray], ref: list[np.ndarray]) -> np.ndarray:
    """For every point of ``got`` (per frame), the distance to the nearest point of ``ref``'s same frame
    (inf where that frame has none)."""
    assert len(got) == len(ref)
    d = []
    for g, r in zip(got, ref):
        if len(g) == 0:
            continue
        if len(r) == 0:
            d.append(np.full(len(g), np.inf))
            continue
        d.append(np.linalg.norm(g[:, None, :] - r[None, :, :], axis=2).min(axis=1))
    return np.concatenate(d) if d else np.zeros(0)


def test_replay_mcap_bag_as_fast_as_possible_and_record(stack, tmp_path, city_episode, flight):
    city, ep = city_episode
    bag = write_bag(tmp_path / "flight", city, flight, storage="mcap", image="compressed", pose="odom")
    prior = tmp_path / "prior.tif"
    write_geotiff(prior, ep.prior, ep.origin, ep.res)
    out = tmp_path / "rec.mcap"
    rec = subprocess.Popen(
        vgf("record", str(out), "d1", "--connect", stack.cfg.endpoint, "--json", "--map-every-s", "0.5"),
        cwd=ROOT,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert rec.stdout is not None and rec.stdout.readline().startswith("recording d1 to ")
        time.sleep(1.0)  # its subscriptions reach the router
        gx, gy = ep.goal
        t0 = time.monotonic()
        res = run_replay(
            stack,
            str(bag),
            "--drone",
            "d1",
            "--prior",
            str(prior),
            "--goal",
            f"{gx}",
            f"{gy}",
            f"{ALTITUDE}",
            "--as-fast-as-possible",
        )
        wall = time.monotonic() - t0
        time.sleep(1.0)  # the last messages reach the recorder
    finally:
        rec.send_signal(2)  # Ctrl-C: the file is finished
        stdout, stderr = rec.communicate(timeout=20)
    assert rec.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    print(f"replay {res}\nwall {wall:.1f} s\nrecord {summary}")
    # every frame went out, was acknowledged by the mapper's tile and mapped; prior and goal confirmed
    assert res["frames"] == 30 and res["images"] == 30 and res["skipped_no_pose"] == 0
    assert res["ack"] == "tile" and res["acked"] == 30 and res["frames_mapped"] == 30
    assert res["frames_with_keypoints"] == 30 and res["mounts"] == {"camera_optical_frame": "tf"}
    assert res["prior_confirmed"] is True and res["goal_confirmed"] is True and res["paths"] >= 1
    svc = {st.service: st.counters for st in stack.status(timeout=3.0)}
    assert svc["mapper"]["processed"] >= 30 and svc["mapper"]["priors"] >= 1
    assert svc["slam"]["keypoints_published"] > 0 and svc["slam"].get("rejected_frames", 0) == 0
    # the recording: the whole map (the prior: identity model), its occupancy, keypoints, poses, a path
    msgs = read_mcap(out)
    p = "/vgf/d1/"
    assert len(msgs[p + "slam/keypoints"]) == 30 and len(msgs[p + "pose"]) == 30
    assert p + "camera/image/compressed" not in msgs  # frames only with --frames
    assert summary["messages"][p + "slam/keypoints"] == 30 and summary["undecodable"] == 0
    last = heightmap_layers_from_gridmap(msgs[p + "map/grid_map"][-1])
    assert (last.x0, last.y0, last.res) == (ep.origin[0], ep.origin[1], ep.res)
    np.testing.assert_allclose(last.layers["elevation"], ep.prior, atol=1e-4)
    occ = msgs[p + "map/occupancy"][-1]
    grid = np.asarray(occ.data, np.int8).reshape(occ.info.height, occ.info.width)
    np.testing.assert_array_equal(grid, occupancy_values(ep.prior, 20.0, 2.0))
    path = msgs[p + "plan/path"][-1]
    end = path.poses[-1].pose.position
    assert len(path.poses) >= 2 and abs(end.x - gx) <= ep.res and abs(end.y - gy) <= ep.res
    # SLAM triangulated with the replayed poses: its points are those of SLAM fed the true camera poses,
    # not those of the camera mount the replay assumes without /tf_static (30 degrees, not 35)
    got = [np.frombuffer(bytes(m.data), "<f4").reshape(-1, 3) for m in msgs[p + "slam/keypoints"]]
    true_pts = slam_points(bag, lambda t: flight.camera(t))
    wrong = mount_transform(math.radians(30.0), flight.camera_xyz)
    wrong_pts = slam_points(bag, lambda t: flight.body(t) @ wrong)
    d_true, d_wrong = cloud_distance(got, true_pts), cloud_distance(got, wrong_pts)
    n = sum(len(g) for g in got)
    print(
        f"{n} keypoints; to those of the true poses: median {np.median(d_true):.4f} m, "
        f"{np.mean(d_true < 0.05):.1%} within 5 cm; a mount 5 degrees off: median {np.median(d_wrong):.2f} m"
    )
    assert n > 100 and float(np.median(d_true)) < 0.01 and float(np.mean(d_true < 0.05)) > 0.95
    assert float(np.median(d_wrong)) > 0.5


def test_replay_sqlite3_bag_at_twice_the_rate_and_record_frames(stack, tmp_path, city_episode, flight):
    city, _ = city_episode
    big = dataclasses.replace(flight, size=(320, 240))
    bag = write_bag(tmp_path / "flight", city, big, storage="sqlite3", image="raw", pose="pose")
    out = tmp_path / "frames.mcap"
    rec = subprocess.Popen(
        vgf(
            "record",
            str(out),
            "d1",
            "--connect",
            stack.cfg.endpoint,
            "--frames",
            "--duration-s",
            "12",
            "--json",
        ),
        cwd=ROOT,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert rec.stdout is not None and rec.stdout.readline().startswith("recording d1 to ")
        time.sleep(1.0)
        res = run_replay(stack, str(bag), "--rate", "2.0", "--linger-s", "1.0")
        stdout, stderr = rec.communicate(timeout=30)  # stops by itself after --duration-s
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, stderr[-3000:]
    print(f"replay {res}")
    # the recorded rate, twice as fast: 29 intervals of 0.1 s in no less than 1.45 s
    assert res["frames"] == 30 and res["ack"] == "none" and res["acked"] is None and res["replay_s"] >= 1.4
    assert res["frames_with_keypoints"] >= 1
    msgs = read_mcap(out)
    p = "/vgf/d1/"
    images, infos, cams = (
        msgs[p + "camera/image/compressed"],
        msgs[p + "camera/camera_info"],
        msgs[p + "camera/pose"],
    )
    assert len(images) == len(infos) == len(cams) >= 28  # frames may drop under congestion (by design)
    # what went out: 224 x 224 JPEGs (resized from 320 x 240) with the intrinsics scaled to match
    fx, fy, cx, cy = big.intrinsics()
    k = list(infos[0].k)
    assert (infos[0].width, infos[0].height) == (224, 224) and images[0].format == "jpeg"
    assert k[0] == pytest.approx(fx * 224 / 320) and k[4] == pytest.approx(fy * 224 / 240)
    assert k[2] == pytest.approx((cx + 0.5) * 224 / 320 - 0.5) and k[5] == pytest.approx(
        (cy + 0.5) * 224 / 240 - 0.5
    )
    # the camera poses recorded are the true ones (REP 103 optical frame = the project's camera)
    first = cams[0].pose
    want = big.camera(big.image_times()[0])
    assert (first.position.x, first.position.y, first.position.z) == pytest.approx(
        tuple(want[:3, 3]), abs=1e-6
    )


def test_record_started_late_asks_the_mapper_for_the_whole_map(stack, tmp_path, city_episode, flight):
    city, ep = city_episode
    bag = write_bag(tmp_path / "flight", city, dataclasses.replace(flight, duration_s=0.5))
    prior = tmp_path / "prior.npz"
    np.savez(prior, heights=ep.prior, origin=np.array(ep.origin), res=ep.res)
    res = run_replay(stack, str(bag), "--prior", str(prior), "--as-fast-as-possible")
    assert res["frames"] == 5 and res["prior_confirmed"] is True and res["frames_mapped"] == 5
    # nothing flows now: the map the recorder writes can only come from its map/height query
    out = tmp_path / "late.mcap"
    rec = subprocess.Popen(
        vgf("record", str(out), "d1", "--connect", stack.cfg.endpoint, "--json"),
        cwd=ROOT,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert rec.stdout is not None and rec.stdout.readline().startswith("recording d1 to ")
        time.sleep(3.0)
    finally:
        rec.terminate()  # SIGTERM: the file is finished too
        stdout, stderr = rec.communicate(timeout=20)
    assert rec.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    msgs = read_mcap(out)
    grids = msgs["/vgf/d1/map/grid_map"]
    assert len(grids) == 1 and summary["map_version"] >= res["map_version"] >= 1
    layers = heightmap_layers_from_gridmap(grids[0])
    np.testing.assert_allclose(layers.layers["elevation"], ep.prior, atol=1e-4)
    assert (layers.x0, layers.y0, layers.res) == (ep.origin[0], ep.origin[1], ep.res)
