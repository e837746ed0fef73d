"""Limits before buffers, against real service processes over real Zenoh.

* a 200 MB prior (a client's HeightMap, over 20 times the transport limit) put to a router + mapper + planner
  started with the shipped limits: Zenoh drops it on arrival (never delivered: no decode error, no
  ``received``), no process's peak RSS grows by more than ~50 MB, and the map is unchanged;
* a frame whose 760 KB PNG decodes to 16000 x 16000 pixels, to a real SLAM process: refused from the
  PNG header (``rejected_frames``, a log line with the reason), the peak RSS stays put, and the next
  good frame is processed;
* a mapper restarted on 65 saved maps (max_drones 64): the newest 64 are restored, a new drone still
  gets a map (the least recently active drone is evicted, ``drones_evicted``, logged) and every other
  drone's map is what was saved.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from proto import Frame, HeightMap, Intrinsics, Status, encode, keys
from proto.image import encode_image
from proto.limits import TRANSPORT_MAX_MESSAGE_BYTES
from proto.messages import Image
from services.mapper.gridmap import GridMap
from services.mapper.persist import MapStore, load_map
from services.maptools import query_map
from services.runtime.config import open_session
from services.runtime.service import get_messages
from tests.conftest import ROOT, client_config, get_free_port, wait_until
from tests.proto.test_image_headers import constant_png

pytestmark = pytest.mark.integration

RSS_BOUND_MB = 50
BIG_PRIOR_SIDE = 5000  # heights + confidence, float32: 200 MB


# ----------------------------------------------------------------------------------- helpers
DOWN = np.diag([1.0, -1.0, -1.0, 1.0])
"""A camera looking straight down at the origin (SLAM refuses poses that look up)."""


def start_limited_router(spawn):
    """``vgf router`` with the shipped deploy/zenoh/router.json5 (its transport limit) on a free port:
    ``(endpoint, process)``."""
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    proc = spawn(
        [
            "-m",
            "services.cli",
            "router",
            "--zenoh-config",
            str(ROOT / "deploy" / "zenoh" / "router.json5"),
            "--listen",
            endpoint,
            "--log-level",
            "WARNING",
        ],
        ready="router ready",
    )
    return endpoint, proc


def service_args(module: str, endpoint: str, instance: str, *extra: str) -> list[str]:
    return [
        "-m",
        module,
        "--runtime.mode",
        "client",
        "--runtime.connect",
        endpoint,
        "--runtime.instance",
        instance,
        *extra,
    ]


def status(session: zenoh.Session, service: str, instance: str) -> Status:
    replies, errors = get_messages(session, f"vgf/status/{service}/{instance}", Status, 2.0)
    assert replies, f"no status from {service}/{instance}: {errors}"
    return replies[0]


def counter(session, service: str, instance: str, name: str) -> int:
    return int(status(session, service, instance).counters.get(name, 0))


def peak_rss_mb(pid: int) -> float:
    """VmHWM: the most resident memory the process ever had, MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmHWM for {pid}")


def small_prior(drone: str, value: float = 5.0, shape=(40, 40)) -> HeightMap:
    h = np.full(shape, value, np.float32)
    return HeightMap(
        drone_id=drone, version=0, x0=0.0, y0=0.0, res=2.0, heights=h, confidence=np.ones_like(h), prior_id=7
    )


def oversized_prior_bytes(drone: str, side: int = BIG_PRIOR_SIDE) -> bytes:
    """A HeightMap as a client would encode it, ``side`` x ``side`` cells (the codec refuses to build it)."""
    wire = small_prior(drone).to_wire()
    cells = np.full((side, side), 5.0, np.float32).tobytes()
    for name in ("heights", "confidence"):
        wire[name] = {"dtype": "float32", "shape": [side, side], "data": cells}
    return msgpack.packb(wire, use_bin_type=True)


def put_until(session, key: str, payload: bytes, done, tries: int = 20) -> None:
    """Put (reliably) until ``done()``: samples put before the subscriber is matched are lost."""
    for _ in range(tries):
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        if wait_until(done, 1.0):
            return
    raise AssertionError(f"{key}: never taken")


def has_map(session, drone: str) -> bool:
    try:
        query_map(session, drone, timeout=1.0)
    except LookupError:
        return False
    return True


# ----------------------------------------------------------------------------------- 1. a 200 MB prior
def test_an_oversized_prior_is_never_delivered(spawn, stand_in_model):
    endpoint, router = start_limited_router(spawn)
    mapper = spawn(service_args("services.mapper", endpoint, "m-limits", "--model", str(stand_in_model)))
    planner = spawn(service_args("services.planner", endpoint, "p-limits"))
    mapper.wait_for("ready", 60)
    planner.wait_for("ready", 60)
    session = open_session(client_config(endpoint, "limits-test"))
    try:
        prior = encode(small_prior("d1"))
        put_until(session, keys.prior_key("d1"), prior, lambda: has_map(session, "d1"))
        before = query_map(session, "d1")
        m0 = status(session, "mapper", "m-limits").counters
        p0 = status(session, "planner", "p-limits").counters
        hwm0 = {p.popen.pid: peak_rss_mb(p.popen.pid) for p in (router, mapper, planner)}
        big = oversized_prior_bytes("d1")
        assert len(big) > 20 * TRANSPORT_MAX_MESSAGE_BYTES
        session.put(keys.prior_key("d1"), big, congestion_control=zenoh.CongestionControl.BLOCK)
        del big
        # the same prior again: it follows the big one on the same link, so once the mapper counts it
        # as ignored, the big one has been dealt with
        session.put(keys.prior_key("d1"), prior, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(
            lambda: (
                counter(session, "mapper", "m-limits", "priors_ignored_same")
                > m0.get("priors_ignored_same", 0)
            ),
            20.0,
        )
        m1 = status(session, "mapper", "m-limits").counters
        p1 = status(session, "planner", "p-limits").counters
        after = query_map(session, "d1")
        hwm1 = {p.popen.pid: peak_rss_mb(p.popen.pid) for p in (router, mapper, planner)}
    finally:
        session.close()
    assert m1["received"] - m0["received"] == 1, (m0, m1)  # the marker prior only
    assert m1.get("decode_errors", 0) == m0.get("decode_errors", 0) == 0
    assert p1.get("decode_errors", 0) == p0.get("decode_errors", 0) == 0
    for pid, mb in hwm1.items():
        assert mb - hwm0[pid] < RSS_BOUND_MB, (hwm0, hwm1)
    assert (after.version, after.prior_id) == (before.version, before.prior_id)
    np.testing.assert_array_equal(after.heights, before.heights)


# ----------------------------------------------------------------------------------- 2. a PNG bomb
def frame_with(image: Image, seq: int) -> Frame:
    return Frame(
        drone_id="d1",
        seq=seq,
        image=image,
        intrinsics=Intrinsics(fx=200.0, fy=200.0, cx=112.0, cy=112.0),
        world_T_camera=DOWN,
    )


def test_a_png_bomb_frame_is_refused_by_slam_from_its_header(spawn):
    endpoint, _ = start_limited_router(spawn)
    slam = spawn(
        service_args("services.slam", endpoint, "s-limits", "--runtime.drone-id", "d1"), ready="ready"
    )
    session = open_session(client_config(endpoint, "limits-test"))
    try:
        pub = session.declare_publisher(
            keys.frame_key("d1"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        assert wait_until(lambda: pub.matching_status.matching, 20.0)  # SLAM is the only frame subscriber
        time.sleep(0.2)
        hwm0 = peak_rss_mb(slam.popen.pid)
        bomb = Image(encoding="png", width=224, height=224, data=constant_png(16000))
        payload = encode(frame_with(bomb, 1))
        assert len(payload) < 1024 * 1024  # small on the wire: the transport limit does not see it
        pub.put(payload)
        assert wait_until(lambda: counter(session, "slam", "s-limits", "rejected_frames") == 1, 20.0)
        hwm1 = peak_rss_mb(slam.popen.pid)
        rng = np.random.default_rng(0)
        good = encode_image(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8), "png")
        pub.put(encode(frame_with(good, 2)))
        assert wait_until(lambda: "core_ms" in status(session, "slam", "s-limits").metrics, 20.0)
        assert counter(session, "slam", "s-limits", "rejected_frames") == 1
        assert counter(session, "slam", "s-limits", "decode_errors") == 0
    finally:
        session.close()
    assert hwm1 - hwm0 < RSS_BOUND_MB, (hwm0, hwm1)  # cv2 would have taken ~1.2 GB more
    assert wait_until(lambda: "16000x16000" in slam.log_text(), 5.0)
    line = next(ln for ln in slam.log_text().splitlines() if "16000x16000" in ln)
    assert "frame seq 1 of d1 rejected" in line and "limit of 4096" in line, line


# ----------------------------------------------------------------------------------- 3. 65 saved maps
def test_a_mapper_full_of_saved_maps_still_serves_a_new_drone(spawn, stand_in_model, tmp_path):
    state = tmp_path / "state"
    store = MapStore(state, weight_cap=8.0, max_maps=1000)
    ids = [f"old{i:03d}" for i in range(65)]
    t0 = 1_700_000_000
    for i, d in enumerate(ids):  # old000 is the oldest file
        gmap = GridMap.from_prior(np.full((20, 20), float(i), np.float32), (0.0, 0.0), 2.0)
        gmap.version = 3
        path = store.save(d, gmap)
        os.utime(path, (t0 + i, t0 + i))
    endpoint, _ = start_limited_router(spawn)
    mapper = spawn(
        service_args(
            "services.mapper",
            endpoint,
            "m-full",
            "--model",
            str(stand_in_model),
            "--state-dir",
            str(state),
            "--save-interval-s",
            "0.2",
        ),
        ready="ready",
        timeout=60,
    )
    session = open_session(client_config(endpoint, "limits-test"))
    try:
        st = status(session, "mapper", "m-full")
        assert st.metrics["restored_maps"] == 64  # the newest 64
        put_until(
            session,
            keys.prior_key("newcomer"),
            encode(small_prior("newcomer", 9.0)),
            lambda: has_map(session, "newcomer"),
        )
        got = query_map(session, "newcomer")
        assert np.all(got.heights == 9.0)
        c = status(session, "mapper", "m-full").counters
        assert c["drones_evicted"] == 1 and c.get("rejected_drone_id", 0) == 0, c
        for d in ("old002", "old064"):  # the others' maps are what was saved
            hm = query_map(session, d)
            _, saved = load_map(state / f"{d}.npz")
            np.testing.assert_array_equal(hm.heights, saved.heights)
            assert hm.version == saved.version
        with pytest.raises(LookupError):  # the least recently active (the oldest one restored) went
            query_map(session, "old001", timeout=1.0)
        # the newcomer's map is saved, and the store deletes the oldest file to stay at 64
        assert wait_until(
            lambda: (state / "newcomer.npz").exists() and not (state / "old000.npz").exists(), 40
        )
        # ...and settles at 64 (the evicted drone's own save, which may land after the newcomer's,
        # deletes one more oldest file)
        assert wait_until(lambda: len(list(state.glob("*.npz"))) == 64, 20), sorted(state.glob("*.npz"))
    finally:
        session.close()
    log_text = mapper.log_text()
    assert "drone old001 evicted" in log_text and "newcomer" in log_text, log_text[-3000:]
