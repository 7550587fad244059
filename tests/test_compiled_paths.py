"""The compiled kernels of the cost model against the numpy and scipy computations they replace."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
import pytest
from scipy import sparse
from scipy.sparse import csgraph
from scipy.special import expit

import planners.compiled_paths as cp
from planners.costs import segment_risk_integrals
from planners.grid import make_grid
from planners.roadmap import PairPaths, Roadmap, RoadmapParams, build_roadmap, shortest_paths
from planners.team import CollisionModel, Platform, RobotSpec

from .conftest import CLASSES, OBSTACLE, ROUGH

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

GROUND = RobotSpec("ugv", Platform.GROUND, 0.5, terrain_rates={"default": 1e-5, "rough": 0.05})
DRONE = RobotSpec("uav", Platform.AERIAL, 1.0, collision=CollisionModel(beta=10.0, d_half=0.25))
CAUTIOUS = RobotSpec(
    "ugv2", Platform.GROUND, 0.4, terrain_rates={"default": 1e-4}, collision=CollisionModel(4.0, 0.6)
)


@pytest.fixture(params=["serial", "parallel", "numpy"])
def parallel(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """Runs a test with the kernels on this thread alone, split over the cores, and with the
    numpy and scipy computations that stand in for them where numba cannot run."""
    monkeypatch.setattr(cp, "_PARALLEL_WORK", 10**18 if request.param == "serial" else 0)
    if request.param == "numpy":
        monkeypatch.setattr(cp, "COMPILED", False)
    yield str(request.param)


def random_graph(rng: np.random.Generator, n: int, weights: str) -> tuple[IntArray, IntArray, FloatArray]:
    """Edges ``a[k] - b[k]`` without loops or parallels; ``weights``: ``"real"``, ``"ties"``
    (small integers, zeros included) or ``"tenths"`` (multiples of 0.1, no zeros)."""
    e = int(rng.integers(0, 3 * n + 1))
    a, b = rng.integers(0, n, e), rng.integers(0, n, e)
    keep = a != b
    key = np.unique(np.minimum(a[keep], b[keep]) * n + np.maximum(a[keep], b[keep]))
    a, b = key // n, key % n
    if weights == "real":
        w = rng.random(a.size)
    elif weights == "ties":
        w = rng.integers(0, 4, a.size).astype(np.float64)
    else:
        w = rng.integers(1, 5, a.size) * 0.1
    return a.astype(np.int64), b.astype(np.int64), w


def csr(n: int, a: IntArray, b: IntArray, w: FloatArray) -> sparse.csr_array:
    rows, cols = np.concatenate([a, b]), np.concatenate([b, a])
    return sparse.csr_array((np.concatenate([w, w]), (rows, cols)), shape=(n, n))


@pytest.mark.parametrize("weights", ["real", "ties", "tenths"])
def test_dijkstra_trees_are_scipys(weights: str, parallel: str) -> None:
    rng = np.random.default_rng(11)
    for _ in range(150):
        n = int(rng.integers(1, 50))
        a, b, w = random_graph(rng, n, weights)  # often disconnected
        g = csr(n, a, b, w)
        sources = rng.choice(n, size=min(n, 6), replace=False).astype(np.int64)
        # Each entry labelled by its edge (both directions alike), times 7.
        rows = np.repeat(np.arange(n), np.diff(g.indptr))
        key = np.minimum(rows, g.indices) * n + np.maximum(rows, g.indices)
        labels = np.searchsorted(a * n + b, key).astype(np.int64) * 7
        dist, pred, into = cp.dijkstra_trees(
            g.indptr.astype(np.int64), g.indices.astype(np.int64), g.data.astype(np.float64), labels, sources
        )
        want_d, want_p = csgraph.dijkstra(g, directed=True, indices=sources, return_predecessors=True)
        assert np.array_equal(dist, want_d)
        assert np.array_equal(pred, want_p)
        # The edge from each node's predecessor to it.
        tree, k = np.nonzero(pred >= 0)
        edge = into[tree, k] // 7
        ends = np.sort(np.stack([pred[tree, k], k], axis=1), axis=1)
        assert np.array_equal(a[edge], ends[:, 0]) and np.array_equal(b[edge], ends[:, 1])
        assert (into[pred < 0] == -1).all()


def test_dijkstra_trees_without_nodes_or_sources() -> None:
    empty = np.zeros(1, dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    d, p, i = cp.dijkstra_trees(empty, none, np.zeros(0), none, none)
    assert d.shape == p.shape == i.shape == (0, 0)
    one = np.zeros(2, dtype=np.int64)
    d, p, i = cp.dijkstra_trees(one, none, np.zeros(0), none, np.zeros(1, dtype=np.int64))
    assert d.tolist() == [[0.0]] and p.tolist() == [[cp.NO_PREDECESSOR]] and i.tolist() == [[-1]]


def pointer_jumping(pp: PairPaths, values: FloatArray) -> FloatArray:
    """What ``PairPaths.accumulate`` computed before it was compiled: the edge into each
    (tree, node) summed with its ancestors' by pointer jumping, 2^k levels at a time."""
    pred = pp.predecessors
    t, m = pred.shape
    e = pp.roadmap.edges.shape[0]
    has = pred >= 0
    flat = np.arange(t * m).reshape(t, m)
    jump = np.where(has, pred + flat[:, :1], flat).ravel()
    table = np.zeros((e + 1, values.shape[1]))
    table[:e] = values
    acc = table[pp._edges()]
    while True:
        acc = acc + acc[jump]
        nxt = jump[jump]
        if np.array_equal(nxt, jump):
            break
        jump = nxt
    out = acc[(pp.source[None, :] + (np.arange(t) * m)[:, None]).ravel()].reshape(t, t, -1)
    out[~np.isfinite(pp.weight)] = np.inf
    out[np.arange(t), np.arange(t)] = 0.0
    return out


def small_roadmap(seed: int) -> Roadmap:
    labels = np.zeros((40, 60), dtype=np.uint8)
    labels[10:30, 20:24] = OBSTACLE
    labels[5:12, 40:50] = OBSTACLE
    labels[25:35, 35:38] = ROUGH
    grid = make_grid(labels, CLASSES, resolution=0.1)
    rng = np.random.default_rng(seed)
    free = np.argwhere(grid.distance >= 0.4)
    cells = free[rng.choice(len(free), 12, replace=False)]
    points = (cells[:, ::-1] + 0.5) * 0.1
    return build_roadmap(grid, points, RoadmapParams(safety_distance=0.3, waypoint_spacing=0.5))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_accumulate_sums_along_each_path_as_pointer_jumping_did(seed: int, parallel: str) -> None:
    rm = small_roadmap(seed)
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.0, 2.0, len(rm.edges))
    w[rng.random(len(w)) < 0.15] = np.inf  # some terminals cut off
    w[rng.random(len(w)) < 0.05] = 0.0
    pp = shortest_paths(rm, w)
    values = np.stack([rm.edge_length, rng.random(len(w)), rng.integers(0, 3, len(w)) * 0.1], axis=1)
    got = pp.accumulate(values)
    assert np.array_equal(got, pointer_jumping(pp, values))
    assert np.array_equal(pp.accumulate(values[:, 1]), got[..., 1])
    # The same numbers as the sums along each path, to rounding.
    t = pp.weight.shape[0]
    edge_of = {(int(min(x, y)), int(max(x, y))): k for k, (x, y) in enumerate(rm.edges)}
    for i in range(t):
        for j in range(t):
            if i == j or not np.isfinite(pp.weight[i, j]):
                assert got[i, j, 0] == (0.0 if i == j else np.inf)
                continue
            path = pp.node_path(i, j)
            ks = [edge_of[(int(min(x, y)), int(max(x, y)))] for x, y in itertools.pairwise(path)]
            assert got[i, j] == pytest.approx(values[ks].sum(axis=0), rel=1e-12, abs=1e-12)


def test_accumulate_finds_the_tree_edges_of_paths_made_elsewhere() -> None:
    """A ``PairPaths`` built from its fields (as a planning session does) looks its edges up."""
    rm = small_roadmap(3)
    pp = shortest_paths(rm, rm.edge_length)
    bare = PairPaths(
        weight=pp.weight,
        roadmap=rm,
        edge_weight=pp.edge_weight,
        active=pp.active,
        source=pp.source,
        predecessors=pp.predecessors,
    )
    assert np.array_equal(bare._edges(), pp._edges())
    assert np.array_equal(bare.accumulate(rm.edge_length), pp.accumulate(rm.edge_length))


def test_pairwise_sum_is_numpys() -> None:
    rng = np.random.default_rng(5)
    for n in [*range(0, 300), 511, 1024, 1031, 5000, 100_003]:
        a = rng.random(n) * 10.0 ** rng.uniform(-4, 4, n)
        assert cp.pairwise_sum(a) == np.add.reduce(a)


@pytest.mark.parametrize("split", ["serial", "parallel"])
def test_risk_integrals_are_the_rate_maps_on_and_off_the_map(
    split: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The kernel against the whole-grid rate maps that stand in for it without numba."""
    labels = np.zeros((30, 100), dtype=np.uint8)
    labels[0, :] = labels[-1, :] = OBSTACLE
    labels[12:18, 30:35] = OBSTACLE
    labels[1:-1, 40:60] = ROUGH
    grid = make_grid(labels, CLASSES, resolution=0.1, origin=(-0.35, 0.2))
    rng = np.random.default_rng(8)
    a = rng.uniform([-2.0, -1.0], [11.0, 4.5], (300, 2))
    b = rng.uniform([-2.0, -1.0], [11.0, 4.5], (300, 2))
    a[5] = b[5]  # a zero-length segment
    a[6], b[6] = [0.05, 1.0], [3.05, 1.0]  # midpoints on cell sides
    a[7], b[7] = [-0.35, 0.2], [9.65, 3.2]  # corner to corner
    a[8], b[8] = [-5.0, -5.0], [-4.0, -6.0]  # wholly off the map
    robots = [GROUND, DRONE, CAUTIOUS]
    monkeypatch.setattr(cp, "_PARALLEL_WORK", 10**18 if split == "serial" else 0)
    for step in (grid.resolution, 0.037, 0.5):
        got = segment_risk_integrals(grid, robots, a, b, step)
        monkeypatch.setattr(cp, "COMPILED", False)
        want = segment_risk_integrals(grid, robots, a, b, step)
        monkeypatch.setattr(cp, "COMPILED", True)
        assert np.array_equal(got, want)
    assert segment_risk_integrals(grid, robots, a[:0], b[:0], 0.1).shape == (0, 3)


def test_risk_integrals_past_the_clearance_table() -> None:
    """More distinct clearances than the table keeps: the rest are computed where met."""
    rng = np.random.default_rng(2)
    h, w = 200, 300
    distance = rng.uniform(0.0, 2.0, (h, w))
    labels = rng.integers(0, 3, (h, w)).astype(np.uint8)
    a = rng.uniform([0.0, 0.0], [w, h], (400, 2))
    b = rng.uniform([0.0, 0.0], [w, h], (400, 2))
    class_rate = np.zeros((1, 256))
    class_rate[0, :3] = [0.0, 0.5, 0.25]
    beta, d_half = np.array([3.0]), np.array([0.5])
    got = cp.risk_integrals(
        a, b, 1.0, origin=(0.0, 0.0), resolution=1.0, labels=labels, distance=distance,
        class_rate=class_rate, off_rate=np.array([9.0]), beta=beta, d_half=d_half,
    )  # fmt: skip
    # The reference: every piece's rate from the whole grid's, summed as reduceat sums.
    rate = np.append((class_rate[0, labels] + expit(-beta[0] * (distance - d_half[0]))).ravel(), 9.0)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    cnt = np.ceil(length).astype(np.intp)
    for e in range(len(a)):
        frac = (np.arange(cnt[e], dtype=np.float64) + 0.5) / cnt[e]
        ix = np.floor(a[e, 0] + frac * d[e, 0]).astype(np.intp)
        iy = np.floor(a[e, 1] + frac * d[e, 1]).astype(np.intp)
        ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        lam = rate[np.where(ok, iy * w + ix, h * w)]
        assert got[e, 0] == np.add.reduceat(lam, [0])[0] * (length[e] / cnt[e])


def test_the_cost_model_without_kernels_is_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    from planners.planning import Method, build_cost_model
    from planners.scenarios import scenario
    from planners.targets import TargetParams, find_targets

    sc = scenario("orchard")
    targets = find_targets(sc.grid, TargetParams(safety_distance=0.4))
    compiled = build_cost_model(sc.grid, sc.team, targets, method=Method.HETEROGENEOUS, safety_distance=0.4)
    monkeypatch.setattr(cp, "COMPILED", False)
    plain = build_cost_model(sc.grid, sc.team, targets, method=Method.HETEROGENEOUS, safety_distance=0.4)
    assert np.array_equal(compiled.distance, plain.distance)
    assert np.array_equal(compiled.cost, plain.cost)
    for a, b in zip(compiled.paths, plain.paths, strict=True):
        assert np.array_equal(a.predecessors, b.predecessors)
