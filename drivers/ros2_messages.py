"""The three ROS 2 messages the ros2 backend speaks, as CDR through rosbags.

rosbags holds the standard message definitions of each distribution and computes their
RIHS01 type hashes (REP 2016); the three used here hash the same in Jazzy and Kilted::

    sensor_msgs/msg/JointState       RIHS01_a13ee3a3…   robot → kinlearn, names + positions
    std_msgs/msg/Float64MultiArray   RIHS01_1025ddc6…   kinlearn → forward_command_controller
    geometry_msgs/msg/PoseStamped    RIHS01_10f3786d…   tracker → kinlearn

A payload is CDR with its 4-byte encapsulation header (``00 01 00 00``: plain CDR,
little endian, as rmw_zenoh's fastcdr writes it; big endian ``00 00`` is read too).
Decoding never trusts the payload: a wrong header, a truncated or oversized body, array
lengths that disagree, a ``nanosec`` out of range or a non-unit quaternion raise
:class:`MessageError`, which the receivers count and drop.

Per-message cost: rosbags' serialiser and deserialiser take 20-120 µs a message in Python
(more on a loaded host), several times per 1 ms control cycle on both sides. A message of
a fixed shape (the same names, frame and array lengths each cycle) is therefore encoded
and decoded through a :class:`Template`: rosbags' own bytes for that shape, serialised
once with marker numbers, whose number fields ("holes": the stamp and the float64 arrays)
are patched or read in place. A payload is read through a template only when every byte
outside the holes equals rosbags' bytes for that shape (header, lengths, strings, padding);
any other payload goes through rosbags, whose decode then adds its shape's template. The
holes carry raw int32/uint32/float64 values, so reading them directly is what rosbags does.

Times: ``builtin_interfaces/Time`` is ``sec`` (int32) + ``nanosec`` (uint32, < 1e9);
:func:`stamp_seconds` turns it into float seconds on the publisher's clock (ROS time,
normally the UNIX epoch), which is what the HAL samples carry.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cache, lru_cache

import numpy as np

from kinlearn.drivers.ros2_wire import WireError

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
CDR_LE = b"\x00\x01\x00\x00"
CDR_BE = b"\x00\x00\x00\x00"
MAX_JOINTS = 1024


class MessageError(WireError):
    """A payload that is not a valid CDR message of the expected type."""


@lru_cache(maxsize=1)
def typestore():
    """rosbags' Jazzy message definitions (the three types here are identical in Kilted)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def prepare() -> None:
    """Load rosbags' definitions and this module's type hashes now (~0.4 s of CPU).

    Call it before a process goes real-time: under SCHED_FIFO, that much CPU without
    blocking trips the drivers' RLIMIT_RTTIME guard (kinlearn.drivers.realtime), which
    then drops every thread to normal scheduling for the rest of the run.
    """
    for msgtype in (JOINT_STATE, FLOAT64_MULTI_ARRAY, POSE_STAMPED):
        type_hash(msgtype)


@cache
def type_hash(msgtype: str) -> str:
    """``RIHS01_<sha256>`` of a message type, as rosbags computes it."""
    return typestore().hash_rihs01(msgtype)


def _types():
    return typestore().types


def _decode(data: bytes, msgtype: str):
    head = bytes(data[:4])
    if head not in (CDR_LE, CDR_BE):
        raise MessageError(f"{msgtype}: CDR header {head.hex()}, expected 00010000")
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except Exception as err:  # rosbags raises SerdeError, struct.error, ValueError, …
        raise MessageError(f"{msgtype}: {str(err).splitlines()[0]}") from None


def _time(t) -> tuple[int, int]:
    if not 0 <= t.nanosec < 1_000_000_000:
        raise MessageError(f"stamp nanosec {t.nanosec} outside [0, 1e9)")
    return int(t.sec), int(t.nanosec)


def stamp_seconds(sec: int, nanosec: int) -> float:
    return sec + nanosec * 1e-9


def stamp_parts(seconds: float) -> tuple[int, int]:
    """Float seconds → ``(sec, nanosec)`` with ``0 <= nanosec < 1e9``."""
    ns = int(round(seconds * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def _header(seconds: float, frame_id: str):
    t = _types()
    sec, nanosec = stamp_parts(seconds)
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def _serialize(message, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(message, msgtype))


# -- templates: rosbags' bytes for one message shape, numbers patched in place ----------------
_STAMP = struct.Struct("<iI")
_MARK_SEC, _MARK_NANOSEC = 0x3C5EC0DE, 0x1A2B3C4D  # marker stamp (valid: nanosec < 1e9)
_F8 = np.dtype("<f8")
_TEMPLATES_KEPT = 16  # decode templates per message type (shapes seen), newest kept


def _marks(n: int, field: int) -> np.ndarray:
    """``n`` marker float64 values for one field, unlike any other bytes of the message."""
    return 1.0 + np.random.default_rng(1000 + field).random(n)


def _find(blob: bytes, part: bytes, what: str) -> int:
    at = blob.find(part)
    if at < 0 or blob.find(part, at + 1) >= 0:
        raise RuntimeError(f"template: marker of {what} not found once in rosbags' bytes")
    return at


class Template:
    """rosbags' CDR bytes of a message of one shape, with the stamp and float64 arrays as holes.

    ``blob`` was serialised by rosbags with marker values; ``stamp`` is the offset of
    ``header.stamp`` (int32 sec, uint32 nanosec), ``arrays`` the ``(offset, length)`` of
    each float64 field in order. :meth:`fill` writes a payload, :meth:`matches` tells a
    payload of exactly this shape (every byte outside the holes equal to rosbags').
    """

    __slots__ = ("blob", "stamp", "arrays", "_fixed", "_spans", "_floats")

    def __init__(self, blob: bytes, stamp: int | None, arrays: list[tuple[int, int]]):
        self.blob = blob
        self.stamp = stamp
        self.arrays = arrays
        holes = [(o, 8 * n) for o, n in arrays if n]
        holes = sorted(holes + ([(stamp, 8)] if stamp is not None else []))
        fixed, pos = [], 0
        for offset, size in holes:
            if offset > pos:
                fixed.append((pos, offset, blob[pos:offset]))
            pos = offset + size
        if pos < len(blob):
            fixed.append((pos, len(blob), blob[pos:]))
        self._fixed = fixed
        self._spans = [(o, o + 8 * n) for o, n in arrays if n]
        self._floats = struct.Struct(f"<{sum(n for _, n in arrays)}d")

    @classmethod
    def of(cls, msgtype: str, message, stamp, arrays: list[np.ndarray]) -> Template:
        """From a rosbags ``message`` holding the marker stamp (a Time or None) and arrays."""
        blob = _serialize(message, msgtype)
        at = None
        if stamp is not None:
            at = _find(blob, _STAMP.pack(_MARK_SEC, _MARK_NANOSEC), f"{msgtype} stamp")
        spans = [
            (_find(blob, a.astype(_F8).tobytes(), f"{msgtype} array {i}") if a.size else 0, a.size)
            for i, a in enumerate(arrays)
        ]
        return cls(blob, at, spans)

    def matches(self, data: bytes) -> bool:
        return len(data) == len(self.blob) and all(data[a:b] == part for a, b, part in self._fixed)

    def fill(self, stamp: float | None, arrays) -> bytes:
        """A payload of this shape with ``stamp`` (s) and the float64 ``arrays`` (sizes checked)."""
        buf = bytearray(self.blob)
        if stamp is not None:
            _STAMP.pack_into(buf, self.stamp, *stamp_parts(stamp))
        for (offset, n), values in zip(self.arrays, arrays, strict=True):
            v = np.asarray(values, dtype=_F8).ravel()
            if v.size != n:
                raise ValueError(f"expected {n} values, got {v.size}")
            buf[offset : offset + 8 * n] = v.tobytes()
        return bytes(buf)

    def read(self, data: bytes) -> tuple[int | None, int | None, list[np.ndarray]]:
        """``(sec, nanosec, arrays)`` of a payload that :meth:`matches`."""
        sec = nanosec = None
        if self.stamp is not None:
            sec, nanosec = _STAMP.unpack_from(data, self.stamp)
        arrays = [np.frombuffer(data, _F8, n, offset).copy() for offset, n in self.arrays]
        return sec, nanosec, arrays

    def read_floats(self, data: bytes) -> tuple[int | None, int | None, tuple[float, ...]]:
        """``(sec, nanosec, floats)``: every array's values in one tuple (small messages:
        plain floats are checked faster than numpy arrays)."""
        sec = nanosec = None
        if self.stamp is not None:
            sec, nanosec = _STAMP.unpack_from(data, self.stamp)
        return sec, nanosec, self._floats.unpack(b"".join(data[a:b] for a, b in self._spans))


class _TemplateCache:
    """Decode templates by payload length (the shapes seen last), for one message type."""

    def __init__(self) -> None:
        self._by_size: dict[int, tuple[Template, object]] = {}

    def lookup(self, data: bytes):
        """``(template, extra)`` when ``data`` has a known shape, else None."""
        hit = self._by_size.get(len(data))
        if hit is not None and hit[0].matches(data):
            return hit
        return None

    def add(self, build, extra) -> None:
        """Keep ``build()``'s template (none if rosbags' bytes hide a marker: rare, harmless)."""
        try:
            template = build()
        except RuntimeError:
            return
        if len(self._by_size) >= _TEMPLATES_KEPT:
            self._by_size.pop(next(iter(self._by_size)))
        self._by_size[len(template.blob)] = (template, extra)


# -- sensor_msgs/msg/JointState ---------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class JointStateMessage:
    sec: int
    nanosec: int
    frame_id: str
    names: tuple[str, ...]
    position: np.ndarray

    @property
    def stamp(self) -> float:
        return stamp_seconds(self.sec, self.nanosec)


def _joint_state_template(frame_id: str, names, nv: int, ne: int) -> Template:
    t = _types()
    arrays = [_marks(len(names), 1), _marks(nv, 2), _marks(ne, 3)]
    stamp = t["builtin_interfaces/msg/Time"](sec=_MARK_SEC, nanosec=_MARK_NANOSEC)
    msg = t[JOINT_STATE](
        header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id),
        name=list(names),
        position=arrays[0],
        velocity=arrays[1],
        effort=arrays[2],
    )
    return Template.of(JOINT_STATE, msg, stamp, arrays)


_JOINT_STATES = _TemplateCache()


def encode_joint_state(
    stamp: float, names, position, *, velocity=(), effort=(), frame_id: str = ""
) -> bytes:
    t = _types()
    f8 = np.float64
    msg = t[JOINT_STATE](
        header=_header(stamp, frame_id),
        name=list(names),
        position=np.asarray(position, dtype=f8),
        velocity=np.asarray(velocity, dtype=f8),
        effort=np.asarray(effort, dtype=f8),
    )
    return _serialize(msg, JOINT_STATE)


class JointStateEncoder:
    """``encode_joint_state`` for a publisher of fixed joint names (positions only), once per
    control cycle: rosbags' bytes for that shape (a :class:`Template`) with the stamp and the
    positions patched in."""

    def __init__(self, names, *, frame_id: str = ""):
        self._template = _joint_state_template(frame_id, names, 0, 0)

    def encode(self, stamp: float, position) -> bytes:
        return self._template.fill(stamp, (position, (), ()))


def decode_joint_state(data: bytes) -> JointStateMessage:
    """A JointState, checked: one position per name (velocity, effort empty or one per name)."""
    hit = _JOINT_STATES.lookup(data)
    if hit is not None:
        template, (frame_id, names) = hit
        sec, nanosec, (position, _, _) = template.read(data)
        if not 0 <= nanosec < 1_000_000_000:
            raise MessageError(f"stamp nanosec {nanosec} outside [0, 1e9)")
        return JointStateMessage(sec, nanosec, frame_id, names, position)
    msg = _decode(data, JOINT_STATE)
    n = len(msg.name)
    if n > MAX_JOINTS:
        raise MessageError(f"JointState names {n} joints, more than {MAX_JOINTS}")
    if len(msg.position) != n:
        raise MessageError(f"JointState has {n} names and {len(msg.position)} positions")
    for field in ("velocity", "effort"):
        size = len(getattr(msg, field))
        if size not in (0, n):
            raise MessageError(f"JointState has {n} names and {size} {field} values")
    sec, nanosec = _time(msg.header.stamp)
    names = tuple(msg.name)
    frame_id = msg.header.frame_id
    if data[:4] == CDR_LE:  # this shape is read through its template from now on
        shape = (frame_id, names, len(msg.velocity), len(msg.effort))
        _JOINT_STATES.add(lambda: _joint_state_template(*shape), (frame_id, names))
    return JointStateMessage(sec, nanosec, frame_id, names, np.asarray(msg.position, np.float64))


# -- std_msgs/msg/Float64MultiArray -----------------------------------------------------------
def encode_commands(values) -> bytes:
    """A forward_command_controller command: ``data`` in the controller's joint order, no layout.

    Refuses non-finite values (``ValueError``): only recent ros2_controllers drop them.
    """
    data = np.asarray(values, dtype=np.float64).ravel()
    if not all(map(math.isfinite, data.tolist())):  # numpy's all(): µs more per command
        raise ValueError("a command must be finite")
    return _commands_template(data.size).fill(None, (data,))


@lru_cache(maxsize=64)
def _commands_template(n: int) -> Template:
    t = _types()
    layout = t["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    marks = _marks(n, 1)
    msg = t[FLOAT64_MULTI_ARRAY](layout=layout, data=marks)
    return Template.of(FLOAT64_MULTI_ARRAY, msg, None, [marks])


_COMMANDS = _TemplateCache()


def decode_commands(data: bytes) -> np.ndarray:
    hit = _COMMANDS.lookup(data)
    if hit is not None:
        return hit[0].read(data)[2][0]
    msg = _decode(data, FLOAT64_MULTI_ARRAY)
    if msg.layout.data_offset != 0 or msg.layout.dim:
        raise MessageError("commands with a multi-dimensional layout")
    values = np.asarray(msg.data, dtype=np.float64)
    if values.size > MAX_JOINTS:
        raise MessageError(f"{values.size} command values")
    if data[:4] == CDR_LE:
        _COMMANDS.add(lambda: _commands_template(values.size), None)
    return values


# -- geometry_msgs/msg/PoseStamped ------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class PoseMessage:
    sec: int
    nanosec: int
    frame_id: str
    position: np.ndarray  # (3,) m
    quaternion: np.ndarray  # (4,) x, y, z, w (ROS order), unit

    @property
    def stamp(self) -> float:
        return stamp_seconds(self.sec, self.nanosec)


def encode_pose_stamped(stamp: float, position, quaternion_xyzw, *, frame_id: str) -> bytes:
    t = _types()
    p = np.asarray(position, dtype=np.float64)
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    return _serialize(t[POSE_STAMPED](header=_header(stamp, frame_id), pose=pose), POSE_STAMPED)


@lru_cache(maxsize=16)
def _pose_template(frame_id: str) -> Template:
    t = _types()
    p, q = _marks(3, 1), _marks(4, 2)
    stamp = t["builtin_interfaces/msg/Time"](sec=_MARK_SEC, nanosec=_MARK_NANOSEC)
    msg = t[POSE_STAMPED](
        header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )
    # Point and Quaternion are float64 fields, not arrays: their markers are found the same way
    return Template.of(POSE_STAMPED, msg, stamp, [p, q])


_POSES = _TemplateCache()


class PoseStampedEncoder:
    """``encode_pose_stamped`` for one frame, once per cycle: rosbags' bytes for it (a
    :class:`Template`) with the stamp, position and orientation patched in."""

    def __init__(self, *, frame_id: str):
        self._template = _pose_template(frame_id)

    def encode(self, stamp: float, position, quaternion_xyzw) -> bytes:
        return self._template.fill(stamp, (position, quaternion_xyzw))


def decode_pose_stamped(data: bytes, *, unit_tolerance: float = 1e-3) -> PoseMessage:
    """A PoseStamped with a finite position and a unit quaternion (within ``unit_tolerance``)."""
    hit = _POSES.lookup(data)
    if hit is not None:
        sec, nanosec, values = hit[0].read_floats(data)
        return _checked_pose(sec, nanosec, hit[1], values, unit_tolerance)
    msg = _decode(data, POSE_STAMPED)
    p, o = msg.pose.position, msg.pose.orientation
    values = tuple(float(v) for v in (p.x, p.y, p.z, o.x, o.y, o.z, o.w))
    sec, nanosec = _time(msg.header.stamp)
    pose = _checked_pose(sec, nanosec, msg.header.frame_id, values, unit_tolerance)
    if data[:4] == CDR_LE:
        _POSES.add(lambda: _pose_template(pose.frame_id), pose.frame_id)
    return pose


def _checked_pose(sec, nanosec, frame_id, values, unit_tolerance) -> PoseMessage:
    """``values``: position x, y, z then quaternion x, y, z, w (plain floats: µs, not numpy's
    reductions, which take several µs each on the receive thread)."""
    if not 0 <= nanosec < 1_000_000_000:
        raise MessageError(f"stamp nanosec {nanosec} outside [0, 1e9)")
    if not all(map(math.isfinite, values)):
        raise MessageError("PoseStamped is not finite")
    norm = math.hypot(*values[3:])
    if abs(norm - 1.0) > unit_tolerance:
        raise MessageError(f"PoseStamped quaternion has norm {norm:.6g}, not 1")
    q = np.array(values[3:])
    q /= norm
    return PoseMessage(sec, nanosec, frame_id, np.array(values[:3]), q)
