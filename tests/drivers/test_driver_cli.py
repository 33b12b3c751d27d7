"""``kinlearn driver``: bad input (issue #15 items 2, 10, 13), run in process.

Every case calls the CLI's ``main`` directly: exit 2, one line on stderr naming the
option (or file and field), no traceback, nothing served. Then the exit codes after a
controlled stop (130 on Ctrl-C, in process; 143 on SIGTERM is checked where the driver
processes of test_zenoh / test_can / test_driver_security stop).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from driver_helpers import free_port

from kinlearn.cli.main import main

Z = ["driver", "zenoh", "--robot", "iiwa14"]
C = ["driver", "can", "--robot", "iiwa14", "--interface", "virtual", "--channel", "bad-input"]
WATCHDOG = "--watchdog: .*must be a finite number of seconds from 0.02 to 5"
USERS = "users.txt"  # written by the test into its working directory

# (arguments, what stderr must say); every case exits 2 before anything is opened.
CASES = [
    # item 2: a watchdog that would never trip, or trip at once
    ([*Z, "--watchdog", "nan"], WATCHDOG),
    ([*Z, "--watchdog", "inf"], WATCHDOG),
    ([*Z, "--watchdog=-inf"], WATCHDOG),  # (a negative value after a space: item 11)
    ([*Z, "--watchdog", "0"], WATCHDOG),
    ([*Z, "--watchdog=-1"], WATCHDOG),
    ([*Z, "--watchdog", "1e9"], WATCHDOG),
    ([*Z, "--watchdog", "0.01"], WATCHDOG),
    ([*Z, "--watchdog", "fast"], WATCHDOG),
    ([*C, "--watchdog", "nan"], WATCHDOG),
    (
        ["driver", "zenoh", "--robot", "soft3cc", "--watchdog", "0.03"],
        "--watchdog: 0.03 s is shorter than 4 control periods of soft3cc",
    ),
    ([*Z, "--duration", "nan"], "--duration: nan: must be a finite number"),
    ([*Z, "--rt-priority", "100"], "--rt-priority: 100: must be 0..99"),
    ([*Z, "--cpu-latency", "-5"], "--cpu-latency: -5: must be 0..1000000"),
    # item 13: endpoints and output files
    ([*Z, "--listen", "garbage"], "--listen: 'garbage' is not an endpoint of the form tcp/"),
    ([*Z, "--listen", "tcp/127.0.0.1:99999"], "--listen: .*port 99999 is outside 1-65535"),
    ([*Z, "--listen", "tcp/127.0.0.1:0"], "port 0 is outside 1-65535"),
    ([*Z, "--listen", "tcp/0.0.0.0:7447"], "--listen: .*not on loopback"),
    ([*Z, "--listen", "udp/127.0.0.1:7447"], "--listen: .*not an endpoint"),
    ([*Z, "--stats", "/proc/x"], "/proc/x: --stats: cannot write"),
    ([*Z, "--stats", "/"], "/: --stats: cannot write: Is a directory"),
    ([*C, "--stats", "/proc/x"], "/proc/x: --stats: cannot write"),
    ([*Z, "--robot", "iiwa14-zenoh"], "backend: the driver serves a simulated robot"),
    ([*Z, "--robot", "no-such-robot"], "no-such-robot"),
    # TLS, authentication, access control
    (
        [*Z, "--tls-certificate", "c.pem", "--tls-private-key", "k.pem"],
        "endpoint: tls options need a tls/ endpoint",
    ),
    (
        [*Z, "--listen", "tls/127.0.0.1:7447", "--tls-certificate", "/nonexistent/c.pem"]
        + ["--tls-private-key", "/nonexistent/k.pem"],
        "/nonexistent/c.pem: tls.root_ca_certificate|/nonexistent/c.pem: tls.certificate: file",
    ),
    ([*Z, "--listen", "tls/127.0.0.1:7447"], "tls: a tls/ endpoint needs tls options"),
    ([*Z, "--tls-root-ca", "ca.pem"], "--tls-root-ca: the listener's root CA is for client"),
    ([*Z, "--operator", "alice"], "access: access control matches authenticated names"),
    (
        [*Z, "--auth-dictionary", USERS, "--observer", "bob"],
        "access: observers need named operators",
    ),
    ([*Z, "--auth-dictionary", "/nonexistent/users"], "/nonexistent/users: auth.dictionary_file"),
    # item 10: the CAN bus settings
    ([*C, "--bitrate", "0"], "--bitrate: 0: must be 1..1000000 bit/s"),
    ([*C, "--bitrate=-5"], "--bitrate: -5: must be 1..1000000"),
    ([*C, "--bitrate", "2000000"], "--bitrate: 2000000: must be 1..1000000"),
    ([*C, "--data-bitrate", "0"], "--data-bitrate: 0: must be 1..10000000"),
    ([*C, "--node-base", "0"], "--node-base: 0: .*CAN node ids are 1..127: use 1..121"),
    ([*C, "--node-base", "125"], "--node-base: 125: the 7 joints take node ids 125..131"),
    ([*C, "--tracker", "garbage"], "--tracker: 'garbage' is not an endpoint"),
]


def _run(argv) -> int:
    """``main(argv)``'s exit code (argparse's own errors leave through SystemExit)."""
    try:
        return main(argv)
    except SystemExit as exit_:
        return exit_.code


@pytest.mark.parametrize(("argv", "says"), CASES, ids=[" ".join(a[1:]) for a, _ in CASES])
def test_bad_driver_input_is_one_line_exit_2(argv, says, capsys, tmp_path, monkeypatch):
    import re

    monkeypatch.chdir(tmp_path)
    (tmp_path / USERS).write_text("alice:pw\nbob:pw\n")
    code = _run(argv)
    out, err = capsys.readouterr()
    assert code == 2, (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(says, lines[0]), lines[0]
    assert "serving" not in out  # refused before anything was opened


def test_ctrl_c_stops_the_driver_and_exits_130(tmp_path, capsys):
    """Ctrl-C: the cycle stops, the driver closes, the stats are printed and written."""
    from kinlearn.drivers import codec
    from kinlearn.drivers.zenoh_config import LinkOptions, keys
    from kinlearn.drivers.zenoh_session import open_session

    port = free_port()
    stats = tmp_path / "stats.json"
    link = LinkOptions(endpoint=f"tcp/127.0.0.1:{port}")

    def interrupt_once_serving():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                with open_session(link, listen=False) as s:
                    for reply in s.get(keys("iiwa14")["stats"], timeout=1.0):
                        if codec.decode_stats(reply.ok.payload.to_bytes())["cycles"] > 0:
                            os.kill(os.getpid(), signal.SIGINT)  # cycling: handlers are in
                            return
            except Exception:
                pass
            time.sleep(0.1)

    killer = threading.Thread(target=interrupt_once_serving, daemon=True)
    killer.start()
    code = main([*Z, "--listen", link.endpoint, "--stats", str(stats), "--duration", "120"])
    killer.join(timeout=5)
    out, err = capsys.readouterr()
    assert code == 130, (out, err)
    assert out.splitlines()[0].startswith("kinlearn driver zenoh: serving")
    assert out.splitlines()[-1].startswith("driver stats: ")
    assert json.loads(stats.read_text())["cycles"] > 0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
