"""Round trips of every message and rejection of every class of bad input with ProtoError."""

from __future__ import annotations

import copy

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Intrinsics,
    Keypoints,
    Limits,
    MapInfo,
    Path,
    Pose,
    ProtoError,
    Status,
    decode,
    decode_image,
    encode,
    encode_image,
    message_types,
)
from tests.proto.strategies import ALL


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def arr(a: np.ndarray, dtype: str) -> dict:
    return {"dtype": dtype, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def make_frame(h: int = 6, w: int = 8, depth: bool = True) -> Frame:
    rgb = np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3)
    return Frame(
        drone_id="d1",
        seq=3,
        stamp=12.5,
        image=encode_image(rgb),
        intrinsics=Intrinsics(fx=100.0, fy=100.0, cx=w / 2, cy=h / 2),
        world_T_camera=np.eye(4),
        depth=np.full((h, w), 5.0, np.float32) if depth else None,
    )


def make_keypoints(n: int = 4) -> Keypoints:
    return Keypoints(
        drone_id="d1",
        frame_seq=3,
        stamp=1.0,
        points=np.ones((n, 3)),
        track_ids=np.arange(n),
        obs_counts=np.ones(n, np.int32),
        sigma=np.full(n, 0.5),
    )


def make_map(h: int = 3, w: int = 4) -> HeightMap:
    heights = np.zeros((h, w), np.float32)
    heights[0, 0] = np.nan
    return HeightMap(
        drone_id="d1",
        version=1,
        stamp=1.0,
        x0=0.0,
        y0=0.0,
        res=2.0,
        heights=heights,
        confidence=np.ones((h, w)),
    )


def examples() -> dict[str, object]:
    return {
        "Frame": make_frame(),
        "Pose": Pose(drone_id="d1", seq=1, x=1.0, y=2.0, z=3.0, yaw=0.5, stamp=1.0),
        "Keypoints": make_keypoints(),
        "HeightMap": make_map(),
        "HeightMapTile": HeightMapTile(
            drone_id="d1",
            version=2,
            x0=0.0,
            y0=0.0,
            res=2.0,
            grid_rows=10,
            grid_cols=10,
            row0=2,
            col0=3,
            heights=np.zeros((2, 2)),
            confidence=np.ones((2, 2)),
            stamp=1.0,
        ),
        "Goal": Goal(drone_id="d1", goal_id=1, x=10.0, y=20.0, z=15.0, stamp=1.0),
        "Path": Path(
            drone_id="d1",
            goal_id=1,
            plan_seq=1,
            status="ok",
            waypoints=np.zeros((3, 3)),
            cost=12.0,
            replan_ms=3.5,
            map_version=1,
            stamp=1.0,
        ),
        "Status": Status(service="mapper", instance="m1", counters={"received": 3}, stamp=1.0),
        "MapInfo": MapInfo(drone_id="d1", state="mapping", epoch=3, version=7, prior_id=11, stamp=1.0),
    }


def test_every_message_type_has_an_example_and_a_strategy():
    assert set(examples()) == set(message_types()) == set(ALL)


# ----------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", sorted(ALL))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_round_trip(name, data):
    msg = data.draw(ALL[name])
    blob = encode(msg)
    back = decode(blob)
    assert type(back) is type(msg)
    assert back == msg
    assert decode(blob, type(msg)) == msg
    assert encode(back) == blob  # deterministic encoding


def test_round_trip_keeps_dtypes_and_nan():
    m = decode(encode(make_map()), HeightMap)
    assert m.heights.dtype == np.float32 and m.confidence.dtype == np.float32
    assert np.isnan(m.heights[0, 0]) and m.heights.flags.writeable
    k = decode(encode(make_keypoints()), Keypoints)
    assert (k.points.dtype, k.track_ids.dtype, k.obs_counts.dtype, k.sigma.dtype) == (
        np.float32,
        np.int64,
        np.int32,
        np.float32,
    )


def test_image_helpers_round_trip():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (16, 20, 3), dtype=np.uint8)
    for enc in ("rgb8", "png"):
        np.testing.assert_array_equal(decode_image(encode_image(rgb, enc)), rgb)
    smooth = np.repeat(np.linspace(0, 255, 20, dtype=np.uint8)[None, :, None], 16, 0).repeat(3, 2)
    jpeg = decode_image(encode_image(smooth, "jpeg", jpeg_quality=95))
    assert jpeg.shape == smooth.shape and np.abs(jpeg.astype(int) - smooth).mean() < 3.0
    with pytest.raises(ProtoError):
        encode_image(rgb.astype(np.float32))


def test_corrupt_compressed_image_is_a_proto_error():
    img = encode_image(np.zeros((8, 8, 3), np.uint8), "jpeg")
    broken = img.replace(data=img.data[:3] + b"\x00" * 10)
    with pytest.raises(ProtoError, match="does not decode"):
        decode_image(broken)
    wrong_size = img.replace(width=9)
    with pytest.raises(ProtoError, match="declared"):
        decode_image(wrong_size)


# ----------------------------------------------------------------------------------- bad inputs
def reject(blob, expected=None, field: str | None = None, match: str | None = None) -> ProtoError:
    with pytest.raises(ProtoError) as info:
        decode(blob, expected)
    if field is not None:
        assert info.value.field == field, str(info.value)
    if match is not None:
        assert match in info.value.reason, str(info.value)
    return info.value


def test_truncated_bytes_are_rejected():
    blob = encode(make_frame())
    for cut in [1, 2, 10, 50, len(blob) // 2, len(blob) - 1]:
        err = reject(blob[:cut], Frame)
        assert err.msg_type == "Frame"


@pytest.mark.parametrize("payload", [b"", pack([1, 2]), pack(3), pack("Frame"), pack(None), b"\xc1"])
def test_not_a_map_is_rejected(payload):
    reject(payload)


def test_non_bytes_input_is_rejected():
    with pytest.raises(ProtoError):
        decode("not bytes")  # type: ignore[arg-type]


def test_wrong_and_unknown_type():
    w = examples()["Pose"].to_wire()
    reject(encode(examples()["Pose"]), Frame, field="type")
    reject(pack({**w, "type": "Nope"}), field="type", match="unknown message type")
    reject(pack({**w, "type": 7}), field="type")
    reject(pack({k: v for k, v in w.items() if k != "type"}), field="type")


@pytest.mark.parametrize("version", [0, 1, 3, 99, "2", None, True, 2.0])
def test_unknown_version_is_rejected(version):
    w = examples()["Goal"].to_wire()
    reject(pack({**w, "v": version}), Goal, field="v")


def test_missing_version_is_rejected():
    w = examples()["Goal"].to_wire()
    del w["v"]
    reject(pack(w), Goal, field="v")


@pytest.mark.parametrize("name", sorted(ALL))
def test_every_missing_required_field_is_named(name):
    msg = examples()[name]
    cls = type(msg)
    w = msg.to_wire()
    required = [f for f, spec in cls.SCHEMA.items() if not spec.optional]
    assert required
    for f in required:
        broken = {k: v for k, v in w.items() if k != f}
        err = reject(pack(broken), cls, field=f, match="missing")
        assert err.msg_type == name


def test_unknown_field_is_rejected():
    w = examples()["Goal"].to_wire()
    reject(pack({**w, "speed": 3.0}), Goal, field="speed", match="unknown field")


@pytest.mark.parametrize(
    "field,value",
    [
        ("seq", "1"),
        ("seq", True),
        ("seq", 1.5),
        ("seq", -1),
        ("stamp", "now"),
        ("drone_id", 5),
        ("x", [1.0]),
        ("yaw", None),
    ],
)
def test_wrong_field_type_is_rejected(field, value):
    w = examples()["Pose"].to_wire()
    reject(pack({**w, field: value}), Pose, field=field)


def test_int_is_accepted_for_a_float_field():
    w = examples()["Pose"].to_wire()
    assert decode(pack({**w, "x": 3}), Pose).x == 3.0


def test_nested_struct_errors_name_the_path():
    w = make_frame().to_wire()
    bad = copy.deepcopy(w)
    bad["image"]["width"] = 9
    reject(pack(bad), Frame, field="image.data", match="rgb8")
    bad = copy.deepcopy(w)
    bad["intrinsics"]["fx"] = -1.0
    reject(pack(bad), Frame, field="intrinsics.fx")
    bad = copy.deepcopy(w)
    bad["image"]["encoding"] = "bmp"
    reject(pack(bad), Frame, field="image.encoding")
    bad = copy.deepcopy(w)
    bad["image"] = b"raw"
    reject(pack(bad), Frame, field="image")


def test_wrong_dtype_is_rejected():
    kp = make_keypoints()
    w = kp.to_wire()
    w["points"] = arr(kp.points.astype(np.float64), "float64")
    reject(pack(w), Keypoints, field="points.dtype")
    w = kp.to_wire()
    w["track_ids"] = arr(kp.track_ids.astype(np.int32), "int32")
    reject(pack(w), Keypoints, field="track_ids.dtype")
    w = kp.to_wire()
    w["points"]["dtype"] = ">f4"
    reject(pack(w), Keypoints, field="points.dtype")


def test_wrong_shape_is_rejected():
    kp = make_keypoints(4)
    w = kp.to_wire()
    w["points"] = arr(np.ones((4, 2), np.float32), "float32")
    reject(pack(w), Keypoints, field="points", match="shape")
    w = kp.to_wire()
    w["points"] = arr(np.ones(12, np.float32), "float32")
    reject(pack(w), Keypoints, field="points.shape")
    w = kp.to_wire()
    w["points"]["shape"] = [5, 3]  # data still holds 4 x 3
    reject(pack(w), Keypoints, field="points.data")
    w = kp.to_wire()
    w["sigma"] = arr(np.ones(3, np.float32), "float32")
    reject(pack(w), Keypoints, field="sigma", match="length")
    w = kp.to_wire()
    w["points"]["shape"] = [-4, 3]
    reject(pack(w), Keypoints, field="points.shape")
    w = make_frame().to_wire()
    w["depth"] = arr(np.ones((2, 2), np.float32), "float32")
    reject(pack(w), Frame, field="depth", match="shape")
    w = make_frame().to_wire()
    w["world_T_camera"] = arr(np.eye(3), "float64")
    reject(pack(w), Frame, field="world_T_camera")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_rejected_where_not_allowed(bad):
    kp = make_keypoints()
    pts = kp.points.copy()
    pts[1, 2] = bad
    w = kp.to_wire()
    w["points"] = arr(pts, "float32")
    reject(pack(w), Keypoints, field="points")
    w = examples()["Pose"].to_wire()
    reject(pack({**w, "x": float(bad)}), Pose, field="x")
    T = np.eye(4)
    T[0, 3] = bad
    w = make_frame().to_wire()
    w["world_T_camera"] = arr(T, "float64")
    reject(pack(w), Frame, field="world_T_camera")
    hm = make_map()
    conf = hm.confidence.copy()
    conf[0, 1] = bad
    w = hm.to_wire()
    w["confidence"] = arr(conf, "float32")
    reject(pack(w), HeightMap, field="confidence")


def test_nan_is_allowed_in_heights_but_inf_is_not():
    hm = make_map()
    assert np.isnan(decode(encode(hm), HeightMap).heights[0, 0])
    h = hm.heights.copy()
    h[1, 1] = np.inf
    w = hm.to_wire()
    w["heights"] = arr(h, "float32")
    reject(pack(w), HeightMap, field="heights", match="inf")


def test_depth_allows_plus_inf_only():
    f = make_frame()
    d = f.depth.copy()
    d[0, 0] = np.inf
    assert np.isposinf(decode(encode(f.replace(depth=d)), Frame).depth[0, 0])
    for bad in (np.nan, -np.inf, -1.0):
        d2 = f.depth.copy()
        d2[0, 0] = bad
        with pytest.raises(ProtoError) as info:
            f.replace(depth=d2)
        assert info.value.field == "depth"


def test_value_ranges():
    with pytest.raises(ProtoError, match="res"):
        make_map().replace(res=0.0)
    with pytest.raises(ProtoError, match="confidence"):
        make_map().replace(confidence=np.full((3, 4), 1.5))
    with pytest.raises(ProtoError, match="obs_counts"):
        make_keypoints().replace(obs_counts=np.zeros(4, np.int32))
    with pytest.raises(ProtoError, match="sigma"):
        make_keypoints().replace(sigma=np.full(4, -0.1))
    with pytest.raises(ProtoError, match="track_ids"):
        make_keypoints().replace(track_ids=np.ones(4) * 1.5)


def test_cross_field_rules():
    ok = examples()["Path"]
    with pytest.raises(ProtoError, match="waypoint"):
        ok.replace(waypoints=np.zeros((0, 3)))
    with pytest.raises(ProtoError, match="cost"):
        ok.replace(cost=float("inf"))
    assert ok.replace(status="no-path", waypoints=np.zeros((0, 3)), cost=float("inf")).cost == float("inf")
    with pytest.raises(ProtoError, match="status"):
        ok.replace(status="done")
    tile = examples()["HeightMapTile"]
    with pytest.raises(ProtoError, match="row0"):
        tile.replace(row0=9)
    f = make_frame()
    with pytest.raises(ProtoError, match="slam_intrinsics"):
        f.replace(slam_image=f.image)
    R = np.eye(4)
    R[0, 0] = 2.0
    with pytest.raises(ProtoError, match="orthonormal"):
        f.replace(world_T_camera=R)
    M = np.eye(4)
    M[0, 0] = -1.0
    with pytest.raises(ProtoError, match="det"):
        f.replace(world_T_camera=M)
    with pytest.raises(ProtoError, match="JPEG"):
        f.replace(image=f.image.replace(encoding="jpeg"))


def test_oversized_payload_is_rejected():
    small = Limits(max_message_bytes=1000)
    big = make_frame(32, 32)
    blob = encode(big)
    assert len(blob) > 1000
    reject(b"\x80" * (8 * 1024 * 1024 + 1), Frame, match="exceeds the limit")  # the 8 MiB default
    with pytest.raises(ProtoError, match="exceeds the limit"):
        encode(big, small)
    with pytest.raises(ProtoError, match="limit"):
        decode(blob, Frame, small)
    # image side and array size limits are checked before any large allocation
    with pytest.raises(ProtoError) as info:
        decode(blob, Frame, Limits(max_image_side=16))
    assert info.value.field == "image.width"
    with pytest.raises(ProtoError) as info:
        decode(encode(make_map(30, 30)), HeightMap, Limits(max_array_elements=100))
    assert info.value.field == "heights.shape"
    w = examples()["Pose"].to_wire()
    reject(pack({**w, "drone_id": "d" * 300}), Pose, field="drone_id")


@pytest.mark.parametrize(
    "drone", ["", "a/b", "d*", "d$1", "d?", "d#", "status", "alive", "-lead", "x" * 65, "dé"]
)
def test_bad_drone_id_is_rejected(drone):
    w = examples()["Pose"].to_wire()
    reject(pack({**w, "drone_id": drone}), Pose, field="drone_id")
    with pytest.raises(ProtoError) as info:
        examples()["Goal"].replace(drone_id=drone)
    assert info.value.field == "drone_id"


def test_msgpack_ext_types_are_rejected():
    w = examples()["Pose"].to_wire()
    w["x"] = msgpack.ExtType(5, b"xx")
    reject(pack(w), Pose, match="ext")


def test_non_string_map_keys_are_rejected():
    w = examples()["Goal"].to_wire()
    reject(pack({**w, b"x": 1}), Goal, match="not a string")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_proto_error(blob):
    try:
        decode(blob)
    except ProtoError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_messages_only_ever_raise_proto_error(data):
    blob = bytearray(encode(data.draw(st.sampled_from(sorted(examples().items())))[1]))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] = data.draw(st.integers(0, 255))
    try:
        decode(bytes(blob))
    except ProtoError:
        pass
