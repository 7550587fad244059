"""What the fold asks the runner to do with the robots; each ends in an ``acked`` or ``refused`` fact."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from adapters.types import Route


@dataclass(frozen=True, slots=True)
class Follow:
    """Send ``route``; it replaces whatever the robot is doing."""

    name: ClassVar[str] = "follow"
    robot: str
    route: Route


@dataclass(frozen=True, slots=True)
class Hold:
    """Stop and hold where it is, forgetting its route."""

    name: ClassVar[str] = "hold"
    robot: str


@dataclass(frozen=True, slots=True)
class Pause:
    name: ClassVar[str] = "pause"
    robot: str


@dataclass(frozen=True, slots=True)
class Resume:
    name: ClassVar[str] = "resume"
    robot: str


@dataclass(frozen=True, slots=True)
class ReturnHome:
    name: ClassVar[str] = "return_home"
    robot: str


Command = Follow | Hold | Pause | Resume | ReturnHome

#: In a refused return home's error: the runner found no way home that keeps out of the
#: blocked areas, and the robot holds (it is sent again when an area lifts).
NO_WAY_HOME = "no way home"
