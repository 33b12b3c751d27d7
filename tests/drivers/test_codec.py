"""The wire formats: the Zenoh codec and the CAN frames, round trips and fuzzing.

The fuzz tests feed random, truncated and bit-flipped payloads to the decoders and to
the drivers' receive handlers (with a client activated, so motion is possible) and
check that every one is rejected and counted, nothing raises, and nothing moves.
"""

from __future__ import annotations

import re

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinlearn.drivers import codec
from kinlearn.drivers.can_protocol import (
    COMMAND_BASE,
    ENABLE_ID,
    CanProtocol,
    bus_load,
    classic_frame_bits,
    crc8,
    newer,
)
from kinlearn.drivers.codec import CodecError, Flag, Kind

DOF = 7
THETA = np.linspace(-1.0, 1.0, DOF)
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def test_state_round_trip():
    payload = codec.state(
        5, 1.25, THETA, flags=int(Flag.VALID | Flag.ACTIVE), tag=9, ack=4, key=KEY
    )
    msg = codec.decode(payload, dof=DOF)
    assert msg.kind is Kind.STATE and msg.seq == 5 and msg.t == 1.25
    assert msg.tag == 9 and msg.ref == 4 and msg.has(Flag.ACTIVE) and msg.has(Flag.SIGNED)
    np.testing.assert_array_equal(msg.values, THETA)
    assert len(payload) == codec.HEADER.size + 8 * DOF + 16 + codec.CRC.size == 116
    assert codec.signed_by(payload, KEY) and not codec.signed_by(payload, OTHER)
    unsigned = codec.state(5, 1.25, THETA, flags=0, tag=0, ack=0)
    assert len(unsigned) == 100 and not codec.signed_by(unsigned, KEY)


def test_command_control_reply_pose_round_trip():
    from kinlearn.drivers.session_keys import KeyPair, tag_of

    msg = codec.decode(codec.command(7, 2.0, THETA, tag=3, key=KEY, ref=6), dof=DOF)
    assert (msg.kind, msg.seq, msg.tag, msg.ref) == (Kind.COMMAND, 7, 3, 6)
    pair = KeyPair()
    msg = codec.decode(codec.activate(1, 0.0, public_key=pair.public))
    assert msg.kind is Kind.CONTROL and msg.has(Flag.ACTIVATE) and msg.key == pair.public
    assert msg.tag == tag_of(pair.public) and not msg.has(Flag.SIGNED)
    msg = codec.decode(codec.deactivate(2, 0.0, tag=3, key=KEY))
    assert msg.has(Flag.DEACTIVATE) and msg.has(Flag.SIGNED) and msg.key is None
    granted = codec.reply(0.0, tag=3, ref=1, granted=True, public_key=pair.public, key=KEY)
    msg = codec.decode(granted)
    assert msg.kind is Kind.REPLY and msg.has(Flag.GRANTED) and msg.key == pair.public
    assert codec.signed_by(granted, KEY)
    assert codec.decode(codec.reply(0.0, tag=3, ref=1, granted=False)).has(Flag.REFUSED)
    R = np.eye(3)[[1, 0, 2]]
    msg = codec.decode(codec.pose(2, 0.5, [1, 2, 3], R, valid=True))
    p, R2 = codec.pose_parts(msg)
    np.testing.assert_array_equal(p, [1, 2, 3])
    np.testing.assert_array_equal(R2, R)


def test_session_keys_agree_and_differ_per_activation():
    from kinlearn.drivers.session_keys import KeyPair, tag_of

    client, driver = KeyPair(), KeyPair()
    a = client.session(driver.public, client_side=True)
    b = driver.session(client.public, client_side=False)
    assert a == b and a.tag == tag_of(client.public) != 0
    assert a.client_to_driver != a.driver_to_client  # one key per direction
    again = KeyPair().session(client.public, client_side=False)  # a new driver key pair
    assert again.tag == a.tag and again.client_to_driver != a.client_to_driver
    with pytest.raises(ValueError):
        driver.session(bytes(32), client_side=False)  # a small-order point: refused


def _recrc(data: bytes) -> bytes:
    """What a forger without the key can do: edit a message and fix its CRC."""
    import zlib

    body = data[: -codec.CRC.size]
    return body + codec.CRC.pack(zlib.crc32(body))


def test_rejections_name_the_problem():
    good = codec.command(1, 0.0, THETA, tag=3, key=KEY)
    with pytest.raises(CodecError, match="expected 7"):
        codec.decode(codec.command(1, 0.0, THETA[:6], tag=3, key=KEY), dof=DOF)
    with pytest.raises(CodecError, match="NaN"):
        codec.decode(codec.command(1, 0.0, [np.nan] * DOF, tag=3, key=KEY), dof=DOF)
    with pytest.raises(CodecError, match="version"):
        bad = bytearray(good)
        bad[2] = 1  # a version-1 sender
        codec.decode(bytes(bad), dof=DOF)
    with pytest.raises(CodecError, match="CRC"):
        bad = bytearray(good)
        bad[50] ^= 1
        codec.decode(bytes(bad), dof=DOF)
    # an unsigned command, a signed activation, an unsigned deactivation: refused
    unsigned = bytearray(codec.state(1, 0.0, THETA, flags=0, tag=3, ack=0))
    unsigned[3] = int(Kind.COMMAND)
    with pytest.raises(CodecError, match="unsigned command"):
        codec.decode(_recrc(bytes(unsigned)), dof=DOF)
    deact = bytearray(codec.deactivate(1, 0.0, tag=3, key=KEY))
    deact[4:6] = int(Flag.ACTIVATE | Flag.SIGNED).to_bytes(2, "little")
    with pytest.raises(CodecError, match="values|signed"):
        codec.decode(_recrc(bytes(deact)))
    act = bytearray(codec.activate(1, 0.0, public_key=bytes(range(32))))
    act[16] ^= 1  # the tag no longer names the key
    with pytest.raises(CodecError, match="tag"):
        codec.decode(_recrc(bytes(act)))
    # a NaN state is legal (a dropped measurement), a NaN command is not
    codec.decode(codec.state(1, 0.0, [np.nan] * DOF, flags=0, tag=0, ack=0), dof=DOF)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 8 * (40 + 8 * DOF) - 1))
def test_a_forger_without_the_key_fails_the_mac(bit):
    """Any edit to a signed command (CRC fixed up) decodes but does not verify."""
    good = codec.command(3, 1.0, THETA, tag=11, key=KEY, ref=2)
    edited = bytearray(good)
    edited[bit // 8] ^= 1 << (bit % 8)
    edited = _recrc(bytes(edited))
    try:
        codec.decode_header(edited, dof=DOF)
    except CodecError:
        return  # a structural field: refused before the MAC
    assert not codec.signed_by(edited, KEY)


def test_description_round_trip_and_garbage():
    from kinlearn.hal.registry import load_robot_config

    d = load_robot_config("iiwa14").robot_description()
    d2, driver = codec.decode_description(codec.encode_description(d, driver={"watchdog": 0.2}))
    assert d2.identity() == d.identity() and driver["watchdog"] == 0.2
    for junk in (b"", b"{}", b"\xff\xfe", b'{"schema": "kinlearn.driver.description"}'):
        with pytest.raises(CodecError):
            codec.decode_description(junk)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_random_payloads_are_rejected(data):
    try:
        msg = codec.decode(data, dof=DOF)
    except CodecError:
        return
    # Valid by chance (needs magic, version, length and CRC): then it must be well formed.
    assert msg.values.shape[0] in (0, DOF, 12)


@given(st.binary(max_size=200))
def test_fuzz_header_check_is_decode_without_the_values(data):
    """decode_header (the client's receive-thread path) refuses what decode refuses,
    but for the checks on the values themselves (finite command values, activation tag)."""
    try:
        head = codec.decode_header(data, dof=DOF)
    except CodecError as err:
        with pytest.raises(CodecError, match=re.escape(str(err))):
            codec.decode(data, dof=DOF)
        return
    try:
        msg = codec.decode(data, dof=DOF)
    except CodecError as err:
        assert "NaN" in str(err) or "tag" in str(err)
        return
    assert (msg.kind, msg.flags, msg.seq, msg.tag, msg.ref) == (
        head.kind,
        head.flags,
        head.seq,
        head.tag,
        head.ref,
    )


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 2**64 - 1),
    st.integers(0, 2**64 - 1),
    st.floats(allow_nan=False, allow_infinity=False),
    st.lists(st.floats(-10, 10), min_size=DOF, max_size=DOF),
)
def test_prepared_command_is_the_encoded_command(seq, ref, t, theta):
    prepared = codec.PreparedCommand(theta, tag=77, key=KEY)
    want = codec.command(seq, t, theta, tag=77, key=KEY, ref=ref)
    assert prepared.finish(seq, t, ref) == want
    # reusable: a second finish overwrites every patched field
    assert prepared.finish(1, 0.5, 2) == codec.command(1, 0.5, theta, tag=77, key=KEY, ref=2)
    h = codec.decode_header(prepared.finish(seq, t, ref), dof=DOF)
    assert (h.kind, h.seq, h.ref, h.tag) == (Kind.COMMAND, seq, ref, 77)
    assert codec.signed_by(want, KEY)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 115), st.integers(0, 8 * 116 - 1))
def test_fuzz_truncation_and_bit_flips(cut, bit):
    good = codec.command(3, 1.0, THETA, tag=11, key=KEY, ref=2)
    with pytest.raises(CodecError):
        codec.decode(good[:cut], dof=DOF)
    flipped = bytearray(good)
    flipped[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(CodecError):
        codec.decode(bytes(flipped), dof=DOF)


def test_sequence_window_is_not_poisoned_by_one_forged_number():
    from kinlearn.drivers.sequence_window import SequenceWindow, Verdict

    w = SequenceWindow(period=0.005)
    t = 0.0
    assert w.offer(100, t) is Verdict.ACCEPT
    assert w.offer(2**62, t + 0.005) is Verdict.JUMP  # a forged huge number: refused
    assert w.offer(101, t + 0.005) is Verdict.ACCEPT  # the real stream goes on
    assert w.offer(101, t + 0.006) is Verdict.STALE
    assert w.offer(150, t + 0.2) is Verdict.ACCEPT  # 0.2 s later, 49 ahead: plausible
    # a forged number inside the window gets through once; the real stream takes over
    # again after 3 consecutive numbers instead of looking stale for good
    assert w.offer(158, t + 0.2) is Verdict.ACCEPT
    verdicts = [w.offer(151 + i, t + 0.2) for i in range(3)]
    assert verdicts == [Verdict.STALE, Verdict.STALE, Verdict.RESYNC] and w.last == 153
    # a restarted sender (numbers from 1 again) is followed after 3 of them
    assert [w.offer(i, t + 0.3).name for i in (1, 2, 3)] == ["STALE", "STALE", "RESYNC"]


# -- CAN frames ---------------------------------------------------------------------
PROTO = CanProtocol()


def test_can_frames_round_trip():
    f = PROTO.decode(PROTO.encode_command(3, -1.234567, counter=5, master=9, ref=2))
    assert (f.name, f.node, f.fields["Counter"], f.fields["MasterId"]) == ("Command", 3, 5, 9)
    assert PROTO.position(f.fields["Position"]) == pytest.approx(-1.234567, abs=1e-6)
    f = PROTO.decode(PROTO.encode_status(7, 0.5, counter=300, state=9, ack=4))
    assert (f.node, f.fields["Counter"], f.fields["State"]) == (7, 300 % 256, 9)
    f = PROTO.decode(PROTO.encode_sync(12345, 3.14159))
    assert PROTO.time(f.fields["Time"]) == pytest.approx(3.14159, abs=1e-5)
    f = PROTO.decode(PROTO.encode_enable(0, master=3, enable=True))
    assert (f.name, f.node, f.fields["Command"]) == ("Enable", 0, 1)
    f = PROTO.decode(PROTO.encode_heartbeat(2, nmt=5, owner=3, rejected=300, malformed=1))
    assert (f.node, f.fields["Owner"], f.fields["Rejected"]) == (2, 3, 300 % 256)


def test_can_crc_covers_the_frame_id():
    msg = PROTO.encode_command(3, 0.1, counter=1, master=9, ref=0)
    moved = can.Message(arbitration_id=COMMAND_BASE + 4, data=msg.data, is_extended_id=False)
    with pytest.raises(CodecError, match="CRC"):
        PROTO.decode(moved)
    assert crc8(ENABLE_ID, b"\x01\x00\x03") != crc8(ENABLE_ID + 1, b"\x01\x00\x03")


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=1, max_size=7),
    st.integers(0, 10_000),
    st.integers(0, 10_000),
    st.integers(1, 255),
)
def test_prepared_can_commands_are_the_encoded_frames(theta, counter, ref, master):
    nodes = list(range(1, len(theta) + 1))
    prepared = PROTO.prepare_commands(nodes, theta, master=master)
    for _ in range(2):  # reusable
        got = prepared.finish(counter, ref)
        want = [
            PROTO.encode_command(n, float(v), counter=counter & 0xFF, master=master, ref=ref)
            for n, v in zip(nodes, theta, strict=True)
        ]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, bytes(m.data)) for m in want
        ]
        assert all(PROTO.decode(m).fields["Ref"] == ref & 0xFF for m in got)
        counter += 1


def test_prepared_can_commands_refuse_what_encode_refuses():
    with pytest.raises(ValueError, match="not finite"):
        PROTO.prepare_commands([1, 2], [0.0, float("nan")], master=3)
    with pytest.raises(ValueError, match="outside"):
        PROTO.prepare_commands([1], [1e4], master=3)


def test_rolling_counter():
    assert newer(1, None) and newer(1, 0) and newer(0, 255) and newer(127, 0)
    assert not newer(0, 0) and not newer(255, 0) and not newer(128, 0)


def test_bus_load_figures():
    assert classic_frame_bits(8) == 135
    slow = bus_load(7, 200.0)
    fast = bus_load(7, 1000.0)
    fd = bus_load(7, 1000.0, fd=True, data_bitrate=5e6)
    print(slow.summary(), fast.summary(), fd.summary(), sep="\n")
    assert 0.3 < slow.load < 0.5  # the chosen rate fits classic CAN
    assert fast.load > 1.0  # 1 kHz does not
    assert fd.load < fast.load


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_fuzz_random_can_frames(frame_id, data, remote):
    msg = can.Message(
        arbitration_id=frame_id, data=data, is_extended_id=False, is_remote_frame=remote
    )
    try:
        frame = PROTO.decode(msg)
    except CodecError:
        return
    assert not remote and len(data) == {"Enable": 4, "Heartbeat": 4}.get(frame.name, 8)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 7), st.integers(0, 63))
def test_fuzz_truncated_and_flipped_can_commands(cut, bit):
    good = PROTO.encode_command(2, 0.3, counter=4, master=5, ref=1)
    short = can.Message(arbitration_id=good.arbitration_id, data=good.data[:cut])
    with pytest.raises(CodecError):
        PROTO.decode(short)
    flipped = bytearray(good.data)
    flipped[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(CodecError):
        PROTO.decode(can.Message(arbitration_id=good.arbitration_id, data=bytes(flipped)))


# -- fuzz into the drivers: rejected, counted, no motion ------------------------------
class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes):
        self.payload = _Payload(data)


@pytest.fixture(scope="module")
def served_robot():
    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.hal.registry import open_robot

    handle = open_robot("iiwa14")
    server = JointServer(handle.robot, handle.sensor, watchdog=60.0)
    assert server.activate(client=42)
    yield server
    server.close()


def _fuzz_inputs():
    good = codec.command(10**6, 0.0, THETA * 0.01, tag=42, key=KEY)
    return st.one_of(
        st.binary(max_size=140),
        st.integers(0, len(good) - 1).map(lambda n: good[:n]),
        st.integers(0, 8 * len(good) - 1).map(
            lambda b: bytes(x ^ (1 << (b % 8)) if i == b // 8 else x for i, x in enumerate(good))
        ),
        # edited and CRC fixed up (what a forger without the key can do)
        st.integers(0, 8 * (len(good) - 20) - 1).map(
            lambda b: _recrc(
                bytes(x ^ (1 << (b % 8)) if i == b // 8 else x for i, x in enumerate(good))
            )
        ),
    )


class _Query(_Sample):
    def __init__(self, data: bytes):
        super().__init__(data)
        self.key_expr = "kinlearn/iiwa14/control"
        self.replies = []

    def reply(self, key, payload):
        self.replies.append(payload)


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(_fuzz_inputs())
def test_fuzz_zenoh_driver_handlers_do_not_move(served_robot, data):
    import threading

    from kinlearn.drivers.session_keys import SessionKeys
    from kinlearn.drivers.zenoh_driver import ZenohDriver, _Session

    server = served_robot
    driver = ZenohDriver.__new__(ZenohDriver)  # the handlers only, no session
    driver.server, driver.dof = server, DOF
    driver._session_lock = threading.Lock()
    driver._current = _Session(SessionKeys(42, KEY, OTHER), bytes(32), last_command=10**6)
    counters = ("malformed", "stale", "rejected", "forged")
    before = sum(getattr(server.stats, c) for c in counters)
    hold = server._sent.copy()
    driver._on_command(_Sample(data))
    query = _Query(data)
    driver._on_control(query)
    server.step()
    after = sum(getattr(server.stats, c) for c in counters)
    assert after >= before + 1  # each bad payload was rejected and counted
    np.testing.assert_array_equal(server._sent, hold)  # and nothing moved
    assert server.owner_of(0) == 42
    assert not any(codec.decode(r).has(Flag.GRANTED) for r in query.replies)


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.one_of(st.integers(0x000, 0x7FF), st.sampled_from([0x080, 0x181, 0x187, 0x701])),
    st.binary(max_size=8),
)
def test_fuzz_can_driver_handler_does_not_move(served_robot, frame_id, data):
    """Random frames move nothing; one on the driver's own ids (an impostor) halts it."""
    from kinlearn.drivers.can_driver import CanDriver

    server = served_robot
    driver = CanDriver.__new__(CanDriver)  # the handler only, no bus
    driver.server, driver.proto = server, PROTO
    driver.node_ids = list(range(1, DOF + 1))
    driver.joint_of = {n: j for j, n in enumerate(driver.node_ids)}
    driver._last_counter, driver._ack = [None] * DOF, [0] * DOF
    driver._last_frame, driver._forgery = [b""] * DOF, [False] * DOF
    driver._send_heartbeat = lambda j: None
    hold = server._sent.copy()
    impostors = server.stats.impostors
    driver.handle(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    server.step()
    np.testing.assert_array_equal(server._sent, hold)
    if server.stats.impostors > impostors:
        own = {0x080} | {base + n for base in (0x180, 0x700) for n in driver.node_ids}
        assert frame_id in own and server.owner_of(0) == 0 and all(driver._forgery)
        assert server.activate(client=42)  # for the next example
    assert server.owner_of(0) == 42
