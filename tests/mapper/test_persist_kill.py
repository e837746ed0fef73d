"""A real mapper process serving two drones over Zenoh: correct tiles, and its maps survive SIGKILL.

The mapper runs the real lite VGF-Net (random weights, exported to ONNX here). The test is the other
side: it puts priors, frames and keypoints for ``d1`` and ``d2``, checks every tile against the same
fusion run in-process, SIGKILLs the mapper, restarts it on the same state folder and checks that the
maps come back as they were.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.window import WindowSpec
from proto import HeightMap, HeightMapTile, decode, encode, keys
from services.mapper.backends import OrtBackend
from services.mapper.fusion import Fuser, FusionParams
from services.mapper.gridmap import GridMap
from services.mapper.node import moment_of
from services.mapper.persist import load_map
from tests.mapper.test_node import frame, kps, prior_msg

pytestmark = [pytest.mark.integration, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
WAIT_S = 30.0  # generous: the machine is shared; nothing here asserts a duration


@pytest.fixture(scope="module")
def lite_onnx(tmp_path_factory) -> Path:
    torch = pytest.importorskip("torch")
    model_mod = pytest.importorskip("services.mapper.model")
    export_mod = pytest.importorskip("pipeline.export")
    from services.mapper.model_config import make_config

    torch.set_num_threads(1)
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "lite.onnx"
    export_mod.export_onnx(model_mod.build_model(make_config("lite")).eval(), path)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Peer:
    """The test's own Zenoh session: listens on a private port the mapper connects to."""

    def __init__(self, port: int) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("connect/endpoints", "[]")
        self.session = zenoh.open(conf)
        self.tiles: list[tuple[str, HeightMapTile]] = []
        self.cond = threading.Condition()
        self.sub = self.session.declare_subscriber("vgf/*/map/update", self._on_tile)

    def _on_tile(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), HeightMapTile)
        with self.cond:
            self.tiles.append((str(sample.key_expr), msg))
            self.cond.notify_all()

    def put(self, key: str, msg) -> None:
        self.session.put(key, encode(msg))

    def wait_tiles(self, n: int) -> list[tuple[str, HeightMapTile]]:
        deadline = time.monotonic() + WAIT_S
        with self.cond:
            while len(self.tiles) < n:
                left = deadline - time.monotonic()
                assert left > 0, f"got {len(self.tiles)} tiles, expected {n}"
                self.cond.wait(left)
            return list(self.tiles)

    def height(self, drone: str) -> HeightMap:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            for reply in self.session.get(keys.height_key(drone), timeout=5.0):
                if reply.ok is not None:
                    return decode(reply.ok.payload.to_bytes(), HeightMap)
            time.sleep(0.1)
        raise AssertionError(f"no map/height reply for {drone}")

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _start_mapper(model: Path, state: Path, port: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "services.mapper",
        "--model",
        str(model),
        "--state-dir",
        str(state),
        "--save-interval-s",
        "0.2",
        "--fusion.weight-cap",
        "4",
        "--runtime.mode",
        "peer",
        "--runtime.connect",
        f"tcp/127.0.0.1:{port}",
        "--runtime.listen",
        "tcp/127.0.0.1:0",
        "--runtime.instance",
        "mapper-kill-test",
        "--runtime.log-level",
        "WARNING",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    env.pop("ZENOH_CONFIG", None)
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + WAIT_S
    lines = []
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("ready "):
            threading.Thread(target=p.stdout.read, daemon=True).start()  # keep draining
            return p
    p.kill()
    raise AssertionError("mapper did not start:\n" + "".join(lines))


def _wait_matched(peer: Peer, drone: str) -> None:
    """The mapper's subscriptions reached us (samples put before that would be lost)."""
    deadline = time.monotonic() + WAIT_S
    pub = peer.session.declare_publisher(keys.prior_key(drone))
    try:
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, "mapper never subscribed"
            time.sleep(0.02)
    finally:
        pub.undeclare()


def _reference(model: Path, moments) -> dict[str, GridMap]:
    """The same fusion in-process: what the mapper must have published."""
    params = FusionParams(window=WindowSpec(20, 2.0), weight_cap=4.0)
    backend = OrtBackend(model)
    fusers: dict[str, Fuser] = {}
    for drone, f, k in moments:
        if drone not in fusers:
            p = prior_msg(drone, 5.0 if drone == "d1" else 8.0, shape=(60, 60))
            gmap = GridMap.from_prior(p.heights, (p.x0, p.y0), p.res, 1.0, p.confidence)
            fusers[drone] = Fuser(gmap, params, backend.n_keypoints)
        m = moment_of(f, k)
        fusers[drone].step(backend, m.pose, m.image, m.kp_world, m.kp_sigma, view=m.view)
    return {d: fu.map for d, fu in fusers.items()}


def test_mapper_survives_sigkill_with_its_maps(lite_onnx, tmp_path):
    state = tmp_path / "state"
    port = _free_port()
    peer = Peer(port)
    proc = _start_mapper(lite_onnx, state, port)
    try:
        _wait_matched(peer, "d1")
        for d, v in (("d1", 5.0), ("d2", 8.0)):
            peer.put(keys.prior_key(d), prior_msg(d, v, shape=(60, 60)))
        peer.wait_tiles(2)
        moments = []
        rng = np.random.default_rng(0)
        for s in range(1, 5):
            for d in ("d1", "d2"):
                x, y, yaw = 40.0 + 3 * s, 50.0 + (s if d == "d1" else -s), 0.2 * s
                pts = np.c_[rng.uniform(x + 5, x + 30, (8, 2)), rng.uniform(0, 20, 8)].astype(np.float32)
                f, k = frame(d, s, x=x, y=y, yaw=yaw), kps(d, s, pts)
                moments.append((d, f, k))
                peer.put(keys.keypoints_key(d), k)
                peer.put(keys.frame_key(d), f)
                peer.wait_tiles(2 + len(moments))  # one pair at a time: nothing is superseded
        tiles = peer.wait_tiles(2 + len(moments))[2:]
        ref = _reference(lite_onnx, moments)

        # tiles went to their own drone's key, versions count the drone's moments
        for (key, t), (d, _, _) in zip(tiles, moments):
            assert key == keys.update_key(d) and t.drone_id == d
        for d in ("d1", "d2"):
            own = [t for key, t in tiles if t.drone_id == d]
            assert [t.version for t in own] == [own[0].version + i for i in range(4)]
            last = own[-1]
            h, w = last.heights.shape
            want = ref[d].heights[last.row0 : last.row0 + h, last.col0 : last.col0 + w]
            np.testing.assert_allclose(last.heights, want, atol=1e-3, equal_nan=True)

        before = {d: peer.height(d) for d in ("d1", "d2")}
        for d in ("d1", "d2"):
            np.testing.assert_allclose(before[d].heights, ref[d].heights, atol=1e-3, equal_nan=True)
        # the two drones' maps differ where the model wrote (no cross-talk through a shared map)
        assert not np.allclose(before["d1"].heights, before["d2"].heights, equal_nan=True)

        # wait until the interval save has the last version on disk, then kill without warning
        deadline = time.monotonic() + WAIT_S
        while True:
            saved = {
                d: load_map(state / f"{d}.npz")[1] for d in ("d1", "d2") if (state / f"{d}.npz").exists()
            }
            if len(saved) == 2 and all(saved[d].version == before[d].version for d in saved):
                break
            assert time.monotonic() < deadline, "maps were not saved on the interval"
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(WAIT_S)
        assert proc.returncode == -signal.SIGKILL
        assert not list(state.glob(".*.tmp"))  # no torn temporary file is taken for a map

        proc = _start_mapper(lite_onnx, state, port)
        _wait_matched(peer, "d1")
        for d in ("d1", "d2"):
            after = peer.height(d)
            assert after.version == before[d].version
            np.testing.assert_array_equal(after.heights, before[d].heights)
            np.testing.assert_array_equal(after.confidence, before[d].confidence)
        # the drone sends its prior again after the restart: the restored map is kept
        n_tiles = len(peer.tiles)
        peer.put(keys.prior_key("d1"), prior_msg("d1", 5.0, shape=(60, 60)))
        time.sleep(0.5)
        assert len(peer.tiles) == n_tiles
        assert peer.height("d1").version == before["d1"].version

        # a clean stop (SIGTERM) exits 0 and saves
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        peer.close()
