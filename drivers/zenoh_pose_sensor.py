"""``ZenohPoseSensor``: a tip tracker whose samples arrive on ``kinlearn/<robot>/pose``.

The kinlearn drivers publish their simulated tracker there. A robot-clock tracker
(``own_clock: false``, the default): once per control period, *before* the cycle's
state, stamped with the same cycle ``seq`` and time as the joints, so a ``read()`` right
after a robot ``read()`` returns the pose of the same cycle and ``read_seq(seq)`` a given
cycle's pose. A motion-capture system (``own_clock: true``, e.g. ``iiwa14-lab``'s): each
frame as it arrives, with its own stamp (the tracker's clock) and frame number;
``read_since`` returns them all. ``frame`` names the frame the poses are in.
``read()`` raises ``LinkLostError`` when no pose arrived for ``timeout`` s.

Made by ``ZenohRobot.pose_sensor()``, it follows the robot's session: while the robot
is activated it takes only poses the driver signed for that session (as the robot does
with states), so no other process on the endpoint can slip poses into a recording.
"""

from __future__ import annotations

import logging

from pydantic import Field

from kinlearn.drivers import codec
from kinlearn.drivers.codec import Flag, Kind
from kinlearn.drivers.zenoh_config import LinkOptions, keys
from kinlearn.drivers.zenoh_link import LatestMessage
from kinlearn.drivers.zenoh_session import open_session
from kinlearn.errors import LinkLostError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.samples import PoseSample

log = logging.getLogger(__name__)


class ZenohPoseSensor(PoseSensor):
    class Options(LinkOptions):
        prefix: str = "kinlearn"
        robot: str | None = Field(None, description="key name; default: the config's name")
        timeout: float = Field(0.25, gt=0, description="s without a pose before LinkLostError")
        connect_timeout: float = Field(5.0, gt=0)
        history: int = Field(64, ge=1, description="poses kept for read_seq(), read_since()")
        frame: str = Field("base", min_length=1, description="frame id of the poses")
        own_clock: bool = Field(
            False,
            description="the driver forwards a motion-capture tracker's frames (own stamps, "
            "frame numbers) rather than a pose per control cycle",
        )

    def __init__(self, config: RobotConfig, options: Options | None = None) -> None:
        super().__init__()
        self.config = config
        self.options = options or self.Options()
        self.key = keys(self.options.robot or config.name, self.options.prefix)["pose"]
        self._session = None
        self._sub = None
        self._latest = LatestMessage(
            Kind.POSE,
            dof=None,
            what=self.key,
            period=config.control_period,
            history=self.options.history,
        )
        self.own_clock = self.options.own_clock

    @property
    def frame(self) -> str:
        return self.options.frame

    @classmethod
    def from_config(cls, config: RobotConfig, options: Options) -> ZenohPoseSensor:
        return cls(config, options)

    def _configure(self) -> None:
        self._session = open_session(self.options, listen=False)
        self._sub = self._session.declare_subscriber(self.key, self._latest.on_sample)
        try:
            self._latest.wait_newer(0, timeout=self.options.connect_timeout)
        except LinkLostError:
            self._close()
            raise LinkLostError(
                f"no tracker publishes {self.key} at {self.options.endpoint}"
            ) from None

    def _sample(self, msg: codec.Message) -> PoseSample:
        position, rotation = codec.pose_parts(msg)
        return PoseSample(
            t=msg.t,
            position=position,
            rotation=rotation,
            valid=msg.has(Flag.VALID),
            seq=msg.seq,
            frame=self.options.frame,
        )

    def trust(self, tag: int, key: bytes) -> None:
        """Take only poses signed for session ``tag`` (the robot activated)."""
        self._latest.trust(tag, key, forget_latest=False)

    def distrust(self) -> None:
        self._latest.distrust()

    def _read(self) -> PoseSample:
        return self._sample(self._latest.latest(timeout=self.options.timeout))

    def _read_since(self, seq: int) -> list[PoseSample]:
        return [self._sample(m) for m in self._latest.since(seq, timeout=self.options.timeout)]

    def read_seq(self, seq: int, *, timeout: float = 0.0) -> PoseSample | None:
        """The pose of driver cycle ``seq``, waiting up to ``timeout`` s; None if not held.

        The pose travels on its own connection, so it may arrive just after the
        state of its cycle.
        """
        msg = self._latest.find(seq, timeout=timeout)
        return None if msg is None else self._sample(msg)

    def _close(self) -> None:
        if self._session is not None:
            try:
                if self._sub is not None:
                    self._sub.undeclare()
            finally:
                self._session.close()
                self._session = None
