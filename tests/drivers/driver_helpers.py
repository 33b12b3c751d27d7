"""Helpers shared by test_zenoh.py and test_can.py: driver processes, ports, configs, ptys."""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
KINLEARN = [sys.executable, "-m", "kinlearn.cli.main"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], *, ready: str, timeout: float = 30.0) -> subprocess.Popen:
    """Start ``kinlearn ARGS`` and wait until a stdout line contains ``ready``.

    Lines are read with ``os.read`` on the pipe and split here: ``select`` on a
    buffered text stream misses lines that arrived in the same chunk as an earlier one.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [*KINLEARN, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
    )
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout
    seen = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.2)
        if r:
            chunk = os.read(fd, 65536)
            seen += chunk
            if ready.encode() in seen:
                _reader_to_text(proc)
                return proc
            if not chunk:
                break
        if proc.poll() is not None:
            break
    _reader_to_text(proc)
    stop(proc)
    raise RuntimeError(f"driver did not start: {seen.decode(errors='replace')}")


def _reader_to_text(proc: subprocess.Popen) -> None:
    """Let ``communicate()`` return text for the rest of the output, as before."""
    import io

    proc.stdout = io.TextIOWrapper(proc.stdout, errors="replace")
    proc.text_mode = True
    proc.universal_newlines = True


def stop(proc: subprocess.Popen, *, sig=signal.SIGTERM) -> str:
    """Stop a started process (by its pid only) and return what it printed."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    else:
        out, _ = proc.communicate()
    return out or ""


def driver_stats(output: str) -> dict:
    import json

    m = re.search(r"driver stats: (\{.*\})", output)
    assert m, output
    return json.loads(m.group(1))


def client_config(tmp: Path, variant: str, *, name: str = "client", **updates) -> Path:
    """A copy of ``robots/iiwa14/<variant>.yaml`` with updated sections, in ``tmp``."""
    data = yaml.safe_load((REPO / "robots" / "iiwa14" / f"{variant}.yaml").read_text())
    data["collision_model"] = str(REPO / "robots" / "iiwa14" / "iiwa14.xml")
    for key, value in updates.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class PtyPair:
    """``socat -d -d pty,raw,echo=0 pty,raw,echo=0``: two linked pseudo-terminals."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            ["socat", "-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"],
            stderr=subprocess.PIPE,
            text=True,
        )
        names: list[str] = []
        deadline = time.monotonic() + 10
        while len(names) < 2 and time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            names += re.findall(r"PTY is (\S+)", line)
        if len(names) < 2:
            self.close()
            raise RuntimeError("socat did not report two ptys")
        self.a, self.b = names

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=5)
