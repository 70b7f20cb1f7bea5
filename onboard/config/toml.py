"""Writing teams: :class:`TeamConfig` → plain data → TOML.

Every field is written, in the schema's order, so that a file lists all the
values a team flies with; :func:`~onboard.config.load.load_team` reads it back to
an equal team.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

from onboard.config.errors import kind as _kind
from onboard.config.schema import TeamConfig

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def team_to_dict(team: TeamConfig) -> dict[str, Any]:
    """Every field as plain dicts, lists, strings and numbers.

    The inverse of :func:`team_from_dict`; :func:`dump_team_toml` writes it as TOML.
    """
    out: dict[str, Any] = _plain(team)
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def dump_team_toml(team: TeamConfig) -> str:
    """The team as a TOML document that :func:`load_team` reads back to an equal team."""
    return "\n".join(_toml_table(team_to_dict(team), "")).lstrip("\n") + "\n"


def _toml_table(table: Mapping[str, Any], prefix: str) -> list[str]:
    """Lines of one table: its key/values first, then sub-tables and arrays of tables."""
    lines = [
        f"{_toml_key(k)} = {_toml_value(v)}"
        for k, v in table.items()
        if not isinstance(v, Mapping) and not _is_table_array(v)
    ]
    for k, v in table.items():
        name = prefix + _toml_key(k)
        if isinstance(v, Mapping):
            lines += ["", f"[{name}]", *_toml_table(v, name + ".")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", *_toml_table(item, name + ".")]
    return lines


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, Mapping) for v in value)


def _toml_key(key: str) -> str:
    return key if _NAME_RE.fullmatch(key) else _toml_string(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _toml_float(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {_kind(value)} as a TOML value")


def _toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)  # shortest round-trip form, always valid TOML ("1.0", "1e-06")


def _toml_string(s: str) -> str:
    """A TOML basic string: escape quotes, backslashes and control characters."""
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
