"""All-or-nothing team commands (docs/design.md §7), sans IO.

A command that changes how the team flies (``arm``, ``takeoff``, ``start``,
``land`` from a formation) must be carried out by every agent or by none: a
team that splits — two robots lifting the load without the third — drops or
drags it. The ground station sends such a command to every agent with one
request id. Each agent that can carry it out *accepts* it: it replies ack, and
its status shows the command and its id (``command``, ``command_id``) from
then on. An agent *acts* only once the status of every other agent of the team
shows the same id; an agent that cannot carry it out refuses, its status keeps
the previous id, and the others never act. A proposal no peer confirms within
``safety.team_agree_s`` expires: nothing happens, the agent withdraws its
acceptance (so that a peer accepting late never finds the team agreed) and says why.

If agents are left half way (a status lost for longer than the timeout), the
mission's team expectation (:meth:`onboard.control.mission.Mission.team_expectation`)
catches the split within ``team_agree_s``: in TAKEOFF the ones in the air land.

:class:`TeamAgreement` is the bookkeeping: the peers' latest accepted ids, our
own proposal, and whether it may act now.
"""

from __future__ import annotations

import enum
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any


class Verdict(enum.Enum):
    """What :meth:`TeamAgreement.poll` says of the pending proposal."""

    NONE = "none"  #: nothing pending
    WAIT = "wait"  #: not every peer has accepted it yet
    ACT = "act"  #: every peer has accepted it: carry it out now
    EXPIRED = "expired"  #: not every peer accepted it in time: drop it


@dataclass(frozen=True)
class Proposal:
    """A team command this agent accepted and has not carried out yet."""

    command: str
    request_id: str
    since_s: float
    #: Arguments of the command (``start``: trajectory and start time).
    args: tuple[tuple[str, Any], ...] = ()

    def arg(self, name: str) -> Any:
        return dict(self.args).get(name)


class TeamAgreement:
    """The accepted team commands of one agent and its peers (``team``: every other agent)."""

    def __init__(self, team: Collection[int], timeout_s: float) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s!r}")
        self._team = tuple(sorted(team))
        self._timeout_s = timeout_s
        self._peer_ids: dict[int, str] = {}
        self._pending: Proposal | None = None
        #: The last team command accepted (pending or carried out): name and id.
        self.accepted: tuple[str, str] = ("", "")

    @property
    def pending(self) -> Proposal | None:
        return self._pending

    @property
    def timeout_s(self) -> float:
        return self._timeout_s

    def peer(self, j: int, command_id: str) -> None:
        """Agent ``j``'s status shows ``command_id`` as its last accepted team command."""
        if j in self._team:
            self._peer_ids[j] = command_id

    def peer_id(self, j: int) -> str:
        return self._peer_ids.get(j, "")

    def propose(self, proposal: Proposal) -> None:
        """Accept ``proposal`` (it replaces any other pending one)."""
        self._pending = proposal
        self.accepted = (proposal.command, proposal.request_id)

    def waiting_for(self) -> tuple[int, ...]:
        """The peers whose status does not show the pending proposal yet."""
        if self._pending is None:
            return ()
        rid = self._pending.request_id
        return tuple(j for j in self._team if self._peer_ids.get(j) != rid)

    def poll(self, now_s: float) -> Verdict:
        """ACT once every peer shows the pending id; EXPIRED after the timeout."""
        if self._pending is None:
            return Verdict.NONE
        if not self.waiting_for():
            return Verdict.ACT
        if now_s - self._pending.since_s > self._timeout_s:
            return Verdict.EXPIRED
        return Verdict.WAIT

    def done(self) -> Proposal | None:
        """The pending proposal was carried out: forget it (its id stays accepted)."""
        p, self._pending = self._pending, None
        return p

    def cancel(self) -> Proposal | None:
        """Drop the pending proposal and withdraw its id from the status, so that a
        peer that accepts it late never finds the team agreed."""
        p, self._pending = self._pending, None
        if p is not None and self.accepted[1] == p.request_id:
            self.accepted = ("", "")
        return p


@dataclass(frozen=True)
class TeamExpectation:
    """Where the other agents must be while this one is in its mode (else PEER_STOPPED).

    ``modes``: where they belong; ``joining``: where they may still be for
    ``grace_s`` after ``since_s`` (they act on the agreed command a moment later
    than we did); a peer whose status shows ``command_id`` — the team command we
    accepted and have not carried out yet ("" when none is pending) — is acting
    on it a moment before us and is tolerated as well.
    """

    modes: frozenset[str]
    joining: frozenset[str]
    since_s: float
    grace_s: float
    command_id: str
