"""The adapter layer's error hierarchy."""

from __future__ import annotations

import difflib
from typing import Any

from pydantic import TypeAdapter, ValidationError


class AdapterError(Exception):
    """Base class of every error a robot adapter raises on purpose."""

    def __init__(self, robot: str, message: str) -> None:
        super().__init__(f"{robot}: {message}")
        self.robot = robot


class NotConnectedError(AdapterError):
    """The robot was used before ``await connect()`` or after ``close()``."""


class CommandRejectedError(AdapterError):
    """The robot refused a command; ``code`` carries the protocol's result code."""

    def __init__(self, robot: str, command: str, code: str, message: str = "") -> None:
        super().__init__(robot, f"{command} rejected ({code}){': ' + message if message else ''}")
        self.command = command
        self.code = code


class AdapterConfigError(ValueError):
    """An adapter's configuration is wrong: ``where.field`` names the value, ``expected`` what it must be."""

    def __init__(self, where: str, field: str, expected: str) -> None:
        super().__init__(f"{where}.{field}: expected {expected}")
        self.where = where
        self.field = field
        self.expected = expected


_WORDS = {
    "missing": "a value: it is required",
    "string_too_short": "a non-empty string",
    "string_type": "a string",
    "int_type": "an integer",
    "float_type": "a number",
    "finite_number": "a finite number",
    "bool_type": "true or false",
    "tuple_type": "an array",
    "dataclass_type": "a table",
}


def table_error(where: str, error: ValidationError, schema: TypeAdapter[Any]) -> AdapterConfigError:
    """The first problem of an adapter's table, raised ``from error`` (which holds them all).

    ``schema`` is the table's: its keys are suggested for an unknown one, its fields'
    descriptions say what was expected. The daemon reads the whole of ``error`` to report every
    problem of its configuration file.
    """
    first = error.errors(include_url=False)[0]
    parts = list(first["loc"])
    short = first["type"] == "missing" and bool(parts) and isinstance(parts[-1], int)
    if short:
        parts.pop()  # a tuple too short: say so of the tuple
    loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts).lstrip(".")
    props: dict[str, Any] = schema.json_schema().get("properties", {})
    cause = (first.get("ctx") or {}).get("error")
    if isinstance(cause, AdapterConfigError):  # the settings' own check of one field
        return AdapterConfigError(where, f"{loc}.{cause.field}" if loc else cause.field, cause.expected)
    if first["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
        known = sorted(props) if len(parts) == 1 else []
        close = difflib.get_close_matches(str(parts[-1]), known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        listed = f" (valid keys: {', '.join(known)})" if known else ""
        return AdapterConfigError(where, loc, f"a known key{hint}{listed}")
    if cause is not None:
        return AdapterConfigError(where, loc, f"a valid value ({cause})")
    described = props.get(str(parts[0]), {}).get("description") if len(parts) == 1 else None
    what = described or ("more items" if short else _WORDS.get(first["type"]))
    what = what or first["msg"].removeprefix("Input should be ")
    got = "" if first["type"] == "missing" and not short else f", got {first['input']!r}"
    return AdapterConfigError(where, loc, f"{what}{got}")
