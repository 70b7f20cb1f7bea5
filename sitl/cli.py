"""``flycrane-sitl``: simulator, SITL runner and benchmarks.

Each sub-command lives in its own module exposing ``main(argv) -> int``; they
are imported only when used, so a drone without the simulator extras can still
run the solver benchmark.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

#: (words, "module:function", help)
COMMANDS: tuple[tuple[tuple[str, ...], str, str], ...] = (
    (("run",), "sitl.run:main", "run the MuJoCo world with fake PX4 autopilots and MoCap"),
    (("bench", "solver"), "sitl.testbed.bench.solver:main", "time the local and centralized OCP"),
    (
        ("bench", "closed-loop"),
        "sitl.testbed.bench.closed_loop:main",
        "closed-loop tracking figures",
    ),
    (
        ("bench", "kick"),
        "sitl.testbed.bench.kick:main",
        "formation separation and α before, during and after a kick",
    ),
    (("bench", "physics"), "sitl.testbed.bench.physics:main", "lockstep physics real-time factor"),
    (("bench", "tracking"), "sitl.testbed.bench.tracking:main", "low-level controller tracking"),
    (("bench", "mocap"), "sitl.testbed.bench.mocap:main", "MoCap bridge throughput and latency"),
    (
        ("bench", "mission"),
        "sitl.testbed.mission:main",
        "full-stack flight: SITL + N onboard services",
    ),
    (("control",), "sitl.control:main", "send a simulator control (push, dropout, pilot, ...)"),
    (
        ("faults",),
        "sitl.testbed.campaign:main",
        "fault matrix on the full stack (netns hosts, relay)",
    ),
    (
        ("demo",),
        "sitl.testbed.demo:main",
        "fly a paper experiment on the full stack, record, report",
    ),
    (
        ("campaign",),
        "sitl.testbed.montecarlo:main",
        "seeded full-stack flights on a realism profile: p50 / p95 figures",
    ),
    (
        ("bench", "scaling"),
        "sitl.testbed.bench.scaling:main",
        "N, graph and controller scaling study",
    ),
    (
        ("fuzz",),
        "sitl.testbed.fuzz:main",
        "coverage-guided fuzzing of the network decoders (atheris)",
    ),
)


def _usage() -> str:
    lines = ["usage: flycrane-sitl COMMAND [options]", "", "commands:"]
    lines += [f"  {' '.join(words):<20} {text}" for words, _, text in COMMANDS]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    for words, target, _ in sorted(COMMANDS, key=lambda c: -len(c[0])):
        if tuple(args[: len(words)]) == words:
            module_name, func_name = target.split(":")
            func = getattr(importlib.import_module(module_name), func_name)
            return int(func(args[len(words) :]))
    sys.stderr.write(_usage() + "\n")
    return 0 if args[:1] in (["-h"], ["--help"]) else 2


if __name__ == "__main__":
    raise SystemExit(main())
