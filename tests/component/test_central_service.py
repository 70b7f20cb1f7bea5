"""The centralized baseline (8) in the onboard service: ``controller.kind = "centralized"``.

Config validation, the cold start of :class:`onboard.control.central.CentralizedAgent`, and
three services in process (the in-memory bus, manual clock and kinematic vehicles
of ``tests/component/test_service.py``): they hover and track a short line with identical
plans and no consensus traffic, and a silent peer sends them to HOLD.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from onboard.config import (
    ConfigError,
    ControllerKind,
    TeamConfig,
    dump_team_toml,
    load_team,
    team_from_dict,
    team_to_dict,
)
from onboard.control.central import CentralizedAgent, make_agent
from onboard.control.mission import Mode
from onboard.core.reference import make_trajectory
from onboard.protocol import keys, messages
from onboard.service import OnboardService
from tests.component.test_service import Team, run
from tests.helpers import hover_reference, hover_state, team

pytestmark = pytest.mark.timeout(120)


def with_kind(cfg: TeamConfig, kind: ControllerKind) -> TeamConfig:
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, kind=kind))


# --- config --------------------------------------------------------------------------


def test_controller_kind_defaults_to_distributed_and_round_trips(tmp_path: Any) -> None:
    assert team(3).controller.kind == "distributed"
    central = with_kind(team(3), "centralized")
    text = dump_team_toml(central)
    assert 'kind = "centralized"' in text
    path = tmp_path / "central.toml"
    path.write_text(text)
    assert load_team(path) == central
    assert isinstance(make_agent(central, 1), CentralizedAgent)
    assert not isinstance(make_agent(team(3), 1), CentralizedAgent)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("central", "unknown value 'central'; did you mean 'centralized'?"),
        ("admm", "unknown value 'admm'; expected one of 'distributed', 'centralized'"),
        (1, "expected one of 'distributed', 'centralized', got int 1"),
    ],
)
def test_bad_controller_kind_names_the_key(value: object, message: str) -> None:
    raw = team_to_dict(team(3))
    raw["controller"]["kind"] = value
    with pytest.raises(ConfigError) as err:
        team_from_dict(raw, source="t.toml")
    assert err.value.key == "controller.kind"
    assert str(err.value) == f"controller.kind: {message} (in t.toml)"


def test_bad_controller_kind_in_a_file(tmp_path: Any) -> None:
    text = dump_team_toml(team(3)).replace('kind = "distributed"', 'kind = "centralised"')
    assert tomllib.loads(text)["controller"]["kind"] == "centralised"
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"^controller\.kind: unknown value 'centralised'"):
        load_team(bad)


# --- the agent, sans IO ---------------------------------------------------------------


def test_cold_start_takes_the_others_from_the_nominal_configuration() -> None:
    cfg = with_kind(team(3), "centralized")
    load, robots = hover_state(cfg)  # every robot exactly at α^d under the load
    ref = hover_reference(cfg, (0.0, 0.0, 1.0))
    tol = cfg.controller.robot_state_tolerance_m

    def x0_robots(agent: CentralizedAgent) -> np.ndarray:
        x0 = agent.mpc.p[agent.mpc.layout.params["x0"]]
        return np.reshape(x0[7:], (3, 7))

    def displaced(r: Any, by_m: float) -> Any:
        return dataclasses.replace(r, p=r.p + np.array([by_m, 0.0, 0.0]))

    nominal = np.array([np.concatenate([r.p, r.v, [r.alpha]]) for r in robots])
    # within the tolerance: every agent starts from the same (nominal) state
    near = [CentralizedAgent(cfg, i) for i in range(3)]
    for i, agent in enumerate(near):
        agent.begin_tick(load, displaced(robots[i], 0.5 * tol), ref)
        np.testing.assert_allclose(x0_robots(agent), nominal, atol=1e-12)
    # farther: the own robot is its measurement, the others still nominal
    far = CentralizedAgent(cfg, 1)
    far.begin_tick(load, displaced(robots[1], 2.0 * tol), ref)
    x0 = x0_robots(far)
    np.testing.assert_allclose(
        x0[1, 0:3], robots[1].p + np.array([2.0 * tol, 0.0, 0.0]), atol=1e-12
    )
    np.testing.assert_allclose(x0[[0, 2]], nominal[[0, 2]], atol=1e-12)
    # after a solve the others come from the shifted plan, whatever this robot measures
    far.primal()
    period = 1.0 / cfg.controller.rate_hz
    far.end_tick(period)
    planned = far.mpc.states()[0, 7:].reshape(3, 7)
    far.begin_tick(load, displaced(robots[1], 3.0 * tol), ref)
    np.testing.assert_allclose(x0_robots(far)[[0, 2]], planned[[0, 2]], atol=1e-12)
    assert far.disagreement() == 0.0 and far.z_neighbours == {}


# --- the service, in process ----------------------------------------------------------


@dataclass
class Records:
    """Tick-log double: keeps what the service logs."""

    rows: list[tuple[str, float, dict[str, Any]]] = field(default_factory=list)

    def log(self, topic: str, t_s: float, record: dict[str, Any]) -> None:
        self.rows.append((topic, t_s, record))


@dataclass
class LineRun:
    rms_m: float
    max_m: float
    consensus_messages: int
    #: Largest difference between two agents' plans (all of w) / robot setpoints.
    plan_spread: float = 0.0
    setpoint_spread_m: float = 0.0
    samples: int = 0


def plan_spread(services: list[OnboardService]) -> tuple[float, float]:
    """Max |w_i − w_j| over agents, and max over robots j of |agent i's plan for j − agent j's|."""
    w = [s.agent.mpc.w for s in services]
    assert all(x is not None for x in w)
    spread = max(float(np.max(np.abs(a - b))) for a in w for b in w)  # type: ignore[operator]
    worst = 0.0
    for s in services:
        for o in services:
            for tau in (0.0, 0.5 * s.team.controller.horizon_s):
                mine = np.concatenate(s.agent.mpc.robot_setpoint(o.index, tau))
                theirs = np.concatenate(o.agent.setpoint(tau))
                worst = max(worst, float(np.max(np.abs(mine - theirs))))
    return spread, worst


async def fly_line(t: Team) -> LineRun:
    """From hover, 1.1 m in 4 s (the line's time polynomial), then hover again."""
    kind = t.cfg.controller.kind
    sniffer = t.net.bus("sniffer")
    heard: list[str] = []
    sniffer.subscribe(keys.consensus_key(t.cfg.name, "*"), lambda k, p: heard.append(k))
    spec, start = await t.start_line([0.5, 1.0, 0.1], 4.0)
    trajectory = make_trajectory(spec)
    run_ = LineRun(0.0, 0.0, 0)
    errors = []
    for _ in range(round((trajectory.duration_s + 1.0) / t.period)):
        await t.step()
        tau = t.clock.time() - start
        if 0.0 <= tau < trajectory.duration_s:
            assert t.modes() == [Mode.TRACKING] * 3
            errors.append(float(np.linalg.norm(t.p_load - trajectory.sample(tau).p)))
        if kind == "centralized":
            spread, sp = plan_spread(t.services)
            run_.plan_spread = max(run_.plan_spread, spread)
            run_.setpoint_spread_m = max(run_.setpoint_spread_m, sp)
    assert t.modes() == [Mode.HOVER] * 3  # the line ended: back to hover
    err = np.array(errors)
    run_.rms_m, run_.max_m = float(np.sqrt(np.mean(err**2))), float(np.max(err))
    run_.consensus_messages, run_.samples = len(heard), len(errors)
    return run_


def test_centralized_team_tracks_a_line_with_one_plan_and_no_consensus_traffic() -> None:
    results: dict[str, LineRun] = {}

    async def centralized(t: Team) -> None:
        logs = Records()
        t.cfg = with_kind(t.cfg, "centralized")
        await t.hover()
        for s in t.services:
            assert isinstance(s.agent, CentralizedAgent)
        t.services[1].tick_log = logs
        results["centralized"] = await fly_line(t)
        ticks = [r for topic, _, r in logs.rows if topic == "tick"]
        assert ticks and all(r["controller"] == "centralized" for r in ticks)
        assert all(r["iterations"] == 1 and r["neighbours"] == {} for r in ticks)
        now = t.clock.time()
        for s in t.services:
            status = messages.AgentStatus.from_json(s.status(now))
            assert status.admm_iterations == 1 and status.deadline_misses == 0
            assert not status.alerts, status.alerts
            plan = messages.AgentPlan.from_json(s.plan(now))
            np.testing.assert_allclose(plan.robot_p[0], s.agent.setpoint(0.0)[0], atol=1e-9)

    async def distributed(t: Team) -> None:
        t.cfg = with_kind(t.cfg, "distributed")
        await t.hover()
        results["distributed"] = await fly_line(t)

    run(centralized)
    run(distributed)
    c, d = results["centralized"], results["distributed"]
    print(
        f"\nline 1.1 m / 4 s, kinematic vehicles: load RMS centralized {1e3 * c.rms_m:.1f} mm "
        f"(max {1e3 * c.max_m:.1f}), distributed {1e3 * d.rms_m:.1f} mm "
        f"(max {1e3 * d.max_m:.1f}); ratio {c.rms_m / d.rms_m:.2f}; "
        f"plan spread {c.plan_spread:.1e}; consensus messages {c.consensus_messages} / "
        f"{d.consensus_messages}"
    )
    assert c.samples == d.samples > 100
    assert c.consensus_messages == 0
    assert d.consensus_messages > 0  # the sniffer does hear consensus traffic when there is some
    # every agent solves the same problem: one plan. Not bit for bit: agent i starts its own
    # robot from the measurement and the others from its plan, which differ by rounding
    # (plan spread 1.7e-11 m with HPIPM's residuals at 1e-8, 4.9e-9 m at 1e-6), and HPIPM
    # now stops at 1e-5 (onboard.core.solver.HPIPM_OPTIONS). Agents that solved different
    # problems would disagree by millimetres.
    assert c.plan_spread <= 1e-7 and c.setpoint_spread_m <= 1e-7
    # the vehicle double reaches a setpoint one tick late (≤ 18 mm at the line's peak speed)
    for r in (c, d):
        assert r.rms_m < 0.03 and r.max_m < 0.05, r


def test_a_silent_peer_sends_the_centralized_team_to_hold() -> None:
    async def body(t: Team) -> None:
        t.cfg = with_kind(t.cfg, "centralized")
        await t.hover()  # ~12 s of take-off and hover: the peers' status keeps them alive
        silent = t.services.pop(2)  # no more ticks, no more status from agent 2
        try:
            lost = t.cfg.safety.peer_lost_s
            ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 2, 60, "silent peer")
            assert lost - 3 * t.period <= ticks * t.period <= lost + 3 * t.period, ticks
            for s in t.services:
                assert "peer_lost" in s.mission.reason and "agent 2" in s.mission.reason
            held = [v.p.copy() for v in t.vehicles[:2]]
            await t.step(10)  # HOLD: plain position hold where the robot was
            for v, p in zip(t.vehicles[:2], held, strict=True):
                np.testing.assert_allclose(v.p, p, atol=1e-9)
        finally:
            silent.stop_io()

    run(body)
