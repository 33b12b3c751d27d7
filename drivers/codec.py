"""The kinlearn driver wire format, version 1: the one module that encodes and decodes it.

Why a fixed binary layout and not a general serializer: every cyclic message is a
handful of float64 values, sent 200 to 1,000 times a second; ``struct`` packs one in
about a microsecond, the size is known in advance (so truncation is detected
exactly), and there is no schema compiler to install on the robot side. The rare,
structured messages (the description, the statistics) are UTF-8 JSON with a
``schema`` and ``version`` field.

Cyclic message (little endian)::

    offset size field
    0      2    magic   b"KL"
    2      1    version 1
    3      1    kind    1 state, 2 command, 3 control, 4 pose
    4      2    flags   kind-specific bits (below)
    6      2    n       number of float64 values that follow the header
    8      8    seq     sequence number of the sender, strictly increasing
    16     8    client  state: the activated client (0 = none); command/control: sender id
    24     8    ref     state: seq of the last command applied; command: seq of the state
                        it answers (for round-trip measurement); otherwise 0
    32     8    t       float64 timestamp, s, on the sender's monotonic clock
    40     8n   values  float64[n]
    40+8n  4    crc     CRC-32 (zlib) of bytes [0, 40+8n)

Kinds and values:

- ``state``   (driver → client) ``theta[dof]``; flags VALID, ACTIVE, WATCHDOG, FAULT.
- ``command`` (client → driver) ``theta[dof]`` target positions.
- ``control`` (client → driver) no values; flags ACTIVATE or DEACTIVATE.
- ``pose``    (tracker → client) position[3] (m) then the rotation matrix row by row
  [9]; flag VALID.

Decoding checks, in order: length, magic, version, kind, n against the length, CRC,
kind-specific value count, finite timestamp and (for commands and valid poses)
finite values. Any failure raises :class:`CodecError`; the caller counts it and
moves on. A receiver drops a message whose ``seq`` is not above the last one it
accepted from that sender (stale or out of order).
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

from kinlearn.errors import RuntimeFailure
from kinlearn.hal.description import RobotDescription

MAGIC = b"KL"
VERSION = 1
HEADER = struct.Struct("<2sBBHHQQQd")
CRC = struct.Struct("<I")
MAX_VALUES = 256
DESCRIPTION_SCHEMA = "kinlearn.driver.description"
STATS_SCHEMA = "kinlearn.driver.stats"


class CodecError(RuntimeFailure):
    """A payload that is not a valid kinlearn wire message (rejected and counted)."""


class Kind(enum.IntEnum):
    STATE = 1
    COMMAND = 2
    CONTROL = 3
    POSE = 4


class Flag(enum.IntFlag):
    VALID = 1  # state/pose: the measurement is good
    ACTIVE = 2  # state: the driver follows commands of ``client``
    WATCHDOG = 4  # state: the watchdog halted the robot since the last activation
    FAULT = 8  # state: the driver's robot raised; holding
    ACTIVATE = 16  # control
    DEACTIVATE = 32  # control


@dataclass(frozen=True, slots=True)
class Message:
    """One decoded cyclic message (see the module docstring for the fields)."""

    kind: Kind
    seq: int
    t: float
    values: np.ndarray
    flags: int = 0
    client: int = 0
    ref: int = 0

    def has(self, flag: Flag) -> bool:
        return bool(self.flags & flag)


def encode(message: Message) -> bytes:
    values = np.ascontiguousarray(message.values, dtype="<f8")
    n = values.size
    if n > MAX_VALUES:
        raise ValueError(f"{n} values exceed the maximum of {MAX_VALUES}")
    head = HEADER.pack(
        MAGIC,
        VERSION,
        int(message.kind),
        int(message.flags) & 0xFFFF,
        n,
        message.seq,
        message.client,
        message.ref,
        float(message.t),
    )
    body = head + values.tobytes()
    return body + CRC.pack(zlib.crc32(body))


_VALUE_COUNT = {Kind.CONTROL: 0, Kind.POSE: 12}


class Header(NamedTuple):
    """The fixed fields of a checked cyclic message (``decode_header``)."""

    kind: Kind
    flags: int
    n: int
    seq: int
    client: int
    ref: int
    t: float


def decode_header(data: bytes, *, dof: int | None = None) -> Header:
    """Check everything but the values and return the header, or raise :class:`CodecError`.

    The checks of :func:`decode` up to the timestamp (length, magic, version, kind,
    n against the length, CRC, value count, finite ``t``), without building the value
    array: the client's receive thread answers a state from its header alone.
    """
    if len(data) < HEADER.size + CRC.size:
        raise CodecError(f"truncated: {len(data)} bytes, the header alone is {HEADER.size}")
    magic, version, kind, flags, n, seq, client, ref, t = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise CodecError("bad magic")
    if version != VERSION:
        raise CodecError(f"unsupported wire version {version} (this side speaks {VERSION})")
    try:
        kind = Kind(kind)
    except ValueError:
        raise CodecError(f"unknown message kind {kind}") from None
    expected = HEADER.size + 8 * n + CRC.size
    if n > MAX_VALUES or len(data) != expected:
        raise CodecError(f"length {len(data)} does not match {n} values ({expected} bytes)")
    (crc,) = CRC.unpack_from(data, expected - CRC.size)
    if crc != zlib.crc32(memoryview(data)[: expected - CRC.size]):
        raise CodecError("CRC mismatch")
    want = _VALUE_COUNT.get(kind, dof)
    if want is not None and n != want:
        raise CodecError(f"{kind.name.lower()} carries {n} values, expected {want}")
    if not math.isfinite(t):
        raise CodecError("timestamp is not finite")
    return Header(kind, flags, n, seq, client, ref, t)


def decode(payload: bytes, *, dof: int | None = None) -> Message:
    """Decode one cyclic message or raise :class:`CodecError`.

    ``dof``: when given, state and command messages must carry exactly that many values.
    """
    data = bytes(payload)
    h = decode_header(data, dof=dof)
    kind, flags = h.kind, h.flags
    values = np.frombuffer(data, dtype="<f8", count=h.n, offset=HEADER.size).astype(np.float64)
    must_be_finite = kind is Kind.COMMAND or (kind is Kind.POSE and flags & Flag.VALID)
    if must_be_finite and not np.all(np.isfinite(values)):
        raise CodecError(f"{kind.name.lower()} contains NaN or inf")
    if kind is Kind.CONTROL and bool(flags & Flag.ACTIVATE) == bool(flags & Flag.DEACTIVATE):
        raise CodecError("control must set exactly one of ACTIVATE, DEACTIVATE")
    return Message(kind, h.seq, h.t, values, flags, h.client, h.ref)


# -- typed helpers ---------------------------------------------------------------
def state(seq: int, t: float, theta, *, flags: int, owner: int, ack: int) -> bytes:
    return encode(Message(Kind.STATE, seq, t, np.asarray(theta), flags, owner, ack))


def command(seq: int, t: float, theta, *, client: int, ref: int = 0) -> bytes:
    return encode(Message(Kind.COMMAND, seq, t, np.asarray(theta), 0, client, ref))


class PreparedCommand:
    """A command encoded ahead of time; :meth:`finish` fills in ``seq``, ``t`` and ``ref``.

    The client arms one before it waits for a state, so the receive thread only
    patches three header fields and the CRC (bytes 8, 24 and 32, see the layout above)
    before it publishes: the result is byte for byte ``command(seq, t, theta, …)``.
    """

    __slots__ = ("theta", "_body")

    def __init__(self, theta, *, client: int):
        self.theta = np.asarray(theta, dtype=np.float64)
        self._body = bytearray(command(0, 0.0, self.theta, client=client)[: -CRC.size])

    def finish(self, seq: int, t: float, ref: int) -> bytes:
        body = self._body
        _U64.pack_into(body, 8, seq)
        _U64.pack_into(body, 24, ref)
        _F64.pack_into(body, 32, t)
        return bytes(body) + CRC.pack(zlib.crc32(body))


_U64 = struct.Struct("<Q")
_F64 = struct.Struct("<d")


def control(seq: int, t: float, *, client: int, activate: bool) -> bytes:
    flag = Flag.ACTIVATE if activate else Flag.DEACTIVATE
    return encode(Message(Kind.CONTROL, seq, t, np.zeros(0), int(flag), client, 0))


def pose(seq: int, t: float, position, rotation, *, valid: bool) -> bytes:
    values = np.concatenate([np.asarray(position, float).ravel(), np.asarray(rotation).ravel()])
    return encode(Message(Kind.POSE, seq, t, values, int(Flag.VALID) if valid else 0))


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
