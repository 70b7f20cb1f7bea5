"""What every ``flycrane-gs`` sub-command does first: parse its arguments and read its team."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from onboard.config import ConfigError, TeamConfig, load_team

#: A command line that cannot be carried out: bad arguments, or a team file that is not one.
EXIT_USAGE = 2


def parse_with_team(
    ap: argparse.ArgumentParser, argv: Sequence[str], err: Callable[[str], Any]
) -> tuple[argparse.Namespace, TeamConfig] | int:
    """``argv`` parsed by ``ap`` and the team file of its ``--team``, or the exit status:
    0 after ``--help``, :data:`EXIT_USAGE` for a usage error (argparse said why) or a
    team file that cannot be read (``err`` says why, naming ``--team``)."""
    try:
        args = ap.parse_args(list(argv))
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return args, load_team(args.team)
    except (OSError, ConfigError) as exc:
        err(f"--team: {exc}")
        return EXIT_USAGE
