"""The Zenoh driver: serves one robot (any ``Robot`` + ``PoseSensor``) on loopback, in real time.

Key expressions (``<robot>`` is the description's name, see ``zenoh_config.keys``)::

    kinlearn/<robot>/state        published every control period (codec kind state)
    kinlearn/<robot>/command      subscribed: position commands of the activated client
    kinlearn/<robot>/control      subscribed: activate / deactivate, with the client id
    kinlearn/<robot>/description  queryable: the robot description + driver settings (JSON)
    kinlearn/<robot>/stats        queryable: the counters of ``ServerStats`` (JSON)
    kinlearn/<robot>/pose         published every control period: the simulated tip tracker

Receive-side rules: malformed payloads are rejected and counted (never raised into
zenoh); a message whose ``seq`` is not above the last one accepted from that client
is dropped as stale; commands and ownership are enforced by :class:`JointServer`.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict

import zenoh

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Flag, Kind
from kinlearn.drivers.joint_server import Cycle, JointServer
from kinlearn.drivers.zenoh_config import LinkOptions, keys, open_session

log = logging.getLogger(__name__)


class ZenohDriver:
    def __init__(self, server: JointServer, link: LinkOptions, *, prefix: str = "kinlearn"):
        self.server = server
        self.link = link
        self.dof = server.description.dof
        self.keys = keys(server.description.name, prefix)
        self._seq = 0
        self._last_seq: OrderedDict[tuple[int, int], int] = OrderedDict()
        self._session = open_session(link, listen=True)
        s = self._session
        # State and pose: real-time priority; a late sample is worth less than the next
        # one, so zenoh may drop under congestion (the client's timeout catches silence).
        rt = {"priority": zenoh.Priority.REAL_TIME, "express": True}
        self._state_pub = s.declare_publisher(self.keys["state"], **rt)
        self._pose_pub = s.declare_publisher(self.keys["pose"], **rt)
        self._subs = [
            # Direct (on zenoh's receive thread): one thread wake-up less per command.
            s.declare_subscriber(
                self.keys["command"], zenoh.handlers.Callback(self._on_command, indirect=False)
            ),
            s.declare_subscriber(self.keys["control"], self._on_control),
        ]
        self._queryables = [
            s.declare_queryable(self.keys["description"], self._on_description),
            s.declare_queryable(self.keys["stats"], self._on_stats),
        ]
        log.info("zenoh driver for %s listening on %s", server.description.name, link.endpoint)

    # -- receive ------------------------------------------------------------------
    def _fresh(self, kind: Kind, client: int, seq: int) -> bool:
        """Per-(kind, client) sequence check; keeps the last 64 senders."""
        key = (int(kind), client)
        last = self._last_seq.get(key)
        if last is not None and seq <= last:
            return False
        if kind is Kind.COMMAND and last is not None and seq > last + 1:
            self.server.stats.command_gaps += seq - last - 1
        self._last_seq[key] = seq
        self._last_seq.move_to_end(key)
        while len(self._last_seq) > 64:
            self._last_seq.popitem(last=False)
        return True

    def _decode(self, sample: zenoh.Sample, kind: Kind) -> codec.Message | None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), dof=self.dof)
            if msg.kind is not kind:
                raise CodecError(f"{msg.kind.name.lower()} message on the {kind.name} key")
            if msg.client == 0:
                raise CodecError("client id 0 is reserved")
        except CodecError as err:
            self.server.count_malformed()
            log.debug("rejected payload: %s", err)
            return None
        if not self._fresh(kind, msg.client, msg.seq):
            self.server.count_stale()
            return None
        return msg

    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = self._decode(sample, Kind.COMMAND)
            if msg is None:
                return
            self.server.record_rtt(msg.ref, now)
            reason = self.server.submit(msg.client, msg.values, ack=msg.seq)
            if reason:
                log.debug("command from %x refused: %s", msg.client, reason)
        except Exception:  # never let a message kill the driver
            log.exception("command handler failed")

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._decode(sample, Kind.CONTROL)
            if msg is None:
                return
            if msg.has(Flag.ACTIVATE):
                self.server.activate(msg.client)
            else:
                self.server.deactivate(msg.client)
        except Exception:
            log.exception("control handler failed")

    def _on_description(self, query: zenoh.Query) -> None:
        try:
            driver = {
                "transport": "zenoh",
                "wire_version": codec.VERSION,
                "watchdog": self.server.watchdog,
                "keys": self.keys,
            }
            query.reply(
                query.key_expr, codec.encode_description(self.server.description, driver=driver)
            )
        except Exception:
            log.exception("description query failed")

    def _on_stats(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, codec.encode_stats(self.server.stats.as_dict()))
        except Exception:
            log.exception("stats query failed")

    # -- publish ------------------------------------------------------------------
    def publish(self, cycle: Cycle) -> None:
        self._seq += 1
        owners = set(cycle.owner.tolist())
        owner = owners.pop() if len(owners) == 1 else 0
        flags = 0
        if cycle.joints.valid and not cycle.fault:
            flags |= Flag.VALID
        if owner:
            flags |= Flag.ACTIVE
        if cycle.watchdog.any():
            flags |= Flag.WATCHDOG
        if cycle.fault:
            flags |= Flag.FAULT
        t = cycle.joints.t
        payload = codec.state(
            self._seq, t, cycle.joints.theta, flags=int(flags), owner=owner, ack=cycle.ack
        )
        if cycle.pose is not None:  # before the state: a reader of state k finds pose k
            p = cycle.pose
            self._pose_pub.put(codec.pose(self._seq, p.t, p.position, p.rotation, valid=p.valid))
        # The round trip starts when the state is handed to zenoh (after the pose put).
        times = self.server.publish_times
        times[self._seq] = time.monotonic()
        times.pop(self._seq - 256, None)
        self._state_pub.put(payload)

    def serve(self, *, duration: float | None = None) -> None:
        self.server.run(self.publish, duration=duration)

    def close(self) -> None:
        self.server.stop()
        try:
            for handle in (*self._subs, *self._queryables, self._state_pub, self._pose_pub):
                handle.undeclare()
            self._session.close()
        finally:
            self.server.close()
