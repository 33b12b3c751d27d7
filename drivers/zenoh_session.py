"""Opening a Zenoh session, and saying why a client could not connect.

:func:`open_session` opens one from a :class:`LinkOptions`; on failure :func:`diagnose`
tells nothing listening, the certificate and the credentials apart.

zenoh 1.10 raises the same "Unable to connect to any of [...]" for every cause (a
refused password, no password, an untrusted certificate, no process on the port, plain
TCP to a TLS port), so after a failure the client looks for itself, in order:

1. a TCP connection to HOST:PORT: refused → nothing listens there;
2. for ``tls/`` endpoints, a TLS handshake with Python's ``ssl`` and the same root CA
   (and client certificate): an untrusted or misnamed certificate, a required or refused
   client certificate, or a port that does not speak TLS are told apart here;
   for ``tcp/`` endpoints, a handshake without verification tells a TLS port;
3. the link itself works: the driver closed the zenoh session, which with a user and
   password configured means the credentials were refused.

The probes open one short connection each and send nothing but a TLS hello.
"""

from __future__ import annotations

import re
import socket
import ssl

import zenoh

from kinlearn.drivers.zenoh_config import AccessOptions, LinkOptions, session_config, split_endpoint
from kinlearn.errors import LinkLostError

_TIMEOUT = 1.0
_ZENOH_SOURCE = re.compile(r"\s+at \S+\.rs:\d+\.?")


def _tls_problem(sock: socket.socket, link: LinkOptions, host: str) -> str | None:
    tls = link.tls
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = tls.verify_name
    ctx.load_verify_locations(cafile=str(tls.root_ca_certificate))
    if tls.certificate is not None:
        ctx.load_cert_chain(str(tls.certificate), str(tls.private_key))
    try:
        with ctx.wrap_socket(sock, server_hostname=host) as conn:
            # A refused client certificate (TLS 1.3) arrives as an alert after the handshake.
            conn.settimeout(0.3)
            try:
                conn.recv(1)
            except TimeoutError:
                pass
    except ssl.SSLCertVerificationError as err:
        return (
            f"TLS: the driver's certificate does not verify against "
            f"{tls.root_ca_certificate} ({err.verify_message})"
        )
    except ssl.SSLError as err:
        reason = (err.reason or str(err)).upper()
        if "CERTIFICATE_REQUIRED" in reason:
            return (
                "TLS: the driver requires a client certificate (tls.certificate, tls.private_key)"
            )
        if any(s in reason for s in ("UNKNOWN_CA", "BAD_CERTIFICATE", "DECRYPT_ERROR")):
            return f"TLS: the driver refused the client certificate {tls.certificate}"
        if any(s in reason for s in ("WRONG_VERSION", "RECORD_LAYER", "PACKET_LENGTH")):
            return "the endpoint does not speak TLS (is it a tcp/ endpoint?)"
        return f"TLS handshake failed: {err.reason or err}"
    except (ConnectionError, OSError) as err:
        return f"TLS: the driver closed the connection during the handshake ({err})"
    return None


def _speaks_tls(sock: socket.socket, host: str) -> bool:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    try:
        with ctx.wrap_socket(sock, server_hostname=host):
            return True
    except (ssl.SSLError, OSError):
        return False


def diagnose(link: LinkOptions) -> str:
    """One line: why a client session to ``link.endpoint`` failed (best judgement)."""
    proto, host, port = split_endpoint(link.endpoint)
    try:
        sock = socket.create_connection((host, port), timeout=_TIMEOUT)
    except ConnectionRefusedError:
        return f"nothing is listening at {host}:{port} (is the driver running?)"
    except OSError as err:
        return f"cannot reach {host}:{port}: {err.strerror or err}"
    with sock:
        if proto == "tls":
            problem = _tls_problem(sock, link, host)
            if problem:
                return problem
            link_ok = "TLS is fine"
        else:
            if _speaks_tls(sock, host):
                return "the endpoint speaks TLS: use a tls/ endpoint with tls options"
            link_ok = "a process listens there"
    if link.auth is not None:
        return f"{link_ok}, but the driver refused the credentials (auth.user / auth.password)"
    return (
        f"{link_ok}, but it closed the zenoh session: it may require credentials "
        "(auth.user / auth.password), or it is not a zenoh endpoint"
    )


def zenoh_reason(err: Exception) -> str:
    """A zenoh error's text without its Rust source locations, on one line."""
    return " ".join(_ZENOH_SOURCE.sub("", str(err)).split()).rstrip(".")


def open_session(
    link: LinkOptions,
    *,
    listen: bool,
    access: AccessOptions | None = None,
    robot_keys: dict[str, str] | None = None,
) -> zenoh.Session:
    """Open a session; ``LinkLostError`` saying why if a client cannot connect or a driver bind.

    zenoh reports every failed connection the same way ("Unable to connect"), so a
    client's failure is examined (:func:`diagnose`): nothing listening,
    the TLS certificate, or the credentials.
    """
    config = session_config(link, listen=listen, access=access, robot_keys=robot_keys)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        if listen:
            raise LinkLostError(
                f"zenoh cannot listen on {link.endpoint}: {zenoh_reason(err)}"
            ) from None
        raise LinkLostError(f"cannot connect to {link.endpoint}: {diagnose(link)}") from None
