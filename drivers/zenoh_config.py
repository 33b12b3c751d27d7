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
  and its thread. It has no QoS, so publisher priorities are ignored.

TLS (``tls/127.0.0.1:PORT`` endpoints) and user/password authentication, as a robot
config's ``backend_options`` would state them::

    backend_options:
      endpoint: tls/127.0.0.1:7447
      tls: {root_ca_certificate: certs/ca.pem}        # the client verifies the driver
      auth: {user: kinlearn, password: change-me}

and on the driver's command line ``--tls-certificate``, ``--tls-private-key`` and
``--auth-dictionary`` (a file of ``user:password`` lines) with ``--auth-user`` and
``--auth-password``. These map to zenoh's ``transport/link/tls/*`` and
``transport/auth/usrpwd/*`` keys.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from kinlearn.errors import ConfigError, LinkLostError

LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]", "::1"}
_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic)/(\[[^\]]+\]|[^:/]+):(\d{1,5})$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TlsOptions(_Strict):
    """TLS files (PEM). A client needs ``root_ca_certificate``; a listener its certificate + key."""

    root_ca_certificate: Path | None = None
    certificate: Path | None = None
    private_key: Path | None = None
    verify_name: bool = Field(True, description="check the driver's certificate names its host")


class AuthOptions(_Strict):
    """Zenoh user/password authentication (``transport/auth/usrpwd``)."""

    user: str = Field(min_length=1)
    password: str = Field(min_length=1)
    dictionary_file: Path | None = Field(
        None, description="listener only: a file of user:password lines it accepts"
    )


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
        if not _ENDPOINT.match(v):
            raise ValueError(f"endpoint {v!r} is not of the form tcp/HOST:PORT or tls/HOST:PORT")
        return v


def check_endpoint(endpoint: str, *, allow_remote: bool) -> None:
    """Raise ``ConfigError`` for a malformed endpoint or a non-loopback one not allowed."""
    m = _ENDPOINT.match(endpoint)
    if not m:
        raise ConfigError(
            f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT", field="endpoint"
        )
    if not allow_remote and m.group(2) not in LOOPBACK_HOSTS:
        raise ConfigError(
            f"endpoint {endpoint!r} is not on loopback; set allow_remote to use another host",
            field="endpoint",
        )


def _put(config: zenoh.Config, key: str, value) -> None:
    config.insert_json5(key, json.dumps(value))


def session_config(link: LinkOptions, *, listen: bool) -> zenoh.Config:
    """A ``zenoh.Config`` for the driver (``listen=True``, peer mode) or a client."""
    check_endpoint(link.endpoint, allow_remote=link.allow_remote)
    if link.endpoint.startswith("tls/") and link.tls is None:
        raise ConfigError("a tls/ endpoint needs tls options", field="tls")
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
        tls = link.tls
        if listen and (tls.certificate is None or tls.private_key is None):
            raise ConfigError("a TLS listener needs certificate and private_key", field="tls")
        if not listen and tls.root_ca_certificate is None:
            raise ConfigError("a TLS client needs root_ca_certificate", field="tls")
        for name in ("root_ca_certificate", "certificate", "private_key"):
            path = getattr(tls, name)
            if path is not None and not Path(path).is_file():
                raise ConfigError("file not found", file=path, field=f"tls.{name}")
        base = "transport/link/tls"
        if tls.root_ca_certificate is not None:
            _put(c, f"{base}/root_ca_certificate", str(tls.root_ca_certificate))
        if listen:
            _put(c, f"{base}/listen_certificate", str(tls.certificate))
            _put(c, f"{base}/listen_private_key", str(tls.private_key))
        _put(c, f"{base}/verify_name_on_connect", tls.verify_name)
    if link.auth is not None:
        auth = link.auth
        _put(c, "transport/auth/usrpwd/user", auth.user)
        _put(c, "transport/auth/usrpwd/password", auth.password)
        if auth.dictionary_file is not None:
            if not Path(auth.dictionary_file).is_file():
                raise ConfigError("file not found", file=auth.dictionary_file, field="auth")
            _put(c, "transport/auth/usrpwd/dictionary_file", str(auth.dictionary_file))
    return c


def open_session(link: LinkOptions, *, listen: bool) -> zenoh.Session:
    """Open a session; ``LinkLostError`` if a client cannot reach, or a driver cannot bind."""
    zenoh.init_log_from_env_or("error")
    config = session_config(link, listen=listen)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        what = "listen on" if listen else "connect to"
        raise LinkLostError(f"zenoh cannot {what} {link.endpoint}: {err}") from None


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
