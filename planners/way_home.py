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

import math
from collections.abc import Sequence

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .blocking import BlockedArea
from .errors import MappingError, RoadmapError
from .grid import SemanticGrid
from .grid_paths import grid_paths
from .mapping.keep_out import route_around
from .roadmap import segments_clear

Point = tuple[float, float]

__all__ = ["air_way", "ground_way"]

_JOIN_M = 1.0  # an end joins the safe cells up to this much further than the nearest
_JOINS = 256  # and at most this many of them


def air_way(here: Point, home: Point, areas: Sequence[BlockedArea], clearance: float) -> tuple[Point, ...]:
    """The waypoints between ``here`` and ``home`` that keep ``clearance`` metres from ``areas``.

    Raises :class:`~planners.errors.MappingError` when the areas close the way."""
    if not all(math.isfinite(v) for v in (*here, *home)):
        raise MappingError(f"a way home needs finite positions, got {here} and {home}")
    if math.dist(here, home) < 1e-3:
        return ()
    flight = route_around((here, home), areas, clearance)
    if flight.unreached:
        raise MappingError(f"the blocked areas close the way from {_at(here)} to {_at(home)}")
    return flight.waypoints[1:-1] if flight.around else ()


def ground_way(
    grid: SemanticGrid, blocked: SemanticGrid, here: Point, home: Point, safety_distance: float
) -> tuple[Point, ...]:
    """The waypoints of the shortest way from ``here`` to ``home`` that keeps ``safety_distance``
    metres from the obstacles of ``blocked`` (``grid``, the map, with the blocked areas in it).

    Each end joins the safe cells near it (within a metre of the nearest) that it reaches in a
    straight line through no obstacle: of ``blocked`` for an end outside the areas, of ``grid``
    for one inside (it leaves by the nearest way). Raises :class:`~planners.errors.RoadmapError`
    when no such way joins them."""
    _finite(here, home)
    if math.dist(here, home) < blocked.resolution:
        return ()
    paths = grid_paths(blocked, safety_distance)
    safe = paths.node_of_cell >= 0
    iy, ix = np.nonzero(safe)  # node k is the k-th safe cell in row-major order
    if not iy.size:
        raise RoadmapError(f"no cell of the map keeps {safety_distance:g} m from obstacles")
    centres = blocked.centres(ix, iy)
    n = iy.size
    start, goal = n, n + 1
    graph = paths.graph.tocoo()
    rows, cols, weights = [graph.row], [graph.col], [graph.data]
    for end, node in ((here, start), (home, goal)):
        near, d = _joins(grid, blocked, centres, end)
        rows.append(np.full(near.size, node))
        cols.append(near)
        weights.append(d / blocked.resolution)
    joined = sparse.csr_array(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n + 2, n + 2)
    )
    _, pred = csgraph.dijkstra(joined, directed=False, indices=start, return_predecessors=True)
    if pred[goal] < 0:
        raise RoadmapError(f"no way {safety_distance:g} m clear of obstacles from {_at(here)} to {_at(home)}")
    nodes = [int(pred[goal])]
    while nodes[-1] != start:
        nodes.append(int(pred[nodes[-1]]))
    cells = centres[np.asarray(nodes[-2::-1])]
    points = np.vstack([np.asarray([here]), cells, np.asarray([home])])
    return tuple((float(x), float(y)) for x, y in _pulled(blocked, points, safety_distance)[1:-1])


def _joins(
    grid: SemanticGrid, blocked: SemanticGrid, centres: np.ndarray, p: Point
) -> tuple[np.ndarray, np.ndarray]:
    """The safe cells (indices into ``centres``) that ``p`` joins, and their distances."""
    d = np.hypot(*(centres - np.asarray(p, dtype=float)).T)
    near = np.nonzero(d <= d.min() + _JOIN_M)[0]
    near = near[np.argsort(d[near])[:_JOINS]]
    inside_an_area = float(blocked.distance_at(p)) <= 0.0 < float(grid.distance_at(p))
    walls = grid if inside_an_area else blocked
    clear = segments_clear(walls, np.repeat([p], near.size, axis=0), centres[near], walls.resolution / 2)
    if not clear.any():  # (an end in an obstacle's cell: a bad fix, or a map wrong there)
        return near[:1], d[near[:1]]
    return near[clear], d[near[clear]]


def _finite(*points: Point) -> None:
    for p in points:
        if not all(math.isfinite(v) for v in p):
            raise RoadmapError(f"a way home needs finite positions, got {p}")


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
