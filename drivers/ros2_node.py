"""A ROS 2 participant on plain Zenoh: session, nodes, publishers and subscriptions.

One :class:`Ros2Session` is what rmw_zenoh calls a context (one Zenoh session); it holds
:class:`Ros2Node` s, each announced by a liveliness token, and their endpoints, each with
its own token, data key and GID (:mod:`kinlearn.drivers.ros2_wire`). A publisher puts
CDR payloads with the 33-byte attachment and its own sequence numbers; a subscription
hands its callback the payload and the parsed attachment, and counts (never raises)
samples whose attachment is missing or malformed.

Session modes (``Ros2Link.mode``):

- ``client`` (kinlearn's default): one connection, to the router; listens on nothing,
  no scouting of any kind. Everything passes the router, which is where TLS, user/password
  and access control are enforced for the whole ROS graph.
- ``peer``: what rmw_zenoh's own nodes do: connect to the router, listen on a loopback
  port the OS picks (``tcp/127.0.0.1:0``), gossip on, so the router introduces the peers
  and data flows directly between them (one router hop less each way). The listener then
  accepts connections from any local process that learns it: use auth + TLS there too.

Multicast scouting is off in both; non-loopback endpoints need ``allow_remote``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from kinlearn.drivers.ros2_messages import type_hash
from kinlearn.drivers.ros2_wire import (
    ATTACHMENT,
    GID_SIZE,
    Attachment,
    NodeName,
    Qos,
    WireError,
    check_namespace,
    check_node_name,
    check_topic_name,
    decode_attachment,
    entity_gid,
    mangle,
    topic_key,
)
from kinlearn.drivers.zenoh_config import LinkOptions, session_config
from kinlearn.drivers.zenoh_session import diagnose, zenoh_reason
from kinlearn.errors import ConfigError, LinkLostError

log = logging.getLogger(__name__)


class TopicQos(BaseModel):
    """A topic's QoS in a config (see :class:`~kinlearn.drivers.ros2_wire.Qos`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reliability: Literal["reliable", "best_effort"] = "reliable"
    history: Literal["keep_last", "keep_all"] = "keep_last"
    depth: int = Field(10, ge=1, le=10_000)
    durability: Literal["volatile"] = Field(
        "volatile", description="transient_local (a late-joiner cache) is not supported"
    )

    def qos(self) -> Qos:
        return Qos(self.reliability, self.history, self.depth, self.durability)


class Ros2Link(LinkOptions):
    """How a ROS 2 participant reaches the graph: the router's endpoint plus ROS settings."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    mode: Literal["client", "peer"] = Field(
        "client", description="client: all traffic via the router; peer: direct, as rmw_zenoh"
    )
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID")
    namespace: str = Field("/", description="namespace of this side's nodes")
    enclave: str = Field("/", description="SROS2 enclave named in the liveliness tokens")
    low_latency: bool = Field(
        True,
        description="zenoh's low-latency transport on this side's links; a link whose other "
        "end has it off (rmw_zenoh's default config) falls back to the queued transport",
    )

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str) -> str:
        return check_namespace(v)


class TrackerTopic(BaseModel):
    """A PoseStamped topic (e.g. vrpn_mocap's ``/vrpn_mocap/<body>/pose``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    topic: str = Field(description="geometry_msgs/msg/PoseStamped topic")
    qos: TopicQos = TopicQos(reliability="best_effort")  # vrpn_mocap publishes best effort
    frame_id: str = Field(
        "base",
        min_length=1,
        description="the frame the poses are in (PoseSample.frame; poses in another frame are "
        "refused): 'base' is the robot's base frame, else the tracker's own, e.g. "
        "vrpn_mocap's 'world'",
    )
    own_clock: bool = Field(
        False,
        description="a motion-capture system on its own clock and rate (vrpn_mocap: true), "
        "whose offset and latency kinlearn collect estimates; false: each pose is stamped "
        "with its control cycle's JointState stamp (the simulated arm's cycle tracker)",
    )
    node: str = "kinlearn_tracker"
    timeout: float = Field(0.25, gt=0, le=60, description="s without a pose → LinkLostError")

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        return check_topic_name(v)

    @field_validator("node")
    @classmethod
    def _node(cls, v: str) -> str:
        return check_node_name(v)


def ros2_session_config(
    link: Ros2Link, *, router: bool = False, access_control: str | None = None
) -> zenoh.Config:
    """The Zenoh config of a participant (or, ``router=True``, of a stand-in for rmw_zenohd,
    with zenoh's ``access_control`` section given as JSON5 text)."""
    c = session_config(link, listen=router, driver_acl=False)
    put = lambda key, value: c.insert_json5(key, json.dumps(value))  # noqa: E731
    if router:
        put("mode", "router")
        put("scouting/gossip/enabled", True)  # rmw_zenohd's default: introduce the peers
        if access_control is not None:
            try:
                c.insert_json5("access_control", access_control)
            except zenoh.ZError as err:
                raise ConfigError(f"invalid access_control: {err}", field="--acl") from None
        return c
    if link.mode == "peer":
        scheme = link.endpoint.split("/", 1)[0]
        if scheme == "tls" and (link.tls is None or link.tls.certificate is None):
            raise ConfigError(
                "peer mode over TLS listens too: give tls.certificate and tls.private_key",
                field="tls",
            )
        if scheme == "tls":
            session_config(link, listen=True)  # checks the certificate and key files
            c.insert_json5(
                "transport/link/tls/listen_certificate", json.dumps(str(link.tls.certificate))
            )
            c.insert_json5(
                "transport/link/tls/listen_private_key", json.dumps(str(link.tls.private_key))
            )
        # Other participants on this host connect here; remote ones go through the router.
        listen = f"{scheme}/127.0.0.1:0"
        put("mode", "peer")
        put("listen/endpoints", [listen])
        put("scouting/gossip/enabled", True)
    return c


def open_ros2_session(
    link: Ros2Link, *, router: bool = False, access_control: str | None = None
) -> zenoh.Session:
    """Open a participant's (or the router stand-in's) session; ``LinkLostError`` saying why
    when a participant cannot reach the router (nothing listening, TLS, credentials)."""
    # zenoh's own log is not initialised: it would print on stdout (drvsec's finding).
    config = ros2_session_config(link, router=router, access_control=access_control)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        if router:
            raise LinkLostError(f"cannot listen on {link.endpoint}: {zenoh_reason(err)}") from None
        raise LinkLostError(
            f"cannot reach the Zenoh router at {link.endpoint}: {diagnose(link)}"
        ) from None


class Ros2Publisher:
    """A ROS 2 publisher: CDR payloads with rmw_zenoh's attachment, sequence numbers from 1."""

    def __init__(self, session: zenoh.Session, key: str, token: str, qos: Qos, *, express: bool):
        self.key = key
        self.token_key = token
        self.gid = entity_gid(token)
        self.sequence_number = 0
        self._lock = threading.Lock()
        reliable = qos.reliability == "reliable"
        # rmw_zenoh: reliable + keep_all blocks under congestion, everything else drops.
        block = reliable and qos.history == "keep_all"
        self._pub = session.declare_publisher(
            key,
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            ),
            express=express,
        )
        self._token = session.liveliness().declare_token(token)

    def put(self, payload: bytes) -> Attachment:
        """Publish one sample; returns the attachment it carried."""
        with self._lock:
            self.sequence_number += 1
            att = Attachment(self.sequence_number, time.time_ns(), self.gid)
            self._pub.put(payload, attachment=ATTACHMENT.pack(att[0], att[1], GID_SIZE, att[2]))
            return att

    def matched(self) -> bool:
        """Whether a subscriber matches this publisher's key (the ROS side is listening)."""
        return bool(self._pub.matching_status)

    def close(self) -> None:
        for handle in (self._token, self._pub):
            try:
                handle.undeclare()
            except Exception:  # noqa: BLE001 - closing must go on
                pass


SampleCallback = Callable[[bytes, Attachment, float], None]


class Ros2Subscription:
    """A ROS 2 subscription: ``callback(payload, attachment, received)`` per valid sample.

    ``received`` is ``time.monotonic()`` on arrival. Samples without a valid attachment
    (rmw_zenoh would drop or throw on them) are counted in :attr:`malformed`.
    ``direct=True`` runs the callback on zenoh's receive thread (no hand-over).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        token: str,
        callback: SampleCallback,
        *,
        direct: bool,
    ):
        self.key = key
        self.token_key = token
        self.gid = entity_gid(token)
        self.malformed = 0
        self._callback = callback
        handler = zenoh.handlers.Callback(self._on_sample, indirect=not direct)
        self._sub = session.declare_subscriber(key, handler)
        self._token = session.liveliness().declare_token(token)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        received = time.monotonic()
        try:
            raw = sample.attachment
            att = decode_attachment(None if raw is None else raw.to_bytes())
        except WireError as err:
            self.malformed += 1
            log.debug("%s: %s", self.key, err)
            return
        try:
            self._callback(sample.payload.to_bytes(), att, received)
        except Exception:  # a callback must never raise into zenoh
            log.exception("%s: sample handler failed", self.key)

    def close(self) -> None:
        for handle in (self._token, self._sub):
            try:
                handle.undeclare()
            except Exception:  # noqa: BLE001
                pass


class Ros2Node:
    """A node of a :class:`Ros2Session`; its endpoints get ids from the session's counter."""

    def __init__(self, session: Ros2Session, name: NodeName):
        self.session = session
        self.name = name
        self._token = session.zenoh.liveliness().declare_token(name.token())
        self.endpoints: list[Ros2Publisher | Ros2Subscription] = []

    def publisher(
        self, topic: str, msgtype: str, qos: Qos, *, express: bool = False
    ) -> Ros2Publisher:
        h = type_hash(msgtype)
        key = topic_key(self.name.domain_id, topic, msgtype, h)
        token = self.name.endpoint_token("MP", self.session.next_id(), topic, msgtype, h, qos)
        pub = Ros2Publisher(self.session.zenoh, key, token, qos, express=express)
        self.endpoints.append(pub)
        return pub

    def subscription(
        self,
        topic: str,
        msgtype: str,
        qos: Qos,
        callback: SampleCallback,
        *,
        direct: bool = False,
    ) -> Ros2Subscription:
        h = type_hash(msgtype)
        key = topic_key(self.name.domain_id, topic, msgtype, h)
        token = self.name.endpoint_token("MS", self.session.next_id(), topic, msgtype, h, qos)
        sub = Ros2Subscription(self.session.zenoh, key, token, callback, direct=direct)
        self.endpoints.append(sub)
        return sub

    def close(self) -> None:
        for endpoint in self.endpoints:
            endpoint.close()
        try:
            self._token.undeclare()
        except Exception:  # noqa: BLE001
            pass


class Ros2Session:
    """One Zenoh session (a ROS 2 context) and its nodes.

    A bad link setting is a ``ConfigError`` naming ``file`` and ``prefix.<field>``.
    """

    def __init__(self, link: Ros2Link, *, file=None, prefix: str = ""):
        self.link = link
        try:
            self.zenoh = open_ros2_session(link)
        except ConfigError as err:
            field = ".".join(p for p in (prefix, err.field) if p) or None
            raise ConfigError(err.message, file=file or err.file, field=field) from None
        self.zid = str(self.zenoh.zid())
        self._ids = 0
        self.nodes: list[Ros2Node] = []

    def next_id(self) -> int:
        """Entity ids count up per session, nodes and endpoints alike (as in rmw_zenoh)."""
        value = self._ids
        self._ids += 1
        return value

    def node(self, name: str) -> Ros2Node:
        check_node_name(name)
        node = Ros2Node(
            self,
            NodeName(
                domain_id=self.link.domain_id,
                zid=self.zid,
                node_id=self.next_id(),
                name=name,
                namespace=self.link.namespace,
                enclave=self.link.enclave,
            ),
        )
        self.nodes.append(node)
        return node

    def endpoints(self, kind: str, topic: str, *, timeout: float = 0.5) -> list[tuple[str, ...]]:
        """``(node, dds type, type hash)`` of every ``kind`` (``MP``/``MS``) endpoint on ``topic``
        that the graph announces (how rmw counts matched publishers and subscriptions)."""
        d = self.link.domain_id
        pattern = f"@ros2_lv/{d}/*/*/*/{kind}/*/*/*/{mangle(topic)}/*/*/*"
        found = []
        for reply in self.zenoh.liveliness().get(pattern, timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                found.append((parts[8], parts[10], parts[11]))
        return found

    def graph(self, timeout: float = 1.0) -> list[str]:
        """Liveliness tokens of the domain's ROS graph (what ``ros2 node list`` reads)."""
        keys = []
        for reply in self.zenoh.liveliness().get(
            f"@ros2_lv/{self.link.domain_id}/**", timeout=timeout
        ):
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))
        return keys

    def close(self) -> None:
        for node in self.nodes:
            node.close()
        self.nodes = []
        try:
            self.zenoh.close()
        except Exception:  # noqa: BLE001
            pass
