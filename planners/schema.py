"""Files read through a schema: each problem pydantic finds as one line naming its key path.

The schema of a file is the frozen dataclasses it describes: their field annotations give each
key's type and range, and a ``__pydantic_config__`` of :data:`FILE_CONFIG` refuses keys they do
not have. :func:`validate` dumps the parsed document (TOML or YAML) to JSON and validates it
strictly, so that an array stands for a tuple while a float never becomes an integer, a string
never a number, a boolean never a number and a number never a string.

Each problem becomes a :class:`Problem`: the key path (``robots[1].speed``) and what was
expected there; an unknown key names the nearest valid one and all of them. A check a field
annotation cannot say (raised from a validator or ``__post_init__``) is reported at its value's
path; a ``ValueError`` carrying ``field`` and ``expected`` attributes (such as the adapters'
``AdapterConfigError``) is reported at that field.
"""

from __future__ import annotations

import difflib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from pydantic import AfterValidator, ConfigDict, TypeAdapter, ValidationError

T = TypeVar("T")
Loc = tuple[str | int, ...]

#: The pydantic configuration of every dataclass a file describes: no unknown keys, finite numbers.
FILE_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)

_UNKNOWN = frozenset({"extra_forbidden", "unexpected_keyword_argument"})
_MISSING = frozenset(
    {"missing", "missing_argument", "missing_keyword_only_argument", "missing_positional_argument"}
)


def key_path(loc: Iterable[str | int]) -> str:
    """``("robots", 1, "zenoh", "namespce")`` as ``robots[1].zenoh.namespce``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else f".{part}" if out else part
    return out


def shown(value: object) -> str:
    """A value as the user wrote it, shortened: strings quoted, ``true``, ``[1, 2]``."""
    text = repr(value) if isinstance(value, str) else json.dumps(value, default=str, ensure_ascii=False)
    return text if len(text) <= 60 else text[:57] + "..."


def unknown_key(name: str, valid: Iterable[str]) -> str:
    """What to say of an unknown key: the nearest valid name, and every valid one."""
    keys = sorted(valid)
    close = difflib.get_close_matches(name, keys, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"unknown key; {hint}valid keys: {', '.join(keys) if keys else 'none'}"


def one_of(values: Sequence[str]) -> AfterValidator:
    """A string field's allowed values, for fields that code fills with plain strings."""

    def check(value: str) -> str:
        if value not in values:
            raise ValueError(f"expected one of {', '.join(map(repr, values))}, got {shown(value)}")
        return value

    return AfterValidator(check)


@dataclass(frozen=True, slots=True)
class Problem:
    """One thing wrong with a file: where (a key path; empty for the whole file) and what."""

    loc: Loc
    message: str

    def __str__(self) -> str:
        path = key_path(self.loc)
        return f"{path}: {self.message}" if path else self.message


def report(source: str, problems: Iterable[Problem]) -> str:
    """Every problem of ``source``, one a line, each naming the file once."""
    return "\n".join(f"{source}: {p}" for p in problems)


def validate(
    schema: TypeAdapter[T], doc: object, problems: list[Problem], *, prefix: Loc = (), table: str = "a table"
) -> T | None:
    """The value ``doc`` describes; or None, with what is wrong with it added to ``problems``.

    ``prefix`` is the path of ``doc`` in its file; ``table`` is what the file's format calls a
    mapping ("a table" in TOML, "a mapping" in YAML).
    """
    try:
        text = json.dumps(doc, default=str)
    except (TypeError, ValueError) as e:  # e.g. a YAML mapping keyed by lists or dates
        problems.append(Problem(prefix, f"expected plain keys and values: {e}"))
        return None
    try:
        return schema.validate_json(text, strict=True)
    except ValidationError as e:
        problems.extend(problems_of(e, schema, prefix=prefix, table=table))
        return None


def problems_of(
    error: ValidationError, schema: TypeAdapter[Any], *, prefix: Loc = (), table: str = "a table"
) -> list[Problem]:
    """``error``'s findings as problems, paths taken from ``prefix`` in the file."""
    shape = _Shape(schema.json_schema(), table)
    errors = error.errors(include_url=False)
    # pydantic counts only the items that validated: a bad item makes its array "too short" too
    inner = {tuple(e["loc"][:n]) for e in errors for n in range(len(e["loc"]))}
    return [
        shape.problem(e, prefix)
        for e in errors
        if not (e["type"] in ("too_short", "too_long") and tuple(e["loc"]) in inner)
    ]


class _Shape:
    """The JSON schema of a file, walked along the key paths of pydantic's errors."""

    def __init__(self, root: dict[str, Any], table: str) -> None:
        self.root = root
        self.defs: dict[str, Any] = root.get("$defs", {})
        self.table = table

    def problem(self, err: Any, prefix: Loc) -> Problem:
        loc: Loc = tuple(err["loc"])
        kind: str = err["type"]
        if kind in _UNKNOWN:
            return Problem((*prefix, *loc), unknown_key(str(loc[-1]), self.keys(self.at(loc[:-1]))))
        if kind in _MISSING:
            if loc and isinstance(loc[-1], int):  # a tuple too short: say so of the tuple
                return Problem(
                    (*prefix, *loc[:-1]), f"expected {self.expected(loc[:-1])}, got {shown(err['input'])}"
                )
            return Problem((*prefix, *loc), f"missing; expected {self.expected(loc)}")
        if kind in ("value_error", "assertion_error"):
            cause = (err.get("ctx") or {}).get("error")
            field, expected = getattr(cause, "field", None), getattr(cause, "expected", None)
            if isinstance(field, str) and isinstance(expected, str):
                return Problem((*prefix, *loc, field), f"expected {expected}")
            return Problem((*prefix, *loc), str(cause) if cause is not None else err["msg"])
        what = "a finite number" if kind == "finite_number" else self.expected(loc, err["msg"])
        return Problem((*prefix, *loc), f"expected {what}, got {shown(err['input'])}")

    def expected(self, loc: Loc, fallback: str = "a value") -> str:
        node = self.at(loc)
        if node is None:
            return fallback.removeprefix("Input should be ")
        return self.describe(node)

    def resolve(self, node: dict[str, Any]) -> dict[str, Any]:
        while "$ref" in node:
            node = self.defs[node["$ref"].rsplit("/", 1)[-1]]
        return node

    def variants(self, node: dict[str, Any]) -> list[dict[str, Any]]:
        node = self.resolve(node)
        return [self.resolve(v) for v in node["anyOf"]] if "anyOf" in node else [node]

    def at(self, loc: Loc) -> dict[str, Any] | None:
        node: dict[str, Any] | None = self.root
        for key in loc:
            node = None if node is None else self.child(node, key)
        return node

    def child(self, node: dict[str, Any], key: str | int) -> dict[str, Any] | None:
        for v in self.variants(node):
            if isinstance(key, int) and v.get("type") == "array":
                items = v.get("prefixItems", [])
                return items[key] if key < len(items) else v.get("items")
            if isinstance(key, str) and v.get("type") == "object":
                props = v.get("properties", {})
                extra = v.get("additionalProperties")
                return props[key] if key in props else extra if isinstance(extra, dict) else None
        return None

    def keys(self, node: dict[str, Any] | None) -> list[str]:
        if node is None:
            return []
        return [k for v in self.variants(node) for k in v.get("properties", {})]

    def describe(self, node: dict[str, Any]) -> str:
        """What a value of this schema is, in words: a field's own description when it has one."""
        if "description" in node and "properties" not in node:  # a dataclass's is its docstring
            return str(node["description"])
        kinds = [self.kind(v) for v in self.variants(node) if v.get("type") != "null"]
        return " or ".join(kinds) or "a value"

    def kind(self, v: dict[str, Any]) -> str:
        if "enum" in v:
            return "one of " + ", ".join(map(shown, v["enum"]))
        if "const" in v:
            return shown(v["const"])
        t = v.get("type")
        if t in ("number", "integer"):
            lo, hi = v.get("minimum"), v.get("maximum")
            if t == "integer" and lo is not None and hi is not None:
                return f"an integer in {lo}..{hi}"
            bounds = [
                f"{op} {v[key]:g}"
                for key, op in (
                    ("exclusiveMinimum", ">"),
                    ("minimum", ">="),
                    ("exclusiveMaximum", "<"),
                    ("maximum", "<="),
                )
                if key in v
            ]
            noun = "a number" if t == "number" else "an integer"
            return f"{noun} {' and '.join(bounds)}" if bounds else noun
        if t == "string":
            if v.get("minLength", 0) >= 1:
                return "a non-empty string"
            return "a path" if v.get("format") == "path" else "a string"
        if t == "boolean":
            return "true or false"
        if t == "array":
            n, m = v.get("minItems", 0), v.get("maxItems")
            if n == m:
                return f"an array of {n} items"
            return (
                "an array" if n == 0 else "a non-empty array" if n == 1 else f"an array of at least {n} items"
            )
        if t == "object":
            return self.table
        return "a value"
