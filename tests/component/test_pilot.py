"""The pilot and the autopilot outrank the service (docs/design.md §8), in process: three
services on the in-memory bus over kinematic vehicles (tests/component/test_service.py).

A flight mode the service did not ask for — the pilot's sticks (PX4 reports POSCTL and
"Pilot took over using sticks"), a PX4 failsafe — is never undone: that agent stops
sending setpoints and never requests OFFBOARD again, its status says why, and the others
stop with it; only an operator's ``land`` acts on the vehicle again.
"""

from __future__ import annotations

import pytest

from onboard.control.mission import Mode
from tests.component.test_service import Team, run

pytestmark = pytest.mark.timeout(120)

VICTIM = 1
PILOT = "INFO Pilot took over using sticks"


def _take_over(t: Team) -> None:
    """Vehicle VICTIM's pilot moves the sticks: PX4 switches to POSCTL and says why."""
    v = t.vehicles[VICTIM]
    v.mode = "POSCTL"
    v.status_text = (t.clock.time(), PILOT)


def test_the_pilot_taking_over_in_hover_is_never_undone() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        v = t.vehicles[VICTIM]
        requests = v.offboard_requests
        assert requests == 1  # once per take-off
        _take_over(t)
        await t.step(2)
        victim = t.services[VICTIM]
        assert victim.mission.mode is Mode.HOLD
        assert "POSCTL" in victim.mission.reason and "Pilot took over" in victim.mission.reason
        sent = v.setpoints
        await t.until(lambda: all(m is Mode.HOLD for m in t.modes()), 15, "the others stop with it")
        await t.step(30)
        assert v.setpoints == sent and v.offboard_requests == requests
        assert v.mode == "POSCTL"
        status = victim.status(t.clock.time())
        assert b"Pilot took over using sticks" in status
        assert all(r.ok for r in await t.command("land", only=(VICTIM,)))
        await t.step()
        assert v.mode == "LAND"  # the operator's command acts again

    run(body)


def test_the_pilot_taking_over_during_takeoff_lifts_nobody() -> None:
    async def body(t: Team) -> None:
        await t.taking_off()
        await t.step(45)  # climbing; PX4 reports OFFBOARD
        v = t.vehicles[VICTIM]
        assert v.offboard_requests == 1 and v.mode == "OFFBOARD"
        _take_over(t)
        sent = v.setpoints
        await t.until(
            lambda: (
                t.modes()[VICTIM] is Mode.HOLD
                and all(m is Mode.LANDING for j, m in enumerate(t.modes()) if j != VICTIM)
            ),
            15,
            "the victim yields, the others give the take-off up",
        )
        await t.step(30)
        assert v.setpoints == sent and v.offboard_requests == 1 and v.mode == "POSCTL"

    run(body)
