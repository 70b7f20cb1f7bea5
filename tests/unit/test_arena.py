"""The arena (onboard.core.arena, docs/design.md §8): references checked before flight,
setpoints clamped, a robot outside past the margin a fault."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard.config import ArenaConfig, ConfigError, regular_team
from onboard.control.mission import Mission, Mode
from onboard.control.supervisor import FaultKind, Supervisor
from onboard.core import arena
from onboard.core.reference import TrajectorySpec, make_trajectory

TEAM = regular_team(3, name="t")
BOX = TEAM.arena


def _problem(kind: str, **params: object) -> str | None:
    return arena.reference_problem(make_trajectory(TrajectorySpec(kind, dict(params))), TEAM)


@pytest.mark.parametrize("kind", ["circle", "line", "spiral", "yaw_rotation"])
def test_the_papers_trajectories_fit_the_default_arena(kind: str) -> None:
    assert _problem(kind) is None


def test_a_reference_leaving_the_box_is_refused_naming_who_where_and_when() -> None:
    why = _problem("circle", radius_m=4.0)
    assert why is not None and why.startswith("robot 0 would leave the arena")
    assert "by 0.51 m at t = 0.0 s" in why
    why = _problem("hover", position_m=[0.0, 0.0, -1.0])
    assert why is not None and why.startswith("the load would leave the arena") and "1.00 m" in why
    # the load inside, a robot of the formation around it not: still refused
    why = _problem("hover", position_m=[3.9, 0.0, 1.0])
    assert why is not None and why.startswith("robot ")


def test_the_nominal_bodies_fit_a_box_just_around_them() -> None:
    """The arena-gust row's wall: a box whose +x side is at the farthest robot of the
    circle's nominal formation takes the circle; one a centimetre nearer does not."""
    circle = make_trajectory(TrajectorySpec("circle", {}))
    t, bodies = arena.nominal_bodies(circle, TEAM)
    assert bodies.shape == (len(t), TEAM.n_robots + 1, 3) and t[-1] == circle.duration_s
    wall = float(bodies[:, 1:, 0].max())
    assert wall > float(bodies[:, 0, 0].max())  # the robots stand around the load
    hi = BOX.max_m
    fits = dataclasses.replace(BOX, max_m=(wall + 1e-6, hi[1], hi[2]))
    low = dataclasses.replace(BOX, max_m=(wall - 0.01, hi[1], hi[2]))
    assert arena.reference_problem(circle, dataclasses.replace(TEAM, arena=fits)) is None
    assert arena.reference_problem(circle, dataclasses.replace(TEAM, arena=low)) is not None


def test_a_reference_too_fast_or_too_hard_is_refused() -> None:
    fast = _problem("line", end_m=[0.0, 6.0, 1.0], duration_s=4.0)
    assert fast is not None and "m/s at t =" in fast and "arena.max_speed_mps = 2" in fast
    tight = dataclasses.replace(TEAM, arena=dataclasses.replace(BOX, max_accel_mps2=1.0))
    spiral = make_trajectory(TrajectorySpec("spiral", {}))
    hard = arena.reference_problem(spiral, tight)
    assert hard is not None and "arena.max_accel_mps2 = 1" in hard


def test_clamp_and_distance_outside() -> None:
    np.testing.assert_allclose(arena.clamp([5.0, -9.0, 1.0], BOX), [4.0, -4.0, 1.0])
    np.testing.assert_allclose(arena.clamp([1.0, 2.0, 3.0], BOX), [1.0, 2.0, 3.0])
    assert arena.outside_by_m([1.0, 2.0, 3.0], BOX) == 0.0
    assert arena.outside_by_m([7.0, 12.0, 1.0], BOX) == pytest.approx(5.0)
    assert arena.outside_by_m([math.nan, 0.0, 0.0], BOX) == math.inf


def test_an_empty_box_or_a_load_outside_it_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"^arena\.max_m: must be above arena\.min_m"):
        ArenaConfig(min_m=(0.0, 0.0, 0.0), max_m=(1.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match=r"^load\.initial_position_m: must be inside the arena"):
        dataclasses.replace(TEAM, arena=ArenaConfig(min_m=(1.0, 1.0, 0.0)))


def test_an_agent_refuses_a_start_outside_the_arena() -> None:
    t = 1000.0
    team = dataclasses.replace(TEAM, safety=dataclasses.replace(TEAM.safety, gs_timeout_s=0.0))
    m = Mission(team, 0, t)
    m.autopilot_connected(in_air=False, armed=False, now_s=t)
    assert m.arm(t).ok
    m.armed(True, t)
    assert m.takeoff(t).ok
    m.load_lifted_and_settled(t + 1.0)
    assert m.mode is Mode.HOVER
    m.load_pose([4.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
    spec = TrajectorySpec("hover", {"position_m": [4.0, 0.0, 1.0]})
    reply = m.start(spec, t + 1.5, t + 1.1)
    assert (
        not reply.ok
        and reply.reason.startswith("hover: robot ")
        and "leave the arena" in reply.reason
    )
    assert m.mode is Mode.HOVER


def test_a_robot_outside_past_the_margin_is_a_fault() -> None:
    sup = Supervisor(TEAM.safety, (1, 2), 0.0, arena_margin_m=BOX.margin_m)
    sup.mocap_sample(0.1)
    sup.arena(0.2)
    assert not [f for f in sup.check(0.1) if f.kind is FaultKind.ARENA]
    sup.arena(0.45)
    (fault,) = [f for f in sup.check(0.1) if f.kind is FaultKind.ARENA]
    assert fault.detail == "robot 0.45 m outside the arena (arena.margin_m = 0.3)"
    sup.arena(None)  # not judged (on the ground)
    assert not [f for f in sup.check(0.1) if f.kind is FaultKind.ARENA]
