"""The kinlearn driver wire format, version 2: the one module that encodes and decodes it.

Why a fixed binary layout and not a general serializer: every cyclic message is a
handful of float64 values, sent 200 to 1,000 times a second; ``struct`` packs one in
about a microsecond, the size is known in advance (so truncation is detected
exactly), and there is no schema compiler to install on the robot side. The rare,
structured messages (the description, the statistics) are UTF-8 JSON with a
``schema`` and ``version`` field.

Cyclic message (little endian)::

    offset size field
    0      2    magic   b"KL"
    2      1    version 2
    3      1    kind    1 state, 2 command, 3 control, 4 pose, 5 reply
    4      2    flags   kind-specific bits (below); 0x8000 SIGNED: a MAC follows the body
    6      2    n       number of 8-byte words in the body
    8      8    seq     sequence number of the sender, strictly increasing
    16     8    tag     the session (``session_keys.tag_of`` of the client's public key):
                        state: the session it is signed for (0 = none); command/control:
                        the sender's; reply: the requester's
    24     8    ref     state: seq of the last command applied; command: seq of the state
                        it answers (for round-trip measurement); reply: seq of the control
                        it answers; otherwise 0
    32     8    t       float64 timestamp, s, on the sender's monotonic clock
    40     8n   body    float64[n] values, or a 32-byte X25519 public key (n = 4)
    40+8n  16   mac     only if SIGNED: keyed BLAKE2b-128 of bytes [0, 40+8n)
    ...    4    crc     CRC-32 (zlib) of every byte before it

Kinds, bodies and what must be signed (``session_keys``: one key per direction):

- ``state``   (driver → all) ``theta[dof]``; flags VALID, ACTIVE, WATCHDOG, FAULT. Signed
  with the driver→client key of the session in ``tag`` (the owner, or the last one);
  ACTIVE says that session still owns the robot. Unsigned while no client ever activated.
- ``command`` (client → driver) ``theta[dof]`` target positions. Always signed.
- ``control`` (client → driver, a query on the control key): ACTIVATE carries the
  client's public key (unsigned: there is no key yet; ``tag`` must be its tag);
  DEACTIVATE has no body and is signed.
- ``reply``   (driver → the querier) GRANTED or REFUSED; a granted activation carries the
  driver's public key and is signed with the new session's driver→client key.
- ``pose``    (tracker → client) position[3] (m) then the rotation matrix row by row
  [9]; flag VALID. The Zenoh driver signs it like the state (same session, same key);
  the CAN driver's tracker has no session and sends it unsigned.

Version 1 put the owner's client id, the only credential, in every state: any session
on the endpoint could deactivate or command as the owner. Version 2 sends no credential.

Decoding checks, in order: length, magic, version, kind, n against the length, CRC,
kind-specific body size and signing, the tag of an activation key, finite timestamp and
(for commands and valid poses) finite values. Any failure raises :class:`CodecError`; the
caller counts it and moves on. The MAC is checked by the receiver that holds the key
(:func:`signed_by`), then ``seq``: a message whose ``seq`` is not above the last one
accepted from that session is dropped (stale or replayed).
"""

from __future__ import annotations

import enum
import json
import math
import struct
import zlib
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from kinlearn.drivers.session_keys import MAC_SIZE, PUBLIC_KEY_SIZE, mac, mac_ok, tag_of
from kinlearn.errors import RuntimeFailure
from kinlearn.hal.description import RobotDescription

MAGIC = b"KL"
VERSION = 2
HEADER = struct.Struct("<2sBBHHQQQd")
CRC = struct.Struct("<I")
MAX_VALUES = 256
KEY_WORDS = PUBLIC_KEY_SIZE // 8
DESCRIPTION_SCHEMA = "kinlearn.driver.description"
STATS_SCHEMA = "kinlearn.driver.stats"


class CodecError(RuntimeFailure):
    """A payload that is not a valid kinlearn wire message (rejected and counted)."""


class Kind(enum.IntEnum):
    STATE = 1
    COMMAND = 2
    CONTROL = 3
    POSE = 4
    REPLY = 5


class Flag(enum.IntFlag):
    VALID = 1  # state/pose: the measurement is good
    ACTIVE = 2  # state: the session in ``tag`` owns the robot
    WATCHDOG = 4  # state: the watchdog halted the robot since the last activation
    FAULT = 8  # state: the driver's robot raised; holding
    ACTIVATE = 16  # control
    DEACTIVATE = 32  # control
    GRANTED = 64  # reply
    REFUSED = 128  # reply
    SIGNED = 0x8000  # any kind: a MAC follows the body


@dataclass(frozen=True, slots=True)
class Message:
    """One decoded cyclic message (see the module docstring for the fields)."""

    kind: Kind
    seq: int
    t: float
    values: np.ndarray  # float64 body (empty for key-carrying and empty messages)
    flags: int = 0
    tag: int = 0
    ref: int = 0
    key: bytes | None = None  # an X25519 public key (activate, granted reply)

    def has(self, flag: Flag) -> bool:
        return bool(self.flags & flag)


def _pack(kind, flags, seq, tag, ref, t, body: bytes, key: bytes | None) -> bytes:
    if len(body) % 8:
        raise ValueError("the body is a whole number of 8-byte words")
    n = len(body) // 8
    if n > MAX_VALUES:
        raise ValueError(f"{n} values exceed the maximum of {MAX_VALUES}")
    flags = (int(flags) & 0x7FFF) | (_SIGNED if key is not None else 0)
    head = HEADER.pack(MAGIC, VERSION, int(kind), flags, n, seq, tag, ref, float(t))
    data = head + body
    if key is not None:
        data += mac(key, data)
    return data + CRC.pack(zlib.crc32(data))


def encode(message: Message, *, key: bytes | None = None) -> bytes:
    """The wire bytes of ``message``; signed (MAC appended) when ``key`` is given."""
    if message.key is not None:
        body = bytes(message.key)
    else:
        body = np.ascontiguousarray(message.values, dtype="<f8").tobytes()
    return _pack(
        message.kind, message.flags, message.seq, message.tag, message.ref, message.t, body, key
    )


class Header(NamedTuple):
    """The fixed fields of a checked cyclic message (``decode_header``)."""

    kind: Kind
    flags: int
    n: int
    seq: int
    tag: int
    ref: int
    t: float


# Plain ints on the receive path: IntFlag arithmetic costs about a µs an operation.
_SIGNED, _ACTIVATE, _DEACTIVATE = int(Flag.SIGNED), int(Flag.ACTIVATE), int(Flag.DEACTIVATE)
_GRANTED, _REFUSED = int(Flag.GRANTED), int(Flag.REFUSED)
_KINDS = {int(k): k for k in Kind}


def decode_header(data: bytes, *, dof: int | None = None) -> Header:
    """Check everything but the values and the MAC; return the header or raise CodecError.

    The checks of :func:`decode` up to the timestamp (length, magic, version, kind,
    n against the length, CRC, body size, signing rules, finite ``t``), without
    building the value array: the client's receive thread answers a state from its
    header alone (after :func:`signed_by`).
    """
    if len(data) < HEADER.size + CRC.size:
        raise CodecError(f"truncated: {len(data)} bytes, the header alone is {HEADER.size}")
    magic, version, kind, flags, n, seq, tag, ref, t = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise CodecError("bad magic")
    if version != VERSION:
        raise CodecError(f"unsupported wire version {version} (this side speaks {VERSION})")
    if kind not in _KINDS:
        raise CodecError(f"unknown message kind {kind}")
    kind = _KINDS[kind]
    signed = flags & _SIGNED
    expected = HEADER.size + 8 * n + (MAC_SIZE if signed else 0) + CRC.size
    if n > MAX_VALUES or len(data) != expected:
        raise CodecError(f"length {len(data)} does not match {n} values ({expected} bytes)")
    (crc,) = CRC.unpack_from(data, expected - CRC.size)
    if crc != zlib.crc32(memoryview(data)[: expected - CRC.size]):
        raise CodecError("CRC mismatch")
    if kind is Kind.STATE or kind is Kind.COMMAND:
        if dof is not None and n != dof:
            raise CodecError(f"{kind.name.lower()} carries {n} values, expected {dof}")
        if kind is Kind.COMMAND and not signed:
            raise CodecError("an unsigned command")
    elif kind is Kind.POSE:
        if n != 12:
            raise CodecError(f"pose carries {n} values, expected 12")
    elif kind is Kind.CONTROL:
        if bool(flags & _ACTIVATE) == bool(flags & _DEACTIVATE):
            raise CodecError("control must set exactly one of ACTIVATE, DEACTIVATE")
        if n != (KEY_WORDS if flags & _ACTIVATE else 0):
            raise CodecError(
                f"control carries {n} values, expected {KEY_WORDS if flags & _ACTIVATE else 0}"
            )
        if bool(flags & _DEACTIVATE) != bool(signed):
            raise CodecError("a deactivation is signed, an activation is not")
    else:  # REPLY
        if bool(flags & _GRANTED) == bool(flags & _REFUSED):
            raise CodecError("reply must set exactly one of GRANTED, REFUSED")
        if n not in ((KEY_WORDS, 0) if flags & _GRANTED else (0,)):
            raise CodecError(f"reply carries {n} values, expected {KEY_WORDS} or 0")
    if not math.isfinite(t):
        raise CodecError("timestamp is not finite")
    return Header(kind, flags, n, seq, tag, ref, t)


def signed_by(data: bytes, key: bytes) -> bool:
    """Whether checked message ``data`` carries a valid MAC under ``key`` (False if unsigned)."""
    (flags,) = _FLAGS.unpack_from(data, 4)
    if not flags & _SIGNED:
        return False
    end = len(data) - CRC.size
    view = memoryview(data)
    return mac_ok(key, view[: end - MAC_SIZE], view[end - MAC_SIZE : end])


def decode(payload: bytes, *, dof: int | None = None) -> Message:
    """Decode one cyclic message or raise :class:`CodecError` (the MAC is not checked here).

    ``dof``: when given, state and command messages must carry exactly that many values.
    """
    data = bytes(payload)
    h = decode_header(data, dof=dof)
    kind, flags = h.kind, h.flags
    if h.n == KEY_WORDS and kind in (Kind.CONTROL, Kind.REPLY):
        key = data[HEADER.size : HEADER.size + PUBLIC_KEY_SIZE]
        if kind is Kind.CONTROL and tag_of(key) != h.tag:
            raise CodecError("activation: the tag is not that of the key")
        return Message(kind, h.seq, h.t, np.zeros(0), flags, h.tag, h.ref, key)
    values = np.frombuffer(data, dtype="<f8", count=h.n, offset=HEADER.size).astype(np.float64)
    must_be_finite = kind is Kind.COMMAND or (kind is Kind.POSE and flags & Flag.VALID)
    if must_be_finite and not np.all(np.isfinite(values)):
        raise CodecError(f"{kind.name.lower()} contains NaN or inf")
    return Message(kind, h.seq, h.t, values, flags, h.tag, h.ref)


# -- typed helpers ---------------------------------------------------------------
def _f8(values) -> bytes:
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def state(seq: int, t: float, theta, *, flags: int, tag: int, ack: int, key=None) -> bytes:
    """A state for session ``tag`` (0: none), signed with its driver→client ``key``."""
    return _pack(Kind.STATE, flags, seq, tag, ack, t, _f8(theta), key)


def command(seq: int, t: float, theta, *, tag: int, key: bytes, ref: int = 0) -> bytes:
    return _pack(Kind.COMMAND, 0, seq, tag, ref, t, _f8(theta), key)


def activate(seq: int, t: float, *, public_key: bytes) -> bytes:
    """The activation request of the session whose public key is ``public_key``."""
    return _pack(
        Kind.CONTROL, Flag.ACTIVATE, seq, tag_of(public_key), 0, t, bytes(public_key), None
    )


def deactivate(seq: int, t: float, *, tag: int, key: bytes) -> bytes:
    return _pack(Kind.CONTROL, Flag.DEACTIVATE, seq, tag, 0, t, b"", key)


def reply(
    t: float, *, tag: int, ref: int, granted: bool, public_key: bytes | None = None, key=None
) -> bytes:
    """The driver's answer to control ``ref`` of session ``tag``."""
    flags = Flag.GRANTED if granted else Flag.REFUSED
    return _pack(Kind.REPLY, flags, 0, tag, ref, t, bytes(public_key or b""), key)


class PreparedCommand:
    """A command encoded ahead of time; :meth:`finish` fills in ``seq``, ``t`` and ``ref``.

    The client arms one before it waits for a state, so the receive thread only
    patches three header fields, the MAC and the CRC (bytes 8, 24 and 32, see the
    layout above) before it publishes: the result is byte for byte ``command(…)``.
    """

    __slots__ = ("theta", "_buf", "_view", "_key", "_end")

    def __init__(self, theta, *, tag: int, key: bytes):
        self.theta = np.asarray(theta, dtype=np.float64)
        self._key = key
        self._buf = bytearray(command(0, 0.0, self.theta, tag=tag, key=key))
        self._view = memoryview(self._buf)
        self._end = HEADER.size + 8 * self.theta.size  # where the MAC starts

    def finish(self, seq: int, t: float, ref: int) -> bytes:
        buf, view, end = self._buf, self._view, self._end
        _U64.pack_into(buf, 8, seq)
        _U64.pack_into(buf, 24, ref)
        _F64.pack_into(buf, 32, t)
        buf[end : end + MAC_SIZE] = mac(self._key, view[:end])
        CRC.pack_into(buf, end + MAC_SIZE, zlib.crc32(view[: end + MAC_SIZE]))
        return bytes(buf)


_U64 = struct.Struct("<Q")
_F64 = struct.Struct("<d")
_FLAGS = struct.Struct("<H")


def pose(seq: int, t: float, position, rotation, *, valid: bool, tag: int = 0, key=None) -> bytes:
    """A tracker pose; signed for session ``tag`` when ``key`` is given (as the state)."""
    values = np.concatenate([np.asarray(position, float).ravel(), np.asarray(rotation).ravel()])
    return _pack(Kind.POSE, Flag.VALID if valid else 0, seq, tag, 0, t, _f8(values), key)


def pose_parts(message: Message) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), rotation (3, 3))`` of a decoded pose message."""
    return message.values[:3].copy(), message.values[3:].reshape(3, 3).copy()


# -- JSON messages -----------------------------------------------------------------
def encode_description(description: RobotDescription, *, driver: dict) -> bytes:
    """The queryable's answer: the robot description plus the driver's settings."""
    doc = {
        "schema": DESCRIPTION_SCHEMA,
        "version": VERSION,
        "description": description.to_dict(),
        "identity": description.identity(),
        "driver": driver,
    }
    return json.dumps(doc).encode()


def decode_description(payload: bytes) -> tuple[RobotDescription, dict]:
    """``(description, driver settings)`` or :class:`CodecError`."""
    try:
        doc = json.loads(bytes(payload).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CodecError(f"description is not JSON: {err}") from None
    if not isinstance(doc, dict) or doc.get("schema") != DESCRIPTION_SCHEMA:
        raise CodecError("not a kinlearn driver description")
    if doc.get("version") != VERSION:
        raise CodecError(f"unsupported description version {doc.get('version')!r}")
    try:
        description = RobotDescription.from_dict(doc["description"])
    except (KeyError, TypeError, ValueError) as err:
        raise CodecError(f"invalid description: {err}") from None
    driver = doc.get("driver")
    return description, driver if isinstance(driver, dict) else {}


def encode_stats(stats: dict) -> bytes:
    return json.dumps({"schema": STATS_SCHEMA, "version": VERSION, **stats}).encode()


def decode_stats(payload: bytes) -> dict:
    try:
        doc = json.loads(bytes(payload).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CodecError(f"stats are not JSON: {err}") from None
    if not isinstance(doc, dict) or doc.get("schema") != STATS_SCHEMA:
        raise CodecError("not kinlearn driver stats")
    return doc
