"""Benchmark the Zenoh, CAN and ROS 2 drivers on loopback: round trip, late cycles, lost commands.

For each transport: start ``kinlearn driver …`` (a separate process) serving the
simulated iiwa14 at ``--period`` (default 1 ms = 1 kHz), connect the HAL backend
(``ZenohRobot`` / ``CanRobot`` over a socat pty pair with the ``serial`` framing),
activate, and stream ``write()`` for ``--seconds`` (default 60): each ``write()``
waits for the driver's next state and answers it at once. Printed figures:

- state→command round trip, measured by the driver on its monotonic clock: from
  handing a state to zenoh (``put``, after the tracker's pose put) or to the CAN bus
  to receiving the command that refers to it (median, p99, max); for Zenoh, how many
  commands the client's receive thread sent on the state's arrival (see ZenohRobot);
- late cycles: driver cycles that started more than half a period after their slot;
- lost commands: sent by the client − received by the driver (accepted, refused or
  stale), and the driver's count of sequence gaps;
- cycles without a fresh command (the driver held the previous one);
- the host's load average before and after each run (the figures depend on it: the
  machine may be shared with CPU-bound jobs);
- first, the machine's own floor: late cycles of a bare sleep-until-deadline loop
  with the same scheduling and CPU latency limit and nothing else running.

By default the drivers hold a 0 µs CPU wake-up latency limit (``--cpu-latency 0``,
see ``drivers/cpu_latency.py``), as a real-time controller host is set up: on this
VM an idle CPU's halt costs more than the whole round trip's work. ``--cpu-latency -1``
measures the host as it is.

ROS 2 (``--transport ros2``): a Zenoh router in its own process (``kinlearn driver router``,
the stand-in for rmw_zenohd), the simulated ros2_control arm (``kinlearn driver ros2``) and
the ``ros2`` backend, once per ``--ros2-mode`` (``client``: kinlearn's default, every sample
through the router; ``peer``: rmw_zenoh's topology, direct links). The round trip is the
arm's JointState ``put`` to its receipt of the command that answers it, joined by sequence
numbers (the arm's ``--trace`` of publish/receipt times, the backend's log of which
JointState each command answered): a Float64MultiArray carries no reference to the state.

CAN runs twice by default: at ``--period`` (1 kHz, the stream the issue asks for; a
pty has no bit timing, so it carries what a classic bus could not) and at the
iiwa14 config's 5 ms period, the rate chosen for the bus load (drivers/README.md).

Usage::

    python tools/bench_drivers.py                 # 60 s per transport at 1 kHz
    python tools/bench_drivers.py --seconds 10 --transport zenoh
    python tools/bench_drivers.py --transport zenoh ros2 --rt-priority 20  # issue #20
    python tools/bench_drivers.py --cpu-latency -1  # CPUs free to halt when idle
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
KINLEARN = [sys.executable, "-m", "kinlearn.cli.main"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot_configs(tmp: Path, period: float, port: int, tracker: int, pty: str | None):
    """The simulated iiwa14 at ``period`` and the matching zenoh / can client configs."""
    folder = REPO / "robots" / "iiwa14"
    sim = yaml.safe_load((folder / "robot.yaml").read_text())
    sim["control_period"] = period
    sim["backend_options"]["model"] = str(folder / sim["backend_options"]["model"])
    sim["collision_model"] = str(folder / sim["collision_model"])
    (tmp / "sim.yaml").write_text(yaml.safe_dump(sim))
    zen = yaml.safe_load((folder / "zenoh.yaml").read_text())
    zen.update(control_period=period, collision_model=sim["collision_model"])
    zen["backend_options"]["endpoint"] = f"tcp/127.0.0.1:{port}"
    (tmp / "zenoh.yaml").write_text(yaml.safe_dump(zen))
    can_cfg = yaml.safe_load((folder / "can.yaml").read_text())
    can_cfg.update(control_period=period, collision_model=sim["collision_model"])
    can_cfg["backend_options"].update(interface="serial", channel=pty or "unused")
    can_cfg["pose_sensor"]["options"]["endpoint"] = f"tcp/127.0.0.1:{tracker}"
    (tmp / "can.yaml").write_text(yaml.safe_dump(can_cfg))
    return tmp / "sim.yaml", tmp / "zenoh.yaml", tmp / "can.yaml"


def ros2_config(tmp: Path, period: float, port: int, mode: str, low_latency: bool) -> Path:
    folder = REPO / "robots" / "iiwa14"
    cfg = yaml.safe_load((folder / "ros2.yaml").read_text())
    cfg.update(control_period=period, collision_model=str(folder / cfg["collision_model"]))
    cfg["backend_options"].update(
        endpoint=f"tcp/127.0.0.1:{port}", mode=mode, low_latency=low_latency
    )
    path = tmp / f"ros2-{mode}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def start_driver(args: list[str], ready: str) -> subprocess.Popen:
    # Raw reads on the pipe: select() on a buffered text stream misses a line that
    # arrived in the same chunk as the one before it.
    proc = subprocess.Popen(
        [*KINLEARN, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    fd = proc.stdout.fileno()
    seen = b""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if select.select([fd], [], [], 0.2)[0]:
            chunk = os.read(fd, 65536)
            for line in chunk.decode(errors="replace").splitlines():
                print("  " + line.rstrip())
            seen += chunk
            if ready.encode() in seen:
                return proc
            if not chunk:
                break
        if proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit("driver did not start")


def stop_driver(proc: subprocess.Popen, stats_file: Path) -> dict:
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=20)
    return json.loads(stats_file.read_text())


def stream(
    config: Path, seconds: float, *, joints_per_command: int, rt_priority: int, log=False
) -> dict:
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.hal.registry import load_robot_config, open_robot

    policy = os.sched_getscheduler(0), os.sched_getparam(0)
    switch = sys.getswitchinterval()
    # Built before SCHED_FIFO: imports and a backend's set-up (rosbags' definitions for
    # ros2) are CPU-bound for long enough to trip the RLIMIT_RTTIME guard; configure()
    # starts the transport's threads, after the policy is set.
    handle = open_robot(load_robot_config(config))
    if rt_priority > 0:  # this client's threads (and the transport's, started below)
        set_realtime_priority(rt_priority)  # with the driver's RLIMIT_RTTIME guard
    robot = handle.robot
    robot.configure()
    if log:
        robot.answer_log = []  # ros2: which JointState each command answered
    q0 = np.array(robot.activate().theta)
    d = robot.description
    amplitude = np.full(d.dof, 0.05)  # rad at 0.5 Hz: 0.16 rad/s, well inside the limits
    sent = 0
    waits = []
    start = time.monotonic()
    try:
        while time.monotonic() - start < seconds:
            # a function of the command count, so one command steps one period's worth
            q = q0 + amplitude * np.sin(2 * np.pi * 0.5 * sent * d.control_period)
            t = time.perf_counter()
            robot.write(q)
            waits.append(time.perf_counter() - t)
            sent += 1
        robot.deactivate()
    finally:
        handle.close()
        os.sched_setscheduler(0, *policy)
        sys.setswitchinterval(switch)
    # writes + keep-alive holds (none expected while streaming)
    total = getattr(robot, "commands_sent", None) or getattr(robot, "_cmd_seq", sent)
    return {
        "sent": total * joints_per_command,
        "writes": sent,
        "on_receive": getattr(robot, "commands_on_receive", None),
        "elapsed": time.monotonic() - start,
        "answers": getattr(robot, "answer_log", None),
    }


def machine_floor(seconds: float, period: float, *, rt_priority: int, cpu_latency: int) -> str:
    """Late cycles of a bare sleep-until-deadline loop (cyclictest-like), nothing else running.

    The same clock, timer slack, scheduling and CPU latency limit as the driver's cycle
    thread, without a robot, a transport or a client: what this machine allows.
    """
    import threading

    from kinlearn.drivers.cpu_latency import CpuLatencyRequest
    from kinlearn.drivers.joint_server import precise_timers

    policy = os.sched_getscheduler(0), os.sched_getparam(0)
    request = CpuLatencyRequest(cpu_latency) if cpu_latency >= 0 else None
    try:
        if rt_priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        precise_timers()
        wake = threading.Event()
        late = cycles = 0
        worst = 0.0
        start = deadline = time.perf_counter()
        while time.perf_counter() - start < seconds:
            lateness = time.perf_counter() - deadline
            late += lateness > period / 2
            worst = max(worst, lateness)
            cycles += 1
            deadline += period
            rest = deadline - time.perf_counter()
            if rest > 0:
                wake.wait(rest)
    finally:
        os.sched_setscheduler(0, *policy)
        if request is not None:
            request.close()
    return (
        f"machine floor: a bare {period * 1e3:g} ms sleep-until-deadline loop, {seconds:g} s, "
        f"same scheduling and CPU latency limit: {late} of {cycles} cycles late "
        f"({100 * late / max(cycles, 1):.3f}%), max lateness {worst * 1e3:.2f} ms"
    )


def load_average() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} CPUs"


def report(
    name: str, period: float, client: dict, stats: dict, joints: int, load_before: str
) -> None:
    received = stats["accepted"] + stats["rejected"] + stats["stale"]
    lost = client["sent"] - received
    cycles = stats["cycles"]
    fresh = stats["accepted"] / joints
    print(
        f"\n== {name}: {client['writes']} commands in {client['elapsed']:.1f} s "
        f"at a {period * 1e3:g} ms period =="
    )
    print(f"host: before {load_before}; after {load_average()}")
    if stats.get("rtt_count"):
        print(
            f"state->command round trip: median {stats['rtt_median'] * 1e6:.0f} us, "
            f"p99 {stats['rtt_p99'] * 1e6:.0f} us, max {stats['rtt_max'] * 1e6:.0f} us "
            f"({stats['rtt_count']} samples)"
        )
    if client.get("on_receive") is not None:
        print(f"commands sent by the client's receive thread: {client['on_receive']}")
    print(
        f"late cycles: {stats['late_cycles']} of {cycles} "
        f"({100 * stats['late_cycles'] / max(cycles, 1):.3f}%), max lateness "
        f"{stats['max_lateness'] * 1e3:.2f} ms"
    )
    print(
        f"lost commands: {lost // joints} (sent {client['sent'] // joints}, received "
        f"{received // joints}; sequence gaps {stats['command_gaps']}, refused "
        f"{stats['rejected']}, stale {stats['stale']})"
    )
    print(
        f"driver cycles: {cycles}, commands accepted: {fresh:.0f}, malformed "
        f"{stats['malformed']}, transmit errors {stats.get('tx_errors', 0)}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="stream length per transport")
    ap.add_argument("--period", type=float, default=0.001, help="driver control period, s")
    ap.add_argument(
        "--can-period",
        type=float,
        nargs="+",
        default=None,
        help="CAN period(s), s (default: --period, then the iiwa14 config's 0.005 = the "
        "rate chosen for the bus load, see drivers/README.md)",
    )
    ap.add_argument(
        "--transport",
        nargs="+",
        choices=["zenoh", "can", "ros2", "both", "all"],
        default=["all"],
        help="both = zenoh can; all = zenoh can ros2",
    )
    ap.add_argument(
        "--ros2-mode",
        nargs="+",
        choices=["client", "peer"],
        default=["client", "peer"],
        help="how the ros2 backend joins the router (client: all via the router)",
    )
    ap.add_argument(
        "--ros2-no-low-latency",
        dest="ros2_low_latency",
        action="store_false",
        help="zenoh's queued transport (rmw_zenoh's default) on router, arm and backend",
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority for the driver and this client (0 = normal scheduling)",
    )
    ap.add_argument(
        "--cpu-latency",
        type=int,
        default=0,
        metavar="US",
        help="the drivers hold this CPU wake-up latency limit (µs, /dev/cpu_dma_latency, "
        "system-wide, so it covers this client too); -1 = leave the host's idle policy",
    )
    ap.add_argument(
        "--floor-seconds",
        type=float,
        default=20.0,
        help="first run a bare loop this long to show the machine's own late cycles (0: skip)",
    )
    args = ap.parse_args()
    chosen = set(args.transport)
    if "both" in chosen:
        chosen |= {"zenoh", "can"}
    if "all" in chosen:
        chosen |= {"zenoh", "can", "ros2"}
    rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority > 0 else []
    if args.cpu_latency >= 0:
        rt += ["--cpu-latency", str(args.cpu_latency)]
    scheduling = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority > 0 else "normal scheduling"
    print(
        f"host: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, {scheduling}, "
        + (
            f"CPU wake-up latency limit {args.cpu_latency} us held by the drivers"
            if args.cpu_latency >= 0
            else "CPU idle policy untouched"
        )
    )
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.floor_seconds > 0:
        print(
            machine_floor(
                args.floor_seconds,
                args.period,
                rt_priority=args.rt_priority,
                cpu_latency=args.cpu_latency,
            )
        )
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if "zenoh" in chosen:
            port = free_port()
            sim, zen, _ = robot_configs(tmp, args.period, port, 0, None)
            stats_file = tmp / "zenoh-stats.json"
            load_before = load_average()
            proc = start_driver(
                [
                    "driver",
                    "zenoh",
                    "--robot",
                    str(sim),
                    "--listen",
                    f"tcp/127.0.0.1:{port}",
                    "--stats",
                    str(stats_file),
                    *rt,
                ],
                "serving",
            )
            try:
                client = stream(
                    zen, args.seconds, joints_per_command=1, rt_priority=args.rt_priority
                )
            finally:
                stats = stop_driver(proc, stats_file)
            report("Zenoh (tcp/127.0.0.1)", args.period, client, stats, 1, load_before)
        if "ros2" in chosen:
            for mode in args.ros2_mode:
                ros2_run(args, tmp, rt, mode)
        if "can" in chosen:
            default = [args.period] + ([0.005] if args.period != 0.005 else [])
            for can_period in args.can_period or default:
                socat = subprocess.Popen(
                    ["socat", "-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"],
                    stderr=subprocess.PIPE,
                    text=True,
                )
                names: list[str] = []
                while len(names) < 2:
                    names += re.findall(r"PTY is (\S+)", socat.stderr.readline())
                try:
                    can_run(args, tmp, names, rt, can_period)
                finally:
                    if socat.poll() is None:
                        socat.terminate()
                        socat.wait(timeout=5)
    return 0


def ros2_round_trips(trace: Path, answers: list[tuple[int, int]]) -> dict:
    """Round trips (s) from the arm's trace and the backend's answer log (see the docstring)."""
    with np.load(trace) as t:
        state_t = dict(zip(t["state_seq"].astype(int).tolist(), t["state_t"].tolist(), strict=True))
        cmd_t = dict(zip(t["cmd_seq"].astype(int).tolist(), t["cmd_t"].tolist(), strict=True))
    rtt = np.array(
        [
            cmd_t[c] - state_t[s]
            for c, s in answers
            if s > 0 and c in cmd_t and s in state_t  # s = 0: a keep-alive hold
        ]
    )
    out = {"rtt_count": int(rtt.size)}
    if rtt.size:
        out.update(
            rtt_median=float(np.median(rtt)),
            rtt_p99=float(np.percentile(rtt, 99)),
            rtt_max=float(rtt.max()),
        )
    return out


def ros2_run(args, tmp: Path, rt: list[str], mode: str) -> None:
    port = free_port()
    sim, _, _ = robot_configs(tmp, args.period, 0, 0, None)
    client_cfg = ros2_config(tmp, args.period, port, mode, args.ros2_low_latency)
    ll = [] if args.ros2_low_latency else ["--no-low-latency"]
    prio = ["--rt-priority", str(args.rt_priority)] if args.rt_priority > 0 else []
    router = start_driver(
        ["driver", "router", "--listen", f"tcp/127.0.0.1:{port}", *ll, *prio],
        "router listening",
    )
    stats_file, trace = tmp / f"ros2-{mode}-stats.json", tmp / f"ros2-{mode}-trace.npz"
    try:
        load_before = load_average()
        proc = start_driver(
            ["driver", "ros2", "--robot", str(sim), "--router", f"tcp/127.0.0.1:{port}"]
            + ["--stats", str(stats_file), "--trace", str(trace), *ll, *rt],
            "kinlearn driver ros2:",
        )
        try:
            client = stream(
                client_cfg,
                args.seconds,
                joints_per_command=1,
                rt_priority=args.rt_priority,
                log=True,
            )
        finally:
            stats = stop_driver(proc, stats_file)
        stats.update(ros2_round_trips(trace, client["answers"]))
        stats.setdefault("rejected", 0)
        stats["stale"] += stats.get("malformed", 0)  # every command received counts once
        report(
            f"ROS 2 over rmw_zenoh, kinlearn as {mode}", args.period, client, stats, 1, load_before
        )
    finally:
        router.send_signal(signal.SIGTERM)
        router.communicate(timeout=20)


def can_run(args, tmp: Path, names: list[str], rt: list[str], can_period: float) -> None:
    from kinlearn.drivers.can_protocol import bus_load

    tracker = free_port()
    sim, _, can_cfg = robot_configs(tmp, can_period, 0, tracker, names[1])
    stats_file = tmp / "can-stats.json"
    print("\n" + bus_load(7, 1 / can_period).summary())
    print(bus_load(7, 1 / can_period, fd=True).summary())
    print(bus_load(7, 200.0).summary() + "  <- the iiwa14 config's 5 ms period")
    load_before = load_average()
    proc = start_driver(
        [
            "driver",
            "can",
            "--robot",
            str(sim),
            "--interface",
            "serial",
            "--channel",
            names[0],
            "--tracker",
            f"tcp/127.0.0.1:{tracker}",
            "--stats",
            str(stats_file),
            *rt,
        ],
        "bus load:",
    )
    try:
        client = stream(can_cfg, args.seconds, joints_per_command=7, rt_priority=args.rt_priority)
    finally:
        stats = stop_driver(proc, stats_file)
    report("CAN (serial framing over a socat pty pair)", can_period, client, stats, 7, load_before)


if __name__ == "__main__":
    sys.exit(main())
