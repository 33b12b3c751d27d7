"""The CAN driver stub: one emulated motor controller (CAN node) per joint of a simulated robot.

Each control cycle (on the :class:`JointServer` clock) the controllers send one
``Sync`` (cycle number, robot time) and one ``Status`` per node (position, cycle
counter, state bits, last command counter applied); every 100 ms, and on each
enable/disable, one ``Heartbeat`` per node (NMT state, owner, error counters).
They take ``Enable`` (per node or all, with the master's id) and ``Command`` frames
(position target, rolling counter, master id). Malformed frames are rejected and
counted, commands of a master that did not enable the node are refused; the joint
server's watchdog halts a node its master stopped commanding.

CAN has no authentication: any node on the bus can send any frame, and the master id
(8 bits, in every heartbeat) is an address, not a credential. What the controllers do
about forged frames (they cannot refuse one that looks right, so they detect and stop):

- frames arrive in order from one sender, so a command under the owner's id whose
  counter is not ahead of the last one is either the same frame again (ignored as
  stale) or proof of a second sender under that id: the owner's joints halt and are
  released (``conflicts``; one forged command may have been applied first, within the
  limits, the step check and the rate limiter). A forged far-ahead counter therefore
  stops the joint instead of locking its master out;
- a frame on an id this driver transmits (its ``Sync``, ``Status``, ``Heartbeat``) comes
  from an impostor: every joint halts and is released (``impostors``);
- halted joints report state bit FORGERY until their next enable.

The tip tracker is a separate device: the driver publishes the simulated tracker on
Zenoh (``kinlearn/<robot>/pose``, see :mod:`zenoh_driver`), not on the bus.
"""

from __future__ import annotations

import logging
import struct
import threading
import time

import can

from kinlearn.drivers import codec
from kinlearn.drivers.can_protocol import (
    HEARTBEAT_PERIOD,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    CanProtocol,
    StateBit,
    newer,
    open_bus,
    send_all,
)
from kinlearn.drivers.codec import CodecError
from kinlearn.drivers.joint_server import Cycle, JointServer
from kinlearn.drivers.zenoh_config import LinkOptions, keys
from kinlearn.drivers.zenoh_session import open_session

log = logging.getLogger(__name__)

_ENABLED, _WATCHDOG = int(StateBit.ENABLED), int(StateBit.WATCHDOG)
_FAULT, _VALID = int(StateBit.FAULT), int(StateBit.VALID)
_FORGERY = int(StateBit.FORGERY)


class CanDriver:
    def __init__(
        self,
        server: JointServer,
        *,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int = 1_000_000,
        fd: bool = False,
        data_bitrate: int = 5_000_000,
        node_ids: list[int] | None = None,
        tracker: LinkOptions | None = None,
        prefix: str = "kinlearn",
        bus: can.BusABC | None = None,
    ) -> None:
        self.server = server
        dof = server.description.dof
        self.node_ids = list(node_ids or range(1, dof + 1))
        if len(self.node_ids) != dof or len(set(self.node_ids)) != dof:
            raise ValueError(f"need {dof} distinct node ids, got {self.node_ids}")
        self.joint_of = {node: j for j, node in enumerate(self.node_ids)}
        self.proto = CanProtocol()
        self.bus = bus or open_bus(
            interface, channel, bitrate=bitrate, fd=fd, data_bitrate=data_bitrate, write_timeout=0.0
        )
        self._own_bus = bus is None
        self._tx_lock = threading.Lock()
        self._last_counter: list[int | None] = [None] * dof
        self._last_frame: list[bytes] = [b""] * dof
        self._forgery = [False] * dof
        self._ack = [0] * dof
        self._cycle = 0
        self._next_heartbeat = 0.0
        self._last = None
        self._stop = threading.Event()
        self._rx_failures = 0
        self._tracker = None
        if tracker is not None:
            self._tracker = open_session(tracker, listen=True)
            self._pose_pub = self._tracker.declare_publisher(
                keys(server.description.name, prefix)["pose"], express=True
            )
        self._rx = threading.Thread(target=self._rx_loop, name="can-rx", daemon=True)
        self._rx.start()

    # -- receive ------------------------------------------------------------------
    def _rx_loop(self) -> None:
        in_row = 0  # receive errors without a good frame between them
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except (can.CanError, ValueError, TypeError, struct.error) as err:
                # a garbled serial frame, say: count it, go on
                self.server.count("malformed")
                log.debug("bus receive error: %s", err)
                in_row += 1
                # A hung-up port (EIO) fails at once, again and again: back off, never spin.
                if in_row > 8:
                    self._stop.wait(min(0.05, 0.001 * in_row))
                continue
            except Exception:
                if self._stop.is_set():
                    break
                self._rx_failures += 1
                if self._rx_failures == 1:  # log once: a broken bus repeats itself
                    log.exception("CAN receive failed")
                time.sleep(0.01)
                continue
            if msg is not None:
                in_row = 0
                try:
                    self.handle(msg)
                except Exception:  # never let a frame kill the driver
                    log.exception("frame handler failed")

    def handle(self, msg: can.Message) -> None:
        now = time.monotonic()
        try:
            frame = self.proto.decode(msg)
        except CodecError as err:
            self.server.count("malformed")
            log.debug("rejected frame: %s", err)
            return
        f = frame.fields
        if frame.name in ("Sync", "Status", "Heartbeat") and (
            frame.name == "Sync" or frame.node in self.joint_of
        ):
            self._impostor(frame)
        elif frame.name == "Enable":
            joints = (
                list(range(len(self.node_ids)))
                if frame.node == 0
                else [self.joint_of[frame.node]]
                if frame.node in self.joint_of
                else []
            )
            if not joints:
                return
            if f["Command"] == 1:
                if self.server.activate(f["MasterId"], joints):
                    for j in joints:
                        self._last_counter[j] = None
                        self._forgery[j] = False
            else:
                self.server.deactivate(f["MasterId"], joints)
            for j in joints:
                self._send_heartbeat(j)
        elif frame.name == "Command":
            j = self.joint_of.get(frame.node)
            if j is None:
                return  # another node's frame
            master = f["MasterId"]
            if self.server.owner_of(j) != master:
                self.server.count("rejected")
                return
            data = bytes(msg.data)
            last = self._last_counter[j]
            if not newer(f["Counter"], last):
                if f["Counter"] == last and data == self._last_frame[j]:
                    self.server.count("stale")  # the same frame again (a double reception)
                else:
                    self._conflict(master, frame.node, f["Counter"], last)
                return
            self._last_counter[j] = f["Counter"]
            self._last_frame[j] = data
            if j == 0:
                self.server.record_rtt(f["Ref"], now)
            reason = self.server.submit(
                f["MasterId"], [self.proto.position(f["Position"])], [j], ack=f["Counter"]
            )
            if reason is None:
                self._ack[j] = f["Counter"]
            else:
                log.debug("node %d: command refused: %s", frame.node, reason)
        # Sync/Status/Heartbeat are ours (or another controller's): nothing to do.

    def _conflict(self, master: int, node: int, counter: int, last: int | None) -> None:
        """Two senders under ``master``: halt and release every joint it owns."""
        joints = [j for j in range(len(self.node_ids)) if self.server.owner_of(j) == master]
        self.server.count("conflicts")
        self._halt(
            joints,
            f"node {node}: a command under master {master} with counter {counter} after "
            f"{last}: a second sender uses that master id (forged frames)",
        )

    def _impostor(self, frame) -> None:
        self.server.count("impostors")
        self._halt(
            list(range(len(self.node_ids))),
            f"a {frame.name} frame on this driver's own id (node {frame.node}): "
            "another sender poses as it",
        )

    def _halt(self, joints: list[int], why: str) -> None:
        for j in joints:
            self._forgery[j] = True
        for j in self.server.halt(joints, why=why):
            self._send_heartbeat(j)

    # -- transmit -----------------------------------------------------------------
    def _send(self, *msgs: can.Message) -> None:
        with self._tx_lock:
            try:
                send_all(self.bus, list(msgs))
            except (can.CanError, OSError, ValueError) as err:
                self.server.stats.tx_errors += 1
                log.debug("transmit failed: %s", err)

    def _send_heartbeat(self, j: int) -> None:
        s = self.server.stats
        owner = self.server.owner_of(j)
        self._send(
            self.proto.encode_heartbeat(
                self.node_ids[j],
                nmt=NMT_OPERATIONAL if owner else NMT_PRE_OPERATIONAL,
                owner=owner,
                rejected=s.rejected,
                malformed=s.malformed,
            )
        )

    def publish(self, cycle: Cycle) -> None:
        self._cycle += 1
        counter = self._cycle & 0xFF
        joints = cycle.joints
        if self._tracker is not None and cycle.pose is not None:
            p = cycle.pose
            self._pose_pub.put(codec.pose(self._cycle, p.t, p.position, p.rotation, valid=p.valid))
        if self._tracker is not None:
            for f in cycle.frames:  # a motion-capture tracker: its own stamps and numbers
                self._pose_pub.put(codec.pose(f.seq, f.t, f.position, f.rotation, valid=f.valid))
        frames = [self.proto.encode_sync(self._cycle, joints.t)]
        # Plain ints: IntFlag arithmetic costs µs a call, 7 nodes a cycle.
        common = _FAULT if cycle.fault else 0
        can_be_valid = joints.valid and not cycle.fault
        for j, node in enumerate(self.node_ids):
            state = common | (_FORGERY if self._forgery[j] else 0)
            if cycle.owner[j]:
                state |= _ENABLED
            if cycle.watchdog[j]:
                state |= _WATCHDOG
            value = float(joints.theta[j])
            if can_be_valid and value == value:
                state |= _VALID
            else:
                value = float("nan")
            frames.append(
                self.proto.encode_status(
                    node, value, counter=counter, state=state, ack=self._ack[j]
                )
            )
        # The round trip starts when the state is handed to the bus, as on Zenoh.
        self.server.publish_times[counter] = time.monotonic()
        self._send(*frames)
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            for j in range(len(self.node_ids)):
                self._send_heartbeat(j)

    def serve(self, *, duration: float | None = None) -> None:
        self.server.run(self.publish, duration=duration)

    def close(self) -> None:
        self._stop.set()
        self.server.stop()
        self._rx.join(timeout=1.0)
        try:
            if self._own_bus:
                self.bus.shutdown()
            if self._tracker is not None:
                self._pose_pub.undeclare()
                self._tracker.close()
        finally:
            self.server.close()
