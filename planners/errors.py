"""The planning library's error hierarchy: every failure names what was wrong and where."""

from __future__ import annotations


class PlanningError(Exception):
    """Base class of every error the planning library raises on purpose."""


class MapError(PlanningError):
    """A map file or map value is unreadable, incomplete or inconsistent."""


class AreaError(MapError, ValueError):
    """A blocked area is malformed (a ValueError too, so that schemas report it as a value)."""


class TeamError(PlanningError):
    """A team file or robot description is invalid."""


class RoadmapError(PlanningError):
    """The roadmap cannot be built or queried as asked."""


class RoutingError(PlanningError):
    """The routing problem is malformed (not merely infeasible)."""


class MappingError(PlanningError):
    """A survey frame, voxel map or mapping parameter is invalid."""
