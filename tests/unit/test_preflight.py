"""The pre-flight table and its judgement (onboard.control.preflight), its documentation
(docs/px4-setup.md, onboard/config/px4/indoor.params) and the fake PX4's parameters."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from onboard.config import TEAMS_DIR, load_team
from onboard.control import preflight
from onboard.control.preflight import PARAMS, Facts, evaluate, failures, stand_problem
from sitl.px4 import params as px4
from sitl.px4.autopilot import AutopilotCore
from sitl.run import boot_params
from tests.unit.test_px4_autopilot import StaticVehicle, landed

TEAM = load_team(TEAMS_DIR / "paper3.toml")
DOC = Path(__file__).resolve().parents[2] / "docs" / "px4-setup.md"
DEFAULTS = {s.name: float(s.default) for s in px4.SPECS}
SET_UP = DEFAULTS | px4.read_params_file(str(preflight.PARAMS_FILE))


def facts(params: dict[str, float | str], **changes: object) -> Facts:
    base = Facts(
        params=params,
        version=(1, 15, 2),
        system_id=1,
        expected_system_id=1,
        battery_pct=95.0,
        healthy=True,
        armed=False,
        stand=None,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_a_px4_set_up_as_documented_passes_every_check() -> None:
    checks = evaluate(TEAM, facts(dict(SET_UP)))
    assert failures(checks) == []
    assert len(checks) == len(PARAMS) + 6
    assert [c.name for c in checks[: len(PARAMS)]] == [r.name for r in PARAMS]


def test_px4_defaults_fail_exactly_the_rows_the_file_sets() -> None:
    failed = {c.name: c.actual for c in failures(evaluate(TEAM, facts(dict(DEFAULTS))))}
    assert failed == {
        "EKF2_HGT_REF": "1",
        "EKF2_GPS_CTRL": "7",
        "COM_OF_LOSS_T": "1",
        "COM_OBL_RC_ACT": "0",
        "COM_RC_OVERRIDE": "1",
    }
    # ... which are the rows with a value in the file
    assert set(failed) == {r.name for r in PARAMS if r.value is not None}


@pytest.mark.parametrize(
    ("name", "value", "expected"),
    [
        ("EKF2_EV_CTRL", 9, "has bits 1+2+8"),  # no vertical position
        ("EKF2_EV_CTRL", 11, None),  # velocity off: fine
        ("COM_RC_OVERRIDE", 1, "has bit 2"),
        ("COM_RC_OVERRIDE", 2, None),
        ("COM_OF_LOSS_T", 0.05, "in [0.1, 0.5]"),
        ("COM_OBL_RC_ACT", 4, "= 5"),  # Land on its own: no
        ("EKF2_EV_DELAY", 80.0, "in [0, 50]"),
        ("MPC_XY_VEL_MAX", 2.5, ">= 3 (controller.v_max_mps)"),
        ("MPC_ACC_HOR", 2.0, ">= 3 (arena.max_accel_mps2)"),
        ("NAV_DLL_ACT", 2, "= 0"),
        ("MAV_FWDEXTSP", 0, "= 1"),
        ("COM_LOW_BAT_ACT", float("nan"), "= 0"),
    ],
)
def test_each_rule_names_what_it_expected(name: str, value: float, expected: str | None) -> None:
    checks = evaluate(TEAM, facts(SET_UP | {name: value}))
    failed = failures(checks)
    if expected is None:
        assert failed == []
        return
    assert [c.name for c in failed] == [name]
    assert failed[0].expected.startswith(expected), failed[0].expected
    assert f"{name}: FAIL (expected {expected}" in failed[0].line()


def test_team_dependent_rules_follow_the_team_file() -> None:
    fast = dataclasses.replace(
        TEAM, controller=dataclasses.replace(TEAM.controller, v_max_mps=14.0)
    )
    failed = failures(evaluate(fast, facts(dict(SET_UP))))
    assert [(c.name, c.expected) for c in failed] == [
        ("MPC_XY_VEL_MAX", ">= 14 (controller.v_max_mps)")
    ]
    slow_loss = dataclasses.replace(TEAM, safety=dataclasses.replace(TEAM.safety, peer_lost_s=0.3))
    assert [c.name for c in failures(evaluate(slow_loss, facts(dict(SET_UP))))] == ["COM_OF_LOSS_T"]


def test_unreadable_values_identity_version_battery_health_and_arming_fail() -> None:
    params: dict[str, float | str] = dict(SET_UP)
    params["MAV_FWDEXTSP"] = "DOES_NOT_EXIST"
    del params["NAV_DLL_ACT"]
    got = {
        c.name: c
        for c in failures(
            evaluate(
                TEAM,
                facts(
                    params,
                    version=(1, 11, 3),
                    system_id=2,
                    battery_pct=None,
                    healthy=False,
                    armed=True,
                    stand="drone 0 stands 1.20 m from where robot 0 of the team takes off",
                ),
            )
        )
    }
    assert got["MAV_FWDEXTSP"].actual == "unreadable: DOES_NOT_EXIST"
    assert got["NAV_DLL_ACT"].actual == "unreadable: not read"
    assert got["PX4 version"].line() == "PX4 version: FAIL (expected >= 1.12.0, got 1.11.3)"
    assert got["MAVLink system id"].line() == "MAVLink system id: FAIL (expected 1, got 2)"
    assert got["battery"].actual == "unknown"
    assert "1.20 m" in got["stands at its take-off place"].actual
    assert {"autopilot health", "disarmed"} <= set(got)
    low = failures(evaluate(TEAM, facts(dict(SET_UP), battery_pct=29.0)))
    assert [(c.name, c.actual) for c in low] == [("battery", "29 %")]
    unknown = failures(evaluate(TEAM, facts(dict(SET_UP), version="TIMEOUT", system_id="TIMEOUT")))
    assert [c.actual for c in unknown] == ["unknown: TIMEOUT", "TIMEOUT"]


def test_stand_problem_names_the_offset_and_whose_place() -> None:
    spots = [(0.0, 0.0, 1.0), (2.0, 0.0, 1.0)]
    assert stand_problem(0, (0.1, 0.1, 0.0), (0.0, 0.0, 0.0), spots, (0, 0, 0), 0.3) is None
    swapped = stand_problem(0, (2.0, 0.1, 0.0), (0.0, 0.0, 0.0), spots, (0, 0, 0), 0.3)
    assert swapped is not None and "2.00 m" in swapped and "at robot 1's place" in swapped
    away = stand_problem(0, (0.0, 0.0, 0.0), (0.5, 0.0, 0.0), spots, (0, 0, 0), 0.3)
    assert away is not None and "the load lies 0.50 m" in away
    assert "no fresh load pose" in str(stand_problem(0, (0, 0, 0), None, spots, (0, 0, 0), 0.3))


# --- the documentation -----------------------------------------------------------------


def _doc_row(rule: preflight.ParamRule) -> str:
    value = "—" if rule.value is None else (
        str(int(rule.value)) if rule.integer else f"{rule.value:g}"
    )  # fmt: skip
    kind = "INT32" if rule.integer else "REAL32"
    return f"| `{rule.name}` | {kind} | {rule.doc} | {value} | {rule.why} |"


def test_the_documented_table_is_the_checked_one() -> None:
    doc = DOC.read_text()
    rows = [line for line in doc.splitlines() if re.match(r"\| `[A-Z0-9_]+` \|", line)]
    assert rows == [_doc_row(r) for r in PARAMS]


def test_the_params_file_is_generated_from_the_table_and_the_simulator_reads_it() -> None:
    assert preflight.PARAMS_FILE.read_text() == preflight.params_file_text()
    loaded = px4.read_params_file(str(preflight.PARAMS_FILE))
    assert loaded == {r.name: float(r.value) for r in PARAMS if r.value is not None}
    for rule in PARAMS:  # every checked parameter exists in the fake, with PX4's type
        spec = px4.BY_NAME[rule.name]
        assert (spec.type is px4.ParamType.INT32) == rule.integer, rule.name


# --- the fake PX4's parameters -----------------------------------------------------------


def test_boot_values_apply_and_mav_sys_id_is_set_only_at_boot() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    table = px4.ParamTable(core, 1, {"MAV_SYS_ID": 3, "COM_RC_OVERRIDE": 3, "COM_OBL_RC_ACT": 5})
    assert table.system_id == 3 and core.config.rc_override_mask == 3

    def value(name: str) -> float:
        i = table.index_of(name)
        assert i is not None
        return table.value(i)

    assert value("COM_OBL_RC_ACT") == 5 and core.config.offboard_loss_action == "hold"
    i = table.index_of("MAV_SYS_ID")
    assert i is not None and not table.set(i, 4) and table.system_id == 3
    j = table.index_of("EKF2_HGT_REF")
    assert j is not None and value("EKF2_HGT_REF") == 1 and table.set(j, 3)
    assert value("EKF2_HGT_REF") == 3
    assert not table.set(j, 4)  # out of PX4's range
    with pytest.raises(ValueError, match="NOPE: not a parameter"):
        px4.ParamTable(core, 1, {"NOPE": 1})
    with pytest.raises(ValueError, match=r"COM_OBL_RC_ACT: this simulator implements \[0, 4, 5\]"):
        px4.ParamTable(core, 1, {"COM_OBL_RC_ACT": 3})
    with pytest.raises(ValueError, match="EKF2_HGT_REF: an INT32 parameter"):
        px4.ParamTable(core, 1, {"EKF2_HGT_REF": 2.5})


def test_params_file_and_param_options_errors_name_the_line_or_item(tmp_path: Path) -> None:
    bad = tmp_path / "bad.params"
    bad.write_text("# comment\n1\t1\tEKF2_HGT_REF\t3\t9\n")
    with pytest.raises(ValueError, match=r"bad.params:2: EKF2_HGT_REF: type 9, but it is INT32"):
        px4.read_params_file(str(bad))
    bad.write_text("1 1 EKF2_HGT_REF 3\n")
    with pytest.raises(ValueError, match=r"bad.params:1: expected 'VEHICLE COMPONENT NAME"):
        px4.read_params_file(str(bad))
    out = boot_params(str(preflight.PARAMS_FILE), ["1:MAV_SYS_ID=7", "COM_OF_LOSS_T=0.3"], 3)
    assert [v["COM_OF_LOSS_T"] for v in out] == [0.3] * 3
    assert [v.get("MAV_SYS_ID") for v in out] == [None, 7.0, None]
    assert all(v["EKF2_HGT_REF"] == 3 for v in out)
    for item, match in [
        ("EKF2_HGT_REF", "expected"),
        ("3:EKF2_HGT_REF=3", r"vehicle must be in 0\.\.2"),
        ("EKF2_HGT_REF=three", "is not a number"),
        ("EKF2_HGT_REF=9", r"must be in \[0, 3\]"),
    ]:
        with pytest.raises(ValueError, match=match):
            boot_params(None, [item], 3)
