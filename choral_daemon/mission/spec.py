"""What a mission is asked to do: its map, targets, robots and planning parameters."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import AfterValidator, AliasChoices, Field

from planners.blocking import BlockedArea
from planners.schema import FILE_CONFIG, one_of
from planners.team import SAFETY_SCALES

#: How a mission gets its map: ``none`` takes the mission's map (or scenario) as surveyed;
#: ``simulated`` flies the first drone over it with a simulated camera and maps what it sees.
SURVEYS = ("none", "simulated")
METHODS = ("het", "hom")

#: Metres: no distance of a mission is sensibly longer (a 1000 km map).
MAX_METRES = 1e6
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
#: The longest first solve a mission may ask for (seconds).
MAX_TIME_LIMIT_S = 3600.0
Coordinate = Annotated[float, Field(ge=-MAX_METRES, le=MAX_METRES)]


def _no_nul(value: str) -> str:
    if "\0" in value:
        raise ValueError("expected a string without NUL characters")
    return value


Text = Annotated[str, Field(min_length=1, max_length=256), AfterValidator(_no_nul)]


@dataclass(frozen=True, slots=True)
class MissionSpec:
    """What to inspect, where, with which robots and how to plan it.

    With ``survey = "simulated"`` the map or scenario is the world the simulated camera sees:
    the mission plans on the map the survey makes of it. ``survey_speed`` (m/s; None: the
    drone's own) is the survey flight's, ``survey_altitude_m`` its height (None: where a
    pixel of the camera covers 0.8 cells of the map), ``survey_noise`` the simulated segmenter's share of
    confused pixels, ``survey_seed`` seeds its noise. ``blocked`` are areas robots keep out of
    from the start (circles ``{centre = [x, y], radius = r}`` or ``{polygon = [[x, y], ...]}``,
    with ``platform = "ground"`` or ``"aerial"`` to block them for one kind of robot only).

    Its fields' annotations are the schema of a mission file and of an inline mission; the
    file's ``targets`` are ``extra_targets`` (which :meth:`to_dict` writes, and which is read
    back too).
    """

    __pydantic_config__ = FILE_CONFIG

    name: Text
    scenario: Text | None = None
    map: (
        Annotated[
            str,
            Field(min_length=1, max_length=4096, description="a map file (.yaml or .pgm)"),
            AfterValidator(_no_nul),
        ]
        | None
    ) = None
    resolution: Positive | None = None
    safety_distance: NonNegative = 0.4
    method: Annotated[str, one_of(METHODS)] = "het"
    time_limit_s: Annotated[
        float, Field(gt=0, le=MAX_TIME_LIMIT_S, description="a number of seconds in (0, 3600]")
    ] = 2.0
    safety_weight: Annotated[float, Field(ge=0, le=1e6)] = 3.0
    safety_scale: Annotated[str, one_of(SAFETY_SCALES)] = "absolute"
    robots: Annotated[tuple[Text, ...], Field(max_length=1000)] = ()
    extra_targets: Annotated[
        tuple[Annotated[tuple[Coordinate, Coordinate], Field(description="[x, y] in metres")], ...],
        Field(
            validation_alias=AliasChoices("targets", "extra_targets"),
            max_length=10_000,
            description="a list of [x, y] points in metres",
        ),
    ] = ()
    eps: Positive | None = None
    min_samples: Annotated[int, Field(gt=0)] = 1
    standoff: NonNegative = 0.0
    survey: Annotated[str, one_of(SURVEYS)] = "none"
    survey_speed: Positive | None = None
    survey_altitude_m: Positive | None = None
    survey_noise: Annotated[float, Field(ge=0, lt=1)] = 0.1
    survey_seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    blocked: Annotated[tuple[BlockedArea, ...], Field(max_length=1000)] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "scenario": self.scenario,
            "map": self.map,
            "resolution": self.resolution,
            "safety_distance": self.safety_distance,
            "method": self.method,
            "time_limit_s": self.time_limit_s,
            "safety_weight": self.safety_weight,
            "safety_scale": self.safety_scale,
            "robots": list(self.robots),
            "extra_targets": [list(t) for t in self.extra_targets],
            "eps": self.eps,
            "min_samples": self.min_samples,
            "standoff": self.standoff,
            "survey": self.survey,
            "survey_speed": self.survey_speed,
            "survey_altitude_m": self.survey_altitude_m,
            "survey_noise": self.survey_noise,
            "survey_seed": self.survey_seed,
            "blocked": [a.to_dict() for a in self.blocked],
        }
