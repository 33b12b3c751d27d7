"""``ZenohRobot``: the HAL backend for a robot behind a kinlearn Zenoh driver.

Lifecycle on the wire:

- ``configure()`` opens a client session to ``endpoint`` (loopback unless
  ``allow_remote``), subscribes to the state, queries the driver's description and
  checks it against this config (identity = name + controls + limits hash, control
  period, units): a mismatch is a ``ConfigError``, no answer a ``LinkLostError``;
- ``activate()`` sends ``activate`` with this client's random 63-bit id and waits for
  a state naming it as owner; a driver owned by another client refuses
  (``LifecycleError``);
- ``write()`` is paced by the driver's clock: it waits for a state newer than the
  one the previous command answered, then publishes one command referring to it, so a
  loop of ``write()`` calls runs at the driver's control period. It raises
  ``LinkLostError`` when no state arrived for ``timeout`` s or the driver released
  this client (watchdog). The command is *armed* while ``write()`` waits: zenoh's
  receive thread publishes it the moment the state arrives (if the state is the
  newest and names this client as owner), before waking the waiting thread, so
  that wake-up (tens of µs on a loaded host) is not in the state→command round
  trip. A state that arrived before ``write()`` was called is answered by
  ``write()`` itself, as is one the receive thread declined (``write()`` raises);
- ``read()`` returns the newest state (``LinkLostError`` if older than ``timeout``).

While active and idle (the caller computes, saves files, …) a keep-alive thread
re-sends the last command, a hold, every ``keepalive_period``; if this process dies
the driver's watchdog stops the robot.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time

import numpy as np
import zenoh
from pydantic import Field

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Flag, Kind
from kinlearn.drivers.cpu_latency import CpuLatencyRequest
from kinlearn.drivers.zenoh_config import LinkOptions, keys, open_session
from kinlearn.drivers.zenoh_link import LatestMessage
from kinlearn.errors import ConfigError, LifecycleError, LinkLostError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.description import RobotDescription, check_identity
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import Robot
from kinlearn.hal.samples import JointSample

log = logging.getLogger(__name__)


def check_description(config: RobotConfig, actual: RobotDescription) -> None:
    """Raise ``ConfigError`` unless the driver serves the robot this config describes."""
    expected = config.robot_description()
    try:
        check_identity(expected.identity(), actual.identity(), what="config", against="driver")
    except Exception as err:
        raise ConfigError(str(err), file=config.source, field="robot identity") from None
    if abs(expected.control_period - actual.control_period) > 1e-9:
        raise ConfigError(
            f"driver runs at a {actual.control_period:g} s control period, the config "
            f"says {expected.control_period:g} s",
            file=config.source,
            field="control_period",
        )
    if expected.units != actual.units:
        raise ConfigError(
            f"driver units {actual.units} differ from {expected.units}",
            file=config.source,
            field="units",
        )


class ZenohRobot(Robot):
    realtime = True

    class Options(LinkOptions):
        prefix: str = Field("kinlearn", description="key expression prefix")
        timeout: float = Field(0.25, gt=0, description="s without state before LinkLostError")
        connect_timeout: float = Field(5.0, gt=0, description="s to wait for the driver")
        keepalive_period: float = Field(0.05, gt=0, description="s idle before holding")
        history: int = Field(64, ge=1, description="states kept for read_since()")
        cpu_latency: int | None = Field(
            None, ge=0, description="µs: hold this CPU wake-up latency limit while configured"
        )
        pose_sensor: bool = Field(True, description="pose_sensor() uses the driver's tracker")

    def __init__(self, config: RobotConfig, options: Options | None = None) -> None:
        super().__init__()
        self.config = config
        self.options = options or self.Options()
        self.client_id = secrets.randbits(63) | 1
        self.keys = keys(config.name, self.options.prefix)
        self._dof = len(config.controls)
        self._session = None
        self._handles: list = []
        self._rx: LatestMessage | None = None
        self._cmd_seq = 0  # = commands sent (writes + keep-alive holds)
        self._ctl_seq = 0
        self._last_read_seq = -1
        self._answered = 0  # state seq the last command answered
        self._armed: codec.PreparedCommand | None = None  # write()'s, until a state takes it
        self._arm_lock = threading.Lock()  # _armed, _answered; taken before _send_lock
        self.commands_on_receive = 0  # writes the receive thread answered
        self._send_lock = threading.Lock()
        self._last_sent = 0.0
        self._keepalive: threading.Thread | None = None
        self._active = threading.Event()
        self._theta_hold: np.ndarray | None = None
        self.driver_info: dict = {}
        self._latency: CpuLatencyRequest | None = None

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> ZenohRobot:
        """``options``: ``backend_options`` as the registry validated them."""
        return cls(config, options)

    def pose_sensor(self) -> PoseSensor:
        from kinlearn.drivers.zenoh_pose_sensor import ZenohPoseSensor

        o = self.options
        return ZenohPoseSensor(
            self.config,
            ZenohPoseSensor.Options(
                **o.model_dump(
                    include={"endpoint", "allow_remote", "tls", "auth", "prefix", "low_latency"}
                ),
                timeout=o.timeout,
                connect_timeout=o.connect_timeout,
            ),
        )

    # -- hooks --------------------------------------------------------------------
    def _configure(self) -> RobotDescription:
        o = self.options
        dof = self._dof
        self._session = open_session(o, listen=False)
        self._rx = LatestMessage(
            Kind.STATE, dof=dof, what=f"{self.keys['state']}", history=o.history
        )
        # Direct: _on_state runs on zenoh's receive thread, not on a Python thread fed
        # by a channel; one thread wake-up less in the state→command round trip.
        state_handler = zenoh.handlers.Callback(self._on_state, indirect=False)
        self._handles.append(self._session.declare_subscriber(self.keys["state"], state_handler))
        # Commands must not be dropped under load (zenoh's default congestion control).
        self._command_pub = self._session.declare_publisher(
            self.keys["command"],
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._control_pub = self._session.declare_publisher(
            self.keys["control"], congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._handles += [self._command_pub, self._control_pub]
        description = self._query_description()
        check_description(self.config, description)
        # A state must flow before we call the driver alive.
        self._rx.wait_newer(0, timeout=o.connect_timeout)
        self._latency = CpuLatencyRequest.for_backend(o.cpu_latency, file=self.config.source)
        return self.config.robot_description()

    def _query_description(self) -> RobotDescription:
        deadline = time.monotonic() + self.options.connect_timeout
        last_error = "no answer"
        while time.monotonic() < deadline:
            for reply in self._session.get(self.keys["description"], timeout=0.5):
                if reply.ok is None:
                    continue
                try:
                    description, self.driver_info = codec.decode_description(
                        reply.ok.payload.to_bytes()
                    )
                    return description
                except CodecError as err:
                    last_error = str(err)
            time.sleep(0.05)
        raise LinkLostError(
            f"no kinlearn driver answers {self.keys['description']} at "
            f"{self.options.endpoint} ({last_error})"
        )

    def _read(self) -> JointSample:
        msg = self._rx.latest(timeout=self.options.timeout)
        if msg.seq == self._last_read_seq and not msg.has(Flag.VALID):
            msg = self._rx.wait_newer(msg.seq, timeout=self.options.timeout)  # next cycle
        self._last_read_seq = msg.seq
        return self._sample(msg)

    @staticmethod
    def _sample(msg: codec.Message) -> JointSample:
        return JointSample(t=msg.t, theta=msg.values, valid=msg.has(Flag.VALID), seq=msg.seq)

    def _read_since(self, seq: int) -> list[JointSample]:
        return [self._sample(m) for m in self._rx.since(seq, timeout=self.options.timeout)]

    def _send_control(self, activate: bool) -> None:
        with self._send_lock:
            self._ctl_seq += 1
            self._control_pub.put(
                codec.control(
                    self._ctl_seq, time.monotonic(), client=self.client_id, activate=activate
                )
            )

    def _activate(self, hold: np.ndarray) -> None:
        self._send_control(True)
        deadline = time.monotonic() + self.options.connect_timeout
        seq = self._rx.latest(timeout=self.options.timeout).seq
        seen = 0
        while True:
            msg = self._rx.wait_newer(seq, timeout=self.options.timeout)
            seq, seen = msg.seq, seen + 1
            if msg.has(Flag.ACTIVE) and msg.client == self.client_id:
                break
            # States sent before our request arrived may show the old owner: wait 3.
            if msg.has(Flag.ACTIVE) and seen >= 3:
                raise LifecycleError(f"driver {self.keys['state']} is activated by another client")
            if time.monotonic() > deadline:
                raise LinkLostError("driver did not confirm activation")
        self._answered = seq
        self._theta_hold = np.array(hold, dtype=np.float64)
        self._last_sent = time.monotonic()
        self._active.set()
        self._keepalive = threading.Thread(target=self._keep_alive, daemon=True)
        self._keepalive.start()

    def _send_prepared(self, prepared: codec.PreparedCommand, ref: int) -> None:
        with self._send_lock:
            self._cmd_seq += 1
            self._command_pub.put(prepared.finish(self._cmd_seq, time.monotonic(), ref))
            self._last_sent = time.monotonic()

    def _send_command(self, theta: np.ndarray, ref: int) -> None:
        self._send_prepared(codec.PreparedCommand(theta, client=self.client_id), ref)

    def _on_state(self, sample: zenoh.Sample) -> None:
        """zenoh's receive thread: answer the armed command first, then store the state."""
        data = sample.payload.to_bytes()
        if self._armed is not None:
            try:
                self._answer_armed(data)
            except Exception:  # never raise into zenoh; write() answers the state instead
                log.exception("%s: answering the state failed", self.keys["state"])
        self._rx.on_payload(data)

    def _answer_armed(self, data: bytes) -> None:
        """Publish the armed command for this state, from its checked header alone.

        The state→command round trip runs through here: on this machine every
        Python line after a wake-up costs several µs, so no value array, no lock
        but the arm lock, and the command is pre-encoded (``PreparedCommand``).
        """
        try:
            head = codec.decode_header(data, dof=self._dof)
        except CodecError:
            return  # on_payload counts it
        if head.kind is not Kind.STATE or not (
            head.flags & Flag.ACTIVE and head.client == self.client_id
        ):
            return  # write() wakes on it and raises if the driver released us
        # Only the newest state: an out-of-order one is left to on_payload to drop.
        # After a silence there is no newest: write() decides.
        newest = self._rx.newest_seq(timeout=self.options.timeout)
        if newest is None or head.seq <= newest:
            return
        with self._arm_lock:
            armed = self._armed
            if armed is None or head.seq <= self._answered or not self._active.is_set():
                return
            self._send_prepared(armed, head.seq)  # raises: left armed for write()
            self._armed = None
            self._answered = head.seq
            self._theta_hold = armed.theta
            self.commands_on_receive += 1

    def _write(self, theta: np.ndarray) -> None:
        theta = np.array(theta, dtype=np.float64)
        prepared = codec.PreparedCommand(theta, client=self.client_id)
        with self._arm_lock:
            answered = self._answered
            self._armed = prepared
        try:
            msg = self._rx.wait_newer(answered, timeout=self.options.timeout)
        finally:
            with self._arm_lock:
                sent = self._armed is not prepared
                self._armed = None
        if sent:  # the receive thread answered a state with it
            return
        with self._arm_lock:
            if not (msg.has(Flag.ACTIVE) and msg.client == self.client_id):
                why = (
                    "its watchdog stopped the robot" if msg.has(Flag.WATCHDOG) else "it released us"
                )
                self._active.clear()
                raise LinkLostError(
                    f"driver {self.keys['state']} no longer takes our commands: {why}"
                )
            # Not armed any more, so the receive thread left _answered alone: msg is newer.
            self._answered = msg.seq
            self._theta_hold = theta
            self._send_prepared(prepared, msg.seq)

    def _keep_alive(self) -> None:
        period = self.options.keepalive_period
        while self._active.is_set():
            time.sleep(period / 2)
            if not self._active.is_set():
                break
            if time.monotonic() - self._last_sent < period:
                continue
            try:
                latest = self._rx.latest(timeout=self.options.timeout)
            except LinkLostError:
                continue  # nothing to hold against; the caller's next call raises
            self._send_command(self._theta_hold, latest.seq)

    def _deactivate(self) -> None:
        self._active.clear()
        with self._arm_lock:
            self._armed = None
        if self._keepalive is not None:
            self._keepalive.join(timeout=1.0)
        self._send_control(False)

    def _close(self) -> None:
        self._active.clear()
        if self._latency is not None:
            self._latency.close()
        if self._session is not None:
            for handle in self._handles:
                try:
                    handle.undeclare()
                except Exception:
                    pass
            self._session.close()
            self._session = None
