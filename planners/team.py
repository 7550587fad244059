"""Robot and team descriptions, loaded from TOML team files."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, TypeAdapter

from .errors import TeamError
from .schema import FILE_CONFIG, Problem, one_of, report, validate


class Platform(StrEnum):
    AERIAL = "aerial"
    GROUND = "ground"


@dataclass(frozen=True, slots=True)
class CollisionModel:
    """Proximity risk: rate ``1 / (1 + exp(beta * (d - d_half)))`` per metre at clearance ``d``."""

    __pydantic_config__ = FILE_CONFIG

    beta: Annotated[float, Field(gt=0)] = 10.0
    d_half: Annotated[float, Field(ge=0)] = 0.25


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """One robot: how fast it goes and how risky each kind of ground or air is for it.

    Its fields' annotations are the schema of a ``[[robots]]`` table.
    """

    __pydantic_config__ = FILE_CONFIG

    name: Annotated[str, Field(min_length=1)]
    platform: Platform
    speed: Annotated[float, Field(gt=0, description="a positive number of m/s")]
    terrain_rates: Annotated[
        Mapping[str, Annotated[float, Field(ge=0)]],
        Field(description="a table of class name = accidents per metre (>= 0)"),
    ] = field(default_factory=lambda: {"default": 0.0})
    collision: Annotated[CollisionModel | None, Field(description="a table {beta, d_half}")] = None
    start: Annotated[tuple[float, float] | None, Field(description="[x, y] in metres")] = None
    capacity: Annotated[float, Field(gt=0, allow_inf_nan=True)] = math.inf

    def terrain_rate(self, class_name: str) -> float:
        """Accidents per metre on ground of class ``class_name``."""
        rates = self.terrain_rates
        return float(rates.get(class_name, rates.get("default", 0.0)))


SAFETY_SCALES = ("absolute", "normalised")


@dataclass(frozen=True, slots=True)
class Team:
    """Robots and how much their safety weighs against time: the schema of a team file.

    ``safety_scale``: "absolute" makes an arc cost ``time + safety_weight * P(accident)``
    (seconds plus a probability); "normalised" scales the probability, as the CHORAL paper's
    code does, so that a pair as risky as the riskiest weighs ``safety_weight`` times the
    longest pair.
    """

    __pydantic_config__ = FILE_CONFIG

    robots: Annotated[tuple[RobotSpec, ...], Field(min_length=1, description="at least one [[robots]] table")]
    safety_weight: Annotated[float, Field(ge=0)] = 3.0
    safety_scale: Annotated[str, one_of(SAFETY_SCALES)] = "absolute"

    def __post_init__(self) -> None:
        if not self.robots:
            raise TeamError("a team needs at least one robot")
        names = [r.name for r in self.robots]
        if len(set(names)) != len(names):
            raise TeamError(f"robot names must be unique, got {names}")
        if not (math.isfinite(self.safety_weight) and self.safety_weight >= 0):
            raise TeamError(f"safety_weight must be >= 0, got {self.safety_weight}")
        if self.safety_scale not in SAFETY_SCALES:
            raise TeamError(f"safety_scale must be one of {list(SAFETY_SCALES)}, got {self.safety_scale!r}")

    def robot(self, name: str) -> RobotSpec:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(name)


TEAM_SCHEMA = TypeAdapter(Team)


def team_from_dict(doc: Mapping[str, Any], source: str = "<team>") -> Team:
    """The team a parsed team file describes; :class:`TeamError` lists every problem, one a line."""
    problems: list[Problem] = []
    try:
        team = validate(TEAM_SCHEMA, doc, problems)
    except TeamError as e:  # the team's own checks across its robots
        raise TeamError(f"{source}: {e}") from None
    if team is None:
        raise TeamError(report(source, problems))
    return team


def load_team(path: str | Path) -> Team:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as e:
        raise TeamError(f"{p}: cannot read the team file: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise TeamError(f"{p}: not valid TOML: {e}") from e
    return team_from_dict(doc, str(p))
