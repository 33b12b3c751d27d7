"""``ZenohRobot``: the HAL backend for a robot behind a kinlearn Zenoh driver.

Lifecycle on the wire:

- ``configure()`` opens a client session to ``endpoint`` (loopback unless
  ``allow_remote``), subscribes to the state, queries the driver's description and
  checks it against this config (identity = name + controls + limits hash, control
  period, units): a mismatch is a ``ConfigError``, no answer a ``LinkLostError``, and
  two different answers (another session posing as the driver) a ``LinkLostError``;
- ``activate()`` opens a session (``session_keys``): it queries the control key with
  an ephemeral public key, takes the driver's key from the one answer (two answers:
  refused, an impostor is on the endpoint), derives the session keys and waits for a
  state signed for the session that shows it owns the robot. A driver owned by another
  client refuses (``LifecycleError``). From then on only states signed for this
  session count (``LatestMessage.trust``); commands and the deactivation are signed;
- ``write()`` is paced by the driver's clock: it waits for a state newer than the
  one the previous command answered, then publishes one command referring to it, so a
  loop of ``write()`` calls runs at the driver's control period. It raises
  ``LinkLostError`` when no state arrived for ``timeout`` s or the driver released
  this client (watchdog). The command is *armed* while ``write()`` waits: zenoh's
  receive thread publishes it the moment the state arrives (if the state is the
  newest, signed for this session and shows it owns the robot), before waking the
  waiting thread, so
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
import threading
import time

import numpy as np
import zenoh
from pydantic import Field

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Flag, Kind
from kinlearn.drivers.cpu_latency import CpuLatencyRequest
from kinlearn.drivers.keep_alive import KeepAlive
from kinlearn.drivers.session_keys import KeyPair, SessionKeys
from kinlearn.drivers.zenoh_config import LinkOptions, keys
from kinlearn.drivers.zenoh_link import LatestMessage
from kinlearn.drivers.zenoh_session import open_session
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
        self.keys = keys(config.name, self.options.prefix)
        self._session_keys: SessionKeys | None = None  # this activation's
        self._sensors: list = []  # pose sensors made by pose_sensor()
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
        self._active = threading.Event()
        self._keepalive = KeepAlive(
            active=self._active,
            period=self.options.keepalive_period,
            last_sent=lambda: self._last_sent,
            hold=self._send_hold,
        )
        self._theta_hold: np.ndarray | None = None
        self.driver_info: dict = {}
        self._latency: CpuLatencyRequest | None = None

    @property
    def tag(self) -> int | None:
        """The public name of this activation's session (None while not activated)."""
        return None if self._session_keys is None else self._session_keys.tag

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> ZenohRobot:
        """``options``: ``backend_options`` as the registry validated them."""
        return cls(config, options)

    def pose_sensor(self) -> PoseSensor:
        from kinlearn.drivers.zenoh_pose_sensor import ZenohPoseSensor

        o = self.options
        sensor = ZenohPoseSensor(
            self.config,
            ZenohPoseSensor.Options(
                **o.model_dump(
                    include={"endpoint", "allow_remote", "tls", "auth", "prefix", "low_latency"}
                ),
                timeout=o.timeout,
                connect_timeout=o.connect_timeout,
            ),
        )
        self._sensors.append(sensor)  # follows this robot's sessions
        return sensor

    # -- hooks --------------------------------------------------------------------
    def _configure(self) -> RobotDescription:
        o = self.options
        dof = self._dof
        self._session = open_session(o, listen=False)
        self._rx = LatestMessage(
            Kind.STATE,
            dof=dof,
            what=f"{self.keys['state']}",
            period=self.config.control_period,
            history=o.history,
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
        self._handles.append(self._command_pub)
        description = self._query_description()
        check_description(self.config, description)
        # A state must flow before we call the driver alive.
        self._rx.wait_newer(0, timeout=o.connect_timeout)
        self._latency = CpuLatencyRequest.for_backend(o.cpu_latency, file=self.config.source)
        return self.config.robot_description()

    def _ask(self, key: str, *, payload: bytes | None = None, timeout: float) -> list[bytes]:
        """Every answer to a query on ``key``: all queryables, no consolidation.

        A driver is the only session that may answer its keys; a second answer means
        another session poses as it, so the callers refuse rather than pick one.
        """
        replies = self._session.get(
            key,
            payload=payload,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def _impostor(self, key: str, n: int) -> LinkLostError:
        return LinkLostError(
            f"{n} sessions answer {key} at {self.options.endpoint}: another process poses "
            "as the driver; refusing (run the driver with authentication and access control)"
        )

    def _query_description(self) -> RobotDescription:
        deadline = time.monotonic() + self.options.connect_timeout
        last_error = "no answer"
        while time.monotonic() < deadline:
            answers = set(self._ask(self.keys["description"], timeout=0.5))
            if len(answers) > 1:
                raise self._impostor(self.keys["description"], len(answers))
            for payload in answers:
                try:
                    description, self.driver_info = codec.decode_description(payload)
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

    def _answer(self, request: bytes, tag: int, seq: int, *, timeout: float):
        """The driver's one reply to control ``request`` as ``(message, raw)``, or None."""
        answers = []
        for payload in self._ask(self.keys["control"], payload=request, timeout=timeout):
            try:
                msg = codec.decode(payload, dof=self._dof)
            except CodecError:
                continue
            if msg.kind is Kind.REPLY and msg.tag == tag and msg.ref == seq:
                answers.append((msg, payload))
        if len(answers) > 1:
            raise self._impostor(self.keys["control"], len(answers))
        return answers[0] if answers else None

    def _activate(self, hold: np.ndarray) -> None:
        o = self.options
        pair = KeyPair()
        self._ctl_seq += 1
        seq = self._ctl_seq
        request = codec.activate(seq, time.monotonic(), public_key=pair.public)
        tag = codec.decode(request).tag
        answer = self._answer(request, tag, seq, timeout=o.connect_timeout)
        if answer is None:
            raise LinkLostError(
                f"driver {self.keys['control']} did not answer the activation (with access "
                "control on, only an operator's activation reaches it)"
            )
        msg, raw = answer
        if msg.has(Flag.REFUSED):
            raise LifecycleError(f"driver {self.keys['state']} is activated by another client")
        try:
            session = pair.session(msg.key, client_side=True)
        except (TypeError, ValueError) as err:
            raise LinkLostError(f"driver's activation answer is unusable: {err}") from None
        if not codec.signed_by(raw, session.driver_to_client):
            raise LinkLostError("driver's activation answer does not verify")
        self._session_keys = session
        self._rx.trust(session.tag, session.driver_to_client)
        for sensor in self._sensors:
            sensor.trust(session.tag, session.driver_to_client)
        try:
            state = self._confirmed(session, hold)
        except BaseException:
            self._distrust()
            self._send_deactivate(session)  # the driver may have granted it
            raise
        self._answered = state.seq
        self._theta_hold = np.array(hold, dtype=np.float64)
        self._last_sent = time.monotonic()
        self._active.set()
        self._keepalive.start()

    def _confirmed(self, session: SessionKeys, hold: np.ndarray) -> codec.Message:
        """The first state signed for ``session`` that shows it owns the robot, checked
        against ``hold`` (read before the session existed, so unchecked until now)."""
        o = self.options
        deadline = time.monotonic() + o.connect_timeout
        state = self._rx.wait_newer(-1, timeout=o.connect_timeout)
        while not (state.has(Flag.ACTIVE) and state.tag == session.tag):
            if time.monotonic() > deadline:
                raise LinkLostError("driver did not confirm the activation")
            state = self._rx.wait_newer(state.seq, timeout=o.timeout)
        d = self.config.robot_description()
        step = d.velocity * d.control_period * 4.0  # the driver's command step
        if state.has(Flag.VALID) and np.any(np.abs(state.values - hold) > step):
            raise LinkLostError(
                "the state read before activation is not where the driver's signed state "
                "puts the robot (a forged state on the endpoint?); deactivated"
            )
        return state

    def _send_prepared(self, prepared: codec.PreparedCommand, ref: int) -> None:
        with self._send_lock:
            self._cmd_seq += 1
            self._command_pub.put(prepared.finish(self._cmd_seq, time.monotonic(), ref))
            self._last_sent = time.monotonic()

    def _prepare(self, theta: np.ndarray) -> codec.PreparedCommand:
        keys = self._session_keys
        return codec.PreparedCommand(theta, tag=keys.tag, key=keys.client_to_driver)

    def _send_command(self, theta: np.ndarray, ref: int) -> None:
        self._send_prepared(self._prepare(theta), ref)

    def _on_state(self, sample: zenoh.Sample) -> None:
        """zenoh's receive thread: answer the armed command first, then store the state."""
        data = sample.payload.to_bytes()
        verified = False
        if self._armed is not None:
            try:
                verified = self._answer_armed(data)
            except Exception:  # never raise into zenoh; write() answers the state instead
                log.exception("%s: answering the state failed", self.keys["state"])
        self._rx.on_payload(data, verified=verified)

    def _answer_armed(self, data: bytes) -> bool:
        """Publish the armed command for this state, from its checked header alone.

        The state→command round trip runs through here: on this machine every
        Python line after a wake-up costs several µs, so no value array, no lock
        but the arm lock, and the command is pre-encoded (``PreparedCommand``).
        Returns whether ``data`` was found signed for this session (so that
        ``on_payload`` need not check the MAC again).
        """
        keys = self._session_keys
        try:
            head = codec.decode_header(data, dof=self._dof)
        except CodecError:
            return False  # on_payload counts it
        if keys is None or head.kind is not Kind.STATE or head.tag != keys.tag:
            return False
        if not codec.signed_by(data, keys.driver_to_client):
            return False  # a forgery: on_payload counts it
        if not head.flags & Flag.ACTIVE:
            return True  # write() wakes on it and raises: the driver released us
        # Only the newest state: an out-of-order one is left to on_payload to drop.
        # After a silence there is no newest: write() decides.
        newest = self._rx.newest_seq(timeout=self.options.timeout)
        if newest is None or head.seq <= newest:
            return True
        with self._arm_lock:
            armed = self._armed
            if armed is None or head.seq <= self._answered or not self._active.is_set():
                return True
            self._send_prepared(armed, head.seq)  # raises: left armed for write()
            self._armed = None
            self._answered = head.seq
            self._theta_hold = armed.theta
            self.commands_on_receive += 1
        return True

    def _write(self, theta: np.ndarray) -> None:
        theta = np.array(theta, dtype=np.float64)
        prepared = self._prepare(theta)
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
            if not (msg.has(Flag.ACTIVE) and msg.tag == self.tag):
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

    def _send_hold(self) -> None:
        try:
            latest = self._rx.latest(timeout=self.options.timeout)
        except LinkLostError:
            return  # nothing to hold against; the caller's next call raises
        self._send_command(self._theta_hold, latest.seq)

    def _deactivate(self) -> None:
        self._active.clear()
        with self._arm_lock:
            self._armed = None
        self._keepalive.stop()
        keys = self._session_keys
        try:
            if keys is not None:
                self._send_deactivate(keys)
        finally:
            self._distrust()

    def _distrust(self) -> None:
        self._rx.distrust()
        for sensor in self._sensors:
            sensor.distrust()
        self._session_keys = None

    def _send_deactivate(self, keys: SessionKeys) -> None:
        """Send the signed deactivation; a lost answer is no failure (the watchdog releases)."""
        with self._send_lock:
            self._ctl_seq += 1
            seq = self._ctl_seq
        request = codec.deactivate(seq, time.monotonic(), tag=keys.tag, key=keys.client_to_driver)
        try:
            self._answer(request, keys.tag, seq, timeout=min(self.options.timeout, 0.5))
        except LinkLostError as err:
            log.warning("deactivation: %s", err)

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
