"""Team configuration: defaults, regular platform, TOML round trip, validation, graphs."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle
import re
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from onboard.config import (
    TEAMS_DIR,
    ArenaConfig,
    ConfigError,
    ConsensusPart,
    ControllerConfig,
    GraphConfig,
    LoadConfig,
    Obstacle,
    RobotConfig,
    SafetyConfig,
    TeamConfig,
    Weights,
    cable_circle,
    circumradius,
    dump_team_toml,
    load_team,
    plate_inertia,
    regular_team,
    regular_vertices,
    team_from_dict,
    team_to_dict,
    validate_team,
)
from onboard.config import graph as g
from onboard.config.platform import PlatformTable

# --------------------------------------------------------------------------
# Defaults (paper §IV)
# --------------------------------------------------------------------------


def test_controller_defaults_are_the_papers() -> None:
    c = ControllerConfig()
    w = c.weights
    assert w.p == w.q == (200.0, 200.0, 200.0)
    assert w.v == (8.0, 8.0, 8.0)
    assert w.omega == (0.1, 0.1, 0.1)
    assert w.u == (1.0, 1.0, 1.0)
    assert w.omega_alpha == 0.01
    # P_α (and P_αT) are the one departure: 1, not 0.01 (docs: design, the formation's own
    # motion; tests/component/test_kick.py shows the formation coming back)
    assert w.alpha == w.alpha_terminal == 1.0
    assert c.consensus == (ConsensusPart("position", 20.0), ConsensusPart("angular_velocity", 10.0))
    assert c.alpha_min_rad == pytest.approx(math.pi / 4)
    assert c.alpha_max_rad == pytest.approx(4 * math.pi / 6)
    assert c.a_max_mps2 == 6.0
    assert c.rate_hz == 30.0
    assert c.n_z == 6


def test_robot_and_load_defaults_are_the_papers() -> None:
    robot = RobotConfig(attach_points_m=((0.5, 0.0, 0.0), (0.0, 0.5, 0.0)))
    assert robot.mass_kg == 1.3
    assert robot.cable_lengths_m == (1.1, 1.1)
    assert LoadConfig().mass_kg == 0.338


def test_regular_team_defaults_are_the_papers() -> None:
    team = regular_team(3)
    assert team.n_robots == 3
    assert all(r.mass_kg == 1.3 and r.cable_lengths_m == (1.1, 1.1) for r in team.robots)
    assert team.load.mass_kg == 0.338
    assert team.controller == ControllerConfig()
    assert team.graph == GraphConfig("complete")


def test_missing_keys_take_the_defaults() -> None:
    team = team_from_dict({"name": "t", "platform": {"regular": 3}})
    assert team == regular_team(3, name="t")
    robots = [{"attach_points_m": r["attach_points_m"]} for r in _base()["robots"]]
    explicit = team_from_dict({"name": "t", "robots": robots})
    assert explicit.robots == regular_team(3).robots
    assert explicit.load == LoadConfig()
    assert explicit.controller == ControllerConfig()


# --------------------------------------------------------------------------
# Regular platform
# --------------------------------------------------------------------------


@pytest.mark.parametrize("n", range(3, 13))
def test_regular_team_is_valid_and_reachable(n: int) -> None:
    edge, cable = 0.866, 1.1
    team = regular_team(n, edge_length_m=edge, cable_length_m=cable)
    validate_team(team)
    vertices = np.array(regular_vertices(n, edge))
    assert np.allclose(np.linalg.norm(vertices, axis=1), circumradius(n, edge))
    assert np.allclose(vertices[:, 2], 0.0)
    for i, robot in enumerate(team.robots):
        b1, b2 = (np.array(b) for b in robot.attach_points_m)
        assert np.allclose(b1, vertices[i]) and np.allclose(b2, vertices[(i + 1) % n])
        assert np.linalg.norm(b1 - b2) == pytest.approx(edge, abs=1e-9)
        circle = cable_circle(robot)
        assert circle.radius > 0
        assert np.allclose(circle.center, (b1 + b2) / 2)
        top = circle.point(math.pi / 2)
        assert np.linalg.norm(top - b1) == pytest.approx(cable, abs=1e-9)
        assert np.linalg.norm(top - b2) == pytest.approx(cable, abs=1e-9)
        assert top[2] > 0
        # Robot i hangs over the midpoint of edge i, at azimuth 2πi/N.
        azimuth = math.atan2(circle.center[1], circle.center[0])
        assert math.cos(azimuth - 2 * math.pi * i / n) == pytest.approx(1.0)
        assert float(circle.e[:2] @ circle.center[:2]) > 0


def test_plate_inertia_matches_known_plates() -> None:
    m, a = 0.338, 0.866
    assert plate_inertia(m, 3, a)[2] == pytest.approx(m * a**2 / 12, rel=1e-9)
    assert plate_inertia(m, 4, a)[2] == pytest.approx(m * a**2 / 6, rel=1e-9)
    r = circumradius(1000, 0.01)
    assert plate_inertia(m, 1000, 0.01)[2] == pytest.approx(m * r**2 / 2, rel=1e-4)
    ix, iy, iz = plate_inertia(m, 5, a)
    assert ix == iy == pytest.approx(iz / 2)
    assert regular_team(3).load.inertia_kgm2 == plate_inertia(0.338, 3, 0.866)


# --------------------------------------------------------------------------
# Round trips and shipped files
# --------------------------------------------------------------------------


def _custom_team() -> TeamConfig:
    controller = ControllerConfig(
        horizon_steps=15,
        horizon_s=1.5,
        weights=Weights(p=(1.0, 2.0, 3.0), alpha_terminal=0.5),
        consensus=(ConsensusPart("velocity", 3.0), ConsensusPart("angular_velocity", 1e-3)),
        obstacles=(Obstacle((1.0, -2.0, 0.5), 0.5, 1.0), Obstacle((0.0, 0.0, 3.0), 0.1, 0.25)),
        solve_mode="converged",
        deadline_policy="drop",
        admm_iterations=7,
    )
    graph = GraphConfig("edges", ((0, 1), (1, 2), (2, 3), (3, 4)))
    return regular_team(5, name="custom-5_x", controller=controller, graph=graph)


@pytest.mark.parametrize(
    "team",
    [regular_team(3, name="paper3"), regular_team(8, graph=GraphConfig("line")), _custom_team()],
)
def test_round_trip_through_toml(team: TeamConfig) -> None:
    text = dump_team_toml(team)
    assert team_from_dict(tomllib.loads(text)) == team
    assert team_from_dict(team_to_dict(team)) == team


def test_round_trip_through_file(tmp_path: Path) -> None:
    team = _custom_team()
    path = tmp_path / "custom.toml"
    path.write_text(dump_team_toml(team))
    assert load_team(path) == team
    assert load_team(str(path)) == team


def test_odd_names_are_refused_where_they_are_made() -> None:
    # The writer used to be tested for escaping quotes and control characters in the one
    # free string, the team name; tomli-w writes strings now, and such a name is refused
    # as soon as a team is built with it (it is a Zenoh key segment).
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(regular_team(3), name='a"b\\c\nd\té')
    assert info.value.key == "name" and "Zenoh key segment" in info.value.message


def test_shipped_team_files_load() -> None:
    files = sorted(TEAMS_DIR.glob("*.toml"))
    assert {f.name for f in files} >= {"paper3.toml", "hex6.toml"}
    for path in files:
        validate_team(load_team(path))


def test_paper3_file_is_the_regular_triangle() -> None:
    team = load_team(TEAMS_DIR / "paper3.toml")
    assert team == regular_team(3, name="paper3", graph=GraphConfig("complete"))
    assert [(p.name, p.rho) for p in team.controller.consensus] == [
        ("position", 20.0),
        ("angular_velocity", 10.0),
    ]
    assert "[[robots]]" in (TEAMS_DIR / "paper3.toml").read_text()


def test_paper3_file_is_what_its_header_says_generated_it() -> None:
    text = (TEAMS_DIR / "paper3.toml").read_text()
    body = text[text.index('name = "paper3"') :]
    assert body == dump_team_toml(regular_team(3, name="paper3"))
    assert text[: -len(body)].strip().startswith("# The paper's Fly-Crane")


def test_dump_is_tomli_w_of_team_to_dict() -> None:
    team = _custom_team()
    text = dump_team_toml(team)
    assert text == tomli_w.dumps(team_to_dict(team))
    assert tomllib.loads(text) == team_to_dict(team)
    # plain data only: lists for tuples, nothing a TOML writer would not know
    assert team_to_dict(team)["graph"]["edges"] == [[0, 1], [1, 2], [2, 3], [3, 4]]


def test_hex6_file_is_the_regular_hexagon_on_a_ring() -> None:
    team = load_team(TEAMS_DIR / "hex6.toml")
    assert team == regular_team(6, name="hex6", graph=GraphConfig("ring"))
    assert team.neighbours(0) == (1, 5)


# --------------------------------------------------------------------------
# Rejections: every one names the exact key
# --------------------------------------------------------------------------

_DELETE = object()
_PATH_TOKEN = re.compile(r"([A-Za-z_]\w*)|\[(\d+)\]")


def _base() -> dict[str, Any]:
    return team_to_dict(regular_team(3, name="t"))


def _set(d: Any, path: str, value: Any) -> None:
    """Set (or delete, with _DELETE) the value at a path like ``robots[2].mass_kg``."""
    tokens: list[str | int] = [
        name if name else int(index) for name, index in _PATH_TOKEN.findall(path)
    ]
    for token in tokens[:-1]:
        d = d[token]
    if value is _DELETE:
        del d[tokens[-1]]
    else:
        d[tokens[-1]] = value


def _with(*changes: tuple[str, Any], base: dict[str, Any] | None = None) -> dict[str, Any]:
    d = copy.deepcopy(_base() if base is None else base)
    for path, value in changes:
        _set(d, path, value)
    return d


def _platform(**platform: Any) -> dict[str, Any]:
    return {"name": "t", "platform": {"regular": 3, **platform}}


def _case(case_id: str, document: dict[str, Any], key: str, fragment: str) -> Any:
    """One rejection: ``document`` must fail with ``key`` and a message containing ``fragment``."""
    return pytest.param(document, key, fragment, id=case_id)


def _at(case_id: str, key: str, value: Any, fragment: str) -> Any:
    """Set the value at ``key`` in the valid base document; the error must name ``key``."""
    return _case(case_id, _with((key, value)), key, fragment)


def _edges(*edges: list[int]) -> dict[str, Any]:
    return _with(("graph.kind", "edges"), ("graph.edges", list(edges)))


def _obstacle(radius_m: float, safe_distance_m: float, **extra: Any) -> dict[str, Any]:
    return {
        "center_m": [0, 0, 0],
        "radius_m": radius_m,
        "safe_distance_m": safe_distance_m,
        **extra,
    }


def _consensus(*parts: str) -> list[dict[str, Any]]:
    return [{"name": p, "rho": 1.0} for p in parts]


#: Safety fields with an upper bound as well: (0, bound).
_SAFETY_BANDS = {"battery_hold_pct": 100, "battery_land_pct": 100, "max_load_tilt_deg": 180}

REJECTIONS = [
    # Unknown keys, with a suggestion of the closest known key.
    _at("unknown-top", "nmae", "x", "did you mean 'name'"),
    _at("unknown-robot", "robots[1].mass", 1.0, "did you mean 'mass_kg'"),
    _at("unknown-weight", "controller.weights.omgea", 1.0, "did you mean 'omega'"),
    _at("unknown-graph", "graph.edge", [], "did you mean 'edges'"),
    _at("unknown-controller", "controller.horizon", 1.0, "did you mean 'horizon_s'"),
    _case("unknown-top-platform", _with(("platfrom", {})), "platfrom", "'platform'"),
    _case(
        "unknown-platform",
        _platform(edge_length=1.0),
        "platform.edge_length",
        "did you mean 'edge_length_m'",
    ),
    _case(
        "unknown-obstacle",
        _with(("controller.obstacles", [_obstacle(0.1, 1.0, r=1)])),
        "controller.obstacles[0].r",
        "unknown key 'r'",
    ),
    # Wrong types (bool is not a number) and non-finite numbers.
    _at("bool-mass", "robots[0].mass_kg", True, "expected a number"),
    _at("str-mass", "load.mass_kg", "0.3", "expected a number"),
    _case(
        "bool-in-vector",
        _with(("load.inertia_kgm2", [0.1, True, 0.1])),
        "load.inertia_kgm2[1]",
        "expected a number",
    ),
    _at("short-vector", "load.inertia_kgm2", [0.1, 0.1], "expected 3 entries, got 2"),
    _at("scalar-for-vector", "controller.weights.p", 1.0, "expected an array"),
    _at("table-expected", "controller", 3, "expected a table"),
    _at("robots-not-array", "robots", {"a": 1}, "expected an array"),
    _at("float-horizon-steps", "controller.horizon_steps", 20.0, "expected an integer"),
    _at("nan", "load.mass_kg", math.nan, "must be finite"),
    _at("inf", "controller.horizon_s", math.inf, "must be finite"),
    _at("inf-in-vector", "robots[2].attach_points_m[1][0]", -math.inf, "must be finite"),
    _at("name-not-str", "name", 3, "expected a string"),
    # Missing required keys.
    _at("missing-name", "name", _DELETE, "missing required key"),
    _case("missing-robots", {"name": "t"}, "robots", "missing required key"),
    _at("missing-attach", "robots[1].attach_points_m", _DELETE, "missing required key"),
    _at("missing-rho", "controller.consensus[1].rho", _DELETE, "missing required key"),
    # Team size and the [platform] shorthand.
    _case("two-robots", _with(("robots", _base()["robots"][:2])), "robots", "at least 3"),
    _case("regular-2", _platform(regular=2), "platform.regular", "must be >= 3"),
    _case("regular-float", _platform(regular=3.0), "platform.regular", "expected an integer"),
    _case("platform-and-robots", {**_base(), "platform": {"regular": 3}}, "platform", "not both"),
    _case("platform-edge", _platform(edge_length_m=0), "platform.edge_length_m", "must be > 0"),
    _case(
        "platform-short-cables",
        _platform(cable_length_m=0.4),
        "platform.cable_length_m",
        "edge_length_m / 2",
    ),
    _case("platform-load-mass", {**_platform(), "load": {"mass_kg": -1}}, "load.mass_kg", "> 0"),
    # Non-positive lengths, masses, inertia, rates, horizon, rho.
    _at("negative-cable", "robots[2].cable_lengths_m", [1.1, -1.0], "must be > 0, got -1.0"),
    _at("zero-robot-mass", "robots[0].mass_kg", 0, "must be > 0"),
    _at("zero-load-mass", "load.mass_kg", 0.0, "must be > 0"),
    _at("zero-inertia", "load.inertia_kgm2", [0.01, 0.0, 0.02], "must be > 0"),
    _at("negative-weight", "controller.weights.v", [8, -1, 8], "must be >= 0"),
    _at("zero-rate", "controller.rate_hz", 0, "must be > 0"),
    _at("negative-horizon", "controller.horizon_s", -1.0, "must be > 0"),
    _at("horizon-steps-1", "controller.horizon_steps", 1, "must be >= 2"),
    _at("zero-rho", "controller.consensus[0].rho", 0, "must be > 0"),
    _at("zero-tol", "controller.converged_tol", 0.0, "must be > 0"),
    _at("admm-zero", "controller.admm_iterations", 0, "must be >= 1"),
    _at("a-max-zero", "controller.a_max_mps2", 0.0, "must be > 0"),
    _at("v-max-negative", "controller.v_max_mps", -3, "must be > 0"),
    # Unreachable attachment geometry (onboard.config.geometry.cable_circle).
    _at("short-cables", "robots[1].cable_lengths_m", [0.2, 0.2], "cannot both be taut"),
    _at("unequal-cables", "robots[0].cable_lengths_m", [0.1, 1.1], "cannot both be taut"),
    _at("coincident", "robots[1].attach_points_m", [[0.5, 0, 0], [0.5, 0, 0]], "coincide"),
    _at("vertical", "robots[1].attach_points_m", [[0.5, 0, 0], [0.5, 0, 0.3]], "vertically"),
    _at("centre-on-axis", "robots[0].attach_points_m", [[0.3, 0, 0], [-0.3, 0, 0]], "z axis"),
    # Cable-angle bounds (5) and the nominal angle of (9).
    _at("alpha-order", "controller.alpha_min_rad", 2.5, "must be < alpha_max_rad"),
    _at("alpha-min-zero", "controller.alpha_min_rad", 0.0, "must be in (0, π)"),
    _at("alpha-max-pi", "controller.alpha_max_rad", math.pi, "must be in (0, π)"),
    _at("alpha-nominal-below", "controller.alpha_nominal_rad", 0.5, "[alpha_min_rad, alpha_max"),
    _at("alpha-nominal-above", "controller.alpha_nominal_rad", 2.5, "[alpha_min_rad, alpha_max"),
    # Obstacles.
    _case(
        "obstacle-inside",
        _with(("controller.obstacles", [_obstacle(0.5, 1.0), _obstacle(0.5, 0.5)])),
        "controller.obstacles[1].safe_distance_m",
        "must be > radius_m",
    ),
    _case(
        "obstacle-radius",
        _with(("controller.obstacles", [_obstacle(0.0, 1.0)])),
        "controller.obstacles[0].radius_m",
        "must be > 0",
    ),
    # Consensus parts.
    _at("empty-consensus", "controller.consensus", [], "at least one"),
    _at("duplicate-consensus", "controller.consensus[1].name", "position", "duplicate"),
    _at("unknown-consensus", "controller.consensus[0].name", "attitude", "unknown value"),
    _at(
        "consensus-no-omega",
        "controller.consensus",
        _consensus("position", "velocity"),
        "cannot pin the load trajectory",
    ),
    _at(
        "consensus-only-omega",
        "controller.consensus",
        _consensus("angular_velocity"),
        "'position' or 'velocity'",
    ),
    # Graph.
    _at("graph-kind", "graph.kind", "rings", "did you mean 'ring'"),
    _at("edges-without-kind", "graph.edges", [[0, 1]], "only used with kind = 'edges'"),
    _case("edge-self-loop", _edges([0, 1], [2, 2], [1, 2]), "graph.edges[1]", "self-loop"),
    _case("edge-out-of-range", _edges([0, 1], [1, 3]), "graph.edges[1]", "outside 0..2"),
    _case("edge-negative", _edges([0, 1], [-1, 2]), "graph.edges[1]", "outside 0..2"),
    _case("edge-duplicate", _edges([0, 1], [1, 0], [1, 2]), "graph.edges[1]", "duplicate"),
    _case("edge-not-pair", _edges([0, 1, 2]), "graph.edges[0]", "expected 2 entries"),
    _case("edge-float", _edges([0, 1.0]), "graph.edges[0][1]", "expected an integer"),  # type: ignore[list-item]
    _case("disconnected", _edges([0, 1]), "graph.edges", "robots [2] cannot reach robot 0"),
    _case("no-edges", _edges(), "graph.edges", "disconnected"),
    # Timing, names, enumerations.
    _at("slow-rate", "controller.rate_hz", 0.5, "longer than the horizon"),
    _at("empty-name", "name", "", "Zenoh key segment"),
    _at("slash-name", "name", "team/1", "Zenoh key segment"),
    _at("space-name", "name", "team 1", "Zenoh key segment"),
    _at("wildcard-name", "name", "team*", "Zenoh key segment"),
    _at("deadline-policy", "controller.deadline_policy", "later", "unknown value 'later'"),
    _at("solve-mode", "controller.solve_mode", "exact", "unknown value 'exact'"),
    _at("solve-mode-type", "controller.solve_mode", 1, "expected one of"),
    # Safety thresholds (docs/design.md §8): every one > 0, and consistent with the controller.
    *(
        _at(f"safety-zero-{f.name}", f"safety.{f.name}", 0.0, "must be > 0, got 0.0")
        for f in dataclasses.fields(SafetyConfig)
        if f.name not in _SAFETY_BANDS and f.name != "gs_timeout_s"  # 0: the watchdog off
    ),
    *(
        _at(f"safety-zero-{name}", f"safety.{name}", 0.0, f"must be in (0, {hi}), got 0.0")
        for name, hi in _SAFETY_BANDS.items()
    ),
    _at("safety-battery-order", "safety.battery_land_pct", 40.0, "must be < battery_hold_pct"),
    _at("safety-negative-gs", "safety.gs_timeout_s", -1.0, "must be >= 0, got -1.0"),
    _at("safety-negative", "safety.mocap_timeout_s", -0.25, "must be > 0, got -0.25"),
    _at("safety-nan", "safety.plan_reuse_s", math.nan, "must be finite"),
    _at("safety-bool", "safety.peer_lost_s", True, "expected a number"),
    _at("safety-str", "safety.max_start_delay_s", "30", "expected a number"),
    _at("safety-unknown", "safety.peer_lost", 0.5, "did you mean 'peer_lost_s'"),
    _at("safety-not-table", "safety", 0.5, "expected a table"),
    _at("safety-deadline-tick", "safety.iteration_deadline_s", 0.04, "control period"),
    _at("safety-peer-lost-tick", "safety.peer_lost_s", 0.02, "control period"),
    _at("safety-reuse-horizon", "safety.plan_reuse_s", 1.0, "must be < horizon_s"),
    _at("safety-alpha-margin", "safety.alpha_margin_rad", 0.7, "always near a bound"),
]


@pytest.mark.parametrize(("document", "key", "fragment"), REJECTIONS)
def test_rejection_names_the_key(document: dict[str, Any], key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        team_from_dict(document, source="case.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"{key}: ")
    assert fragment in info.value.message
    assert str(info.value).endswith("(in case.toml)")


def test_base_document_is_valid() -> None:
    """The rejections above are only meaningful if the unmodified document passes."""
    assert team_from_dict(_base()) == regular_team(3, name="t")
    assert team_from_dict(_platform()) == regular_team(3, name="t")


def test_platform_shorthand_uses_the_load_table() -> None:
    doc = {**_platform(regular=4, edge_length_m=1.0), "load": {"mass_kg": 0.5}}
    assert team_from_dict(doc).load.inertia_kgm2 == plate_inertia(0.5, 4, 1.0)
    doc["load"] = {"inertia_kgm2": [1.0, 2.0, 3.0], "initial_position_m": [0, 0, 0.675]}
    load = team_from_dict(doc).load
    assert load == LoadConfig(inertia_kgm2=(1.0, 2.0, 3.0), initial_position_m=(0.0, 0.0, 0.675))


def test_ints_are_accepted_for_floats() -> None:
    team = team_from_dict(_with(("robots[0].mass_kg", 2), ("controller.rate_hz", 50)))
    assert team.robots[0].mass_kg == 2.0 and isinstance(team.robots[0].mass_kg, float)
    assert isinstance(team.controller.rate_hz, float)


def test_load_team_reports_file_and_toml_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(dump_team_toml(regular_team(3)).replace("rate_hz = 30.0", "rate_hz = -30.0"))
    with pytest.raises(ConfigError, match=r"^controller\.rate_hz: must be > 0") as info:
        load_team(bad)
    assert str(bad) in str(info.value)
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(ConfigError) as info:
        load_team(broken)
    assert info.value.key == "<root>" and "TOML" in info.value.message


def test_non_mapping_document_is_rejected() -> None:
    with pytest.raises(ConfigError) as info:
        team_from_dict([1, 2, 3])  # type: ignore[arg-type]
    assert info.value.key == "<root>"


# Whole messages, as they were before the schema moved onto pydantic: key path, words, value, file.
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            ("robots[2].cable_lengths_m", [1.1, -1.0]),
            "robots[2].cable_lengths_m: must be > 0, got -1.0",
        ),
        (("robots[0].mass_kg", 0), "robots[0].mass_kg: must be > 0, got 0.0"),
        (("controller.horizon_steps", 1), "controller.horizon_steps: must be >= 2, got 1"),
        (("controller.alpha_max_rad", 4), "controller.alpha_max_rad: must be in (0, π), got 4.0"),
        (
            ("controller.weights.omgea", 1),
            "controller.weights.omgea: unknown key 'omgea'; did you mean 'omega'?",
        ),
        (
            ("load.inertia_kgm2", [0.1, True, 0.1]),
            "load.inertia_kgm2[1]: expected a number, got bool True",
        ),
        (("load.inertia_kgm2", [0.1, 0.1]), "load.inertia_kgm2: expected 3 entries, got 2"),
        (
            ("robots[1].attach_points_m", [[0, 1]]),
            "robots[1].attach_points_m: expected 2 entries, got 1",
        ),
        (
            ("robots[2].attach_points_m[1][0]", -math.inf),
            "robots[2].attach_points_m[1][0]: must be finite, got -inf",
        ),
        (("load.mass_kg", 10**400), "load.mass_kg: must be finite, got " + "1" + "0" * 56 + "..."),
        (
            ("controller.consensus[1].rho", _DELETE),
            "controller.consensus[1].rho: missing required key",
        ),
        (("graph.kind", "rings"), "graph.kind: unknown value 'rings'; did you mean 'ring'?"),
        (
            ("graph.kind", 1),
            "graph.kind: expected one of 'complete', 'ring', 'line', 'edges', got int 1",
        ),
        (("safety", 0.5), "safety: expected a table, got float 0.5"),
        (("robots", {"a": 1}), "robots: expected an array, got dict {'a': 1}"),
    ],
)
def test_rejection_messages_are_whole(change: tuple[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        team_from_dict(_with(change), source="team.toml")
    assert str(info.value) == f"{message} (in team.toml)"


def test_unknown_keys_are_reported_first() -> None:
    # A misspelt key leaves its field at the default; that is the error to see first.
    doc = _with(("name", _DELETE), ("robots[0].mass_kg", -1.0), ("safety.peer_lost", 0.5))
    doc["nmae"] = "t"
    with pytest.raises(ConfigError) as info:
        team_from_dict(doc)
    assert info.value.key == "nmae"
    del doc["nmae"]
    with pytest.raises(ConfigError) as info:
        team_from_dict(doc)
    assert info.value.key == "safety.peer_lost"
    assert info.value.message == "unknown key 'peer_lost'; did you mean 'peer_lost_s'?"
    del doc["safety"]["peer_lost"]
    with pytest.raises(ConfigError) as info:  # then document order
        team_from_dict(doc)
    assert info.value.key == "name"


def test_unknown_root_key_may_be_the_platform_shorthand() -> None:
    with pytest.raises(ConfigError) as info:
        team_from_dict({"name": "t", "platfom": {"regular": 3}})
    assert info.value.message == "unknown key 'platfom'; did you mean 'platform'?"


#: The ranges of the old range table, each now declared beside its field; building the
#: class with a value just outside gives the message the table gave.
RANGES: list[tuple[Any, str, Any, str]] = [
    (RobotConfig, "cable_lengths_m", (1.1, 0.0), "must be > 0, got 0.0"),
    (RobotConfig, "mass_kg", 0.0, "must be > 0, got 0.0"),
    (LoadConfig, "mass_kg", -1, "must be > 0, got -1.0"),
    (LoadConfig, "inertia_kgm2", (0.1, 0.1, 0.0), "must be > 0, got 0.0"),
    *(
        (
            Weights,
            f.name,
            (1.0, -1.0, 1.0) if f.type.startswith("Triple") else -1.0,
            "must be >= 0, got -1.0",
        )
        for f in dataclasses.fields(Weights)
    ),
    (ConsensusPart, "rho", 0.0, "must be > 0, got 0.0"),
    (Obstacle, "radius_m", 0.0, "must be > 0, got 0.0"),
    (Obstacle, "safe_distance_m", -1.0, "must be > 0, got -1.0"),
    (ControllerConfig, "horizon_steps", 1, "must be >= 2, got 1"),
    (ControllerConfig, "horizon_s", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "alpha_min_rad", 0.0, "must be in (0, π), got 0.0"),
    (ControllerConfig, "alpha_max_rad", math.pi, f"must be in (0, π), got {math.pi!r}"),
    (ControllerConfig, "alpha_nominal_rad", -1.0, "must be in (0, π), got -1.0"),
    (ControllerConfig, "alpha_tightening_rad", -0.01, "must be >= 0, got -0.01"),
    (ControllerConfig, "min_separation_m", -0.1, "must be >= 0, got -0.1"),
    (ControllerConfig, "a_max_mps2", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "v_max_mps", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "rate_hz", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "dual_memory_s", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "admm_iterations", 0, "must be >= 1, got 0"),
    (ControllerConfig, "converged_tol", 0.0, "must be > 0, got 0.0"),
    (ControllerConfig, "converged_max_iter", 0, "must be >= 1, got 0"),
    (ControllerConfig, "robot_state_tolerance_m", -0.1, "must be >= 0, got -0.1"),
    (ControllerConfig, "setpoint_lead_s", -0.1, "must be >= 0, got -0.1"),
    *(
        (SafetyConfig, f.name, 0.0, "must be > 0, got 0.0")
        for f in dataclasses.fields(SafetyConfig)
        if f.name not in _SAFETY_BANDS and f.name != "gs_timeout_s"
    ),
    *(
        (SafetyConfig, name, hi, f"must be in (0, {hi}), got {hi:.1f}")
        for name, hi in _SAFETY_BANDS.items()
    ),
    (SafetyConfig, "gs_timeout_s", -0.5, "must be >= 0, got -0.5"),
    (ArenaConfig, "margin_m", 0.0, "must be > 0, got 0.0"),
    (ArenaConfig, "max_speed_mps", -1.0, "must be > 0, got -1.0"),
    (ArenaConfig, "max_accel_mps2", 0.0, "must be > 0, got 0.0"),
    (PlatformTable, "regular", 2, "must be >= 3, got 2"),
    (PlatformTable, "edge_length_m", 0.0, "must be > 0, got 0.0"),
    (PlatformTable, "cable_length_m", 0.0, "must be > 0, got 0.0"),
    (PlatformTable, "robot_mass_kg", 0.0, "must be > 0, got 0.0"),
]

_VALID: dict[Any, Any] = {
    RobotConfig: regular_team(3).robots[0],
    LoadConfig: LoadConfig(),
    Weights: Weights(),
    ConsensusPart: ConsensusPart("position", 1.0),
    Obstacle: Obstacle((0.0, 0.0, 0.0), 0.5, 1.0),
    ControllerConfig: ControllerConfig(),
    SafetyConfig: SafetyConfig(),
    ArenaConfig: ArenaConfig(),
    PlatformTable: PlatformTable(3),
}


@pytest.mark.parametrize(
    ("cls", "name", "value", "message"), RANGES, ids=[f"{c.__name__}.{n}" for c, n, _, _ in RANGES]
)
def test_ranges_beside_their_fields_are_enforced(
    cls: Any, name: str, value: Any, message: str
) -> None:
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(_VALID[cls], **{name: value})  # replace builds, so it validates
    assert str(info.value) == f"{name}: {message} (in {cls.__name__})"


def test_every_declared_range_is_in_the_table() -> None:
    ranged = re.compile(r"\b(Positive|NonNegative|Angle)\b|Field\(")
    declared = {
        (cls, f.name)
        for cls in _VALID
        for f in dataclasses.fields(cls)
        if ranged.search(str(f.type))
    }
    assert declared == {(cls, name) for cls, name, _, _ in RANGES}


def test_numbers_are_strict_and_arrays_ordered() -> None:
    controller = dataclasses.replace(ControllerConfig(), rate_hz=50, horizon_s=2)
    assert controller.rate_hz == 50.0 and isinstance(controller.rate_hz, float)
    bad: Any
    for bad, words in [(True, "expected a number, got bool True"), ("30", "expected a number")]:
        with pytest.raises(ConfigError, match=f"^rate_hz: {words}"):
            dataclasses.replace(controller, rate_hz=bad)
    with pytest.raises(ConfigError, match=r"^rate_hz: must be finite, got inf"):
        dataclasses.replace(controller, rate_hz=math.inf)
    with pytest.raises(ConfigError, match=r"^horizon_steps: expected an integer, got float 20.0"):
        dataclasses.replace(controller, horizon_steps=20.0)  # type: ignore[arg-type]
    # a set (or generator) has no fixed order: edges and consensus parts are hashed in order
    with pytest.raises(ConfigError, match=r"^edges: expected an array, got set"):
        GraphConfig("edges", {(0, 1), (1, 2)})  # type: ignore[arg-type]
    centre: Any = [1, 2, 3]  # a TOML array of ints
    assert Obstacle(centre, 0.1, 0.2).center_m == (1.0, 2.0, 3.0)


def test_unknown_keyword_gets_a_suggestion_in_code_too() -> None:
    misspelt: dict[str, Any] = {"horizon": 1.0}
    with pytest.raises(ConfigError) as info:
        ControllerConfig(**misspelt)
    assert (
        str(info.value)
        == "horizon: unknown key 'horizon'; did you mean 'horizon_s'? (in ControllerConfig)"
    )


def test_configs_stay_frozen_hashable_dataclasses() -> None:
    team = _custom_team()
    assert dataclasses.is_dataclass(team) and [f.name for f in dataclasses.fields(team)] == [
        "name",
        "robots",
        "load",
        "controller",
        "graph",
        "safety",
        "arena",
        "vision",
    ]
    with pytest.raises(dataclasses.FrozenInstanceError):
        team.name = "x"  # type: ignore[misc]
    same = team_from_dict(team_to_dict(team))
    assert same == team and hash(same) == hash(team) and repr(same) == repr(team)
    assert copy.deepcopy(team) == team
    assert pickle.loads(pickle.dumps(team)) == team


# --------------------------------------------------------------------------
# Safety section (docs/design.md §8)
# --------------------------------------------------------------------------


def test_safety_defaults() -> None:
    s = SafetyConfig()
    assert (s.peer_lost_s, s.mocap_timeout_s, s.plan_reuse_s) == (0.5, 0.5, 0.3)
    assert s.iteration_deadline_s == 0.004
    assert (s.takeoff_height_m, s.load_settled_speed_mps, s.load_settled_s) == (1.0, 0.05, 1.0)
    assert (s.alpha_margin_rad, s.max_start_delay_s) == (0.05, 30.0)
    assert regular_team(3).safety == s
    assert team_from_dict({"name": "t", "platform": {"regular": 3}}).safety == s
    doc = _base()
    del doc["safety"]
    assert team_from_dict(doc).safety == s


def test_safety_partial_table_takes_the_other_defaults() -> None:
    team = team_from_dict(_with(("safety", {"peer_lost_s": 1, "takeoff_height_m": 0.5})))
    assert team.safety == SafetyConfig(peer_lost_s=1.0, takeoff_height_m=0.5)
    assert isinstance(team.safety.peer_lost_s, float)


def test_safety_round_trip(tmp_path: Path) -> None:
    safety = SafetyConfig(
        peer_lost_s=0.75,
        mocap_timeout_s=0.1,
        plan_reuse_s=0.2,
        iteration_deadline_s=0.005,
        takeoff_height_m=1.25,
        load_settled_speed_mps=0.02,
        load_settled_s=2.5,
        alpha_margin_rad=0.1,
        max_start_delay_s=5.0,
    )
    team = dataclasses.replace(regular_team(4, name="s4"), safety=safety)
    text = dump_team_toml(team)
    assert "[safety]" in text and "iteration_deadline_s = 0.005" in text
    assert team_from_dict(tomllib.loads(text)) == team
    assert team_to_dict(team)["safety"]["max_start_delay_s"] == 5.0
    path = tmp_path / "s4.toml"
    path.write_text(text)
    assert load_team(path).safety == safety


def test_paper3_file_lists_the_safety_defaults() -> None:
    raw = tomllib.loads((TEAMS_DIR / "paper3.toml").read_text())
    assert raw["safety"] == dataclasses.asdict(SafetyConfig())


def test_load_team_names_the_bad_safety_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    text = dump_team_toml(regular_team(3)).replace("peer_lost_s = 0.5", "peer_lost_s = -1.0")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"^safety\.peer_lost_s: must be > 0, got -1\.0"):
        load_team(bad)


# Teams built in code


def _replace_controller(**changes: Any) -> TeamConfig:
    team = regular_team(3)
    return dataclasses.replace(team, controller=dataclasses.replace(team.controller, **changes))


# The dataclasses check themselves when they are built (their constructor, which
# dataclasses.replace calls), so a bad value is refused where it is made: the key is the
# field of the class being built and the source names that class. (validate_team used to
# find these afterwards, naming the key from the team down.)
@pytest.mark.parametrize(
    ("build", "key", "source"),
    [
        (lambda: _replace_controller(horizon_steps=1), "horizon_steps", "ControllerConfig"),
        (
            lambda: _replace_controller(consensus=(ConsensusPart("velocity", 1.0),)),
            "consensus",
            "ControllerConfig",
        ),
        (lambda: _replace_controller(alpha_max_rad=0.5), "alpha_min_rad", "ControllerConfig"),
        (lambda: _replace_controller(solve_mode="fast"), "solve_mode", "ControllerConfig"),
        (lambda: dataclasses.replace(regular_team(3), name="a.b"), "name", "TeamConfig"),
        (
            lambda: dataclasses.replace(regular_team(3), robots=regular_team(3).robots[:2]),
            "robots",
            "TeamConfig",
        ),
        (lambda: LoadConfig(mass_kg=True), "mass_kg", "LoadConfig"),
        (lambda: SafetyConfig(mocap_timeout_s=0.0), "mocap_timeout_s", "SafetyConfig"),
        (
            lambda: dataclasses.replace(regular_team(3), safety=SafetyConfig(plan_reuse_s=2.0)),
            "safety.plan_reuse_s",
            "TeamConfig",
        ),
        (
            lambda: dataclasses.replace(
                regular_team(3), graph=GraphConfig("edges", ((0, 1), (0, 1)))
            ),
            "graph.edges[1]",
            "TeamConfig",
        ),
        (lambda: RobotConfig(((0.5, 0, 0), (0.5, 0, 0))), "attach_points_m", "RobotConfig"),
    ],
)
def test_code_built_configs_are_checked_where_they_are_made(
    build: Callable[[], object], key: str, source: str
) -> None:
    with pytest.raises(ConfigError) as info:
        build()
    assert info.value.key == key
    assert str(info.value) == f"{key}: {info.value.message} (in {source})"


def test_validate_team_checks_the_whole_team_again() -> None:
    team = regular_team(3)
    validate_team(team)
    # Only a change behind the frozen dataclass's back gets past the constructor.
    object.__setattr__(team.controller, "horizon_steps", 1)
    with pytest.raises(ConfigError) as info:
        validate_team(team)
    assert info.value.key == "controller.horizon_steps"
    assert str(info.value) == "controller.horizon_steps: must be >= 2, got 1"


def test_regular_team_rejects_bad_arguments() -> None:
    with pytest.raises(ConfigError) as info:
        regular_team(2)
    assert info.value.key == "platform.regular"
    with pytest.raises(ConfigError) as info:
        regular_team(4, robot_mass_kg=-1.0)
    assert info.value.key == "platform.robot_mass_kg"
    with pytest.raises(ConfigError) as info:
        regular_team(4, name="bad name")
    assert info.value.key == "name"
    with pytest.raises(ConfigError) as info:
        regular_team(3, graph=GraphConfig("edges", ((0, 1),)))
    assert info.value.key == "graph.edges"


# --------------------------------------------------------------------------
# Graphs
# --------------------------------------------------------------------------


def test_complete_graph() -> None:
    edges = g.graph_edges(GraphConfig("complete"), 4)
    assert edges == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    assert g.neighbours(edges, 4) == ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
    assert len(g.graph_edges(GraphConfig("complete"), 9)) == 36


def test_ring_graph() -> None:
    edges = g.graph_edges(GraphConfig("ring"), 5)
    assert edges == ((0, 1), (0, 4), (1, 2), (2, 3), (3, 4))
    assert g.neighbours(edges, 5)[0] == (1, 4)
    assert g.graph_edges(GraphConfig("ring"), 3) == ((0, 1), (0, 2), (1, 2))
    with pytest.raises(ValueError, match="at least 3"):
        g.graph_edges(GraphConfig("ring"), 2)


def test_line_graph() -> None:
    edges = g.graph_edges(GraphConfig("line"), 4)
    assert edges == ((0, 1), (1, 2), (2, 3))
    assert g.neighbours(edges, 4) == ((1,), (0, 2), (1, 3), (2,))


def test_explicit_edges_are_normalised() -> None:
    graph = GraphConfig("edges", ((3, 1), (0, 1), (2, 0), (1, 3)))
    assert g.graph_edges(graph, 4) == ((0, 1), (0, 2), (1, 3))
    with pytest.raises(ValueError, match="self-loop"):
        g.graph_edges(GraphConfig("edges", ((1, 1),)), 3)
    with pytest.raises(ValueError, match="outside"):
        g.graph_edges(GraphConfig("edges", ((0, 3),)), 3)


def test_neighbours_are_sorted_whatever_the_edge_order() -> None:
    edges = ((0, 17), (0, 9), (0, 1), (0, 33))
    assert g.neighbours(edges, 34)[0] == (1, 9, 17, 33)
    assert g.neighbours(edges, 34)[9] == (0,)
    assert g.neighbours(edges, 34)[2] == ()


@pytest.mark.parametrize(
    ("edges", "n", "connected"),
    [
        ((), 1, True),
        ((), 2, False),
        (((0, 1), (1, 2)), 3, True),
        (((0, 1), (2, 3)), 4, False),
        (((0, 1), (2, 3), (1, 2)), 4, True),
        (((0, 1), (1, 2), (0, 2)), 4, False),
    ],
)
def test_is_connected(edges: tuple[tuple[int, int], ...], n: int, connected: bool) -> None:
    assert g.is_connected(edges, n) is connected


@pytest.mark.parametrize("kind", ["complete", "ring", "line"])
@pytest.mark.parametrize("n", [3, 4, 7, 12])
def test_builtin_graphs_are_connected(kind: str, n: int) -> None:
    edges = g.graph_edges(GraphConfig(kind), n)  # type: ignore[arg-type]
    assert g.is_connected(edges, n)
    assert all(i < j for i, j in edges) and list(edges) == sorted(set(edges))


def test_team_edges_and_neighbours() -> None:
    team = regular_team(6, graph=GraphConfig("ring"))
    assert team.edges() == g.graph_edges(GraphConfig("ring"), 6)
    assert [team.neighbours(i) for i in range(6)] == [
        (1, 5),
        (0, 2),
        (1, 3),
        (2, 4),
        (3, 5),
        (0, 4),
    ]
    with pytest.raises(IndexError):
        team.neighbours(6)


@pytest.mark.parametrize("key", ["position_std_m", "angle_std_rad"])
def test_vision_noise_must_be_positive_and_is_named(key: str) -> None:
    with pytest.raises(ConfigError, match=rf"vision\.{key}: must be > 0"):
        team_from_dict({"name": "t", "platform": {"regular": 3}, "vision": {key: 0.0}})
