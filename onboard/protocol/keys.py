"""The Zenoh keys of docs/design.md §6: who publishes what, under ``flycrane/<team>/``.

Every key is ``flycrane/<team>/...`` (:func:`key`), ``<team>`` being
``TeamConfig.name``:

===============================  =====================  ==========================================
key                              builder                payload
===============================  =====================  ==========================================
``mocap/<body>``                 :func:`mocap_key`      :class:`PoseSample`
``agent/<i>/consensus``          :func:`consensus_key`  binary, :mod:`onboard.protocol.codec`
``agent/<i>/status``             :func:`status_key`     :class:`AgentStatus`
``agent/<i>/plan``               :func:`plan_key`       :class:`AgentPlan`
``agent/<i>/cmd`` (queryable)    :func:`cmd_key`        :class:`Command` → :class:`CommandReply`
``reference``                    :func:`reference_key`  :class:`ReferenceAnnouncement`
``gs/heartbeat``                 :func:`gs_heartbeat_key`  :class:`GsHeartbeat`
``alive/agent/<i>`` (token)      :func:`alive_key`      none (liveliness token)
``sim/truth``                    :func:`truth_key`      ground truth, :mod:`onboard.protocol.truth`
``mocap_status``                 :func:`mocap_status_key`  :class:`MocapStatus` (the MoCap bridge)
===============================  =====================  ==========================================

Payload classes are in :mod:`onboard.protocol.messages`. The agent builders accept
``"*"`` for ``<i>`` (subscribe to every agent).
"""

from __future__ import annotations

import re
from typing import Final, Literal

#: First segment of every key.
KEY_PREFIX: Final = "flycrane"
#: Key of the trajectory announcement, relative to ``flycrane/<team>/``.
REFERENCE: Final = "reference"
#: Key of the ground station's heartbeat, relative to ``flycrane/<team>/``.
GS_HEARTBEAT: Final = "gs/heartbeat"
#: Key of the SITL ground truth, relative to ``flycrane/<team>/``.
TRUTH: Final = "sim/truth"
#: Key of the MoCap bridge's status, relative to ``flycrane/<team>/`` (outside ``mocap/``,
#: where every key is a body's pose).
MOCAP_STATUS: Final = "mocap_status"

_CHUNK_RE = re.compile(r"[A-Za-z0-9_.-]+")
_TEAM_RE = re.compile(r"[A-Za-z0-9_-]+")

AgentRef = int | Literal["*"]


def key(team_name: str, *parts: str | int) -> str:
    """``flycrane/<team_name>/<part>/...``; parts may contain ``/`` between chunks.

    Chunks are letters, digits, ``_ . -`` or a whole ``*`` / ``**`` wildcard;
    integers are written in decimal and must be ≥ 0. ``ValueError`` otherwise.
    """
    if not isinstance(team_name, str) or not _TEAM_RE.fullmatch(team_name):
        raise ValueError(f"team name must be letters, digits, '_' or '-', got {team_name!r}")
    chunks = [KEY_PREFIX, team_name]
    for part in parts:
        if isinstance(part, bool) or not isinstance(part, str | int):
            raise ValueError(f"key part must be a string or an int, got {part!r}")
        if isinstance(part, int):
            if part < 0:
                raise ValueError(f"key part must be >= 0, got {part}")
            chunks.append(str(part))
            continue
        for chunk in part.split("/"):
            if chunk not in ("*", "**") and not _CHUNK_RE.fullmatch(chunk):
                raise ValueError(f"bad key chunk {chunk!r} in {part!r}")
            chunks.append(chunk)
    return "/".join(chunks)


def _agent(i: AgentRef) -> str | int:
    if i == "*":
        return "*"
    if isinstance(i, bool) or not isinstance(i, int):
        raise ValueError(f"agent index must be an int >= 0 or '*', got {i!r}")
    return i


def mocap_key(team: str, body: str) -> str:
    """``flycrane/<team>/mocap/<body>`` (``load``, ``uav<i>``, or ``*``)."""
    return key(team, "mocap", body)


def consensus_key(team: str, i: AgentRef) -> str:
    """``flycrane/<team>/agent/<i>/consensus``."""
    return key(team, "agent", _agent(i), "consensus")


def status_key(team: str, i: AgentRef) -> str:
    """``flycrane/<team>/agent/<i>/status``."""
    return key(team, "agent", _agent(i), "status")


def plan_key(team: str, i: AgentRef) -> str:
    """``flycrane/<team>/agent/<i>/plan``."""
    return key(team, "agent", _agent(i), "plan")


def cmd_key(team: str, i: AgentRef) -> str:
    """``flycrane/<team>/agent/<i>/cmd`` (the command queryable)."""
    return key(team, "agent", _agent(i), "cmd")


def reference_key(team: str) -> str:
    """``flycrane/<team>/reference``."""
    return key(team, REFERENCE)


def alive_key(team: str, i: AgentRef) -> str:
    """``flycrane/<team>/alive/agent/<i>`` (liveliness token)."""
    return key(team, "alive", "agent", _agent(i))


def gs_heartbeat_key(team: str) -> str:
    """``flycrane/<team>/gs/heartbeat``: a running ground station says it is watching."""
    return key(team, GS_HEARTBEAT)


def truth_key(team: str) -> str:
    """``flycrane/<team>/sim/truth``."""
    return key(team, TRUTH)


def mocap_status_key(team: str) -> str:
    """``flycrane/<team>/mocap_status``."""
    return key(team, MOCAP_STATUS)
