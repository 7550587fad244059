"""Compiled loops of the cost model: best-path trees, sums along them and risk integrals.

Three kernels (``numba``, compiled once per machine and cached) behind typed wrappers, each
computing the same numbers as the numpy and scipy code the planning core used before:

* :func:`dijkstra_trees`: one search per source over a symmetric CSR graph, with the edge
  into each node. A bucket queue settles the nodes (label correcting), and each node's
  predecessor is chosen as ``scipy.sparse.csgraph.dijkstra``'s heap chooses it (of equally
  near nodes the one of higher index is settled first), so distances and predecessors are
  scipy's; sources whose zero-weight edges make the order matter go to a binary heap.
* :func:`path_sums`: per-edge values summed along the path of every pair of terminals, in
  the order of the pointer jumping over the trees that :meth:`planners.roadmap.PairPaths.accumulate`
  did before (blocks of 1, 2, 4, ... edges from the far end).
* :func:`risk_integrals`: the midpoint rule along straight segments over a grid's cells,
  with a robot's rate computed in each sampled cell (the logistic of a clearance once per
  distinct clearance) and summed per segment as ``numpy.add.reduceat`` sums.

Large calls split their rows over the machine's cores (threads; the kernels release the
GIL). Where numba cannot run (no executable memory, as under systemd's
``MemoryDenyWriteExecute``), the tree and sum wrappers compute the same numbers with numpy
and scipy, and :func:`planners.costs.segment_risk_integrals` reads rate maps instead of
calling :func:`risk_integrals`.
Arrays passed in are float64, int64 (int32 predecessors, uint8 labels), C-contiguous: one
compiled signature each.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.sparse import csgraph

from .jit import COMPILED, jit

FloatArray = npt.NDArray[np.float64]
Int64Array = npt.NDArray[np.int64]
Int32Array = npt.NDArray[np.int32]
U8Array = npt.NDArray[np.uint8]

__all__ = [
    "COMPILED",
    "NO_PREDECESSOR",
    "dijkstra_trees",
    "in_parallel",
    "pairwise_sum",
    "path_sums",
    "risk_integrals",
    "usable_cores",
]

#: Predecessor of a source and of unreached nodes (scipy's value).
NO_PREDECESSOR = -9999

#: Work (roughly, inner-loop steps) below which a kernel runs on the calling thread alone.
_PARALLEL_WORK = 200_000

# The threads that run the other blocks of a parallel kernel call, made when first needed.
# A forked child has none of its parent's threads: it makes its own pool.
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _forget_pool() -> None:
    global _POOL, _POOL_LOCK
    _POOL = None
    _POOL_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_forget_pool)


def usable_cores() -> int:
    """The processors this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def in_parallel(
    run: Callable[[int, int], None], n: int, work: int, cumulative: Int64Array | None = None
) -> None:
    """``run(lo, hi)`` over consecutive blocks of ``range(n)``, one per core when ``work`` is
    large enough to pay for it (the kernels release the GIL), the first on this thread.
    Blocks hold equally many items, or equal shares of ``cumulative`` (the running total of
    each item's work) when given."""
    global _POOL
    k = min(usable_cores(), n) if work >= _PARALLEL_WORK else 1
    if k <= 1:
        run(0, n)
        return
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=usable_cores() - 1, thread_name_prefix="planners-kernel")
        pool = _POOL
    if cumulative is None:
        cuts = [n * i // k for i in range(k + 1)]
    else:
        total = int(cumulative[-1])
        cuts = [0, *(int(np.searchsorted(cumulative, total * i // k)) for i in range(1, k)), n]
    futures = [pool.submit(run, cuts[i], cuts[i + 1]) for i in range(1, k)]
    run(cuts[0], cuts[1])
    for f in futures:
        f.result()


@jit(inline="always")
def _before(key_a: float, a: int, key_b: float, b: int) -> bool:
    """Whether node ``a`` (at ``key_a``) leaves the queue before ``b``: nearer first, then the
    higher index (without branches)."""
    return (key_a < key_b) | ((key_a == key_b) & (a > b))


@jit()
def _dijkstra_kernel(
    indptr: Int64Array, indices: Int64Array, weights: FloatArray, edge_ids: Int64Array,
    sources: Int64Array, dist: FloatArray, pred: Int32Array, into: Int64Array, none: int,
) -> None:  # fmt: skip
    m = indptr.size - 1
    # A binary heap of (key, node), and each queued node's place in it (-1: never queued).
    # A settled node is never improved again (weights are >= 0), so it needs no mark.
    heap_key = np.empty(m, dtype=np.float64)
    heap_node = np.empty(m, dtype=np.int64)
    where = np.empty(m, dtype=np.int64)
    for i in range(sources.size):
        d = dist[i]
        pr = pred[i]
        it = into[i]
        for k in range(m):
            d[k] = np.inf
            pr[k] = NO_PREDECESSOR
            it[k] = none
            where[k] = -1
        s = sources[i]
        d[s] = 0.0
        heap_key[0] = 0.0
        heap_node[0] = s
        where[s] = 0
        size = 1
        while size:
            v = heap_node[0]
            dv = heap_key[0]
            size -= 1
            if size:  # the last entry sifts down from the root
                xk = heap_key[size]
                xn = heap_node[size]
                pos = 0
                while True:
                    c = 2 * pos + 1
                    if c >= size:
                        break
                    if c + 1 < size and _before(heap_key[c + 1], heap_node[c + 1], heap_key[c], heap_node[c]):
                        c += 1
                    if not _before(heap_key[c], heap_node[c], xk, xn):
                        break
                    heap_key[pos] = heap_key[c]
                    heap_node[pos] = heap_node[c]
                    where[heap_node[pos]] = pos
                    pos = c
                heap_key[pos] = xk
                heap_node[pos] = xn
                where[xn] = pos
            for j in range(indptr[v], indptr[v + 1]):
                u = indices[j]
                nv = dv + weights[j]
                if nv < d[u]:
                    d[u] = nv
                    pr[u] = v
                    it[u] = edge_ids[j]
                    pos = where[u]
                    if pos == -1:
                        pos = size
                        size += 1
                    while pos > 0:  # sift up
                        up = (pos - 1) >> 1
                        if not _before(nv, u, heap_key[up], heap_node[up]):
                            break
                        heap_key[pos] = heap_key[up]
                        heap_node[pos] = heap_node[up]
                        where[heap_node[pos]] = pos
                        pos = up
                    heap_key[pos] = nv
                    heap_node[pos] = u
                    where[u] = pos


@jit()
def _bucket_kernel(
    indptr: Int64Array, indices: Int64Array, weights: FloatArray, edge_ids: Int64Array,
    sources: Int64Array, width: float, dist: FloatArray, pred: Int32Array, into: Int64Array,
    none: int, redo: Int64Array,
) -> int:  # fmt: skip
    """The trees of :func:`_dijkstra_kernel` found faster on a symmetric graph; returns how many
    sources it could not settle so (listed in ``redo``, for the heap kernel).

    Nodes wait in buckets ``width`` wide by distance and are taken from the lowest bucket in
    any order, again whenever they get nearer (label correcting). The distances are those of
    any Dijkstra (each node's least rounded sum over paths: additions are monotone). A node's
    predecessor is the one that first gave it its distance, which is the heap's choice when
    no other neighbour gives the same sum; a node where two do is settled afterwards as the
    heap settles it (the nearest such neighbour, then the one of higher index). A source
    where an edge adds nothing to a distance (zero weights) can settle equally near nodes
    in an order that only the heap follows: it is left to the heap.
    """
    m = indptr.size - 1
    max_w = 0.0
    for j in range(weights.size):
        max_w = max(max_w, weights[j])
    n_buckets = int(max_w / width) + 2  # a ring: waiting nodes span less than max_w + width
    head = np.full(n_buckets, -1, dtype=np.int64)
    nxt = np.empty(m, dtype=np.int64)
    prv = np.empty(m, dtype=np.int64)
    slot = np.empty(m, dtype=np.int64)  # each waiting node's bucket; -1: not waiting
    tied = np.zeros(m, dtype=np.bool_)
    inv = 1.0 / width
    n_redo = 0
    for i in range(sources.size):
        d = dist[i]
        pr = pred[i]
        it = into[i]
        for k in range(m):
            d[k] = np.inf
            slot[k] = -1
            pr[k] = NO_PREDECESSOR
            it[k] = none
        s = sources[i]
        d[s] = 0.0
        head[0] = s
        nxt[s] = -1
        prv[s] = -1
        slot[s] = 0
        waiting = 1
        cur = 0
        n_tied = 0
        degenerate = False
        while waiting:
            b = cur % n_buckets
            u = head[b]
            if u == -1:
                cur += 1
                continue
            nu = nxt[u]
            head[b] = nu
            if nu != -1:
                prv[nu] = -1
            slot[u] = -1
            waiting -= 1
            du = d[u]
            for j in range(indptr[u], indptr[u + 1]):
                v = indices[j]
                nv = du + weights[j]
                dv = d[v]
                if nv < dv:
                    d[v] = nv
                    pr[v] = u
                    it[v] = edge_ids[j]
                    degenerate |= nv == du
                    sv = slot[v]
                    if sv != -1:  # out of its bucket
                        p = prv[v]
                        q = nxt[v]
                        if p != -1:
                            nxt[p] = q
                        else:
                            head[sv] = q
                        if q != -1:
                            prv[q] = p
                    else:
                        waiting += 1
                    t = int(nv * inv) % n_buckets
                    q = head[t]
                    nxt[v] = q
                    prv[v] = -1
                    if q != -1:
                        prv[q] = v
                    head[t] = v
                    slot[v] = t
                elif nv == dv and v != s:
                    degenerate |= nv == du
                    if not tied[v]:
                        tied[v] = True
                        n_tied += 1
        if degenerate:
            redo[n_redo] = i
            n_redo += 1
        if n_tied:
            for u in range(m):
                if not tied[u]:
                    continue
                tied[u] = False
                du = d[u]
                best = -1
                best_d = 0.0
                best_j = -1
                for j in range(indptr[u], indptr[u + 1]):
                    v = indices[j]
                    dv = d[v]
                    if dv + weights[j] == du and (best == -1 or dv < best_d or (dv == best_d and v > best)):
                        best = v
                        best_d = dv
                        best_j = j
                pr[u] = best
                it[u] = edge_ids[best_j]
    return n_redo


def dijkstra_trees(
    indptr: Int64Array,
    indices: Int64Array,
    weights: FloatArray,
    edge_ids: Int64Array,
    sources: Int64Array,
    none: int = -1,
) -> tuple[FloatArray, Int32Array, Int64Array]:
    """Best paths from each of ``sources`` over the CSR graph ``(indptr, indices, weights)``
    with labels ``edge_ids``: symmetric (each entry's reverse is there with the same weight
    and label), non-negative finite weights.

    Returns ``(dist (S, M), predecessors (S, M), into (S, M))``: distances (``inf``
    unreached), the previous node on each best path (:data:`NO_PREDECESSOR` at the source
    and unreached nodes) and the label of the entry it arrives by (``none`` there). These are the
    trees of ``scipy.sparse.csgraph.dijkstra`` (neighbours in CSR order; of equally near
    nodes the one of higher index settled first), found by a bucket queue (and a binary heap
    where zero weights need it). Large searches run their sources on the machine's cores at
    once.
    """
    m = indptr.size - 1
    s = sources.size
    if not COMPILED and s and m:
        return _dijkstra_trees_scipy(indptr, indices, weights, edge_ids, sources, none)
    dist = np.empty((s, m), dtype=np.float64)
    pred = np.empty((s, m), dtype=np.int32)
    into = np.empty((s, m), dtype=np.int64)
    if s and m:
        width = _bucket_width(weights, m)

        def rows(lo: int, hi: int) -> None:
            redo = np.empty(hi - lo, dtype=np.int64)
            src = sources[lo:hi]
            dd, pp, ii = dist[lo:hi], pred[lo:hi], into[lo:hi]
            k = _bucket_kernel(indptr, indices, weights, edge_ids, src, width, dd, pp, ii, none, redo)
            if k:
                again = redo[:k]
                d2 = np.empty((k, m), dtype=np.float64)
                p2 = np.empty((k, m), dtype=np.int32)
                i2 = np.empty((k, m), dtype=np.int64)
                _dijkstra_kernel(
                    indptr, indices, weights, edge_ids, np.ascontiguousarray(src[again]), d2, p2, i2, none
                )
                dd[again], pp[again], ii[again] = d2, p2, i2

        in_parallel(rows, s, s * (indices.size + m))
    return dist, pred, into


def _dijkstra_trees_scipy(
    indptr: Int64Array,
    indices: Int64Array,
    weights: FloatArray,
    edge_ids: Int64Array,
    sources: Int64Array,
    none: int,
) -> tuple[FloatArray, Int32Array, Int64Array]:
    """:func:`dijkstra_trees` by ``scipy.sparse.csgraph.dijkstra``, each tree edge's entry found
    by binary search (the entries are ordered by row, then column)."""
    m = indptr.size - 1
    graph = sparse.csr_array((weights, indices, indptr), shape=(m, m))
    d, p = csgraph.dijkstra(graph, directed=True, indices=sources, return_predecessors=True)
    dist = np.ascontiguousarray(d, dtype=np.float64).reshape(sources.size, m)
    pred = np.ascontiguousarray(p, dtype=np.int32).reshape(sources.size, m)
    into = np.full(pred.shape, none, dtype=np.int64)
    keys = np.repeat(np.arange(m, dtype=np.int64), np.diff(indptr)) * m + indices
    tree, node = np.nonzero(pred >= 0)
    at = np.searchsorted(keys, pred[tree, node].astype(np.int64) * m + node)
    into[tree, node] = edge_ids[at]
    return dist, pred, into


def _bucket_width(weights: FloatArray, m: int) -> float:
    """Bucket width for :func:`_bucket_kernel`: a low quantile of the positive weights (lighter
    edges make nodes be taken again), wide enough for at most ``4 * m`` buckets."""
    positive = weights[weights > 0]
    if positive.size == 0:
        return 1.0
    k = positive.size // 6
    width = float(np.partition(positive, k)[k])
    return max(width, float(positive.max()) / (4.0 * max(m, 1)))


# --------------------------------------------------------------------------- sums


@jit()
def _block_sum(a: FloatArray, lo: int, n: int) -> float:
    """``numpy``'s pairwise sum of ``a[lo:lo + n]`` for ``n <= 128``: one block of 8 lanes."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return float(res)


@jit()
def _pairwise(a: FloatArray, lo: int, n: int) -> float:
    """``numpy``'s pairwise sum of ``a[lo:lo + n]`` (what ``np.add.reduce`` computes): halves
    (cut at a multiple of 8) summed separately down to blocks of at most 128. Without
    recursion (cached recursive kernels do not load reliably): the halves' tree is walked
    with a stack."""
    if n <= 128:
        return _block_sum(a, lo, n)
    # Depth is at most log2(n) levels; 64 entries cover any array.
    st_lo = np.empty(64, dtype=np.int64)
    st_n = np.empty(64, dtype=np.int64)
    st_stage = np.empty(64, dtype=np.int64)
    vals = np.empty(64, dtype=np.float64)
    sp = 1
    st_lo[0] = lo
    st_n[0] = n
    st_stage[0] = 0
    vp = 0
    while sp:
        top = sp - 1
        k = st_n[top]
        if k <= 128:
            vals[vp] = _block_sum(a, st_lo[top], k)
            vp += 1
            sp -= 1
            continue
        half = k // 2
        half -= half % 8
        stage = st_stage[top]
        if stage == 0:
            st_stage[top] = 1
            st_lo[sp] = st_lo[top]
            st_n[sp] = half
            st_stage[sp] = 0
            sp += 1
        elif stage == 1:
            st_stage[top] = 2
            st_lo[sp] = st_lo[top] + half
            st_n[sp] = k - half
            st_stage[sp] = 0
            sp += 1
        else:
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
            vp -= 1
            sp -= 1
    return float(vals[0])


def pairwise_sum(a: FloatArray) -> float:
    """``numpy``'s pairwise sum of the float64 vector ``a``, bit for bit."""
    v = np.ascontiguousarray(a, dtype=np.float64)
    return float(_pairwise(v, 0, v.size))


@jit()
def _path_sums_kernel(
    pred: Int32Array, into: Int64Array, source: Int64Array, rows: Int64Array, reached: npt.NDArray[np.bool_],
    values: FloatArray, out: FloatArray,
) -> None:  # fmt: skip
    t = source.size
    m = pred.shape[1]
    kk = values.shape[1]
    edges = np.empty(m + 1, dtype=np.int64)
    block = np.empty(64, dtype=np.float64)
    for r in range(rows.size):
        i = rows[r]
        s = source[i]
        for j in range(t):
            if i == j:
                for k in range(kk):
                    out[r, j, k] = 0.0
                continue
            if not reached[r, j]:
                for k in range(kk):
                    out[r, j, k] = np.inf
                continue
            # The path's edges from terminal j's end up to the root ...
            cur = source[j]
            n = 0
            if kk == 1:  # ... summed on the way (as below)
                top = -1
                while cur != s and cur >= 0 and n < m:
                    v = values[into[r, cur], 0]
                    cur = pred[r, cur]
                    count = n
                    while count & 1:
                        v = block[top] + v
                        top -= 1
                        count >>= 1
                    top += 1
                    block[top] = v
                    n += 1
                acc = 0.0
                if top >= 0:
                    acc = block[top]
                    for q in range(top - 1, -1, -1):
                        acc = block[q] + (acc + 0.0)
                out[r, j, 0] = acc + 0.0
                continue
            while cur != s and cur >= 0 and n < m:
                edges[n] = into[r, cur]
                cur = pred[r, cur]
                n += 1
            for k in range(kk):
                # ... summed in blocks of 1, 2, 4, ... edges from that end, as pointer jumping
                # sums them: a binary counter, where each edge merges with the blocks of its
                # size before it; blocks left over stand before missing ancestors (zeros).
                top = -1
                for q in range(n):
                    v = values[edges[q], k]
                    count = q
                    while count & 1:
                        v = block[top] + v
                        top -= 1
                        count >>= 1
                    top += 1
                    block[top] = v
                acc = 0.0
                if top >= 0:
                    acc = block[top]
                    for q in range(top - 1, -1, -1):
                        acc = block[q] + (acc + 0.0)
                out[r, j, k] = acc + 0.0


def path_sums(
    pred: Int32Array, into: Int64Array, source: Int64Array, reached: npt.NDArray[np.bool_], values: FloatArray
) -> FloatArray:
    """(T, T, K): ``values`` (E, K) summed over the edges of the tree path from ``source[i]`` to
    ``source[j]``; ``pred`` and ``into`` (T, M) give each node's parent and the row of
    ``values`` of the edge from it, per tree. 0 on the diagonal, ``inf`` where ``reached``
    is False. The sums are pointer jumping's: pairs, then pairs of pairs, from ``j``'s end.
    """
    t = source.size
    if not COMPILED and t:
        return _path_sums_numpy(pred, into, source, reached, values)
    out = np.empty((t, t, values.shape[1]), dtype=np.float64)
    if t:
        order = np.arange(t, dtype=np.int64)

        def rows(lo: int, hi: int) -> None:
            _path_sums_kernel(
                pred[lo:hi], into[lo:hi], source, order[lo:hi], reached[lo:hi], values, out[lo:hi]
            )

        in_parallel(rows, t, t * t * 16 * values.shape[1])
    return out


def _path_sums_numpy(
    pred: Int32Array, into: Int64Array, source: Int64Array, reached: npt.NDArray[np.bool_], values: FloatArray
) -> FloatArray:
    """:func:`path_sums` by pointer jumping over all the trees at once (2^k levels a gather)."""
    t, m = pred.shape
    has = pred >= 0
    flat = np.arange(t * m, dtype=np.intp).reshape(t, m)
    jump = np.where(has, pred + flat[:, :1], flat).ravel()
    acc = np.where(has.reshape(-1, 1), values[np.where(has, into, 0).ravel()], 0.0)
    while True:
        acc += acc[jump]
        nxt = jump[jump]
        if np.array_equal(nxt, jump):
            break
        jump = nxt
    cols = (source[None, :] + (np.arange(t, dtype=np.intp) * m)[:, None]).ravel()
    out: FloatArray = acc[cols].reshape(t, t, values.shape[1])
    out[~reached] = np.inf
    out[np.arange(t), np.arange(t)] = 0.0
    return out


# --------------------------------------------------------------------------- risk integrals

_HASH_BITS = 15
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)
_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)
_HASH_SIZE = 1 << _HASH_BITS
_HASH_MASK = np.int64(_HASH_SIZE - 1)
_HASH_SHIFT = np.uint64(64 - _HASH_BITS)
#: Cells: how near a cell boundary a piece's midpoint, found with reciprocals, is placed
#: again by the exact divisions (times the coordinates' magnitude in cells); a
#: reciprocal's result differs from the division's by some 1e-15 of it.
_NEAR_BOUNDARY = 1e-9


@jit(inline="always")
def _logistic(d: float, beta: float, d_half: float) -> float:
    """``scipy.special.expit(-beta * (d - d_half))``, the same number."""
    return float(1.0 / (1.0 + np.exp(-(-beta * (d - d_half)))))


@jit()
def _risk_kernel(
    ax: FloatArray, ay: FloatArray, dx: FloatArray, dy: FloatArray, pieces: Int64Array, ds: FloatArray,
    origin_x: float, origin_y: float, resolution: float, width: int, height: int,
    labels: U8Array, distance: FloatArray, class_rate: FloatArray, off_rate: FloatArray,
    beta: FloatArray, d_half: FloatArray, out: FloatArray,
) -> None:  # fmt: skip
    n_robots = class_rate.shape[0]
    # Per robot with a collision model, the logistic of each distinct clearance met, by the
    # clearance's bits, in an open-addressing table (looked up in line: calls taking arrays
    # cost more than the look-up).
    table_keys = np.full((n_robots, _HASH_SIZE), _EMPTY, dtype=np.uint64)
    table_rates = np.empty((n_robots, _HASH_SIZE), dtype=np.float64)
    table_stored = np.zeros(n_robots, dtype=np.int64)
    bits = distance.view(np.uint64)
    longest = 0
    for e in range(pieces.size):
        longest = max(longest, pieces[e])
    cells = np.empty(longest, dtype=np.int64)
    lam = np.empty(longest, dtype=np.float64)
    inv_res = 1.0 / resolution
    for e in range(pieces.size):
        c = pieces[e]
        if c == 0:
            for r in range(n_robots):
                out[e, r] = 0.0
            continue
        fc = float(c)
        inv_c = 1.0 / fc
        x0, y0, ex, ey = ax[e], ay[e], dx[e], dy[e]
        scale = (abs(x0) + abs(y0) + abs(ex) + abs(ey) + abs(origin_x) + abs(origin_y)) * inv_res
        tol = _NEAR_BOUNDARY * (1.0 + scale)
        fast = tol < 1e-3
        for i in range(c):
            # The midpoint's cell as segment_risk_integrals placed it, by divisions: frac,
            # x = a + frac * d, floor((x - origin) / resolution). Multiplying by reciprocals
            # finds the same cell unless the point lies within rounding of a boundary.
            exact = not fast
            if fast:
                f_fast = (float(i) + 0.5) * inv_c
                qx = (x0 + f_fast * ex - origin_x) * inv_res
                qy = (y0 + f_fast * ey - origin_y) * inv_res
                fx = np.floor(qx)
                fy = np.floor(qy)
                exact = (qx - fx < tol) | (fx + 1.0 - qx < tol) | (qy - fy < tol) | (fy + 1.0 - qy < tol)
            if exact:
                frac = (float(i) + 0.5) / fc
                fx = np.floor((x0 + frac * ex - origin_x) / resolution)
                fy = np.floor((y0 + frac * ey - origin_y) / resolution)
            inside = (fx >= 0.0) & (fx < width) & (fy >= 0.0) & (fy < height)
            cells[i] = int(fy) * width + int(fx) if inside else -1
        for r in range(n_robots):
            rate_of = class_rate[r]
            if beta[r] == beta[r]:  # not NaN: the robot has a collision model
                keys = table_keys[r]
                rates = table_rates[r]
                stored = table_stored[r]
                b_r, h_r = beta[r], d_half[r]
                last_key = _EMPTY
                last = 0.0
                for i in range(c):
                    cell = cells[i]
                    if cell < 0:
                        lam[i] = off_rate[r]
                        continue
                    key = bits[cell]
                    if key != last_key:
                        last_key = key
                        h = np.int64((key * _HASH_MUL) >> _HASH_SHIFT)
                        while True:
                            k = keys[h]
                            if k == key:
                                last = rates[h]
                                break
                            if k == _EMPTY:
                                last = _logistic(distance[cell], b_r, h_r)
                                if 2 * stored < _HASH_SIZE:
                                    keys[h] = key
                                    rates[h] = last
                                    stored += 1
                                break
                            h = (h + np.int64(1)) & _HASH_MASK
                    lam[i] = rate_of[labels[cell]] + last
                table_stored[r] = stored
            else:
                for i in range(c):
                    cell = cells[i]
                    lam[i] = rate_of[labels[cell]] if cell >= 0 else off_rate[r]
            total = lam[0] + _pairwise(lam, 1, c - 1) if c > 1 else lam[0]
            out[e, r] = total * ds[e]


def risk_integrals(
    a: FloatArray,
    b: FloatArray,
    step: float,
    *,
    origin: tuple[float, float],
    resolution: float,
    labels: U8Array,
    distance: FloatArray,
    class_rate: FloatArray,
    off_rate: FloatArray,
    beta: FloatArray,
    d_half: FloatArray,
) -> FloatArray:
    """(E, K): per segment ``a[e] -> b[e]`` (world xy, (E, 2)) and robot, the midpoint rule of
    its rate over equal pieces no longer than ``step``.

    The grid: ``labels`` and ``distance`` (H, W) by cell, ``origin`` and ``resolution``. Robot
    ``r``'s rate in a cell of class ``c`` at clearance ``d`` is ``class_rate[r, c]`` (a row of
    256 entries) plus, unless ``beta[r]`` is NaN, ``1 / (1 + exp(beta[r] * (d - d_half[r])))``;
    off the grid it is ``off_rate[r]``. Each segment's rates are summed as ``np.add.reduceat``
    sums them, then times the piece length. Compiled only (see the module's note).
    """
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 2)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    pieces = np.where(length > 0, np.ceil(length / step), 0).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ds = length / pieces
    height, width = distance.shape
    out = np.empty((a.shape[0], class_rate.shape[0]), dtype=np.float64)
    if a.shape[0] == 0:
        return out
    x0, y0 = np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1])
    ex, ey = np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1])
    lab = np.ascontiguousarray(labels, dtype=np.uint8).ravel()
    dist = np.ascontiguousarray(distance, dtype=np.float64).ravel()
    rate = np.ascontiguousarray(class_rate, dtype=np.float64)
    off = np.ascontiguousarray(off_rate, dtype=np.float64)
    bb = np.ascontiguousarray(beta, dtype=np.float64)
    dh = np.ascontiguousarray(d_half, dtype=np.float64)
    ox, oy, res = float(origin[0]), float(origin[1]), float(resolution)

    def rows(lo: int, hi: int) -> None:
        _risk_kernel(
            x0[lo:hi], y0[lo:hi], ex[lo:hi], ey[lo:hi], pieces[lo:hi], ds[lo:hi],
            ox, oy, res, int(width), int(height), lab, dist, rate, off, bb, dh, out[lo:hi],
        )  # fmt: skip

    in_parallel(rows, a.shape[0], int(pieces.sum()) * max(1, rate.shape[0]), np.cumsum(pieces))
    return out
