"""``kinlearn driver zenoh|can|ros2|router``: serve a simulated robot as a real controller would.

Examples::

    kinlearn driver zenoh --robot iiwa14 --listen tcp/127.0.0.1:7447
    kinlearn driver can --robot iiwa14 --interface serial --channel /dev/pts/3 \\
        --tracker tcp/127.0.0.1:7448
    kinlearn driver router --listen tcp/127.0.0.1:7447     # a stand-in for rmw_zenohd
    kinlearn driver ros2 --robot iiwa14 --router tcp/127.0.0.1:7447

The robot named by ``--robot`` must be an in-process backend (a simulator); the
client then uses ``iiwa14-zenoh``, ``iiwa14-can`` or ``iiwa14-ros2``, which describe the
same robot (``router`` serves no robot: it is the Zenoh router of a ROS 2 graph).
The driver runs until interrupted or for ``--duration`` s, then stops the cycle (the
robot holds), closes, and prints its counters (``--stats FILE`` also writes them as
JSON; the file is opened before serving). Exit codes: 0 after ``--duration``, 130 after
Ctrl-C, 143 after SIGTERM, 2 for bad input (checked before anything opens), 1 when the
link cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path

from kinlearn.errors import ConfigError, RuntimeFailure

WATCHDOG_RANGE = (0.02, 5.0)  # s; and at least WATCHDOG_MIN_PERIODS control periods
WATCHDOG_MIN_PERIODS = 4
MAX_BITRATE = 1_000_000  # ISO 11898: classic CAN and CAN FD's arbitration phase
MAX_DATA_BITRATE = 10_000_000  # CAN FD data phase with SIC transceivers (CiA 601-4: 8 Mbit/s)
MAX_NODE = 127  # CANopen-style node ids 1..127


def _seconds(low: float, high: float):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(
                f"{text}: must be a finite number of seconds from {low:g} to {high:g}"
            )
        return value

    return parse


def _integer(low: int, high: int, what: str = ""):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text}: not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text}: must be {low}..{high}{what}")
        return value

    return parse


def _listener_security(p) -> None:
    """A listener's TLS and authentication flags (the Zenoh driver's and the router's; read
    by :func:`_link`)."""
    p.add_argument("--tls-certificate", type=Path, help="PEM certificate (tls/ endpoints)")
    p.add_argument("--tls-private-key", type=Path, help="PEM private key (tls/ endpoints)")
    p.add_argument(
        "--mtls", action="store_true", help="require client certificates signed by --tls-root-ca"
    )
    p.add_argument("--tls-root-ca", type=Path, help="PEM CA of the client certificates (--mtls)")
    p.add_argument(
        "--auth-dictionary", type=Path, help="user/password authentication: user:password lines"
    )


def register(sub) -> None:
    parser = sub.add_parser(
        "driver", help="run a Zenoh, CAN or ROS 2 driver stub for a simulated robot"
    )
    kinds = parser.add_subparsers(dest="transport", metavar="TRANSPORT", required=True)

    def common(p, *, robot: bool = True) -> None:
        if robot:
            p.add_argument("--robot", required=True, help="simulated robot name or config file")
            lo, hi = WATCHDOG_RANGE
            p.add_argument(
                "--watchdog",
                type=_seconds(lo, hi),
                default=0.2,
                help=f"s without commands from the owner -> halt and release ({lo:g}-{hi:g} s, "
                f"at least {WATCHDOG_MIN_PERIODS} control periods; default 0.2)",
            )
            p.add_argument(
                "--stats", type=Path, default=None, help="write the counters here (JSON) at the end"
            )
        p.add_argument(
            "--duration", type=_seconds(0.001, 1e7), default=None, help="stop after this many s"
        )
        p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
        p.add_argument(
            "--no-low-latency",
            dest="low_latency",
            action="store_false",
            help="zenoh's queued transport with QoS (a link falls back to it when one end "
            "does not use the low-latency one)",
        )
        p.add_argument(
            "--rt-priority",
            type=_integer(0, 99),
            default=0,
            help="run under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE; 0 = off)",
        )
        if not robot:
            return
        p.add_argument(
            "--cpu-latency",
            type=_integer(0, 1_000_000),
            default=None,
            metavar="US",
            help="hold the CPUs' wake-up latency at most US µs while serving "
            "(/dev/cpu_dma_latency, system-wide; 0 = idle CPUs poll; default: untouched)",
        )

    z = kinds.add_parser("zenoh", help="serve over Zenoh (state/command/control/description)")
    common(z)
    z.add_argument("--listen", default="tcp/127.0.0.1:7447", help="Zenoh listen endpoint")
    z.add_argument("--prefix", default="kinlearn", help="key expression prefix")
    _listener_security(z)
    z.add_argument(
        "--operator",
        action="append",
        default=[],
        metavar="NAME",
        help="may command (repeatable): a user name, or a client certificate's common name "
        "with --mtls (user:NAME / cn:NAME when both are on); default: every authenticated "
        "client",
    )
    z.add_argument(
        "--observer",
        action="append",
        default=None,
        metavar="NAME",
        help="may only read state, pose, description, stats (repeatable); default: every "
        "authenticated client may read",
    )
    z.set_defaults(func=run_zenoh)

    r = kinds.add_parser("ros2", help="a simulated ros2_control arm + mocap on a ROS 2 graph")
    common(r)
    r.add_argument(
        "--router", default="tcp/127.0.0.1:7447", help="the Zenoh router (rmw_zenohd) endpoint"
    )
    r.add_argument(
        "--mode",
        choices=["peer", "client"],
        default="peer",
        help="peer: as rmw_zenoh's nodes (direct links, router for discovery); client: via it",
    )
    r.add_argument("--domain-id", type=_integer(0, 232), default=0, help="ROS_DOMAIN_ID (0-232)")
    r.add_argument("--controller", default="forward_position_controller", help="its name")
    r.add_argument(
        "--joint-names", default=None, help="ROS joint names, comma-separated (default: controls)"
    )
    r.add_argument(
        "--controller-joints",
        default=None,
        help="the controller's joint order, comma-separated (default: --joint-names)",
    )
    r.add_argument(
        "--joint-state-order",
        default=None,
        help="order of the names in /joint_states, comma-separated (default: --joint-names)",
    )
    r.add_argument(
        "--tracker-topic",
        default=None,
        help="PoseStamped topic of the simulated tracker (default /vrpn_mocap/<robot>/pose; "
        "'none' for no tracker)",
    )
    r.add_argument(
        "--frame-id",
        default="base",
        help="frame of the tracker's poses when the simulated tracker names none "
        "(default base: the robot's base frame)",
    )
    r.add_argument(
        "--trace",
        type=Path,
        default=None,
        help="write JointState publish / command receipt times here (.npz, for benchmarks)",
    )
    r.add_argument("--tls-root-ca", type=Path, help="PEM root CA of the router's certificate")
    r.add_argument("--auth-user", help="user/password authentication to the router: user")
    r.add_argument("--auth-password", help="user/password authentication: password")
    r.set_defaults(func=run_ros2)

    rt = kinds.add_parser("router", help="a Zenoh router for a ROS 2 graph (rmw_zenohd stand-in)")
    common(rt, robot=False)
    rt.add_argument("--listen", default="tcp/127.0.0.1:7447", help="router listen endpoint")
    rt.add_argument(
        "--acl",
        type=Path,
        default=None,
        help="JSON5 file: zenoh's access_control section (see drivers/README.md)",
    )
    _listener_security(rt)
    rt.set_defaults(func=run_router)

    c = kinds.add_parser("can", help="emulate per-joint motor controllers on a CAN bus")
    common(c)
    c.add_argument("--interface", default="socketcan", help="python-can interface (serial, …)")
    c.add_argument("--channel", required=True, help="e.g. can0, or /dev/pts/N for serial")
    c.add_argument(
        "--bitrate",
        type=_integer(1, MAX_BITRATE, " bit/s"),
        default=1_000_000,
        help=f"nominal bit rate, bit/s (1..{MAX_BITRATE:,})",
    )
    c.add_argument("--fd", action="store_true", help="CAN FD (socketcan hardware)")
    c.add_argument(
        "--data-bitrate",
        type=_integer(1, MAX_DATA_BITRATE, " bit/s"),
        default=5_000_000,
        help=f"CAN FD data bit rate, bit/s (1..{MAX_DATA_BITRATE:,})",
    )
    c.add_argument(
        "--node-base",
        type=int,
        default=1,
        help=f"node id of the first joint; the joints take consecutive ids within 1..{MAX_NODE}",
    )
    c.add_argument(
        "--tracker", default="tcp/127.0.0.1:7448", help="Zenoh endpoint of the tip tracker"
    )
    c.set_defaults(func=run_can)


def _sim_config(name: str):
    """The simulated robot's config (checked: not a remote backend); nothing opened yet."""
    from kinlearn.hal.registry import is_simulated, load_robot_config

    config = load_robot_config(name)
    if not is_simulated(config):
        raise ConfigError(
            f"the driver serves a simulated robot; {name!r} uses the {config.backend!r} "
            "backend (give the simulated robot, e.g. iiwa14)",
            file=config.source,
            field="backend",
        )
    return config


def _check_watchdog(watchdog: float, config) -> None:
    least = WATCHDOG_MIN_PERIODS * config.control_period
    if watchdog < least - 1e-12:
        raise ConfigError(
            f"{watchdog:g} s is shorter than {WATCHDOG_MIN_PERIODS} control periods of "
            f"{config.name} ({least:g} s)",
            field="--watchdog",
        )


def _open_stats(path: Path | None):
    """Open ``--stats`` for writing now, so a bad path fails before serving, not after."""
    if path is None:
        return None
    try:
        return open(path, "w")  # kept open until the end of the run
    except OSError as err:
        raise ConfigError(f"cannot write: {err.strerror}", file=path, field="--stats") from None


def _hold_cpu_latency(args):
    """The PM QoS request of ``--cpu-latency`` (None if not asked); dropped on exit."""
    if args.cpu_latency is None:
        return None
    from kinlearn.drivers.cpu_latency import CpuLatencyRequest

    return CpuLatencyRequest(args.cpu_latency)


_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _serve(server, serve, close, args, banner: str, *, latency=None, stats_file=None) -> int:
    """Serve until ``--duration``, Ctrl-C or SIGTERM; then stop, report and exit.

    A signal stops the cycle at its next deadline (the robot holds where it is), the
    driver closes, the counters are printed (and written to ``--stats``), and the exit
    code is 130 for Ctrl-C, 143 for SIGTERM (128 + the signal), 0 after ``--duration``.
    A second signal during that stop interrupts it.
    """
    got: list[int] = []

    def on_signal(signum, frame):
        got.append(signum)
        server.stop()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    previous = {s: signal.signal(s, on_signal) for s in _SIGNALS}
    try:
        print(banner, flush=True)
        try:
            serve(duration=args.duration)
        finally:
            stats = server.stats.as_dict()
            try:
                close()
            finally:
                if latency is not None:
                    latency.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("driver stats: " + json.dumps(stats), flush=True)
    if stats_file is not None:
        try:
            with stats_file:
                stats_file.write(json.dumps(stats, indent=2))
        except OSError as err:
            raise RuntimeFailure(f"{stats_file.name}: --stats: cannot write: {err}") from None
    if got:
        return 128 + got[0]
    return 0


def _latency_note(latency) -> str:
    return "" if latency is None else f"; CPU latency limit {latency.microseconds} us"


def _link(args):
    from kinlearn.drivers.zenoh_config import AuthOptions, LinkOptions, TlsOptions, check_endpoint

    check_endpoint(args.listen, allow_remote=args.allow_remote, field="--listen")
    tls = None
    if args.tls_root_ca and not args.mtls:
        raise ConfigError(
            "the listener's root CA is for client certificates: add --mtls", field="--tls-root-ca"
        )
    if args.tls_certificate or args.tls_private_key or args.mtls:
        tls = TlsOptions(
            certificate=args.tls_certificate,
            private_key=args.tls_private_key,
            root_ca_certificate=args.tls_root_ca,
            mtls=args.mtls,
        )
    auth = AuthOptions(dictionary_file=args.auth_dictionary) if args.auth_dictionary else None
    return LinkOptions(
        endpoint=args.listen,
        allow_remote=args.allow_remote,
        tls=tls,
        auth=auth,
        low_latency=args.low_latency,
    )


def run_zenoh(args) -> int:
    from kinlearn.drivers.zenoh_config import AccessOptions, keys, session_config

    link = _link(args)
    access = None
    if args.operator or args.observer is not None:
        access = AccessOptions(
            operators=tuple(args.operator),
            observers=None if args.observer is None else tuple(args.observer),
        )
    config = _sim_config(args.robot)
    _check_watchdog(args.watchdog, config)
    # Every setting checked before anything opens (TLS files, names in the ACL, ...).
    session_config(link, listen=True, access=access, robot_keys=keys(config.name, args.prefix))
    stats_file = _open_stats(args.stats)

    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.drivers.zenoh_driver import ZenohDriver
    from kinlearn.hal.registry import open_robot

    set_realtime_priority(args.rt_priority)
    latency = _hold_cpu_latency(args)
    handle = open_robot(config)
    server = JointServer(handle.robot, handle.sensor, watchdog=args.watchdog)
    driver = ZenohDriver(server, link, prefix=args.prefix, access=access)
    d = server.description
    who = ""
    if driver.access_control:
        ops = ", ".join(args.operator) or "every authenticated client"
        who = f"; access control on, operators: {ops}"
    banner = (
        f"kinlearn driver zenoh: serving {d.name} on {args.listen} under {args.prefix}/{d.name} "
        f"(period {d.control_period * 1e3:g} ms, watchdog {args.watchdog:g} s"
        f"{_latency_note(latency)}{who})"
    )
    return _serve(
        server, driver.serve, driver.close, args, banner, latency=latency, stats_file=stats_file
    )


def _names(text: str | None, flag: str) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ConfigError("expected comma-separated joint names", field=flag)
    return names


def _joint_orders(args, config) -> tuple[list[str], list[str], list[str]]:
    """``(joint_names, controller_joints, joint_state_order)`` from the flags, checked."""
    names = _names(args.joint_names, "--joint-names") or list(config.controls)
    if len(names) != len(config.controls) or len(set(names)) != len(names):
        raise ConfigError(
            f"expected {len(config.controls)} distinct names (one per control of {config.name})",
            field="--joint-names",
        )
    orders = []
    for flag, text in (
        ("--controller-joints", args.controller_joints),
        ("--joint-state-order", args.joint_state_order),
    ):
        order = _names(text, flag) or names
        if sorted(order) != sorted(names):
            raise ConfigError("must be a permutation of --joint-names", field=flag)
        orders.append(order)
    return names, orders[0], orders[1]


def _tracker_topic(flag: str | None, robot: str) -> str:
    """``--tracker-topic`` checked, or vrpn_mocap's ``/vrpn_mocap/<body>/pose`` with the robot's
    name as the body (a ROS name: other characters become ``_``); ``none`` for no tracker."""
    import re

    from kinlearn.drivers.ros2_wire import check_topic_name

    if flag == "none":
        return flag
    topic = flag or f"/vrpn_mocap/{re.sub(r'[^A-Za-z0-9_]', '_', robot)}/pose"
    try:
        return check_topic_name(topic)
    except ValueError as err:
        raise ConfigError(str(err), field="--tracker-topic") from None


def _flag_error(err: ConfigError, endpoint_flag: str) -> ConfigError:
    """A link option's error named by its flag (``endpoint`` is ``endpoint_flag``)."""
    flag = endpoint_flag if err.field in (None, "endpoint") else err.field
    return ConfigError(err.message, file=err.file, field=flag)


def _ros2_link(endpoint_flag: str, **fields):
    """``Ros2Link`` from flags; a bad value is a ``ConfigError`` naming its flag."""
    from pydantic import ValidationError

    from kinlearn.drivers.ros2_node import Ros2Link
    from kinlearn.hal.config import format_validation_error

    try:
        return Ros2Link(**fields)
    except ValidationError as err:
        field, message = format_validation_error(err)
        flag = endpoint_flag if field in ("", "endpoint") else "--" + field.replace("_", "-")
        raise ConfigError(message, field=flag) from None


def run_ros2(args) -> int:
    from kinlearn.drivers.ros2_node import ros2_session_config
    from kinlearn.drivers.zenoh_config import AuthOptions, TlsOptions, check_endpoint

    check_endpoint(args.router, allow_remote=args.allow_remote, field="--router")
    tls = TlsOptions(root_ca_certificate=args.tls_root_ca) if args.tls_root_ca else None
    auth = None
    if args.auth_user or args.auth_password:
        if not (args.auth_user and args.auth_password):
            raise ConfigError("--auth-user and --auth-password go together", field="auth")
        auth = AuthOptions(user=args.auth_user, password=args.auth_password)
    link = _ros2_link(
        "--router",
        endpoint=args.router,
        allow_remote=args.allow_remote,
        tls=tls,
        auth=auth,
        low_latency=args.low_latency,
        mode=args.mode,
        domain_id=args.domain_id,
    )
    if link.mode == "peer" and args.router.startswith("tls/"):
        raise ConfigError(
            "a peer over TLS listens too and needs a certificate of its own: use --mode client",
            field="--mode",
        )
    config = _sim_config(args.robot)
    _check_watchdog(args.watchdog, config)
    names, controller_joints, state_order = _joint_orders(args, config)
    topic = _tracker_topic(args.tracker_topic, config.name)
    try:
        ros2_session_config(link)  # TLS files etc. checked before anything opens
    except ConfigError as err:
        raise _flag_error(err, "--router") from None
    stats_file = _open_stats(args.stats)

    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.drivers.ros2_driver import Ros2ArmDriver
    from kinlearn.drivers.ros2_messages import prepare
    from kinlearn.hal.registry import open_robot

    prepare()  # rosbags' definitions loaded before SCHED_FIFO (its CPU guard)
    set_realtime_priority(args.rt_priority)
    latency = _hold_cpu_latency(args)
    handle = open_robot(config)
    server = JointServer(handle.robot, handle.sensor, watchdog=args.watchdog)
    d = server.description
    try:
        driver = Ros2ArmDriver(
            server,
            link,
            controller=args.controller,
            joint_names=names,
            controller_joints=controller_joints,
            joint_state_order=state_order,
            tracker_topic=None if topic == "none" else topic,
            frame_id=args.frame_id,
            trace=args.trace,
        )
    except ConfigError as err:  # the link's own checks name the option: say the flag
        server.close()
        raise _flag_error(err, "--router") from None
    except BaseException:
        server.close()
        raise
    banner = (
        f"kinlearn driver ros2: {d.name} as a ros2_control arm on the router at {args.router} "
        f"(domain {args.domain_id}, {args.mode}; /joint_states, {driver.commands_topic}, "
        f"tracker {topic}; period {d.control_period * 1e3:g} ms, watchdog {args.watchdog:g} s"
        f"{_latency_note(latency)})"
    )
    return _serve(
        server, driver.serve, driver.close, args, banner, latency=latency, stats_file=stats_file
    )


def run_router(args) -> int:
    from kinlearn.drivers.ros2_node import open_ros2_session, ros2_session_config

    base = _link(args)  # --listen, TLS, --mtls, --auth-dictionary as the Zenoh driver's
    link = _ros2_link("--listen", **dict(base))
    acl = None
    if args.acl is not None:
        try:
            acl = args.acl.read_text()
        except (OSError, UnicodeDecodeError) as err:
            why = getattr(err, "strerror", None) or err
            raise ConfigError(f"cannot read: {why}", file=args.acl, field="--acl") from None
    try:
        ros2_session_config(link, router=True, access_control=acl)  # checked before opening
    except ConfigError as err:
        raise _flag_error(err, "--listen") from None

    from kinlearn.drivers.realtime import set_realtime_priority

    set_realtime_priority(args.rt_priority)  # before the session starts its threads
    session = open_ros2_session(link, router=True, access_control=acl)
    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum, frame):
        got.append(signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in _SIGNALS}
    print(f"kinlearn driver router: Zenoh router listening on {args.listen}", flush=True)
    try:
        stop.wait(args.duration)
    finally:
        session.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 128 + got[0] if got else 0


def run_can(args) -> int:
    from kinlearn.drivers.zenoh_config import LinkOptions, check_endpoint

    config = _sim_config(args.robot)
    _check_watchdog(args.watchdog, config)
    dof = len(config.controls)
    last = args.node_base + dof - 1
    if args.node_base < 1 or last > MAX_NODE:
        raise ConfigError(
            f"{args.node_base}: the {dof} joints take node ids {args.node_base}..{last}, and "
            f"CAN node ids are 1..{MAX_NODE}: use 1..{MAX_NODE - dof + 1}",
            field="--node-base",
        )
    tracker = None
    if args.tracker:
        check_endpoint(args.tracker, allow_remote=args.allow_remote, field="--tracker")
        tracker = LinkOptions(
            endpoint=args.tracker, allow_remote=args.allow_remote, low_latency=args.low_latency
        )
    stats_file = _open_stats(args.stats)

    from kinlearn.drivers.can_driver import CanDriver
    from kinlearn.drivers.can_protocol import bus_load
    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.realtime import set_realtime_priority
    from kinlearn.hal.registry import open_robot

    set_realtime_priority(args.rt_priority)
    latency = _hold_cpu_latency(args)
    handle = open_robot(config)
    server = JointServer(handle.robot, handle.sensor, watchdog=args.watchdog)
    d = server.description
    node_ids = list(range(args.node_base, args.node_base + d.dof))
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
    return _serve(
        server, driver.serve, driver.close, args, banner, latency=latency, stats_file=stats_file
    )


if __name__ == "__main__":  # pragma: no cover
    from kinlearn.cli.main import main

    sys.exit(main(["driver", *sys.argv[1:]]))
