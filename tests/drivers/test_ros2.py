"""The ros2 backend end to end: a Zenoh router (started here), the simulated ros2_control arm
(``kinlearn driver ros2``, another process) and kinlearn's HAL / CLI on top.

The simulated arm publishes its JointState names in reverse order and its controller takes
its joints in yet another order, so a backend that read or wrote by position would fail.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from driver_helpers import (
    KINLEARN,
    certificates,
    client_config,
    driver_stats,
    execute_then_kill,
    free_port,
    start,
    stop,
)

from kinlearn.drivers import ros2_messages as msgs
from kinlearn.drivers.ros2_node import Ros2Link, Ros2Session, open_ros2_session
from kinlearn.drivers.ros2_wire import ATTACHMENT, GID_SIZE, Qos, topic_key
from kinlearn.errors import ConfigError, LimitError, LinkLostError
from kinlearn.hal.registry import load_robot_config, open_robot

pytestmark = pytest.mark.multiprocess

CONTROLS = [f"joint{i}" for i in range(1, 8)]
ROS_NAMES = [f"lbr_A{i}" for i in range(1, 8)]
STATE_ORDER = ROS_NAMES[::-1]
CONTROLLER_ORDER = ROS_NAMES[3:] + ROS_NAMES[:3]


def _router():
    port = free_port()
    return port, open_ros2_session(Ros2Link(endpoint=f"tcp/127.0.0.1:{port}"), router=True)


@pytest.fixture(scope="module")
def router():
    """The router the shared arm uses."""
    port, session = _router()
    yield port
    session.close()


@pytest.fixture
def own_router():
    """A router for one test's own arm (another arm on the shared one would answer too)."""
    port, session = _router()
    yield port
    session.close()


def _arm(port: int, *extra: str) -> subprocess.Popen:
    return start(
        ["driver", "ros2", "--robot", "iiwa14", "--router", f"tcp/127.0.0.1:{port}"]
        + ["--joint-names", ",".join(ROS_NAMES), "--joint-state-order", ",".join(STATE_ORDER)]
        + ["--controller-joints", ",".join(CONTROLLER_ORDER), *extra],
        ready="kinlearn driver ros2:",
    )


REFUSED: dict[str, int] = {}  # what the shared arm must have refused, by the tests that ran


@pytest.fixture(scope="module")
def arm(router):
    proc = _arm(router)
    yield router
    stats = driver_stats(stop(proc))
    assert stats["rejected"] >= REFUSED.get("rejected", 0), stats
    assert stats["malformed"] >= REFUSED.get("malformed", 0), stats


def _config_file(tmp_path, port: int, name: str = "client", **options):
    opts = {
        "endpoint": f"tcp/127.0.0.1:{port}",
        "joint_names": ROS_NAMES,
        "controller_joints": CONTROLLER_ORDER,
        **options,
    }
    return client_config(tmp_path, "ros2", name=name, backend_options=opts)


def _config(tmp_path, port: int, name: str = "client", **options):
    return load_robot_config(_config_file(tmp_path, port, name, **options))


def test_hal_through_the_router(arm, tmp_path):
    """Joints by name, commands in the controller's order, poses paired with their cycle."""
    handle = open_robot(_config(tmp_path, arm))
    robot, sensor = handle.robot, handle.sensor
    with handle:
        robot.configure()
        sensor.configure()
        first = robot.activate()
        q = np.array(first.theta)
        # a ramp on one joint at a time shows any permutation
        for j in range(7):
            for _ in range(8):
                q[j] += 0.002
                robot.write(q)
        assert robot.commands_on_receive > 20  # most answers go out on the JointState's arrival
        time.sleep(0.05)
        js = [s for s in robot.read_since(0) if s.valid][-1]  # 0.5 % are simulated dropouts
        assert np.max(np.abs(js.theta - q)) < 2e-3, js.theta - q  # encoder noise 1e-4
        assert js.t > 1e9  # header.stamp on the ROS clock (UNIX epoch)
        states = robot.read_since(js.seq - 5)
        assert [s.seq for s in states][:5] == list(range(js.seq - 4, js.seq + 1))
        # the tip pose is the iiwa14's: FK of the measured joints, to the tracker noise
        truth = open_robot("iiwa14").robot.ground_truth()
        pairs = {s.t: s for s in robot.read_since(0) if s.valid}
        poses = sensor.read_since(0)
        # same cycle, same stamp (best-effort poses may arrive late or not at all under load)
        matched = [(pairs[p.t], p) for p in poses if p.t in pairs]
        assert len(matched) > 10 and len(matched) >= len(poses) // 2, (len(matched), len(poses))
        P, _ = truth.fk(np.array([s.theta for s, _ in matched]))
        err = np.linalg.norm(P - np.array([p.position for _, p in matched]), axis=1)
        assert np.median(err) < 2e-3, err
        with pytest.raises(LimitError):
            robot.write(q + 1.0)  # the HAL refuses a jump; nothing is sent
        sent = robot.commands_sent
        with pytest.raises(LimitError):
            robot.write(np.full(7, np.nan))
        assert robot.commands_sent == sent
        robot.deactivate()
    assert robot.malformed == 0 and robot.stale == 0


def test_graph_shows_kinlearn(arm, tmp_path):
    """The node and its endpoints appear in the ROS graph (what ros2 node/topic list read)."""
    handle = open_robot(_config(tmp_path, arm))
    with handle:
        handle.robot.configure()
        handle.sensor.configure()
        s = Ros2Session(Ros2Link(endpoint=f"tcp/127.0.0.1:{arm}"))
        try:
            graph = s.graph()
        finally:
            s.close()
    js = msgs.type_hash(msgs.JOINT_STATE)
    cmd = msgs.type_hash(msgs.FLOAT64_MULTI_ARRAY)
    suffixes = [
        "/NN/%/%/kinlearn",
        f"/MS/%/%/kinlearn/%joint_states/sensor_msgs::msg::dds_::JointState_/{js}/::,10:,:,:,,",
        "/MP/%/%/kinlearn/%forward_position_controller%commands/"
        f"std_msgs::msg::dds_::Float64MultiArray_/{cmd}/::,10:,:,:,,",
        "/NN/%/%/kinlearn_tracker",
        "/NN/%/%/joint_state_broadcaster",
        "/NN/%/%/forward_position_controller",
    ]
    for suffix in suffixes:
        assert any(k.endswith(suffix) for k in graph), (suffix, graph)
    assert any("/MS/%/%/kinlearn_tracker/%vrpn_mocap%iiwa14%pose/" in k for k in graph), graph


def test_rogue_samples_are_refused(arm, tmp_path):
    """Missing or malformed attachments, bad CDR, replays, forged sequence numbers, another
    publisher of our joints: all refused and counted; the robot goes on as before."""
    handle = open_robot(_config(tmp_path, arm, name="rogue"))
    robot = handle.robot
    key = topic_key(0, "/joint_states", msgs.JOINT_STATE, msgs.type_hash(msgs.JOINT_STATE))
    with handle:
        robot.configure()
        q = np.array(robot.activate().theta)
        gid = robot._publisher_gid
        last = robot._seq_check.last(gid)
        fake = msgs.encode_joint_state(time.time(), STATE_ORDER, np.full(7, 0.3))
        rogue = Ros2Session(Ros2Link(endpoint=f"tcp/127.0.0.1:{arm}"))
        try:
            pub = rogue.zenoh.declare_publisher(key)

            def att(seq, g=gid):
                return ATTACHMENT.pack(seq, time.time_ns(), GID_SIZE, g)

            pub.put(fake)  # no attachment
            pub.put(fake, attachment=b"\x01" * 20)  # malformed attachment
            pub.put(b"\x00\x01\x00\x00garbage", attachment=att(last + 100_000_000))
            pub.put(fake, attachment=att(2**62))  # forged: a huge sequence number
            pub.put(fake, attachment=att(last))  # replayed
            pub.put(fake, attachment=att(1, b"x" * 16))  # another publisher of our joints
            time.sleep(0.1)
            for _ in range(40):  # the genuine stream goes on: nothing was poisoned
                robot.write(q)
        finally:
            rogue.close()
        theta = np.array([s.theta for s in robot.read_since(0)])
        assert not np.any(np.all(np.abs(theta - 0.3) < 1e-9, axis=1))  # no forged state read
        assert robot._sub.malformed >= 2  # missing + malformed attachment
        assert robot.stale >= 3  # garbage with a jump, forged, replayed
        assert robot.foreign >= 1
        robot.deactivate()


def test_commands_from_another_publisher_are_refused(arm, tmp_path):
    """The arm follows one commander; another's commands (even valid ones) move nothing."""
    handle = open_robot(_config(tmp_path, arm, name="owner"))
    robot = handle.robot
    key = topic_key(
        0,
        "/forward_position_controller/commands",
        msgs.FLOAT64_MULTI_ARRAY,
        msgs.type_hash(msgs.FLOAT64_MULTI_ARRAY),
    )
    with handle:
        robot.configure()
        q = np.array(robot.activate().theta)
        for _ in range(10):
            robot.write(q)
        other = Ros2Session(Ros2Link(endpoint=f"tcp/127.0.0.1:{arm}"))
        try:
            pub = other.node("intruder").publisher(
                "/forward_position_controller/commands", msgs.FLOAT64_MULTI_ARRAY, Qos()
            )
            assert pub.key == key
            for _ in range(20):
                pub.put(msgs.encode_commands((q + 0.002)[robot._command_order]))
                robot.write(q)
            far = (q + 2.5)[robot._command_order]  # outside a step the velocity limit allows
            pub.put(msgs.encode_commands(far))
            pub.put(msgs.encode_commands(q[robot._command_order][:6]))  # wrong length
            nan = msgs.encode_commands(q[robot._command_order])[:-8] + np.float64(np.nan).tobytes()
            pub.put(nan)  # NaN on the wire (a ROS node could send one; kinlearn never does)
            for _ in range(5):
                robot.write(q)
            # 20 valid ones, the jump and the NaN refused; the wrong length malformed: the
            # shared arm's counters say so when it stops (fixture ``arm``)
            REFUSED.update(rejected=22, malformed=1)
        finally:
            other.close()
        time.sleep(0.05)
        assert np.max(np.abs(robot.read().theta - q)) < 1e-3
        robot.deactivate()


def test_wrong_setups_are_config_errors(arm, tmp_path, capsys):
    """A wrong joint set, controller or control period is named in one line, exit 2."""
    cases = {
        "backend_options.joint_names": {"joint_names": CONTROLS, "controller_joints": CONTROLS},
        "backend_options.controller": {"controller": "no_such_controller"},
        "control_period": {},
    }
    for field, options in cases.items():
        path = _config_file(tmp_path, arm, name="bad", connect_timeout=1.0, **options)
        if field == "control_period":
            text = path.read_text().replace("control_period: 0.005", "control_period: 0.01")
            path.write_text(text)
        handle = open_robot(load_robot_config(path))
        with handle, pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            handle.robot.configure()
    # not a permutation: refused before connecting; from the CLI in one line, exit 2
    from kinlearn.cli.main import main

    path = _config_file(tmp_path, arm, name="perm", controller_joints=ROS_NAMES[:6] + ["x"])
    argv = ["collect", "--robot", str(path), "--motions", "1", "--samples", "8"]
    code = main([*argv, "-o", str(tmp_path / "never"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "backend_options.controller_joints" in err, err
    assert len(err.strip().splitlines()) == 1, err


def _collect(robot, out, samples: int) -> None:
    run = subprocess.run(
        [*KINLEARN, "collect", "--robot", str(robot), "--motions", "1", "--samples", str(samples)]
        + ["-o", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr


def _best_delay(theta, dtheta, measured, step: float):
    """Per sample: the delay ``d`` (in samples, from ``step`` = one control period up to two
    samples) at which the reference trajectory (``theta`` and its rate × sample period
    ``dtheta``, cubic Hermite between samples) is nearest ``measured``; returns
    ``(max-joint residual, d)``."""
    n = len(theta)
    grid = np.arange(step, 2.0 + step / 2, step / 4)
    best = np.full(n, np.nan)
    delay = np.full(n, np.nan)
    for i in range(n):
        tau = i - grid
        j = np.floor(tau).astype(int)
        use = j >= 0
        j, u = j[use], (tau - np.floor(tau))[use][:, None]
        h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
        h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
        k = np.minimum(j + 1, n - 1)
        at = h00 * theta[j] + h10 * dtheta[j] + h01 * theta[k] + h11 * dtheta[k]
        res = np.abs(at - measured[i]).max(1)
        if np.isfinite(res).any():
            m = int(np.nanargmin(res))
            best[i], delay[i] = res[m], grid[use][m]
    return best, delay


def test_collect_through_ros2_equals_in_process(arm, tmp_path):
    """``kinlearn collect`` through ROS 2: the in-process dataset, delayed.

    Same commands; each moving sample equals the commanded trajectory delayed by one control
    period or more, to about the encoder noise (1e-4 rad), and the in-process sample (the
    commands applied at once) it does not; joints and tip were measured in the same cycle.
    The delay is fitted per sample (up to two samples, cubic Hermite between samples) and
    need not be a whole number of periods (test_zenoh's check): a command
    answered late is held a cycle and every later one comes a cycle later (the collector
    streams its commands, it does not skip), and the arm catches up at its velocity limit,
    so on a loaded host the lag grows in fractions of a period within a motion (seen: 1 ->
    2.2 -> 5.3 periods, and after the other tests on the shared arm 2 -> 18 periods).
    """
    from kinlearn.data.dataset import Dataset

    N = 40
    _collect(_config_file(tmp_path, arm), tmp_path / "ds", N)
    _collect("iiwa14", tmp_path / "local", N)
    ds, local = Dataset.open(tmp_path / "ds"), Dataset.open(tmp_path / "local")
    assert ds.robot_identity == local.robot_identity
    rec, ref = ds.motion(ds.motion_indices[0]), local.motion(local.motion_indices[0])
    np.testing.assert_array_equal(ref.theta_cmd, rec.theta_cmd)
    # 0.5 % of the simulated readings are dropouts (a JointState with NaN, no pose)
    assert rec.theta_valid.sum() >= N - 3 and rec.pose_valid.sum() >= N - 3
    h, period = 0.1, 0.005
    moving = np.abs(ref.dtheta).max(1) > 0.01
    assert moving.sum() >= N // 2
    # against the commanded trajectory (the same in both: Ruckig's, exact), which in process
    # is applied at once and through the driver one period or more later
    best, delay = _best_delay(ref.theta_cmd, ref.dtheta_cmd, rec.theta, period / h)
    best, delay = best[moving], delay[moving]
    ok = np.isfinite(best)
    assert ok.sum() >= moving.sum() - 3
    assert np.median(best[ok]) < 3e-4 and np.percentile(best[ok], 90) < 1e-3, (best, delay)
    unshifted = np.abs(ref.theta - rec.theta).max(1)[moving]
    assert np.nanmedian(unshifted) > 10 * np.median(best[ok]), (unshifted, best)
    truth = open_robot("iiwa14").robot.ground_truth()
    both = rec.theta_valid & rec.pose_valid
    P, _ = truth.fk(rec.theta_raw[both])
    assert np.median(np.linalg.norm(P - rec.position_raw[both], axis=1)) < 2e-3


@pytest.mark.slow
def test_execute_through_ros2_then_sigkill(own_router, tmp_path, small_model):
    """``kinlearn execute`` through ROS 2; the arm dies mid-run (SIGKILL): the silent link stops
    the executor, exit 1, the partial run kept. (How fast a silent link is detected:
    test_ros2_robot.py.)"""

    model, path = small_model
    router = own_router
    proc = _arm(router)
    cfg = _config_file(tmp_path, router)
    argv = [str(path), "--model", str(model), "--robot", str(cfg), "--allow-extrapolation"]
    execute_then_kill(argv, proc, tmp_path / "run")


def test_tls_auth_and_router_acl(tmp_path):
    """TLS + user/password to the router and its access control, kinlearn as a client: an
    authenticated intruder's forged JointStates (with the followed publisher's GID and the
    next sequence number) and commands never reach anyone; a wrong password cannot connect."""
    pem = certificates(tmp_path, clients=())
    ca, key, cert = pem["ca"], pem["server_key"], pem["server"]
    users = tmp_path / "users.txt"
    users.write_text("robot:r0b0t\nkinlearn:k1n\nintruder:bad\n")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    from pathlib import Path

    acl = Path(__file__).with_name("ros2_acl.json5")
    router = start(
        ["driver", "router", "--listen", endpoint, "--acl", str(acl)]
        + ["--tls-certificate", str(cert), "--tls-private-key", str(key)]
        + ["--auth-dictionary", str(users)],
        ready="router listening",
    )
    arm = start(
        ["driver", "ros2", "--robot", "iiwa14", "--router", endpoint, "--mode", "client"]
        + ["--tls-root-ca", str(ca), "--auth-user", "robot", "--auth-password", "r0b0t"]
        + ["--joint-names", ",".join(ROS_NAMES), "--controller-joints", ",".join(ROS_NAMES)],
        ready="kinlearn driver ros2:",
    )
    tls = {"root_ca_certificate": str(ca)}
    try:
        cfg = _config(
            tmp_path,
            port,
            endpoint=endpoint,
            tls=tls,
            auth={"user": "kinlearn", "password": "k1n"},
            controller_joints=ROS_NAMES,
        )
        handle = open_robot(cfg)
        robot = handle.robot
        with handle:
            robot.configure()
            q = np.array(robot.activate().theta)
            gid = robot._publisher_gid
            from kinlearn.drivers.zenoh_config import AuthOptions, TlsOptions

            intruder = Ros2Session(
                Ros2Link(
                    endpoint=endpoint,
                    tls=TlsOptions(root_ca_certificate=ca),
                    auth=AuthOptions(user="intruder", password="bad"),
                )
            )
            try:
                key = topic_key(
                    0, "/joint_states", msgs.JOINT_STATE, msgs.type_hash(msgs.JOINT_STATE)
                )
                forged = intruder.zenoh.declare_publisher(key)
                commands = intruder.node("intruder").publisher(
                    "/forward_position_controller/commands", msgs.FLOAT64_MULTI_ARRAY, Qos()
                )
                fake = msgs.encode_joint_state(time.time(), ROS_NAMES, np.full(7, 0.3))
                for _ in range(30):
                    last = robot._seq_check.last(gid)
                    forged.put(fake, attachment=ATTACHMENT.pack(last + 1, 0, GID_SIZE, gid))
                    commands.put(msgs.encode_commands(q + 0.002))
                    robot.write(q)
            finally:
                intruder.close()
            theta = np.array([s.theta for s in robot.read_since(0)])
            assert not np.any(np.all(np.abs(theta - 0.3) < 1e-9, axis=1))
            assert robot.stale == 0 and robot.foreign == 0 and robot._sub.malformed == 0
            time.sleep(0.05)
            assert np.max(np.abs(robot.read().theta - q)) < 1e-3
            robot.deactivate()
        wrong = open_robot(
            _config(
                tmp_path,
                port,
                name="wrong",
                endpoint=endpoint,
                tls=tls,
                auth={"user": "kinlearn", "password": "nope"},
                connect_timeout=1.0,
            )
        )
        with wrong, pytest.raises(LinkLostError):
            wrong.robot.configure()
    finally:
        stats = driver_stats(stop(arm))
        stop(router)
    # the intruder's commands never reached the arm: every command it got was kinlearn's
    assert stats["rejected"] == 0 and stats["stale"] == 0 and stats["malformed"] == 0, stats
    assert stats["activations"] == 1, stats
