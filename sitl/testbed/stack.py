"""Launch the whole team on one machine: ``flycrane-sitl run`` + N ``flycrane-onboard``.

Real processes, real MAVLink (UDP) and real Zenoh (TCP), all on loopback with
free ports, so several stacks can run side by side. Zenoh members form a full
mesh of explicit endpoints with multicast scouting off (docs/design.md §6). Every
process runs in its own session (process group) and is stopped on exit —
SIGTERM first, SIGKILL after a grace period — also when the caller fails.
With ``network`` (:class:`StackNetwork`, e.g. :class:`sitl.testbed.netns.NetPlan`) the
members run where it says (one network namespace per drone) with its Zenoh
configs and MAVLink addresses instead.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from onboard.config import load_team
from onboard.control.preflight import PARAMS_FILE
from onboard.io.zenoh_config import peer_config
from sitl.testbed.lifecycle import StartStop

#: Where Linux allocates the source ports of outgoing connections (fallback).
EPHEMERAL_PORTS = (32768, 60999)
#: Ports below this are not handed out (privileged and well-known services).
LOWEST_PORT = 10000


def _ephemeral_ports() -> tuple[int, int]:
    try:
        text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
        lo, hi = (int(x) for x in text.split())
    except (OSError, ValueError):
        return EPHEMERAL_PORTS
    return lo, hi


def free_port(kind: int = socket.SOCK_STREAM, count: int = 1) -> int:
    """First of ``count`` consecutive ports free on 127.0.0.1 for ``kind``.

    Drawn at random *outside* the kernel's ephemeral range: a port the kernel
    handed out for bind(0) lies inside it, where any outgoing connection may
    take it as its source port between this check and the listener's bind
    (seen in CI: "Address already in use" for a Zenoh listener).
    """
    lo, hi = _ephemeral_ports()
    if lo - count > LOWEST_PORT:
        first, last = LOWEST_PORT, lo - count
    else:
        first, last = hi + 1, 65536 - count
    rng = random.SystemRandom()
    for _ in range(200):
        base = rng.randint(first, last)
        try:
            for p in range(base, base + count):
                with socket.socket(socket.AF_INET, kind) as s:
                    s.bind(("127.0.0.1", p))
        except OSError:
            continue
        return base
    raise RuntimeError(f"no {count} free consecutive ports on 127.0.0.1 in {first}..{last}")


@dataclass
class Member:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path
    #: The command line it was started with (for :meth:`Stack.restart`).
    argv: list[str] = field(default_factory=list)


class StackNetwork(Protocol):
    """Where members run and how they reach each other, instead of loopback
    (e.g. :class:`sitl.testbed.netns.NetPlan`: one network namespace per drone)."""

    def zenoh_configs(self, names: Sequence[str]) -> dict[str, dict[str, object]]:
        """Zenoh config of each member (``sitl``, ``agent<i>``, ``gs``)."""
        ...

    def argv_prefix(self, name: str) -> list[str]:
        """Prepended to member ``name``'s command line (e.g. ``ip netns exec NS``)."""
        ...

    def mavlink_url(self, i: int, port: int) -> str:
        """Agent i's MAVSDK URL; the simulator sends vehicle i's MAVLink to ``port``."""
        ...

    def sitl_args(self) -> list[str]:
        """Extra ``flycrane-sitl run`` options (where its MAVLink sockets live)."""
        ...


@dataclass
class Stack(StartStop):
    """Context manager running the SITL and one onboard service per robot."""

    team_file: Path
    workdir: Path
    onboard_args: Sequence[str] = ()
    sitl_args: Sequence[str] = ()
    ready_timeout_s: float = 60.0
    #: Mutual TLS + the team's access control (``groundstation.certs``, certs in workdir/certs).
    secure: bool = False
    #: None: everything on loopback; else where members run (see :class:`StackNetwork`).
    network: StackNetwork | None = None
    #: PX4 parameters of every autopilot (``flycrane-sitl run --params``): a team set up
    #: as docs/px4-setup.md says, by default; None: PX4's defaults.
    px4_params: Path | None = PARAMS_FILE
    #: Extra ``flycrane-onboard`` options for some agents only (by index).
    agent_args: Mapping[int, Sequence[str]] = field(default_factory=dict)
    members: list[Member] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.team = load_team(self.team_file)
        self.workdir.mkdir(parents=True, exist_ok=True)
        n = self.team.n_robots
        self.base_port = free_port(socket.SOCK_DGRAM, n)
        names = ["sitl", *(f"agent{i}" for i in range(n)), "gs"]
        scheme = "tls" if self.secure else "tcp"
        endpoints = {name: f"{scheme}/127.0.0.1:{free_port()}" for name in names}
        configs = {
            name: peer_config([endpoints[name]], [e for o, e in endpoints.items() if o != name])
            for name in names
        }
        if self.secure:
            from groundstation.certs import generate_team_certs, secure_team_configs

            certs = generate_team_certs(self.team, self.workdir.resolve() / "certs", force=True)
            configs = secure_team_configs(self.team, certs, endpoints)
        if self.network is not None:
            if self.secure:
                raise ValueError("Stack: secure and network cannot be combined yet")
            configs = self.network.zenoh_configs(names)
        self.zenoh_configs: dict[str, Path] = {}
        for name in names:
            path = self.workdir / f"zenoh-{name}.json5"
            path.write_text(json.dumps(configs[name], indent=2))
            self.zenoh_configs[name] = path

    # -- lifecycle ----------------------------------------------------------------
    def _spawn(self, name: str, argv: list[str]) -> Member:
        log_path = self.workdir / f"{name}.log"
        log = log_path.open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if self.network is not None:
            argv = [*self.network.argv_prefix(name), *argv]
        proc = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        log.close()
        member = Member(name, proc, log_path, argv)
        self.members.append(member)
        return member

    def start(self) -> None:
        """Spawn the SITL (and wait until its vehicles are ready), then one agent per robot."""
        py = sys.executable
        sitl = self._spawn(
            "sitl",
            [
                *(py, "-m", "sitl.cli", "run", "--team", str(self.team_file)),
                *("--base-port", str(self.base_port)),
                *("--zenoh-config", str(self.zenoh_configs["sitl"])),
                *(self.network.sitl_args() if self.network is not None else ()),
                *(("--params", str(self.px4_params)) if self.px4_params is not None else ()),
                *self.sitl_args,
            ],
        )
        self._wait_for_lines(sitl, "ready:", self.team.n_robots)
        for i in range(self.team.n_robots):
            port = self.base_port + i
            url = (
                self.network.mavlink_url(i, port)
                if self.network is not None
                else f"udpin://127.0.0.1:{port}"
            )
            self._spawn(
                f"agent{i}",
                [
                    *(py, "-m", "onboard.cli", "run", "--team", str(self.team_file)),
                    *("--id", str(i), "--mavlink", url),
                    *("--zenoh-config", str(self.zenoh_configs[f"agent{i}"])),
                    *("--log-dir", str(self.workdir / "logs")),
                    *self.onboard_args,
                    *self.agent_args.get(i, ()),
                ],
            )

    def member(self, name: str) -> Member:
        return next(m for m in self.members if m.name == name)

    def restart(self, name: str) -> Member:
        """Start member ``name`` again with its command line (it must have exited);
        its log continues in the same file."""
        m = self.member(name)
        if m.process.poll() is None:
            raise RuntimeError(f"{name} is still running")
        with m.log_path.open("ab") as log:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            m.process = subprocess.Popen(
                m.argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
        return m

    def _wait_for_lines(self, member: Member, marker: str, count: int) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            text = member.log_path.read_text(errors="replace")
            if text.count(marker) >= count:
                return
            if member.process.poll() is not None:
                raise RuntimeError(f"{member.name} exited early:\n{text[-3000:]}")
            time.sleep(0.1)
        raise TimeoutError(f"{member.name} not ready after {self.ready_timeout_s} s")

    def stop(self, grace_s: float = 5.0) -> None:
        """SIGTERM every process group, then SIGKILL what is left."""
        for m in reversed(self.members):
            if m.process.poll() is None:
                _signal_group(m.process, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for m in self.members:
            try:
                m.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(m.process, signal.SIGKILL)
                m.process.wait()

    def returncodes(self) -> dict[str, int | None]:
        return {m.name: m.process.poll() for m in self.members}

    def logs(self, tail_chars: int = 4000) -> str:
        return "\n".join(
            f"--- {m.name} ---\n{m.log_path.read_text(errors='replace')[-tail_chars:]}"
            for m in self.members
        )


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
