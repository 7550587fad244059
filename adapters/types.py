"""Values that cross the boundary between the daemon and its robot adapters.

Positions are in the planning frame: ENU metres, x east, y north, on the mission's map.
Times (``at_s``) are mission seconds from the adapter's clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A point to pass through; reaching it completes ``target`` when one is given."""

    x: float
    y: float
    target: int | None = None


@dataclass(frozen=True, slots=True)
class Route:
    """An ordered list of waypoints for one robot. ``id`` names it in progress reports;
    ``altitude_m`` (drones: metres above home; None: the adapter's own) is the height to fly it at."""

    id: str
    waypoints: tuple[Waypoint, ...]
    speed: float | None = None
    hover_s: float = 0.0
    altitude_m: float | None = None

    @property
    def targets(self) -> tuple[int, ...]:
        return tuple(w.target for w in self.waypoints if w.target is not None)


def home_route_id(robot: str) -> str:
    """The id of the route by which ``return_home`` takes ``robot`` home: its progress and its
    outcome (done, or failed on the way) are reported under it."""
    return f"{robot}:home"


class LinkState(StrEnum):
    UP = "up"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class Telemetry:
    """A robot's state as last reported."""

    robot: str
    at_s: float
    x: float
    y: float
    battery: float  # state of charge, 0..1
    moving: bool = False
    armed: bool = False
    mode: str = ""
    healthy: bool = True


@dataclass(frozen=True, slots=True)
class TargetReached:
    robot: str
    route_id: str
    target: int
    at_s: float


@dataclass(frozen=True, slots=True)
class RouteCompleted:
    robot: str
    route_id: str
    at_s: float


@dataclass(frozen=True, slots=True)
class RouteFailed:
    """The robot gave up its route: a failed leg, a flat battery, a rejected upload."""

    robot: str
    route_id: str
    at_s: float
    reason: str
    code: str = "failed"


@dataclass(frozen=True, slots=True)
class LinkChanged:
    """The link to the robot went down or came back; ``reason`` says why, when known."""

    robot: str
    at_s: float
    state: LinkState
    reason: str = ""


RobotUpdate = Telemetry | TargetReached | RouteCompleted | RouteFailed | LinkChanged
