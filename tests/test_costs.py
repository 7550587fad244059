from __future__ import annotations

import math

import numpy as np
import pytest

from planners.costs import (
    arc_cost,
    edge_risk_integrals,
    rates_at,
    route_metrics,
    segment_risk_integrals,
    terrain_matters,
)
from planners.geometry import sample_segments
from planners.grid import make_grid
from planners.team import CollisionModel, Platform, RobotSpec

from .conftest import CLASSES, OBSTACLE, ROUGH

GROUND = RobotSpec("ugv", Platform.GROUND, 0.5, terrain_rates={"default": 1e-5, "rough": 0.05})
DRONE = RobotSpec("uav", Platform.AERIAL, 1.0, collision=CollisionModel(beta=10.0, d_half=0.25))


def corridor():  # type: ignore[no-untyped-def]
    """10 m x 3 m at 0.1 m: walls along the north and south edges, rough ground for x in [4, 6)."""
    labels = np.zeros((30, 100), dtype=np.uint8)
    labels[0, :] = labels[-1, :] = OBSTACLE
    labels[1:-1, 40:60] = ROUGH
    return make_grid(labels, CLASSES, resolution=0.1)


def test_traversability_risk_matches_hand_computation() -> None:
    g = corridor()
    path = [(1.0, 1.55), (9.0, 1.55)]  # 8 m east along the middle row: 2 m rough, 6 m plain
    m = route_metrics(g, GROUND, path)
    assert m.distance_m == pytest.approx(8.0)
    assert m.time_s == pytest.approx(16.0)
    assert m.traversability_risk == pytest.approx(1 - math.exp(-(0.05 * 2.0 + 1e-5 * 6.0)), rel=1e-9)
    assert m.collision_risk == 0.0


def test_collision_risk_matches_hand_computation() -> None:
    g = corridor()
    # Row iy = 15 (y = 1.55): the nearest wall cell centres are rows 0 and 29, 1.5 and 1.4 m away.
    d = 1.4
    rate = 1.0 / (1.0 + math.exp(10.0 * (d - 0.25)))
    m = route_metrics(g, DRONE, [(2.0, 1.55), (8.0, 1.55)])  # >= 1.4 m from the map's ends too
    assert m.collision_risk == pytest.approx(1 - math.exp(-rate * 6.0), rel=1e-9)
    assert m.traversability_risk == 0.0
    terrain, collision = rates_at(g, DRONE, np.array([[5.0, 0.15]]))  # one cell off the wall
    assert collision[0] == pytest.approx(1.0 / (1.0 + math.exp(10.0 * (0.1 - 0.25))))
    assert terrain[0] == 0.0


def test_polyline_metrics_add_up_over_corners() -> None:
    g = corridor()
    a = route_metrics(g, GROUND, [(1.0, 1.05), (5.0, 1.05), (5.0, 2.05), (9.0, 2.05)])
    assert a.distance_m == pytest.approx(9.0)
    assert a.traversability_risk == pytest.approx(1 - math.exp(-(0.05 * 3.0 + 1e-5 * 6.0)), rel=1e-9)


def test_arc_cost_is_time_plus_weighted_accident_probability() -> None:
    c = arc_cost(np.array([10.0]), np.array([0.2]), speed=0.5, safety_weight=3.0)
    assert c[0] == pytest.approx(20.0 + 3.0 * (1 - math.exp(-0.2)))


def test_edge_risk_integrals_match_rates_at_for_every_robot() -> None:
    g = corridor()
    a = np.array([[1.0, 1.55], [5.0, 0.35], [0.2, 2.9]])
    b = np.array([[9.0, 1.55], [5.5, 2.65], [9.9, 0.1]])
    points, edge, ds = sample_segments(a, b, g.resolution)
    got = edge_risk_integrals(g, [GROUND, DRONE], points, edge, ds, 4)
    assert got.shape == (4, 2)
    for k, robot in enumerate((GROUND, DRONE)):
        terrain, collision = rates_at(g, robot, points)
        want = np.bincount(edge, (terrain + collision) * ds, minlength=4)
        assert np.allclose(got[:, k], want, rtol=1e-12, atol=0.0)
    assert got[3].tolist() == [0.0, 0.0]  # an edge without samples


def test_segment_risk_integrals_equal_the_sampled_ones_on_and_off_the_map() -> None:
    g = corridor()
    rng = np.random.default_rng(4)
    a = rng.uniform([-1.0, -0.5], [11.0, 3.5], (40, 2))
    b = rng.uniform([-1.0, -0.5], [11.0, 3.5], (40, 2))
    a[5] = b[5]  # a zero-length segment
    a[6], b[6] = [1.0, 1.0], [3.0, 1.0]  # pieces whose midpoints lie on cell sides
    points, edge, ds = sample_segments(a, b, g.resolution)
    want = edge_risk_integrals(g, [GROUND, DRONE], points, edge, ds, len(a))
    got = segment_risk_integrals(g, [GROUND, DRONE], a, b, g.resolution)
    assert np.allclose(got, want, rtol=1e-12, atol=1e-15)
    assert got[5].tolist() == [0.0, 0.0]


def test_terrain_matters_only_for_robots_whose_rates_differ() -> None:
    g = corridor()
    assert terrain_matters(g, GROUND)
    assert not terrain_matters(g, DRONE)
