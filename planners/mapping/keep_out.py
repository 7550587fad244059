"""A survey flight kept out of no-fly areas: the coverage route bent around them.

The lawn-mower pattern (:func:`planners.mapping.coverage.coverage_path`) covers the map's whole
rectangle. Where areas the surveyor must keep out of lie under it (a mission's blocked areas
that apply to drones), :func:`route_around` keeps every stretch of the route that stays
``clearance`` metres clear of them, in the order flown, and joins each kept stretch to the next
by the shortest way around the areas (a visibility graph over the outline of the areas grown
by the clearance). The camera sees the area from its edges; nothing is flown over it.

Circles become polygons that contain them (their edges touch the grown circle), so a route
along the outline keeps at least the clearance.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from shapely.geometry.base import BaseGeometry

from .coverage import path_length
from .errors import MappingError

if TYPE_CHECKING:
    from planners.blocking import BlockedArea

Point = tuple[float, float]

#: Line segments per quarter circle of a grown outline.
_QUAD_SEGS = 8
#: How far (metres) inside the grown outline a way around may reach: a way along the outline
#: touches it, and rounding must not count that as crossing. The outline is grown by twice as
#: much more, so that a way kept out of what is left keeps the clearance.
_TOUCH = 1e-4

#: Waypoints closer than this (metres) to the one before are left out where the way keeps out
#: without them (they come where a leg meets the outline near a corner).
_SHORTEST_LEG = 0.05

__all__ = ["AroundRoute", "route_around"]


@dataclass(frozen=True, slots=True)
class AroundRoute:
    """The route as flown: its waypoints (the original route's first and last among them), the
    indices of the areas it was bent for, and how many stretches of the original route outside
    the areas were left out because no way around them reaches there (a pocket they close in)."""

    waypoints: tuple[Point, ...]
    around: tuple[int, ...]
    unreached: int = 0

    @property
    def length(self) -> float:
        """Metres flown along the waypoints."""
        return path_length(self.waypoints)


def _grown(area: BlockedArea, clearance: float) -> BaseGeometry:
    """The area grown by a little more than ``clearance`` (:data:`_TOUCH`), as a polygon that
    contains it: grown further where the polygon's chords of the rounded corners cut inside."""
    want = clearance + 2.0 * _TOUCH
    if area.centre is not None:
        shape: BaseGeometry = shapely.Point(area.centre)
        base = area.radius
    else:
        shape, base = shapely.make_valid(shapely.Polygon(area.polygon)), 0.0
    grow = (base + want) / math.cos(math.pi / (4 * _QUAD_SEGS))
    for _ in range(4):
        out = shape.buffer(grow, quad_segs=_QUAD_SEGS)
        got = float(shapely.distance(out.boundary, shape)) - base
        if got >= want - 1e-9:
            return out
        grow += max(want - got, 1e-6) * 1.5
    raise AssertionError(f"growing {area.describe()} by {clearance} m fell short")  # pragma: no cover


class _Ways:
    """Shortest ways between points outside a region, around it: along its outline's corners,
    joined by the segments that touch the outline at a corner without entering it (a shortest
    way bends only there, and only along a tangent)."""

    def __init__(self, region: BaseGeometry) -> None:
        self.region = region
        self.solid = region.buffer(-_TOUCH)  # what a way may not cross
        shapely.prepare(self.solid)
        rings = [
            np.asarray(r.coords, dtype=np.float64)[:-1] for r in shapely.get_rings(shapely.get_parts(region))
        ]
        rings = [r for r in rings if len(r) >= 3]
        self.corners = np.concatenate(rings) if rings else np.zeros((0, 2))
        self._prev = np.concatenate([np.roll(r, 1, axis=0) for r in rings]) if rings else self.corners
        self._next = np.concatenate([np.roll(r, -1, axis=0) for r in rings]) if rings else self.corners
        n = len(self.corners)
        i, j = np.triu_indices(n, k=1)
        c = self.corners
        keep = self._tangent(i, c[j]) & self._tangent(j, c[i])
        i, j = i[keep], j[keep]
        ok = self._clear(c[i], c[j])
        self._edges = (i[ok], j[ok], np.maximum(np.hypot(*(c[i[ok]] - c[j[ok]]).T), 1e-12))

    def _tangent(self, k: npt.NDArray[np.intp], towards: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        """Whether the lines from corners ``k`` towards the points ``towards`` leave both of
        each corner's neighbours on one side (or on the line)."""
        u = self.corners[k]
        d = towards - u
        a, b = self._prev[k] - u, self._next[k] - u
        side_a = d[:, 0] * a[:, 1] - d[:, 1] * a[:, 0]
        side_b = d[:, 0] * b[:, 1] - d[:, 1] * b[:, 0]
        scale = np.hypot(*d.T) * np.maximum(np.hypot(*a.T), np.hypot(*b.T))
        out: npt.NDArray[np.bool_] = side_a * side_b >= -1e-12 * scale**2
        return out

    def _clear(self, a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        lines = shapely.linestrings(np.stack([a, b], axis=1))
        hit = np.asarray(shapely.intersects(lines, self.solid), dtype=bool)
        return ~hit

    def between(self, p: Point, q: Point) -> list[Point] | None:
        """The corners a shortest way from ``p`` to ``q`` bends at (none: straight); None where
        no way reaches ``q``."""
        a, b = np.asarray([p], dtype=np.float64), np.asarray([q], dtype=np.float64)
        if self._clear(a, b)[0]:
            return []
        n = len(self.corners)
        if n == 0:
            return None
        rows, cols, weights = [self._edges[0]], [self._edges[1]], [self._edges[2]]
        for node, end in ((n, a), (n + 1, b)):
            seen = np.nonzero(self._tangent(np.arange(n), np.repeat(end, n, axis=0)))[0]
            seen = seen[self._clear(np.repeat(end, len(seen), axis=0), self.corners[seen])]
            rows.append(np.full(len(seen), node))
            cols.append(seen)
            weights.append(np.maximum(np.hypot(*(self.corners[seen] - end).T), 1e-12))
        graph = coo_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n + 2, n + 2)
        ).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        if not math.isfinite(dist[n + 1]):
            return None
        way: list[Point] = []
        v = int(pred[n + 1])
        while v != n:
            way.append((float(self.corners[v, 0]), float(self.corners[v, 1])))
            v = int(pred[v])
        return way[::-1]

    def out_of(self, p: Point) -> Point:
        """The nearest point of the outside of the region to ``p`` (a point inside it): on the
        outer outline of the part it is in, not on a pocket's."""
        here = shapely.Point(p)
        part = next((g for g in shapely.get_parts(self.region) if g.covers(here)), self.region)
        edge = part.exterior if isinstance(part, shapely.Polygon) else part.boundary
        near = shapely.get_coordinates(shapely.shortest_line(edge, here))[0]
        return float(near[0]), float(near[1])

    def shortened(self, route: list[Point], shortest: float) -> list[Point]:
        """``route`` without the waypoints less than ``shortest`` metres after the one before,
        where the way from that one to the next keeps out (the first and last stay)."""
        out = [route[0]]
        for k in range(1, len(route) - 1):
            p = route[k]
            if math.dist(out[-1], p) < shortest:
                a = np.asarray([out[-1]], dtype=np.float64)
                if self._clear(a, np.asarray([route[k + 1]], dtype=np.float64))[0]:
                    continue
            out.append(p)
        out.append(route[-1])
        return out


def _stretches(route: Sequence[Point], region: BaseGeometry) -> list[list[Point]]:
    """The parts of the route outside ``region``, in the order flown."""
    out: list[list[Point]] = []
    for a, b in itertools.pairwise(route):
        leg = shapely.LineString([a, b])
        if leg.length == 0:
            continue
        parts = [g for g in shapely.get_parts(leg.difference(region)) if g.length > 1e-9]
        keyed = []
        for g in parts:
            c = shapely.get_coordinates(g)
            if leg.project(shapely.Point(c[0])) > leg.project(shapely.Point(c[-1])):
                c = c[::-1]  # flown from a towards b
            keyed.append((leg.project(shapely.Point(c[0])), [(float(x), float(y)) for x, y in c]))
        out += [pts for _, pts in sorted(keyed, key=lambda k: k[0])]
    return out


def route_around(route: Sequence[Point], areas: Sequence[BlockedArea], clearance: float) -> AroundRoute:
    """``route`` flown ``clearance`` metres clear of ``areas``: its stretches outside them, each
    joined to the next by the shortest way around. An end inside (a surveyor that took off near
    an area) leaves by the nearest way out, and comes back to it at the end."""
    if not (math.isfinite(clearance) and clearance >= 0):
        raise MappingError(f"the clearance from no-fly areas must be >= 0 metres, got {clearance!r}")
    pts = [(float(x), float(y)) for x, y in route]
    if len(pts) < 2 or not areas:
        return AroundRoute(tuple(pts), ())
    grown = [_grown(a, clearance) for a in areas]
    lines = shapely.LineString(pts)
    hit = tuple(i for i, g in enumerate(grown) if lines.intersects(g))
    if not hit:
        return AroundRoute(tuple(pts), ())
    region = shapely.union_all(grown)  # (a way around one area keeps out of the others too)
    ways = _Ways(region)
    start, end = pts[0], pts[-1]
    stretches = _stretches(pts, region)
    if region.covers(shapely.Point(start)):
        stretches.insert(0, [start, ways.out_of(start)])
    if region.covers(shapely.Point(end)):
        stretches.append([ways.out_of(end), end])
    out: list[Point] = [start]
    unreached = 0
    for part in stretches:
        if part[0] != out[-1]:
            way = ways.between(out[-1], part[0])
            if way is None:
                unreached += 1
                continue
            out += way
            out.append(part[0])
        out += part[1:]
    if out[-1] != end:
        way = ways.between(out[-1], end)
        if way is None:  # (the end is reached: it is the start's own side, or left by its way out)
            raise MappingError(f"no way around the no-fly areas leads back to ({end[0]:.2f}, {end[1]:.2f})")
        out += [*way, end]
    return AroundRoute(tuple(ways.shortened(out, _SHORTEST_LEG)), hit, unreached)
