"""A simulated ROS 2 arm: a robot served the way a ros2_control system and a mocap publish it.

``kinlearn driver ros2 --robot iiwa14`` puts on the ROS 2 graph, through a Zenoh router,
what a real lab's ROS side would show (wire format of rmw_zenoh_cpp >= 0.2.4), one
session (context) with the nodes of a ros2_control system and a motion-capture driver:

- ``joint_state_broadcaster`` publishes ``/joint_states`` (``sensor_msgs/msg/JointState``,
  positions by joint name, stamped with the robot's time mapped onto the ROS clock) once
  per control period;
- ``<controller>`` (a forward_command_controller) subscribes to ``/<controller>/commands``
  (``std_msgs/msg/Float64MultiArray``, values in its joint order) and applies the latest;
- ``vrpn_mocap`` publishes the simulated tracker on ``/vrpn_mocap/<body>/pose``
  (``geometry_msgs/msg/PoseStamped``, frame ``world``), before the cycle's JointState; a
  tracker reading marked invalid (a simulated dropout) is not published, like an occluded
  body.

The robot side keeps kinlearn's driver rules (:class:`~kinlearn.drivers.joint_server.
JointServer`), which a stock forward_command_controller does not have: the first
publisher whose command arrives owns the arm until its commands stop for ``watchdog`` s
(then the arm halts and is released); commands from any other publisher, out of the
limits, not finite, of the wrong length or jumping too far are refused and counted; each
cycle moves at most one period of travel at the velocity limit.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path

import mujoco
import numpy as np

from kinlearn.drivers.joint_server import Cycle, JointServer
from kinlearn.drivers.ros2_inbox import SequenceCheck
from kinlearn.drivers.ros2_messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    POSE_STAMPED,
    JointStateEncoder,
    MessageError,
    PoseStampedEncoder,
    decode_commands,
)
from kinlearn.drivers.ros2_node import Ros2Link, Ros2Session
from kinlearn.drivers.ros2_wire import Attachment, Qos

log = logging.getLogger(__name__)

TRACE_LENGTH = 200_000


class Ros2ArmDriver:
    def __init__(
        self,
        server: JointServer,
        link: Ros2Link,
        *,
        controller: str = "forward_position_controller",
        joint_names: list[str] | None = None,
        controller_joints: list[str] | None = None,
        joint_state_order: list[str] | None = None,
        tracker_topic: str | None = None,
        frame_id: str = "base",
        trace: Path | None = None,
    ):
        self.server = server
        d = server.description
        self.joint_names = list(joint_names or d.control_names)
        self.controller_joints = list(controller_joints or self.joint_names)
        if sorted(self.controller_joints) != sorted(self.joint_names):
            raise ValueError("controller_joints must be a permutation of joint_names")
        self.joint_state_order = list(joint_state_order or self.joint_names)
        if sorted(self.joint_state_order) != sorted(self.joint_names):
            raise ValueError("joint_state_order must be a permutation of joint_names")
        # theta (server order) from command values (controller order)
        self._to_server = np.array([self.controller_joints.index(n) for n in self.joint_names])
        # JointState positions (in joint_state_order) from theta
        self._to_state = np.array([self.joint_names.index(n) for n in self.joint_state_order])
        # a simulated tracker that names its frame (the lab tracker's ``frame``) wins
        self.frame_id = getattr(server.sensor, "frame", None) or frame_id
        self._epoch = time.time() - server.robot.read().t  # robot time 0 on the ROS clock
        self._session = Ros2Session(link)
        s = self._session
        s.node("controller_manager")
        jsb = s.node("joint_state_broadcaster")
        self._js_pub = jsb.publisher("/joint_states", JOINT_STATE, Qos(), express=True)
        fcc = s.node(controller)
        self.commands_topic = f"/{controller}/commands"
        self._cmd_sub = fcc.subscription(
            self.commands_topic, FLOAT64_MULTI_ARRAY, Qos(), self._on_command, direct=True
        )
        self._js_encoder = JointStateEncoder(self.joint_state_order)
        self._pose_encoder = PoseStampedEncoder(frame_id=self.frame_id)
        self._quat = np.zeros(4)
        self._pose_pub = None
        if tracker_topic is not None and server.sensor is not None:
            mocap = s.node("vrpn_mocap")
            self._pose_pub = mocap.publisher(
                tracker_topic, POSE_STAMPED, Qos(reliability="best_effort"), express=True
            )
        self._seq = SequenceCheck(max_jump=10_000, resync=server.watchdog)
        self._last_cmd_seq: dict[bytes, int] = {}
        self._trace_path = trace
        self._state_trace: deque[tuple[int, float]] = deque(maxlen=TRACE_LENGTH)
        self._cmd_trace: deque[tuple[int, float]] = deque(maxlen=TRACE_LENGTH)
        log.info("ros2 arm for %s on the router at %s", d.name, link.endpoint)

    @property
    def zid(self) -> str:
        return self._session.zid

    # -- receive ------------------------------------------------------------------------
    def _on_command(self, payload: bytes, att: Attachment, received: float) -> None:
        try:
            if self._trace_path is not None:
                self._cmd_trace.append((att.sequence_number, received))
            if self._seq.check(att.gid, att.sequence_number, received) is not None:
                self.server.count("stale")
                return
            last = self._last_cmd_seq.get(att.gid)
            if last is not None and att.sequence_number > last + 1:
                self.server.stats.command_gaps += att.sequence_number - last - 1
            self._last_cmd_seq[att.gid] = att.sequence_number
            try:
                values = decode_commands(payload)
            except MessageError as err:
                self.server.count("malformed")
                log.debug("rejected command: %s", err)
                return
            if values.size != len(self.controller_joints):
                # forward_command_controller: "command size does not match number of joints"
                self.server.count("malformed")
                return
            client = int.from_bytes(att.gid[:8], "little") | 1
            server = self.server
            if server.owner_of(0) == 0:
                server.activate(client)  # the first commander takes the arm
            reason = server.submit(client, values[self._to_server], ack=att.sequence_number)
            if reason:
                log.debug("command refused: %s", reason)
        except Exception:  # never let a message kill the driver
            log.exception("command handler failed")

    # -- publish ------------------------------------------------------------------------
    def publish(self, cycle: Cycle) -> None:
        pose = cycle.pose
        if self._pose_pub is not None and pose is not None and pose.valid:
            q = self._quat  # w, x, y, z (MuJoCo's conversion: µs, not a batched numpy one)
            mujoco.mju_mat2Quat(q, np.ascontiguousarray(pose.rotation, dtype=np.float64).ravel())
            self._pose_pub.put(
                self._pose_encoder.encode(self._epoch + pose.t, pose.position, q[[1, 2, 3, 0]])
            )
        for f in getattr(cycle, "frames", ()):  # an own-clock tracker: its own stamps
            if self._pose_pub is not None and f.valid:
                q = self._quat
                mujoco.mju_mat2Quat(q, np.ascontiguousarray(f.rotation, dtype=np.float64).ravel())
                self._pose_pub.put(
                    self._pose_encoder.encode(self._epoch + f.t, f.position, q[[1, 2, 3, 0]])
                )
        payload = self._js_encoder.encode(
            self._epoch + cycle.joints.t, np.asarray(cycle.joints.theta)[self._to_state]
        )
        sent = time.monotonic()
        att = self._js_pub.put(payload)
        if self._trace_path is not None:
            self._state_trace.append((att.sequence_number, sent))

    def serve(self, *, duration: float | None = None) -> None:
        self.server.run(self.publish, duration=duration)

    def write_trace(self) -> None:
        """JointState publish and command receipt times (monotonic s) by sequence number."""
        if self._trace_path is None:
            return
        st = np.array(self._state_trace, dtype=np.float64).reshape(-1, 2)
        ct = np.array(self._cmd_trace, dtype=np.float64).reshape(-1, 2)
        with open(self._trace_path, "wb") as f:
            np.savez(f, state_seq=st[:, 0], state_t=st[:, 1], cmd_seq=ct[:, 0], cmd_t=ct[:, 1])

    def close(self) -> None:
        self.server.stop()
        try:
            self.write_trace()
            self._session.close()
        finally:
            self.server.close()
