"""``kinlearn driver zenoh|can``: serve a simulated robot the way a real controller would.

Examples::

    kinlearn driver zenoh --robot iiwa14 --listen tcp/127.0.0.1:7447
    kinlearn driver can --robot iiwa14 --interface serial --channel /dev/pts/3 \\
        --tracker tcp/127.0.0.1:7448

The robot named by ``--robot`` must be an in-process backend (a simulator); the
client then uses ``iiwa14-zenoh`` or ``iiwa14-can``, which describe the same robot.
The driver runs until interrupted (Ctrl-C / SIGTERM) or for ``--duration`` s, and
prints its counters at the end (``--stats FILE`` also writes them as JSON).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path

from kinlearn.errors import ConfigError


def register(sub) -> None:
    parser = sub.add_parser("driver", help="run a Zenoh or CAN driver stub for a simulated robot")
    kinds = parser.add_subparsers(dest="transport", metavar="TRANSPORT", required=True)

    def common(p) -> None:
        p.add_argument("--robot", required=True, help="simulated robot name or config file")
        p.add_argument("--watchdog", type=float, default=0.2, help="s without commands → halt")
        p.add_argument("--duration", type=float, default=None, help="stop after this many s")
        p.add_argument("--stats", type=Path, default=None, help="write the counters here (JSON)")
        p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
        p.add_argument(
            "--no-low-latency",
            dest="low_latency",
            action="store_false",
            help="zenoh's queued transport with QoS (clients need low_latency: false too)",
        )
        p.add_argument(
            "--rt-priority",
            type=int,
            default=0,
            help="run under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE)",
        )
        p.add_argument(
            "--cpu-latency",
            type=int,
            default=None,
            metavar="US",
            help="hold the CPUs' wake-up latency at most US µs while serving "
            "(/dev/cpu_dma_latency, system-wide; 0 = idle CPUs poll; default: untouched)",
        )

    z = kinds.add_parser("zenoh", help="serve over Zenoh (state/command/control/description)")
    common(z)
    z.add_argument("--listen", default="tcp/127.0.0.1:7447", help="Zenoh listen endpoint")
    z.add_argument("--prefix", default="kinlearn", help="key expression prefix")
    z.add_argument("--tls-certificate", type=Path, help="PEM certificate (tls/ endpoints)")
    z.add_argument("--tls-private-key", type=Path, help="PEM private key (tls/ endpoints)")
    z.add_argument("--tls-root-ca", type=Path, help="PEM root CA (optional)")
    z.add_argument("--auth-user", help="user/password authentication: this side's user")
    z.add_argument("--auth-password", help="this side's password")
    z.add_argument("--auth-dictionary", type=Path, help="file of user:password lines accepted")
    z.set_defaults(func=run_zenoh)

    c = kinds.add_parser("can", help="emulate per-joint motor controllers on a CAN bus")
    common(c)
    c.add_argument("--interface", default="socketcan", help="python-can interface (serial, …)")
    c.add_argument("--channel", required=True, help="e.g. can0, or /dev/pts/N for serial")
    c.add_argument("--bitrate", type=int, default=1_000_000, help="nominal bit rate, bit/s")
    c.add_argument("--fd", action="store_true", help="CAN FD (socketcan hardware)")
    c.add_argument("--data-bitrate", type=int, default=5_000_000, help="CAN FD data bit rate")
    c.add_argument("--node-base", type=int, default=1, help="node id of the first joint")
    c.add_argument(
        "--tracker", default="tcp/127.0.0.1:7448", help="Zenoh endpoint of the tip tracker"
    )
    c.set_defaults(func=run_can)


def _open_sim(name: str):
    from kinlearn.hal.registry import is_simulated, load_robot_config, open_robot

    config = load_robot_config(name)
    if not is_simulated(config):
        raise ConfigError(
            f"the driver serves a simulated robot; {name!r} uses the {config.backend!r} "
            "backend (give the simulated robot, e.g. iiwa14)",
            file=config.source,
            field="backend",
        )
    return config, open_robot(config)


def _hold_cpu_latency(args):
    """The PM QoS request of ``--cpu-latency`` (None if not asked); dropped on exit."""
    if args.cpu_latency is None:
        return None
    from kinlearn.drivers.cpu_latency import CpuLatencyRequest

    return CpuLatencyRequest(args.cpu_latency)


def _serve(server, serve, close, args, banner: str, *, latency=None) -> int:
    stop = threading.Event()

    def on_term(signum, frame):  # SIGTERM: stop cleanly and report, like Ctrl-C
        stop.set()
        server.stop()

    signal.signal(signal.SIGTERM, on_term)
    print(banner, flush=True)
    try:
        serve(duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        stats = server.stats.as_dict()
        try:
            close()
        finally:
            if latency is not None:
                latency.close()
    if args.stats is not None:
        args.stats.write_text(json.dumps(stats, indent=2))
    print("driver stats: " + json.dumps(stats), flush=True)
    return 0


def _latency_note(latency) -> str:
    return "" if latency is None else f"; CPU latency limit {latency.microseconds} us"


def run_zenoh(args) -> int:
    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.drivers.zenoh_config import AuthOptions, LinkOptions, TlsOptions
    from kinlearn.drivers.zenoh_driver import ZenohDriver

    tls = None
    if args.tls_certificate or args.tls_private_key:
        tls = TlsOptions(
            certificate=args.tls_certificate,
            private_key=args.tls_private_key,
            root_ca_certificate=args.tls_root_ca,
        )
    auth = None
    if args.auth_user or args.auth_dictionary:
        if not (args.auth_user and args.auth_password and args.auth_dictionary):
            raise ConfigError(
                "--auth-user, --auth-password and --auth-dictionary go together", field="auth"
            )
        auth = AuthOptions(
            user=args.auth_user, password=args.auth_password, dictionary_file=args.auth_dictionary
        )
    try:
        link = LinkOptions(
            endpoint=args.listen,
            allow_remote=args.allow_remote,
            tls=tls,
            auth=auth,
            low_latency=args.low_latency,
        )
    except ValueError as err:
        raise ConfigError(str(err).splitlines()[-1], field="--listen") from None
    set_realtime_priority(args.rt_priority)
    latency = _hold_cpu_latency(args)
    config, handle = _open_sim(args.robot)
    server = JointServer(handle.robot, handle.sensor, watchdog=args.watchdog)
    driver = ZenohDriver(server, link, prefix=args.prefix)
    d = server.description
    banner = (
        f"kinlearn driver zenoh: serving {d.name} on {args.listen} under {args.prefix}/{d.name} "
        f"(period {d.control_period * 1e3:g} ms, watchdog {args.watchdog:g} s"
        f"{_latency_note(latency)})"
    )
    return _serve(server, driver.serve, driver.close, args, banner, latency=latency)


def run_can(args) -> int:
    from kinlearn.drivers.can_driver import CanDriver
    from kinlearn.drivers.can_protocol import bus_load
    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.drivers.zenoh_config import LinkOptions

    set_realtime_priority(args.rt_priority)
    latency = _hold_cpu_latency(args)
    config, handle = _open_sim(args.robot)
    server = JointServer(handle.robot, handle.sensor, watchdog=args.watchdog)
    d = server.description
    node_ids = list(range(args.node_base, args.node_base + d.dof))
    tracker = None
    if args.tracker:
        tracker = LinkOptions(
            endpoint=args.tracker, allow_remote=args.allow_remote, low_latency=args.low_latency
        )
    driver = CanDriver(
        server,
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        fd=args.fd,
        data_bitrate=args.data_bitrate,
        node_ids=node_ids,
        tracker=tracker,
    )
    load = bus_load(
        d.dof,
        1.0 / d.control_period,
        bitrate=args.bitrate,
        fd=args.fd,
        data_bitrate=args.data_bitrate,
    )
    banner = (
        f"kinlearn driver can: {d.name} as nodes {node_ids[0]}..{node_ids[-1]} on "
        f"{args.interface}:{args.channel} (period {d.control_period * 1e3:g} ms, "
        f"watchdog {args.watchdog:g} s; tracker on {args.tracker or 'none'}"
        f"{_latency_note(latency)})\n{load.summary()}"
    )
    return _serve(server, driver.serve, driver.close, args, banner, latency=latency)


if __name__ == "__main__":  # pragma: no cover
    from kinlearn.cli.main import main

    sys.exit(main(["driver", *sys.argv[1:]]))
