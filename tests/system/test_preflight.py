"""``flycrane-gs preflight`` against ``flycrane-sitl run`` and real onboard services.

PX4's defaults (no ``--params``): every agent fails, naming each parameter the
indoor table (docs/px4-setup.md) wants otherwise. The documented values
(``--params onboard/config/px4/indoor.params``) with two drones' system ids
swapped: those two fail on identity only, the third passes every check.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from groundstation.cli import main
from onboard.config import TEAMS_DIR
from onboard.control import preflight
from sitl.testbed.stack import Stack
from tests.system.helpers import wait_all_idle

pytestmark = pytest.mark.timeout(240)
TEAM = TEAMS_DIR / "paper3.toml"
#: What PX4 v1.15's defaults get wrong for the indoor table, and the value PX4 has.
WRONG_BY_DEFAULT = {
    "EKF2_HGT_REF": "1",
    "EKF2_GPS_CTRL": "7",
    "COM_OF_LOSS_T": "1",
    "COM_OBL_RC_ACT": "0",
    "COM_RC_OVERRIDE": "1",
}


@contextlib.contextmanager
def _stack(workdir: Path, **kw: object) -> Iterator[Stack]:
    """A stack whose agents are connected to their autopilots (IDLE)."""
    with Stack(TEAM, workdir, onboard_args=("--no-compile",), **kw) as s:  # type: ignore[arg-type]
        try:
            asyncio.run(wait_all_idle(s, 120.0, watched=False))
            yield s
        except BaseException:
            print(s.logs())
            raise


def _preflight(stack: Stack, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str], str]:
    argv = ["preflight", "--team", str(TEAM), "--zenoh-config", str(stack.zenoh_configs["gs"])]
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out.splitlines(), captured.err


@pytest.fixture
def defaults_stack(tmp_path: Path) -> Iterator[Stack]:
    with _stack(tmp_path, px4_params=None) as s:
        yield s


def test_px4_defaults_fail_naming_each_wrong_parameter(
    defaults_stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _preflight(defaults_stack, capsys)
    assert code == 1, out
    for i in range(3):
        failed = {
            m.group(1): m.group(2)
            for line in out
            if (m := re.fullmatch(rf"agent {i} (\w+): FAIL \(expected .+, got (.+)\)", line))
        }
        assert failed == WRONG_BY_DEFAULT, (i, failed)
        assert f"agent {i} EKF2_EV_CTRL: ok (expected has bits 1+2+8" in "\n".join(out)
    assert "pre-flight failed (15)" in err
    for name in WRONG_BY_DEFAULT:
        assert f"agent 0 {name}" in err
    # the refusal is the agents' own: arm without a passed pre-flight is refused ...
    argv = ["arm", "--team", str(TEAM), "--zenoh-config", str(defaults_stack.zenoh_configs["gs"])]
    assert main(argv) == 1
    assert "no passed pre-flight" in capsys.readouterr().out


def test_swapped_system_ids_fail_on_identity_and_the_documented_values_pass(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert preflight.PARAMS_FILE.is_file()
    swap = ("--param", "0:MAV_SYS_ID=2", "--param", "1:MAV_SYS_ID=1")
    with _stack(tmp_path, sitl_args=swap) as stack:
        code, out, err = _preflight(stack, capsys)
    assert code == 1, out
    fails = [line for line in out if ": FAIL " in line]
    assert fails == [
        "agent 0 MAVLink system id: FAIL (expected 1, got 2)",
        "agent 1 MAVLink system id: FAIL (expected 2, got 1)",
    ], fails
    agent2 = [line for line in out if line.startswith("agent 2 ")]
    assert len(agent2) == len(preflight.PARAMS) + 6 and all(": ok " in x for x in agent2)
    assert "pre-flight failed (2)" in err
