"""Bad input sent to the real services over Zenoh: refused before it costs map data, counted, logged,
and the services keep running (the issue's list: degenerate and absurd priors, a bad JPEG, seq jumps,
a flood of priors, a restarted drone)."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from proto import Frame, Goal, HeightMap, Intrinsics, MapInfo, Pose, encode, encode_image, keys
from services import maptools
from services.runtime.delivery import declare_publisher
from sim import render

pytestmark = [pytest.mark.integration, pytest.mark.slow]

D = "d1"


def counters(stack) -> dict[str, dict[str, int]]:
    return {st.service: st.counters for st in stack.status(timeout=3.0)}


def prior(h: int = 64, w: int = 64, value: float = 0.0, prior_id: int = 1) -> HeightMap:
    heights = np.full((h, w), value, np.float32)
    heights[20:30, 20:30] = 15.0
    return HeightMap(
        drone_id=D, version=0, x0=0.0, y0=0.0, res=2.0, heights=heights,
        confidence=np.ones((h, w), np.float32), prior_id=prior_id,
    )  # fmt: skip


def wire(msg, **changes) -> bytes:
    """The message as the wire map with some fields changed: what a broken client might send."""
    obj = {"v": 2, "type": type(msg).__name__, **msg.to_wire()}
    obj.update(changes)
    return msgpack.packb(obj, use_bin_type=True)


def array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def wait_for(pred, timeout: float = 40.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def test_bad_priors_are_refused_and_the_map_kept(stack):
    s = stack.session
    infos: list[MapInfo] = []
    sub = s.declare_subscriber(
        keys.info_key(D),
        lambda smp: infos.append(__import__("proto").decode(smp.payload.to_bytes(), MapInfo)),
    )
    pub = declare_publisher(s, keys.prior_key(D))
    try:
        wait_for(lambda: pub.matching_status.matching, what="subscribers of the prior")
        good = prior()
        deadline = time.monotonic() + 30
        while not any(i.prior_id == 1 for i in infos):  # re-send until confirmed
            assert time.monotonic() < deadline, "the mapper never confirmed the prior"
            pub.put(encode(good))
            time.sleep(0.5)
        before = maptools.query_map(s, D)
        base = counters(stack)
        bad = {
            "empty [0, 0]": wire(
                good,
                heights=array(np.zeros((0, 0), np.float32)),
                confidence=array(np.zeros((0, 0), np.float32)),
            ),
            "res 1e-3": wire(good, res=1e-3, prior_id=2),
            "res 1e-300": wire(good, res=1e-300, prior_id=3),
            "res 1e300": wire(good, res=1e300, prior_id=4),
            "x0 1e300": wire(good, x0=1e300, prior_id=5),
            "all NaN": wire(good, heights=array(np.full((64, 64), np.nan, np.float32)), prior_id=6),
            "-1e30": wire(good, heights=array(np.full((64, 64), -1e30, np.float32)), prior_id=7),
        }

        def refused(now: dict, then: dict) -> int:
            return sum(now.get(k, 0) - then.get(k, 0) for k in ("decode_errors", "priors_rejected"))

        for n, (name, blob) in enumerate(bad.items(), start=1):  # one at a time: each refused, counted
            pub.put(blob)
            try:
                wait_for(
                    lambda n=n: all(
                        refused(counters(stack)[svc], base[svc]) >= n for svc in ("mapper", "planner")
                    ),
                    what=f"the {name} prior refused",
                )
            except AssertionError as e:
                raise AssertionError(f"{e}: {base} -> {counters(stack)}") from None
        after = counters(stack)
        m, p = after["mapper"], after["planner"]
        assert refused(m, base["mapper"]) == len(bad), m
        assert refused(p, base["planner"]) == len(bad), p
        assert m.get("priors_replaced", 0) == 0 and m.get("handler_errors", 0) == 0
        assert p.get("handler_errors", 0) == 0
        now = maptools.query_map(s, D)
        np.testing.assert_array_equal(now.heights, before.heights)
        assert now.version == before.version
        log = stack.children["mapper"].log_tail(20000)
        assert "dropped bad message on vgf/d1/map/prior: HeightMap." in log  # (rate-limited per key)
        assert "no cell has a finite height" in log
    finally:
        sub.undeclare()


def frame_msg(seq: int, T: np.ndarray, rgb: np.ndarray, session: int | None = None) -> Frame:
    intr = render.camera_intrinsics(224, 224)
    return Frame(
        drone_id=D, seq=seq, image=encode_image(rgb, "jpeg"), world_T_camera=T,
        intrinsics=Intrinsics(fx=float(intr[0]), fy=float(intr[1]), cx=float(intr[2]), cy=float(intr[3])),
        session=session,
    )  # fmt: skip


def test_a_bad_jpeg_and_absurd_seqs_cost_nothing_and_the_drone_keeps_mapping(stack, short_episode):
    city, ep = short_episode
    s = stack.session
    pub_prior = declare_publisher(s, keys.prior_key(D))
    pub_frame = declare_publisher(s, keys.frame_key(D))
    wait_for(lambda: pub_frame.matching_status.matching and pub_prior.matching_status.matching, what="subs")
    hm = HeightMap(drone_id=D, version=0, x0=ep.origin[0], y0=ep.origin[1], res=ep.res,
                   heights=ep.prior.astype(np.float32), confidence=np.ones_like(ep.prior, np.float32),
                   prior_id=9)  # fmt: skip
    for _ in range(3):
        pub_prior.put(encode(hm))
        time.sleep(0.3)
    intr = render.camera_intrinsics(224, 224)
    from sim.kinematics import Body, Kinematics

    kin = Kinematics()
    body = Body(ep.start[0], ep.start[1], ep.altitude, 0.0)

    def put(seq: int, session: int | None = None) -> None:
        T = body.camera(kin)
        rgb, _ = render.render(city, T, intr, 224, 224)
        pub_frame.put(encode(frame_msg(seq, T, rgb, session)))
        body.x += 1.0
        time.sleep(0.12)

    for seq in range(1, 6):
        put(seq)
    # a bad JPEG: right magic, garbage after it
    good = frame_msg(6, body.camera(kin), np.zeros((224, 224, 3), np.uint8))
    pub_frame.put(wire(good, image={"encoding": "jpeg", "width": 224, "height": 224,
                                    "data": b"\xff\xd8\xff" + bytes(range(256)) * 20}))  # fmt: skip
    put(1_000_000)  # one absurd seq: a new epoch, not a wall
    for seq in range(7, 12):  # the drone goes on with its own numbering
        put(seq)
    for seq in range(1, 6):  # the drone restarts (new session): counted from 1 again
        put(seq, session=42)
    # the restarted drone flies on until 12 moments are mapped in all (frames are droppable: a loaded
    # machine's SLAM may skip some, so the count is reached by flying on, not by waiting)
    seq, deadline = 5, time.monotonic() + 60.0
    while (c := counters(stack))["mapper"].get("processed", 0) < 12:
        assert time.monotonic() < deadline, f"the mapper stopped mapping: {c}"
        seq += 1
        put(seq, session=42)
    sl, m = c["slam"], c["mapper"]
    assert sl.get("rejected_frames", 0) + sl.get("decode_errors", 0) >= 1  # the bad JPEG
    # (the mapper decodes a frame's image only when it pairs; SLAM refused this one, so it never does)
    assert sl["epochs"] >= 3 and m["epochs"] >= 2, (sl, m)
    # no frame is lost to a wall of stale seqs (a keypoints message of the old epoch arriving after the
    # switch may be stale once or twice)
    assert sl.get("stale_frames", 0) == 0 and m.get("dropped_stale", 0) <= 2, (sl, m)
    assert sl["keypoints_published"] > 0 and sl.get("handler_errors", 0) == 0
    assert m.get("handler_errors", 0) == 0


def test_goal_floods_are_rate_limited_and_the_planner_keeps_planning(stack):
    s = stack.session
    pub_goal = declare_publisher(s, keys.goal_key(D))
    pub_prior = declare_publisher(s, keys.prior_key(D))
    pub_pose = declare_publisher(s, keys.pose_key(D))
    wait_for(lambda: pub_goal.matching_status.matching and pub_prior.matching_status.matching, what="subs")
    for _ in range(3):
        pub_prior.put(encode(prior(prior_id=11)))
        pub_pose.put(encode(Pose(drone_id=D, seq=1, x=5.0, y=5.0, z=20.0, yaw=0.0)))
        time.sleep(0.3)
    for i in range(200):
        pub_goal.put(encode(Goal(drone_id=D, goal_id=100 + i, x=100.0 + (i % 7), y=100.0, z=20.0)))
    wait_for(lambda: counters(stack)["planner"].get("goals_rate_limited", 0) >= 150, what="rate limiting")
    p = counters(stack)["planner"]
    assert p["goals"] + p["goals_rate_limited"] + p.get("goals_repeated", 0) == 200
    assert p.get("handler_errors", 0) == 0


def test_vgf_map_prior_and_goal_are_re_sent_until_confirmed(stack, tmp_path):
    import subprocess
    import sys

    f = tmp_path / "prior.npz"
    heights = np.zeros((50, 50), np.float32)
    heights[10:20, 10:20] = 25.0
    np.savez(f, heights=heights, origin=np.array([0.0, 0.0]), res=2.0)
    base = [sys.executable, "-m", "services.cli", "map"]
    ep = ["--connect", stack.cfg.endpoint]
    out = subprocess.run([*base, "prior", D, str(f), "--prior-id", "77", *ep], capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "prior 77 held by the mapper: 50x50 at 2 m" in out.stdout
    pose = declare_publisher(stack.session, keys.pose_key(D))
    pose.put(encode(Pose(drone_id=D, seq=1, x=3.0, y=3.0, z=20.0, yaw=0.0)))
    out = subprocess.run([*base, "goal", D, "90", "90", "20", "--goal-id", "5", *ep], capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "goal 5 taken by the planner" in out.stdout
    assert maptools.query_map(stack.session, D).shape == (50, 50)
