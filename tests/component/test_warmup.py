"""``flycrane-onboard warmup``: the OCP compiled into the cache before the service starts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.cli import main
from onboard.config import TEAMS_DIR

TEAM = str(TEAMS_DIR / "paper3.toml")


def test_warmup_fills_the_cache_that_run_then_loads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FLYCRANE_CACHE", str(tmp_path))
    assert main(["warmup", "--team", TEAM, "--id", "1"]) == 0
    built = sorted((tmp_path / "codegen").glob("*.so"))
    assert built, "nothing compiled"
    stamp = [p.stat().st_mtime_ns for p in built]
    assert main(["warmup", "--team", TEAM, "--id", "2"]) == 0  # the same problem: reused
    assert sorted((tmp_path / "codegen").glob("*.so")) == built
    assert [p.stat().st_mtime_ns for p in built] == stamp


def test_warmup_without_a_compiler_says_so(tmp_path: Path) -> None:
    # a fresh process: this one keeps the solvers it built (onboard.core.solver's cache)
    env = {**os.environ, "FLYCRANE_CACHE": str(tmp_path), "CC": "no-such-compiler"}
    argv = [sys.executable, "-m", "onboard.cli", "warmup", "--team", TEAM]
    done = subprocess.run(
        [*argv, "--id", "0"], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1, done.stderr
    assert "no-such-compiler" in done.stderr
    done = subprocess.run(
        [*argv, "--id", "3"], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2, done.stderr  # not a robot of the team
    assert "--id" in done.stderr
