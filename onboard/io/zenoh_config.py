"""Zenoh session configuration (docs/design.md §6, "Security").

Sources, nothing in between:

- :func:`local_config` — what every flycrane process uses without
  ``--zenoh-config``: one machine, loopback only. The simulator listens on
  :data:`LOCAL_HUB` (``tcp/127.0.0.1:7447``); every other process (onboard
  services, ground-station commands) listens on a free loopback port and
  connects to the hub, and Zenoh's gossip then links every pair directly (a
  link between two agents outlives the hub). Multicast scouting is off, so
  nothing leaves the machine. A process started before the hub keeps trying
  to reach it. A real team's configs come from ``flycrane-gs certs``;
- :func:`load_config` — a JSON5 file passed through unchanged (mode, endpoints,
  TLS, access control are the operator's business, not ours);
- :func:`loopback_config` — what SITL and the tests use: a peer with explicit
  endpoints and multicast scouting off, so that nothing leaves the machine and
  no session finds a stranger on the LAN;
- :func:`secure_peer_config` — the same kind of peer over mutual TLS with the
  team's access control (below), as a JSON-ready ``dict`` to write into a
  member's JSON5 file (``flycrane-gs certs --endpoint`` and
  ``sitl.testbed.stack.Stack(secure=True)`` do).

:func:`free_tcp_endpoint` hands tests a loopback TCP endpoint that was free a
moment ago (the usual bind-to-port-0 race applies; it is only for tests).

Secure peers
------------
Every member of a team — ``agent0`` … ``agent<N-1>``, ``gs`` (ground station
and its tools), ``mocap`` (the MoCap bridge, ``flycrane-gs mocap``) and ``sitl``
(the simulator, which stands in for the MoCap system and its bridge) — has a key
and a certificate from the team's CA (:mod:`groundstation.certs`) with the common
name ``flycrane-<team>-<member>``. A secure peer

- speaks TLS only (``transport/link/protocols = ["tls"]``, ``tls/`` locators),
  with ``enable_mtls``: a session without a certificate of the team's CA is
  refused during the handshake, in both directions (the same identity serves
  as listener and as connector), and with ``verify_name_on_connect`` the
  listener's certificate must name the host connected to;
- enables Zenoh's ``access_control`` with ``default_permission = "deny"``: one
  ACL *subject* per member (``cert_common_names``), and rules that let each
  remote member send only what its role allows (``ingress``) and let this
  member send only what its own role allows (``egress``). A session whose
  certificate names no member of the team (another team, say) matches no
  subject and may do nothing at all.

Roles (keys under ``flycrane/<team>/``; "—" is nothing; :data:`ROLES`). The
``mocap`` member (the MoCap bridge) may only ``put`` ``mocap/**`` and
``mocap_status``; ``sitl`` (the simulator, in the bridge's place) may ``put``
those and ``sim/truth``; neither may do anything else. The others:

================================= ====================== ================
Zenoh ACL message                 agent i                gs
================================= ====================== ================
``put``                           ``agent/<i>/**``       ``reference``,
                                                         ``gs/heartbeat``
``declare_subscriber``            ``mocap/**``,          ``**``
                                  ``agent/*/consensus``,
                                  ``agent/*/status``,
                                  ``reference``,
                                  ``gs/heartbeat``
``query``                         —                      ``agent/*/cmd``
``declare_queryable``             ``agent/<i>/cmd``      —
``reply``                         ``agent/<i>/cmd``      —
``liveliness_token``              ``alive/agent/<i>``    —
``declare_liveliness_subscriber`` —                      ``alive/**``
``liveliness_query``              —                      ``alive/**``
================================= ====================== ================

So only the ground station may command (query ``agent/<i>/cmd``), announce
the reference or beat the ground-station heartbeat, only agent i may publish
its consensus, status and plan, answer its commands and hold its presence
token, only the MoCap bridge (or the simulator in its place) may publish poses,
and only the simulator ground truth. Enforcement is on the receiving side (each
member's ingress rules), so a member running a modified config still cannot
command or spoof a peer; Zenoh drops a refused message without telling either
application. ``delete`` is allowed to nobody. Zenoh reads the ACL once, at
session start. Presence tokens are not secret: every member learns which tokens
exist (only agent i's own ``alive/agent/<i>`` is accepted from it).

Zenoh 1.10 specifics (checked by experiment, ``tests/system/test_security.py``):
the listener verifies client certificates against ``root_ca_certificate``
only, but the *connecting* side also trusts the public WebPKI roots built into
``zenoh-link-tls``; a listener with a public certificate would still match no
ACL subject and so receive and send nothing. A Python liveliness token is
undeclared when its object is garbage-collected.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

logger = logging.getLogger(__name__)

__all__ = [
    "LOCAL_HUB",
    "ROLES",
    "TlsIdentity",
    "ZenohConfigError",
    "free_tcp_endpoint",
    "load_config",
    "local_config",
    "loopback_config",
    "member_common_name",
    "peer_config",
    "secure_peer_config",
    "team_access_control",
    "team_members",
]


class ZenohConfigError(ValueError):
    """A Zenoh configuration that cannot be read or that Zenoh refuses; names the source."""

    def __init__(self, source: str, reason: str) -> None:
        super().__init__(f"{source}: {reason}")
        self.source = source
        self.reason = reason


def peer_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    gossip_autoconnect: bool = True,
    open_timeout_ms: int | None = None,
) -> dict[str, Any]:
    """A peer's config as a JSON-ready dict: exactly these endpoints, multicast
    scouting off (the one builder of every peer config the project writes).

    ``listen`` empty means *no* listener at all (Zenoh's peer default would be
    every interface on a random port). Endpoints are Zenoh locators such as
    ``tcp/127.0.0.1:7447``. Without ``gossip_autoconnect`` the peers still gossip
    (with gossip off, Zenoh 1.10 peers in a mesh of more than two lose data:
    "cannot de-duplicate data traversing region gateways") but make no link
    the caller did not list. ``open_timeout_ms`` retries a transport open whose
    first datagram went nowhere after that long (UDP; Zenoh's default is 10 s).
    """
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ZenohConfigError("peer_config", f"not a Zenoh locator: {endpoint!r}")
    scouting: dict[str, Any] = {"multicast": {"enabled": False}}
    if not gossip_autoconnect:
        scouting["gossip"] = {"enabled": True, "autoconnect": {"peer": [], "router": []}}
    conf: dict[str, Any] = {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": scouting,
    }
    if open_timeout_ms is not None:
        conf["transport"] = {"unicast": {"open_timeout": int(open_timeout_ms)}}
    return conf


def loopback_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
    """:func:`peer_config` as a ``zenoh.Config`` (in-process sessions, tests)."""
    return zenoh.Config.from_json5(json.dumps(peer_config(listen, connect)))


#: The default rendezvous on one machine: the simulator listens here (:func:`local_config`).
LOCAL_HUB = "tcp/127.0.0.1:7447"


def local_config(*, hub: bool = False) -> zenoh.Config:
    """The default session of every flycrane process on one machine (module docstring).

    ``hub``: listen on :data:`LOCAL_HUB` (the simulator); otherwise listen on a
    free loopback port and connect to it.
    """
    if hub:
        return loopback_config(listen=[LOCAL_HUB])
    return loopback_config(listen=["tcp/127.0.0.1:0"], connect=[LOCAL_HUB])


def config_or_local(path: str | os.PathLike[str] | None, *, hub: bool = False) -> zenoh.Config:
    """:func:`load_config` of ``path`` when one is given, else :func:`local_config`."""
    return load_config(path) if path else local_config(hub=hub)


def load_config(path: str | os.PathLike[str]) -> zenoh.Config:
    """The ``zenoh.Config`` in the JSON5 file ``path``, passed through unchanged.

    Raises :class:`ZenohConfigError` (a ``ValueError``) naming the file when it
    cannot be read or Zenoh rejects its content.
    """
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise ZenohConfigError(name, f"cannot read Zenoh config: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ZenohConfigError(name, f"Zenoh config is not UTF-8 text: {exc}") from exc
    try:
        conf = zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh.ZError, or a binding-level ValueError
        raise ZenohConfigError(name, f"invalid Zenoh config: {exc}") from exc
    logger.info("Zenoh config loaded from %s", name)
    return conf


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that is free right now (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = int(s.getsockname()[1])
    return f"tcp/{host}:{port}"


# -- secure peers (mutual TLS + access control) --------------------------------------

#: What each role may send, by Zenoh ACL message name: key expressions relative to
#: ``flycrane/<team>/``, ``{i}`` being the agent's index (see the module docstring).
ROLES: Mapping[str, Mapping[str, tuple[str, ...]]] = {
    "agent": {
        "put": ("agent/{i}/**",),
        "declare_subscriber": (
            "mocap/**",
            "agent/*/consensus",
            "agent/*/status",
            "reference",
            "gs/heartbeat",
        ),
        "declare_queryable": ("agent/{i}/cmd",),
        "reply": ("agent/{i}/cmd",),
        "liveliness_token": ("alive/agent/{i}",),
    },
    "gs": {
        "put": ("reference", "gs/heartbeat"),
        "declare_subscriber": ("**",),
        "query": ("agent/*/cmd",),
        "declare_liveliness_subscriber": ("alive/**",),
        "liveliness_query": ("alive/**",),
    },
    "mocap": {
        "put": ("mocap/**", "mocap_status"),
    },
    "sitl": {
        "put": ("mocap/**", "mocap_status", "sim/truth"),
    },
}

_TEAM_RE = re.compile(r"[A-Za-z0-9_-]+")
_AGENT_RE = re.compile(r"agent(0|[1-9][0-9]*)")


def member_common_name(team_name: str, member: str) -> str:
    """Certificate common name of ``member`` of ``team_name``: ``flycrane-<team>-<member>``."""
    return f"flycrane-{team_name}-{member}"


def team_members(n_robots: int) -> list[str]:
    """``agent0`` … ``agent<n-1>``, ``gs``, ``mocap``, ``sitl``."""
    return [*(f"agent{i}" for i in range(n_robots)), "gs", "mocap", "sitl"]


def _member_role(member: str, n_robots: int) -> tuple[str, dict[str, str]]:
    if member in ("gs", "mocap", "sitl"):
        return member, {}
    m = _AGENT_RE.fullmatch(member)
    if m is None or int(m.group(1)) >= n_robots:
        raise ZenohConfigError(
            "secure_peer_config",
            f"member: expected one of {', '.join(team_members(n_robots))}, got {member!r}",
        )
    return "agent", {"i": m.group(1)}


def _role_keys(team_name: str, member: str, n_robots: int) -> dict[str, list[str]]:
    role, fields = _member_role(member, n_robots)
    return {
        message: [f"flycrane/{team_name}/{k.format(**fields)}" for k in keys]
        for message, keys in ROLES[role].items()
    }


def team_access_control(team_name: str, n_robots: int, member: str) -> dict[str, Any]:
    """The ``access_control`` block of ``member``'s config (roles in the module docstring).

    Subjects are the team's members, matched on their certificate common name.
    Ingress: each remote member may send what its role allows. Egress: this
    member sends only what its own role allows. Everything else is denied.
    """
    if not isinstance(team_name, str) or not _TEAM_RE.fullmatch(team_name):
        raise ZenohConfigError(
            "secure_peer_config", f"team name must be letters, digits, '_' or '-': {team_name!r}"
        )
    if isinstance(n_robots, bool) or not isinstance(n_robots, int) or n_robots < 1:
        raise ZenohConfigError("secure_peer_config", f"n_robots: must be >= 1, got {n_robots!r}")
    own = _role_keys(team_name, member, n_robots)
    members = team_members(n_robots)
    rules: list[dict[str, Any]] = [
        {
            "id": f"egress {member} {message}",
            "permission": "allow",
            "flows": ["egress"],
            "messages": [message],
            "key_exprs": keys,
        }
        for message, keys in own.items()
    ]
    policies: list[dict[str, Any]] = []
    for other in members:
        ids = [f"egress {member} {message}" for message in own]
        for message, keys in _role_keys(team_name, other, n_robots).items():
            rule_id = f"ingress {other} {message}"
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": [message],
                    "key_exprs": keys,
                }
            )
            ids.append(rule_id)
        policies.append({"id": f"from {other}", "subjects": [other], "rules": ids})
    subjects = [
        {"id": other, "cert_common_names": [member_common_name(team_name, other)]}
        for other in members
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class TlsIdentity:
    """One member's TLS files: the team CA certificate, its own key and certificate (PEM)."""

    ca_certificate: str
    private_key: str
    certificate: str


def secure_peer_config(
    team_name: str,
    n_robots: int,
    member: str,
    identity: TlsIdentity,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    verify_name_on_connect: bool = True,
) -> dict[str, Any]:
    """A peer over mutual TLS with the team's access control, as a JSON-ready dict.

    ``listen`` / ``connect`` are ``tls/<host>:<port>`` locators (peers route only
    their own traffic: give every other member's listener in ``connect``);
    multicast scouting is off. ``identity`` paths are written as given (make
    them absolute). Raises :class:`ZenohConfigError` naming the bad argument.
    """
    for name, endpoints in (("listen", listen), ("connect", connect)):
        for endpoint in endpoints:
            if not isinstance(endpoint, str) or not endpoint.startswith("tls/"):
                raise ZenohConfigError(
                    "secure_peer_config", f"{name}: not a tls/ locator: {endpoint!r}"
                )
    for field_name in ("ca_certificate", "private_key", "certificate"):
        value = getattr(identity, field_name)
        if not isinstance(value, str) or not value:
            raise ZenohConfigError(
                "secure_peer_config", f"identity.{field_name}: expected a path, got {value!r}"
            )
    access_control = team_access_control(team_name, n_robots, member)
    tls = {
        "root_ca_certificate": identity.ca_certificate,
        "listen_private_key": identity.private_key,
        "listen_certificate": identity.certificate,
        "enable_mtls": True,
        "connect_private_key": identity.private_key,
        "connect_certificate": identity.certificate,
        "verify_name_on_connect": bool(verify_name_on_connect),
    }
    conf = peer_config(listen, connect)
    conf["transport"] = {"link": {"protocols": ["tls"], "tls": tls}}
    conf["access_control"] = access_control
    return conf
