"""``Ros2Robot``'s receive and send paths in process, with the transport replaced by stubs."""

from __future__ import annotations

import time

import numpy as np
import pytest
from driver_helpers import client_config

from kinlearn.drivers import ros2_messages as msgs
from kinlearn.drivers.ros2_robot import Ros2Robot
from kinlearn.drivers.ros2_wire import Attachment
from kinlearn.errors import LimitError, LinkLostError
from kinlearn.hal.registry import build_robot, load_robot_config

NAMES = [f"j{i}" for i in range(7)]
GID = b"r" * 16


class _Publisher:
    def __init__(self):
        self.sent: list[tuple[float, np.ndarray]] = []
        self.sequence_number = 0

    def put(self, payload: bytes) -> Attachment:
        self.sequence_number += 1
        self.sent.append((time.monotonic(), msgs.decode_commands(payload)))
        return Attachment(self.sequence_number, time.time_ns(), b"k" * 16)


def _robot(tmp_path, **options) -> Ros2Robot:
    opts = {"joint_names": NAMES, "controller_joints": NAMES[::-1], **options}
    robot = build_robot(load_robot_config(client_config(tmp_path, "ros2", backend_options=opts)))
    robot._pub = _Publisher()
    robot._configuring = True
    return robot


def _state(robot, seq, theta, *, names=NAMES, gid=GID, stamp=100.0):
    values = dict(zip(NAMES, np.asarray(theta, dtype=float), strict=True))
    position = [values.get(n, 9.0) for n in names]  # joints of no interest read 9
    payload = msgs.encode_joint_state(stamp + seq * 0.005, names, position)
    robot._on_joint_state(payload, Attachment(seq, 0, gid), time.monotonic())


def test_joint_states_are_read_by_name(tmp_path):
    robot = _robot(tmp_path)
    theta = np.linspace(-1, 1, 7)
    _state(robot, 1, theta, names=NAMES[::-1] + ["gripper"])  # any order, extra joints
    s = robot._inbox.latest(timeout=1)
    np.testing.assert_array_equal(s.theta, theta)
    assert s.t == pytest.approx(100.005) and s.valid and s.seq == 1
    _state(robot, 2, theta, names=NAMES[2:] + NAMES[:2])
    np.testing.assert_array_equal(robot._inbox.latest(timeout=1).theta, theta)
    robot._on_joint_state(
        msgs.encode_joint_state(1.0, NAMES[:6], theta[:6]), Attachment(3, 0, GID), time.monotonic()
    )
    assert robot.malformed == 1 and robot._inbox.seq == 2  # lacks j6: refused
    assert robot._publisher_gid == GID
    _state(robot, 1, theta * 0, gid=b"o" * 16)  # another publisher of our joints
    assert robot.foreign == 1 and robot._inbox.seq == 2
    nan = theta.copy()
    nan[3] = np.nan
    _state(robot, 4, nan)
    assert not robot._inbox.latest(timeout=1).valid


def test_commands_in_controller_order_never_faster_than_the_velocity_limit(tmp_path):
    """JointStates arriving at once must not make the commands go out faster than the
    velocity limit allows for each step (the pace comes from the robot's topic)."""
    robot = _robot(tmp_path, keepalive_period=10.0)  # no hold in between, however slow the host
    d = robot.config.robot_description()
    theta = np.array(d.home)
    _state(robot, 1, theta)
    robot._configuring = False
    robot._description = d
    robot._state = robot.state.INACTIVE
    robot.activate()
    step = d.velocity * d.control_period * 0.9  # 90 % of the velocity limit per write
    seq = 1
    target = theta.copy()
    for _ in range(5):
        target = target + step
        seq += 1
        _state(robot, seq, theta)  # the next JointState is already there: no wait
        robot.write(target)
    sent = robot._pub.sent
    assert len(sent) == 6  # the hold at activation + 5 writes
    np.testing.assert_array_equal(sent[0][1], theta[::-1])  # first command = measured state
    np.testing.assert_allclose(sent[-1][1], target[::-1])  # in the controller's order
    gaps = np.diff([t for t, _ in sent])
    need = 0.9 * d.control_period / robot.step_tolerance
    assert np.all(gaps[1:] >= need - 1e-4), (gaps, need)
    with pytest.raises(LimitError):
        robot.write(np.full(7, np.nan))
    assert len(robot._pub.sent) == 6  # nothing sent
    robot._deactivate()


def test_write_without_joint_states_is_link_lost(tmp_path):
    robot = _robot(tmp_path, timeout=0.05)
    d = robot.config.robot_description()
    _state(robot, 1, d.home)
    robot._configuring = False
    robot._description = d
    robot._state = robot.state.INACTIVE
    robot.activate()
    with pytest.raises(LinkLostError, match="link lost"):
        robot.write(d.home)
    robot._deactivate()
    with pytest.raises(LinkLostError):
        robot.read()


@pytest.mark.parametrize(
    ("options", "field", "message"),
    [
        ({"joint_states": "joint_states"}, "backend_options.joint_states", "fully qualified"),
        ({"domain_id": 300}, "backend_options.domain_id", "less than or equal to 232"),
        ({"timeout": float("inf")}, "backend_options.timeout", ""),
        ({"commands_qos": {"durability": "transient_local"}}, "commands_qos.durability", ""),
        ({"endpoint": "tcp/10.0.0.1:7447"}, "", "loopback"),
        ({"joint_names": NAMES[:6], "controller_joints": NAMES[:6]}, "joint_names", "7 distinct"),
        ({"controller_joints": NAMES[:6] + ["j0"]}, "controller_joints", "misses ['j6']"),
        ({"tracker": {"topic": "/pose", "frame_id": 3}}, "tracker.frame_id", ""),
    ],
)
def test_bad_options_name_file_and_field(tmp_path, options, field, message):
    from kinlearn.errors import ConfigError
    from kinlearn.hal.registry import open_robot

    opts = {"joint_names": NAMES, "controller_joints": NAMES, **options}
    path = client_config(tmp_path, "ros2", backend_options=opts)
    with pytest.raises(ConfigError) as err:
        handle = open_robot(load_robot_config(path))
        handle.robot.configure()  # the loopback check happens when the session opens
    text = str(err.value)
    assert text.startswith(str(path)) and field in text and message in text, text
    assert "\n" not in text


def test_rosbags_is_loaded_before_configure(tmp_path):
    """Building the backend and its sensor loads rosbags' definitions (~0.4 s of CPU): under
    --rt-priority, configure() doing it tripped the RLIMIT_RTTIME guard (SIGXCPU), which
    dropped the whole process to normal scheduling."""
    from kinlearn.hal.registry import open_robot

    config = load_robot_config(client_config(tmp_path, "ros2"))
    msgs.typestore.cache_clear()
    msgs.type_hash.cache_clear()
    handle = open_robot(config)  # nothing configured
    assert handle.sensor is not None
    assert msgs.typestore.cache_info().currsize == 1
    assert msgs.type_hash.cache_info().currsize == 3


def test_pose_sensor_frame_and_clock_from_config(tmp_path):
    """The tracker's frame and clock kind come from the config (the collector asks before
    connecting); poses stamped in another frame are refused and counted."""
    from kinlearn.hal.registry import open_robot

    sensor = open_robot(load_robot_config(client_config(tmp_path, "ros2"))).sensor
    assert sensor.frame == "base" and sensor.own_clock is False
    pose = msgs.PoseStampedEncoder(frame_id="base").encode(7.0, [0.1, 0.2, 0.3], [0, 0, 0, 1])
    other = msgs.PoseStampedEncoder(frame_id="world").encode(7.1, [0.1, 0.2, 0.3], [0, 0, 0, 1])
    sensor._on_pose(pose, Attachment(1, 0, GID), time.monotonic())
    sensor._on_pose(other, Attachment(2, 0, GID), time.monotonic())
    (sample,) = sensor._inbox.since(0, timeout=60)
    assert sample.t == 7.0 and sample.frame == "base" and sensor.wrong_frame == 1
    lab = {"tracker": {"topic": "/vrpn_mocap/arm/pose", "frame_id": "world", "own_clock": True}}
    cfg = client_config(tmp_path, "ros2", name="lab", backend_options=lab)
    sensor = open_robot(load_robot_config(cfg)).sensor
    assert sensor.frame == "world" and sensor.own_clock is True
