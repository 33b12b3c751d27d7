"""The Zenoh driver: serves one robot (any ``Robot`` + ``PoseSensor``) on loopback, in real time.

Key expressions (``<robot>`` is the description's name, see ``zenoh_config.keys``)::

    kinlearn/<robot>/state        published every control period (codec kind state)
    kinlearn/<robot>/command      subscribed: signed position commands of the session owner
    kinlearn/<robot>/control      queryable: activate (key exchange) / deactivate (signed)
    kinlearn/<robot>/description  queryable: the robot description + driver settings (JSON)
    kinlearn/<robot>/stats        queryable: the counters of ``ServerStats`` (JSON)
    kinlearn/<robot>/pose         the tracker: per control period (a robot-clock tracker, stamped
                                  with the cycle), or each frame as it arrives with its own
                                  stamp and frame number (an own-clock motion-capture system)

Sessions (``session_keys``): an activation brings the client's ephemeral public key; if
the robot is free the driver answers with its own, and from then on accepts only
commands and a deactivation signed with that session's client→driver key, each with a
``seq`` above the last one that verified, and signs every state with the driver→client
key (the tracker's poses too). Nothing on the wire lets another session command or
deactivate: a forged or
replayed message fails the MAC and is counted (``forged``), never reaching the seq
check. Malformed payloads are rejected and counted, never raised into zenoh;
ownership, limits and the watchdog are enforced by :class:`JointServer`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Flag, Kind
from kinlearn.drivers.joint_server import Cycle, JointServer
from kinlearn.drivers.session_keys import KeyPair, SessionKeys
from kinlearn.drivers.zenoh_config import AccessOptions, LinkOptions, keys
from kinlearn.drivers.zenoh_session import open_session

log = logging.getLogger(__name__)


@dataclass
class _Session:
    """The owner's session (or the last owner's, until the next activation)."""

    keys: SessionKeys
    driver_public: bytes
    last_command: int = 0
    last_control: int = 0

    @property
    def tag(self) -> int:
        return self.keys.tag


class ZenohDriver:
    def __init__(
        self,
        server: JointServer,
        link: LinkOptions,
        *,
        prefix: str = "kinlearn",
        access: AccessOptions | None = None,
    ):
        self.server = server
        self.link = link
        self.dof = server.description.dof
        self.keys = keys(server.description.name, prefix)
        self.access_control = access is not None or link.authenticated
        self._seq = 0
        self._session_lock = threading.Lock()
        self._current: _Session | None = None
        self._session = open_session(link, listen=True, access=access, robot_keys=self.keys)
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
        ]
        self._queryables = [
            s.declare_queryable(self.keys["control"], self._on_control),
            s.declare_queryable(self.keys["description"], self._on_description),
            s.declare_queryable(self.keys["stats"], self._on_stats),
        ]
        log.info("zenoh driver for %s listening on %s", server.description.name, link.endpoint)

    # -- receive ------------------------------------------------------------------
    def _header(self, data: bytes, kind: Kind) -> codec.Header | None:
        try:
            head = codec.decode_header(data, dof=self.dof)
            if head.kind is not kind:
                raise CodecError(f"{head.kind.name.lower()} message on the {kind.name} key")
            if head.tag == 0:
                raise CodecError("session tag 0 is reserved")
        except CodecError as err:
            self.server.count("malformed")
            log.debug("rejected payload: %s", err)
            return None
        return head

    def _verified(self, data: bytes, head: codec.Header) -> _Session | None:
        """The current session if ``data`` is signed by it; counts why not otherwise."""
        session = self._current
        if session is None or head.tag != session.tag:
            self.server.count("rejected")  # not the owner's session (or none)
            return None
        if not codec.signed_by(data, session.keys.client_to_driver):
            self.server.count("forged")
            log.debug("message for session %x fails its MAC", head.tag)
            return None
        return session

    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            data = sample.payload.to_bytes()
            head = self._header(data, Kind.COMMAND)
            if head is None:
                return
            session = self._verified(data, head)
            if session is None:
                return
            if head.seq <= session.last_command:
                self.server.count("stale")
                return
            if session.last_command and head.seq > session.last_command + 1:
                self.server.stats.command_gaps += head.seq - session.last_command - 1
            session.last_command = head.seq
            try:
                msg = codec.decode(data, dof=self.dof)
            except CodecError:  # NaN values under a valid MAC: a broken client
                self.server.count("malformed")
                return
            self.server.record_rtt(msg.ref, now)
            reason = self.server.submit(msg.tag, msg.values, ack=msg.seq)
            if reason:
                log.debug("command from %x refused: %s", msg.tag, reason)
        except Exception:  # never let a message kill the driver
            log.exception("command handler failed")

    def _on_control(self, query: zenoh.Query) -> None:
        try:
            data = query.payload.to_bytes() if query.payload is not None else b""
            head = self._header(data, Kind.CONTROL)
            if head is None:
                return
            if head.flags & Flag.ACTIVATE:
                answer = self._activate(data)
            else:
                answer = self._deactivate(data, head)
            if answer is not None:
                query.reply(query.key_expr, answer)
        except Exception:
            log.exception("control handler failed")

    def _activate(self, data: bytes) -> bytes | None:
        try:
            msg = codec.decode(data, dof=self.dof)
        except CodecError as err:
            self.server.count("malformed")
            log.debug("rejected activation: %s", err)
            return None
        now = time.monotonic()
        with self._session_lock:
            current = self._current
            owner = self.server.owner_of(0)
            if current is not None and current.tag == msg.tag and owner == msg.tag:
                # A retry of the activation that made this session: the same answer.
                # Nothing changes (a replay of it refreshes no watchdog).
                return codec.reply(
                    now,
                    tag=msg.tag,
                    ref=msg.seq,
                    granted=True,
                    public_key=current.driver_public,
                    key=current.keys.driver_to_client,
                )
            if not self.server.activate(msg.tag):  # owned by another session (counted)
                return codec.reply(now, tag=msg.tag, ref=msg.seq, granted=False)
            pair = KeyPair()
            try:
                session_keys = pair.session(msg.key, client_side=False)
            except ValueError as err:
                self.server.deactivate(msg.tag)
                self.server.count("malformed")
                log.debug("activation with an unusable key: %s", err)
                return None
            self._current = _Session(session_keys, pair.public, last_control=msg.seq)
            return codec.reply(
                now,
                tag=msg.tag,
                ref=msg.seq,
                granted=True,
                public_key=pair.public,
                key=session_keys.driver_to_client,
            )

    def _deactivate(self, data: bytes, head: codec.Header) -> bytes | None:
        session = self._verified(data, head)
        now = time.monotonic()
        if session is None:
            return codec.reply(now, tag=head.tag, ref=head.seq, granted=False)
        if head.seq <= session.last_control:
            self.server.count("stale")
            return None
        session.last_control = head.seq
        self.server.deactivate(head.tag)
        return codec.reply(
            now, tag=head.tag, ref=head.seq, granted=True, key=session.keys.driver_to_client
        )

    def _on_description(self, query: zenoh.Query) -> None:
        try:
            driver = {
                "transport": "zenoh",
                "wire_version": codec.VERSION,
                "watchdog": self.server.watchdog,
                "keys": self.keys,
                "signed_sessions": True,
                "access_control": self.access_control,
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
        session = self._current
        owners = set(cycle.owner.tolist())
        owner = owners.pop() if len(owners) == 1 else 0
        flags = 0
        if cycle.joints.valid and not cycle.fault:
            flags |= Flag.VALID
        if session is not None and owner == session.tag:
            flags |= Flag.ACTIVE
        if cycle.watchdog.any():
            flags |= Flag.WATCHDOG
        if cycle.fault:
            flags |= Flag.FAULT
        tag = session.tag if session is not None else 0
        key = session.keys.driver_to_client if session is not None else None
        t = cycle.joints.t
        payload = codec.state(
            self._seq,
            t,
            cycle.joints.theta,
            flags=int(flags),
            tag=tag,
            ack=cycle.ack,
            key=key,
        )
        # the pose before the state (a reader of state k finds pose k), then a motion-capture
        # tracker's frames with their own stamps and frame numbers
        poses = ([(self._seq, cycle.pose)] if cycle.pose is not None else []) + [
            (f.seq, f) for f in cycle.frames
        ]
        for seq, p in poses:
            self._pose_pub.put(
                codec.pose(seq, p.t, p.position, p.rotation, valid=p.valid, tag=tag, key=key)
            )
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
