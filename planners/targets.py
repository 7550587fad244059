"""Inspection targets: task cells clustered with DBSCAN, each with a safe inspection point."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .errors import PlanningError
from .grid import BLOCKED_CLASS, CellKind, SemanticGrid


class TargetKind(StrEnum):
    DEPOT = "depot"
    TASK = "task"


@dataclass(frozen=True, slots=True)
class TargetParams:
    """How task cells become targets.

    ``eps`` (metres) and ``min_samples`` are DBSCAN's; the default ``eps`` of 1.5 cells
    makes each 8-connected blob of task cells one target. ``standoff`` is the distance
    from a target's centroid at which a robot inspects it; the inspection point is searched
    for within ``standoff + search_radius``.
    """

    safety_distance: float
    eps: float | None = None
    min_samples: int = 1
    standoff: float = 0.0
    search_radius: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.safety_distance) and self.safety_distance >= 0):
            raise PlanningError(f"safety_distance must be >= 0 metres, got {self.safety_distance}")
        if self.eps is not None and not (math.isfinite(self.eps) and self.eps > 0):
            raise PlanningError(f"eps must be a positive number of metres, got {self.eps}")
        if self.min_samples < 1:
            raise PlanningError(f"min_samples must be >= 1, got {self.min_samples}")
        if not (math.isfinite(self.standoff) and self.standoff >= 0):
            raise PlanningError(f"standoff must be >= 0 metres, got {self.standoff}")
        if not (math.isfinite(self.search_radius) and self.search_radius > 0):
            raise PlanningError(f"search_radius must be > 0 metres, got {self.search_radius}")


@dataclass(frozen=True, slots=True)
class Target:
    """A place to inspect (or the depot). ``inspect_xy`` is None when no safe point was found."""

    id: int
    xy: tuple[float, float]
    inspect_xy: tuple[float, float] | None
    kind: TargetKind = TargetKind.TASK
    cells: int = 1


def inspection_point(
    grid: SemanticGrid,
    xy: tuple[float, float],
    *,
    standoff: float,
    safety_distance: float,
    search_radius: float,
) -> tuple[float, float] | None:
    """The safe cell centre whose distance to ``xy`` is nearest ``standoff``; None if there is none.

    With no stand-off, a point that already keeps the safety distance is its own inspection point.
    """
    if standoff == 0.0 and grid.cells_of(xy)[2] and float(grid.distance_at(xy)) >= safety_distance:
        return (float(xy[0]), float(xy[1]))
    reach = standoff + search_radius
    res = grid.resolution
    lo_x, lo_y = (int(np.floor((xy[i] - reach - grid.origin[i]) / res)) for i in (0, 1))
    hi_x, hi_y = (int(np.floor((xy[i] + reach - grid.origin[i]) / res)) + 1 for i in (0, 1))
    lo_x, lo_y = max(lo_x, 0), max(lo_y, 0)
    hi_x, hi_y = min(hi_x, grid.width), min(hi_y, grid.height)
    if lo_x >= hi_x or lo_y >= hi_y:
        return None
    iy, ix = np.mgrid[lo_y:hi_y, lo_x:hi_x]
    safe = grid.distance[lo_y:hi_y, lo_x:hi_x] >= safety_distance
    if not safe.any():
        return None
    centres = grid.centres(ix[safe], iy[safe])
    r = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
    within = r <= reach
    if not within.any():
        return None
    centres, r = centres[within], r[within]
    best = np.lexsort((r, np.abs(r - standoff)))[0]
    return (float(centres[best, 0]), float(centres[best, 1]))


def way_out(
    grid: SemanticGrid, xy: tuple[float, float], safety_distance: float
) -> tuple[float, float] | None:
    """Where a robot at ``xy`` inside the safety margin steps to first: the nearest cell centre
    that keeps ``safety_distance`` within 2 m; None if there is none. A robot in an area blocked
    around it (cells of :data:`~planners.grid.BLOCKED_CLASS`: open ground that the planner keeps
    robots out of) is led out however far that is: the search goes on twice as far each time,
    up to the whole map. Deep in an obstacle of the map it is not (a bad position fix, or a map
    that is wrong there: no way out is safe to guess)."""
    ix, iy, inside = grid.cells_of(xy)
    in_area = bool(inside) and grid.classes[int(grid.labels[iy, ix])].name == BLOCKED_CLASS
    radius = 2.0
    extent = math.hypot(grid.width, grid.height) * grid.resolution
    while True:
        point = inspection_point(
            grid, xy, standoff=0.0, safety_distance=safety_distance, search_radius=radius
        )
        if point is not None or not in_area or radius >= extent:
            return point
        radius *= 2.0


def find_targets(grid: SemanticGrid, params: TargetParams) -> tuple[Target, ...]:
    """Cluster the grid's task cells into targets; the grid's depot, if any, is target 0.

    Targets are numbered depot first, then by centroid (top row first, then west to east),
    so that ids are stable for a given map.
    """
    iy, ix = np.nonzero(grid.kind_mask(CellKind.TASK))
    targets: list[Target] = []

    def add(xy: tuple[float, float], kind: TargetKind, cells: int) -> None:
        point = inspection_point(
            grid,
            xy,
            standoff=0.0 if kind is TargetKind.DEPOT else params.standoff,
            safety_distance=params.safety_distance,
            search_radius=params.search_radius,
        )
        targets.append(Target(id=len(targets), xy=xy, inspect_xy=point, kind=kind, cells=cells))

    if grid.depot is not None:
        add(grid.depot, TargetKind.DEPOT, 0)
    if iy.size == 0:
        return tuple(targets)
    points = grid.centres(ix, iy)
    eps = params.eps if params.eps is not None else 1.5 * grid.resolution
    from sklearn.cluster import DBSCAN  # here: importing scikit-learn takes about a second

    labels = DBSCAN(eps=eps, min_samples=params.min_samples).fit_predict(points)
    kept = labels >= 0
    if not kept.any():
        return tuple(targets)
    labels, points = labels[kept], points[kept]
    n = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=n)
    centroids = np.stack(
        [np.bincount(labels, points[:, 0], n) / counts, np.bincount(labels, points[:, 1], n) / counts], axis=1
    )
    order = np.lexsort((centroids[:, 0], -centroids[:, 1]))
    for c in order:
        add((float(centroids[c, 0]), float(centroids[c, 1])), TargetKind.TASK, int(counts[c]))
    return tuple(targets)
