"""The CAN driver and backend: in process over python-can's ``virtual`` bus, and across
processes over a socat pty pair with the ``serial`` framing (no SocketCAN here)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
import time

import can
import numpy as np
import pytest
from driver_helpers import (
    KINLEARN,
    PtyPair,
    client_config,
    free_port,
    start,
    stop,
    until,
    valid_theta,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from kinlearn.drivers.can_driver import CanDriver
from kinlearn.drivers.can_protocol import CanProtocol, StateBit, database, int_range
from kinlearn.drivers.can_robot import CanRobot
from kinlearn.drivers.joint_server import JointServer
from kinlearn.errors import LifecycleError, LinkLostError
from kinlearn.hal.registry import load_robot_config, open_robot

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
    import os

    from kinlearn.drivers.cpu_latency import DEVICE

    channel, server = virtual_driver
    hold = {"cpu_latency": 0} if os.access(DEVICE, os.W_OK) else {}  # root here
    a, b = _robot(channel, master_id=1, **hold), _robot(channel, master_id=2)
    try:
        a.configure()
        b.configure()
        assert (a._latency is not None and a._latency.held) == bool(hold)
        q = np.array(a.activate().theta)
        with pytest.raises(LifecycleError, match="another master"):
            b.activate()
        for _ in range(40):
            q = q + 0.002
            a.write(q)
        assert a.commands_on_receive > 0  # armed frames go out as the cycle completes
        time.sleep(0.05)
        js = a.read()
        assert np.max(np.abs(js.theta - q)) < 2e-3
        # read_since: every kept cycle after a given one, in order
        cycles = [c.seq for c in a.read_since(js.seq - 5)]
        assert cycles[:5] == list(range(js.seq - 4, js.seq + 1))
        # master 2's frames on the bus, bypassing its HAL: refused and counted, no motion
        rejected = server.stats.rejected
        raw = can.Bus(interface="virtual", channel=channel)
        for i in range(3):
            raw.send(PROTO.encode_command(1, float(q[0]) + 0.01, counter=i + 1, master=2, ref=0))
        time.sleep(0.1)
        raw.shutdown()
        assert server.stats.rejected >= rejected + 3
        assert abs(valid_theta(a)[0] - q[0]) < 1e-3
        a.deactivate()
    finally:
        a.close()
        b.close()
    assert a._latency is None or not a._latency.held  # released by close()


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


def test_bad_node_ids_name_the_file_and_field(tmp_path):
    from driver_helpers import client_config

    from kinlearn.errors import ConfigError

    cfg = client_config(tmp_path, "can", backend_options={"node_ids": [0, 1, 2, 3, 4, 5, 6]})
    with pytest.raises(ConfigError, match=r"backend_options\.node_ids: .*1\.\.127"):
        load_robot_config(cfg)


# -- forged frames: CAN has no authentication ------------------------------------------
def test_forged_commands_under_our_master_id_do_not_hijack(virtual_driver):
    """Another node sends commands as the owner, with a counter far ahead (item 3 on CAN).

    In version 1 the forged counter made the owner's own commands stale and the forger
    drove the joint. Now the client sees a Command under its own id (it never receives
    its own), raises and disables the nodes at once, so the forger's later commands are
    refused: the joint takes at most the one forged step, within the limits.
    """
    channel, server = virtual_driver
    a = _robot(channel, master_id=1)
    raw = can.Bus(interface="virtual", channel=channel)
    try:
        a.configure()
        q = np.array(a.activate().theta)
        for _ in range(10):
            a.write(q)
        counter = a._counter
        target = float(q[0]) + 0.01  # within one command step: accepted once
        raw.send(PROTO.encode_command(1, target, counter=counter + 100, master=1, ref=0))
        with pytest.raises(LinkLostError, match="forged frames"):
            for _ in range(100):
                a.write(q)
        assert until(lambda: all(server.owner_of(j) == 0 for j in range(7)))  # disabled
        time.sleep(0.05)
        held = server._sent.copy()
        assert abs(held[0] - q[0]) <= 0.0101  # at most the one forged step
        rejected = server.stats.rejected
        for k in range(20):  # the forger goes on: refused, nothing moves
            raw.send(PROTO.encode_command(1, target, counter=counter + 101 + k, master=1, ref=0))
        assert until(lambda: server.stats.rejected >= rejected + 20)
        assert abs(server._sent[0] - held[0]) < 1e-9
    finally:
        raw.shutdown()
        a.close()


def test_a_second_sender_under_one_master_id_halts_the_joints():
    """The driver's side: a command whose counter is behind the last one accepted is
    either the same frame again (a double reception: ignored) or proof of two senders
    under that id: its joints halt and are released, and report FORGERY."""
    channel = "kinlearn-two-senders"
    handle = open_robot("iiwa14")
    server = JointServer(handle.robot, handle.sensor, watchdog=60.0)
    bus = can.Bus(interface="virtual", channel=channel)
    driver = CanDriver(server, bus=bus)
    try:
        assert server.activate(7)
        driver.handle(PROTO.encode_enable(0, master=7, enable=True))
        q0 = float(server._sent[0])

        def command(counter, value):
            driver.handle(PROTO.encode_command(1, value, counter=counter, master=7, ref=0))

        command(5, q0)
        command(5, q0)  # the same frame twice: stale, harmless
        assert server.stats.stale == 1 and server.owner_of(0) == 7
        command(105, q0 + 0.01)  # a forger, far ahead: accepted once (looks newer)
        command(6, q0)  # the owner's next one is now behind: two senders
        assert server.stats.conflicts == 1
        assert all(server.owner_of(j) == 0 for j in range(7)) and all(driver._forgery)
        frames = []
        driver._send = lambda *m: frames.extend(m)
        driver.publish(server.step())
        states = [
            PROTO.decode(m).fields["State"] for m in frames if 0x180 < m.arbitration_id < 0x200
        ]
        assert states and all(s & StateBit.FORGERY and not s & StateBit.ENABLED for s in states)
    finally:
        driver.close()
        bus.shutdown()


def test_impostor_status_halts_the_driver_and_stops_the_client(virtual_driver):
    """A node that sends Status frames as joint 3: the driver halts, the client raises."""
    channel, server = virtual_driver
    a = _robot(channel, master_id=1)
    raw = can.Bus(interface="virtual", channel=channel)
    try:
        a.configure()
        q = np.array(a.activate().theta)
        for _ in range(10):
            a.write(q)
        cycle = a._latest.seq
        for k in range(3):  # fake positions for the next cycles
            raw.send(PROTO.encode_status(3, 1.0, counter=cycle + k + 1, state=9, ack=0))
        with pytest.raises(LinkLostError, match="forged frames|halted on forged frames"):
            for _ in range(100):
                a.write(q)
        assert until(lambda: server.stats.impostors >= 1)
        assert all(server.owner_of(j) == 0 for j in range(7))
    finally:
        raw.shutdown()
        a.close()


def test_one_forged_sync_does_not_stall_the_client():
    """A Sync with a huge cycle number (no driver sees it here) is refused by the cycle
    window; the real cycles go on being assembled. (Version 1 took it, and every real
    cycle after it was stale: the link was lost.)"""
    from kinlearn.drivers.can_protocol import Frame

    robot = CanRobot(load_robot_config("iiwa14-can"), CanRobot.Options(channel="x"))

    def cycle(n: int, t: float) -> None:
        robot._on_frame(PROTO.decode(PROTO.encode_sync(n, t)), bytes(PROTO.encode_sync(n, t).data))
        for node in robot.node_ids:
            frame = PROTO.encode_status(node, 0.1, counter=n, state=9, ack=0)
            robot._on_frame(PROTO.decode(frame), bytes(frame.data))

    for n in range(1, 6):
        cycle(n, 0.005 * n)
    assert robot._latest.seq == 5
    robot._on_frame(Frame("Sync", 0, {"Cycle": 2**31, "Time": 0}), b"forged")
    for n in range(6, 9):
        cycle(n, 0.005 * n)
    assert robot._latest.seq == 8 and robot.stale == 1 and robot.forgery is None
    # the same cycle's Sync twice with different contents: forged
    robot._on_frame(PROTO.decode(PROTO.encode_sync(9, 1.0)), b"one")
    robot._on_frame(PROTO.decode(PROTO.encode_sync(9, 2.0)), b"two")
    assert robot.forgery and "two different Sync" in robot.forgery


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
    out = stop(proc)
    pty.close()
    # SIGTERM (or the SIGKILL of the link-lost test): a controlled stop exits 143
    assert proc.returncode in (143, -signal.SIGKILL), (proc.returncode, out)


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
    from kinlearn.data.dataset import Dataset

    ds = Dataset.open(out)
    rec = ds.motion(ds.motion_indices[0])
    # Each sample is the reading of the driver cycle at its instant, none lost (as over Zenoh).
    # A reading that arrived has its time offset in align_* (NaN: none arrived), valid
    # or not: the simulated sensors drop 0.5 % of readings on purpose.
    assert rec.theta_raw.shape == (20, 7)
    lost = [np.flatnonzero(np.isnan(a)).tolist() for a in (rec.align_theta, rec.align_pose)]
    assert lost == [[], []], f"samples without a joint / pose reading: {lost}"
    assert rec.theta_valid.sum() >= 18 and rec.pose_valid.sum() >= 18
    assert np.all(np.abs(rec.align_theta[rec.theta_valid]) <= 0.5 * 0.005 + 1e-9)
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


# -- the fast paths: DBC layouts and the chunked serial framing ----------------------
def _raw_fields(message, draw) -> dict:
    """Random raw values for every signal of ``message``, in its type range."""
    fields = {}
    for sig in message.signals:
        lo, hi = int_range(sig.length, signed=bool(sig.is_signed))
        fields[sig.name] = draw(st.integers(lo, hi))
    return fields


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_dbc_layouts_match_cantools(data):
    """struct layouts compiled from the DBC encode/decode exactly as cantools (strict)."""
    from cantools.database.errors import EncodeError

    for name, layout in PROTO.layouts.items():
        assert layout is not None, name  # every kinlearn frame is byte-aligned
        message = database().get_message_by_name(name)
        fields = _raw_fields(message, data.draw)
        try:
            want = message.encode(fields, scaling=False, strict=True)
        except EncodeError:
            with pytest.raises(ValueError):
                layout.encode(fields)
        else:
            assert bytes(layout.encode(fields)) == want
        raw = data.draw(st.binary(min_size=message.length, max_size=message.length))
        assert layout.decode(raw) == message.decode(raw, scaling=False, decode_choices=False)


def _drain(bus, n: int, timeout: float = 2.0) -> list:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None:
            got.append(msg)
    return got


def test_chunked_serial_bus_talks_to_python_can_serial():
    """BufferedSerialBus <-> python-can's own SerialBus over socat: same bytes, both ways."""
    from kinlearn.drivers.pty_bus import BufferedSerialBus

    if shutil.which("socat") is None:
        pytest.skip("socat missing: run tools/install_system_deps.sh")
    pty = PtyPair()
    ours = BufferedSerialBus(pty.a, timeout=0.05)
    theirs = can.Bus(interface="serial", channel=pty.b, timeout=0.05)
    try:
        frames = [PROTO.encode_status(n, 0.1 * n, counter=n, state=9, ack=n) for n in range(1, 8)]
        ours.send_batch(frames)  # one write
        got = _drain(theirs, 7)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, bytes(m.data)) for m in frames
        ]
        for m in frames:
            theirs.send(m)
        os.write(theirs.fileno(), b"\x01\x02")  # garbage: reported, then resynchronised
        theirs.send(frames[0])
        got, errors, deadline = [], 0, time.monotonic() + 2
        while len(got) < 8 and time.monotonic() < deadline:
            try:
                msg = ours.recv(timeout=0.1)
            except can.CanOperationError:
                errors += 1
                continue
            if msg is not None:
                got.append(msg)
        assert errors >= 1
        assert [bytes(m.data) for m in got] == [bytes(m.data) for m in [*frames, frames[0]]]
    finally:
        ours.shutdown()
        theirs.shutdown()
        pty.close()


def test_full_pty_drops_whole_frames_never_half():
    """write_timeout 0 (the driver) on a pty nobody reads: whole frames dropped, counted."""
    from kinlearn.drivers.pty_bus import PtyBus

    if shutil.which("socat") is None:
        pytest.skip("socat missing: run tools/install_system_deps.sh")
    pty = PtyPair()
    tx = PtyBus(pty.a, write_timeout=0.0)
    rx = PtyBus(pty.b)  # opened (and its input flushed) first; read only once full
    try:
        frame = PROTO.encode_command(1, 0.25, counter=1, master=3, ref=0)
        failures = 0
        for _ in range(20000):  # far more than the ptys and socat buffer
            try:
                tx.send_batch([frame] * 7)
            except can.CanOperationError:
                failures += 1
        assert failures > 0 and tx.dropped_frames > 0
        bad, good, resent = 0, 0, False
        while True:
            try:
                msg = rx.recv(timeout=0.3)
            except can.CanOperationError:
                bad += 1
                continue
            if msg is None:
                break
            assert bytes(msg.data) == bytes(frame.data)
            good += 1
            if good % 100 == 0 and not resent:  # room again? a cut frame is finished first
                try:
                    tx.send_batch([frame])
                    resent = True
                except can.CanOperationError:
                    pass
        assert bad == 0 and good > 100 and resent
    finally:
        tx.shutdown()
        rx.shutdown()
        pty.close()


def test_hung_up_port_does_not_spin_the_receive_threads():
    """socat gone: every read fails at once. The rx loops back off instead of spinning
    (a spinning SCHED_FIFO thread starves the host); errors stay counted."""
    from kinlearn.drivers.can_protocol import open_bus

    if shutil.which("socat") is None:
        pytest.skip("socat missing: run tools/install_system_deps.sh")
    pty = PtyPair()
    driver_bus, client_bus = open_bus("serial", pty.a), open_bus("serial", pty.b)
    pty.close()  # both ends hang up
    handle = open_robot("iiwa14")
    server = JointServer(handle.robot, handle.sensor, watchdog=0.2)
    driver = CanDriver(server, bus=driver_bus)  # its rx thread starts here
    robot = CanRobot(
        load_robot_config("iiwa14-can"),
        CanRobot.Options(interface="serial", channel=pty.b),
        bus=client_bus,
    )
    rx = threading.Thread(target=robot._rx_loop, daemon=True)
    rx.start()
    try:
        time.sleep(0.5)
    finally:
        robot._stop.set()
        rx.join(timeout=2)
        driver.close()
        driver_bus.shutdown()
        client_bus.shutdown()
    # A spin makes tens of thousands of attempts in 0.5 s; the back-off a few dozen.
    assert 0 < robot.malformed < 1000
    assert 0 < server.stats.malformed < 1000
