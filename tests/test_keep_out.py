"""A coverage route bent around no-fly areas: it keeps clear of them, flies every stretch of
the pattern that is clear, starts and ends where the pattern does."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from shapely.geometry.base import BaseGeometry

from planners.blocking import BlockedArea
from planners.mapping.coverage import coverage_path, rectangle
from planners.mapping.errors import MappingError
from planners.mapping.frames import PinholeCamera
from planners.mapping.keep_out import route_around

CAMERA = PinholeCamera.from_fov(64, 48, 60.0)
HOME = (2.0, 1.0)


def pattern(w: float = 30.0, h: float = 20.0) -> list[tuple[float, float]]:
    plan = coverage_path(rectangle(0, 0, w, h), CAMERA, altitude=4.0)
    return [HOME, *plan.waypoints, HOME]


def area_shape(a: BlockedArea) -> BaseGeometry:
    if a.centre is not None:
        return shapely.Point(a.centre).buffer(a.radius, quad_segs=64)
    return shapely.make_valid(shapely.Polygon(a.polygon))


def clearance_of(waypoints: tuple[tuple[float, float], ...], areas: list[BlockedArea]) -> float:
    """The least distance from the route's legs to any of the areas (exact for circles)."""
    legs = shapely.linestrings(np.stack([np.asarray(waypoints[:-1]), np.asarray(waypoints[1:])], axis=1))
    least = math.inf
    for a in areas:
        if a.centre is not None:
            d = shapely.distance(legs, shapely.Point(a.centre)) - a.radius
        else:
            d = shapely.distance(legs, area_shape(a))
        least = min(least, float(np.min(d)))
    return least


def random_areas(rng: np.random.Generator, n: int) -> list[BlockedArea]:
    out = []
    for _ in range(n):
        x, y = rng.uniform(4, 26), rng.uniform(4, 16)
        if rng.random() < 0.5:
            out.append(BlockedArea(centre=(x, y), radius=float(rng.uniform(0.5, 3.0))))
        else:
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            r = rng.uniform(0.5, 3.0, k)
            corners = tuple(
                (x + ri * math.cos(t), y + ri * math.sin(t)) for ri, t in zip(r, ang, strict=True)
            )
            out.append(BlockedArea(polygon=corners))
    return out


def test_a_route_clear_of_every_area_is_flown_as_it_is() -> None:
    route = pattern()
    far = [BlockedArea(centre=(100.0, 100.0), radius=5.0)]
    assert route_around(route, [], 1.0).waypoints == tuple(route)
    out = route_around(route, far, 1.0)
    assert out.waypoints == tuple(route) and out.around == ()


@pytest.mark.parametrize("seed", range(40))
def test_the_route_keeps_clear_and_flies_every_clear_stretch(seed: int) -> None:
    rng = np.random.default_rng(seed)
    areas = random_areas(rng, int(rng.integers(1, 5)))
    clearance = float(rng.uniform(0.0, 1.5))
    route = pattern()
    out = route_around(route, areas, clearance)
    assert out.waypoints[0] == HOME and out.waypoints[-1] == HOME
    assert clearance_of(out.waypoints, areas) >= clearance - 1e-9
    assert set(out.around) <= set(range(len(areas))) and out.around
    # Every point of the pattern clear of the areas is on the route flown, or within 5 cm of it
    # where a waypoint that close to the one before was left out (unless a pocket the areas
    # close in holds it); clear: 5 cm more than the clearance (circles are drawn as polygons
    # around them).
    flown = shapely.LineString(out.waypoints)
    keep_out = shapely.union_all([area_shape(a).buffer(clearance + 0.05) for a in areas])
    for a, b in itertools.pairwise(route):
        for t in np.linspace(0.0, 1.0, 25):
            p = shapely.Point(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
            if not keep_out.covers(p) and out.unreached == 0:
                assert flown.distance(p) < 0.05


def test_the_way_around_is_the_short_side() -> None:
    """A line through a circle's centre goes round half of it: about pi times the grown radius,
    not the whole outline."""
    area = BlockedArea(centre=(10.0, 0.3), radius=2.0)
    out = route_around([(0.0, 0.0), (20.0, 0.0)], [area], 1.0)
    length = float(np.sum(np.hypot(*np.diff(np.asarray(out.waypoints), axis=0).T)))
    grown = 3.0
    half_chord = math.sqrt(grown**2 - 0.3**2)
    assert length == pytest.approx(20.0 - 2 * half_chord + math.pi * grown, rel=0.03)
    assert clearance_of(out.waypoints, [area]) >= 1.0 - 1e-9


def test_a_surveyor_taking_off_near_an_area_leaves_it_by_the_nearest_way() -> None:
    area = BlockedArea(centre=(3.0, 1.0), radius=0.5)
    out = route_around(pattern(), [area], 1.5)  # home is 1 m from its edge
    first = out.waypoints[1]
    assert area.centre is not None
    assert 2.0 <= math.dist(first, area.centre) <= 2.0 / math.cos(math.pi / 32) + 1e-3
    assert first[0] < HOME[0]  # straight away from the area
    assert clearance_of(out.waypoints[1:-1], [area]) >= 1.5 - 1e-9
    assert out.waypoints[-1] == HOME


def test_stretches_the_areas_close_in_are_left_out_and_counted() -> None:
    ring = [
        BlockedArea(centre=(15.0 + 5.0 * math.cos(t), 10.0 + 5.0 * math.sin(t)), radius=1.5)
        for t in np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ]
    out = route_around(pattern(), ring, 0.5)
    assert out.unreached > 0
    assert clearance_of(out.waypoints, ring) >= 0.5 - 1e-9
    inside = shapely.Point(15.0, 10.0).buffer(2.0)
    assert not shapely.LineString(out.waypoints).intersects(inside)


def test_a_negative_clearance_is_refused() -> None:
    with pytest.raises(MappingError, match="clearance"):
        route_around(pattern(), [BlockedArea(centre=(5.0, 5.0), radius=1.0)], -1.0)


def test_a_start_in_a_ring_of_areas_leaves_to_the_outside_not_into_the_pocket() -> None:
    """Nearer the ring's inner edge, the nearest way out is into the pocket it closes in, from
    where nothing else can be reached: the way out goes to the outside."""
    centre = (15.0, 10.0)
    ring = [
        BlockedArea(centre=(centre[0] + 5.0 * math.cos(t), centre[1] + 5.0 * math.sin(t)), radius=1.5)
        for t in np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ]
    start = (centre[0] + 3.4, centre[1])  # in the band, 0.3 m from the pocket, 3.5 m from outside
    out = route_around([start, (28.0, 10.0), (28.0, 18.0), start], ring, 0.4)
    first = out.waypoints[1]
    assert math.dist(first, centre) > 6.0
    assert clearance_of(out.waypoints[1:-1], ring) >= 0.4 - 1e-9
    assert out.waypoints[-1] == start and out.unreached == 0


def test_an_end_the_areas_close_in_is_an_error() -> None:
    centre = (15.0, 10.0)
    ring = [
        BlockedArea(centre=(centre[0] + 5.0 * math.cos(t), centre[1] + 5.0 * math.sin(t)), radius=1.5)
        for t in np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ]
    with pytest.raises(MappingError, match=r"no way around the no-fly areas leads back to \(15.00, 10.00\)"):
        route_around([(1.0, 1.0), (28.0, 1.0), centre], ring, 0.4)
