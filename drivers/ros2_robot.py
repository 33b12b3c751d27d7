"""``Ros2Robot``: the HAL backend for a ros2_control arm, over Zenoh, with no ROS installed.

The arm runs under ROS 2 (Jazzy or Kilted) with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``;
kinlearn joins its graph through the Zenoh router (``rmw_zenohd``) as a node of its own
(``backend_options.node``, default ``kinlearn``) speaking rmw_zenoh's wire format
(:mod:`~kinlearn.drivers.ros2_wire`, rmw_zenoh_cpp >= 0.2.4):

- subscribes to ``sensor_msgs/msg/JointState`` on ``joint_states`` (``/joint_states``,
  as joint_state_broadcaster publishes it) and reads the positions **by name**
  (``joint_names``: the ROS name of each control, in the config's order);
- publishes ``std_msgs/msg/Float64MultiArray`` to a forward_command_controller (e.g.
  ``position_controllers/JointGroupPositionController``) on ``/<controller>/commands``,
  values in **the controller's joint order** (``controller_joints``, its ``joints``
  parameter); non-finite values are never sent (only ros2_controllers 5.4+ drop them).

Lifecycle:

- ``configure()`` opens the session, waits for a JointState naming every joint in
  ``joint_names`` (names it lacks are a ``ConfigError`` on that field), follows that
  publisher (its GID) from then on, checks that JointStates come once per
  ``control_period`` (the pace of ``write()``; a mismatch is a ``ConfigError`` on
  ``control_period``) and that the controller subscribes to the command topic;
- ``activate()`` needs a JointState younger than ``timeout`` and sends the measured
  state as the first command (the robot holds where it is);
- ``write()`` is paced by the robot: it waits for a JointState newer than the one the
  previous command answered and answers it. The command is *armed* while ``write()``
  waits, so zenoh's receive thread publishes it the moment the JointState arrives, before
  decoding it (the command does not depend on it: it only sets the pace). A command is
  never sent sooner after the previous one than the velocity limit allows for the step
  between them, so a JointState topic faster than ``control_period`` cannot speed the
  arm up;
- ``read()`` returns the newest JointState as a ``JointSample``: ``t`` = its
  ``header.stamp`` (s, the robot's ROS clock); fresh means *received* within ``timeout``
  on this host's monotonic clock; not finite → ``valid = False``.

While active and idle a keep-alive re-sends the last command every ``keepalive_period``
(a hold; a forward_command_controller holds the last command anyway).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
from pydantic import Field, field_validator

from kinlearn.drivers.cpu_latency import CpuLatencyRequest
from kinlearn.drivers.keep_alive import KeepAlive
from kinlearn.drivers.ros2_inbox import SequenceCheck, TopicInbox
from kinlearn.drivers.ros2_messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    MessageError,
    decode_joint_state,
    encode_commands,
    prepare,
    type_hash,
)
from kinlearn.drivers.ros2_node import Ros2Link, Ros2Session, TopicQos, TrackerTopic
from kinlearn.drivers.ros2_wire import (
    Attachment,
    check_node_name,
    check_topic_name,
    dds_type_name,
)
from kinlearn.errors import ConfigError, LimitError, LinkLostError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.description import RobotDescription
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import Robot
from kinlearn.hal.samples import JointSample

log = logging.getLogger(__name__)


class Ros2Robot(Robot):
    realtime = True

    class Options(Ros2Link):
        node: str = Field("kinlearn", description="this side's node name")
        joint_states: str = "/joint_states"
        joint_states_qos: TopicQos = TopicQos()
        controller: str = Field(
            "forward_position_controller", description="the forward_command_controller's name"
        )
        commands: str | None = Field(None, description="default /<controller>/commands")
        commands_qos: TopicQos = TopicQos()
        joint_names: list[str] | None = Field(
            None, description="ROS joint name of each control, in the config's order"
        )
        controller_joints: list[str] | None = Field(
            None, description="the controller's `joints` parameter (default: joint_names)"
        )
        tracker: TrackerTopic | None = Field(None, description="the tip tracker's PoseStamped")
        timeout: float = Field(0.25, gt=0, le=60, description="s without JointState → link lost")
        connect_timeout: float = Field(5.0, gt=0, le=600)
        keepalive_period: float = Field(0.05, gt=0, le=10, description="s idle before a hold")
        history: int = Field(64, ge=1, le=100_000, description="states kept for read_since()")
        rate_tolerance: float = Field(
            0.2,
            gt=0,
            lt=1,
            description="JointState period within this fraction of the control_period",
        )
        cpu_latency: int | None = Field(
            None, ge=0, description="µs: hold this CPU wake-up latency limit while configured"
        )

        @field_validator("joint_states", "commands")
        @classmethod
        def _topic(cls, v: str | None) -> str | None:
            return None if v is None else check_topic_name(v)

        @field_validator("node", "controller")
        @classmethod
        def _node(cls, v: str) -> str:
            return check_node_name(v)

        @property
        def commands_topic(self) -> str:
            return self.commands or f"/{self.controller}/commands"

    def __init__(self, config: RobotConfig, options: Options | None = None) -> None:
        super().__init__()
        prepare()  # rosbags' definitions now, not in configure() (a real-time caller's guard)
        self.config = config
        self.options = o = options or self.Options()
        controls = list(config.controls)
        self.joint_names = list(o.joint_names or controls)
        self.controller_joints = list(o.controller_joints or self.joint_names)
        self._check_joint_sets(controls)
        # command values in the controller's order = theta[self._command_order]
        self._command_order = np.array([self.joint_names.index(n) for n in self.controller_joints])
        self._dof = len(controls)
        d = config.robot_description()
        self._inv_velocity = 1.0 / d.velocity
        period = config.control_period
        self._seq_check = SequenceCheck(
            max_jump=max(64, int(4 * o.timeout / period)), resync=o.timeout
        )
        self._inbox: TopicInbox[JointSample] = TopicInbox(o.joint_states, history=o.history)
        self._last_read_seq = -1
        self._session: Ros2Session | None = None
        self._pub = None
        self._sub = None
        self._publisher_gid: bytes | None = None  # the JointState publisher followed
        self._name_cache: tuple[tuple[str, ...], np.ndarray] | None = None
        self._seen_names: set[str] = set()
        self._stamps: list[float] = []  # JointState stamps seen while configuring
        self._configuring = False
        # counters
        self.malformed = 0
        self.stale = 0
        self.foreign = 0  # samples with our joints from another publisher (ignored)
        self.commands_sent = 0
        self.commands_on_receive = 0
        self.answer_log: list[tuple[int, int]] | None = None  # (command seq, JointState seq)
        # write path
        self._arm_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._armed: bytes | None = None
        self._armed_theta: np.ndarray | None = None
        self._taken: bytes | None = None  # the armed payload the receive thread sent
        self._answered = 0  # JointState attachment seq the last command answered
        self._earliest = 0.0  # monotonic time the armed command may go out
        self._last_send = 0.0
        self._sent_theta: np.ndarray | None = None
        self._hold_payload: bytes | None = None
        self._active = threading.Event()
        self._keepalive = KeepAlive(
            active=self._active,
            period=self.options.keepalive_period,
            last_sent=lambda: self._last_send,
            hold=self._send_hold,
        )
        self._latency: CpuLatencyRequest | None = None

    def _check_joint_sets(self, controls: list[str]) -> None:
        file = self.config.source
        names, ctrl = self.joint_names, self.controller_joints
        if len(names) != len(controls) or len(set(names)) != len(names):
            raise ConfigError(
                f"needs {len(controls)} distinct names (one per control {controls}), got {names}",
                file=file,
                field="backend_options.joint_names",
            )
        if sorted(ctrl) != sorted(names):
            missing = [n for n in names if n not in ctrl]
            extra = [n for n in ctrl if n not in names]
            parts = [
                f"misses {missing}" if missing else "",
                f"has unknown {extra}" if extra else "",
            ]
            dup = len(set(ctrl)) != len(ctrl)
            raise ConfigError(
                "must list each joint of joint_names once: "
                + "; ".join(p for p in parts if p)
                + ("; has duplicates" if dup and not (missing or extra) else ""),
                file=file,
                field="backend_options.controller_joints",
            )

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> Ros2Robot:
        """``options``: ``backend_options`` as the registry validated them."""
        return cls(config, options)

    def pose_sensor(self) -> PoseSensor:
        from kinlearn.drivers.ros2_pose_sensor import Ros2PoseSensor

        o = self.options
        if o.tracker is None:
            raise ConfigError(
                "the ros2 backend needs its tracker's topic (backend_options.tracker.topic) "
                "or a pose_sensor section",
                file=self.config.source,
                field="backend_options.tracker",
            )
        link = o.model_dump(include=set(Ros2Link.model_fields))
        return Ros2PoseSensor(
            self.config,
            Ros2PoseSensor.Options(
                **link, **o.tracker.model_dump(), connect_timeout=o.connect_timeout
            ),
            field_prefix="backend_options.tracker",
        )

    # -- receive ----------------------------------------------------------------------
    def _theta(self, names: tuple[str, ...], position: np.ndarray) -> np.ndarray:
        cache = self._name_cache
        if cache is None or cache[0] != names:
            index = {n: i for i, n in enumerate(names)}
            if not all(n in index for n in self.joint_names):
                if self._configuring:
                    self._seen_names.update(names)
                raise MessageError(
                    f"JointState lacks {[n for n in self.joint_names if n not in index]}"
                )
            cache = (names, np.array([index[n] for n in self.joint_names]))
            self._name_cache = cache
        return position[cache[1]]

    def _on_joint_state(self, payload: bytes, att: Attachment, received: float) -> None:
        """zenoh's receive thread: check the attachment, answer the armed command, store."""
        locked = self._publisher_gid
        if locked is not None and att.gid != locked:
            self._other_publisher(payload)
            return
        why = self._seq_check.check(att.gid, att.sequence_number, received)
        if why is not None:
            self.stale += 1
            log.debug("%s: %s", self._inbox.what, why)
            return
        if self._armed is not None:
            self._answer_armed(att, received)
        try:
            msg = decode_joint_state(payload)
            theta = self._theta(msg.names, msg.position)
        except MessageError as err:
            self.malformed += 1
            log.debug("%s: rejected: %s", self._inbox.what, err)
            return
        if locked is None:
            if not self._configuring:
                return
            self._publisher_gid = att.gid
        valid = bool(np.isfinite(theta).all())
        stamp = msg.stamp
        if self._configuring:
            self._stamps.append(stamp)
        self._inbox.store(
            lambda seq: JointSample(t=stamp, theta=theta, valid=valid, seq=seq),
            received=received,
            source_seq=att.sequence_number,
            source_stamp=att.source_timestamp,
        )

    def _other_publisher(self, payload: bytes) -> None:
        """Another node publishing on the topic: fine unless it names our joints."""
        try:
            names = decode_joint_state(payload).names
        except MessageError:
            return
        if any(n in self.joint_names for n in names):
            self.foreign += 1
            if self.foreign in (1, 1000):
                log.warning(
                    "%s: another publisher also reports joints of this robot; ignored",
                    self._inbox.what,
                )

    def _answer_armed(self, att: Attachment, received: float) -> None:
        """Publish the armed command for this JointState (before decoding it)."""
        with self._arm_lock:
            armed = self._armed
            if armed is None or not self._active.is_set() or received < self._earliest:
                return  # write() answers (after the spacing the velocity limit needs)
            if att.sequence_number <= self._answered:
                return
            try:
                self._send(armed, self._armed_theta, answers=att.sequence_number)
            except Exception:  # never raise into zenoh; write() sends it instead
                log.exception("%s: answering the JointState failed", self._inbox.what)
                return
            self._armed = None
            self._taken = armed
            self._answered = att.sequence_number
            self.commands_on_receive += 1
        self._inbox.poke()

    # -- send -------------------------------------------------------------------------
    def _send(self, payload: bytes, theta: np.ndarray, *, answers: int) -> None:
        with self._send_lock:
            att = self._pub.put(payload)
            self._last_send = time.monotonic()
            self._sent_theta = theta
            self._hold_payload = payload
            self.commands_sent += 1
        if self.answer_log is not None:
            self.answer_log.append((att.sequence_number, answers))

    def _payload(self, theta: np.ndarray) -> bytes:
        try:
            return encode_commands(theta[self._command_order])
        except ValueError as err:  # the HAL refused it already; never send one
            raise LimitError(str(err)) from None

    # -- hooks ------------------------------------------------------------------------
    def _configure(self) -> RobotDescription:
        o = self.options
        self._session = Ros2Session(o, file=self.config.source, prefix="backend_options")
        try:
            node = self._session.node(o.node)
            self._configuring = True
            self._sub = node.subscription(
                o.joint_states,
                JOINT_STATE,
                o.joint_states_qos.qos(),
                self._on_joint_state,
                direct=True,
            )
            self._pub = node.publisher(
                o.commands_topic, FLOAT64_MULTI_ARRAY, o.commands_qos.qos(), express=True
            )
            self._wait_for_robot()
            self._check_rate()
            self._wait_for_controller()
            self._latency = CpuLatencyRequest.for_backend(o.cpu_latency, file=self.config.source)
        except BaseException:
            self._configuring = False
            self._close()
            raise
        self._configuring = False
        return self.config.robot_description()

    def _wait_for_robot(self) -> None:
        o = self.options
        try:
            self._inbox.wait_newer(0, timeout=o.connect_timeout)
        except LinkLostError:
            if self._seen_names:
                missing = [n for n in self.joint_names if n not in self._seen_names]
                raise ConfigError(
                    f"no JointState on {o.joint_states} names {missing} (the robot reports "
                    f"{sorted(self._seen_names)})",
                    file=self.config.source,
                    field="backend_options.joint_names",
                ) from None
            why = self._mismatch("MP", o.joint_states, JOINT_STATE)
            raise LinkLostError(
                f"no JointState on {o.joint_states}{why} (key {self._sub.key}) through the router "
                f"at {o.endpoint} within {o.connect_timeout:g} s: is the robot running with "
                "RMW_IMPLEMENTATION=rmw_zenoh_cpp, the same ROS_DOMAIN_ID and router?"
            ) from None

    def _check_rate(self) -> None:
        """JointStates must come once per control period: they pace ``write()``."""
        o = self.options
        period = self.config.control_period
        deadline = time.monotonic() + min(o.connect_timeout, max(1.0, 40 * period))
        while len(self._stamps) < 21 and time.monotonic() < deadline:
            time.sleep(period)
        stamps = np.array(self._stamps)
        if stamps.size < 3:
            raise LinkLostError(f"{o.joint_states}: JointStates stopped while configuring")
        measured = float(np.median(np.diff(stamps)))
        if not abs(measured - period) <= o.rate_tolerance * period:
            raise ConfigError(
                f"the robot publishes {o.joint_states} every {measured * 1e3:.3g} ms (by its "
                f"stamps) but control_period is {period * 1e3:.3g} ms: write() is paced by "
                "JointStates, so set control_period to the controller manager's update period",
                file=self.config.source,
                field="control_period",
            )

    def _mismatch(self, kind: str, topic: str, msgtype: str) -> str:
        """Why a topic is silent, if the graph shows its endpoints with another type."""
        others = [
            (node, t, h)
            for node, t, h in self._session.endpoints(kind, topic)
            if (t, h) != (dds_type_name(msgtype), type_hash(msgtype))
        ]
        if not others:
            return ""
        node, t, h = others[0]
        return f" (node {node!r} has it as {t} {h}: another type or version, so no data flows)"

    def _wait_for_controller(self) -> None:
        """The controller's subscription must be in the graph (rmw's matched subscriptions)."""
        o = self.options
        topic = o.commands_topic
        want = (dds_type_name(FLOAT64_MULTI_ARRAY), type_hash(FLOAT64_MULTI_ARRAY))
        deadline = time.monotonic() + o.connect_timeout
        while True:
            subs = self._session.endpoints("MS", topic)
            if any((t, h) == want for _, t, h in subs):
                return
            if time.monotonic() > deadline:
                why = self._mismatch("MS", topic, FLOAT64_MULTI_ARRAY)
                raise ConfigError(
                    f"no forward_command_controller subscribes to {topic} "
                    f"(std_msgs/msg/Float64MultiArray){why}: is it loaded under this name?",
                    file=self.config.source,
                    field="backend_options.controller",
                )
            time.sleep(0.05)

    def _read(self) -> JointSample:
        timeout = self.options.timeout
        sample = self._inbox.latest(timeout=timeout)
        if sample.seq == self._last_read_seq and not sample.valid:
            sample = self._inbox.wait_newer(sample.seq, timeout=timeout)
        self._last_read_seq = sample.seq
        return sample

    def _read_since(self, seq: int) -> list[JointSample]:
        return self._inbox.since(seq, timeout=self.options.timeout)

    def _activate(self, hold: np.ndarray) -> None:
        hold = np.array(hold, dtype=np.float64)
        # activate() read a JointState; it must also be fresh by receipt time.
        self._inbox.latest(timeout=self.options.timeout)
        with self._arm_lock:
            self._answered = self._inbox.source_seq
            self._send(self._payload(hold), hold, answers=self._answered)
        self._active.set()
        self._keepalive.start()

    def _write(self, theta: np.ndarray) -> None:
        theta = np.array(theta, dtype=np.float64)
        payload = self._payload(theta)
        inbox = self._inbox
        with self._arm_lock:
            answered = self._answered
            # The velocity limit's time for this step, measured from the previous send.
            gap = float(np.max(np.abs(theta - self._sent_theta) * self._inv_velocity))
            self._earliest = self._last_send + gap / self.step_tolerance
            self._armed_theta = theta
            self._taken = None
            self._armed = payload
        try:
            inbox.wait_for(
                lambda: self._taken is payload or inbox.source_seq > answered,
                timeout=self.options.timeout,
            )
        finally:
            with self._arm_lock:
                sent = self._taken is payload
                self._armed = None
        if sent:
            return
        with self._arm_lock:
            wait = self._earliest - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._answered = inbox.source_seq
            self._send(payload, theta, answers=self._answered)

    def _send_hold(self) -> None:
        if self._inbox.age() > self.options.timeout:
            return  # nothing to hold against; the caller's next call raises
        with self._arm_lock:
            if self._armed is None and self._hold_payload is not None:
                try:
                    self._send(self._hold_payload, self._sent_theta, answers=0)
                except Exception:  # a closed session: the caller's next call raises
                    log.debug("keep-alive hold not sent", exc_info=True)

    def _deactivate(self) -> None:
        self._active.clear()
        with self._arm_lock:
            self._armed = None
        self._keepalive.stop()

    def _close(self) -> None:
        self._active.clear()
        self._keepalive.stop()
        if self._latency is not None:
            self._latency.close()
            self._latency = None
        if self._session is not None:
            self._session.close()
            self._session = None
