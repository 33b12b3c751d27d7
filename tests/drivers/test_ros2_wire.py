"""The ros2 backend's wire format against fixed strings from rmw_zenoh's own docs and sources.

Sources (ros2/rmw_zenoh):

- ``docs/design.md`` at 2feea92b2e423b74ae2a4c0171c56ac851db45af: the key expressions and
  liveliness tokens of ``demo_nodes_cpp`` copied below verbatim, and the attachment layout
  ("8 bytes for the sequence number (int64_t), encoded as a little-endian; 8 bytes for the
  timestamp …; 1 byte for the length of the publisher GID (currently always 16); 16 bytes
  for the publisher GID");
- ``rmw_zenoh_cpp/CHANGELOG.rst`` at 3e3e370d4e29440ca367ec8465a247985f752656: 0.2.4
  "Change serialization format in attachment_helpers.cpp (#605)";
- ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` at 3411fdec149fe0c932f24d4d79ef908eb81d7482
  (QoS string, GID = XXH3-128 of the token, low 64 bits first) and ``qos.cpp`` at
  1322545421bb9f937c9e91bb0d1edceb2d52186f (defaults: reliable, volatile, keep_last, 42);
- ``rmw_zenoh_cpp/src/detail/cdr.cpp`` at d0ed920afebf008659ab02e4584eb2466cbba29b: fastcdr
  ``DDS_CDR``, default (little) endianness, i.e. the header ``00 01 00 00``.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.drivers import ros2_messages as msgs
from kinlearn.drivers.ros2_inbox import SequenceCheck
from kinlearn.drivers.ros2_wire import (
    Attachment,
    NodeName,
    Qos,
    WireError,
    decode_attachment,
    encode_attachment,
    entity_gid,
    qos_keyexpr,
    topic_key,
)

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


def test_type_hashes_from_rosbags():
    """rosbags computes the hashes rmw_zenoh puts in its keys (design.md's String; FACTS.md)."""
    assert msgs.type_hash("std_msgs/msg/String") == STRING_HASH
    assert msgs.type_hash(msgs.JOINT_STATE) == (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    )
    assert msgs.type_hash(msgs.FLOAT64_MULTI_ARRAY) == (
        "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f"
    )
    # the same definitions in Kilted
    from rosbags.typesys import Stores, get_typestore

    kilted = get_typestore(Stores.ROS2_KILTED)
    for t in (msgs.JOINT_STATE, msgs.FLOAT64_MULTI_ARRAY, msgs.POSE_STAMPED):
        assert kilted.hash_rihs01(t) == msgs.type_hash(t)


def test_topic_keys_match_design_md():
    assert topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert topic_key(
        2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH
    ) == ("2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH)
    # FACTS.md's JointState key
    assert topic_key(0, "/joint_states", msgs.JOINT_STATE, msgs.type_hash(msgs.JOINT_STATE)) == (
        "0/joint_states/sensor_msgs::msg::dds_::JointState_/"
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    )


def test_liveliness_tokens_match_design_md():
    listener = NodeName(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.endpoint_token(
        "MS", 10, "/chatter", "std_msgs/msg/String", STRING_HASH, Qos(depth=10)
    ) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,"
    )
    talker = NodeName(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    assert talker.endpoint_token(
        "MP", 10, "/chatter", "std_msgs/msg/String", STRING_HASH, Qos(depth=7)
    ) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,"
    )
    ns = NodeName(0, "ab", 3, "kinlearn", namespace="/lab/arm")
    assert ns.token() == "@ros2_lv/0/ab/3/3/NN/%/%lab%arm/kinlearn"


def test_qos_strings():
    """Fields equal to rmw_zenoh's defaults are left empty (qos.cpp, liveliness_utils.cpp)."""
    assert qos_keyexpr(Qos()) == "::,10:,:,:,,"
    assert qos_keyexpr(Qos(depth=42)) == "::,:,:,:,,"
    assert qos_keyexpr(Qos(reliability="best_effort", depth=5)) == "2::,5:,:,:,,"
    assert qos_keyexpr(Qos(history="keep_all", depth=1)) == "::2,1:,:,:,,"


def test_gid_is_xxh3_128_of_the_token_low_half_first():
    import xxhash

    token = (
        "@ros2_lv/0/ab/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,:,:,:,,"
    )
    digest = xxhash.xxh3_128_intdigest(token.encode())
    gid = entity_gid(token)
    assert len(gid) == 16
    assert int.from_bytes(gid[:8], "little") == digest & (2**64 - 1)  # low64
    assert int.from_bytes(gid[8:], "little") == digest >> 64  # high64


def test_attachment_bytes():
    """33 bytes: seq, ns timestamp (int64 LE), varint 16, the GID (design.md's layout)."""
    gid = bytes(range(16))
    data = encode_attachment(1, 1_700_000_000_123_456_789, gid)
    expected = bytes.fromhex(
        "0100000000000000"  # sequence number 1
        "15cd853dfe9c9717"  # 1_700_000_000_123_456_789 ns = 0x17979cfe3d85cd15
        "10"  # GID length 16 (a one-byte zenoh varint)
        "000102030405060708090a0b0c0d0e0f"
    )
    assert data == expected and len(data) == 33
    # zenoh's own serializer (what zenoh-cpp's ext::Serializer writes) agrees
    from zenoh import ext

    assert (
        ext.z_serialize((ext.Int64(1), ext.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
        == data
    )
    assert decode_attachment(data) == Attachment(1, 1_700_000_000_123_456_789, gid)
    for bad in (None, b"", data[:-1], data + b"\x00", data[:16] + b"\x18" + data[17:]):
        with pytest.raises(WireError):
            decode_attachment(bad)
    with pytest.raises(WireError, match="sequence number 0"):
        decode_attachment(encode_attachment(1, 0, gid)[:0] + bytes(8) + data[8:])
    with pytest.raises(ValueError):
        encode_attachment(0, 1, gid)  # publishers count from 1
    with pytest.raises(ValueError):
        encode_attachment(1, 1, gid[:8])


# A JointState (stamp 1234.567 s, frame "", names joint1 joint2, positions 0.5 -1.0, no
# velocity or effort) in CDR: header 00 01 00 00 (cdr.cpp), then XCDR1 little endian with
# each primitive aligned to its size from the end of the header. Written out by hand.
JOINT_STATE_CDR = bytes.fromhex(
    "00010000"  # encapsulation: CDR, little endian
    "d2040000"  # header.stamp.sec = 1234 (int32)
    "c0bbcb21"  # header.stamp.nanosec = 567000000 (uint32)
    "01000000"
    "00"
    "000000"  # frame_id = "" (length 1 with its NUL), pad to 4
    "02000000"  # name: 2 strings
    "07000000"
    "6a6f696e743100"
    "00"  # "joint1\0", pad
    "07000000"
    "6a6f696e743200"
    "00"  # "joint2\0", pad
    "02000000"  # position: 2 float64 (already 8-aligned)
    "000000000000e03f"  # 0.5
    "000000000000f0bf"  # -1.0
    "00000000"  # velocity: 0
    "00000000"  # effort: 0
)


def test_joint_state_cdr_bytes():
    data = msgs.encode_joint_state(1234.567, ["joint1", "joint2"], [0.5, -1.0])
    assert data == JOINT_STATE_CDR
    m = msgs.decode_joint_state(JOINT_STATE_CDR)
    assert (m.sec, m.nanosec, m.frame_id, m.names) == (1234, 567_000_000, "", ("joint1", "joint2"))
    np.testing.assert_array_equal(m.position, [0.5, -1.0])
    assert m.stamp == pytest.approx(1234.567, abs=1e-9)


def test_cycle_encoders_write_the_same_bytes():
    """The simulated arm's per-cycle encoders (one kept rosbags message) = the plain functions."""
    js = msgs.JointStateEncoder(["joint1", "joint2"])
    assert js.encode(1234.567, [0.5, -1.0]) == JOINT_STATE_CDR
    assert js.encode(2.0, [1.0, 2.0]) == msgs.encode_joint_state(2.0, ["joint1", "joint2"], [1, 2])
    pose = msgs.PoseStampedEncoder(frame_id="world")
    q = np.array([0.0, 0.6, 0.0, 0.8])
    assert pose.encode(5.5, [1, 2, 3], q) == msgs.encode_pose_stamped(
        5.5, [1, 2, 3], q, frame_id="world"
    )


def _rosbags(msgtype: str, **fields) -> bytes:
    """rosbags' own serialisation, for comparison with the templates."""
    t = msgs.typestore().types

    def build(name, value):
        return t[name](**value) if isinstance(value, dict) else value

    if msgtype == msgs.FLOAT64_MULTI_ARRAY:
        layout = t["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        msg = t[msgtype](layout=layout, data=np.asarray(fields["data"], np.float64))
    else:
        sec, nanosec = msgs.stamp_parts(fields.pop("stamp"))
        header = t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id=fields.pop("frame_id", ""),
        )
        if msgtype == msgs.POSE_STAMPED:
            p, q = fields["position"], fields["orientation"]
            pose = t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            )
            msg = t[msgtype](header=header, pose=pose)
        else:
            arrays = {
                k: np.asarray(fields.get(k, ()), np.float64)
                for k in ("position", "velocity", "effort")
            }
            msg = t[msgtype](header=header, name=list(fields["name"]), **arrays)
    return bytes(msgs.typestore().serialize_cdr(msg, msgtype))


def test_templates_write_and_read_rosbags_bytes():
    """The per-shape templates: byte for byte what rosbags writes, read back as rosbags reads."""
    rng = np.random.default_rng(7)
    names = [f"lbr_A{i}" for i in range(1, 8)]
    js = msgs.JointStateEncoder(names)
    pose = msgs.PoseStampedEncoder(frame_id="world")
    for _ in range(50):
        stamp = float(rng.uniform(0, 2e9))
        q = rng.normal(size=7) * 10.0 ** rng.integers(-300, 300, size=7)
        data = js.encode(stamp, q)
        assert data == _rosbags(msgs.JOINT_STATE, stamp=stamp, name=names, position=q)
        m = msgs.decode_joint_state(data)  # after the first: through the template
        assert m.names == tuple(names) and m.stamp == msgs.stamp_seconds(*msgs.stamp_parts(stamp))
        np.testing.assert_array_equal(m.position, q)
        cmd = msgs.encode_commands(q)
        assert cmd == _rosbags(msgs.FLOAT64_MULTI_ARRAY, data=q)
        np.testing.assert_array_equal(msgs.decode_commands(cmd), q)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        p = rng.normal(size=3)
        data = pose.encode(stamp, p, quat)
        ref = _rosbags(
            msgs.POSE_STAMPED, stamp=stamp, frame_id="world", position=p, orientation=quat
        )
        assert data == ref
        back = msgs.decode_pose_stamped(data)
        assert back.frame_id == "world" and back.sec == msgs.stamp_parts(stamp)[0]
        np.testing.assert_array_equal(back.position, p)
        np.testing.assert_allclose(back.quaternion, quat, rtol=1e-15)
    assert msgs._JOINT_STATES.lookup(data := js.encode(1.0, q)) is not None  # the fast path ran
    assert msgs._COMMANDS.lookup(msgs.encode_commands(q)) is not None
    assert msgs._POSES.lookup(pose.encode(1.0, p, quat)) is not None
    # a real joint_state_broadcaster's shape (velocity, effort) and another frame, read twice
    vel, eff = rng.normal(size=7), rng.normal(size=7)
    data = _rosbags(
        msgs.JOINT_STATE,
        stamp=3.25,
        frame_id="base",
        name=names,
        position=vel * 2,
        velocity=vel,
        effort=eff,
    )
    for _ in range(2):
        m = msgs.decode_joint_state(data)
        assert (m.frame_id, m.stamp) == ("base", 3.25)
        np.testing.assert_array_equal(m.position, vel * 2)
    # the same length with one name byte changed is another shape: read by rosbags, not the template
    other = data.replace(b"lbr_A3", b"lbr_B3")
    assert len(other) == len(data) and msgs.decode_joint_state(other).names[2] == "lbr_B3"
    # a stamp's nanosec out of range in a payload of a known shape is still refused
    bad = bytearray(js.encode(1.0, np.zeros(7)))
    bad[8:12] = (1_000_000_000).to_bytes(4, "little")
    with pytest.raises(msgs.MessageError, match="nanosec"):
        msgs.decode_joint_state(bytes(bad))
    # a non-unit quaternion in a known shape too
    with pytest.raises(msgs.MessageError, match="norm"):
        msgs.decode_pose_stamped(pose.encode(1.0, [0, 0, 0], [0, 0, 0, 2.0]))
    with pytest.raises(ValueError, match="expected 7 values"):
        js.encode(1.0, np.zeros(6))


def test_malformed_messages_are_refused():
    good = JOINT_STATE_CDR
    msgs.decode_joint_state(good)  # its shape's template is known: the bad ones must still fail
    bad = [
        b"",
        good[:3],
        b"\x00\x07\x00\x00" + good[4:],  # XCDR2 header
        good[:-1],  # truncated
        good + b"\x00" * 8,  # trailing bytes
        good[:48] + bytes.fromhex("03000000") + good[52:],  # 3 positions for 2 names
        good[:8] + bytes.fromhex("00ca9a3b") + good[12:],  # nanosec = 1e9
    ]
    for data in bad:
        with pytest.raises(msgs.MessageError):
            msgs.decode_joint_state(data)
    with pytest.raises(ValueError, match="finite"):
        msgs.encode_commands([0.0, float("nan")])
    np.testing.assert_array_equal(msgs.decode_commands(msgs.encode_commands([1.0, 2.0])), [1, 2])
    with pytest.raises(msgs.MessageError):
        msgs.decode_commands(good)
    # poses: finite, unit quaternion
    pose = msgs.encode_pose_stamped(5.0, [1, 2, 3], [0, 0, 0, 1], frame_id="world")
    p = msgs.decode_pose_stamped(pose)
    assert p.frame_id == "world" and p.stamp == 5.0
    for q in ([0, 0, 0, 2], [0, 0, 0, float("nan")]):
        with pytest.raises(msgs.MessageError):
            msgs.decode_pose_stamped(msgs.encode_pose_stamped(5.0, [1, 2, 3], q, frame_id="w"))


def test_forged_sequence_number_does_not_poison_the_check():
    """A huge number from a live publisher is refused and does not become the reference."""
    check = SequenceCheck(max_jump=100, resync=0.25)
    gid = b"g" * 16
    assert check.check(gid, 1, 0.0) is None
    assert check.check(gid, 2, 0.005) is None
    assert "jumps" in check.check(gid, 2**62, 0.006)  # forged
    assert check.check(gid, 3, 0.010) is None  # the genuine publisher goes on
    assert "not above" in check.check(gid, 3, 0.011)  # replayed
    assert check.check(gid, 50, 0.015) is None  # a few lost samples are fine
    assert check.check(b"h" * 16, 7, 0.016) is None  # another publisher counts on its own
    assert check.check(gid, 1, 1.0) is None  # after a silence: taken as it comes
