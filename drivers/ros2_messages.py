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

Times: ``builtin_interfaces/Time`` is ``sec`` (int32) + ``nanosec`` (uint32, < 1e9);
:func:`stamp_seconds` turns it into float seconds on the publisher's clock (ROS time,
normally the UNIX epoch), which is what the HAL samples carry.
"""

from __future__ import annotations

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
    """``encode_joint_state`` for a publisher of fixed joint names, once per control cycle:
    one rosbags message object kept and updated, so each cycle costs the serialisation only."""

    def __init__(self, names, *, frame_id: str = ""):
        t = _types()
        empty = np.zeros(0)
        self._msg = t[JOINT_STATE](
            header=_header(0.0, frame_id),
            name=list(names),
            position=np.zeros(len(names)),
            velocity=empty,
            effort=empty,
        )

    def encode(self, stamp: float, position) -> bytes:
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_parts(stamp)
        msg.position = np.asarray(position, dtype=np.float64)
        return _serialize(msg, JOINT_STATE)


def decode_joint_state(data: bytes) -> JointStateMessage:
    """A JointState, checked: one position per name (velocity, effort empty or one per name)."""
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
    return JointStateMessage(
        sec, nanosec, msg.header.frame_id, tuple(msg.name), np.asarray(msg.position, np.float64)
    )


# -- std_msgs/msg/Float64MultiArray -----------------------------------------------------------
def encode_commands(values) -> bytes:
    """A forward_command_controller command: ``data`` in the controller's joint order, no layout.

    Refuses non-finite values (``ValueError``): only recent ros2_controllers drop them.
    """
    data = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(data)):
        raise ValueError("a command must be finite")
    t = _types()
    layout = t["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return _serialize(t[FLOAT64_MULTI_ARRAY](layout=layout, data=data), FLOAT64_MULTI_ARRAY)


def decode_commands(data: bytes) -> np.ndarray:
    msg = _decode(data, FLOAT64_MULTI_ARRAY)
    if msg.layout.data_offset != 0 or msg.layout.dim:
        raise MessageError("commands with a multi-dimensional layout")
    values = np.asarray(msg.data, dtype=np.float64)
    if values.size > MAX_JOINTS:
        raise MessageError(f"{values.size} command values")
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


class PoseStampedEncoder:
    """``encode_pose_stamped`` with one kept message object (see :class:`JointStateEncoder`)."""

    def __init__(self, *, frame_id: str):
        t = _types()
        self._msg = t[POSE_STAMPED](
            header=_header(0.0, frame_id),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )

    def encode(self, stamp: float, position, quaternion_xyzw) -> bytes:
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_parts(stamp)
        p, o = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = (float(v) for v in position)
        o.x, o.y, o.z, o.w = (float(v) for v in quaternion_xyzw)
        return _serialize(msg, POSE_STAMPED)


def decode_pose_stamped(data: bytes, *, unit_tolerance: float = 1e-3) -> PoseMessage:
    """A PoseStamped with a finite position and a unit quaternion (within ``unit_tolerance``)."""
    msg = _decode(data, POSE_STAMPED)
    p, o = msg.pose.position, msg.pose.orientation
    position = np.array([p.x, p.y, p.z], dtype=np.float64)
    q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(q))):
        raise MessageError("PoseStamped is not finite")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > unit_tolerance:
        raise MessageError(f"PoseStamped quaternion has norm {norm:.6g}, not 1")
    sec, nanosec = _time(msg.header.stamp)
    return PoseMessage(sec, nanosec, msg.header.frame_id, position, q / norm)
