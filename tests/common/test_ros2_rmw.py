"""rmw_zenoh keys, liveliness tokens, QoS chunks and attachments (``common.ros2.rmw``), checked against
strings rmw_zenoh itself produces and against zenoh-ext's own deserializer."""

from __future__ import annotations

import pytest
import zenoh
from zenoh.ext import Int64, UInt8, z_deserialize, z_serialize

from common.ros2 import rmw

TALKER_ZID = "8b20917502ee955ac4476e0266340d5c"
# Tokens of the rmw_zenoh demo talker (publisher, QoS depth 7) and listener node as rmw_zenoh_cpp
# (Jazzy) declares them (liveliness_utils.cpp: enclave %, namespace %, node name, topic, type, hash, qos).
TALKER_PUB = (
    f"@ros2_lv/0/{TALKER_ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
)
LISTENER_NODE = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


def test_data_key_is_domain_topic_type_hash():
    assert rmw.topic_key(0, "/chatter", "std_msgs/msg/String") == (
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    key = rmw.topic_key(3, "drone1/camera/image_raw", "sensor_msgs/msg/Image")
    assert key.startswith("3/drone1/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9")
    parsed = rmw.parse_topic_key(key)
    assert (parsed.domain_id, parsed.topic, parsed.typename) == (
        3,
        "/drone1/camera/image_raw",
        "sensor_msgs/msg/Image",
    )
    assert rmw.topic_key(0, "/a", "nav_msgs/msg/Path", hash_="*").endswith("/nav_msgs::msg::dds_::Path_/*")
    # the key is a valid Zenoh key expression that a hash wildcard matches
    assert zenoh.KeyExpr("0/chatter/std_msgs::msg::dds_::String_/*").intersects(
        zenoh.KeyExpr(rmw.topic_key(0, "/chatter", "std_msgs/msg/String"))
    )


@pytest.mark.parametrize("bad", ["", "/", "a//b", "/1abc", "/a/", "/a b", "/a__b", "~/x", "/a/{x}"])
def test_bad_topic_names_are_refused(bad):
    with pytest.raises(ValueError):
        rmw.validate_topic(bad)


def test_tokens_match_rmw_zenoh():
    got = rmw.entity_token(
        "MP", 0, TALKER_ZID, 0, 10, "talker", "/chatter", "std_msgs/msg/String", rmw.Qos(depth=7)
    )
    assert got == TALKER_PUB
    assert rmw.node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == LISTENER_NODE
    ns = rmw.entity_token(
        "MS",
        5,
        "ab",
        0,
        3,
        "vgf_bridge",
        "/d1/pose",
        "geometry_msgs/msg/PoseStamped",
        rmw.Qos(),
        namespace="/d1",
    )
    assert ns.split("/")[:10] == ["@ros2_lv", "5", "ab", "0", "3", "MS", "%", "%d1", "vgf_bridge", "%d1%pose"]
    for token in (TALKER_PUB, LISTENER_NODE, ns):
        assert zenoh.KeyExpr(token)  # every token is a valid key expression (no empty chunk, no //)


def test_tokens_parse_back():
    t = rmw.parse_token(TALKER_PUB)
    assert (t.kind, t.node_name, t.topic, t.typename, t.qos) == (
        "MP", "talker", "/chatter", "std_msgs/msg/String", rmw.Qos(depth=7)
    )  # fmt: skip
    n = rmw.parse_token(LISTENER_NODE)
    assert (n.kind, n.namespace, n.enclave, n.node_name, n.topic) == ("NN", "/", "/", "listener", None)
    for bad in (
        "@ros2_lv/0/z/0/0/XX/%/%/n",
        "vgf/alive/x",
        TALKER_PUB + "/extra",
        LISTENER_NODE.replace("/0/NN", "/0/MP"),
    ):
        with pytest.raises(ValueError):
            rmw.parse_token(bad)


def test_qos_chunks_leave_defaults_empty():
    assert rmw.qos_to_keyexpr(rmw.Qos()) == "::,10:,:,:,,"
    assert rmw.qos_to_keyexpr(rmw.Qos(depth=rmw.DEFAULT_DEPTH)) == "::,:,:,:,,"
    latched = rmw.Qos(durability="transient_local", depth=1)
    assert rmw.qos_to_keyexpr(latched) == ":1:,1:,:,:,,"
    assert (
        rmw.qos_to_keyexpr(rmw.Qos(reliability="best_effort", history="keep_all", depth=5)) == "2::2,5:,:,:,,"
    )
    for q in (rmw.Qos(), latched, rmw.Qos(reliability="best_effort", depth=3)):
        assert rmw.qos_from_keyexpr(rmw.qos_to_keyexpr(q)) == q
    with pytest.raises(ValueError):
        rmw.Qos(durability="forever")


def test_attachment_is_zenoh_ext_serialization_of_seq_time_gid():
    gid = bytes((i * 7) % 256 for i in range(16))
    att = rmw.attachment(42, 1_793_854_588_123_456_789, gid)
    assert len(att) == rmw.ATTACHMENT_SIZE == 33
    assert att.hex() == "2a0000000000000015a5cd5f3e0de5181000070e151c232a31383f464d545b6269"
    seq, ts, g = z_deserialize(tuple[Int64, Int64, list[UInt8]], zenoh.ZBytes(att))
    assert (seq, ts, bytes(g)) == (42, 1_793_854_588_123_456_789, gid)
    ref = z_serialize((Int64(42), Int64(1_793_854_588_123_456_789), [UInt8(b) for b in gid])).to_bytes()
    assert att == ref
    back = rmw.parse_attachment(att)
    assert (back.sequence_number, back.source_timestamp_ns, back.gid) == (42, 1_793_854_588_123_456_789, gid)
    with pytest.raises(ValueError):
        rmw.parse_attachment(att[:-1])
    with pytest.raises(ValueError):
        rmw.attachment(1, 2, b"short")


def test_gids_differ_per_entity():
    a = rmw.entity_gid(TALKER_PUB)
    b = rmw.entity_gid(TALKER_PUB.replace("/0/10/", "/0/11/"))
    assert len(a) == len(b) == rmw.GID_SIZE and a != b
