"""The systemd unit of the onboard service: required settings, and `systemd-analyze verify`."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).resolve().parents[2] / "systemd"
UNIT = SYSTEMD / "flycrane-onboard@.service"
ENV_EXAMPLE = SYSTEMD / "flycrane-onboard.env.example"
README = SYSTEMD / "README.md"
ENV_KEYS = {
    "FLYCRANE_TEAM",
    "FLYCRANE_MAVLINK",
    "FLYCRANE_ZENOH_CONFIG",
    "FLYCRANE_LOG_DIR",
    "FLYCRANE_FORWARD_VISION",
    "FLYCRANE_SYSTEM_ID",
}
#: Keys the unit splits at spaces (``$KEY``): each is empty or whole options.
SPLIT_KEYS = {"FLYCRANE_FORWARD_VISION", "FLYCRANE_SYSTEM_ID"}

Unit = dict[str, dict[str, list[str]]]


def parse_unit(text: str) -> Unit:
    """Sections → key → every value in order (systemd allows repeated keys)."""
    unit: Unit = {}
    section: dict[str, list[str]] | None = None
    lines = iter(text.splitlines())
    for raw in lines:
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        while line.endswith("\\"):  # continuation line
            line = line[:-1] + " " + next(lines).strip()
        if line.startswith("[") and line.endswith("]"):
            section = unit.setdefault(line[1:-1], defaultdict(list))
            continue
        assert section is not None, f"assignment outside a section: {raw!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not an assignment: {raw!r}"
        section[key.strip()].append(value.strip())
    return unit


def parse_env_file(text: str) -> dict[str, str]:
    env = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not an assignment: {raw!r}"
        env[key.strip()] = value.strip()
    return env


@pytest.fixture(scope="module")
def unit() -> Unit:
    return parse_unit(UNIT.read_text())


def one(unit: Unit, section: str, key: str) -> str:
    values = unit[section].get(key, [])
    assert len(values) == 1, f"[{section}] {key}: expected one value, got {values}"
    return values[0]


def words(unit: Unit, section: str, key: str) -> list[str]:
    return [w for v in unit[section].get(key, []) for w in v.split()]


def environment(unit: Unit) -> dict[str, str]:
    env = {}
    for value in unit["Service"].get("Environment", []):
        for assignment in shlex.split(value):
            k, _, v = assignment.partition("=")
            env[k] = v
    return env


def seconds(value: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", value)
    assert m, f"not a simple time span: {value!r}"
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m.group(2)]


def specifiers(text: str, instance: str) -> str:
    """The unit specifiers used here, as systemd expands them for a system service."""
    for spec, value in {
        "%i": instance,
        "%I": instance,
        "%C": "/var/cache",
        "%L": "/var/log",
    }.items():
        text = text.replace(spec, value)
    return text


def runtime_environment(unit: Unit, env_file: dict[str, str], instance: str) -> dict[str, str]:
    """Environment= (specifiers expanded), overridden by EnvironmentFile= (taken verbatim)."""
    env = {k: specifiers(v, instance) for k, v in environment(unit).items()}
    return {**env, **env_file}


def expand_exec_start(unit: Unit, env: dict[str, str], instance: str) -> list[str]:
    """ExecStart as systemd would run it: specifiers, then ${VAR} (one word) and $VAR (split)."""
    argv: list[str] = []
    for token in shlex.split(specifiers(one(unit, "Service", "ExecStart"), instance)):
        if m := re.fullmatch(r"\$\{(\w+)\}", token):
            argv.append(env.get(m.group(1), ""))
        elif m := re.fullmatch(r"\$(\w+)", token):
            argv.extend(env.get(m.group(1), "").split())
        else:
            argv.append(token)
    return argv


# --- the required settings ------------------------------------------------------------


def test_notify_watchdog_and_restart(unit: Unit) -> None:
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert 0.5 <= seconds(one(unit, "Service", "WatchdogSec")) <= 5.0
    assert one(unit, "Service", "Restart") == "on-failure"
    assert 0.1 <= seconds(one(unit, "Service", "RestartSec")) <= 10.0
    # A crash loop is bounded: at most Burst starts per Interval.
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 3
    assert seconds(one(unit, "Unit", "StartLimitIntervalSec")) >= 30.0
    # Bad configuration (exit 2) is not retried.
    assert "2" in words(unit, "Service", "RestartPreventExitStatus")
    # Start-up may include compiling the OCP: a generous start timeout.
    assert seconds(one(unit, "Service", "TimeoutStartSec")) >= 60.0
    assert "multi-user.target" in words(unit, "Install", "WantedBy")
    assert "network-online.target" in words(unit, "Unit", "After")
    assert "network-online.target" in words(unit, "Unit", "Wants")


def test_dedicated_user_with_serial_access(unit: Unit) -> None:
    assert one(unit, "Service", "User") == "flycrane"
    assert one(unit, "Service", "Group") == "flycrane"
    assert "dialout" in words(unit, "Service", "SupplementaryGroups")
    assert "DynamicUser" not in unit["Service"]
    readme = README.read_text()
    assert "useradd --system" in readme


def test_environment_file_and_exec_start(unit: Unit) -> None:
    assert one(unit, "Service", "EnvironmentFile") == "/etc/flycrane/onboard-%i.env"
    exec_start = one(unit, "Service", "ExecStart")
    argv = shlex.split(exec_start)
    assert argv[0].startswith("/"), "ExecStart needs an absolute path"
    assert argv[0].endswith("/flycrane-onboard")
    assert argv[1] == "run"
    assert "--id %i" in exec_start
    for key in ENV_KEYS - SPLIT_KEYS:
        assert "${" + key + "}" in exec_start, key
    # split: empty is no argument
    assert exec_start.endswith(" $FLYCRANE_FORWARD_VISION $FLYCRANE_SYSTEM_ID")
    assert not exec_start.startswith(("/bin/sh", "/usr/bin/env")), "the main PID must notify"


def test_env_example_has_exactly_the_per_drone_keys(unit: Unit) -> None:
    env = parse_env_file(ENV_EXAMPLE.read_text())
    assert set(env) == ENV_KEYS
    # The example's log dir for drone 0 is the unit's LogsDirectory for instance 0.
    logs = one(unit, "Service", "LogsDirectory").replace("%i", "0")
    assert env["FLYCRANE_LOG_DIR"] == f"/var/log/{logs}"
    # Every key also has a default in the unit (the env file may leave some out).
    assert set(environment(unit)) >= ENV_KEYS


def test_writable_directories(unit: Unit) -> None:
    env = environment(unit)
    cache = one(unit, "Service", "CacheDirectory")
    assert env["FLYCRANE_CACHE"] == f"%C/{cache}"
    logs = one(unit, "Service", "LogsDirectory")
    assert env["FLYCRANE_LOG_DIR"] == f"%L/{logs}"
    assert "%i" in logs, "one log directory per drone instance"


def test_hardening(unit: Unit) -> None:
    service = unit["Service"]
    for key in (
        "NoNewPrivileges",
        "ProtectHome",
        "PrivateTmp",
        "ProtectKernelTunables",
        "ProtectKernelModules",
        "ProtectKernelLogs",
        "ProtectControlGroups",
        "RestrictNamespaces",
        "LockPersonality",
        "RestrictSUIDSGID",
    ):
        assert one(unit, "Service", key) == "yes", key
    assert one(unit, "Service", "ProtectSystem") == "strict"
    families = set(words(unit, "Service", "RestrictAddressFamilies"))
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert one(unit, "Service", "DevicePolicy") == "closed"
    allowed = service["DeviceAllow"]
    assert "char-ttyACM rw" in allowed
    assert "char-ttyUSB rw" in allowed
    # The device groups must exist when the unit starts: their drivers are loaded first.
    for module in ("cdc_acm", "usbserial"):
        assert f"modprobe@{module}.service" in words(unit, "Unit", "Wants")
        assert f"modprobe@{module}.service" in words(unit, "Unit", "After")
    # PrivateDevices=yes would hide the serial device; PrivateNetwork the links.
    assert service.get("PrivateDevices", ["no"]) == ["no"]
    assert service.get("PrivateNetwork", ["no"]) == ["no"]
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert "@system-service" in words(unit, "Service", "SystemCallFilter")


def test_write_execute_policy_is_a_documented_choice(unit: Unit) -> None:
    """W^X on: justified next to the setting and in the README (CasADi dlopens .so files)."""
    assert one(unit, "Service", "MemoryDenyWriteExecute") in {"yes", "no"}
    text = UNIT.read_text()
    before = text[: text.index("MemoryDenyWriteExecute=")]
    assert "dlopen" in before[-800:], "explain next to the setting why it is safe"
    assert "MemoryDenyWriteExecute" in README.read_text()


def test_scheduling_guidance_is_commented_out() -> None:
    text = UNIT.read_text()
    for key in ("CPUSchedulingPolicy", "Nice"):
        assert re.search(rf"^#\s*{key}=", text, re.M), key
        assert not re.search(rf"^{key}=", text, re.M), f"{key} should stay a commented hint"


def test_readme_covers_install_and_semantics() -> None:
    readme = README.read_text()
    for needle in (
        "systemctl enable --now flycrane-onboard@0",
        "/etc/flycrane/onboard-0.env",
        "flycrane-onboard@.service",
        "READY=1",
        "WATCHDOG=1",
        "IDLE",
        "HOLD",
        "TRACKING",
    ):
        assert needle in readme, needle


def test_exec_start_is_accepted_by_the_cli(unit: Unit) -> None:
    """The command line systemd builds (unit defaults, then the env example) parses right."""
    cli = pytest.importorskip("onboard.cli", reason="onboard.cli not available")
    example = parse_env_file(ENV_EXAMPLE.read_text())
    for env_file in ({}, example):
        env = runtime_environment(unit, env_file, instance="0")
        argv = expand_exec_start(unit, env, instance="0")
        args = cli.parse_args(argv[1:])
        assert args.command == "run"
        assert args.id == 0
        assert args.team == env["FLYCRANE_TEAM"]
        assert args.mavlink == env["FLYCRANE_MAVLINK"]
        assert args.zenoh_config == env["FLYCRANE_ZENOH_CONFIG"]
        assert args.log_dir == env["FLYCRANE_LOG_DIR"] == "/var/log/flycrane/onboard-0"
        # the unit alone forwards nothing; the example (a MoCap-only PX4) forwards vision
        assert args.forward_vision is (env_file is example)
        assert args.system_id is None  # both leave it to the CLI: id + 1
    with_id = runtime_environment(
        unit, {**example, "FLYCRANE_SYSTEM_ID": "--system-id 7"}, instance="0"
    )
    assert cli.parse_args(expand_exec_start(unit, with_id, instance="0")[1:]).system_id == 7
    # The warm-up before it compiles the same robot's OCP of the same team file.
    pre = shlex.split(specifiers(one(unit, "Service", "ExecStartPre"), "0"))
    assert pre[0] == expand_exec_start(unit, {}, "0")[0]
    env = runtime_environment(unit, example, instance="0")
    args = cli.parse_args([env["FLYCRANE_TEAM"] if t == "${FLYCRANE_TEAM}" else t for t in pre[1:]])
    assert (args.command, args.id, args.team) == ("warmup", 0, env["FLYCRANE_TEAM"])
    # Unit defaults alone: an empty Zenoh config, which the CLI takes as Zenoh's defaults.
    assert runtime_environment(unit, {}, "0")["FLYCRANE_ZENOH_CONFIG"] == ""


# --- systemd-analyze verify -----------------------------------------------------------


def _verify(path: Path) -> subprocess.CompletedProcess[str]:
    tool = shutil.which("systemd-analyze")
    assert tool is not None
    return subprocess.run(
        [tool, "verify", "--man=no", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize(
    ("name", "source"),
    [
        ("flycrane-onboard@.service", UNIT),
        ("flycrane-onboard@0.service", UNIT),
        ("flycrane-mocap.service", SYSTEMD / "flycrane-mocap.service"),
    ],
)
def test_systemd_analyze_verify(tmp_path: Path, name: str, source: Path) -> None:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd to run this check)")
    # verify checks that ExecStart's binary exists: point it at one that does.
    text = source.read_text()
    binary = shlex.split(one(parse_unit(text), "Service", "ExecStart"))[0]
    copy = tmp_path / name
    copy.write_text(text.replace(binary, sys.executable))
    result = _verify(copy)
    about_unit = [line for line in result.stderr.splitlines() if name in line]
    if result.returncode != 0 and not about_unit and "manager" in result.stderr.lower():
        pytest.skip(f"systemd-analyze cannot run here: {result.stderr.strip()[:200]}")
    # verify exits 0 even for unknown keys and bad values, but warns: none allowed.
    assert about_unit == [], result.stderr
    assert result.returncode == 0, result.stderr


def test_systemd_analyze_verify_catches_mistakes(tmp_path: Path) -> None:
    """The check above is not vacuous: a misspelt key in the same unit is reported."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd to run this check)")
    text = UNIT.read_text()
    binary = shlex.split(one(parse_unit(text), "Service", "ExecStart"))[0]
    text = text.replace(binary, sys.executable).replace("WatchdogSec=", "WatchdogSecs=")
    copy = tmp_path / "flycrane-onboard@0.service"
    copy.write_text(text)
    result = _verify(copy)
    if result.returncode != 0 and "manager" in result.stderr.lower():
        pytest.skip(f"systemd-analyze cannot run here: {result.stderr.strip()[:200]}")
    assert "WatchdogSecs" in result.stderr


# --- the MoCap bridge's unit ----------------------------------------------------------

MOCAP_UNIT = SYSTEMD / "flycrane-mocap.service"
MOCAP_ENV_EXAMPLE = SYSTEMD / "flycrane-mocap.env.example"


def test_mocap_unit_runs_the_bridge_the_env_example_configures() -> None:
    """The bridge's unit notifies, restarts after a missing body but not after a
    configuration error, and the command line it builds (unit defaults overridden by
    the env example) is the bridge's, with every setting of the example in it."""
    from groundstation.mocap.cli import _parser

    unit = parse_unit(MOCAP_UNIT.read_text())
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "RestartPreventExitStatus") == "2"
    assert one(unit, "Service", "EnvironmentFile") == "/etc/flycrane/mocap.env"
    example = parse_env_file(MOCAP_ENV_EXAMPLE.read_text())
    assert set(environment(unit)) >= set(example)
    argv = expand_exec_start(unit, runtime_environment(unit, example, ""), "")
    assert argv[0].startswith("/") and argv[0].endswith("/flycrane-gs") and argv[1] == "mocap"
    args = _parser().parse_args(argv[2:])
    assert (args.system, args.host) == (
        example["FLYCRANE_MOCAP_SYSTEM"],
        example["FLYCRANE_MOCAP_HOST"],
    )
    assert (args.team, args.zenoh_config) == (
        example["FLYCRANE_TEAM"],
        example["FLYCRANE_ZENOH_CONFIG"],
    )
    assert args.latency_ms == 5.0  # from FLYCRANE_MOCAP_ARGS, split at spaces
