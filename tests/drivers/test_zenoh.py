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
from driver_helpers import KINLEARN, client_config, driver_stats, free_port, start, stop

from kinlearn.drivers import codec
from kinlearn.drivers.codec import Flag
from kinlearn.drivers.zenoh_config import LinkOptions, keys, open_session, session_config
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
    proc = _driver(port, "--watchdog", "0.2")
    yield port
    out = stop(proc)
    assert "driver stats" in out, out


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
    # the driver CLI refuses it in one line, exit 2, before serving anything
    run = subprocess.run(
        [*KINLEARN, "driver", "zenoh", "--robot", "iiwa14", "--cpu-latency", "-5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2 and "--cpu-latency" in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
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
        assert np.max(np.abs(robot.read().theta - q)) < 2e-3
        robot.deactivate()
    assert robot._latency is None or not robot._latency.held  # closed with the robot


def test_receive_thread_answers_only_the_newest_owned_state(tmp_path):
    """The armed command goes out on zenoh's thread only for a fresh state naming us."""
    from types import SimpleNamespace

    from kinlearn.drivers.zenoh_link import LatestMessage
    from kinlearn.drivers.zenoh_robot import ZenohRobot

    robot = ZenohRobot(_config(tmp_path, 7447))
    robot._rx = LatestMessage(codec.Kind.STATE, dof=7, what="state")
    sent = []  # what went on the wire, decoded
    robot._command_pub = SimpleNamespace(put=lambda p: sent.append(codec.decode(p, dof=7)))
    robot._active.set()

    def state(seq, owner=robot.client_id):
        payload = codec.state(seq, 0.0, np.zeros(7), flags=int(Flag.ACTIVE), owner=owner, ack=0)
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))

    robot._on_state(state(5))  # nothing armed: only stored
    assert not sent and robot._rx.latest(timeout=1).seq == 5
    theta = np.linspace(-1, 1, 7)
    armed = codec.PreparedCommand(theta, client=robot.client_id)
    robot._answered, robot._armed = 3, armed  # the caller skipped state 4 and 5
    robot._on_state(state(4))  # newer than the answered one, but out of order: not answered
    robot._on_state(state(6, owner=12345))  # another owner: left for write()
    assert not sent and robot._armed is armed
    robot._on_state(state(7))
    assert len(sent) == 1 and robot._armed is None and robot._answered == 7
    cmd = sent[0]
    assert cmd.kind is codec.Kind.COMMAND and cmd.ref == 7 and cmd.client == robot.client_id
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
        # b's commands on the wire, bypassing its HAL: refused and counted, no motion
        with open_session(
            LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"), listen=False
        ) as s:
            pub = s.declare_publisher(keys("iiwa14")["command"])
            for i in range(5):
                pub.put(codec.command(i + 1, 0.0, q + 0.001, client=b.robot.client_id))
                time.sleep(0.01)
        time.sleep(0.1)
        assert _stats(shared_driver)["rejected"] >= before + 5
        assert np.max(np.abs(a.robot.read().theta - q)) < 1e-3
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
    """A raw client (no keep-alive) activates, moves, goes silent: the driver halts."""
    k = keys("iiwa14")
    states: list[tuple[float, codec.Message]] = []
    client = 777
    with open_session(LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"), listen=False) as s:
        s.declare_subscriber(
            k["state"],
            lambda x: states.append((time.monotonic(), codec.decode(x.payload.to_bytes()))),
        )
        ctl = s.declare_publisher(k["control"])
        cmd = s.declare_publisher(k["command"])
        time.sleep(0.2)
        ctl.put(codec.control(1, 0.0, client=client, activate=True))
        time.sleep(0.1)
        assert states[-1][1].client == client and states[-1][1].has(Flag.ACTIVE)
        q = states[-1][1].values.copy()
        for i in range(60):  # 0.3 s at 1 mrad a step
            q[0] += 1e-3
            cmd.put(codec.command(i + 1, time.monotonic(), q, client=client))
            time.sleep(0.005)
        silent = time.monotonic()
        time.sleep(0.6)
    moved = states[-1][1].values[0] - states[0][1].values[0]
    assert moved > 0.03
    after = [m for t, m in states if t > silent + 0.35]  # watchdog 0.2 s + margin
    assert after and all(m.has(Flag.WATCHDOG) and not m.has(Flag.ACTIVE) for m in after)
    theta = np.array([m.values for m in after if m.has(Flag.VALID)])
    assert np.max(np.abs(theta - theta.mean(axis=0))) < 1e-3  # halted (noise 1e-4 rad)


def test_malformed_payloads_are_counted_not_fatal(shared_driver):
    before = _stats(shared_driver)["malformed"]
    with open_session(LinkOptions(endpoint=f"tcp/127.0.0.1:{shared_driver}"), listen=False) as s:
        for key in ("command", "control"):
            pub = s.declare_publisher(keys("iiwa14")[key])
            for junk in (b"", b"KL", b"\x00" * 100, codec.command(1, 0, [0.0] * 6, client=5)):
                pub.put(junk)
        time.sleep(0.2)
    assert _stats(shared_driver)["malformed"] >= before + 8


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


def _certificates(tmp_path):
    """A throw-away CA and a server certificate it signed, for localhost / 127.0.0.1.

    (rustls refuses a self-signed CA certificate used directly as the server's.)
    """

    def ssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tmp_path)

    ssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-days",
        "1",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-subj",
        "/CN=kinlearn-test-ca",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign",
    )
    ssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "key.pem",
        "-out",
        "srv.csr",
        "-subj",
        "/CN=localhost",
    )
    (tmp_path / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth\n"
    )
    ssl(
        "x509",
        "-req",
        "-in",
        "srv.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "1",
        "-out",
        "cert.pem",
        "-extfile",
        "ext.cnf",
    )
    return tmp_path / "ca.pem", tmp_path / "key.pem", tmp_path / "cert.pem"


def test_tls_and_user_password(tmp_path):
    ca, key, cert = _certificates(tmp_path)
    users = tmp_path / "users.txt"
    users.write_text("kinlearn:s3cret\n")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    proc = start(
        [
            "driver",
            "zenoh",
            "--robot",
            "iiwa14",
            "--listen",
            endpoint,
            "--tls-certificate",
            str(cert),
            "--tls-private-key",
            str(key),
            "--auth-user",
            "kinlearn",
            "--auth-password",
            "s3cret",
            "--auth-dictionary",
            str(users),
        ],
        ready="kinlearn driver zenoh: serving",
    )
    try:
        tls = {"root_ca_certificate": str(ca)}
        good = open_robot(
            load_robot_config(
                client_config(
                    tmp_path,
                    "zenoh",
                    name="good",
                    backend_options={
                        "endpoint": endpoint,
                        "tls": tls,
                        "auth": {"user": "kinlearn", "password": "s3cret"},
                    },
                )
            )
        )
        with good:
            good.robot.configure()
            q = np.array(good.robot.activate().theta)
            for _ in range(10):
                good.robot.write(q)
            good.robot.deactivate()
        bad = open_robot(
            load_robot_config(
                client_config(
                    tmp_path,
                    "zenoh",
                    name="bad",
                    backend_options={
                        "endpoint": endpoint,
                        "tls": tls,
                        "connect_timeout": 1.0,
                        "auth": {"user": "kinlearn", "password": "wrong"},
                    },
                )
            )
        )
        with bad, pytest.raises(LinkLostError):
            bad.robot.configure()
        plain = open_robot(_config(tmp_path, port, name="plain", connect_timeout=1.0))
        with plain, pytest.raises(LinkLostError):
            plain.robot.configure()  # plain TCP to a TLS port: no driver there
    finally:
        out = stop(proc)
    assert driver_stats(out)["activations"] == 1


LINE_PATH = """\
robot: iiwa14
description: 3 cm line from the model's own tip at home, position only (driver kill test)
controlled: [x, y, z]
tolerance: {{position: 0.3, angle_deg: 180.0}}
path:
  duration: 3.0
  samples: 30
  timing: smooth
  generator: {{type: line, start: {start}, end: {end}, rpy: [3.141593, 0.0, 3.141593]}}
"""


@pytest.mark.slow
def test_execute_through_driver_then_sigkill(tmp_path):
    """``kinlearn execute`` streams through the driver; SIGKILL it mid-run: exit 1, run saved.

    The model is a quick, inaccurate one (in-process data, 20 epochs): only the
    transport is under test, so the path is a short line with a loose tolerance.
    """

    def kl(*args, timeout=120):
        run = subprocess.run([*KINLEARN, *args], capture_output=True, text=True, timeout=timeout)
        assert run.returncode == 0, run.stdout + run.stderr

    kl(
        "collect",
        "--robot",
        "iiwa14",
        "--motions",
        "3",
        "--samples",
        "40",
        "-o",
        str(tmp_path / "ds"),
        "--no-progress",
    )
    kl(
        "fit",
        str(tmp_path / "ds"),
        "-o",
        str(tmp_path / "model"),
        "--epochs",
        "20",
        "--seeds",
        "1",
        "--no-progress",
    )
    from kinlearn.model.folder import load_model

    # Start where the (inaccurate) model itself puts the tip at home: IK stays near home.
    home = load_robot_config("iiwa14").robot_description().home
    tip = load_model(tmp_path / "model").pose(home)[:3]
    path = tmp_path / "line.yaml"
    path.write_text(
        LINE_PATH.format(start=tip.round(4).tolist(), end=(tip + [0, 0.03, 0]).round(4).tolist())
    )
    port = free_port()
    proc = _driver(port)
    cfg = client_config(tmp_path, "zenoh", backend_options={"endpoint": f"tcp/127.0.0.1:{port}"})
    run_dir = tmp_path / "run"
    ex = subprocess.Popen(
        [
            *KINLEARN,
            "execute",
            str(path),
            "--model",
            str(tmp_path / "model"),
            "--robot",
            str(cfg),
            "--allow-extrapolation",
            "-o",
            str(run_dir),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        first = ""
        for line in iter(ex.stdout.readline, ""):
            first += line  # a warning may come first (stderr is merged)
            if line.startswith("plan:"):
                break
        assert first.splitlines() and first.splitlines()[-1].startswith("plan:"), first
        time.sleep(1.0)  # streaming now (approach + 3 s path)
        proc.send_signal(signal.SIGKILL)
        out = first + ex.communicate(timeout=60)[0]
    finally:
        if ex.poll() is None:
            ex.kill()
        stop(proc)
    assert ex.returncode == 1, out
    assert "link lost" in out, out
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert "link_lost" in json.dumps(metrics), metrics
    assert (run_dir / "measured.csv").stat().st_size > 0
