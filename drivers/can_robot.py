"""``CanRobot``: the HAL backend for per-joint motor controllers on a CAN bus (python-can).

``interface``/``channel`` come from the config's ``backend_options``: ``socketcan`` +
``can0`` on real hardware; on a machine without SocketCAN, python-can's ``serial``
interface over one end of a socat pty pair (the driver on the other end), or
``virtual`` within one process. The frames are those of ``kinlearn.dbc``
(:mod:`kinlearn.drivers.can_protocol`).

- ``configure()`` opens the bus and waits until every configured node's heartbeat
  and one complete cycle (``Sync`` + a ``Status`` per node) arrived, else
  ``LinkLostError``. CAN carries no robot description: the check is that exactly the
  configured nodes answer; limits come from this config (and the nodes enforce their own).
- ``activate()`` sends ``Enable`` (all nodes) with this master's id and waits for every
  node's heartbeat naming it; a node owned by another master refuses (``LifecycleError``).
- ``write()`` waits for the next complete cycle, then sends one ``Command`` per node;
  ``LinkLostError`` when no cycle completes within ``timeout`` or a node stopped
  following (watchdog, another master). The frames are encoded first and *armed*: the
  receive thread sends them as the cycle's last ``Status`` arrives, before it wakes
  the writing thread (as ``ZenohRobot`` does with its command).
- ``read()`` returns the newest complete cycle as a ``JointSample`` (robot time from
  the ``Sync`` frame, ``seq`` = cycle number).

The tip pose is not on the bus: ``pose_sensor()`` is the Zenoh tracker at
``tracker_endpoint`` (or the config's ``pose_sensor`` section, see the registry).

CAN has no authentication, so the client watches for forged frames and stops
(``LinkLostError``) when it sees one: a ``Command`` or ``Enable`` under its own master
id (it never receives its own frames), two different ``Status`` frames for one node in
one cycle, or two different ``Sync`` frames for one cycle; it then disables its nodes at
once. Nodes that halted on forged frames say so (state bit FORGERY). Cycle numbers pass
a ``SequenceWindow``, so one forged ``Sync`` with a huge number cannot make the real
cycles look stale.
"""

from __future__ import annotations

import logging
import random
import struct
import threading
import time
from collections import deque

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from kinlearn.drivers.can_protocol import (
    HEARTBEAT_PERIOD,
    MAX_NODE,
    CanProtocol,
    PreparedCommands,
    StateBit,
    open_bus,
    send_all,
)
from kinlearn.drivers.codec import CodecError
from kinlearn.drivers.cpu_latency import CpuLatencyRequest
from kinlearn.drivers.keep_alive import KeepAlive
from kinlearn.drivers.sequence_window import SequenceWindow, Verdict
from kinlearn.errors import LifecycleError, LinkLostError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.description import RobotDescription
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import Robot
from kinlearn.hal.samples import JointSample

log = logging.getLogger(__name__)


class _CycleState:
    """One complete cycle assembled from a Sync and a Status per node."""

    __slots__ = ("seq", "t", "theta", "state", "received")

    def __init__(self, seq: int, t: float, theta: np.ndarray, state: np.ndarray):
        self.seq, self.t, self.theta, self.state = seq, t, theta, state
        self.received = time.monotonic()


class CanRobot(Robot):
    realtime = True

    class Options(BaseModel):
        model_config = ConfigDict(extra="forbid", frozen=True)

        interface: str = Field("socketcan", description="python-can interface")
        channel: str = Field("can0", description="can0, /dev/pts/N (serial), a virtual name")
        bitrate: int = Field(1_000_000, gt=0, description="nominal bit rate, bit/s")
        fd: bool = False
        data_bitrate: int = Field(5_000_000, gt=0, description="CAN FD data bit rate")
        node_ids: list[int] | None = Field(None, description="node id per joint; default 1..n")
        master_id: int | None = Field(None, ge=1, le=255, description="default: random")
        timeout: float = Field(0.25, gt=0, description="s without a cycle before LinkLostError")
        connect_timeout: float = Field(5.0, gt=0)
        keepalive_period: float = Field(0.05, gt=0, description="s idle before holding")
        tracker_endpoint: str = Field("tcp/127.0.0.1:7448", description="Zenoh tip tracker")
        history: int = Field(64, ge=1, description="cycles kept for read_since()")
        cpu_latency: int | None = Field(
            None, ge=0, description="µs: hold this CPU wake-up latency limit while configured"
        )

        @field_validator("node_ids")
        @classmethod
        def _node_range(cls, v):
            if v is not None and not all(1 <= n <= MAX_NODE for n in v):
                raise ValueError(f"CAN node ids are 1..{MAX_NODE}, got {v}")
            return v

    def __init__(self, config: RobotConfig, options: Options | None = None, *, bus=None) -> None:
        super().__init__()
        self.config = config
        self.options = o = options or self.Options()
        n = len(config.controls)
        self.node_ids = list(o.node_ids or range(1, n + 1))
        if len(self.node_ids) != n or len(set(self.node_ids)) != n:
            raise ValueError(f"backend_options.node_ids: need {n} distinct ids")
        self.joint_of = {node: j for j, node in enumerate(self.node_ids)}
        self.master_id = o.master_id or random.randint(1, 254)
        self.proto = CanProtocol()
        self._bus = bus
        self._own_bus = bus is None
        self._stop = threading.Event()
        self._rx_failures = 0
        self._cond = threading.Condition()
        self._latest: _CycleState | None = None
        self._history: deque[_CycleState] = deque(maxlen=o.history)
        self._sync: tuple[int, float] | None = None
        self._positions = np.full(n, np.nan)
        self._states = np.zeros(n, dtype=int)
        self._seen = np.zeros(n, dtype=bool)
        self._beat_time = np.zeros(n)
        self._beat_owner = np.zeros(n, dtype=int)
        self._time_offset = 0.0
        self._last_ticks: int | None = None
        self._cycles = SequenceWindow(period=config.control_period)
        self._sync_data = b""
        self._status_data: list[bytes] = [b""] * n
        self.forgery: str | None = None  # what forged frame was seen (sticky until close)
        self.malformed = 0
        self.stale = 0
        self._tx_lock = threading.Lock()
        self._arm_lock = threading.Lock()  # _armed, _answered, _hold; taken before _tx_lock
        self._armed: PreparedCommands | None = None  # write()'s, until a cycle takes them
        self.commands_on_receive = 0  # writes the receive thread answered
        self._counter = 0
        self.commands_sent = 0  # command cycles sent (writes + keep-alive holds)
        self._answered = 0
        self._last_read_seq = -1
        self._last_read_invalid = False
        self._hold: np.ndarray | None = None
        self._last_sent = 0.0
        self._active = threading.Event()
        self._keepalive = KeepAlive(
            active=self._active,
            period=self.options.keepalive_period,
            last_sent=lambda: self._last_sent,
            hold=self._send_hold,
        )
        self._rx: threading.Thread | None = None
        self._latency: CpuLatencyRequest | None = None
        self._heartbeat_limit = max(o.timeout, 3 * HEARTBEAT_PERIOD)

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> CanRobot:
        """``options``: ``backend_options`` as the registry validated them."""
        return cls(config, options)

    def pose_sensor(self) -> PoseSensor:
        from kinlearn.drivers.zenoh_pose_sensor import ZenohPoseSensor

        return ZenohPoseSensor(
            self.config,
            ZenohPoseSensor.Options(
                endpoint=self.options.tracker_endpoint,
                timeout=self.options.timeout,
                connect_timeout=self.options.connect_timeout,
            ),
        )

    # -- receive ------------------------------------------------------------------
    def _rx_loop(self) -> None:
        in_row = 0  # receive errors without a good frame between them
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.05)
            except (can.CanError, ValueError, TypeError, struct.error):
                self.malformed += 1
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
            if msg is None:
                continue
            in_row = 0
            try:
                frame = self.proto.decode(msg)
            except CodecError:
                self.malformed += 1
                continue
            self._on_frame(frame, bytes(msg.data))

    def _robot_time(self, ticks: int) -> float:
        if self._last_ticks is not None and ticks < self._last_ticks:
            self._time_offset += 2**32 * self.proto.time_scale  # the 32-bit time wrapped
        self._last_ticks = ticks
        return self._time_offset + self.proto.time(ticks)

    def _forged(self, what: str) -> None:
        """Forged frames seen: stop trusting the bus, and disable the nodes we enabled.

        The disable matters: a forger who got one command in under our id would
        otherwise become, for the nodes, their owner the moment we stop sending.
        """
        first = self.forgery is None
        if first:
            self.forgery = what
            log.warning("CAN %s: forged frames: %s", self.options.channel, what)
        if first and self._active.is_set():
            self._active.clear()
            try:
                self._send_enable(False)
            except (can.CanError, OSError) as err:
                log.warning("could not send disable: %s", err)
        with self._cond:
            self._cond.notify_all()

    def _on_frame(self, frame, data: bytes = b"") -> None:
        f = frame.fields
        if frame.name == "Sync":
            cycle = f["Cycle"]
            if self._sync is not None and cycle == self._sync[0]:
                if data != self._sync_data:
                    self._forged(f"two different Sync frames for cycle {cycle}")
                return
            verdict = self._cycles.offer(cycle, time.monotonic())
            if verdict in (Verdict.STALE, Verdict.JUMP):
                self.stale += 1
                return
            if verdict is Verdict.RESYNC:
                self._latest = None  # a restarted driver counts from 1 again
            self._sync = (cycle, self._robot_time(f["Time"]))
            self._sync_data = data
            self._seen[:] = False
        elif frame.name == "Status":
            j = self.joint_of.get(frame.node)
            if j is None or self._sync is None or f["Counter"] != self._sync[0] & 0xFF:
                return
            if self._seen[j]:
                if data != self._status_data[j]:
                    self._forged(f"two different Status frames from node {frame.node} in a cycle")
                return
            self._status_data[j] = data
            self._positions[j] = self.proto.position(f["Position"])
            self._states[j] = f["State"]
            self._seen[j] = True
            if self._seen.all():
                cycle, t = self._sync
                self._seen[:] = False
                valid = self._states & StateBit.VALID
                theta = np.where(valid, self._positions, np.nan)
                c = _CycleState(cycle, t, theta, self._states.copy())
                if self._armed is not None:
                    self._answer_armed(c)
                with self._cond:
                    self._latest = c
                    self._history.append(c)
                    self._cond.notify_all()
        elif frame.name == "Heartbeat":
            j = self.joint_of.get(frame.node)
            if j is not None:
                with self._cond:
                    self._beat_time[j] = time.monotonic()
                    self._beat_owner[j] = f["Owner"]
                    self._cond.notify_all()
        elif frame.name in ("Command", "Enable") and f["MasterId"] == self.master_id:
            # We never receive our own frames: another sender uses our master id.
            if frame.name == "Enable" or frame.node in self.joint_of:
                self._forged(f"a {frame.name} frame under our master id {self.master_id}")

    def _answer_armed(self, c: _CycleState) -> None:
        """The receive thread: send write()'s armed commands the moment cycle ``c`` completes.

        This saves the wake-up of the writing thread (tens of µs here) in the
        status→command round trip. Anything write() would refuse (nodes not enabled,
        another owner, late heartbeats, a send error) is left armed for write() to
        raise on.
        """
        if self._refusal(c) is not None or self._late_heartbeats(c.received).any():
            return
        with self._arm_lock:
            armed = self._armed
            if armed is None or c.seq <= self._answered or not self._active.is_set():
                return
            try:
                self._send_prepared(armed, c.seq)
            except (can.CanError, OSError, ValueError):
                return
            self._armed = None
            self._answered = c.seq
            self._hold = armed.theta
            self.commands_on_receive += 1

    def _late_heartbeats(self, now: float) -> np.ndarray:
        """Per node: no heartbeat within the limit."""
        return now - self._beat_time > self._heartbeat_limit

    def _check_heartbeats(self) -> None:
        late = [self.node_ids[j] for j in np.flatnonzero(self._late_heartbeats(time.monotonic()))]
        if late:
            raise LinkLostError(
                f"CAN nodes {late}: no heartbeat for {self._heartbeat_limit:g} s (link lost)"
            )

    def _check_forgery(self) -> None:
        if self.forgery is not None:
            self._active.clear()
            raise LinkLostError(
                f"CAN {self.options.channel}: forged frames on the bus ({self.forgery}); "
                "a CAN bus has no authentication: find the other sender"
            )

    def _refusal(self, c: _CycleState) -> str | None:
        """Why the nodes would not follow a command answering cycle ``c`` (None: they would)."""
        if self.forgery is not None:
            return f"forged frames on the bus ({self.forgery})"
        if (c.state & StateBit.FORGERY).any():
            return (
                "they halted on forged frames (another sender uses our master id, or their "
                "node ids)"
            )
        if not (c.state & StateBit.ENABLED).all():
            if (c.state & StateBit.WATCHDOG).any():
                return "their watchdog stopped the robot"
            return "they were disabled"
        if (self._beat_owner != self.master_id).any():
            return "they report another owner"
        return None

    def _latest_cycle(self) -> _CycleState:
        with self._cond:
            c = self._latest
        if c is None or time.monotonic() - c.received > self.options.timeout:
            raise LinkLostError(
                f"CAN {self.options.channel}: no complete cycle for {self.options.timeout:g} s"
            )
        return c

    def _wait_newer(self, seq: int, timeout: float) -> _CycleState:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.seq <= seq:
                self._check_forgery()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkLostError(
                        f"CAN {self.options.channel}: no new cycle for {timeout:g} s (link lost)"
                    )
                self._cond.wait(left)
            return self._latest

    # -- hooks --------------------------------------------------------------------
    def _configure(self) -> RobotDescription:
        o = self.options
        if self._bus is None:
            self._bus = open_bus(
                o.interface, o.channel, bitrate=o.bitrate, fd=o.fd, data_bitrate=o.data_bitrate
            )
        self._rx = threading.Thread(target=self._rx_loop, name="can-robot-rx", daemon=True)
        self._rx.start()
        deadline = time.monotonic() + o.connect_timeout
        while time.monotonic() < deadline:
            if self._latest is not None and np.all(self._beat_time > 0):
                break
            time.sleep(0.01)
        else:
            missing = [self.node_ids[j] for j in np.flatnonzero(self._beat_time == 0)]
            raise LinkLostError(
                f"CAN {o.interface}:{o.channel}: nodes {missing or self.node_ids} do not answer"
            )
        # A pty keeps what the driver sent before we opened it: let that backlog drain.
        time.sleep(0.1)
        self._wait_newer(self._latest.seq, o.timeout)
        self._latency = CpuLatencyRequest.for_backend(o.cpu_latency, file=self.config.source)
        return self.config.robot_description()

    def _read(self) -> JointSample:
        self._check_forgery()
        self._check_heartbeats()
        c = self._latest_cycle()
        if c.seq == self._last_read_seq and self._last_read_invalid:
            c = self._wait_newer(c.seq, self.options.timeout)  # retry on the next cycle
        self._last_read_seq = c.seq
        sample = self._sample(c)
        self._last_read_invalid = not sample.valid
        return sample

    def _read_since(self, seq: int) -> list[JointSample]:
        self._check_forgery()
        self._check_heartbeats()
        self._latest_cycle()  # raises after a silence
        with self._cond:
            cycles = [c for c in self._history if c.seq > seq]
        return [self._sample(c) for c in cycles]

    @staticmethod
    def _sample(c: _CycleState) -> JointSample:
        valid = bool(np.all(c.state & StateBit.VALID))
        return JointSample(t=c.t, theta=c.theta, valid=valid, seq=c.seq)

    def _send_enable(self, enable: bool) -> None:
        with self._tx_lock:
            self._bus.send(self.proto.encode_enable(0, master=self.master_id, enable=enable))

    def _activate(self, hold: np.ndarray) -> None:
        self._send_enable(True)
        deadline = time.monotonic() + min(self.options.connect_timeout, 1.0)
        sent = time.monotonic()
        while True:
            with self._cond:
                fresh = self._beat_time > sent
                owners = self._beat_owner.copy()
                if np.all(fresh & (owners == self.master_id)):
                    break
                if np.any(fresh & (owners != self.master_id) & (owners != 0)):
                    ids = sorted({int(o) for o in owners})
                    raise LifecycleError(f"CAN nodes are enabled by another master (ids {ids})")
                if time.monotonic() > deadline:
                    raise LinkLostError("CAN nodes did not confirm the enable")
                self._cond.wait(0.01)
        # Statuses already on the wire predate the enable: wait for one that shows it.
        c = self._latest_cycle()
        while not np.all(c.state & StateBit.ENABLED):
            if time.monotonic() > deadline:
                raise LinkLostError("CAN nodes did not report enabled")
            c = self._wait_newer(c.seq, self.options.timeout)
        self._answered = c.seq
        self._hold = np.array(hold, dtype=np.float64)
        self._last_sent = time.monotonic()
        self._active.set()
        self._keepalive.start()

    def _send_prepared(self, prepared: PreparedCommands, ref: int) -> None:
        with self._tx_lock:
            self._counter = (self._counter + 1) & 0xFF
            send_all(self._bus, prepared.finish(self._counter, ref))
            self.commands_sent += 1
            self._last_sent = time.monotonic()

    def _send_commands(self, theta: np.ndarray, ref: int) -> None:
        prepared = self.proto.prepare_commands(self.node_ids, theta, master=self.master_id)
        self._send_prepared(prepared, ref)

    def _write(self, theta: np.ndarray) -> None:
        # Encoded (and range-checked) now, sent by the receive thread when the cycle
        # completes; a cycle that completed before this call is answered below.
        prepared = self.proto.prepare_commands(self.node_ids, theta, master=self.master_id)
        with self._arm_lock:
            answered = self._answered
            self._armed = prepared
        try:
            c = self._wait_newer(answered, self.options.timeout)
        finally:
            with self._arm_lock:
                sent = self._armed is not prepared
                self._armed = None
        if sent:
            return
        self._check_heartbeats()
        why = self._refusal(c)
        if why is not None:
            self._active.clear()
            raise LinkLostError(f"CAN nodes no longer take our commands: {why}")
        with self._arm_lock:
            self._answered = c.seq
            self._hold = prepared.theta
            try:
                self._send_prepared(prepared, c.seq)
            except (can.CanError, OSError) as err:
                self._active.clear()
                raise LinkLostError(f"CAN {self.options.channel}: cannot send: {err}") from None

    def _send_hold(self) -> None:
        try:
            c = self._latest_cycle()
            self._send_commands(self._hold, c.seq)
        except (LinkLostError, can.CanError, OSError):
            return  # nothing to hold against; the caller's next call raises

    def _deactivate(self) -> None:
        self._active.clear()
        with self._arm_lock:
            self._armed = None
        self._keepalive.stop()
        try:
            self._send_enable(False)
        except (can.CanError, OSError) as err:
            log.warning("could not send disable: %s", err)

    def _close(self) -> None:
        self._active.clear()
        self._stop.set()
        if self._latency is not None:
            self._latency.close()
        if self._rx is not None:
            self._rx.join(timeout=1.0)
        if self._bus is not None and self._own_bus:
            self._bus.shutdown()
        self._bus = None
