"""The way home for a robot sent home while areas are blocked for its kind.

A robot's own return home knows nothing of the operator's blocked areas: PX4's return to
launch flies straight home, and Nav2 plans its own path. These functions give the waypoints
to go by instead, between where the robot is and its home (neither included):

* :func:`air_way`: the straight line home, bent around the areas by the clearance
  (:func:`planners.mapping.keep_out.route_around`); none where the line keeps clear.
* :func:`ground_way`: the shortest path on the map with the areas blocked for the robot's
  kind burned in (the 16-connected safe-cell graph of :mod:`planners.grid_paths`), pulled
  straight between the points of it that see each other.

As for the survey flight, an end inside an area (a robot the area was laid on, a home inside
one) is left or reached by the nearest way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.sparse import csgraph

from .blocking import BlockedArea
from .errors import MappingError, RoadmapError
from .grid import SemanticGrid
from .grid_paths import grid_paths
from .mapping.keep_out import route_around
from .roadmap import segments_clear

Point = tuple[float, float]

__all__ = ["air_way", "ground_way"]


def air_way(here: Point, home: Point, areas: Sequence[BlockedArea], clearance: float) -> tuple[Point, ...]:
    """The waypoints between ``here`` and ``home`` that keep ``clearance`` metres from ``areas``.

    Raises :class:`~planners.errors.MappingError` when the areas close the way."""
    flight = route_around((here, home), areas, clearance)
    if flight.unreached:
        raise MappingError(f"the blocked areas close the way from {_at(here)} to {_at(home)}")
    return flight.waypoints[1:-1] if flight.around else ()


def ground_way(grid: SemanticGrid, here: Point, home: Point, safety_distance: float) -> tuple[Point, ...]:
    """The waypoints of the shortest way from ``here`` to ``home`` on ``grid`` that keeps
    ``safety_distance`` metres from its obstacles (``grid`` with the blocked areas in them).

    Raises :class:`~planners.errors.RoadmapError` when no such way joins them."""
    paths = grid_paths(grid, safety_distance)
    safe = paths.node_of_cell >= 0
    if not safe.any():
        raise RoadmapError(f"no cell of the map keeps {safety_distance:g} m from obstacles")
    start = _node_near(grid, safe, paths.node_of_cell, here)
    goal = _node_near(grid, safe, paths.node_of_cell, home)
    _, pred = csgraph.dijkstra(paths.graph, directed=False, indices=start, return_predecessors=True)
    if goal != start and pred[goal] < 0:
        raise RoadmapError(
            f"no way {safety_distance:g} m clear of obstacles joins {_at(here)} to {_at(home)}"
        )
    nodes = [goal]
    while nodes[-1] != start:
        nodes.append(int(pred[nodes[-1]]))
    iy, ix = np.nonzero(safe)  # node k is the k-th safe cell in row-major order
    order = np.asarray(nodes[::-1])
    cells = grid.centres(ix[order], iy[order])
    points = np.vstack([np.asarray([here]), cells, np.asarray([home])])
    return tuple((float(x), float(y)) for x, y in _pulled(grid, points, safety_distance)[1:-1])


def _node_near(grid: SemanticGrid, safe: np.ndarray, node_of_cell: np.ndarray, p: Point) -> int:
    """The graph node of the safe cell nearest ``p`` (its own cell where that is safe)."""
    ix, iy, inside = grid.cells_of(np.asarray(p, dtype=float))
    if bool(inside) and safe[iy, ix]:
        return int(node_of_cell[iy, ix])
    sy, sx = np.nonzero(safe)
    d = np.hypot(*(grid.centres(sx, sy) - np.asarray(p, dtype=float)).T)
    k = int(np.argmin(d))
    return int(node_of_cell[sy[k], sx[k]])


def _pulled(grid: SemanticGrid, points: np.ndarray, safety: float) -> np.ndarray:
    """The points kept when each one is joined straight to the furthest later one it sees
    (keeping ``safety``); a point that sees none but the next is joined to the next."""
    kept = [0]
    i, last = 0, len(points) - 1
    while i < last:
        later = points[i + 1 :]
        clear = segments_clear(grid, np.repeat(points[i : i + 1], len(later), axis=0), later, safety)
        seen = np.nonzero(clear)[0]
        i = i + 1 + (int(seen[-1]) if seen.size else 0)
        kept.append(i)
    return points[kept]


def _at(p: Point) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"
