"""Networked test hosts: one Linux network namespace per companion computer.

:class:`TestNet` builds, for a team of N drones,

- a **harness** namespace ``fc<uniq>-h`` holding two bridges: ``brz`` carries
  the Zenoh traffic (the team's Wi-Fi), ``brm`` the MAVLink links (the wires
  from each companion computer to its autopilot). The simulator, the ground
  station and the delay relay (:mod:`sitl.testbed.relay`) run in this namespace;
- one namespace ``fc<uniq>-a<i>`` per drone (``flycrane-onboard`` runs there
  with ``ip netns exec``), with a veth ``z0`` on ``brz`` and a separate veth
  ``m0`` on ``brm``: the MAVLink link stays clean whatever the Zenoh link
  suffers, as on a real drone.

Addresses: a private /24 per bridge, ``10.<x>.<y>.0`` and ``10.<x>.<y+1>.0``
with (x, y) drawn at random and different from every IPv4 network of the
calling namespace; agent i is ``.i+1``, the harness ``.254`` (simulator and
ground station) and, on the Zenoh bridge, ``.253`` (the relay). Only these
namespaces get addresses; the caller's namespace is not touched. Names carry
the creator's pid and a random tag, so parallel runs never collide, and
namespaces left by a run whose process died are removed by the next one
(:func:`remove_stale`).

Impairments (the kernel here has no ``netem``):

- **loss** — nftables in each agent namespace drops a share of what reaches
  the agent from its peers (``numgen random mod 10000 < P``, so each directed
  link loses P), :meth:`NetPlan.set_loss`. Every rule drops on the receiving
  side (input hook): dropped on output, a packet makes the sender's ``sendto``
  fail with EPERM, which no lossy radio does;
- **delay, jitter, reordering** — with ``via_relay`` agents reach each other
  only through the relay (:meth:`NetPlan.relay_routes`; nftables drops any
  direct agent-to-agent packet, so nothing can bypass it), which impairs both
  directions. Without it they talk directly over the bridge: the relay is a
  userspace hop that costs time on a busy machine, so rows that need no delay
  do without it;
- **MAVLink cut** — nftables drops everything agent i and the simulator send
  each other on the MAVLink bridge, :meth:`NetPlan.cut_mavlink`.

Zenoh (:meth:`NetPlan.zenoh_configs`): agents talk to the simulator and the
ground station over TCP (clean), and to each neighbour over UDP through the
relay (see :mod:`sitl.testbed.relay` for why UDP); multicast scouting and gossip
autoconnect are off, so every link is one the harness made (and nftables
drops any direct agent-to-agent packet: peer traffic cannot bypass the
relay). Everything is removed on exit, also on failure: deleting a namespace
deletes its veths, bridges and nftables tables, and any process still running
inside is killed first.

Needs root, ``ip`` (iproute2) and ``nft`` (nftables); :func:`unavailable_reason`
says why not when they are missing.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import random
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from onboard.io.zenoh_config import peer_config
from sitl.testbed.lifecycle import StartStop

#: Namespace names: ``fc<pid>x<tag>-h`` / ``fc<pid>x<tag>-a<i>``.
NAME_RE = re.compile(r"^fc(?P<pid>\d+)x(?P<tag>[0-9a-f]{4})-(?:h|a\d+)$")
NFT_TABLE = "flycrane"
#: UDP ports: Zenoh peer listener of each agent, and the relay's first route.
PEER_PORT = 7448
CLEAN_PORT = 7447
HUB_SITL_PORT = 7450
HUB_GS_PORT = 7451
RELAY_BASE_PORT = 7600
#: Zenoh's transport open timeout on the test hosts [ms].
OPEN_TIMEOUT_MS = 2000


class NetnsError(RuntimeError):
    """A namespace, link or rule could not be made (the command and its output)."""


def _run(argv: Sequence[str], *, input_text: str | None = None, check: bool = True) -> str:
    proc = subprocess.run(
        list(argv), input=input_text, capture_output=True, text=True, timeout=30, check=False
    )
    if check and proc.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: exit {proc.returncode}: {proc.stderr.strip()}")
    return proc.stdout


def unavailable_reason() -> str | None:
    """Why :class:`TestNet` cannot run here (None when it can): root, iproute2, nftables."""
    if os.geteuid() != 0:
        return f"network namespaces need root (running as uid {os.geteuid()})"
    for tool, package in (("ip", "iproute2"), ("nft", "nftables")):
        if shutil.which(tool) is None:
            return f"{tool!r} not found (install {package})"
    probe = f"fc{os.getpid()}x{random.randrange(1 << 16):04x}-h"
    try:
        _run(["ip", "netns", "add", probe])
    except (NetnsError, OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot create a network namespace: {exc}"
    try:
        _run(["ip", "-n", probe, "link", "add", "probe0", "type", "veth", "peer", "probe1"])
        _run(["ip", "netns", "exec", probe, "nft", "add", "table", "inet", NFT_TABLE])
    except NetnsError as exc:
        return f"veth or nftables unusable in a namespace: {exc}"
    finally:
        _run(["ip", "netns", "del", probe], check=False)
    return None


def list_namespaces() -> list[str]:
    out = _run(["ip", "netns", "list"], check=False)
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete namespaces of this module whose creating process no longer exists."""
    removed = []
    for name in list_namespaces():
        m = NAME_RE.match(name)
        if m and not _pid_alive(int(m["pid"])):
            _kill_inside(name)
            _run(["ip", "netns", "del", name], check=False)
            removed.append(name)
    return removed


def _kill_inside(ns: str) -> None:
    """SIGKILL what still runs in namespace ``ns`` (processes the harness started)."""
    out = _run(["ip", "netns", "pids", ns], check=False)
    for pid in (int(p) for p in out.split() if p.isdigit()):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def _used_networks() -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
    out = _run(["ip", "-4", "-o", "addr", "show"], check=False)
    nets = []
    for m in re.finditer(r"inet (\d+\.\d+\.\d+\.\d+/\d+)", out):
        nets.append(ipaddress.ip_interface(m[1]).network)
    return nets


def pick_subnets(rng: random.Random | None = None) -> tuple[str, str]:
    """Two /24 prefixes ``10.x.y`` and ``10.x.y+1`` that overlap no network in use here."""
    rng = rng or random.Random()
    used = _used_networks()
    for _ in range(1000):
        x, y = rng.randrange(1, 255), rng.randrange(0, 254, 2)
        nets = [ipaddress.ip_network(f"10.{x}.{y + k}.0/24") for k in (0, 1)]
        if not any(n.overlaps(u) for n in nets for u in used):
            return f"10.{x}.{y}", f"10.{x}.{y + 1}"
    raise NetnsError("no free 10.x.y.0/24 pair found")


@dataclass(frozen=True)
class NetPlan:
    """Names and addresses of one :class:`TestNet` (JSON-serialisable, for child processes)."""

    tag: str
    n_agents: int
    zenoh_prefix: str
    mavlink_prefix: str
    #: Graph edges (i < j) whose agents talk to each other.
    edges: tuple[tuple[int, int], ...]
    #: Peers talk through the relay (delay, jitter, reordering); else directly over
    #: the bridge (loss only), without the relay's extra hop.
    via_relay: bool = True

    @property
    def harness(self) -> str:
        return f"fc{self.tag}-h"

    def agent_ns(self, i: int) -> str:
        return f"fc{self.tag}-a{i}"

    @property
    def namespaces(self) -> list[str]:
        return [self.harness, *(self.agent_ns(i) for i in range(self.n_agents))]

    def agent_ip(self, i: int) -> str:
        return f"{self.zenoh_prefix}.{i + 1}"

    @property
    def hub_ip(self) -> str:
        return f"{self.zenoh_prefix}.254"

    @property
    def relay_ip(self) -> str:
        return f"{self.zenoh_prefix}.253"

    def mavlink_ip(self, i: int) -> str:
        return f"{self.mavlink_prefix}.{i + 1}"

    @property
    def mavlink_hub_ip(self) -> str:
        return f"{self.mavlink_prefix}.254"

    def relay_port(self, i: int, j: int) -> int:
        """Relay port on which agent i reaches agent j (edge index order)."""
        return RELAY_BASE_PORT + self.edges.index((min(i, j), max(i, j)))

    def peer_endpoint(self, i: int, j: int) -> str:
        """Where agent i connects to reach agent j's peer listener."""
        if self.via_relay:
            return f"udp/{self.relay_ip}:{self.relay_port(i, j)}"
        return f"udp/{self.agent_ip(j)}:{PEER_PORT}"

    def peer_sources(self, i: int) -> list[str]:
        """Source addresses of what reaches agent i from its peers."""
        if self.via_relay:
            return [self.relay_ip]
        return [self.agent_ip(j) for j in range(self.n_agents) if j != i]

    def relay_routes(self) -> list[str]:
        """``--route`` arguments of :mod:`sitl.testbed.relay`: edge (i, j), i reaches j's port."""
        return [
            f"{self.relay_ip}:{self.relay_port(i, j)}={self.agent_ip(j)}:{PEER_PORT}"
            for i, j in self.edges
        ]

    def zenoh_configs(self, names: Sequence[str]) -> dict[str, dict[str, object]]:
        """Peer configs for ``sitl``, ``agent<i>`` and ``gs`` (see the module docstring)."""
        hub_sitl = f"tcp/{self.hub_ip}:{HUB_SITL_PORT}"
        hub_gs = f"tcp/{self.hub_ip}:{HUB_GS_PORT}"
        configs: dict[str, dict[str, object]] = {}
        for name in names:
            if name == "sitl":
                listen, connect = [hub_sitl], []
            elif name == "gs":
                listen = [hub_gs]
                connect = [hub_sitl] + [
                    f"tcp/{self.agent_ip(i)}:{CLEAN_PORT}" for i in range(self.n_agents)
                ]
            else:
                i = int(name.removeprefix("agent"))
                listen = [
                    f"tcp/{self.agent_ip(i)}:{CLEAN_PORT}",
                    f"udp/{self.agent_ip(i)}:{PEER_PORT}",
                ]
                connect = [hub_sitl] + [self.peer_endpoint(i, j) for a, j in self.edges if a == i]
            # the harness makes every link (no autoconnect); a UDP open whose first
            # datagram went nowhere (the peer not up yet) is retried after OPEN_TIMEOUT_MS
            configs[name] = peer_config(
                listen, connect, gossip_autoconnect=False, open_timeout_ms=OPEN_TIMEOUT_MS
            )
        return configs

    def exec_prefix(self, name: str) -> list[str]:
        """argv prefix running member ``name`` in its namespace (agents; others: harness)."""
        if name.startswith("agent"):
            return ["ip", "netns", "exec", self.agent_ns(int(name.removeprefix("agent")))]
        return ["ip", "netns", "exec", self.harness]

    # -- the StackNetwork hook of sitl.testbed.stack ---------------------------------------
    def argv_prefix(self, name: str) -> list[str]:
        """Agents run in their namespace; the simulator where the caller runs (the harness)."""
        return self.exec_prefix(name) if name.startswith("agent") else []

    def mavlink_url(self, i: int, port: int) -> str:
        return f"udpin://{self.mavlink_ip(i)}:{port}"

    def sitl_args(self) -> list[str]:
        targets = ",".join(self.mavlink_ip(i) for i in range(self.n_agents))
        return ["--mavlink-bind", self.mavlink_hub_ip, "--mavlink-targets", targets]

    # -- impairments (usable from any namespace: they name theirs) --------------------------
    def set_loss(self, percent: float, agents: Iterable[int] | None = None) -> None:
        """Drop ``percent`` % of what each agent (or ``agents``) receives from its peers.

        Applied where the relay delivers, so each directed peer link loses that share.
        """
        if not 0.0 <= percent <= 100.0:
            raise ValueError(f"loss percent: must be in [0, 100], got {percent}")
        t = NFT_TABLE
        for i in range(self.n_agents) if agents is None else agents:
            src = f"ip saddr {{ {', '.join(self.peer_sources(i))} }}"
            rules = f"flush chain inet {t} peerloss\n"
            rules += f"add rule inet {t} peerloss {src} counter\n"
            threshold = round(percent * 100)  # in 1/10000
            if threshold >= 10000:
                rules += f"add rule inet {t} peerloss {src} counter drop\n"
            elif threshold > 0:
                rules += (
                    f"add rule inet {t} peerloss {src} numgen random mod 10000 < {threshold} "
                    "counter drop\n"
                )
            self.nft(i, rules)

    def cut_mavlink(self, i: int, cut: bool) -> None:
        """Drop (``cut``) or pass everything between agent i and its autopilot, both ways."""
        t = NFT_TABLE
        self.nft(
            i,
            f"flush chain inet {t} mavcut_in\n"
            + (f'add rule inet {t} mavcut_in iifname "m0" counter drop\n' if cut else ""),
        )
        # the harness side: what agent i sends to the simulator (one rule per cut agent)
        out = _run(
            [
                "ip",
                "netns",
                "exec",
                self.harness,
                "nft",
                "-a",
                "list",
                "chain",
                "inet",
                t,
                "mavcut_in",
            ]
        )
        for m in re.finditer(rf"ip saddr {re.escape(self.mavlink_ip(i))} .*# handle (\d+)", out):
            self.nft_harness(f"delete rule inet {t} mavcut_in handle {m[1]}\n")
        if cut:
            self.nft_harness(
                f"add rule inet {t} mavcut_in ip saddr {self.mavlink_ip(i)} counter drop\n"
            )

    def nft_harness(self, rules: str) -> None:
        """Apply an nft script in the harness namespace."""
        _run(["ip", "netns", "exec", self.harness, "nft", "-f", "-"], input_text=rules)

    def nft(self, i: int, rules: str) -> None:
        """Apply an nft script in agent i's namespace (atomically)."""
        _run(["ip", "netns", "exec", self.agent_ns(i), "nft", "-f", "-"], input_text=rules)

    def counters(self, i: int) -> dict[str, list[tuple[int, int]]]:
        """Per chain of agent i's table: (packets, bytes) of each rule with a counter."""
        out = _run(
            [
                "ip",
                "netns",
                "exec",
                self.agent_ns(i),
                "nft",
                "-j",
                "list",
                "table",
                "inet",
                NFT_TABLE,
            ]
        )
        result: dict[str, list[tuple[int, int]]] = {}
        for item in json.loads(out).get("nftables", []):
            rule = item.get("rule")
            if not rule:
                continue
            for expr in rule.get("expr", []):
                if "counter" in expr:
                    c = expr["counter"]
                    result.setdefault(rule["chain"], []).append(
                        (int(c["packets"]), int(c["bytes"]))
                    )
        return result

    def loss_counters(self, i: int) -> tuple[int, int]:
        """(packets agent i received from its peers, packets dropped) since the last set_loss."""
        rows = self.counters(i).get("peerloss", [])
        sent = rows[0][0] if rows else 0
        dropped = rows[1][0] if len(rows) > 1 else 0
        return sent, dropped

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> NetPlan:
        obj = json.loads(text)
        obj["edges"] = tuple(tuple(e) for e in obj["edges"])
        return cls(**obj)


def _agent_ruleset(plan: NetPlan, i: int) -> str:
    """Agent i's table. Every drop is on the receiving side (input hook): a packet
    dropped on output makes the sender's ``sendto`` fail with EPERM, which a lossy
    radio never does."""
    others = [plan.agent_ip(j) for j in range(plan.n_agents) if j != i]
    # through the relay, nothing may come from a peer directly
    direct = f"ip saddr {{ {', '.join(others)} }} counter drop" if others and plan.via_relay else ""
    t = NFT_TABLE
    return f"""
table inet {t} {{
  chain peerloss {{ }}
  chain mavcut_in {{ }}
  chain input {{
    type filter hook input priority 0; policy accept;
    {direct}
    jump peerloss
    jump mavcut_in
  }}
}}
"""


def _harness_ruleset() -> str:
    t = NFT_TABLE
    return f"""
table inet {t} {{
  chain mavcut_in {{ }}
  chain input {{
    type filter hook input priority 0; policy accept;
    jump mavcut_in
  }}
}}
"""


class TestNet(StartStop):
    """Context manager: the namespaces, bridges, veths and nftables tables of a :class:`NetPlan`."""

    __test__ = False  # not a pytest class

    def __init__(
        self,
        n_agents: int,
        edges: Iterable[tuple[int, int]] | None = None,
        *,
        via_relay: bool = True,
    ) -> None:
        if n_agents < 1 or n_agents > 200:
            raise ValueError(f"n_agents: must be in 1..200, got {n_agents}")
        if edges is None:
            edges = [(i, j) for i in range(n_agents) for j in range(i + 1, n_agents)]
        canon = tuple(sorted({(min(i, j), max(i, j)) for i, j in edges}))
        zp, mp = pick_subnets()
        tag = f"{os.getpid()}x{random.randrange(1 << 16):04x}"
        self.plan = NetPlan(tag, n_agents, zp, mp, canon, via_relay)
        self._made: list[str] = []

    def start(self) -> None:
        """Make the namespaces, bridges, veths and tables; wait until the links forward."""
        remove_stale()
        p = self.plan
        h = p.harness
        self._add_ns(h)
        ipn = ["ip", "-n", h]
        _run([*ipn, "link", "set", "lo", "up"])
        for bridge, prefix, extra in (
            ("brz", p.zenoh_prefix, [p.relay_ip]),
            ("brm", p.mavlink_prefix, []),
        ):
            _run([*ipn, "link", "add", bridge, "type", "bridge"])
            _run([*ipn, "addr", "add", f"{prefix}.254/24", "dev", bridge])
            for ip in extra:
                _run([*ipn, "addr", "add", f"{ip}/24", "dev", bridge])
            _run([*ipn, "link", "set", bridge, "up"])
        for i in range(p.n_agents):
            ns = p.agent_ns(i)
            self._add_ns(ns)
            _run(["ip", "-n", ns, "link", "set", "lo", "up"])
            for local, hub, bridge, ip in (
                ("z0", f"za{i}", "brz", p.agent_ip(i)),
                ("m0", f"ma{i}", "brm", p.mavlink_ip(i)),
            ):
                _run([*ipn, "link", "add", hub, "type", "veth", "peer", "name", local, "netns", ns])
                _run([*ipn, "link", "set", hub, "master", bridge, "up"])
                _run(["ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", local])
                _run(["ip", "-n", ns, "link", "set", local, "up"])
            p.nft(i, _agent_ruleset(p, i))
        p.nft_harness(_harness_ruleset())
        self._wait_links()

    def _add_ns(self, name: str) -> None:
        _run(["ip", "netns", "add", name])
        self._made.append(name)

    def _wait_links(self, timeout_s: float = 5.0) -> None:
        """Until every veth on the bridges is forwarding (no DAD / carrier delay left)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            out = _run(["ip", "-n", self.plan.harness, "-br", "link"], check=False)
            states = [ln.split()[1] for ln in out.splitlines() if ln.startswith(("za", "ma"))]
            if states and all(s in ("UP", "UNKNOWN") for s in states):
                return
            time.sleep(0.05)

    def stop(self) -> None:
        """Kill what still runs inside and delete every namespace made (never raises)."""
        for name in reversed(self._made):
            with contextlib.suppress(Exception):
                _kill_inside(name)
        for name in reversed(self._made):
            with contextlib.suppress(Exception):
                _run(["ip", "netns", "del", name], check=False)
        self._made.clear()

    def exists(self) -> bool:
        have = set(list_namespaces())
        return any(ns in have for ns in self.plan.namespaces)


def write_plan(plan: NetPlan, path: Path) -> None:
    path.write_text(plan.to_json())


def read_plan(path: Path) -> NetPlan:
    return NetPlan.from_json(path.read_text())


def describe(plan: NetPlan) -> dict[str, Any]:
    """For logs: namespaces and addresses."""
    return {
        "harness": plan.harness,
        "agents": {
            plan.agent_ns(i): [plan.agent_ip(i), plan.mavlink_ip(i)] for i in range(plan.n_agents)
        },
        "hub": plan.hub_ip,
        "relay": plan.relay_ip,
    }


class IsolatedHost(StartStop):
    """Context manager: one network namespace with only its own loopback up.

    Processes started with :meth:`argv` there see a machine of their own: the
    default ports of the README's commands (Zenoh ``tcp/127.0.0.1:7447``, MAVLink
    14540+i) cannot collide with another run, nor reach anything outside. On exit
    whatever still runs inside is killed and the namespace deleted, also on failure.
    """

    __test__ = False

    def __init__(self) -> None:
        self.name = f"fc{os.getpid()}x{random.randrange(1 << 16):04x}-h"

    def start(self) -> None:
        """Make the namespace and bring its loopback up."""
        remove_stale()
        _run(["ip", "netns", "add", self.name])
        _run(["ip", "-n", self.name, "link", "set", "lo", "up"])

    def stop(self) -> None:
        """Kill what still runs inside and delete the namespace (never raises)."""
        with contextlib.suppress(Exception):
            _kill_inside(self.name)
        with contextlib.suppress(Exception):
            _run(["ip", "netns", "del", self.name], check=False)

    def argv(self, *command: str) -> list[str]:
        """``command`` run inside the namespace."""
        return ["ip", "netns", "exec", self.name, *command]
