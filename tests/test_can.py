"""The CAN driver and backend: in process over python-can's ``virtual`` bus, and across
processes over a socat pty pair with the ``serial`` framing (no SocketCAN here)."""

from __future__ import annotations

import shutil
import signal
import subprocess
import threading
import time

import can
import numpy as np
import pytest
from driver_helpers import KINLEARN, PtyPair, client_config, free_port, start, stop
from kinlearn.drivers.can_driver import CanDriver
from kinlearn.drivers.can_protocol import CanProtocol, StateBit
from kinlearn.drivers.can_robot import CanRobot
from kinlearn.drivers.joint_server import JointServer

from kinlearn.errors import LifecycleError, LinkLostError
from kinlearn.registry import load_robot_config, open_robot

PROTO = CanProtocol()


@pytest.fixture
def virtual_driver(request):
    """A CAN driver thread on a fresh virtual channel; yields (channel, server)."""
    channel = f"kinlearn-{request.node.name}"
    handle = open_robot("iiwa14")
    server = JointServer(handle.robot, handle.sensor, watchdog=0.2)
    bus = can.Bus(interface="virtual", channel=channel)
    driver = CanDriver(server, bus=bus)
    thread = threading.Thread(target=driver.serve, daemon=True)
    thread.start()
    yield channel, server
    driver.close()
    thread.join(timeout=2)
    bus.shutdown()


def _robot(channel: str, **options) -> CanRobot:
    return CanRobot(
        load_robot_config("iiwa14-can"),
        CanRobot.Options(interface="virtual", channel=channel, **options),
    )


def test_virtual_stream_and_second_master(virtual_driver):
    channel, server = virtual_driver
    a, b = _robot(channel, master_id=1), _robot(channel, master_id=2)
    try:
        a.configure()
        b.configure()
        q = np.array(a.activate().theta)
        with pytest.raises(LifecycleError, match="another master"):
            b.activate()
        for _ in range(40):
            q = q + 0.002
            a.write(q)
        time.sleep(0.05)
        assert np.max(np.abs(a.read().theta - q)) < 2e-3
        # master 2's frames on the bus, bypassing its HAL: refused and counted, no motion
        rejected = server.stats.rejected
        raw = can.Bus(interface="virtual", channel=channel)
        for i in range(3):
            raw.send(PROTO.encode_command(1, float(q[0]) + 0.01, counter=i + 1, master=2, ref=0))
        time.sleep(0.1)
        raw.shutdown()
        assert server.stats.rejected >= rejected + 3
        assert abs(a.read().theta[0] - q[0]) < 1e-3
        a.deactivate()
    finally:
        a.close()
        b.close()


def test_virtual_watchdog_and_malformed(virtual_driver):
    """A raw master enables, moves joint 1, goes silent: the nodes halt and say why."""
    channel, server = virtual_driver
    bus = can.Bus(interface="virtual", channel=channel)
    status: list[tuple[float, int, int]] = []

    def listen(stop):
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == 0x181:
                f = PROTO.decode(msg).fields
                status.append((time.monotonic(), f["Position"], f["State"]))

    stop = threading.Event()
    thread = threading.Thread(target=listen, args=(stop,), daemon=True)
    thread.start()
    try:
        time.sleep(0.05)
        bus.send(PROTO.encode_enable(0, master=9, enable=True))
        time.sleep(0.05)
        q0 = PROTO.position(status[-1][1])
        for i in range(40):
            bus.send(PROTO.encode_command(1, q0 + 1e-3 * (i + 1), counter=i + 1, master=9, ref=0))
            time.sleep(0.005)
        silent = time.monotonic()
        malformed = server.stats.malformed
        bus.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join()
        bus.shutdown()
    assert server.stats.malformed >= malformed + 2
    assert PROTO.position(status[-1][1]) - q0 > 0.02  # it moved
    after = [(p, s) for t, p, s in status if t > silent + 0.3]
    assert after and all(s & StateBit.WATCHDOG and not s & StateBit.ENABLED for _, s in after)
    positions = np.array([PROTO.position(p) for p, s in after if s & StateBit.VALID])
    assert np.ptp(positions) < 1e-3  # halted (encoder noise 1e-4 rad)
    assert server.stats.watchdog_trips >= 1


# -- across processes over a pty pair --------------------------------------------------
@pytest.fixture(scope="module")
def pty_driver():
    if shutil.which("socat") is None:
        pytest.skip("socat missing: run tools/install_system_deps.sh")
    pty = PtyPair()
    tracker = free_port()
    try:
        proc = start(
            [
                "driver",
                "can",
                "--robot",
                "iiwa14",
                "--interface",
                "serial",
                "--channel",
                pty.a,
                "--tracker",
                f"tcp/127.0.0.1:{tracker}",
            ],
            ready="bus load:",
        )
    except BaseException:
        pty.close()
        raise
    yield pty, tracker, proc
    stop(proc)
    pty.close()


def _pty_config(tmp_path, pty, tracker, **options):
    return client_config(
        tmp_path,
        "can",
        backend_options={"interface": "serial", "channel": pty.b, **options},
        pose_sensor={"backend": "zenoh", "options": {"endpoint": f"tcp/127.0.0.1:{tracker}"}},
    )


@pytest.mark.multiprocess
def test_collect_over_can_pty(pty_driver, tmp_path):
    pty, tracker, _ = pty_driver
    cfg = _pty_config(tmp_path, pty, tracker)
    out = tmp_path / "ds"
    run = subprocess.run(
        [
            *KINLEARN,
            "collect",
            "--robot",
            str(cfg),
            "--motions",
            "1",
            "--samples",
            "20",
            "-o",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    from kinlearn.dataset import Dataset

    ds = Dataset.open(out)
    rec = ds.motion(ds.motion_indices[0])
    assert rec.theta_raw.shape == (20, 7) and rec.theta_valid.sum() >= 18
    # CAN joints and the Zenoh tracker's pose belong to the same driver cycle.
    handle = open_robot("iiwa14")
    ok = rec.theta_valid & rec.pose_valid
    P, _ = handle.robot.ground_truth().fk(rec.theta_raw[ok])
    assert np.median(np.linalg.norm(P - rec.position_raw[ok], axis=1)) < 2e-3
    handle.close()


@pytest.mark.multiprocess
def test_sigkill_can_driver_raises_link_lost(pty_driver, tmp_path):
    pty, tracker, proc = pty_driver
    timeout = 0.25
    handle = open_robot(load_robot_config(_pty_config(tmp_path, pty, tracker, timeout=timeout)))
    try:
        robot = handle.robot
        robot.configure()
        q = np.array(robot.activate().theta)
        for _ in range(20):
            robot.write(q)
        proc.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        with pytest.raises(LinkLostError):
            for _ in range(1000):
                robot.write(q)
        assert time.monotonic() - killed < timeout + 0.1
    finally:
        handle.close()
