"""Roadmap: safe edges, terminal checks, bridging, shortest paths, local updates, paper maps."""

from __future__ import annotations

import heapq
import itertools
from pathlib import Path

import numpy as np
import pytest

from planners.errors import RoadmapError
from planners.grid import SemanticGrid, make_grid
from planners.maps import load_map
from planners.roadmap import (
    CANDIDATE_BRIDGE,
    CANDIDATE_LATTICE,
    CANDIDATE_TERMINAL_LATTICE,
    CANDIDATE_TERMINAL_PAIR,
    CANDIDATE_VISIBLE,
    NODE_BRIDGE,
    NODE_CORNER,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    sample_edges,
    segments_clear,
    shortest_paths,
    update_roadmap,
)

from .conftest import CLASSES, FREE, OBSTACLE

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "paper"
REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference"


def grid_of(labels: np.ndarray, res: float = 0.1, name: str = "test") -> SemanticGrid:
    return make_grid(labels.astype(np.uint8), CLASSES, resolution=res, source=name)


def empty(w: int, h: int) -> np.ndarray:
    return np.full((h, w), FREE, dtype=np.uint8)


def assert_edges_safe(rm: Roadmap, grid: SemanticGrid, s: float) -> None:
    """Independent check: sample every edge every resolution / 4 and read the distance field."""
    a = rm.nodes[rm.edges[:, 0]]
    b = rm.nodes[rm.edges[:, 1]]
    length = np.hypot(*(b - a).T)
    n = np.maximum(1, np.ceil(length / (grid.resolution / 4))).astype(int)
    seg = np.repeat(np.arange(len(a)), n + 1)
    k = np.arange(seg.size) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    frac = k / n[seg]
    pts = a[seg] + frac[:, None] * (b - a)[seg]
    d = grid.distance_at(pts)
    bad = d < s
    assert not bad.any(), f"edge {seg[bad][0]} passes {d[bad].min():.3f} m from an obstacle"


def edge_lookup(rm: Roadmap) -> dict[tuple[int, int], int]:
    return {(int(a), int(b)): k for k, (a, b) in enumerate(rm.edges)}


def polyline_length(p: np.ndarray) -> float:
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def cluttered(seed: int = 3) -> SemanticGrid:
    """8 x 6 m at 0.1 m with a dozen random boxes and an L-shaped wall."""
    rng = np.random.default_rng(seed)
    lab = empty(80, 60)
    for _ in range(12):
        x, y = rng.integers(5, 70), rng.integers(5, 50)
        w, h = rng.integers(2, 8), rng.integers(2, 8)
        lab[y : y + h, x : x + w] = OBSTACLE
    lab[20:45, 40:43] = OBSTACLE
    lab[42:45, 20:43] = OBSTACLE
    return grid_of(lab, name="cluttered")


def safe_points(grid: SemanticGrid, s: float, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    iy, ix = np.nonzero(grid.distance >= s + grid.resolution)
    pick = rng.choice(iy.size, n, replace=False)
    return grid.centres(ix[pick], iy[pick]) + rng.uniform(-0.3, 0.3, (n, 2)) * grid.resolution


# ----------------------------------------------------------------- construction


def test_every_edge_keeps_the_safety_distance() -> None:
    grid = cluttered()
    s = 0.25
    terms = safe_points(grid, s, 12)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=s, graph="lattice"))
    assert len(rm.edges) > 100
    assert_edges_safe(rm, grid, s)
    assert set(np.unique(rm.candidate_kind[rm.edge_candidate]).tolist()) >= {
        CANDIDATE_TERMINAL_PAIR,
        CANDIDATE_TERMINAL_LATTICE,
        CANDIDATE_LATTICE,
    }
    assert not rm.unconnected


def test_corner_graph_edges_are_safe_and_join_corners_of_the_obstacles() -> None:
    grid = cluttered()
    s = 0.25
    terms = safe_points(grid, s, 12)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=s))
    assert_edges_safe(rm, grid, s)
    assert not rm.unconnected
    assert (rm.node_kind == NODE_CORNER).sum() >= 8
    kinds = set(np.unique(rm.candidate_kind[rm.edge_candidate]).tolist())
    assert kinds <= {CANDIDATE_VISIBLE, CANDIDATE_BRIDGE}
    # Corner nodes keep the safety distance themselves, a little more than it.
    corners = rm.nodes[rm.node_kind == NODE_CORNER]
    assert (grid.distance_at(corners) >= s).all()
    # Each corner keeps its outline neighbours (a cell or more away); terminals take any direction.
    sides = rm.node_sides
    at_corner = sides[rm.node_kind == NODE_CORNER]
    assert np.isfinite(at_corner).all() and np.isnan(sides[rm.terminal_nodes]).all()
    assert (np.hypot(*(at_corner - rm.node_cells[rm.node_kind == NODE_CORNER][:, None, :]).T) > 0).all()
    # Edges are the valid candidates that are not redundant; a redundant one has a two-edge
    # detour through another node at most prune_tolerance longer.
    valid = rm.candidate_valid
    assert np.array_equal(rm.edge_candidate, np.nonzero(valid & ~rm.candidate_redundant)[0])
    length = {
        (int(x), int(y)): float(v)
        for (x, y), v in zip(rm.candidates[valid], rm.candidate_length[valid], strict=True)
    }
    tol = rm.params.prune_tolerance
    redundant = np.nonzero(rm.candidate_redundant)[0]
    assert redundant.size > 0
    for k in redundant.tolist():
        a, b = (int(v) for v in rm.candidates[k])
        whole = float(rm.candidate_length[k])
        detours = [
            length[(min(a, w), max(a, w))] + length[(min(w, b), max(w, b))]
            for w in range(len(rm.nodes))
            if w not in (a, b)
            and length.get((min(a, w), max(a, w)), np.inf) < whole
            and length.get((min(w, b), max(w, b)), np.inf) < whole
        ]
        assert detours and min(detours) <= (1 + tol) * whole + 1e-12


def test_corner_graph_paths_are_no_longer_than_the_fine_lattice_ones() -> None:
    """The corner graph bends at the outline's corners, where shortest paths bend: no path of
    a fine lattice (whose edges keep the same safety distance) is shorter."""
    grid = cluttered()
    s = 0.25
    terms = safe_points(grid, s, 12, seed=5)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=s))
    fine = build_roadmap(
        grid, terms, RoadmapParams(safety_distance=s, graph="lattice", lattice_reach=3, target_waypoints=6000)
    )
    a = shortest_paths(rm, rm.edge_length).weight
    b = shortest_paths(fine, fine.edge_length).weight
    off = ~np.eye(len(terms), dtype=bool)
    ratio = a[off] / b[off]
    assert ratio.max() <= 1.0 + 1e-6
    assert np.median(ratio) < 1.0


def test_segment_check_is_exact_at_cell_corners() -> None:
    lab = empty(20, 20)
    lab[10, 10] = OBSTACLE
    grid = grid_of(lab, res=1.0)
    # Cell (10, 10) is unsafe at s = 0.5 only itself (neighbours are 1 m away).
    s = 0.5
    corner = np.array([10.0, 10.0])
    a = np.array([[5.0, 5.0], [5.0, 5.5], [2.5, 10.5], [2.5, 9.999]])
    b = np.array([[15.0, 15.0], [15.0, 5.5], [17.5, 10.5], [17.5, 9.999]])
    ok = segments_clear(grid, a, b, s)
    # Through the corner of the unsafe cell: rejected; clear row: accepted; through it: rejected;
    # within 1e-3 m of its edge: accepted.
    assert ok.tolist() == [False, True, False, True]
    assert grid.distance_at(corner) == 0.0


def test_terminal_walled_off_is_reported_and_others_stay_connected() -> None:
    lab = empty(60, 40)
    lab[10:21, 30:41] = OBSTACLE
    lab[12:19, 32:39] = FREE  # a sealed room around (3.55, 1.55)
    grid = grid_of(lab, name="walled")
    terms = np.array([[0.55, 0.55], [5.55, 3.55], [3.55, 1.55], [1.05, 3.55]])
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.2))
    assert [u.terminal for u in rm.unconnected] == [2]
    reason = rm.unconnected[0].reason
    assert "terminal 2" in reason and "(3.55, 1.55)" in reason
    assert "free region not connected to terminal 0" in reason and "0.20 m" in reason
    pp = shortest_paths(rm, rm.edge_length)
    ok = [0, 1, 3]
    assert np.isfinite(pp.weight[np.ix_(ok, ok)]).all()
    assert np.isinf(pp.weight[2, ok]).all() and np.isinf(pp.weight[ok, 2]).all()
    assert rm.connected.tolist() == [True, True, False, True]
    with pytest.raises(RoadmapError, match="no path from terminal 0 to terminal 2"):
        pp.node_path(0, 2)


def test_terminal_too_close_or_outside_is_reported_without_edges() -> None:
    lab = empty(40, 30)
    lab[15, 20] = OBSTACLE
    grid = grid_of(lab, name="post")
    terms = np.array([[0.55, 0.55], [2.15, 1.55], [3.55, 2.55], [9.0, 1.0]])
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.3))
    got = {u.terminal: u.reason for u in rm.unconnected}
    assert sorted(got) == [1, 3]
    assert "terminal 1 at (2.15, 1.55) is 0.10 m from an obstacle" in got[1]
    assert "under the safety distance 0.30 m" in got[1]
    assert "terminal 3 at (9.00, 1.00) lies outside the map" in got[3]
    assert not np.isin(rm.edges, [1, 3]).any()
    pp = shortest_paths(rm, rm.edge_length)
    assert np.isfinite(pp.weight[0, 2])


def test_anchor_that_is_unsafe_makes_every_terminal_unreachable_with_a_reason() -> None:
    lab = empty(40, 30)
    lab[15, 20] = OBSTACLE
    grid = grid_of(lab)
    terms = np.array([[2.15, 1.55], [0.55, 0.55], [3.55, 2.55]])
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.3))
    assert [u.terminal for u in rm.unconnected] == [0, 1, 2]
    assert "no anchor terminal keeps the safety distance" in rm.unconnected[1].reason
    # Without anchors only the unsafe terminal is reported, and the others are joined.
    free = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.3), anchors=())
    assert [u.terminal for u in free.unconnected] == [0]


def test_any_anchor_is_enough() -> None:
    lab = empty(60, 20)
    lab[:, 29:31] = OBSTACLE  # two separate halves
    grid = grid_of(lab)
    terms = np.array([[0.55, 0.55], [2.05, 1.55], [4.05, 0.55], [5.55, 1.55]])
    one = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.2))
    assert [u.terminal for u in one.unconnected] == [2, 3]
    two = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.2), anchors=[0, 3])
    assert two.unconnected == ()
    left = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.2), anchors=[0, 1])
    assert [u.terminal for u in left.unconnected] == [2, 3]
    assert "not connected to any of terminals 0, 1" in left.unconnected[0].reason


@pytest.mark.parametrize("passages", [0.0, 1.0])
def test_narrow_corridor_between_two_rooms_is_bridged(passages: float) -> None:
    lab = empty(80, 40)
    lab[:, 38:42] = OBSTACLE
    lab[18:23, 38:42] = FREE  # 0.5 m wide: narrower than the 1 m spacing, wider than 2 s
    grid = grid_of(lab, name="rooms")
    s = 0.2
    terms = np.array([[1.0, 3.5], [7.0, 0.5], [1.5, 0.5]])
    params = RoadmapParams(safety_distance=s, waypoint_spacing=1.0, passage_width=passages)
    rm = build_roadmap(grid, terms, params)
    assert rm.unconnected == ()
    if passages == 0.0:
        assert (rm.node_kind == NODE_BRIDGE).sum() > 0
        assert (rm.candidate_kind == CANDIDATE_BRIDGE).sum() > 0
    assert_edges_safe(rm, grid, s)
    pp = shortest_paths(rm, rm.edge_length)
    line = pp.polyline(0, 1)
    k = int(np.nonzero((line[:-1, 0] < 4.0) & (line[1:, 0] >= 4.0))[0][0])
    y = np.interp(4.0, line[k : k + 2, 0], line[k : k + 2, 1])
    assert 1.8 < y < 2.3, "the path goes through the corridor"
    # Close to the geodesic through the corridor (about 7.1 m).
    assert 6.7 < pp.weight[0, 1] < 7.8


def test_construction_is_deterministic() -> None:
    grid = cluttered()
    terms = safe_points(grid, 0.25, 8)
    a = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.25, seed=1))
    b = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.25, seed=1))
    assert np.array_equal(a.edges, b.edges)
    assert np.array_equal(a.nodes, b.nodes)


def test_bad_input_raises_roadmap_error_naming_it() -> None:
    grid = grid_of(empty(20, 20))
    with pytest.raises(RoadmapError, match="safety_distance"):
        RoadmapParams(safety_distance=0.0)
    with pytest.raises(RoadmapError, match="waypoint_spacing"):
        RoadmapParams(safety_distance=0.2, waypoint_spacing=-1.0)
    with pytest.raises(RoadmapError, match="lattice_reach"):
        RoadmapParams(safety_distance=0.2, lattice_reach=5)
    p = RoadmapParams(safety_distance=0.2)
    with pytest.raises(RoadmapError, match=r"terminals must have shape \(n, 2\)"):
        build_roadmap(grid, np.zeros((3, 3)), p)
    with pytest.raises(RoadmapError, match=r"terminals\[1\] is not a finite point"):
        build_roadmap(grid, [[0.5, 0.5], [np.nan, 1.0]], p)
    with pytest.raises(RoadmapError, match="terminals is empty"):
        build_roadmap(grid, np.zeros((0, 2)), p)
    with pytest.raises(RoadmapError, match="anchor 4 is not a terminal index"):
        build_roadmap(grid, [[0.5, 0.5]], p, anchors=[4])
    rm = build_roadmap(grid, [[0.5, 0.5], [1.5, 1.5]], p)
    with pytest.raises(RoadmapError, match="edge_weight must have shape"):
        shortest_paths(rm, np.ones(3))
    with pytest.raises(RoadmapError, match="non-negative"):
        shortest_paths(rm, -rm.edge_length)
    with pytest.raises(RoadmapError, match="step must be a positive"):
        sample_edges(rm, 0.0)
    pp = shortest_paths(rm, rm.edge_length)
    with pytest.raises(RoadmapError, match="edge_values must have shape"):
        pp.accumulate(np.ones(2))
    with pytest.raises(RoadmapError, match="j must be a terminal index"):
        pp.polyline(0, 7)


# ----------------------------------------------------------------- queries


def test_polylines_join_the_right_terminals_along_edges_and_match_weights() -> None:
    grid = cluttered()
    s = 0.25
    terms = safe_points(grid, s, 10, seed=5)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=s))
    pp = shortest_paths(rm, rm.edge_length)
    lookup = edge_lookup(rm)
    acc = pp.accumulate(rm.edge_length)
    for i in range(10):
        for j in range(10):
            line = pp.polyline(i, j)
            assert np.array_equal(line[0], terms[i]) and np.array_equal(line[-1], terms[j])
            nodes = pp.node_path(i, j)
            for a, b in itertools.pairwise(nodes):
                assert (min(a, b), max(a, b)) in lookup
            assert pp.weight[i, j] == pytest.approx(polyline_length(line), rel=1e-9, abs=1e-12)
            assert acc[i, j] == pytest.approx(pp.weight[i, j], rel=1e-9, abs=1e-12)
    assert np.allclose(pp.weight, pp.weight.T, rtol=1e-9)
    assert np.all(np.diag(pp.weight) == 0)


def test_accumulate_sums_any_edge_quantity_along_the_chosen_paths() -> None:
    grid = cluttered()
    terms = safe_points(grid, 0.25, 7, seed=2)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.25))
    rng = np.random.default_rng(0)
    weight = rm.edge_length * rng.uniform(1.0, 3.0, len(rm.edges))
    pp = shortest_paths(rm, weight)
    lookup = edge_lookup(rm)
    values = rng.uniform(0.0, 5.0, (len(rm.edges), 2))
    both = pp.accumulate(values)
    one = pp.accumulate(values[:, 1])
    assert both.shape == (7, 7, 2)
    for i in range(7):
        for j in range(7):
            nodes = pp.node_path(i, j)
            ids = [lookup[(min(a, b), max(a, b))] for a, b in itertools.pairwise(nodes)]
            assert both[i, j] == pytest.approx(values[ids].sum(axis=0), rel=1e-9, abs=1e-12)
            assert one[i, j] == pytest.approx(values[ids, 1].sum(), rel=1e-9, abs=1e-12)
            assert pp.weight[i, j] == pytest.approx(weight[ids].sum(), rel=1e-9, abs=1e-12)


def brute_dijkstra(n: int, edges: np.ndarray, w: np.ndarray, src: int) -> np.ndarray:
    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for (a, b), x in zip(edges.tolist(), w.tolist(), strict=True):
        if np.isfinite(x):
            adj[a].append((b, x))
            adj[b].append((a, x))
    dist = [np.inf] * n
    dist[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for v, x in adj[u]:
            if d + x < dist[v]:
                dist[v] = d + x
                heapq.heappush(heap, (d + x, v))
    return np.array(dist)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shortest_paths_equal_brute_force_dijkstra(seed: int) -> None:
    lab = empty(30, 20)
    lab[5:15, 14:16] = OBSTACLE
    grid = grid_of(lab, res=0.2)
    rng = np.random.default_rng(seed)
    terms = safe_points(grid, 0.3, 5, seed=seed)
    rm = build_roadmap(grid, terms, RoadmapParams(safety_distance=0.3, waypoint_spacing=0.8))
    w = rng.uniform(0.0, 2.0, len(rm.edges))
    w[rng.random(len(w)) < 0.1] = np.inf  # impassable edges
    w[rng.random(len(w)) < 0.05] = 0.0
    pp = shortest_paths(rm, w)
    for i in range(5):
        ref = brute_dijkstra(len(rm.nodes), rm.edges, w, i)[:5]
        assert np.allclose(pp.weight[i], ref, rtol=1e-12, atol=1e-12, equal_nan=False)


def test_sample_edges_integrates_along_every_edge() -> None:
    grid = cluttered()
    rm = build_roadmap(grid, safe_points(grid, 0.25, 5), RoadmapParams(safety_distance=0.25))
    pts, edge, ds = sample_edges(rm, 0.07)
    assert pts.shape == (len(edge), 2) and ds.max() <= 0.07 + 1e-12
    assert np.allclose(np.bincount(edge, ds, minlength=len(rm.edges)), rm.edge_length)
    # The integral of x along an edge is its length times the mean x of its ends.
    a, b = rm.nodes[rm.edges[:, 0]], rm.nodes[rm.edges[:, 1]]
    integral = np.bincount(edge, pts[:, 0] * ds, minlength=len(rm.edges))
    assert np.allclose(integral, rm.edge_length * (a[:, 0] + b[:, 0]) / 2)


# ----------------------------------------------------------------- local updates


def open_field() -> tuple[SemanticGrid, np.ndarray, RoadmapParams]:
    lab = empty(100, 60)
    lab[40:50, 70:80] = OBSTACLE
    grid = grid_of(lab, name="field")
    terms = np.array([[1.05, 3.05], [4.05, 3.05], [8.55, 5.55], [9.05, 0.55], [0.55, 0.55]])
    return grid, terms, RoadmapParams(safety_distance=0.2, waypoint_spacing=0.5)


def static_part(rm: Roadmap) -> tuple[np.ndarray, np.ndarray]:
    keep = np.isin(
        rm.candidate_kind, [CANDIDATE_TERMINAL_PAIR, CANDIDATE_TERMINAL_LATTICE, CANDIDATE_LATTICE]
    )
    return rm.candidates[keep], rm.candidate_valid[keep]


def test_update_adding_an_obstacle_removes_the_edges_across_it_only() -> None:
    grid, terms, params = open_field()
    rm = build_roadmap(grid, terms, params)
    lookup = edge_lookup(rm)
    assert (0, 1) in lookup, "terminals 0 and 1 see each other"
    before = shortest_paths(rm, rm.edge_length)
    assert before.weight[0, 1] == pytest.approx(3.0)

    lab = grid.labels.copy()
    lab[22:40, 24:26] = OBSTACLE  # a wall across the segment 0-1 at x = 2.5 m
    changed = np.argwhere(lab != grid.labels)[:, ::-1]
    new_grid = grid.with_labels(lab)
    up = update_roadmap(rm, new_grid, changed)

    assert (0, 1) not in edge_lookup(up)
    assert_edges_safe(up, new_grid, params.safety_distance)
    after = shortest_paths(up, up.edge_length)
    line = after.polyline(0, 1)
    assert after.weight[0, 1] > 3.3 and np.isfinite(after.weight[0, 1])
    assert after.weight[0, 1] == pytest.approx(polyline_length(line))
    # Edges far from the wall are untouched: same candidate, same ends, same length.
    mid = (rm.nodes[rm.edges[:, 0]] + rm.nodes[rm.edges[:, 1]]) / 2
    far = (np.abs(mid[:, 0] - 2.5) > 2.0) & (rm.edge_length < 1.5)
    old = {
        (int(c), int(a), int(b), float(x))
        for c, (a, b), x in zip(rm.edge_candidate[far], rm.edges[far], rm.edge_length[far], strict=True)
    }
    new = {
        (int(c), int(a), int(b), float(x))
        for c, (a, b), x in zip(up.edge_candidate, up.edges, up.edge_length, strict=True)
    }
    assert len(old) > 100 and old <= new
    # Every candidate is as valid as a fresh check on the new map decides...
    cells = up.nodes
    fresh_check = segments_clear(new_grid, cells[up.candidates[:, 0]], cells[up.candidates[:, 1]], 0.2)
    assert np.array_equal(fresh_check, up.candidate_valid)
    # ...and as a fresh build with the same spacing.
    fresh = build_roadmap(new_grid, terms, params)
    c_up, v_up = static_part(up)
    c_fr, v_fr = static_part(fresh)
    assert np.array_equal(c_up, c_fr) and np.array_equal(v_up, v_fr)
    assert up.unconnected == fresh.unconnected == ()


def test_update_removing_an_obstacle_adds_edges() -> None:
    grid, terms, params = open_field()
    lab = grid.labels.copy()
    lab[22:40, 24:26] = OBSTACLE
    walled = grid.with_labels(lab)
    rm = build_roadmap(walled, terms, params)
    assert (0, 1) not in edge_lookup(rm)
    changed = np.argwhere(lab != grid.labels)[:, ::-1]
    up = update_roadmap(rm, grid, changed)
    assert (0, 1) in edge_lookup(up)
    assert len(up.edges) > len(rm.edges)
    assert shortest_paths(up, up.edge_length).weight[0, 1] == pytest.approx(3.0)
    c_up, v_up = static_part(up)
    c_fr, v_fr = static_part(build_roadmap(grid, terms, params))
    assert np.array_equal(c_up, c_fr) and np.array_equal(v_up, v_fr)


def test_update_that_seals_a_terminal_reports_it_and_reopening_rebridges() -> None:
    grid, terms, params = open_field()
    rm = build_roadmap(grid, terms, params)
    lab = grid.labels.copy()
    lab[50:60, 80:95] = OBSTACLE  # box around terminal 2 at (8.55, 5.55), open to the north map edge
    lab[52:60, 82:93] = FREE
    sealed = grid.with_labels(lab)
    up = update_roadmap(rm, sealed, np.argwhere(lab != grid.labels)[:, ::-1])
    assert [u.terminal for u in up.unconnected] == [2]
    # Open a door too narrow for the lattice: the update bridges it.
    lab2 = lab.copy()
    lab2[50:52, 86:89] = FREE  # 0.3 m: one cell keeps 0.2 m
    door = sealed.with_labels(lab2)
    again = update_roadmap(up, door, np.argwhere(lab2 != lab)[:, ::-1])
    assert again.unconnected == ()
    assert_edges_safe(again, door, params.safety_distance)
    assert np.isfinite(shortest_paths(again, again.edge_length).weight[0, 2])


def test_corner_graph_update_rechecks_only_candidates_near_the_change() -> None:
    grid, terms, _ = open_field()
    params = RoadmapParams(safety_distance=0.2)
    rm = build_roadmap(grid, terms, params)
    assert (0, 1) in edge_lookup(rm), "terminals 0 and 1 see each other"
    lab = grid.labels.copy()
    lab[22:40, 24:26] = OBSTACLE  # a wall across the segment 0-1 at x = 2.5 m
    new_grid = grid.with_labels(lab)
    up = update_roadmap(rm, new_grid, np.argwhere(lab != grid.labels)[:, ::-1])
    assert (0, 1) not in edge_lookup(up)
    assert_edges_safe(up, new_grid, params.safety_distance)
    assert np.array_equal(up.candidates, rm.candidates)
    assert np.array_equal(up.nodes[: len(rm.nodes)], rm.nodes)
    # Validity is what a fresh check on the new map decides; far from the wall nothing changed.
    cells = up.nodes
    fresh = segments_clear(new_grid, cells[up.candidates[:, 0]], cells[up.candidates[:, 1]], 0.2)
    assert np.array_equal(fresh, up.candidate_valid[: len(fresh)])
    a, b = rm.nodes[rm.candidates[:, 0]], rm.nodes[rm.candidates[:, 1]]
    far = (np.minimum(a[:, 0], b[:, 0]) > 3.0) | (np.maximum(a[:, 0], b[:, 0]) < 2.0)
    assert far.sum() > 10
    assert np.array_equal(up.candidate_valid[: len(far)][far], rm.candidate_valid[far])
    pp = shortest_paths(up, up.edge_length)
    assert pp.weight[0, 1] > 3.3 and np.isfinite(pp.weight[0, 1])
    assert pp.weight[0, 1] == pytest.approx(polyline_length(pp.polyline(0, 1)))


def test_update_checks_its_input() -> None:
    grid, terms, params = open_field()
    rm = build_roadmap(grid, terms, params)
    lab = grid.labels.copy()
    lab[5, 5] = OBSTACLE
    new = grid.with_labels(lab)
    with pytest.raises(RoadmapError, match=r"cell \[5, 5\] changed between obstacle and free"):
        update_roadmap(rm, new, np.zeros((0, 2), dtype=int))
    with pytest.raises(RoadmapError, match="shape"):
        update_roadmap(rm, new, [1, 2, 3])
    with pytest.raises(RoadmapError, match="outside"):
        update_roadmap(rm, new, [[5, 5], [500, 1]])
    small = grid_of(empty(10, 10))
    with pytest.raises(RoadmapError, match="cells"):
        update_roadmap(rm, small, [[1, 1]])
    same = update_roadmap(rm, new, [[5, 5]])
    assert_edges_safe(same, new, params.safety_distance)


# ----------------------------------------------------------------- paper maps


def paper_case(name: str, res: float, s: float) -> tuple[SemanticGrid, np.ndarray, np.ndarray]:
    path = PAPER / f"{name}.pgm"
    ref = REFERENCE / f"peer_matrices_{name}.npz"
    if not path.exists() or not ref.exists():
        pytest.skip(f"the paper's maps are not here ({path} or {ref} is absent)")
    grid = load_map(path, resolution=res)
    data = np.load(ref)
    return grid, data["tasks_xy"].astype(np.float64), data["distance_m"]


@pytest.mark.paper
@pytest.mark.parametrize(("name", "res", "s"), [("forest", 0.0333, 0.4), ("park", 0.1, 0.4)])
def test_paper_map_paths_are_no_longer_than_the_papers(name: str, res: float, s: float) -> None:
    grid, tasks, ref = paper_case(name, res, s)
    rm = build_roadmap(grid, tasks, RoadmapParams(safety_distance=s))
    reported = {u.terminal for u in rm.unconnected}
    assert reported == {i for i in range(len(tasks)) if rm.terminal_clearance[i] < s}
    pp = shortest_paths(rm, rm.edge_length)
    ok = np.array([i not in reported for i in range(len(tasks))])
    w = pp.weight[np.ix_(ok, ok)]
    assert np.isfinite(w).all(), "every task pixel and the depot are connected"
    off = ~np.eye(ok.sum(), dtype=bool)
    ratio = w[off] / ref[np.ix_(ok, ok)][off]
    assert np.median(ratio) <= 1.0
    assert np.percentile(ratio, 95) <= 1.05
    assert_edges_safe(rm, grid, s)
