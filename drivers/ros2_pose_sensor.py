"""``Ros2PoseSensor``: a tip tracker publishing ``geometry_msgs/msg/PoseStamped`` in ROS 2.

E.g. vrpn_mocap's ``/vrpn_mocap/<body>/pose`` (frame ``world``, best effort). Each pose
becomes a ``PoseSample`` with ``t`` = its ``header.stamp`` (s): the tracker's own clock,
delivered as it is (vrpn_mocap stamps on receipt unless ``use_vrpn_timestamps``; the
tracker's offset and latency are the collector's to estimate, not this backend's).
The quaternion (x, y, z, w) becomes a rotation matrix. Freshness is judged by receipt
time on this host's monotonic clock: no pose for ``timeout`` s → ``LinkLostError``.
Each sample's ``frame`` is its ``header.frame_id``; poses from a frame other than
``frame_id`` (default ``base``, the robot's base; a lab's mocap: its own, e.g. ``world``),
with a non-unit quaternion or a non-finite value are refused and counted, as are malformed
samples. ``own_clock`` (config) says which kind of tracker it is (see
``kinlearn.hal.pose_sensor``): a motion-capture system with its own clock and rate (true,
vrpn_mocap) or one stamped with its control cycle's JointState (false, the simulated arm's).
Poses from several publishers are all kept (a restarted tracker is a new publisher).

Used on its own (``pose_sensor: {backend: ros2, options: {...}}``, e.g. beside a CAN
arm) or through ``Ros2Robot.pose_sensor()`` (``backend_options.tracker``).
"""

from __future__ import annotations

import logging

import mujoco
import numpy as np
from pydantic import Field

from kinlearn.drivers.ros2_inbox import SequenceCheck, TopicInbox
from kinlearn.drivers.ros2_messages import (
    POSE_STAMPED,
    MessageError,
    decode_pose_stamped,
    prepare,
)
from kinlearn.drivers.ros2_node import Ros2Link, Ros2Session, TrackerTopic
from kinlearn.drivers.ros2_wire import Attachment
from kinlearn.errors import ConfigError, LinkLostError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.samples import PoseSample

log = logging.getLogger(__name__)


class Ros2PoseSensor(PoseSensor):
    class Options(Ros2Link, TrackerTopic):
        connect_timeout: float = Field(5.0, gt=0, le=600, description="s to wait for a pose")
        history: int = Field(64, ge=1, le=100_000, description="poses kept for read_since()")

    def __init__(
        self, config: RobotConfig, options: Options, *, field_prefix: str = "pose_sensor.options"
    ) -> None:
        super().__init__()
        prepare()  # rosbags' definitions now, not in configure() (see Ros2Robot)
        self.config = config
        self.options = options
        self.field_prefix = field_prefix  # where a config error points
        self._inbox: TopicInbox[PoseSample] = TopicInbox(options.topic, history=options.history)
        self._seq_check = SequenceCheck(max_jump=100_000, resync=options.timeout)
        self._session: Ros2Session | None = None
        self._sub = None
        self.malformed = 0
        self.stale = 0
        self.wrong_frame = 0
        self._seen_frame: str | None = None
        self.own_clock = options.own_clock

    @property
    def frame(self) -> str:
        """The frame the poses are in (``tracker.frame_id``; others are refused)."""
        return self.options.frame_id

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> Ros2PoseSensor:
        return cls(config, options)

    def _on_pose(self, payload: bytes, att: Attachment, received: float) -> None:
        if self._seq_check.check(att.gid, att.sequence_number, received) is not None:
            self.stale += 1
            return
        try:
            msg = decode_pose_stamped(payload)
        except MessageError as err:
            self.malformed += 1
            log.debug("%s: rejected: %s", self.options.topic, err)
            return
        frame = self.options.frame_id
        if msg.frame_id != frame:
            self.wrong_frame += 1
            self._seen_frame = msg.frame_id
            if self.wrong_frame == 1:
                log.warning(
                    "%s: pose in frame %r, expected %r: refused",
                    self.options.topic,
                    msg.frame_id,
                    frame,
                )
            return
        x, y, z, w = msg.quaternion
        rotation = np.empty(9)  # MuJoCo's unit quaternion → matrix: µs on the receive thread
        mujoco.mju_quat2Mat(rotation, np.array([w, x, y, z]))
        rotation = rotation.reshape(3, 3)
        stamp, frame = msg.stamp, msg.frame_id  # the header's frame (= frame_id: others refused)
        self._inbox.store(
            lambda seq: PoseSample(
                t=stamp, position=msg.position, rotation=rotation, seq=seq, frame=frame
            ),
            received=received,
            source_seq=att.sequence_number,
            source_stamp=att.source_timestamp,
        )

    def _configure(self) -> None:
        o = self.options
        prefix = self.field_prefix.removesuffix(".tracker")  # the link is the robot's there
        self._session = Ros2Session(o, file=self.config.source, prefix=prefix)
        try:
            node = self._session.node(o.node)
            self._sub = node.subscription(o.topic, POSE_STAMPED, o.qos.qos(), self._on_pose)
            self._inbox.wait_newer(0, timeout=o.connect_timeout)
        except LinkLostError:
            self._close()
            if self._seen_frame is not None:
                raise ConfigError(
                    f"{o.topic} publishes poses in frame {self._seen_frame!r}, not {o.frame_id!r}",
                    file=self.config.source,
                    field=f"{self.field_prefix}.frame_id",
                ) from None
            raise LinkLostError(
                f"no PoseStamped on {o.topic} (key {self._sub.key if self._sub else '?'}) "
                f"through the router at {o.endpoint} within {o.connect_timeout:g} s"
            ) from None
        except BaseException:
            self._close()
            raise

    def _read(self) -> PoseSample:
        return self._inbox.latest(timeout=self.options.timeout)

    def _read_since(self, seq: int) -> list[PoseSample]:
        return self._inbox.since(seq, timeout=self.options.timeout)

    def _close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None
