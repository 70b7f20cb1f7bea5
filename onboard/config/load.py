"""Reading team files: TOML → :class:`TeamConfig`, every error a :class:`ConfigError`.

The layout of a team file is in the package docstring (:mod:`onboard.config`).
Errors name the key's full path and the file, e.g.
``robots[2].cable_lengths_m: must be > 0, got -1.0 (in team.toml)``; the wording
is :mod:`onboard.config.errors`'.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from onboard.config.errors import ROOT_KEY, ConfigError, kind, parse
from onboard.config.platform import PLATFORM_KEY, expand_platform
from onboard.config.schema import TeamConfig
from onboard.config.toml import team_to_dict

#: Directory of the team files shipped with the package.
TEAMS_DIR = Path(__file__).parent / "teams"


def load_team(path: str | os.PathLike[str]) -> TeamConfig:
    """Read, parse and validate a team TOML file (errors name the file as source)."""
    source = os.fspath(path)
    with open(path, "rb") as fh:
        try:
            data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(ROOT_KEY, f"not valid TOML: {exc}", source=source) from None
    return team_from_dict(data, source=source)


def team_from_dict(d: Mapping[str, Any], source: str = "<dict>") -> TeamConfig:
    """Build and validate a team from parsed TOML (layout in the package docstring).

    Raises :class:`ConfigError` naming the first bad key; ``source`` is added
    to the message.
    """
    try:
        if not isinstance(d, Mapping):
            raise ConfigError(ROOT_KEY, f"expected a table, got {kind(d)}")
        data = dict(d)
        if PLATFORM_KEY in data:
            data.update(expand_platform(data))
        return parse(TeamConfig, data, root_keys=[PLATFORM_KEY])
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.message, source=source) from None


def validate_team(team: TeamConfig) -> None:
    """Check a team again, as a team file would be; raise :class:`ConfigError` naming the bad key.

    A team is checked whenever it is built (its constructor, ``dataclasses.replace``,
    the loaders), so this only finds what was changed behind the dataclasses' back.
    """
    parse(TeamConfig, team_to_dict(team))
