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


def until(predicate, timeout: float = 5.0, step: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` s passed; its last value.

    For conditions another process makes true: under load, a fixed sleep is either too
    short (flaky) or too long (slow)."""
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(step)
    return bool(predicate())


def valid_theta(robot, tries: int = 20):
    """The joints of the next valid reading (the simulated encoders drop 0.5 % on purpose)."""
    for _ in range(tries):
        sample = robot.read()
        if sample.valid:
            return sample.theta
    raise AssertionError(f"{tries} readings in a row were invalid")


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


# -- TLS material and a hand-made wire client ------------------------------------------
def certificates(folder: Path, *, clients=("alice", "mallory"), ca_name="kinlearn-test-ca"):
    """A throw-away CA, a server certificate for localhost/127.0.0.1 and client certificates.

    Made with ``cryptography`` at test time (EC P-256, valid one day). rustls refuses a
    self-signed CA certificate used directly as the server's, hence the CA. Returns a
    dict of paths: ``ca``, ``server``, ``server_key`` and ``<client>``/``<client>_key``.
    """
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    out: dict[str, Path] = {}

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def save(stem, key, cert):
        out[stem] = folder / f"{stem}.pem"
        out[f"{stem}_key"] = folder / f"{stem}.key"
        out[stem].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out[f"{stem}_key"].write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )

    def builder(subject, issuer, key):
        return (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(issuer)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    usage = x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=True,
        crl_sign=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )
    ca = (
        builder(name(ca_name), name(ca_name), ca_key)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(usage, critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    save("ca", ca_key, ca)

    def leaf(stem, cn, server):
        key = ec.generate_private_key(ec.SECP256R1())
        b = builder(name(cn), ca.subject, key).add_extension(
            x509.BasicConstraints(ca=False, path_length=None), critical=True
        )
        eku = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        b = b.add_extension(x509.ExtendedKeyUsage([eku]), critical=False)
        if server:
            alt = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        save(stem, key, b.sign(ca_key, hashes.SHA256()))

    leaf("server", "kinlearn-driver", True)
    for client in clients:
        leaf(client, client, False)
    return out


class RawClient:
    """A session that speaks the driver's wire protocol by hand: a minimal or hostile peer.

    It records every state it receives (``states``: (time, message) pairs) and can
    activate, command and deactivate like ``ZenohRobot`` does, or send anything else.
    """

    def __init__(self, link, robot: str = "iiwa14") -> None:
        from kinlearn.drivers.zenoh_config import keys
        from kinlearn.drivers.zenoh_session import open_session

        self.session = open_session(link, listen=False)
        self.keys = keys(robot)
        self.states: list = []
        self.session_keys = None
        self._sub = self.session.declare_subscriber(self.keys["state"], self._on_state)

    def _on_state(self, sample) -> None:
        from kinlearn.drivers import codec

        try:
            self.states.append((time.monotonic(), codec.decode(sample.payload.to_bytes())))
        except Exception:
            pass

    def latest(self, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        while not self.states and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.states, "no state arrived"
        return self.states[-1][1]

    def ask(self, key: str, payload: bytes, timeout: float = 2.0) -> list[bytes]:
        import zenoh

        replies = self.session.get(
            key,
            payload=payload,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def activate(self, seq: int = 1):
        from kinlearn.drivers import codec
        from kinlearn.drivers.codec import Flag
        from kinlearn.drivers.session_keys import KeyPair

        pair = KeyPair()
        for payload in self.ask(
            self.keys["control"], codec.activate(seq, 0.0, public_key=pair.public)
        ):
            msg = codec.decode(payload)
            if msg.has(Flag.GRANTED):
                self.session_keys = pair.session(msg.key, client_side=True)
                return self.session_keys
        return None

    def command(self, seq: int, theta, *, tag=None, key=None) -> None:
        from kinlearn.drivers import codec

        k = self.session_keys
        tag = k.tag if tag is None else tag
        key = k.client_to_driver if key is None else key
        self.session.put(
            self.keys["command"], codec.command(seq, time.monotonic(), theta, tag=tag, key=key)
        )

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def execute_then_kill(argv: list[str], driver: subprocess.Popen, run_dir: Path) -> None:
    """Run ``kinlearn execute ARGV``, SIGKILL ``driver`` 1 s into the streaming, and check
    the controlled failure: exit 1, "link lost", the partial run saved."""
    import json

    ex = subprocess.Popen(
        [*KINLEARN, "execute", *argv, "-o", str(run_dir)],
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
        driver.send_signal(signal.SIGKILL)
        out = first + ex.communicate(timeout=60)[0]
    finally:
        if ex.poll() is None:
            ex.kill()
        stop(driver)
    assert ex.returncode == 1, out
    assert "link lost" in out, out
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert "link_lost" in json.dumps(metrics), metrics
    assert (run_dir / "measured.csv").stat().st_size > 0
