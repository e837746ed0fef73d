"""Key-expression builders and id validation."""

from __future__ import annotations

import pytest

from proto import ProtoError, keys


def test_builders_give_the_contract_keys():
    assert keys.frame_key("d1") == "vgf/d1/camera/frame"
    assert keys.keypoints_key("d1") == "vgf/d1/slam/keypoints"
    assert keys.prior_key("d1") == "vgf/d1/map/prior"
    assert keys.update_key("d1") == "vgf/d1/map/update"
    assert keys.height_key("d1") == "vgf/d1/map/height"
    assert keys.goal_key("d1") == "vgf/d1/plan/goal"
    assert keys.path_key("d1") == "vgf/d1/plan/path"
    assert keys.pose_key("d1") == "vgf/d1/pose"
    assert keys.status_key("mapper", "m-1") == "vgf/status/mapper/m-1"
    assert keys.alive_key("mapper", "m-1") == "vgf/alive/mapper/m-1"
    assert keys.any_drone("frame") == "vgf/*/camera/frame"


@pytest.mark.parametrize("stream", sorted(keys.STREAMS))
def test_parse_inverts_the_builder(stream):
    assert keys.parse_drone_key(keys.drone_key("drone_7.a", stream)) == ("drone_7.a", stream)


@pytest.mark.parametrize(
    "key", ["vgf/d1", "other/d1/pose", "vgf/d1/pose/extra", "vgf/a*b/pose", "vgf/d1/map/x"]
)
def test_parse_rejects_other_keys(key):
    with pytest.raises(ProtoError):
        keys.parse_drone_key(key)


@pytest.mark.parametrize("good", ["d1", "D", "0", "drone-7", "a.b_c", "x" * 64])
def test_valid_drone_ids(good):
    assert keys.validate_drone_id(good) == good


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "a/b",
        "*",
        "**",
        "a*",
        "$d",
        "d?x",
        "d#1",
        "status",
        "alive",
        ".hidden",
        "x" * 65,
        " d",
        "d\n",
        5,
        None,
    ],
)
def test_invalid_drone_ids(bad):
    with pytest.raises(ProtoError) as info:
        keys.validate_drone_id(bad)
    assert info.value.field == "drone_id"
    with pytest.raises(ProtoError):
        keys.frame_key(bad)  # type: ignore[arg-type]


def test_bad_service_names_and_streams():
    with pytest.raises(ProtoError, match="service"):
        keys.status_key("a/b", "x")
    with pytest.raises(ProtoError, match="instance"):
        keys.alive_key("mapper", "")
    with pytest.raises(ProtoError, match="stream"):
        keys.drone_key("d1", "video")
