"""Security: team certificates, Zenoh mutual TLS and access control, team hash.

- ``flycrane-gs certs``: a CA and one identity per member, keys 0600, no
  silent overwrite, clear errors; the configs it writes are accepted by Zenoh.
- Real Zenoh sessions on 127.0.0.1 (free ports) with the configs of
  :func:`onboard.io.zenoh_config.secure_peer_config`: a session without a
  certificate of the team's CA (none, another CA, plain TCP) never exchanges a
  message with a secure peer; an authenticated agent-1 identity — running
  *without* any access control of its own, the worst case — cannot publish
  under ``agent/0/``, query ``agent/0/cmd``, answer in its place, hold its
  liveliness token or publish the reference, while the ground station can.
  Denials are checked against a later message of the same sender that *is*
  delivered (same link, in order), so "never received" is not a guess based on
  a sleep.
- The consensus header's team hash (docs/design.md §6): a peer with another layout is
  rejected, counted and reported as an alert in status.
- A whole secure SITL stack (``Stack(secure=True)``) hovers with its consensus
  flowing, and a rogue agent identity can neither command it nor pass as a
  correctly configured peer.

Every session and process is closed when its test ends, passed or failed.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import datetime
import ipaddress
import json
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from groundstation import commands
from groundstation import flight as gs_flight
from groundstation.certs import (
    TeamCerts,
    common_name,
    generate_team_certs,
    member_names,
    secure_team_configs,
)
from groundstation.cli import main as gs_main
from groundstation.heartbeat import heartbeat
from onboard.config import TEAMS_DIR, load_team
from onboard.io.bus.memory import MemoryNetwork
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import ZenohConfigError, load_config, secure_peer_config
from onboard.protocol import codec, keys, messages
from onboard.service import LAYOUT_ALERT_S, OnboardService
from sitl.testbed.mission import Observer
from sitl.testbed.stack import Stack, free_port
from tests.component.test_service import KinematicVehicle, ManualClock
from tests.helpers import team

pytestmark = pytest.mark.timeout(120)
TEAM_FILE = TEAMS_DIR / "paper3.toml"
TEAM = load_team(TEAM_FILE)
T = f"flycrane/{TEAM.name}"
#: How long a test waits for something that must happen (a delivery, a reply) [s].
WAIT_S = 10.0


# -- certificates --------------------------------------------------------------------


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_certs_command_writes_a_ca_and_one_identity_per_member(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "certs"
    rc = gs_main(["certs", "--team", str(TEAM_FILE), "--out", str(out), "--days", "30"])
    assert rc == 0, capsys.readouterr().err
    ca = _cert(out / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert _mode(out / "ca.key") == 0o600
    assert member_names(TEAM) == ["agent0", "agent1", "agent2", "gs", "mocap", "sitl"]
    for member in member_names(TEAM):
        assert _mode(out / f"{member}.key") == 0o600, member
        cert = _cert(out / f"{member}.pem")
        cert.verify_directly_issued_by(ca)  # raises if not signed by the team CA
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == f"flycrane-{TEAM.name}-{member}" == common_name(TEAM.name, member)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).total_seconds() / 86400
        assert 30.0 < days < 30.01, days
    assert "flycrane-paper3-agent0" in capsys.readouterr().out


def test_certs_refuse_to_overwrite_keys_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "certs"
    args = ["certs", "--team", str(TEAM_FILE), "--out", str(out)]
    assert gs_main(args) == 0
    key = (out / "agent0.key").read_bytes()
    capsys.readouterr()
    assert gs_main(args) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "--force" in err and "exists" in err, err
    assert (out / "agent0.key").read_bytes() == key
    (out / "agent0.key").chmod(0o644)
    assert gs_main([*args, "--force"]) == 0
    assert (out / "agent0.key").read_bytes() != key
    assert _mode(out / "agent0.key") == 0o600  # rewritten with 0600 whatever the old mode


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--days", "0"], "--days"),
        (["--host", "agent7=10.0.0.7"], "unknown member 'agent7'"),
        (["--host", "not a host"], "--host"),
        (["--endpoint", "agent0=tcp/127.0.0.1:7447"], "--endpoint: agent0"),
        (["--endpoint", "agent0"], "--endpoint"),
        (["--endpoint", "agent0=tls/127.0.0.1:7447", "--install-dir", "rel"], "--install-dir"),
    ],
)
def test_certs_bad_usage_names_the_option_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], needle: str
) -> None:
    out = tmp_path / "certs"
    assert gs_main(["certs", "--team", str(TEAM_FILE), "--out", str(out), *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_certs_endpoints_write_configs_that_zenoh_accepts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "certs"
    endpoints = {m: f"tls/10.0.0.{k + 1}:7447" for k, m in enumerate(member_names(TEAM))}
    args = ["certs", "--team", str(TEAM_FILE), "--out", str(out)]
    args += [a for m, e in endpoints.items() for a in ("--endpoint", f"{m}={e}")]
    assert gs_main([*args, "--install-dir", "/etc/flycrane/tls"]) == 0, capsys.readouterr()
    for member, endpoint in endpoints.items():
        path = out / f"zenoh-{member}.json5"
        load_config(path)  # Zenoh parses it (ACL rules, TLS keys)
        conf = json.loads(path.read_text())
        assert conf["listen"]["endpoints"] == [endpoint]
        assert sorted(conf["connect"]["endpoints"]) == sorted(
            e for m, e in endpoints.items() if m != member
        )
        tls = conf["transport"]["link"]["tls"]
        assert tls["listen_private_key"] == f"/etc/flycrane/tls/{member}.key"
        assert tls["root_ca_certificate"] == "/etc/flycrane/tls/ca.pem"
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        assert conf["access_control"]["enabled"] is True
        assert conf["access_control"]["default_permission"] == "deny"
        # the listener's host is in its certificate (verify_name_on_connect)
        san = _cert(out / f"{member}.pem").extensions.get_extension_for_class(
            x509.SubjectAlternativeName
        )
        ips = [str(ip) for ip in san.value.get_values_for_type(x509.IPAddress)]
        assert ips == [endpoint.removeprefix("tls/").rsplit(":", 1)[0]]


def test_secure_config_refuses_what_it_cannot_secure(tmp_path: Path) -> None:
    certs = generate_team_certs(TEAM, tmp_path / "certs")
    ident = certs.identity("agent0")
    with pytest.raises(ZenohConfigError, match="listen: not a tls/ locator"):
        secure_peer_config(TEAM.name, 3, "agent0", ident, ["tcp/127.0.0.1:7447"])
    with pytest.raises(ZenohConfigError, match="member: expected one of agent0, agent1, agent2"):
        secure_peer_config(TEAM.name, 3, "agent3", ident)
    with pytest.raises(ZenohConfigError, match="team name"):
        secure_peer_config("a/b", 3, "agent0", ident)


# -- Zenoh sessions ------------------------------------------------------------------


@pytest.fixture(scope="module")
def team_certs(tmp_path_factory: pytest.TempPathFactory) -> TeamCerts:
    return generate_team_certs(TEAM, tmp_path_factory.mktemp("team"))


@pytest.fixture(scope="module")
def foreign_certs(tmp_path_factory: pytest.TempPathFactory) -> TeamCerts:
    """Another CA issuing the *same* common names: only the CA makes an identity."""
    return generate_team_certs(TEAM, tmp_path_factory.mktemp("foreign"))


@pytest.fixture
def sessions() -> Iterator[Callable[[dict[str, Any]], zenoh.Session]]:
    """Open Zenoh sessions from config dicts; all are closed at the end of the test."""
    opened: list[zenoh.Session] = []

    def open_session(conf: dict[str, Any]) -> zenoh.Session:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        opened.append(session)
        return session

    yield open_session
    for s in reversed(opened):
        with contextlib.suppress(Exception):
            s.close()


class Received:
    """Thread-safe list of (key, payload) from a Zenoh callback."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._items.append((str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def items(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self._items)


def _wait_peers(session: zenoh.Session, n: int, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while len(list(session.info.peers_zid())) < n:
        assert time.monotonic() < deadline, f"{n} peers not connected after {timeout_s} s"
        time.sleep(0.05)


def _no_acl(conf: dict[str, Any]) -> dict[str, Any]:
    """A member that removed every restriction from its own config (the worst case)."""
    rogue = copy.deepcopy(conf)
    rogue.pop("access_control", None)
    return rogue


def _replies(session: zenoh.Session, key: str, payload: bytes) -> list[bytes]:
    out = []
    for reply in session.get(key, payload=payload, timeout=2.0):
        out.append(reply.ok.payload.to_bytes() if reply.ok is not None else b"ERR")
    return out


def test_unauthenticated_sessions_are_refused(
    team_certs: TeamCerts,
    foreign_certs: TeamCerts,
    sessions: Callable[[dict[str, Any]], zenoh.Session],
) -> None:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    confs = secure_team_configs(TEAM, team_certs, {"agent0": endpoint})
    agent0 = sessions(confs["agent0"])
    got = Received()
    keep = [agent0.declare_subscriber(f"{T}/reference", got)]

    # intruders, each trying to publish the reference
    no_cert = copy.deepcopy(confs["gs"])
    tls = no_cert["transport"]["link"]["tls"]
    for k in ("listen_private_key", "listen_certificate"):
        del tls[k]
    for k in ("connect_private_key", "connect_certificate"):
        del tls[k]
    tls["enable_mtls"] = False  # a plain TLS client: trusts the team CA, offers no certificate
    other_ca = secure_team_configs(TEAM, foreign_certs, {"agent0": endpoint})["gs"]
    # the team CA trusted, but a certificate of another CA with the gs common name
    wrong_issuer = copy.deepcopy(other_ca)
    wrong_issuer["transport"]["link"]["tls"]["root_ca_certificate"] = str(team_certs.ca_certificate)
    plain_tcp = {
        "mode": "peer",
        "listen": {"endpoints": []},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    intruders = {
        "no client certificate": no_cert,
        "another CA": other_ca,
        "certificate of another CA": wrong_issuer,
        "plain TCP": plain_tcp,
    }
    for name, conf in intruders.items():
        intruder = sessions(conf)
        time.sleep(1.0)  # Zenoh retries the connection meanwhile
        intruder.put(f"{T}/reference", name.encode())
        assert list(intruder.info.peers_zid()) == [], name
    assert list(agent0.info.peers_zid()) == []

    # control: the ground station's identity connects and is heard
    gs = sessions(confs["gs"])
    _wait_peers(gs, 1)
    deadline = time.monotonic() + WAIT_S
    while (f"{T}/reference", b"legit") not in got.items:
        gs.put(f"{T}/reference", b"legit")  # repeated until the subscription has propagated
        assert time.monotonic() < deadline, got.items
        time.sleep(0.1)
    assert {p for _, p in got.items} == {b"legit"}, got.items
    assert len(list(agent0.info.peers_zid())) == 1
    keep.clear()


def test_an_agent_identity_cannot_command_or_spoof_a_peer(
    team_certs: TeamCerts, sessions: Callable[[dict[str, Any]], zenoh.Session]
) -> None:
    endpoints = {m: f"tls/127.0.0.1:{free_port()}" for m in ("agent0", "agent1", "gs")}
    confs = secure_team_configs(TEAM, team_certs, endpoints)
    agent0 = sessions(confs["agent0"])
    gs = sessions(confs["gs"])
    rogue = sessions(_no_acl(confs["agent1"]))
    for s in (agent0, gs, rogue):
        _wait_peers(s, 2)

    # agent 0: what the onboard service declares (its role), recording everything
    keep: list[Any] = []  # zenoh-python undeclares a token when its object is dropped
    at_agent0 = Received()
    keep.append(agent0.declare_subscriber(f"{T}/agent/*/status", at_agent0))
    keep.append(agent0.declare_subscriber(f"{T}/reference", at_agent0))
    commands: list[bytes] = []

    def on_cmd(query: zenoh.Query) -> None:
        commands.append(b"" if query.payload is None else query.payload.to_bytes())
        query.reply(f"{T}/agent/0/cmd", b"ack from agent0")

    keep.append(agent0.declare_queryable(f"{T}/agent/0/cmd", on_cmd))
    keep.append(agent0.liveliness().declare_token(f"{T}/alive/agent/0"))
    # the ground station watches statuses and presence
    at_gs = Received()
    keep.append(gs.declare_subscriber(f"{T}/**", at_gs))
    alive: list[tuple[str, bool]] = []

    def on_alive(sample: zenoh.Sample) -> None:
        alive.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    keep.append(gs.liveliness().declare_subscriber(f"{T}/alive/**", on_alive, history=True))
    # the rogue agent-1 identity: a fake queryable and a token in agent 0's name
    keep.append(
        rogue.declare_queryable(
            f"{T}/agent/0/cmd", lambda q: q.reply(f"{T}/agent/0/cmd", b"fake ack from agent1")
        )
    )
    keep.append(rogue.liveliness().declare_token(f"{T}/alive/agent/0"))
    keep.append(rogue.liveliness().declare_token(f"{T}/alive/agent/1"))
    time.sleep(0.5)  # declarations propagate

    # publications: spoofed ones first, then one the rogue may make on the same link
    rogue.put(f"{T}/agent/0/status", b"spoofed status")
    rogue.put(f"{T}/agent/0/consensus", b"spoofed consensus")
    rogue.put(f"{T}/reference", b"spoofed reference")
    own = (f"{T}/agent/1/status", b"agent1 status")
    deadline = time.monotonic() + WAIT_S
    while own not in at_agent0.items or own not in at_gs.items:
        assert time.monotonic() < deadline, (at_agent0.items, at_gs.items)
        rogue.put(*own)
        time.sleep(0.1)
    assert {k for k, _ in at_agent0.items} == {own[0]}, at_agent0.items
    assert {k for k, _ in at_gs.items} == {own[0]}, at_gs.items

    # commands: agent 0 never sees the rogue's query (the rogue hears only its own fake)
    assert _replies(rogue, f"{T}/agent/0/cmd", b"land") == [b"fake ack from agent1"]
    assert commands == []
    # the ground station's command reaches agent 0, and only agent 0 answers it
    assert _replies(gs, f"{T}/agent/0/cmd", b"arm") == [b"ack from agent0"]
    assert commands == [b"arm"]

    # presence: the ground station sees agent 0's token and the rogue's own, once each
    expected = [(f"{T}/alive/agent/0", True), (f"{T}/alive/agent/1", True)]
    deadline = time.monotonic() + WAIT_S
    while sorted(alive) != expected:
        assert time.monotonic() < deadline, alive
        time.sleep(0.05)

    # the ground station may publish the reference; agent 0 receives it
    ref = (f"{T}/reference", b"reference from gs")
    deadline = time.monotonic() + WAIT_S
    while ref not in at_agent0.items:
        assert time.monotonic() < deadline, at_agent0.items
        gs.put(*ref)
        time.sleep(0.1)
    assert not any(p.startswith(b"spoofed") for _, p in at_agent0.items + at_gs.items)
    assert sorted(alive) == expected
    keep.clear()


def test_the_mocap_identity_may_publish_poses_and_nothing_else(
    team_certs: TeamCerts, sessions: Callable[[dict[str, Any]], zenoh.Session]
) -> None:
    """The MoCap bridge's identity, even with its own restrictions removed: its poses
    and status reach an agent and the ground station; a reference, an agent's status
    or ground truth in its name reach nobody."""
    endpoints = {m: f"tls/127.0.0.1:{free_port()}" for m in ("agent0", "gs", "mocap")}
    confs = secure_team_configs(TEAM, team_certs, endpoints)
    agent0 = sessions(confs["agent0"])
    gs = sessions(confs["gs"])
    bridge = sessions(_no_acl(confs["mocap"]))
    for s in (agent0, gs, bridge):
        _wait_peers(s, 2)
    keep: list[Any] = []
    at_agent0, at_gs = Received(), Received()
    for sub in ("mocap/**", "agent/*/status", "reference"):
        keep.append(agent0.declare_subscriber(f"{T}/{sub}", at_agent0))
    keep.append(gs.declare_subscriber(f"{T}/**", at_gs))
    time.sleep(0.5)  # declarations propagate

    bridge.put(f"{T}/reference", b"spoofed reference")
    bridge.put(f"{T}/agent/0/status", b"spoofed status")
    bridge.put(f"{T}/sim/truth", b"spoofed truth")
    pose, status = (f"{T}/mocap/load", b"pose"), (f"{T}/mocap_status", b"status")
    deadline = time.monotonic() + WAIT_S
    while pose not in at_agent0.items or status not in at_gs.items:
        assert time.monotonic() < deadline, (at_agent0.items, at_gs.items)
        bridge.put(*pose)
        bridge.put(*status)
        time.sleep(0.1)
    assert {k for k, _ in at_agent0.items} == {pose[0]}, at_agent0.items
    assert {k for k, _ in at_gs.items} == {pose[0], status[0]}, at_gs.items
    keep.clear()


def _issue(certs: TeamCerts, cn: str, out: Path) -> tuple[Path, Path]:
    """A key and certificate for ``cn`` signed by the team's CA (client auth)."""
    ca = _cert(certs.ca_certificate)
    ca_key = serialization.load_pem_private_key(certs.ca_key.read_bytes(), password=None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    key_path, cert_path = out / f"{cn}.key", out / f"{cn}.pem"
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return key_path, cert_path


def test_an_identity_that_names_no_member_may_do_nothing(
    team_certs: TeamCerts,
    tmp_path: Path,
    sessions: Callable[[dict[str, Any]], zenoh.Session],
) -> None:
    """The team's CA, but the name of another team's ground station: TLS passes, ACL denies."""
    key_path, cert_path = _issue(team_certs, "flycrane-hex6-gs", tmp_path)
    endpoints = {"agent0": f"tls/127.0.0.1:{free_port()}"}
    confs = secure_team_configs(TEAM, team_certs, endpoints)
    agent0 = sessions(confs["agent0"])
    got = Received()
    keep = [
        agent0.declare_subscriber(f"{T}/reference", got),
        agent0.declare_queryable(f"{T}/agent/0/cmd", lambda q: q.reply(f"{T}/agent/0/cmd", b"ack")),
    ]
    foreign = _no_acl(confs["gs"])
    tls = foreign["transport"]["link"]["tls"]
    tls["listen_certificate"] = tls["connect_certificate"] = str(cert_path)
    tls["listen_private_key"] = tls["connect_private_key"] = str(key_path)
    intruder = sessions(foreign)
    _wait_peers(intruder, 1)  # TLS accepts it: the CA is right ...
    time.sleep(0.5)
    for _ in range(5):
        intruder.put(f"{T}/reference", b"foreign")
        time.sleep(0.1)
    assert _replies(intruder, f"{T}/agent/0/cmd", b"arm") == []  # ... the ACL does not
    # control: the real ground station on the same listener is heard
    gs = sessions(confs["gs"])
    _wait_peers(agent0, 2)
    deadline = time.monotonic() + WAIT_S
    while (f"{T}/reference", b"gs") not in got.items:
        assert time.monotonic() < deadline, got.items
        gs.put(f"{T}/reference", b"gs")
        time.sleep(0.1)
    assert (f"{T}/reference", b"foreign") not in got.items
    assert _replies(gs, f"{T}/agent/0/cmd", b"arm") == [b"ack"]
    keep.clear()


# -- team hash (docs/design.md §6): a misconfigured peer is rejected, with an alert -----------


def test_a_peer_with_another_layout_is_rejected_with_an_alert() -> None:
    """Agent 1 configured with H = 10: its consensus is dropped, counted and reported."""
    cfg = team(3)
    misconfigured = team(3, horizon_steps=10)
    ours, theirs = codec.team_hash(cfg), codec.team_hash(misconfigured)
    assert ours != theirs

    async def body() -> None:
        net = MemoryNetwork()
        clock = ManualClock(1_800_000_000.0)
        service = OnboardService(cfg, 0, KinematicVehicle(np.zeros(3), clock), net.bus("a0"), clock)
        service.start_io()
        peer = net.bus("agent1")
        key = keys.consensus_key(cfg.name, 1)
        c = cfg.controller

        def status() -> messages.AgentStatus:
            return messages.AgentStatus.from_json(service.status(clock.time()))

        def layout_alerts(s: messages.AgentStatus) -> list[str]:
            return [a for a in s.alerts if a.startswith("layout_mismatch")]

        try:
            z = np.zeros((c.horizon_steps, c.n_z))
            good = codec.ConsensusMessage(1, ours, 1, 0, False, clock.time(), z)
            peer.publish(key, codec.encode_consensus(good))
            await asyncio.sleep(0.05)
            s = status()
            assert s.rejected_messages["layout_mismatch"] == 0 and layout_alerts(s) == []

            z10 = np.zeros((10, misconfigured.controller.n_z))
            bad = codec.ConsensusMessage(1, theirs, 2, 0, False, clock.time(), z10)
            peer.publish(key, codec.encode_consensus(bad))
            await asyncio.sleep(0.05)
            s = status()
            assert s.rejected_messages["layout_mismatch"] == 1, s.rejected_messages
            assert s.rejected_messages["size"] == 0 and s.rejected_messages["shape"] == 0
            (alert,) = layout_alerts(s)
            assert "agent 1" in alert and f"{theirs:#018x}" in alert and f"{ours:#018x}" in alert
            # the alert stays while the peer keeps sending, then clears; the count stays
            clock.t_s += LAYOUT_ALERT_S - 0.5
            assert len(layout_alerts(status())) == 1
            clock.t_s += 1.0
            s = status()
            assert layout_alerts(s) == [] and s.rejected_messages["layout_mismatch"] == 1
        finally:
            service.stop_io()

    asyncio.run(body())


# -- the whole stack, secure ---------------------------------------------------------


def test_secure_stack_hovers_and_a_rogue_agent_cannot_command_or_spoof(tmp_path: Path) -> None:
    """``Stack(secure=True)``: hover with consensus flowing; an agent-1 identity without
    an ACL of its own can neither command agent 0 nor inject into agent 0's keys, and
    its wrongly configured consensus (another team hash) raises the alert."""
    with Stack(TEAM_FILE, tmp_path, onboard_args=("--no-compile",), secure=True) as stack:
        try:
            asyncio.run(_secure_stack_body(stack))
        except BaseException:
            print(stack.logs())
            raise


async def _secure_stack_body(stack: Stack) -> None:
    team_cfg = stack.team
    name = team_cfg.name
    for conf_path in stack.zenoh_configs.values():
        conf = json.loads(conf_path.read_text())
        assert all(e.startswith("tls/") for e in conf["listen"]["endpoints"])
        assert conf["access_control"]["default_permission"] == "deny"
    async with (  # the heartbeat crosses the ACL too (the gs may put gs/heartbeat)
        ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus,
        heartbeat(bus, team_cfg, "test"),
    ):
        obs = Observer(bus, team_cfg)
        await obs.wait_modes({"IDLE"}, 120.0, "start-up")
        await gs_flight.launch(bus, obs.watch)
        before = dict(obs.status)
        for _ in range(600):  # until every agent has ticked 30 times (a bound on the wait)
            if all(s.tick - before[i].tick >= 30 for i, s in obs.status.items()):
                break
            await asyncio.sleep(0.1)
        for i, s in obs.status.items():
            ticks = s.tick - before[i].tick
            misses = s.deadline_misses - before[i].deadline_misses
            # consensus blocked by the ACL would miss every one of the K iterations of every
            # tick; a busy machine misses some (how many is a benchmark figure)
            assert ticks >= 30 and misses < ticks * team_cfg.controller.admm_iterations, (
                i,
                ticks,
                misses,
            )

        rogue_conf = _no_acl(json.loads(stack.zenoh_configs["agent1"].read_text()))
        rogue_conf["listen"]["endpoints"] = []  # the real agent 1 listens there
        async with ZenohBus.open(zenoh.Config.from_json5(json.dumps(rogue_conf))) as rogue:
            _wait_peers(rogue.session, 5)
            await asyncio.sleep(1.0)
            answers = await commands.send_command(rogue, team_cfg, "land", timeout_s=2.0)
            # the ACL hides the agents' command queryables from it: nobody is commanded
            assert [a.agent_id for a in answers] == list(range(team_cfg.n_robots))
            assert all(not a.ok and a.reply is None for a in answers), [a.line() for a in answers]
            # garbage in agent 0's name (refused by the ACL), then in its own (let through,
            # then dropped by the decoders): agent 2 counts exactly one malformed message
            rogue.publish(keys.consensus_key(name, 0), b"\x00spoofed")
            rogue.publish(keys.consensus_key(name, 1), b"\x00garbage")
            await _until(lambda: obs.status[2].rejected_messages["size"] >= 1, "garbage seen")
            await asyncio.sleep(0.5)
            assert obs.status[2].rejected_messages["size"] == 1, obs.status[2].rejected_messages
            assert obs.status[1].rejected_messages["size"] == 0, obs.status[1].rejected_messages
            # a misconfigured agent 1 (another layout): rejected by its neighbours, with an alert
            z = np.zeros((10, team_cfg.controller.n_z))
            other = codec.team_hash(team(3, horizon_steps=10))
            for k in range(10):
                msg = codec.ConsensusMessage(1, other, 10**9 + k, 0, False, time.time(), z)
                rogue.publish(keys.consensus_key(name, 1), codec.encode_consensus(msg))
                await asyncio.sleep(0.05)
            for i in (0, 2):
                await _until(
                    lambda i=i: any(  # type: ignore[misc]
                        a.startswith("layout_mismatch: agent 1") for a in obs.status[i].alerts
                    ),
                    f"layout alert at agent {i}",
                )
                assert obs.status[i].rejected_messages["layout_mismatch"] >= 1
        assert set(obs.modes().values()) == {"HOVER"}, obs.modes()


async def _until(pred: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        await asyncio.sleep(0.05)
