"""ROS 2's wire format over Zenoh, as rmw_zenoh_cpp >= 0.2.4 writes it (Jazzy and Kilted).

Everything here is naming and framing; the messages themselves are CDR from rosbags
(:mod:`kinlearn.drivers.ros2_messages`). Sources: rmw_zenoh's ``docs/design.md`` and
``rmw_zenoh_cpp/src/detail/{liveliness_utils,attachment_helpers,qos}.cpp``.

- **Data key** of a topic::

      <domain_id>/<fully qualified name without leading/trailing '/'>/<dds type>/<type hash>
      0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3…

  The DDS type name of ``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``; the hash is the
  REP-2016 RIHS01 hash of the type description. A subscriber matches the exact key, so a
  wrong hash is silence, not an error.
- **Attachment** on every sample (33 bytes since rmw_zenoh_cpp 0.2.4; 0.2.0-0.2.3 used
  named fields and are not supported)::

      int64 LE  sequence number (from 1, per publisher)
      int64 LE  source timestamp, ns since the UNIX epoch
      uint8     GID length as a zenoh varint (always 16, one byte)
      16 bytes  publisher GID

  A sample without one is dropped by rmw_zenoh; a malformed one throws in the receiving
  node, so this module never produces one and rejects any other length.
- **Liveliness tokens** announce a node and each endpoint to the ROS graph
  (``ros2 node list`` / ``ros2 topic list``)::

      @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node>
      @ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/MP|MS/<enclave>/<namespace>/<node>/
          <topic>/<dds type>/<type hash>/<qos>

  with every ``/`` of a name written ``%`` (the root namespace ``/`` becomes ``%``).
  The QoS part leaves each field that equals rmw_zenoh's default empty
  (:func:`qos_keyexpr`). An entity's GID is the XXH3-128 hash of its token, low 64 bits
  first, both little endian.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import Literal, NamedTuple

import xxhash

from kinlearn.errors import RuntimeFailure

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")  # 33 bytes
_INT64_MAX = 2**63 - 1
_NAME = re.compile(r"^[A-Za-z_~{][A-Za-z0-9_/{}~]*$")
_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv)/([A-Za-z][A-Za-z0-9_]*)$")


class WireError(RuntimeFailure):
    """A sample that is not valid rmw_zenoh framing (rejected and counted, never raised)."""


# -- names and keys -----------------------------------------------------------------------
def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/JointState`` → ``sensor_msgs::msg::dds_::JointState_``."""
    m = _TYPE.match(msgtype)
    if not m:
        raise ValueError(f"{msgtype!r} is not a ROS 2 interface name (pkg/msg/Name)")
    pkg, kind, name = m.groups()
    return f"{pkg}::{kind}::dds_::{name}_"


def check_topic_name(name: str) -> str:
    """A fully qualified topic name (``/a/b``), or ``ValueError`` saying what is wrong."""
    if not name.startswith("/"):
        raise ValueError(f"topic {name!r} must be fully qualified (start with '/')")
    if name != "/" and name.endswith("/"):
        raise ValueError(f"topic {name!r} must not end with '/'")
    if "//" in name or not all(_NAME.match(part) for part in name[1:].split("/")):
        raise ValueError(f"topic {name!r} is not a valid ROS 2 name")
    return name


def check_node_name(name: str) -> str:
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", name):
        raise ValueError(f"node name {name!r} must be letters, digits and '_'")
    return name


def check_namespace(ns: str) -> str:
    if ns != "/":
        check_topic_name(ns)
    return ns


def mangle(name: str) -> str:
    """A name inside a liveliness token: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def topic_key(domain_id: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The Zenoh key expression samples of ``topic`` travel on."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


# -- QoS ------------------------------------------------------------------------------------
Reliability = Literal["reliable", "best_effort"]
History = Literal["keep_last", "keep_all"]
Durability = Literal["volatile"]

# rmw's enum values (rmw/types.h) and rmw_zenoh's defaults (qos.cpp).
_RELIABILITY = {"reliable": 1, "best_effort": 2}
_HISTORY = {"keep_last": 1, "keep_all": 2}
_DURABILITY = {"volatile": 2}
_DEFAULT_DEPTH = 42


@dataclass(frozen=True)
class Qos:
    """The QoS an endpoint announces. Durations (deadline, lifespan, lease) are infinite.

    Data flows between any QoS in Zenoh; the profile shows in ``ros2 topic info -v`` and
    decides the publisher's reliability and congestion control as rmw_zenoh does.
    """

    reliability: Reliability = "reliable"
    history: History = "keep_last"
    depth: int = 10
    durability: Durability = "volatile"


def qos_keyexpr(qos: Qos) -> str:
    """rmw_zenoh's compact QoS string: ``rel:dur:hist,depth:deadline:lifespan:liveliness``.

    A field equal to rmw_zenoh's default (reliable, volatile, keep_last, depth 42,
    infinite durations, automatic liveliness) is left empty, so the reliable depth-10
    profile reads ``::,10:,:,:,,`` and best effort depth 5 ``2::,5:,:,:,,``.
    """
    rel = "" if qos.reliability == "reliable" else str(_RELIABILITY[qos.reliability])
    dur = "" if qos.durability == "volatile" else str(_DURABILITY[qos.durability])
    hist = "" if qos.history == "keep_last" else str(_HISTORY[qos.history])
    depth = "" if qos.depth == _DEFAULT_DEPTH else str(int(qos.depth))
    return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


# -- liveliness tokens and GIDs ---------------------------------------------------------------
EntityKind = Literal["MP", "MS"]


@dataclass(frozen=True)
class NodeName:
    """Where a node sits in the ROS graph."""

    domain_id: int
    zid: str
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}"
        )

    def token(self) -> str:
        """The node's own (``NN``) liveliness token."""
        return self._prefix(self.node_id, "NN")

    def endpoint_token(
        self, kind: EntityKind, entity_id: int, topic: str, msgtype: str, type_hash: str, qos: Qos
    ) -> str:
        """A publisher's (``MP``) or subscription's (``MS``) liveliness token."""
        return (
            f"{self._prefix(entity_id, kind)}/{mangle(topic)}/{dds_type_name(msgtype)}/"
            f"{type_hash}/{qos_keyexpr(qos)}"
        )


def entity_gid(token: str) -> bytes:
    """rmw_zenoh's GID of an entity: XXH3-128 of its liveliness token, low 64 bits first."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


# -- attachment -------------------------------------------------------------------------------
class Attachment(NamedTuple):
    sequence_number: int
    source_timestamp: int  # ns since the UNIX epoch, on the publisher's clock
    gid: bytes


def encode_attachment(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """The 33-byte attachment; ``ValueError`` for anything rmw_zenoh could not read back."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"GID has {len(gid)} bytes, expected {GID_SIZE}")
    if not (0 < sequence_number <= _INT64_MAX and 0 <= source_timestamp <= _INT64_MAX):
        raise ValueError("sequence number or timestamp outside int64")
    return ATTACHMENT.pack(sequence_number, source_timestamp, GID_SIZE, gid)


def decode_attachment(data: bytes | None) -> Attachment:
    """Parse an attachment or raise :class:`WireError` (missing, wrong length, wrong GID size)."""
    if data is None:
        raise WireError("sample has no attachment")
    if len(data) != ATTACHMENT.size:
        raise WireError(f"attachment has {len(data)} bytes, expected {ATTACHMENT.size}")
    seq, stamp, size, gid = ATTACHMENT.unpack(data)
    if size != GID_SIZE:
        raise WireError(f"attachment GID length {size}, expected {GID_SIZE}")
    if seq <= 0:
        raise WireError(f"attachment sequence number {seq} (publishers count from 1)")
    return Attachment(seq, stamp, gid)
