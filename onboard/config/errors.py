"""Configuration errors: :class:`ConfigError`, and pydantic's errors in the team file's words.

pydantic (:mod:`onboard.config.schema`) checks a team and reports every error
with a location such as ``("robots", 2, "cable_lengths_m", 1)`` and a message
of its own. :func:`parse` validates and turns the first error into one
:class:`ConfigError` in the team file's terms:

- the key is the full path in the file, ``robots[2].cable_lengths_m``;
- parse errors (unknown key, wrong type, non-finite number) name the exact
  element (``load.inertia_kgm2[2]``), range errors the field
  (``robots[2].cable_lengths_m: must be > 0, got -1.0``);
- an unknown key gets the closest known key suggested (difflib);
- of several errors, unknown keys come first, outermost first (a misspelt key
  leaves its field at the default, often the cause of the others), then
  arrays of the wrong length, then the rest in document order;
- consistency checks raise :class:`ConfigError` themselves, with a key
  relative to the table they check; it is prefixed with the table's path.

Only the error types the schema can produce get their own wording; any other
keeps pydantic's message.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Sequence
from functools import cache
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

from pydantic import TypeAdapter, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

T = TypeVar("T")

#: Key of errors about the whole document (not a table, invalid TOML).
ROOT_KEY = "<root>"


class ConfigError(ValueError):
    """A team configuration is invalid. ``key`` is the dotted path of the bad value.

    ``str(error)`` is ``"<key>: <message>"``, followed by ``" (in <source>)"``
    when the configuration came from a file or a named dict (or, built in code,
    the class being built).
    """

    def __init__(self, key: str, message: str, source: str | None = None) -> None:
        text = f"{key}: {message}" if source is None else f"{key}: {message} (in {source})"
        super().__init__(text)
        self.key = key
        self.message = message
        self.source = source


def parse(cls: type[T], data: object, path: str = "", root_keys: Sequence[str] = ()) -> T:
    """``data`` (a table, or an instance) validated as ``cls``; else the first error.

    ``path`` is where the table sits in the file (``"platform"``), prefixed to
    every key; ``root_keys`` are keys the file may also have at that level,
    offered as suggestions for an unknown key.
    """
    try:
        value: T = _adapter(cls).validate_python(data)
    except ValidationError as exc:
        raise config_error(exc, cls, path, root_keys) from None
    return value


def config_error(
    exc: ValidationError,
    cls: type,
    path: str = "",
    root_keys: Sequence[str] = (),
    source: str | None = None,
) -> ConfigError:
    """The first error (see :func:`_precedence`) of validating ``cls`` as a :class:`ConfigError`."""
    errors = exc.errors(include_url=False)
    first = min(errors, key=_precedence)  # min is stable: pydantic's order among equals
    key, message = _describe(first, cls, path, root_keys)
    return ConfigError(key or ROOT_KEY, message, source)


def kind(value: Any) -> str:
    """Type and (short) value of ``value`` for error messages."""
    return f"{type(value).__name__} {_short(value)}"


def unknown_message(what: str, value: str, known: Sequence[str]) -> str:
    """``unknown key 'x'; did you mean 'y'?`` (or the list of known names)."""
    close = difflib.get_close_matches(value, known, n=1)
    hint = (
        f"did you mean {close[0]!r}?" if close else "expected one of " + ", ".join(map(repr, known))
    )
    return f"unknown {what} {value!r}; {hint}"


def join(path: str, key: str) -> str:
    """``path.key`` (or ``key`` at the top)."""
    return f"{path}.{key}" if path else key


# --------------------------------------------------------------------------
# pydantic error → key and message
# --------------------------------------------------------------------------

_UNKNOWN_KEY = {"unexpected_keyword_argument", "extra_forbidden", "invalid_key"}
_MISSING = {"missing", "missing_argument"}
_EXPECTED = {
    "float_type": "expected a number",
    "int_type": "expected an integer",
    "bool_type": "expected true or false",
    "string_type": "expected a string",
    "tuple_type": "expected an array",
    "dataclass_type": "expected a table",
}
_RANGE = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}
_BOUNDS = ("gt", "ge", "lt", "le")
_OPERATORS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
#: Bounds written by name in range messages.
_NAMED_NUMBERS = {math.pi: "π"}


@dataclasses.dataclass(frozen=True)
class _Step:
    """One step down the location of an error: the key so far and the type found there."""

    key: str
    hint: Any
    #: The step indexed an array (``[i]``) rather than naming a field.
    index: bool = False


def _precedence(error: ErrorDetails) -> tuple[int, int]:
    """Unknown keys, then arrays of the wrong length (outermost first), then the rest.

    A misspelt key leaves its field at the default, often the cause of the other
    errors; an array of the wrong shape is reported as that, not by its entries.
    """
    loc = error["loc"]
    if error["type"] in _UNKNOWN_KEY:
        return (0, len(loc))
    short = error["type"] in _MISSING and bool(loc) and isinstance(loc[-1], int)
    if short or error["type"] in {"too_long", "too_short"}:
        return (1, len(loc))
    return (2, 0)


def _describe(
    error: ErrorDetails, cls: type, path: str, root_keys: Sequence[str]
) -> tuple[str, str]:
    kind_ = error["type"]
    value = error.get("input")
    ctx = error.get("ctx", {})
    loc = error["loc"]
    if kind_ == "invalid_key":  # the location ends with the offending key itself
        table = _walk(cls, loc[:-1], path)[-1]
        return table.key, f"keys must be strings, got {kind(loc[-1])}"
    trail = _walk(cls, loc, path)
    here = trail[-1]
    if kind_ in _UNKNOWN_KEY:
        known = _field_names(trail[-2].hint) + (list(root_keys) if len(loc) == 1 else [])
        return here.key, unknown_message("key", str(loc[-1]), known)
    if kind_ == "unexpected_positional_argument":  # called with too many arguments
        return trail[0].key, f"unexpected positional argument {loc[-1]}, got {kind(value)}"
    if kind_ in _MISSING:
        if here.index:  # a fixed-size array with too few entries
            size = len(get_args(_strip(trail[-2].hint)[0]))
            return trail[-2].key, f"expected {size} entries, got {len(value)}"
        return here.key, "missing required key"
    if kind_ in {"too_long", "too_short"}:
        limit = ctx.get("max_length", ctx.get("min_length"))
        return here.key, f"expected {limit} entries, got {ctx.get('actual_length')}"
    if kind_ == "float_type" and isinstance(value, int) and not isinstance(value, bool):
        return here.key, f"must be finite, got {_short(value)}"  # an int too big for a float
    if kind_ == "finite_number":
        return here.key, f"must be finite, got {value!r}"
    if kind_ in _EXPECTED:
        return here.key, f"{_EXPECTED[kind_]}, got {kind(value)}"
    if kind_ == "literal_error":
        return here.key, _choice_message(_strip(here.hint)[0], value)
    if kind_ in _RANGE:
        field = next(s for s in reversed(trail) if not s.index)  # ranges name the whole field
        bounds = _bounds(here.hint) or {b: ctx[b] for b in _BOUNDS if b in ctx}
        if _strip(here.hint)[0] is float:
            value = float(value)  # the value as the field holds it: 0 is 0.0
        return field.key, f"{_range_message(bounds)}, got {value!r}"
    if kind_ in {"value_error", "assertion_error"}:
        cause = ctx.get("error")
        if isinstance(cause, ConfigError):
            return join(here.key, cause.key), cause.message
        return here.key, str(cause)
    return here.key, f"{error['msg']}, got {kind(value)}"


def _walk(cls: type, loc: tuple[int | str, ...], path: str) -> list[_Step]:
    """The keys and types along ``loc``, starting at ``cls`` (the table at ``path``).

    A dataclass is entered by field name (or by position, for an error raised
    by calling the class with positional arguments), a tuple by index.
    """
    trail = [_Step(path, cls)]
    for item in loc:
        hint, _ = _strip(trail[-1].hint)
        key = trail[-1].key
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            names = _field_names(hint)
            name = names[item] if isinstance(item, int) and 0 <= item < len(names) else str(item)
            trail.append(_Step(join(key, name), _hints(hint).get(name)))
        elif get_origin(hint) is tuple and isinstance(item, int):
            args = get_args(hint)
            if len(args) == 2 and args[1] is Ellipsis:
                element = args[0]
            else:
                element = args[item] if item < len(args) else None
            trail.append(_Step(f"{key}[{item}]", element, index=True))
        elif isinstance(item, int):
            trail.append(_Step(f"{key}[{item}]", None, index=True))
        else:
            trail.append(_Step(join(key, item), None))
    return trail


def _strip(hint: Any) -> tuple[Any, tuple[Any, ...]]:
    """``Annotated[X, m1, m2]`` → ``(X, (m1, m2))``; any other type → ``(type, ())``."""
    if get_origin(hint) is Annotated:
        base, *metadata = get_args(hint)
        return base, tuple(metadata)
    return hint, ()


def _bounds(hint: Any) -> dict[str, Any]:
    """The ``gt``/``ge``/``lt``/``le`` bounds declared on a field's type."""
    found: dict[str, Any] = {}
    for item in _strip(hint)[1]:
        for constraint in item.metadata if isinstance(item, FieldInfo) else [item]:
            for name in _BOUNDS:
                bound = getattr(constraint, name, None)
                if bound is not None:
                    found[name] = bound
    return found


def _range_message(bounds: dict[str, Any]) -> str:
    """``must be > 0``, ``must be >= 2`` or, bounded on both sides, ``must be in (0, π)``."""
    low = next(((b, bounds[b]) for b in ("gt", "ge") if b in bounds), None)
    high = next(((b, bounds[b]) for b in ("lt", "le") if b in bounds), None)
    if low is not None and high is not None:
        left, right = "(" if low[0] == "gt" else "[", ")" if high[0] == "lt" else "]"
        return f"must be in {left}{_number(low[1])}, {_number(high[1])}{right}"
    name, bound = low or high or ("", "?")
    return f"must be {_OPERATORS.get(name, name)} {_number(bound)}"


def _choice_message(hint: Any, value: Any) -> str:
    choices = [str(c) for c in get_args(hint)] if get_origin(hint) is Literal else []
    if isinstance(value, str):
        return unknown_message("value", value, choices)
    return f"expected one of {', '.join(map(repr, choices))}, got {kind(value)}"


def _number(x: Any) -> str:
    return _NAMED_NUMBERS.get(x, f"{x:g}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _field_names(hint: Any) -> list[str]:
    hint = _strip(hint)[0]
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return [f.name for f in dataclasses.fields(hint)]
    return []


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls, include_extras=True)


_ADAPTERS: dict[type, TypeAdapter[Any]] = {}


def _adapter(cls: type) -> TypeAdapter[Any]:
    """The validator of ``cls`` (built once per class)."""
    adapter = _ADAPTERS.get(cls)
    if adapter is None:
        adapter = _ADAPTERS[cls] = TypeAdapter(cls)
    return adapter
