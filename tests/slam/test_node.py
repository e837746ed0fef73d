"""SlamNode on the in-memory FakeBus: frames in, Keypoints out, bad frames dropped with a reason."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.window import DEFAULT_WINDOW, WindowSpec
from proto import ProtoError, encode, keys
from proto.image import encode_image
from proto.messages import Frame, Image, Intrinsics, Keypoints
from services.mapper.config import MapperConfig
from services.runtime.config import RuntimeConfig
from services.runtime.testing import FakeBus
from services.slam.config import SlamNodeConfig, TrackerConfig
from services.slam.node import SlamNode
from tests.slam.scenes import PlaneScene, intrinsics_for, straight_flight

cv2.setNumThreads(1)
DRONE = "d1"
SIZE = (224, 224)
MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture(scope="module")
def frames():
    scene = PlaneScene()
    intr = intrinsics_for(SIZE)
    out = []
    for p in straight_flight(12, altitude=20.0, speed=1.0):
        img, _ = scene.render(p, intr, SIZE)
        out.append((np.repeat(img[..., None], 3, axis=2), p))
    return intr, out


def _frame(seq, rgb, pose, intr, **kw):
    i = Intrinsics(fx=float(intr[0]), fy=float(intr[1]), cx=float(intr[2]), cy=float(intr[3]))
    return Frame(
        drone_id=DRONE, seq=seq, image=encode_image(rgb, "png"), intrinsics=i, world_T_camera=pose, **kw
    )


def _node():
    bus = FakeBus("slam", drone_id=DRONE)
    cfg = SlamNodeConfig(
        runtime=RuntimeConfig(service="slam", instance="t0", drone_id=DRONE),
        tracker=TrackerConfig(n_features=800),
    )
    return bus, SlamNode(bus, cfg)


def test_publishes_keypoints_with_frame_seq(frames):
    intr, fr = frames
    bus, node = _node()
    for seq, (rgb, pose) in enumerate(fr):
        bus.inject(keys.frame_key(DRONE), _frame(seq + 100, rgb, pose, intr))
    msgs = bus.messages(keys.keypoints_key(DRONE), Keypoints)
    assert [m.frame_seq for m in msgs] == list(range(100, 100 + len(fr)))
    last = msgs[-1]
    assert len(last) == node.config.tracker.n_keypoints
    assert (last.obs_counts >= node.config.tracker.min_obs_publish).all()
    assert np.abs(last.points[:, 2]).max() < 3.0  # on the ground plane z = 0
    assert (last.sigma > 0).all()


def test_drops_stale_and_tracks_across_gaps(frames):
    intr, fr = frames
    bus, node = _node()
    key = keys.frame_key(DRONE)
    for seq in (0, 1, 2, 3):
        bus.inject(key, _frame(seq, *fr[seq], intr))
    bus.inject(key, _frame(2, *fr[2], intr))  # out of order: dropped
    bus.inject(key, _frame(6, *fr[6], intr))  # 2 frames missing: keep going
    bus.inject(key, _frame(7, *fr[7], intr))
    msgs = bus.messages(keys.keypoints_key(DRONE), Keypoints)
    assert [m.frame_seq for m in msgs] == [0, 1, 2, 3, 6, 7]
    st = bus.status()
    assert st.counters["stale_frames"] == 1
    assert st.counters["missed_frames"] == 2
    assert len(msgs[-1]) > 20
    bus.inject(key, _frame(500, *fr[8], intr))  # a long jump restarts tracking
    assert bus.status().counters["tracking_resets"] == 1
    assert node.epochs.last_seq(DRONE) == 500


def test_one_absurd_seq_or_a_restarted_drone_does_not_stop_the_drone(frames):
    """One Frame with seq 1,000,000 used to make SLAM drop every later frame of the drone (stale)."""
    intr, fr = frames
    bus, node = _node()
    key = keys.frame_key(DRONE)
    for seq in (1, 2, 3):
        bus.inject(key, _frame(seq, *fr[seq], intr))
    bus.inject(key, _frame(1_000_000, *fr[4], intr))  # a bogus seq: a new epoch, not a wall
    for seq in (4, 5, 6):  # the drone goes on with its own numbering: another epoch, then frames again
        bus.inject(key, _frame(seq, *fr[seq], intr))
    seqs = [m.frame_seq for m in bus.messages(keys.keypoints_key(DRONE), Keypoints)]
    assert seqs == [1, 2, 3, 1_000_000, 4, 5, 6]
    c = bus.status().counters
    assert c.get("stale_frames", 0) == 0 and c["epochs"] == 3 and c["tracking_resets"] == 2
    for seq in (0, 1, 2):  # a restarted drone counts from 0 again: a new epoch at once
        bus.inject(key, _frame(seq, *fr[seq], intr))
    assert [m.frame_seq for m in bus.messages(keys.keypoints_key(DRONE), Keypoints)][-3:] == [0, 1, 2]
    assert bus.status().counters["epochs"] == 4


def test_rejects_bad_frames_with_reason(frames, caplog):
    intr, fr = frames
    bus, node = _node()
    key = keys.frame_key(DRONE)
    rgb, pose = fr[0]
    good = _frame(1, rgb, pose, intr)
    garbage = Image(encoding="png", width=224, height=224, data=b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    bus.inject(
        key, Frame(drone_id=DRONE, seq=1, image=garbage, intrinsics=good.intrinsics, world_T_camera=pose)
    )
    bus.inject(key, _frame(2, rgb, pose, np.array([50.0, 50.0, 900.0, 112.0])))  # principal point outside
    assert bus.messages(keys.keypoints_key(DRONE)) == []
    assert bus.status().counters["rejected_frames"] == 2
    assert "does not decode" in caplog.text and "outside" in caplog.text
    # A non-rigid pose cannot even be built or decoded: the codec rejects it (counted as a decode error).
    skew = pose.copy()
    skew[:3, :3] *= 1.01
    with pytest.raises(ProtoError, match="world_T_camera"):
        _frame(3, rgb, skew, intr)
    raw = bytearray(encode(_frame(3, rgb, pose, intr)))
    bus.inject(key, bytes(raw[: len(raw) // 2]))  # truncated message
    assert bus.status().counters["decode_errors"] == 1
    bus.inject(key, _frame(5, rgb, pose, intr))  # and the node keeps going
    assert [m.frame_seq for m in bus.messages(keys.keypoints_key(DRONE), Keypoints)] == [5]


@pytest.mark.parametrize("model_file", ["vgfnet_lite.onnx.json", "vgfnet_lite.config.json"])
def test_default_window_is_the_shipped_models(model_file):
    """SLAM picks its keypoints in the window the mapper cuts: the model's W cells of the mapper's cell."""
    raw = json.loads((MODELS / model_file).read_text())
    model_window = raw.get("config", raw)["window"]
    window = TrackerConfig().window
    assert window == DEFAULT_WINDOW == WindowSpec(size=model_window, cell=MapperConfig().cell)
    assert (window.size, window.cell) == (20, 2.0)
    assert SlamNodeConfig().tracker.window == DEFAULT_WINDOW
