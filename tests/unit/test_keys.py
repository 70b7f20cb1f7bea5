"""Key expressions of docs/design.md §6 (onboard.protocol.keys)."""

from __future__ import annotations

from typing import Any

import pytest

from onboard.protocol import keys as k


def test_keys_follow_the_design_table() -> None:
    t = "paper3"
    assert k.key(t) == "flycrane/paper3"
    assert k.key(t, "agent", 3, "status") == "flycrane/paper3/agent/3/status"
    assert k.key(t, "sim/truth") == "flycrane/paper3/sim/truth"
    assert k.mocap_key(t, "load") == "flycrane/paper3/mocap/load"
    assert k.mocap_key(t, "uav2") == "flycrane/paper3/mocap/uav2"
    assert k.consensus_key(t, 0) == "flycrane/paper3/agent/0/consensus"
    assert k.status_key(t, 1) == "flycrane/paper3/agent/1/status"
    assert k.plan_key(t, 2) == "flycrane/paper3/agent/2/plan"
    assert k.cmd_key(t, 2) == "flycrane/paper3/agent/2/cmd"
    assert k.reference_key(t) == "flycrane/paper3/reference"
    assert k.alive_key(t, 1) == "flycrane/paper3/alive/agent/1"
    assert k.truth_key(t) == "flycrane/paper3/sim/truth"
    assert k.status_key(t, "*") == "flycrane/paper3/agent/*/status"
    assert k.mocap_key(t, "*") == "flycrane/paper3/mocap/*"
    assert k.key(t, "**") == "flycrane/paper3/**"


@pytest.mark.parametrize(
    ("team", "parts"),
    [
        ("", ()),
        ("a/b", ()),
        ("a b", ()),
        ("t*", ()),
        ("t", ("",)),
        ("t", ("a//b",)),
        ("t", ("x*",)),
        ("t", ("$x",)),
        ("t", ("a?b",)),
        ("t", (-1,)),
        ("t", (True,)),
        ("t", (1.5,)),
    ],
)
def test_bad_keys_are_refused(team: str, parts: tuple[Any, ...]) -> None:
    with pytest.raises(ValueError):
        k.key(team, *parts)


def test_agent_key_builders_refuse_bad_indices() -> None:
    for bad in (-1, True, "1", 1.0):
        with pytest.raises(ValueError):
            k.status_key("t", bad)  # type: ignore[arg-type]
