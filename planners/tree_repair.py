"""Best-path trees from many sources over an undirected graph, grown once and repaired after
edges change.

A :class:`Trees` holds, for every source, each node's cost, its parent and the summed edge
length along the way. :func:`grow` searches from scratch (the bucket queue of
:func:`planners.compiled_paths.dijkstra_trees`); :func:`repair` takes the trees of a graph
whose edges were removed, re-weighed or added and searches again only below what changed: the
nodes whose tree path used a removed or re-weighed edge (found from that edge's ends, walking
down the tree: no pass over the whole row) lose their costs, are offered again by their
unchanged neighbours and by the changed edges, and a Dijkstra (a binary heap) from those offers
settles them and anything that got cheaper. The result is a best-path tree of the new graph,
as :func:`grow` would find it up to ties between paths of equal cost.

Where the kernels cannot be compiled (:data:`planners.jit.COMPILED`), a repair grows the trees
afresh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .compiled_paths import dijkstra_trees, in_parallel
from .grid import FloatArray, IntArray
from .jit import COMPILED, jit

Int32Array = npt.NDArray[np.int32]
#: A tree's arrays, as the kernels take them: cost, parent, length.
Trees3 = tuple[FloatArray, Int32Array, FloatArray]

__all__ = ["Trees", "grow", "repair"]


@dataclass(frozen=True, slots=True, eq=False)
class Trees:
    """Best-path trees, one row per source: ``cost[r, v]`` (``inf``: unreached), ``parent[r, v]``
    (``-1`` at the source and unreached nodes), and ``length[r, v]``, the sum of the edges'
    lengths along the tree path."""

    sources: IntArray
    cost: FloatArray
    parent: Int32Array
    length: FloatArray


def _csr(
    n_nodes: int, edges: IntArray, weight: FloatArray
) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
    """Both directions of every edge of finite weight, ordered by tail, then head (the order
    :func:`planners.compiled_paths.dijkstra_trees` looks entries up in without numba); of
    parallel edges only the lightest (the first listed among equals)."""
    ends = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
    w = np.ascontiguousarray(weight, dtype=np.float64)
    if COMPILED:
        return _csr_kernel(n_nodes, ends, w)
    ok = np.nonzero(np.isfinite(w))[0]
    tail = np.concatenate([ends[ok, 0], ends[ok, 1]])
    head = np.concatenate([ends[ok, 1], ends[ok, 0]])
    eid = np.concatenate([ok, ok]).astype(np.int64)
    order = np.lexsort((w[eid], head, tail))
    first = np.ones(order.size, dtype=bool)
    first[1:] = (tail[order][1:] != tail[order][:-1]) | (head[order][1:] != head[order][:-1])
    order = order[first]
    indptr = np.zeros(n_nodes + 1, dtype=np.int64)
    np.cumsum(np.bincount(tail[order], minlength=n_nodes), out=indptr[1:])
    return indptr, np.ascontiguousarray(head[order]), np.ascontiguousarray(w[eid[order]]), eid[order]


@jit()
def _csr_kernel(
    n_nodes: int, ends: IntArray, w: FloatArray
) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
    """:func:`_csr` in three passes: arcs bucketed by tail in the order listed (every edge's
    forward arc, then every backward arc), each bucket sorted by (head, weight) keeping that
    order among equals, parallel arcs dropped."""
    count = np.zeros(n_nodes + 1, dtype=np.int64)
    for e in range(ends.shape[0]):
        if np.isfinite(w[e]):
            count[ends[e, 0] + 1] += 1
            count[ends[e, 1] + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    total = start[-1]
    head = np.empty(total, dtype=np.int64)
    eid = np.empty(total, dtype=np.int64)
    for side in range(2):
        for e in range(ends.shape[0]):
            if np.isfinite(w[e]):
                t = ends[e, side]
                head[fill[t]] = ends[e, 1 - side]
                eid[fill[t]] = e
                fill[t] += 1
    indptr = np.zeros(n_nodes + 1, dtype=np.int64)
    out = 0
    for v in range(n_nodes):
        lo, hi = start[v], start[v + 1]
        for i in range(lo + 1, hi):  # insertion sort: stable, and buckets are short
            h, e = head[i], eid[i]
            j = i - 1
            while j >= lo and (head[j] > h or (head[j] == h and w[eid[j]] > w[e])):
                head[j + 1] = head[j]
                eid[j + 1] = eid[j]
                j -= 1
            head[j + 1] = h
            eid[j + 1] = e
        for i in range(lo, hi):
            if i > lo and head[i] == head[i - 1]:
                continue  # a heavier (or later) parallel arc
            head[out] = head[i]
            eid[out] = eid[i]
            out += 1
        indptr[v + 1] = out
    arc_w = np.empty(out, dtype=np.float64)
    for i in range(out):
        arc_w[i] = w[eid[i]]
    return indptr, head[:out].copy(), arc_w, eid[:out].copy()


@jit()
def _push(keys: FloatArray, vals: IntArray, size: int, key: float, val: int) -> int:
    i = size
    keys[i] = key
    vals[i] = val
    while i > 0:
        up = (i - 1) >> 1
        if keys[up] <= key:
            break
        keys[i] = keys[up]
        vals[i] = vals[up]
        i = up
    keys[i] = key
    vals[i] = val
    return size + 1


@jit()
def _pop(keys: FloatArray, vals: IntArray, size: int) -> int:
    """Removes the smallest entry (moved to index ``size - 1``); returns the new size."""
    size -= 1
    k, v = keys[size], vals[size]
    top_k, top_v = keys[0], vals[0]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and keys[c + 1] < keys[c]:
            c += 1
        if keys[c] >= k:
            break
        keys[i] = keys[c]
        vals[i] = vals[c]
        i = c
    if size > 0:
        keys[i] = k
        vals[i] = v
    keys[size] = top_k
    vals[size] = top_v
    return size


@jit()
def _search_row(
    r: int,
    indptr: IntArray,
    head: IntArray,
    arc_w: FloatArray,
    arc_e: IntArray,
    edge_len: FloatArray,
    ends: IntArray,
    new_w: FloatArray,
    cut_pairs: IntArray,
    offered: IntArray,
    s: int,
    old: Trees3,
    cost: FloatArray,
    parent: Int32Array,
    length: FloatArray,
    state: npt.NDArray[np.int8],
    cut: IntArray,
    keys: FloatArray,
    vals: IntArray,
    watch_of: IntArray,
    searched: npt.NDArray[np.bool_],
) -> None:
    n = indptr.size - 1
    # The row as it was, then the new nodes unreached (and to search).
    old_cost, old_parent, old_length = old
    n_old = old_cost.shape[1]
    for v in range(n_old):
        cost[r, v] = old_cost[r, v]
        parent[r, v] = old_parent[r, v]
        length[r, v] = old_length[r, v]
    state[:] = 0  # 0 kept (or unreached), 1 to search again
    n_cut = 0
    for v in range(n_old, n):
        cost[r, v] = np.inf
        parent[r, v] = -1
        length[r, v] = np.inf
        state[v] = 1
        cut[n_cut] = v
        n_cut += 1
    # The nodes whose tree path uses a changed edge: below each changed edge the tree uses,
    # found by walking down from it (a child through another changed edge is found as well).
    top = n_cut
    for k in range(cut_pairs.shape[0]):
        a_, b_ = cut_pairs[k, 0], cut_pairs[k, 1]
        for side in range(2):
            u, v = (a_, b_) if side == 0 else (b_, a_)
            if parent[r, v] == u and state[v] == 0:
                state[v] = 1
                cut[top] = v
                top += 1
    while n_cut < top:
        u = cut[n_cut]
        n_cut += 1
        if u >= n_old:
            continue
        for a in range(indptr[u], indptr[u + 1]):
            w = head[a]
            if state[w] == 0 and parent[r, w] == u:
                state[w] = 1
                cut[top] = w
                top += 1
    for i in range(n_cut):
        v = cut[i]
        cost[r, v] = np.inf
        parent[r, v] = -1
        length[r, v] = np.inf
        if watch_of[v] >= 0:
            searched[r, watch_of[v]] = True
    size = 0  # (the source is never cut: it has no parent)
    # A changed edge between two kept nodes offers the farther one a cheaper path (then the
    # search goes on through kept nodes).
    for k in range(offered.size):
        e = offered[k]
        w = new_w[e]
        for side in range(2):
            a_, b_ = ends[e, side], ends[e, 1 - side]
            if state[a_] == 0 and state[b_] == 0 and cost[r, a_] + w < cost[r, b_]:
                if cost[r, b_] == np.inf:
                    state[b_] = 1
                cost[r, b_] = cost[r, a_] + w
                parent[r, b_] = a_
                length[r, b_] = length[r, a_] + edge_len[e]
                if watch_of[b_] >= 0:
                    searched[r, watch_of[b_]] = True
                size = _push(keys, vals, size, cost[r, b_], b_)
    for i in range(n_cut):
        v = cut[i]
        best = np.inf
        bp = -1
        be = -1
        for a in range(indptr[v], indptr[v + 1]):
            u = head[a]
            if state[u] == 0:
                c = cost[r, u] + arc_w[a]
                if c < best:
                    best, bp, be = c, u, arc_e[a]
        if bp >= 0:
            cost[r, v] = best
            parent[r, v] = bp
            length[r, v] = length[r, bp] + edge_len[be]
            size = _push(keys, vals, size, best, v)
    while size > 0:
        size = _pop(keys, vals, size)
        c = keys[size]
        v = vals[size]
        if c > cost[r, v]:
            continue
        for a in range(indptr[v], indptr[v + 1]):
            u = head[a]
            nc = c + arc_w[a]
            if nc < cost[r, u]:
                if state[u] == 0 and cost[r, u] == np.inf:
                    state[u] = 1  # unreached before: searched like a cut node
                cost[r, u] = nc
                parent[r, u] = v
                length[r, u] = length[r, v] + edge_len[arc_e[a]]
                if watch_of[u] >= 0:
                    searched[r, watch_of[u]] = True
                size = _push(keys, vals, size, nc, u)


@jit()
def _search(
    indptr: IntArray,
    head: IntArray,
    arc_w: FloatArray,
    arc_e: IntArray,
    edge_len: FloatArray,
    ends: IntArray,
    new_w: FloatArray,
    cut_pairs: IntArray,
    offered: IntArray,
    sources: IntArray,
    old: Trees3,
    cost: FloatArray,
    parent: Int32Array,
    length: FloatArray,
    watch_of: IntArray,
    searched: npt.NDArray[np.bool_],
) -> None:
    n = indptr.size - 1
    state = np.zeros(n, dtype=np.int8)
    cut = np.empty(n, dtype=np.int64)
    cap = head.size + n + 2 * offered.size + 1
    keys = np.empty(cap, dtype=np.float64)
    vals = np.empty(cap, dtype=np.int64)
    for r in range(sources.size):
        _search_row(
            r, indptr, head, arc_w, arc_e, edge_len, ends, new_w, cut_pairs, offered, sources[r],
            old, cost, parent, length, state, cut, keys, vals, watch_of, searched,
        )  # fmt: skip


def _run(
    n_nodes: int,
    edges: IntArray,
    weight: FloatArray,
    edge_len: FloatArray,
    sources: IntArray,
    old: Trees3,
    cut_pairs: IntArray,
    offered: IntArray,
    watch: IntArray,
) -> tuple[Trees, npt.NDArray[np.bool_]]:
    """Searches from ``sources``, each row starting from its ``old`` row (costs, parents,
    lengths; narrower than ``n_nodes`` where nodes were added) and searching again below the
    ``cut_pairs`` (the node pairs of the edges removed or re-weighed); and which of the
    ``watch`` nodes each row searched again."""
    indptr, head, arc_w, arc_e = _csr(n_nodes, edges, weight)
    rows_n = sources.size
    ends = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
    lens = np.ascontiguousarray(edge_len, dtype=np.float64)
    new_w = np.ascontiguousarray(weight, dtype=np.float64)
    pairs = np.ascontiguousarray(cut_pairs, dtype=np.int64).reshape(-1, 2)
    offer = np.ascontiguousarray(offered, dtype=np.int64)
    src = np.ascontiguousarray(sources, dtype=np.int64)
    out = Trees(
        sources=np.asarray(sources, dtype=np.intp),
        cost=np.empty((rows_n, n_nodes)),
        parent=np.empty((rows_n, n_nodes), dtype=np.int32),
        length=np.empty((rows_n, n_nodes)),
    )
    watch_of = np.full(n_nodes, -1, dtype=np.int64)
    watch_of[watch] = np.arange(len(watch))
    searched = np.zeros((rows_n, len(watch)), dtype=np.bool_)

    def rows(lo: int, hi: int) -> None:
        _search(
            indptr, head, arc_w, arc_e, lens, ends, new_w, pairs, offer, src[lo:hi],
            _rows(old, lo, hi), out.cost[lo:hi], out.parent[lo:hi], out.length[lo:hi],
            watch_of, searched[lo:hi],
        )  # fmt: skip

    in_parallel(rows, src.size, src.size * (head.size + n_nodes))
    return out, searched


def _rows(trees: Trees3, lo: int, hi: int) -> Trees3:
    cost, parent, length = trees
    return cost[lo:hi], parent[lo:hi], length[lo:hi]


def _check(n_nodes: int, edges: IntArray, weight: FloatArray, edge_len: FloatArray) -> None:
    if edges.ndim != 2 or edges.shape[1] != 2 or weight.shape != (edges.shape[0],):
        raise ValueError(f"expected (E, 2) edges and (E,) weights, got {edges.shape} and {weight.shape}")
    if edge_len.shape != weight.shape:
        raise ValueError(f"expected one length per edge, got {edge_len.shape} for {weight.shape[0]} edges")
    if edges.size and (edges.min() < 0 or edges.max() >= n_nodes):
        raise ValueError(f"edge ends must be node indices in 0..{n_nodes - 1}")
    if np.isnan(weight).any() or (weight < 0).any():
        raise ValueError("edge weights must be non-negative numbers (inf: no edge)")


def grow(
    n_nodes: int,
    edges: IntArray,
    weight: FloatArray,
    edge_len: FloatArray,
    sources: IntArray,
) -> Trees:
    """Best-path trees from each of ``sources`` over the undirected ``edges`` of ``weight``
    (``inf``: left out), with ``edge_len`` summed along them: full searches by
    :func:`planners.compiled_paths.dijkstra_trees` (its trees, ties as scipy's), lengths summed
    from each source outwards."""
    _check(n_nodes, edges, weight, edge_len)
    indptr, head, arc_w, arc_e = _csr(n_nodes, edges, weight)
    src = np.asarray(sources, dtype=np.int64)
    cost, pred, into = dijkstra_trees(indptr, head, arc_w, arc_e, src, none=-1)
    parent = np.where(pred >= 0, pred, -1).astype(np.int32)
    edge = into.astype(np.int32)
    lens = np.ascontiguousarray(edge_len, dtype=np.float64)
    if COMPILED:
        length = np.empty_like(cost)

        def rows(lo: int, hi: int) -> None:
            _tree_lengths(cost[lo:hi], parent[lo:hi], edge[lo:hi], lens, length[lo:hi])

        in_parallel(rows, src.size, src.size * n_nodes * 4)
    else:
        length = _tree_lengths_numpy(cost, parent, edge, lens)
    return Trees(np.asarray(sources, dtype=np.intp), cost, parent, length)


@jit()
def _tree_lengths(
    cost: FloatArray, parent: Int32Array, edge: Int32Array, edge_len: FloatArray, length: FloatArray
) -> None:
    """``length[r, v]``: ``edge_len`` summed along row ``r``'s tree path to ``v``, from the
    source (0) outwards; ``inf`` where ``cost`` is (unreached)."""
    rows, n = parent.shape
    done = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n, dtype=np.int64)
    for r in range(rows):
        done[:] = False
        for v in range(n):
            top = 0
            u = v
            while not done[u]:
                if parent[r, u] < 0:
                    length[r, u] = 0.0 if np.isfinite(cost[r, u]) else np.inf
                    done[u] = True
                    break
                stack[top] = u
                top += 1
                u = parent[r, u]
            while top > 0:
                top -= 1
                w = stack[top]
                length[r, w] = length[r, parent[r, w]] + edge_len[edge[r, w]]
                done[w] = True


def _tree_lengths_numpy(
    cost: FloatArray, parent: Int32Array, edge: Int32Array, edge_len: FloatArray
) -> FloatArray:
    """:func:`_tree_lengths` by pointer jumping (sums in another order: equal up to rounding)."""
    rows = np.arange(parent.shape[0])[:, None]
    up = np.where(parent >= 0, parent, np.arange(parent.shape[1])[None, :]).astype(np.intp)
    length = np.where(edge >= 0, edge_len[np.maximum(edge, 0)], 0.0)
    while True:  # each round adds the length up to the ancestor twice as far up
        higher = up[rows, up]
        if np.array_equal(higher, up):
            break
        length = length + length[rows, up]
        up = higher
    length[~np.isfinite(cost)] = np.inf
    return length


def repair(
    trees: Trees,
    n_nodes: int,
    edges: IntArray,
    weight: FloatArray,
    edge_len: FloatArray,
    old_edges: IntArray,
    new_index: IntArray,
    changed: npt.NDArray[np.bool_],
    *,
    watch: IntArray | None = None,
) -> tuple[Trees, npt.NDArray[np.bool_]]:
    """The trees on a changed graph: ``edges``/``weight``/``edge_len`` describe the new graph,
    whose nodes are the old ones (same indices) followed by new ones; ``old_edges`` are the
    graph's edges the trees were searched on, ``new_index[e]`` is old edge ``e``'s index among
    the new edges (``-1``: removed) and ``changed[e']`` marks new edges whose weight is not what
    it was (new edges included). ``trees`` is not modified.

    The work is in what the change cuts off: each row's nodes below an old edge that is gone
    or re-weighed (found from those edges' ends, walking down the tree) are searched again;
    the rest of the row is copied as it was. Also returned: ``searched[r, j]``, whether row
    ``r`` searched again for node ``watch[j]`` (new nodes are; where not, its cost, parent
    and length are the old ones), so that what is gathered from the trees can be updated
    where they changed. A search goes on wherever a new node or a cheaper edge makes a kept
    node cheaper."""
    _check(n_nodes, edges, weight, edge_len)
    n_old = trees.cost.shape[1]
    if n_old > n_nodes:
        raise ValueError(f"the new graph has {n_nodes} nodes, fewer than the trees' {n_old}")
    if new_index.shape != (old_edges.shape[0],):
        m = old_edges.shape[0]
        raise ValueError(f"expected a new index for each of the {m} old edges, got {new_index.shape}")
    watched = np.zeros(0, dtype=np.intp) if watch is None else np.asarray(watch, dtype=np.intp)
    if not COMPILED:
        grown = grow(n_nodes, edges, weight, edge_len, trees.sources)
        return grown, np.ones((trees.sources.size, watched.size), dtype=np.bool_)
    # The old edges removed or re-weighed, as node pairs (nodes keep their numbers).
    gone = new_index < 0
    gone[~gone] = changed[new_index[~gone]]
    old = (trees.cost, trees.parent, trees.length)
    offered = np.nonzero(changed & np.isfinite(weight))[0]
    cut_pairs = old_edges[gone]
    return _run(n_nodes, edges, weight, edge_len, trees.sources, old, cut_pairs, offered, watched)
