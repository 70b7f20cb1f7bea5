"""The pipelined consensus schedule (``controller.schedule = "pipelined"``, docs/design.md §5).

Config, the carried duals in lockstep (a lost vector's bias fades instead of
holding), and three services in process (tests/component/test_service.py): one
solve per tick, nothing waits, and the team tracks the line.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from onboard.config import ConfigError, TeamConfig, team_from_dict, team_to_dict
from onboard.protocol import messages
from sitl.testbed.closed_loop import DistributedTeam
from tests.component.test_central_service import Records, fly_line
from tests.component.test_service import Team, run
from tests.helpers import hover_reference, hover_state, team

pytestmark = pytest.mark.timeout(180)


def pipelined(cfg: TeamConfig, **controller: Any) -> TeamConfig:
    ctl = dataclasses.replace(cfg.controller, schedule="pipelined", **controller)
    return dataclasses.replace(cfg, controller=ctl)


def test_schedule_defaults_to_pipelined_and_a_bad_one_names_the_key() -> None:
    cfg = team(3)
    assert cfg.controller.schedule == "pipelined"
    assert cfg.controller.iterations_per_tick == 1
    sync = dataclasses.replace(cfg.controller, schedule="synchronous")
    assert sync.iterations_per_tick == sync.admm_iterations == 3
    raw = team_to_dict(cfg)
    raw["controller"]["schedule"] = "pipeline"
    with pytest.raises(ConfigError) as err:
        team_from_dict(raw, source="t.toml")
    assert err.value.key == "controller.schedule"
    assert "did you mean 'pipelined'?" in str(err.value)
    raw["controller"]["schedule"] = "pipelined"
    raw["controller"]["dual_memory_s"] = 0.0
    with pytest.raises(ConfigError, match=r"^controller\.dual_memory_s: must be > 0"):
        team_from_dict(raw, source="t.toml")


def _dual_sum(ctl: DistributedTeam) -> float:
    """max over nodes and entries of |Σ_i q_i|: zero while each edge's dual steps cancel."""
    return float(np.max(np.abs(sum(a.q for a in ctl.agents))))


def _hover_ticks(ctl: DistributedTeam, cfg: TeamConfig, ticks: int, lose_at: int) -> list[float]:
    """Σ_i q_i after each tick of a hover; at tick ``lose_at`` agent 0 never gets agent 1's
    vector (it keeps its shifted copy)."""
    load, robots = hover_state(cfg)
    ref = hover_reference(cfg, (0.2, 0.0, 1.1))  # away from the start: the duals work
    receive = ctl.agents[0].receive
    sums = []
    for k in range(ticks):
        if k == lose_at:
            ctl.agents[0].receive = lambda j, z: None if j == 1 else receive(j, z)  # type: ignore[method-assign]
        ctl.tick(load, robots, ref)
        ctl.agents[0].receive = receive  # type: ignore[method-assign]
        sums.append(_dual_sum(ctl))
    return sums


def test_a_lost_vector_biases_the_carried_duals_only_for_a_while() -> None:
    cfg = pipelined(team(3))
    ctl = DistributedTeam(cfg)
    sums = _hover_ticks(ctl, cfg, 90, lose_at=10)
    nonzero = max(float(np.max(np.abs(a.q))) for a in ctl.agents)
    assert nonzero > 1e-3  # the duals do carry something
    # every vector arrived: each edge's two dual steps use the same pair and cancel
    assert max(sums[:11]) < 1e-9 * nonzero, sums[:11]
    peak = max(sums)
    assert peak > 1e-6, "the lost vector must show in Σ q"
    k_peak = sums.index(peak)
    # then it fades at exp(−T/dual_memory_s) per tick, and nothing new is added
    fade = math.exp(-1.0 / (cfg.controller.rate_hz * cfg.controller.dual_memory_s))
    for k in range(k_peak + 1, len(sums)):
        assert sums[k] <= peak * fade ** (k - k_peak) * (1 + 1e-6) + 1e-12, (k, sums[k])
    assert sums[-1] < 1e-3 * peak
    # carried unchanged (a memory far longer than the flight), the shift flushes the
    # bias out of the early nodes but holds the last node's: it stays for good
    forever = pipelined(team(3), dual_memory_s=1e9)
    held = _hover_ticks(DistributedTeam(forever), forever, 90, lose_at=10)
    assert held[-1] > 0.02 * max(held) > 1e-6
    assert held[-1] >= 0.95 * held[-20], held[-20:]


def test_pipelined_team_solves_once_per_tick_without_waiting_and_tracks_a_line() -> None:
    async def body(t: Team) -> None:
        t.cfg = pipelined(t.cfg)
        logs = Records()
        await t.hover()
        t.services[1].tick_log = logs
        line = await fly_line(t)  # TRACKING along the line, HOVER after it
        ticks = [r for topic, _, r in logs.rows if topic == "tick"]
        assert len(ticks) > 100
        assert all(r["iterations"] == 1 and len(r["timeline_s"]) == 2 for r in ticks)
        # the solve's CPU time, beside its wall time (which also holds what it waited)
        assert all(0.0 < r["solve_cpu_ms"] <= r["solve_ms"] + 0.01 for r in ticks)
        # both neighbours' vectors of the previous tick were there at every tick
        assert sum(r["missed_iterations"] for r in ticks[2:]) == 0
        assert all(set(r["neighbours"]) == {"0", "2"} for r in ticks[2:])
        for s in t.services:
            status = messages.AgentStatus.from_json(s.status(t.clock.time()))
            assert status.admm_iterations == 1
            assert not status.alerts, status.alerts
            assert float(np.max(np.abs(s.agent.q))) > 0.0  # the duals carried over
        rms, worst = line.rms_m, line.max_m
        print(f"\npipelined line 1.1 m / 4 s: load RMS {1e3 * rms:.1f} mm, max {1e3 * worst:.1f}")
        # the bounds of the synchronous and centralized runs (test_central_service)
        assert line.samples > 100 and line.consensus_messages > 0
        assert rms < 0.03 and worst < 0.05, (rms, worst)

    run(body)
