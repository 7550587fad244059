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
from scipy.sparse.csgraph import dijkstra
from shapely.geometry.base import BaseGeometry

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

__all__ = ["AroundRoute", "route_around"]


@dataclass(frozen=True, slots=True)
class AroundRoute:
    """The route as flown: its waypoints (the original route's first and last among them), the
    indices of the areas it was bent for, and how many stretches of the original route were
    left out because no way around the areas reaches them (an area's inside, a pocket the
    areas close in)."""

    waypoints: tuple[Point, ...]
    around: tuple[int, ...]
    unreached: int = 0

    @property
    def length(self) -> float:
        """Metres flown along the waypoints."""
        w = np.asarray(self.waypoints, dtype=np.float64).reshape(-1, 2)
        return float(np.hypot(*np.diff(w, axis=0).T).sum())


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


def _corners(region: BaseGeometry) -> npt.NDArray[np.float64]:
    """The outline's vertices, every ring's, without repeats."""
    rings = shapely.get_rings(shapely.get_parts(region))
    pts = [np.asarray(r.coords, dtype=np.float64)[:-1] for r in rings]
    return np.unique(np.concatenate(pts), axis=0) if pts else np.zeros((0, 2))


class _Ways:
    """Shortest ways between points outside a region, around it."""

    def __init__(self, region: BaseGeometry) -> None:
        self.region = region
        self.solid = region.buffer(-_TOUCH)  # what a way may not cross
        shapely.prepare(self.solid)
        self.corners = _corners(region)
        n = len(self.corners)
        i, j = np.triu_indices(n, k=1)
        ok = self._clear(self.corners[i], self.corners[j])
        d = np.hypot(*(self.corners[i] - self.corners[j]).T)
        self.graph = np.zeros((n + 2, n + 2))
        self.graph[i[ok], j[ok]] = d[ok]
        self.graph[j[ok], i[ok]] = d[ok]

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
        g = self.graph.copy()
        for k, end in ((n, a), (n + 1, b)):
            ok = self._clear(np.repeat(end, n, axis=0), self.corners)
            d = np.hypot(*(self.corners - end).T)
            g[k, :n] = np.where(ok, d, 0.0)
            g[:n, k] = g[k, :n]
        dist, pred = dijkstra(g, directed=False, indices=n, return_predecessors=True)
        if not math.isfinite(dist[n + 1]):
            return None
        way: list[Point] = []
        v = int(pred[n + 1])
        while v != n:
            way.append((float(self.corners[v, 0]), float(self.corners[v, 1])))
            v = int(pred[v])
        return way[::-1]

    def out_of(self, p: Point) -> Point:
        """The nearest point of the outline to ``p`` (a point inside the region)."""
        near = shapely.get_coordinates(shapely.shortest_line(self.region.boundary, shapely.Point(p)))[0]
        return float(near[0]), float(near[1])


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
    return AroundRoute(tuple(out), hit, unreached)
