"""``kinlearn driver``: the exit code after a controlled stop (issue #15 item 13).

130 on Ctrl-C, in process; 143 on SIGTERM is checked where the driver processes of
test_zenoh / test_can / test_driver_security stop. The driver's bad-input cases (items 2,
3, 10, 13: exit 2, one line naming the option, nothing served) are in the one bad-input
corpus, tests/test_bad_input.py.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

from driver_helpers import free_port

from kinlearn.cli.main import main

Z = ["driver", "zenoh", "--robot", "iiwa14"]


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
