"""Writing teams: :class:`TeamConfig` → plain data → TOML (``tomli-w``).

Every field is written, in the schema's order, so that a file lists all the
values a team flies with; :func:`~onboard.config.load.load_team` reads it back to
an equal team. The layout is tomli-w's: one array entry per line, and arrays of
small tables inline (``consensus = [{ name = "position", rho = 20.0 }, ...]``,
which reads the same as ``[[controller.consensus]]`` tables).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import tomli_w
from pydantic import TypeAdapter

from onboard.config.schema import TeamConfig


def team_to_dict(team: TeamConfig) -> dict[str, Any]:
    """Every field as plain dicts, lists, strings and numbers.

    The inverse of :func:`~onboard.config.load.team_from_dict`; :func:`dump_team_toml`
    writes it as TOML.
    """
    out: dict[str, Any] = _adapter().dump_python(team, mode="json")
    return out


def dump_team_toml(team: TeamConfig) -> str:
    """The team as a TOML document that :func:`~onboard.config.load.load_team` reads back."""
    return tomli_w.dumps(team_to_dict(team))


@cache
def _adapter() -> TypeAdapter[TeamConfig]:
    return TypeAdapter(TeamConfig)
