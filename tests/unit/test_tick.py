"""The sans-IO DNMPC tick (onboard.control.tick): restart, warm start, bridge, setpoint."""

from __future__ import annotations

from typing import Any

import numpy as np

from onboard.config import regular_team
from onboard.control.tick import DnmpcTick
from onboard.core.estimator import LoadEstimate
from onboard.core.model import team_circles
from onboard.core.reference import TrajectorySpec
from onboard.core.solver import StepInfo

TEAM = regular_team(3, name="t")
HOVER = TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]})
LOAD = LoadEstimate(
    10.0, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), 0.0, 5
)


class _Mpc:
    """A plan whose load moves along x at 1 m/s: node 0 is where it is after the shifts."""

    def __init__(self) -> None:
        self.w: Any = None
        self.shifted_s = 0.0

    def predicted_load(self) -> tuple[np.ndarray, ...]:
        p = np.array([0.1 + self.shifted_s, 0.0, 1.0])
        return p, np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3)


class StubAgent:
    """Records what the tick asks of the agent."""

    def __init__(self, ok: bool = True) -> None:
        self.mpc = _Mpc()
        self.calls: list[Any] = []
        self.last_info = StepInfo(ok, 1, 0.0)
        self.z_neighbours: dict[int, np.ndarray] = {}
        self.z = np.zeros((20, 6))
        self.learned: list[bool] = []

    def reset(self) -> None:
        self.calls.append("reset")

    def end_tick(self, dt_s: float) -> None:
        self.calls.append(("shift", round(dt_s, 6)))
        self.mpc.shifted_s += dt_s

    def begin_tick(self, load: Any, robot: Any, ref: Any, learn: bool = True) -> None:
        self.calls.append(("begin", tuple(load.p)))
        self.learned.append(learn)
        self.mpc.w = np.zeros(3)

    def primal(self) -> np.ndarray:
        return self.z

    def dual(self) -> None:
        self.calls.append("dual")

    def setpoint(self, lead_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.ones(3), np.zeros(3), np.zeros(3)


def _tick(agent: StubAgent) -> DnmpcTick:
    return DnmpcTick(TEAM, agent, team_circles(TEAM)[0])  # type: ignore[arg-type]


def test_entering_restarts_then_each_tick_shifts_by_the_time_elapsed() -> None:
    agent = StubAgent()
    t = _tick(agent)
    assert not t.can_start(None)  # no load and no plan: nothing to fly on
    robot = np.array([0.5, 0.0, 2.0])
    first = t.begin(HOVER, 10.0, LOAD, robot, np.zeros(3), 10.0, 10.0)
    assert first.entered and first.iterations == TEAM.controller.iterations_per_tick == 1
    t.begin(HOVER, 10.0, LOAD, robot, np.zeros(3), 10.1, 10.1)  # 3 ticks later (busy machine)
    assert agent.calls[0] == "reset" and agent.calls[2] == ("shift", 0.1)
    t.stop()
    again = t.begin(HOVER, 10.0, LOAD, robot, np.zeros(3), 10.2, 10.2)
    assert again.entered and agent.calls[-2] == "reset"


def test_a_mocap_gap_flies_on_the_plans_prediction_of_the_load() -> None:
    agent = StubAgent()
    t = _tick(agent)
    t.begin(HOVER, 10.0, LOAD, np.array([0.5, 0.0, 2.0]), np.zeros(3), 10.0, 10.0)
    assert t.can_start(None)
    start = t.begin(HOVER, 10.0, None, np.array([0.5, 0.0, 2.0]), np.zeros(3), 10.03, 10.03, 9.99)
    # the prediction at this tick: the plan moved 0.03 s first (not last tick's load)
    np.testing.assert_allclose(start.load.p, [0.13, 0.0, 1.0])
    assert t.bridged_ticks == 1
    # the disturbance estimate learns from measured loads only, and never when told not to
    t.begin(HOVER, 10.0, LOAD, np.array([0.5, 0.0, 2.0]), np.zeros(3), 10.06, 10.06, learn=False)
    assert agent.learned == [True, False, False]


def test_a_failed_solve_sends_the_old_plan_only_while_reuse_is_allowed() -> None:
    good, bad = StubAgent(True), StubAgent(False)
    for agent, expected in ((good, True), (bad, False)):
        t = _tick(agent)
        t.begin(HOVER, 10.0, LOAD, np.array([0.5, 0.0, 2.0]), np.zeros(3), 10.0, 10.0)
        _, ok = t.primal()
        assert ok is expected and t.ok is expected
        assert (t.finish(reuse_allowed=False, lead_s=0.01) is not None) is expected
        assert t.finish(reuse_allowed=True, lead_s=0.01) is not None
    nan = StubAgent(True)
    nan.z = np.full((20, 6), np.nan)
    t = _tick(nan)
    t.begin(HOVER, 10.0, LOAD, np.array([0.5, 0.0, 2.0]), np.zeros(3), 10.0, 10.0)
    assert t.primal()[1] is False  # non-finite is no success, whatever the solver says
