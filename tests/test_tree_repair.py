"""Best-path trees grown and repaired: costs equal a fresh search's, and every tree is a real
path of the graph whose lengths add up."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

import planners.compiled_paths as cp
import planners.tree_repair as tr
from planners.jit import COMPILED
from planners.tree_repair import Trees, grow, repair


@pytest.fixture(params=["compiled", "numpy"])
def kernels(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test on the compiled kernels and on what stands in for them without numba."""
    if request.param == "compiled" and not COMPILED:
        pytest.skip("numba cannot run here")
    if request.param == "numpy":
        monkeypatch.setattr(tr, "COMPILED", False)
        monkeypatch.setattr(cp, "COMPILED", False)
    return str(request.param)


def _graph(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = rng.integers(0, n, size=m)
    b = rng.integers(0, n, size=m)
    keep = a != b
    edges = np.stack([a[keep], b[keep]], axis=1)
    length = rng.uniform(0.0, 5.0, size=len(edges))
    length[rng.random(len(edges)) < 0.05] = 0.0  # some zero-length edges
    weight = length * rng.uniform(1.0, 3.0, size=len(edges))
    return edges, weight, length


def _reference(n: int, edges: np.ndarray, weight: np.ndarray, sources: np.ndarray) -> np.ndarray:
    ok = np.isfinite(weight)
    e, w = edges[ok], weight[ok]
    # Parallel edges: a sparse matrix would add them up; keep the lightest of each pair.
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    order = np.lexsort((w, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    e, w = e[order][first], w[order][first]
    # Zero weights are explicit entries that scipy would drop: nudge them.
    w = np.maximum(w, 1e-300)
    g = sparse.csr_array((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return np.asarray(csgraph.dijkstra(g, directed=True, indices=sources))


def _check_trees(t: Trees, edges: np.ndarray, weight: np.ndarray, length: np.ndarray) -> None:
    """Each reached node is joined to its parent by an edge whose weight and length are the
    node's cost and length less the parent's; a source's length is 0, an unreached node's
    infinite."""
    joins: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for (a, b), w, d in zip(edges.tolist(), weight.tolist(), length.tolist(), strict=True):
        if np.isfinite(w):
            joins.setdefault((min(a, b), max(a, b)), []).append((w, d))
    for r, s in enumerate(t.sources):
        reached = np.isfinite(t.cost[r])
        assert t.cost[r, s] == 0.0 and t.parent[r, s] == -1 and t.length[r, s] == 0.0
        assert np.isinf(t.length[r, ~reached]).all()
        assert (t.parent[r, ~reached] == -1).all()
        for v in np.nonzero(reached & (np.arange(t.cost.shape[1]) != s))[0].tolist():
            p = int(t.parent[r, v])
            assert p >= 0
            dw, dd = t.cost[r, v] - t.cost[r, p], t.length[r, v] - t.length[r, p]
            assert any(
                np.isclose(dw, w, rtol=1e-9, atol=1e-9) and np.isclose(dd, d, rtol=1e-9, atol=1e-9)
                for w, d in joins.get((min(p, v), max(p, v)), [])
            ), f"row {r}: no edge {p}-{v} of weight {dw} and length {dd}"


def _check_searched(old: Trees, new: Trees, searched: np.ndarray, watch: np.ndarray, kernels: str) -> None:
    """A watched node a row did not search again has its old cost, parent and length there;
    new nodes were all searched (and, without the compiled repair, every node)."""
    n_old = old.cost.shape[1]
    assert searched.shape == (len(old.sources), len(watch))
    assert searched[:, watch >= n_old].all()
    if kernels == "numpy":
        assert searched.all()
    r, j = np.nonzero(~searched)
    v = watch[j]
    for a, b in ((old.cost, new.cost), (old.parent, new.parent), (old.length, new.length)):
        assert np.array_equal(a[r, v], b[r, v])
    if kernels == "compiled":
        assert searched.any() and not searched.all(), "a repair searches part of the rows again"


@pytest.mark.parametrize("seed", range(8))
def test_grown_trees_cost_what_dijkstra_finds(seed: int, kernels: str) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    edges, weight, length = _graph(rng, n, 150)  # sparse enough to leave some nodes unreached
    weight[rng.random(len(weight)) < 0.1] = np.inf
    sources = rng.choice(n, size=12, replace=False)
    t = grow(n, edges, weight, length, sources)
    assert np.allclose(t.cost, _reference(n, edges, weight, sources), rtol=1e-12, atol=1e-9)
    _check_trees(t, edges, weight, length)


@pytest.mark.parametrize("seed", range(12))
def test_repaired_trees_cost_what_a_fresh_search_finds(seed: int, kernels: str) -> None:
    rng = np.random.default_rng(100 + seed)
    n_old, n_new = 70, 76
    edges, weight, length = _graph(rng, n_old, 260)
    sources = rng.choice(n_old, size=15, replace=False)
    t = grow(n_old, edges, weight, length, sources)
    # Remove some edges, re-weigh others up and down, add new nodes and edges.
    kept = np.nonzero(rng.random(len(edges)) > 0.15)[0]
    extra, extra_w, extra_len = _graph(rng, n_new, 40)
    touches_new = (extra >= n_old).any(axis=1) | (rng.random(len(extra)) < 0.5)
    extra, extra_w, extra_len = extra[touches_new], extra_w[touches_new], extra_len[touches_new]
    edges2 = np.concatenate([edges[kept], extra])
    length2 = np.concatenate([length[kept], extra_len])
    weight2 = np.concatenate([weight[kept], extra_w])
    redo = rng.random(len(kept)) < 0.2
    weight2[: len(kept)][redo] *= rng.uniform(0.3, 3.0, size=int(redo.sum()))
    weight2[: len(kept)][rng.random(len(kept)) < 0.03] = np.inf
    new_index = np.full(len(edges), -1, dtype=np.intp)
    new_index[kept] = np.arange(len(kept))
    changed = np.ones(len(edges2), dtype=bool)
    changed[: len(kept)] = weight2[: len(kept)] != weight[kept]
    before = t.cost.copy()
    watch = rng.choice(n_new, size=30, replace=False)
    fixed, searched = repair(t, n_new, edges2, weight2, length2, edges, new_index, changed, watch=watch)
    assert np.array_equal(t.cost, before), "the old trees are left as they were"
    _check_searched(t, fixed, searched, watch, kernels)
    ref = _reference(n_new, edges2, weight2, sources)
    assert np.allclose(fixed.cost, ref, rtol=1e-12, atol=1e-9)
    _check_trees(fixed, edges2, weight2, length2)


@pytest.mark.parametrize("seed", range(10))
def test_repairs_after_repairs_that_add_nodes_stay_the_best(seed: int, kernels: str) -> None:
    """As a planning session repairs its trees block after block: edges removed or made dearer,
    new nodes joined by new edges, each repair made on what the last one left; every node's
    cost is a fresh search's after every repair."""
    rng = np.random.default_rng(700 + seed)
    n = 80
    edges, weight, length = _graph(rng, n, 300)
    sources = rng.choice(n, size=12, replace=False)
    t = grow(n, edges, weight, length, sources)
    for _ in range(5):
        ref = _reference(n, edges, weight, sources)
        assert np.array_equal(np.isfinite(t.cost), np.isfinite(ref))
        assert np.allclose(t.cost, ref, rtol=1e-12, atol=1e-9)
        _check_trees(t, edges, weight, length)
        w2 = weight.copy()
        up = rng.random(len(edges)) < 0.1
        w2[up] *= rng.uniform(1.0, 4.0, size=int(up.sum()))
        w2[rng.random(len(edges)) < 0.03] = np.inf
        grown = n + 3  # three new nodes, each joined to a few old ones
        extra = np.stack([rng.integers(0, n, size=12), np.repeat(np.arange(n, grown), 4)], axis=1)
        extra_len = rng.uniform(0.5, 5.0, size=len(extra))
        old_edges, edges = edges, np.concatenate([edges, extra])
        length = np.concatenate([length, extra_len])
        weight2 = np.concatenate([w2, extra_len * rng.uniform(1.0, 3.0, size=len(extra))])
        changed = np.r_[w2 != weight, np.ones(len(extra), dtype=bool)]
        same = np.arange(len(w2))
        watch = np.arange(grown)
        fixed, searched = repair(t, grown, edges, weight2, length, old_edges, same, changed, watch=watch)
        _check_searched(t, fixed, searched, watch, kernels)
        t = fixed
        weight, n = weight2, grown


@pytest.mark.parametrize("seed", range(8))
def test_cut_paths_are_found_again_and_new_edges_taken(seed: int, kernels: str) -> None:
    """After edges are removed or made dearer, the trees are the best ones; with new edges as
    well (shortcuts for paths no change cut), they still are."""
    rng = np.random.default_rng(500 + seed)
    n = 70
    edges, weight, length = _graph(rng, n, 260)
    sources = rng.choice(n, size=10, replace=False)
    t = grow(n, edges, weight, length, sources)
    dearer = weight.copy()
    hit = rng.random(len(edges)) < 0.15
    dearer[hit] *= rng.uniform(1.0, 3.0, size=int(hit.sum()))
    dearer[rng.random(len(edges)) < 0.05] = np.inf
    same = np.arange(len(edges))
    fixed, _ = repair(t, n, edges, dearer, length, edges, same, dearer != weight)
    assert np.allclose(fixed.cost, _reference(n, edges, dearer, sources), rtol=1e-12, atol=1e-9)
    _check_trees(fixed, edges, dearer, length)
    extra, extra_w, extra_len = _graph(rng, n, 20)
    edges2 = np.concatenate([edges, extra])
    weight2, length2 = np.concatenate([dearer, extra_w]), np.concatenate([length, extra_len])
    changed = np.r_[dearer != weight, np.ones(len(extra), dtype=bool)]
    fixed, _ = repair(t, n, edges2, weight2, length2, edges, same, changed)
    _check_trees(fixed, edges2, weight2, length2)
    assert np.allclose(fixed.cost, _reference(n, edges2, weight2, sources), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_arcs_are_the_numpy_arcs(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Both directions of each edge by tail then head, the lightest (first listed among
    equals) of parallel edges, left-out edges gone: the compiled pass gives numpy's arrays."""
    if not COMPILED:
        pytest.skip("numba cannot run here")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    edges = rng.integers(0, n, size=(int(rng.integers(1, 400)), 2))  # self-loops, parallel edges
    weight = rng.choice([0.0, 0.5, 1.0, 2.0, np.inf], size=len(edges))  # many equal weights
    compiled = tr._csr(n, edges, weight)
    monkeypatch.setattr(tr, "COMPILED", False)
    expected = tr._csr(n, edges, weight)
    for got, want in zip(compiled, expected, strict=True):
        assert got.dtype == want.dtype and np.array_equal(got, want)
    indptr, head, arc_w, arc_e = compiled
    assert np.isfinite(arc_w).all() and np.array_equal(arc_w, weight[arc_e])
    tails = np.repeat(np.arange(n), np.diff(indptr))
    pairs = tails * n + head
    assert (np.diff(pairs) > 0).all()  # sorted, one arc per (tail, head)


def test_bad_graphs_are_named() -> None:
    edges = np.array([[0, 1], [1, 5]])
    with pytest.raises(ValueError, match=r"node indices in 0\.\.2"):
        grow(3, edges, np.ones(2), np.ones(2), np.array([0]))
    with pytest.raises(ValueError, match="non-negative"):
        grow(6, edges, np.array([1.0, -1.0]), np.ones(2), np.array([0]))
    t = grow(6, edges, np.ones(2), np.ones(2), np.array([0]))
    with pytest.raises(ValueError, match="a new index for each of the 2 old edges"):
        repair(t, 6, edges, np.ones(2), np.ones(2), edges, np.arange(3), np.zeros(2, dtype=bool))


def test_a_new_edge_reaches_a_node_no_path_reached(kernels: str) -> None:
    """Node 3 was cut off; an edge to it from a node whose path stands reaches it, and the
    node beyond it."""
    edges = np.array([[0, 1], [1, 2], [3, 4]])
    t = grow(5, edges, np.ones(3), np.ones(3), np.array([0]))
    assert np.isinf(t.cost[0, 3:]).all()
    joined = np.array([[0, 1], [1, 2], [3, 4], [2, 3]])
    fixed, searched = repair(
        t, 5, joined, np.ones(4), np.ones(4), edges, np.arange(3), np.array([False, False, False, True]),
        watch=np.arange(5),
    )  # fmt: skip
    assert fixed.cost[0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0] and fixed.parent[0, 4] == 3
    assert searched[0, 3:].all()
    _check_trees(fixed, joined, np.ones(4), np.ones(4))
