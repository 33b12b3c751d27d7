"""Zenoh session settings for the driver and its clients, safe by default.

Defaults (eclipse-zenoh 1.x binds every interface and scouts by multicast unless told
otherwise, so both are set explicitly here):

- endpoints on loopback only (``tcp/127.0.0.1:PORT``); another host needs
  ``allow_remote: true``;
- multicast scouting off, gossip off: a client reaches a driver only at the endpoint
  in its config;
- a client opens a ``client``-mode session that listens on nothing;
- zenoh's low-latency unicast transport (``low_latency``, on by default on both
  ends): puts go straight to the socket instead of through a transmission queue
  and its thread. It has no QoS, so publisher priorities are ignored;
- zenoh's own log is never switched on: zenoh-python writes it to stdout only, which
  carries the driver's own output. Failures reach us as exceptions, and
  :func:`kinlearn.drivers.zenoh_session.open_session` says which one it was.

TLS (``tls/127.0.0.1:PORT`` endpoints) and user/password authentication, as a robot
config's ``backend_options`` would state them::

    backend_options:
      endpoint: tls/127.0.0.1:7447
      tls: {root_ca_certificate: certs/ca.pem}        # the client verifies the driver
      auth: {user: alice, password: change-me}

and on the driver's command line ``--tls-certificate``, ``--tls-private-key`` and
``--auth-dictionary`` (a file of ``user:password`` lines); with ``--mtls`` the driver
also requires a client certificate signed by ``--tls-root-ca`` (the client then gives
``tls: {certificate: …, private_key: …}``). These map to zenoh's ``transport/link/tls/*``
and ``transport/auth/usrpwd/*`` keys.

Access control (:func:`access_control`): a driver whose clients authenticate
(user/password or client certificates) always runs zenoh's ACL with default deny, so
that on its keys only the named operators may command (put ``command``, query
``control``), authenticated readers may subscribe to ``state``/``pose`` and query
``description``/``stats``, and nobody but the driver itself may publish anything or
declare a queryable there.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from kinlearn.errors import ConfigError

LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]", "::1"}
_ENDPOINT = re.compile(r"^(tcp|tls)/(\[[^\]]+\]|[^:/\[\]]+):(\d{1,5})$")
_ENDPOINT_FORM = "tcp/HOST:PORT or tls/HOST:PORT (PORT 1-65535)"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TlsOptions(_Strict):
    """TLS files (PEM).

    A client needs ``root_ca_certificate`` (to verify the driver) and, for a driver
    that requires client certificates, its own ``certificate`` + ``private_key``. A
    listener needs its ``certificate`` + ``private_key``; with ``mtls`` it requires
    client certificates signed by ``root_ca_certificate``.
    """

    root_ca_certificate: Path | None = None
    certificate: Path | None = None
    private_key: Path | None = None
    verify_name: bool = Field(True, description="check the driver's certificate names its host")
    mtls: bool = Field(False, description="listener: require client certificates")


class AuthOptions(_Strict):
    """Zenoh user/password authentication (``transport/auth/usrpwd``).

    A client gives ``user`` and ``password``; a listener the ``dictionary_file`` of
    ``user:password`` lines it accepts.
    """

    user: str | None = Field(None, min_length=1)
    password: str | None = Field(None, min_length=1)
    dictionary_file: Path | None = Field(
        None, description="listener only: a file of user:password lines it accepts"
    )


class AccessOptions(_Strict):
    """Who may do what on a driver's keys (zenoh access control; authenticated links only).

    Names are user names (user/password authentication) or client certificates'
    common names (``mtls``); prefix one with ``user:`` or ``cn:`` when both are on.
    """

    operators: tuple[str, ...] = Field(
        (), description="may activate, command, deactivate; empty: every authenticated client"
    )
    observers: tuple[str, ...] | None = Field(
        None, description="may only read; None: every authenticated client may read"
    )

    @field_validator("operators", "observers")
    @classmethod
    def _names(cls, v):
        for name in v or ():
            if not name or not name.split(":", 1)[-1]:
                raise ValueError("empty name")
        return v


class LinkOptions(_Strict):
    """Where and how a Zenoh session connects or listens."""

    endpoint: str = "tcp/127.0.0.1:7447"
    allow_remote: bool = Field(False, description="allow a non-loopback endpoint")
    tls: TlsOptions | None = None
    auth: AuthOptions | None = None
    low_latency: bool = Field(
        True, description="zenoh's low-latency transport (no QoS), used when both ends enable it"
    )

    @field_validator("endpoint")
    @classmethod
    def _endpoint_form(cls, v: str) -> str:
        problem = _endpoint_problem(v)
        if problem:
            raise ValueError(problem)
        return v

    @property
    def authenticated(self) -> bool:
        """A listener whose clients must prove who they are (user/password or certificate)."""
        return (self.auth is not None and self.auth.dictionary_file is not None) or (
            self.tls is not None and self.tls.mtls
        )


def _endpoint_problem(endpoint: str) -> str | None:
    m = _ENDPOINT.match(endpoint)
    if not m:
        return f"{endpoint!r} is not an endpoint of the form {_ENDPOINT_FORM}"
    port = int(m.group(3))
    if not 1 <= port <= 65535:
        return f"{endpoint!r}: port {port} is outside 1-65535"
    return None


def split_endpoint(endpoint: str) -> tuple[str, str, int]:
    """``(protocol, host, port)`` of a checked endpoint (brackets of an IPv6 host removed)."""
    m = _ENDPOINT.match(endpoint)
    return m.group(1), m.group(2).strip("[]"), int(m.group(3))


def check_endpoint(endpoint: str, *, allow_remote: bool, field: str = "endpoint") -> None:
    """Raise ``ConfigError`` for a malformed endpoint or a non-loopback one not allowed."""
    problem = _endpoint_problem(endpoint)
    if problem:
        raise ConfigError(problem, field=field)
    if not allow_remote and _ENDPOINT.match(endpoint).group(2) not in LOOPBACK_HOSTS:
        raise ConfigError(
            f"endpoint {endpoint!r} is not on loopback; set allow_remote to use another host",
            field=field,
        )


def _put(config: zenoh.Config, key: str, value) -> None:
    config.insert_json5(key, json.dumps(value))


def _check_pem(path: Path, field: str, *, kind: str) -> None:
    """``ConfigError`` (file, field) unless ``path`` holds a PEM certificate or private key."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ConfigError("file not found", file=path, field=field) from None
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", file=path, field=field) from None
    try:
        if kind == "certificate":
            x509.load_pem_x509_certificates(data)
        else:
            serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:
        why = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(
            f"not a PEM {kind.replace('_', ' ')} (unencrypted): {why}", file=path, field=field
        ) from None


def _check_pair(certificate: Path, private_key: Path, field: str) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    cert = x509.load_pem_x509_certificates(Path(certificate).read_bytes())[0]
    key = serialization.load_pem_private_key(Path(private_key).read_bytes(), password=None)
    raw = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if cert.public_key().public_bytes(*raw) != key.public_key().public_bytes(*raw):
        raise ConfigError(
            f"the private key {private_key} does not belong to the certificate",
            file=certificate,
            field=field,
        )


def _tls_config(c: zenoh.Config, tls: TlsOptions, *, listen: bool) -> None:
    if listen and (tls.certificate is None or tls.private_key is None):
        raise ConfigError("a TLS listener needs certificate and private_key", field="tls")
    if not listen and tls.root_ca_certificate is None:
        raise ConfigError("a TLS client needs root_ca_certificate", field="tls")
    if listen and tls.mtls and tls.root_ca_certificate is None:
        raise ConfigError(
            "mtls needs root_ca_certificate (the CA of the client certificates)", field="tls"
        )
    if (tls.certificate is None) != (tls.private_key is None):
        raise ConfigError("certificate and private_key go together", field="tls")
    for name, kind in (
        ("root_ca_certificate", "certificate"),
        ("certificate", "certificate"),
        ("private_key", "private_key"),
    ):
        path = getattr(tls, name)
        if path is not None:
            _check_pem(path, f"tls.{name}", kind=kind)
    if tls.certificate is not None:
        _check_pair(tls.certificate, tls.private_key, "tls.private_key")
    base = "transport/link/tls"
    if tls.root_ca_certificate is not None:
        _put(c, f"{base}/root_ca_certificate", str(tls.root_ca_certificate))
    if listen:
        _put(c, f"{base}/listen_certificate", str(tls.certificate))
        _put(c, f"{base}/listen_private_key", str(tls.private_key))
        _put(c, f"{base}/enable_mtls", bool(tls.mtls))
    elif tls.certificate is not None:
        _put(c, f"{base}/enable_mtls", True)
        _put(c, f"{base}/connect_certificate", str(tls.certificate))
        _put(c, f"{base}/connect_private_key", str(tls.private_key))
    _put(c, f"{base}/verify_name_on_connect", tls.verify_name)


def _auth_config(c: zenoh.Config, auth: AuthOptions, *, listen: bool) -> None:
    if listen and auth.dictionary_file is None:
        raise ConfigError("a listener needs auth.dictionary_file", field="auth")
    if not listen and (auth.user is None or auth.password is None):
        raise ConfigError("a client needs auth.user and auth.password", field="auth")
    if auth.user is not None and auth.password is not None:
        _put(c, "transport/auth/usrpwd/user", auth.user)
        _put(c, "transport/auth/usrpwd/password", auth.password)
    if auth.dictionary_file is not None:
        path = Path(auth.dictionary_file)
        try:
            lines = path.read_text().splitlines()
        except FileNotFoundError:
            raise ConfigError("file not found", file=path, field="auth.dictionary_file") from None
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(
                f"cannot read: {err}", file=path, field="auth.dictionary_file"
            ) from None
        for number, line in enumerate(lines, 1):
            user, sep, password = line.partition(":")
            if line.strip() and not (sep and user and password):
                raise ConfigError("expected user:password lines", file=path, field=f"line {number}")
        _put(c, "transport/auth/usrpwd/dictionary_file", str(path))


def access_control(robot_keys: dict[str, str], access: AccessOptions, link: LinkOptions) -> dict:
    """zenoh's ``access_control`` section for a driver serving ``robot_keys`` (default deny).

    Ingress (what clients send the driver): operators may put ``command`` and query
    ``control``; readers (operators and observers) may subscribe to ``state`` and
    ``pose`` and query ``description`` and ``stats``. Egress (what the driver sends):
    those puts and replies, and the declarations of the driver's own subscriber and
    queryables, to the same subjects. Nothing else passes: no client may
    publish ``state``, ``pose`` or anything under the robot's keys, declare a queryable,
    or subscribe to ``command`` (so no one reads another client's commands).
    """
    by_user = link.auth is not None and link.auth.dictionary_file is not None
    by_cert = link.tls is not None and link.tls.mtls
    if not (by_user or by_cert):
        raise ConfigError(
            "access control matches authenticated names: it needs --auth-dictionary "
            "(user/password) or --mtls (client certificates)",
            field="access",
        )

    def subject(sid: str, names) -> dict:
        if names is None:
            return {"id": sid}  # every authenticated client
        users, cns = [], []
        for name in names:
            how, sep, bare = name.partition(":")
            if sep and how in ("user", "cn"):
                (users if how == "user" else cns).append(bare)
            elif by_user and by_cert:
                raise ConfigError(
                    f"{name!r}: with both user/password and client certificates on, "
                    "write user:NAME or cn:NAME",
                    field="access",
                )
            else:
                (users if by_user else cns).append(name)
        if (users and not by_user) or (cns and not by_cert):
            raise ConfigError(
                f"{sid}: a user: name needs user/password auth, a cn: name needs mtls",
                field="access",
            )
        out = {"id": sid}
        if users:
            out["usernames"] = users
        if cns:
            out["cert_common_names"] = cns
        return out

    k = robot_keys
    read, ask = [k["state"], k["pose"]], [k["description"], k["stats"]]

    def rule(rid, flow, messages, keys) -> dict:
        return {
            "id": rid,
            "permission": "allow",
            "flows": [flow],
            "messages": messages,
            "key_exprs": keys,
        }

    # The driver's own declarations must reach the clients too: a client's publisher
    # sends nothing while it knows of no subscriber (zenoh's write-side filtering).
    rules = [
        rule("command", "ingress", ["put"], [k["command"]]),
        rule("command-taker", "egress", ["declare_subscriber"], [k["command"]]),
        rule("control", "ingress", ["query"], [k["control"]]),
        rule("control-answer", "egress", ["reply", "declare_queryable"], [k["control"]]),
        rule("subscribe", "ingress", ["declare_subscriber"], read),
        rule("data", "egress", ["put"], read),
        rule("ask", "ingress", ["query"], ask),
        rule("answer", "egress", ["reply", "declare_queryable"], ask),
    ]
    if access.observers and not access.operators:
        raise ConfigError(
            "observers need named operators (without them every authenticated client "
            "operates, observers included)",
            field="access",
        )
    operators = list(access.operators) or None
    readers = None if access.observers is None else [*access.operators, *access.observers]
    subjects = [subject("operators", operators), subject("readers", readers)]
    policies = [
        {
            "id": "operate",
            "rules": ["command", "command-taker", "control", "control-answer"],
            "subjects": ["operators"],
        },
        {"id": "read", "rules": ["subscribe", "data", "ask", "answer"], "subjects": ["readers"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def session_config(
    link: LinkOptions,
    *,
    listen: bool,
    access: AccessOptions | None = None,
    robot_keys: dict[str, str] | None = None,
    driver_acl: bool = True,
) -> zenoh.Config:
    """A ``zenoh.Config`` for the driver (``listen=True``, peer mode) or a client.

    A listener with authenticated clients always gets access control (``access``,
    default: any authenticated client may operate), which needs ``robot_keys``.
    ``driver_acl=False``: a listener that is not a kinlearn driver (the ROS 2 router
    stand-in), whose access control, if any, the caller adds.
    """
    check_endpoint(link.endpoint, allow_remote=link.allow_remote)
    if link.endpoint.startswith("tls/") and link.tls is None:
        raise ConfigError("a tls/ endpoint needs tls options", field="tls")
    if link.tls is not None and not link.endpoint.startswith("tls/"):
        raise ConfigError("tls options need a tls/ endpoint", field="endpoint")
    c = zenoh.Config()
    _put(c, "mode", "peer" if listen else "client")
    _put(c, "scouting/multicast/enabled", False)
    _put(c, "scouting/gossip/enabled", False)
    _put(c, "listen/endpoints", [link.endpoint] if listen else [])
    _put(c, "connect/endpoints", [] if listen else [link.endpoint])
    if link.low_latency:
        # No transmission pipeline: a put is written to the socket by the caller, so
        # no tx thread is woken on each side (measured here: 60-110 µs less median
        # round trip). zenoh's low-latency transport has no QoS: priorities are ignored,
        # which costs nothing on a session that carries one robot's traffic only.
        _put(c, "transport/unicast/lowlatency", True)
        _put(c, "transport/unicast/qos/enabled", False)
    if link.tls is not None:
        _tls_config(c, link.tls, listen=listen)
    if link.auth is not None:
        _auth_config(c, link.auth, listen=listen)
    if listen and driver_acl and (access is not None or link.authenticated):
        if robot_keys is None:
            raise ValueError("access control needs the robot's keys")
        _put(c, "access_control", access_control(robot_keys, access or AccessOptions(), link))
    return c


def keys(robot: str, prefix: str = "kinlearn") -> dict[str, str]:
    """The key expressions of one robot's driver."""
    base = f"{prefix}/{robot}"
    return {
        "state": f"{base}/state",
        "command": f"{base}/command",
        "control": f"{base}/control",
        "description": f"{base}/description",
        "stats": f"{base}/stats",
        "pose": f"{base}/pose",
    }
