"""The Zenoh driver and backend, end to end in separate processes on loopback.

Each test that needs its own driver starts ``kinlearn driver zenoh`` on a fresh port;
the shared one serves the tests that leave it as they found it.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest
from driver_helpers import (
    KINLEARN,
    RawClient,
    client_config,
    execute_then_kill,
    free_port,
    start,
    stop,
    until,
    valid_theta,
)

from kinlearn.drivers import codec
from kinlearn.drivers.codec import Flag
from kinlearn.drivers.zenoh_config import LinkOptions, keys, session_config
from kinlearn.drivers.zenoh_session import open_session
from kinlearn.errors import ConfigError, LifecycleError, LinkLostError
from kinlearn.hal.registry import load_robot_config, open_robot

pytestmark = pytest.mark.multiprocess


def _driver(port: int, *extra: str) -> subprocess.Popen:
    return start(
        ["driver", "zenoh", "--robot", "iiwa14", "--listen", f"tcp/127.0.0.1:{port}", *extra],
        ready="kinlearn driver zenoh: serving",
    )


@pytest.fixture(scope="module")
def shared_driver():
    port = free_port()
    # 0.5 s: a raw client of the watchdog test may stall for a few 100 ms on a loaded host
    proc = _driver(port, "--watchdog", "0.5")
    yield port
    out = stop(proc)  # SIGTERM: a controlled stop, then 143
    assert "driver stats" in out and proc.returncode == 143, (proc.returncode, out)


def _config(tmp_path, port: int, name: str = "client", **options):
    opts = {"endpoint": f"tcp/127.0.0.1:{port}", **options}
    return load_robot_config(client_config(tmp_path, "zenoh", name=name, backend_options=opts))


def _stats(port: int) -> dict:
    with open_session(LinkOptions(endpoint=f"tcp/127.0.0.1:{port}"), listen=False) as s:
        for reply in s.get(keys("iiwa14")["stats"], timeout=2.0):
            return codec.decode_stats(reply.ok.payload.to_bytes())
    raise AssertionError("no stats reply")


def test_security_defaults():
    with pytest.raises(ConfigError, match="loopback"):
        session_config(LinkOptions(endpoint="tcp/0.0.0.0:7447"), listen=True)
    for bad in ("garbage", "tcp/127.0.0.1:99999", "tcp/127.0.0.1:0", "udp/127.0.0.1:7447"):
        with pytest.raises(ValueError, match="tcp/HOST:PORT|outside 1-65535"):
            LinkOptions(endpoint=bad)


def test_bad_backend_options_name_the_file_and_field(tmp_path):
    with pytest.raises(ConfigError, match=r"client\.yaml: backend_options\.endpoint: .*99999"):
        _config(tmp_path, 99999)
    with pytest.raises(ConfigError, match=r"client\.yaml: backend_options\.auth\.password"):
        _config(tmp_path, 7447, auth={"user": "alice", "password": ""})
    with pytest.raises(ConfigError, match="tls options"):
        session_config(LinkOptions(endpoint="tls/127.0.0.1:7447"), listen=True)
    c = session_config(LinkOptions(endpoint="tcp/127.0.0.1:7447"), listen=False)
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("mode")) == "client"


def test_low_latency_transport_by_default():
    """Both ends use zenoh's low-latency transport (no tx queue thread) unless told not to."""
    for listen in (True, False):
        c = session_config(LinkOptions(endpoint="tcp/127.0.0.1:7447"), listen=listen)
        assert json.loads(c.get_json("transport/unicast/lowlatency")) is True
        assert json.loads(c.get_json("transport/unicast/qos/enabled")) is False
    off = LinkOptions(endpoint="tcp/127.0.0.1:7447", low_latency=False)
    c = session_config(off, listen=True)
    assert json.loads(c.get_json("transport/unicast/lowlatency")) is False


def test_cpu_latency_request_holds_until_closed(tmp_path):
    """The PM QoS request writes the limit as a 32-bit integer and holds the file open."""
    import os
    import struct

    from kinlearn.drivers.cpu_latency import CpuLatencyRequest

    device = tmp_path / "cpu_dma_latency"  # a regular file stands in for the device
    device.touch()
    with CpuLatencyRequest(7, device=str(device)) as request:
        assert request.held and struct.unpack("=i", device.read_bytes()) == (7,)
        fd = request._fd
        os.fstat(fd)  # open while held
    assert not request.held
    with pytest.raises(OSError):
        os.fstat(fd)  # closed: the kernel drops the request
    with pytest.raises(ConfigError, match="--cpu-latency: .*missing"):
        CpuLatencyRequest(0, device=str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="--cpu-latency: -1 µs: must be >= 0"):
        CpuLatencyRequest(-1, device=str(device))
    # (the driver CLI's own check: tests/drivers/test_driver_cli.py)
    # a client backend's own request: a bad value is refused in its config (file, field)
    with pytest.raises(ConfigError, match=r"client\.yaml: backend_options\.cpu_latency"):
        open_robot(_config(tmp_path, 7447, cpu_latency=-1))


def _collect(robot: str, out, samples: int) -> None:
    run = subprocess.run(
        [*KINLEARN, "collect", "--robot", str(robot), "--motions", "1", "--samples", str(samples)]
        + ["-o", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr


def test_collect_through_the_driver(shared_driver, tmp_path):
    """``kinlearn collect`` against the driver in another process: the in-process dataset,
    one control period later."""
    from kinlearn.data.dataset import Dataset

    cfg = client_config(
        tmp_path, "zenoh", backend_options={"endpoint": f"tcp/127.0.0.1:{shared_driver}"}
    )
    N = 50  # 5 s: the excitation moves the joints over 1.4 rad
    _collect(cfg, tmp_path / "ds", N)
    _collect("iiwa14", tmp_path / "local", N)  # the same settings, in process
    ds, local = Dataset.open(tmp_path / "ds"), Dataset.open(tmp_path / "local")
    rec = ds.motion(ds.motion_indices[0])
    # Every sample is the reading of the driver cycle at its instant, never an off-grid
    # one, and none is lost: collect drains the backends' histories (read_since), so a
    # descheduled collector or a pose arriving after its state still fills its slot.
    # A reading that arrived has its time offset in align_* (NaN: none arrived), valid
    # or not: the simulated sensors drop 0.5 % of readings on purpose.
    assert rec.theta_raw.shape == (N, 7)
    lost = [np.flatnonzero(np.isnan(a)).tolist() for a in (rec.align_theta, rec.align_pose)]
    assert lost == [[], []], f"samples without a joint / pose reading: {lost}"
    assert rec.theta_valid.sum() >= N - 2 and rec.pose_valid.sum() >= N - 2
    assert np.all(np.abs(rec.align_theta[rec.theta_valid]) <= 0.5 * 0.005 + 1e-9)
    assert ds.robot_identity == load_robot_config("iiwa14").robot_description().identity()
    # Equivalent to the in-process backend: same robot, same commands, and the same
    # measured trajectory delayed by whole control periods: a command answers a state
    # and applies at the next cycle (as on hardware), one more for each cycle the
    # client answered late (the driver holds, then its rate limiter catches up). Each
    # sample, shifted by its best whole number of periods (1-6), agrees to about the
    # encoder noise (1e-4 rad; median here 1e-4 idle, 2-5e-4 with two CPU hogs, p90 up
    # to 2e-3): a tenth of one period's travel at these speeds (~6e-3 rad) in the
    # median. Unshifted it does not.
    ref = local.motion(local.motion_indices[0])
    assert local.robot_identity == ds.robot_identity
    np.testing.assert_array_equal(ref.theta_cmd, rec.theta_cmd)
    assert np.ptp(ref.theta_cmd, axis=0).max() > 0.5
    h, period = 0.1, 0.005
    moving = np.abs(ref.dtheta).max(1) > 0.01  # > 0.1 rad/s: a lag shows
    assert moving.sum() >= N // 2
    err = np.stack(
        [
            np.abs(ref.theta - ref.dtheta * (k * period / h) - rec.theta).max(1)[moving]
            for k in range(7)
        ]
    )
    best = err[1:].min(0)
    assert np.median(best) < 6e-4 and np.percentile(best, 90) < 3e-3, best
    assert np.median(err[0]) > 4 * np.median(best), (err[0], best)
    # Joints and tip were measured at the same driver cycle: FK(θ) matches the tip
    # to the noise level (0.5 mm tracker, 1e-4 rad encoders), not one cycle apart.
    handle = open_robot("iiwa14")
    truth = handle.robot.ground_truth()
    ok = rec.theta_valid & rec.pose_valid
    P, _ = truth.fk(rec.theta_raw[ok])
    err = np.linalg.norm(P - rec.position_raw[ok], axis=1)
    assert np.median(err) < 2e-3, err
    handle.close()


def test_hal_streams_and_pose_pairs(shared_driver, tmp_path):
    import os

    from kinlearn.drivers.cpu_latency import DEVICE

    # The client holds its own CPU latency request from configure() to close() (where the
    # device is writable, as it is for root here).
    hold = {"cpu_latency": 0} if os.access(DEVICE, os.W_OK) else {}
    handle = open_robot(_config(tmp_path, shared_driver, **hold))
    robot, sensor = handle.robot, handle.sensor
    with handle:
        robot.configure()
        sensor.configure()
        assert (robot._latency is not None and robot._latency.held) == bool(hold)
        q = np.array(robot.activate().theta)
        q = np.clip(q, robot.description.lower, robot.description.upper)
        start_t = time.monotonic()
        for _ in range(40):
            q = q + 0.002
            robot.write(q)
        elapsed = time.monotonic() - start_t
        assert robot.commands_on_receive > 0  # most writes wait and go out on arrival
        js = robot.read()
        ps = sensor.read_seq(js.seq, timeout=0.05)  # its own connection: may come just after
        assert ps is not None and ps.seq == js.seq and ps.t == js.t
        # and read_since() gives every kept cycle after a given one, oldest first
        states = robot.read_since(js.seq - 5)
        assert [s.seq for s in states][:5] == list(range(js.seq - 4, js.seq + 1))
        assert all(a.t < b.t for a, b in zip(states, states[1:], strict=False))
        # paced by the driver: 40 writes take about 40 control periods
        assert elapsed > 30 * robot.description.control_period
        time.sleep(0.1)
        assert np.max(np.abs(valid_theta(robot) - q)) < 2e-3
        robot.deactivate()
    assert robot._latency is None or not robot._latency.held  # closed with the robot


def test_receive_thread_answers_only_the_newest_owned_state(tmp_path):
    """The armed command goes out on zenoh's thread only for a fresh state signed for us."""
    from types import SimpleNamespace

    from kinlearn.drivers.session_keys import SessionKeys
    from kinlearn.drivers.zenoh_link import LatestMessage
    from kinlearn.drivers.zenoh_robot import ZenohRobot

    robot = ZenohRobot(_config(tmp_path, 7447))
    keys = SessionKeys(tag=0xABC, client_to_driver=bytes(32), driver_to_client=bytes(range(32)))
    robot._session_keys = keys
    robot._rx = LatestMessage(codec.Kind.STATE, dof=7, what="state", period=0.005)
    robot._rx.trust(keys.tag, keys.driver_to_client)
    sent = []  # what went on the wire, decoded
    robot._command_pub = SimpleNamespace(put=lambda p: sent.append(codec.decode(p, dof=7)))
    robot._active.set()

    def state(seq, tag=keys.tag, key=keys.driver_to_client):
        payload = codec.state(
            seq, 0.0, np.zeros(7), flags=int(Flag.ACTIVE), tag=tag, ack=0, key=key
        )
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))

    robot._on_state(state(5))  # nothing armed: only stored
    assert not sent and robot._rx.latest(timeout=1).seq == 5
    theta = np.linspace(-1, 1, 7)
    armed = robot._prepare(theta)
    robot._answered, robot._armed = 3, armed  # the caller skipped state 4 and 5
    robot._on_state(state(4))  # newer than the answered one, but out of order: not answered
    robot._on_state(state(6, tag=12345))  # another session's: left for write(), not stored
    robot._on_state(state(6, key=bytes(32)))  # our tag, a forger's MAC: dropped
    robot._on_state(state(10**12, key=None))  # unsigned, a huge seq: dropped
    assert not sent and robot._armed is armed and robot._rx.unauthenticated == 3
    robot._on_state(state(7))
    assert len(sent) == 1 and robot._armed is None and robot._answered == 7
    cmd = sent[0]
    assert cmd.kind is codec.Kind.COMMAND and cmd.ref == 7 and cmd.tag == keys.tag
    assert cmd.seq == 1 and np.array_equal(cmd.values, theta)
    np.testing.assert_array_equal(robot._theta_hold, theta)
    assert robot.commands_on_receive == 1 and robot._rx.latest(timeout=1).seq == 7
    robot._armed = armed
    robot._on_state(state(7))  # a repeat of the answered state: stale
    assert len(sent) == 1 and robot._rx.stale == 2


def test_second_client_cannot_command(shared_driver, tmp_path):
    a = open_robot(_config(tmp_path, shared_driver, name="a"))
    b = open_robot(_config(tmp_path, shared_driver, name="b"))
    try:
        a.robot.configure()
        b.robot.configure()
        q = np.array(a.robot.activate().theta)
        with pytest.raises(LifecycleError, match="another client"):
            b.robot.activate()
        before = _stats(shared_driver)["rejected"]
        # commands of a session that is not the owner's, on the wire: refused, counted
        with open_session(
            LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"), listen=False
        ) as s:
            pub = s.declare_publisher(keys("iiwa14")["command"])
            for i in range(5):
                pub.put(codec.command(i + 1, 0.0, q + 0.001, tag=12345, key=bytes(32)))
                time.sleep(0.01)
        deadline = time.monotonic() + 5
        while _stats(shared_driver)["rejected"] < before + 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _stats(shared_driver)["rejected"] >= before + 5
        assert np.max(np.abs(valid_theta(a.robot) - q)) < 1e-3
        a.robot.write(q)  # a still commands
        a.robot.deactivate()
    finally:
        a.close()
        b.close()


def test_description_mismatch_is_refused(shared_driver, tmp_path):
    limits = load_robot_config("iiwa14").limits.model_dump()
    limits["velocity"] = [v * 2 for v in limits["velocity"]]
    cfg = client_config(
        tmp_path,
        "zenoh",
        limits=limits,
        backend_options={"endpoint": f"tcp/127.0.0.1:{shared_driver}"},
    )
    handle = open_robot(load_robot_config(cfg))
    with handle, pytest.raises(ConfigError, match="identity"):
        handle.robot.configure()


def test_watchdog_halts_when_commands_stop(shared_driver):
    """A raw client (no keep-alive) activates, moves, goes silent: the driver halts.

    Conditions, not timings: under load the test process may stall long enough for the
    watchdog to trip mid-stream, which must end the same way."""
    client = RawClient(LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"))

    def halted(m):
        return m.has(Flag.WATCHDOG) and not m.has(Flag.ACTIVE)

    try:
        client.latest()
        keys_ = client.activate()
        assert keys_ is not None
        assert until(
            lambda: any(m.tag == keys_.tag and m.has(Flag.ACTIVE) for _, m in client.states)
        )
        start_q = client.latest().values.copy()
        q = start_q.copy()
        for i in range(60):  # 0.3 s at 1 mrad a step (each within the watchdog's 0.5 s)
            q[0] += 1e-3
            client.command(i + 1, q)
            time.sleep(0.005)
        silent = time.monotonic()
        assert until(lambda: halted(client.latest()))
        tripped = time.monotonic()
        assert until(lambda: client.states[-1][0] > tripped + 0.2)  # 0.2 s of halted states
        states = list(client.states)
    finally:
        client.close()
    assert states[-1][1].values[0] - start_q[0] > 0.005  # it moved
    after = [m for t, m in states if t > max(silent, tripped)]
    assert len(after) >= 10 and all(halted(m) for m in after)
    theta = np.array([m.values for m in after if m.has(Flag.VALID)])
    assert np.max(np.abs(theta - theta.mean(axis=0))) < 1e-3  # halted (noise 1e-4 rad)


def test_malformed_payloads_are_counted_not_fatal(shared_driver):
    before = _stats(shared_driver)["malformed"]
    junk = (b"", b"KL", b"\x00" * 100, codec.command(1, 0, [0.0] * 6, tag=5, key=bytes(32)))
    with open_session(LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"), listen=False) as s:
        pub = s.declare_publisher(keys("iiwa14")["command"])
        for payload in junk:
            pub.put(payload)
        for payload in junk[1:]:  # (an empty query payload is no payload at all)
            list(s.get(keys("iiwa14")["control"], payload=payload, timeout=1.0))
    deadline = time.monotonic() + 5
    while _stats(shared_driver)["malformed"] < before + 7 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _stats(shared_driver)["malformed"] >= before + 7


def test_forgeries_without_access_control_are_refused(shared_driver, tmp_path):
    """No TLS, no auth: any local process reaches the endpoint (a peer-mode driver routes
    between its clients). It reads the owner's session tag from the states and sniffs its
    commands, yet its forged deactivation, its commands under the owner's tag (a huge
    seq, and an exact replay) and a forged state with a huge seq change nothing: the
    owner keeps commanding and its link stays up. (On version 1 each of these worked.)"""
    handle = open_robot(_config(tmp_path, shared_driver))
    robot = handle.robot
    mallory = RawClient(LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"))
    sniffed = []
    sniffer = mallory.session.declare_subscriber(
        keys("iiwa14")["command"], lambda x: sniffed.append(x.payload.to_bytes())
    )
    try:
        robot.configure()
        handle.sensor.configure()
        q = np.array(robot.activate().theta)
        for _ in range(10):
            robot.write(q)
        before = _stats(shared_driver)
        assert until(lambda: mallory.latest().tag == robot.tag and sniffed)
        tag = mallory.latest().tag  # the owner's session, in the clear
        replay = sniffed[-1]  # one of the owner's signed commands
        # 1. a forged deactivation under the owner's tag (no key: a made-up MAC)
        refused = mallory.ask(
            keys("iiwa14")["control"], codec.deactivate(10**9, 0.0, tag=tag, key=bytes(32))
        )
        assert [codec.decode(r).has(Flag.REFUSED) for r in refused] == [True]
        # 2. hijack: commands under the owner's tag with a huge seq, and a replay
        for i in range(5):
            mallory.command(2**62 + i, q + 0.01, tag=tag, key=bytes(32))
        mallory.session.put(keys("iiwa14")["command"], replay)
        # 3. a forged state with a huge seq, flagged as the owner's
        forged = codec.state(2**62, 0.0, q, flags=int(Flag.VALID | Flag.ACTIVE), tag=tag, ack=0)
        mallory.session.put(keys("iiwa14")["state"], forged)
        # 4. a pose for the coming cycle, unsigned: the robot's own tracker drops it
        fake = codec.pose(mallory.latest().seq + 2, 0.0, [9, 9, 9], np.eye(3), valid=True)
        mallory.session.put(keys("iiwa14")["pose"], fake)
        for _ in range(40):  # the owner goes on, and its link holds
            q = q + 0.001
            robot.write(q)
        assert until(lambda: np.max(np.abs(robot.read().theta - q)) < 2e-3)  # the owner's
        assert until(
            lambda: _stats(shared_driver)["forged"] >= before["forged"] + 6, step=0.1
        )  # the deactivation + 5 commands
        after = _stats(shared_driver)
        assert after["stale"] >= before["stale"] + 1  # the replay
        assert after["activations"] == before["activations"]
        assert robot._rx.unauthenticated >= 1  # the forged state reached us, and was dropped
        assert handle.sensor._latest.unauthenticated >= 1  # and so was the pose
        robot.deactivate()
    finally:
        sniffer.undeclare()
        mallory.close()
        handle.close()


def test_sigkill_driver_raises_link_lost(tmp_path):
    port = free_port()
    proc = _driver(port)
    timeout = 0.25
    handle = open_robot(_config(tmp_path, port, timeout=timeout))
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
        detected = time.monotonic() - killed
        assert detected < timeout + 0.1, detected
    finally:
        handle.close()
        stop(proc)


@pytest.mark.slow
def test_execute_through_driver_then_sigkill(tmp_path, small_model):
    """``kinlearn execute`` streams through the driver; SIGKILL it mid-run: exit 1, run saved.

    The model and path: the ``small_model`` fixture (the exact chain: only the
    transport is under test).
    """

    model, path = small_model
    port = free_port()
    proc = _driver(port)
    cfg = client_config(tmp_path, "zenoh", backend_options={"endpoint": f"tcp/127.0.0.1:{port}"})
    argv = [str(path), "--model", str(model), "--robot", str(cfg), "--allow-extrapolation"]
    execute_then_kill(argv, proc, tmp_path / "run")
