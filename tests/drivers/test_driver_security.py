"""Issue #15 item 3: the Zenoh driver with TLS, user/password and access control.

One driver process serves on a TLS endpoint; ``alice`` is its operator, ``mallory`` an
authenticated user who may only read. Mallory's forgeries (a deactivation as alice, a
hijack under alice's session, a state with a huge seq) never reach anyone: zenoh's
access control drops them at the driver. Version 1 of the wire protocol fell to each
of them (the owner id was in every state). Then: what each connection failure says.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh
from driver_helpers import (
    RawClient,
    certificates,
    client_config,
    driver_stats,
    free_port,
    start,
    stop,
    until,
)

from kinlearn.drivers import codec
from kinlearn.drivers.codec import Flag
from kinlearn.drivers.zenoh_config import (
    AccessOptions,
    AuthOptions,
    LinkOptions,
    TlsOptions,
    keys,
    session_config,
)
from kinlearn.drivers.zenoh_session import open_session
from kinlearn.errors import ConfigError, LinkLostError
from kinlearn.hal.registry import load_robot_config, open_robot

pytestmark = pytest.mark.multiprocess

K = keys("iiwa14")


@pytest.fixture(scope="module")
def acl_driver(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    certs = certificates(tmp / "certs")
    other = certificates(tmp / "other", ca_name="another-ca")
    users = tmp / "users.txt"
    users.write_text("alice:alice-pw\nmallory:mallory-pw\n")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    proc = start(
        [
            "driver",
            "zenoh",
            "--robot",
            "iiwa14",
            "--listen",
            endpoint,
            "--tls-certificate",
            str(certs["server"]),
            "--tls-private-key",
            str(certs["server_key"]),
            "--auth-dictionary",
            str(users),
            "--operator",
            "alice",
        ],
        ready="kinlearn driver zenoh: serving",
    )
    info = {"endpoint": endpoint, "port": port, "certs": certs, "other": other, "tmp": tmp}
    yield info
    output = stop(proc)
    assert proc.returncode == 143, output  # SIGTERM: a controlled stop
    # After refused connections and forgeries, the driver's output is its own banner and
    # stats: zenoh logs nothing (its log would go to stdout), and nothing raised.
    lines = [line for line in output.splitlines() if line.strip()]
    own = ("kinlearn driver zenoh:", "driver stats:")
    assert all(line.startswith(own) for line in lines), output
    assert driver_stats(output)["activations"] >= 1, output


def _link(info, user=None, password=None, **tls) -> LinkOptions:
    auth = AuthOptions(user=user, password=password) if user else None
    tls = TlsOptions(root_ca_certificate=info["certs"]["ca"], **tls)
    return LinkOptions(endpoint=info["endpoint"], tls=tls, auth=auth)


def _robot(info, name: str, user: str, password: str, **options):
    backend = {
        "endpoint": info["endpoint"],
        "tls": {"root_ca_certificate": str(info["certs"]["ca"])},
        "auth": {"user": user, "password": password},
        **options,
    }
    return open_robot(
        load_robot_config(client_config(info["tmp"], "zenoh", name=name, backend_options=backend))
    )


def _stats(link: LinkOptions) -> dict:
    with open_session(link, listen=False) as s:
        for reply in s.get(K["stats"], timeout=5.0):
            return codec.decode_stats(reply.ok.payload.to_bytes())
    raise AssertionError("no stats reply")


def test_forgeries_are_refused_by_access_control(acl_driver):
    info = acl_driver
    alice_link = _link(info, "alice", "alice-pw")
    handle = _robot(info, "alice", "alice", "alice-pw")
    robot = handle.robot
    mallory = RawClient(_link(info, "mallory", "mallory-pw"))
    sniffed: list[bytes] = []
    sniffer = mallory.session.declare_subscriber(
        K["command"], lambda x: sniffed.append(x.payload.to_bytes())
    )
    try:
        robot.configure()
        handle.sensor.configure()  # the tracker's poses reach an operator too
        q = np.array(robot.activate().theta)
        for _ in range(10):
            robot.write(q)
        assert until(lambda: handle.sensor.read_seq(robot.read().seq, timeout=0.1) is not None)
        before = _stats(alice_link)
        assert until(lambda: mallory.latest().tag == robot.tag)
        tag = mallory.latest().tag  # a reader sees whose session owns the robot
        # 1. a deactivation as alice: the query never reaches the driver (no answer)
        assert mallory.ask(K["control"], codec.deactivate(5, 0.0, tag=tag, key=bytes(32))) == []
        # 2. a hijack under alice's session
        for i in range(5):
            mallory.command(2**62 + i, q + 0.01, tag=tag, key=bytes(32))
        # 3. a state with a huge seq, flagged as alice's
        forged = codec.state(2**62, 0.0, q, flags=int(Flag.VALID | Flag.ACTIVE), tag=tag, ack=0)
        mallory.session.put(K["state"], forged)
        for _ in range(40):
            q = q + 0.001
            robot.write(q)
        assert until(lambda: np.max(np.abs(robot.read().theta - q)) < 2e-3)  # alice rules
        time.sleep(0.2)  # anything of mallory's that got through would be counted by now
        after = _stats(alice_link)
        # Nothing of mallory's reached the driver's handlers: dropped by the ACL, not by
        # the MAC; and her forged state never reached alice.
        for counter in ("forged", "rejected", "stale", "malformed", "refused_activations"):
            assert after[counter] == before[counter], counter
        assert after["activations"] == before["activations"] == 1
        assert robot._rx.unauthenticated == 0 and robot._rx.implausible == 0
        # a reader sees no commands: the driver never forwards alice's (mallory's own
        # puts are delivered to her own subscriber, inside her session)
        assert sniffed and all(codec.decode(c).seq >= 2**62 for c in sniffed)
        robot.deactivate()
        assert mallory.activate() is None  # only operators may activate
    finally:
        sniffer.undeclare()
        mallory.close()
        handle.close()


def test_only_the_driver_answers_and_publishes(acl_driver):
    """An operator cannot publish state or pose nor serve the driver's queryables."""
    info = acl_driver
    got: list[bytes] = []
    with (
        open_session(_link(info, "alice", "alice-pw"), listen=False) as a,
        open_session(_link(info, "mallory", "mallory-pw"), listen=False) as m,
    ):
        m.declare_subscriber(K["state"], lambda x: got.append(x.payload.to_bytes()))
        fake = a.declare_queryable(K["description"], lambda q: q.reply(q.key_expr, b"{}"))
        time.sleep(0.3)
        got.clear()
        a.put(K["state"], b"not the driver's")
        a.put(K["pose"], b"not the driver's")
        replies = [
            r.ok.payload.to_bytes()
            for r in m.get(
                K["description"],
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=2.0,
            )
            if r.ok is not None
        ]
        time.sleep(0.2)
        fake.undeclare()
    assert b"not the driver's" not in got and len(got) > 0  # the driver's states flow
    assert len(replies) == 1 and codec.decode_description(replies[0])  # only the driver's


def test_connection_failures_say_why(acl_driver, capfd):
    info = acl_driver
    certs, other = info["certs"], info["other"]
    cases = [
        (_link(info, "alice", "wrong"), "refused the credentials"),
        (_link(info), "may require credentials"),
        (
            LinkOptions(
                endpoint=info["endpoint"],
                tls=TlsOptions(root_ca_certificate=other["ca"]),
                auth=AuthOptions(user="alice", password="alice-pw"),
            ),
            "certificate does not verify",
        ),
        (
            LinkOptions(endpoint=f"tcp/127.0.0.1:{info['port']}"),
            "speaks TLS",
        ),
        (
            LinkOptions(
                endpoint=f"tls/127.0.0.1:{free_port()}",
                tls=TlsOptions(root_ca_certificate=certs["ca"]),
            ),
            "nothing is listening",
        ),
    ]
    for link, says in cases:
        with pytest.raises(LinkLostError, match=says) as err:
            open_session(link, listen=False)
        assert "\n" not in str(err.value) and ".rs:" not in str(err.value)
    out = capfd.readouterr().out
    assert out == "", out  # zenoh's own log lines never land on stdout


def test_mutual_tls_with_certificate_names(tmp_path):
    """Access control by client certificate: only the ``alice`` certificate commands."""
    from kinlearn.drivers.joint_server import JointServer
    from kinlearn.drivers.zenoh_driver import ZenohDriver

    certs = certificates(tmp_path / "certs")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    link = LinkOptions(
        endpoint=endpoint,
        tls=TlsOptions(
            certificate=certs["server"],
            private_key=certs["server_key"],
            root_ca_certificate=certs["ca"],
            mtls=True,
        ),
    )
    sim = open_robot("iiwa14")
    server = JointServer(sim.robot, sim.sensor, watchdog=0.2)
    driver = ZenohDriver(server, link, access=AccessOptions(operators=("alice",)))
    serving = threading.Thread(target=driver.serve, daemon=True)
    serving.start()

    def client(name):
        tls = TlsOptions(
            root_ca_certificate=certs["ca"],
            certificate=certs[name],
            private_key=certs[f"{name}_key"],
        )
        return RawClient(LinkOptions(endpoint=endpoint, tls=tls))

    try:
        with pytest.raises(LinkLostError, match="requires a client certificate"):
            open_session(
                LinkOptions(endpoint=endpoint, tls=TlsOptions(root_ca_certificate=certs["ca"])),
                listen=False,
            )
        mallory, alice = client("mallory"), client("alice")
        try:
            assert mallory.latest() is not None  # may read
            assert mallory.activate() is None  # may not operate
            assert alice.activate() is not None
            assert server.owner_of(0) == alice.session_keys.tag
        finally:
            mallory.close()
            alice.close()
        assert server.stats.refused_activations == 0  # mallory's never reached the driver
    finally:
        driver.close()
        serving.join(timeout=2)


def test_access_control_settings_are_checked(tmp_path):
    certs = certificates(tmp_path / "certs", clients=())
    tls = TlsOptions(certificate=certs["server"], private_key=certs["server_key"])
    plain = LinkOptions(endpoint="tls/127.0.0.1:7447", tls=tls)
    with pytest.raises(ConfigError, match="needs --auth-dictionary"):
        session_config(plain, listen=True, access=AccessOptions(operators=("a",)), robot_keys=K)
    users = tmp_path / "users.txt"
    users.write_text("alice:pw\n")
    link = LinkOptions(
        endpoint="tls/127.0.0.1:7447", tls=tls, auth=AuthOptions(dictionary_file=users)
    )
    acl = json.loads(session_config(link, listen=True, robot_keys=K).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["command"]["key_exprs"] == [K["command"]] and rules["command"]["flows"] == [
        "ingress"
    ]
    # nothing lets a client put the state or declare a queryable
    allowed_in = {
        (m, k)
        for r in acl["rules"]
        if r["flows"] == ["ingress"]
        for m in r["messages"]
        for k in r["key_exprs"]
    }
    assert ("put", K["state"]) not in allowed_in and ("put", K["pose"]) not in allowed_in
    assert not any(m == "declare_queryable" for m, _ in allowed_in)
    bad = tmp_path / "bad.txt"
    bad.write_text("no colon here\n")
    with pytest.raises(ConfigError, match="bad.txt: line 1: expected user:password"):
        session_config(
            link.model_copy(update={"auth": AuthOptions(dictionary_file=bad)}),
            listen=True,
            robot_keys=K,
        )
    with pytest.raises(ConfigError, match="users.txt: tls.certificate: not a PEM certificate"):
        session_config(
            link.model_copy(
                update={"tls": TlsOptions(certificate=users, private_key=certs["server_key"])}
            ),
            listen=True,
            robot_keys=K,
        )
