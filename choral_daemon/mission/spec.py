"""What a mission is asked to do: its map, targets, robots and planning parameters."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: How a mission gets its map: ``none`` takes the mission's map (or scenario) as surveyed;
#: ``simulated`` flies the first drone over it with a simulated camera and maps what it sees.
SURVEYS = ("none", "simulated")


@dataclass(frozen=True, slots=True)
class MissionSpec:
    """What to inspect, where, with which robots and how to plan it.

    With ``survey = "simulated"`` the map or scenario is the world the simulated camera sees:
    the mission plans on the map the survey makes of it. ``survey_speed`` (m/s; None: the
    drone's own) is the survey flight's, ``survey_altitude_m`` its height (None: where a
    pixel of the camera covers 0.8 cells of the map), ``survey_noise`` the simulated segmenter's share of
    confused pixels, ``survey_seed`` seeds its noise.
    """

    name: str
    scenario: str | None = None
    map: str | None = None
    resolution: float | None = None
    safety_distance: float = 0.4
    method: str = "het"
    time_limit_s: float = 2.0
    safety_weight: float = 3.0
    safety_scale: str = "absolute"
    robots: tuple[str, ...] = ()
    extra_targets: tuple[tuple[float, float], ...] = ()
    eps: float | None = None
    min_samples: int = 1
    standoff: float = 0.0
    survey: str = "none"
    survey_speed: float | None = None
    survey_altitude_m: float | None = None
    survey_noise: float = 0.1
    survey_seed: int = 0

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
        }
