"""The options of ``choral bench``, importable without the planning stack."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from .paper_data import MAPS, PARAMETER_SETS, TEAMS

#: Every table; ``replan`` (minutes of cold solves on park and cave) and ``pareto`` (a solve per
#: safety weight on every map) only when asked for.
TABLES = ("I", "II", "convergence", "paths", "replan", "pareto")
DEFAULT_TABLES = ("I", "II", "convergence", "paths")
MAP_NAMES = tuple(MAPS)
TEAM_KEYS = tuple(TEAMS)
__all__ = [
    "DEFAULT_TABLES",
    "MAP_NAMES",
    "PARAMETER_SETS",
    "TABLES",
    "TEAM_KEYS",
    "map_list",
    "table_list",
    "team_list",
]


def _names(text: str, allowed: Sequence[str], what: str) -> tuple[str, ...]:
    lookup = {a.lower(): a for a in allowed}
    out: list[str] = []
    for part in text.split(","):
        key = part.strip().lower()
        if not key:
            continue
        if key not in lookup:
            raise argparse.ArgumentTypeError(
                f"unknown {what} {part.strip()!r}; choose from {', '.join(allowed)}"
            )
        if lookup[key] not in out:
            out.append(lookup[key])
    if not out:
        raise argparse.ArgumentTypeError(f"expected at least one {what}")
    return tuple(out)


def map_list(text: str) -> tuple[str, ...]:
    """``--only``: comma-separated map names."""
    return _names(text, tuple(MAPS), "map")


def table_list(text: str) -> tuple[str, ...]:
    """``--tables``: comma-separated table names (I, II, convergence, paths, replan, pareto)."""
    return _names(text, TABLES, "table")


def team_list(text: str) -> tuple[str, ...]:
    """``--teams``: comma-separated team keys (ga, 2g2a)."""
    return _names(text, tuple(TEAMS), "team")
