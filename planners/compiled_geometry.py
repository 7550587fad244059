"""Compiled loops of the roadmap's geometry (numba).

Each kernel is the loop form of a vectorised numpy routine of :mod:`planners.roadmap` (or, for
:func:`iso_loops`, of skimage's contour tracer) and gives the same answers on every input it
accepts: the same floating-point operations in the same order, and the same order of
results. They are the segment clearance check (:func:`segments_clear_cells`), the outline of
the safe cells (:func:`outline_loops`), the peeling of its staircase and the chord test of
what is left (:func:`peel_staircase`, :func:`chord_sides`), iso-lines of sampled fields and
their simplification (:func:`iso_loops`, :func:`simplified_turns`), the jump field
(:func:`jump_field`), gap points (:func:`ridge_points`), candidate corner pairs
(:func:`corner_pairs`), the search for edges that two shorter ones replace
(:func:`replaced_edges`) and connected components (:func:`component_labels`).

Kernels take contiguous arrays of few dtypes (float64 points, float32 jump field, int64
indices, bool flags), so each compiles once (and is cached on disk). Where numba cannot run
(``COMPILED`` is False: it is not installed, or the process may not map executable memory,
as under systemd's ``MemoryDenyWriteExecute``), the roadmap uses its numpy routines instead.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from .jit import jit

_kernel = jit()

F64Array = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]
I64Array = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

__all__ = [
    "chord_sides",
    "component_labels",
    "corner_pairs",
    "iso_loops",
    "jump_field",
    "measured_segments_clear",
    "outline_loops",
    "peel_staircase",
    "replaced_edges",
    "ridge_points",
    "segments_clear_cells",
    "simplified_turns",
]

# The segment check's constants (the same as planners.roadmap's).
EPS = 1e-6  # cells: how close to an unsafe cell counts as touching it
CHUNK = 1 << 16  # segments traced in lockstep
PREFILTER_SAMPLES = 8
PREFILTER_LENGTH = 24.0
MAX_TRACE_STEPS = 64
FEW_LEFT = 512
MIN_TRACE_STEPS = 8


# --------------------------------------------------------------------------- segment checks


@_kernel
def _cell(v: float, n: int) -> int:  # pragma: no cover - compiled
    """Padded-field index of the cell ``floor(v)`` along an axis of ``n`` cells."""
    fv = np.floor(v)
    if fv < -1.0:
        fv = -1.0
    elif fv > n:
        fv = float(n)
    return int(fv) + 1


@_kernel
def _box_min(jump: F32Array, x: float, y: float) -> float:  # pragma: no cover - compiled
    """Smallest jump over the cells within ``EPS`` of ``(x, y)``."""
    w = jump.shape[1] - 2
    h = jump.shape[0] - 2
    x0 = _cell(x - EPS, w)
    x1 = _cell(x + EPS, w)
    y0 = _cell(y - EPS, h)
    y1 = _cell(y + EPS, h)
    return float(min(min(jump[y0, x0], jump[y0, x1]), min(jump[y1, x0], jump[y1, x1])))


@_kernel
def _box_min_inside(jump: F32Array, x: float, y: float) -> float:  # pragma: no cover - compiled
    """:func:`_box_min` of a point less than ``1 - EPS`` cells outside the grid's box ``[0, W]
    x [0, H]``, whose cells need no clamping to the padded field."""
    x0 = int(np.floor(x - EPS)) + 1
    x1 = int(np.floor(x + EPS)) + 1
    y0 = int(np.floor(y - EPS)) + 1
    y1 = int(np.floor(y + EPS)) + 1
    return float(min(min(jump[y0, x0], jump[y0, x1]), min(jump[y1, x0], jump[y1, x1])))


@_kernel
def _all_inside(jump: F32Array, p: F64Array, q: F64Array) -> bool:  # pragma: no cover - compiled
    """Whether every point of ``p`` and ``q`` lies in the grid's box ``[0, W] x [0, H]``, so
    that every point of the segments between them does too (up to rounding)."""
    w = jump.shape[1] - 2
    h = jump.shape[0] - 2
    ok = True
    for i in range(p.shape[0]):
        ok &= (p[i, 0] >= 0) & (p[i, 0] <= w) & (p[i, 1] >= 0) & (p[i, 1] <= h)
        ok &= (q[i, 0] >= 0) & (q[i, 0] <= w) & (q[i, 1] >= 0) & (q[i, 1] <= h)
    return ok


@_kernel
def _finish(
    jump: F32Array, px: float, py: float, dx: float, dy: float, t0: float, t1: float, inside: bool
) -> bool:  # pragma: no cover - compiled
    """Whether the ray piece ``p + t d``, ``t`` in ``[t0, t1]``, is clear: the cells around
    its start and around every crossing of a cell boundary (``inside``: the piece lies in
    the grid's box)."""
    xa = px + t0 * dx
    ya = py + t0 * dy
    if _box_min(jump, xa, ya) < 0:
        return False
    fxa = np.floor(xa)
    fya = np.floor(ya)
    nxc = int(abs(np.floor(px + t1 * dx) - fxa))
    nyc = int(abs(np.floor(py + t1 * dy) - fya))
    for k in range(nxc):
        line = fxa + 1 + k if dx > 0 else fxa - k
        t = (line - px) / dx
        x = px + t * dx
        y = py + t * dy
        if (_box_min_inside(jump, x, y) if inside else _box_min(jump, x, y)) < 0:
            return False
    for k in range(nyc):
        line = fya + 1 + k if dy > 0 else fya - k
        t = (line - py) / dy
        x = px + t * dx
        y = py + t * dy
        if (_box_min_inside(jump, x, y) if inside else _box_min(jump, x, y)) < 0:
            return False
    return True


@_kernel
def _segments_clear(
    jump: F32Array, p: F64Array, q: F64Array, out: BoolArray, span: F64Array
) -> None:  # pragma: no cover - compiled
    """:func:`segments_clear_cells` into ``out``, each segment's length into ``span``."""
    n = p.shape[0]
    w = jump.shape[1] - 2
    h = jump.shape[0] - 2
    size = min(n, CHUNK)
    live = np.empty(size, dtype=np.int64)
    tt = np.empty(size, dtype=np.float64)
    # Per segment of the chunk: length, direction and its inverse.
    big = np.empty(size, dtype=np.float64)
    ux = np.empty(size, dtype=np.float64)
    uy = np.empty(size, dtype=np.float64)
    ivx = np.empty(size, dtype=np.float64)
    ivy = np.empty(size, dtype=np.float64)
    inside = _all_inside(jump, p, q)
    for start in range(0, n, CHUNK):
        stop = min(n, start + CHUNK)
        na = 0
        for i in range(start, stop):
            ok = _box_min(jump, p[i, 0], p[i, 1]) >= 0 and _box_min(jump, q[i, 0], q[i, 1]) >= 0
            out[i] = ok
            dx = q[i, 0] - p[i, 0]
            dy = q[i, 1] - p[i, 1]
            length = math.hypot(dx, dy)
            span[i] = length
            if not ok or not length > 0:
                continue
            if length > PREFILTER_LENGTH:
                # Cheap samples: the cells holding a few points along the segment.
                blocked = False
                for k in range(PREFILTER_SAMPLES):
                    fr = (k + 0.5) / PREFILTER_SAMPLES
                    cx = _cell(p[i, 0] + fr * dx, w)
                    cy = _cell(p[i, 1] + fr * dy, h)
                    if jump[cy, cx] < 0:
                        blocked = True
                        break
                if blocked:
                    out[i] = False
                    continue
            k = i - start
            big[k] = length
            ux[k] = dx / length
            uy[k] = dy / length
            ivx[k] = math.inf if ux[k] == 0 else 1.0 / ux[k]
            ivy[k] = math.inf if uy[k] == 0 else 1.0 / uy[k]
            live[na] = i
            tt[na] = 0.0
            na += 1
        # Sphere tracing in lockstep: each round moves every live segment by its jump (or
        # to its next cell boundary), as long as many are left.
        steps = 0
        while na > 0 and steps < MAX_TRACE_STEPS and not (steps >= MIN_TRACE_STEPS and na < FEW_LEFT):
            steps += 1
            m = 0
            for r in range(na):
                i = live[r]
                k = i - start
                t = tt[r]
                x = p[i, 0] + t * ux[k]
                y = p[i, 1] + t * uy[k]
                j = _box_min_inside(jump, x, y) if inside else _box_min(jump, x, y)
                if j < 0:
                    out[i] = False
                    continue
                if ux[k] < 0:
                    ex = (np.floor(x - EPS) + 0.0 - x) * ivx[k]
                else:
                    ex = (np.floor(x + EPS) + 1.0 - x) * ivx[k]
                if uy[k] < 0:
                    ey = (np.floor(y - EPS) + 0.0 - y) * ivy[k]
                else:
                    ey = (np.floor(y + EPS) + 1.0 - y) * ivy[k]
                t = t + max(j, min(ex, ey))
                if t < big[k]:
                    live[m] = i
                    tt[m] = t
                    m += 1
            na = m
        for r in range(na):
            i = live[r]
            k = i - start
            out[i] = _finish(jump, p[i, 0], p[i, 1], ux[k], uy[k], tt[r], big[k], inside)


def segments_clear_cells(jump: F32Array, p: F64Array, q: F64Array) -> BoolArray:
    """Whether each segment ``p[i] -> q[i]`` (cell coordinates) keeps clear of unsafe cells.

    ``jump`` is the roadmap's padded jump field (``(H + 2, W + 2)`` float32, ``-1`` where
    unsafe): the endpoints' cells, then a few samples along long segments, then sphere
    tracing (in lockstep over chunks of segments, as the numpy check does), and every cell
    boundary crossing of what is left.
    """
    return measured_segments_clear(jump, p, q)[0]


def measured_segments_clear(jump: F32Array, p: F64Array, q: F64Array) -> tuple[BoolArray, F64Array]:
    """:func:`segments_clear_cells`, and each segment's length (``hypot`` of ``q - p``, which
    the check finds anyway)."""
    pc = np.ascontiguousarray(p, dtype=np.float64)
    qc = np.ascontiguousarray(q, dtype=np.float64)
    out = np.zeros(pc.shape[0], dtype=np.bool_)
    span = np.zeros(pc.shape[0], dtype=np.float64)
    if pc.shape[0]:
        _segments_clear(np.ascontiguousarray(jump, dtype=np.float32), pc, qc, out, span)
    return out, span


# --------------------------------------------------------------------------- outline peeling


def _by_x(points: F64Array) -> F64Array:
    """``(K, 2)`` points as a contiguous float64 array sorted by x, for :func:`_box_holds`."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    out: F64Array = pts[np.argsort(pts[:, 0], kind="stable")]
    return out


@_kernel
def _box_holds(pts: F64Array, x0: float, y0: float, x1: float, y1: float) -> bool:  # pragma: no cover
    """Whether any of ``pts`` (sorted by x) lies in the closed box ``[x0, x1] x [y0, y1]``:
    those from the first with ``x >= x0`` (by bisection) up to ``x1``."""
    lo = 0
    hi = pts.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if pts[mid, 0] >= x0:
            hi = mid
        else:
            lo = mid + 1
    for t in range(lo, pts.shape[0]):
        if not pts[t, 0] <= x1:
            break
        if pts[t, 1] >= y0 and pts[t, 1] <= y1:
            return True
    return False


@_kernel
def _peel(
    pts: F64Array,
    loop_of: I64Array,
    sizes: I64Array,
    first: I64Array,
    pos: I64Array,
    node: F64Array,
    keep: BoolArray,
    terminals: F64Array,
    recess: float,
    rounds: int,
    jump: F32Array,
) -> None:  # pragma: no cover - compiled
    c = pts.shape[0]
    # The kept corners as cyclic lists, one per loop, and how many each loop keeps.
    prv = np.full(c, -1, dtype=np.int64)
    nxt = np.full(c, -1, dtype=np.int64)
    per_loop = np.zeros(sizes.shape[0], dtype=np.int64)
    dirty = np.empty(c, dtype=np.int64)  # kept corners whose neighbours changed, ascending
    nd = 0
    head = -1
    last = -1
    for i in range(c):
        if not keep[i]:
            continue
        lp = loop_of[i]
        if head < 0 or loop_of[head] != lp:
            head = i
        else:
            prv[i] = last
            nxt[last] = i
        prv[head] = i
        nxt[i] = head
        last = i
        per_loop[lp] += 1
        dirty[nd] = i
        nd += 1
    nk = nd
    cand = np.zeros(c, dtype=np.bool_)
    deepest = np.full(c, math.inf)
    box = np.empty((c, 4), dtype=np.float64)
    bp = np.empty((c, 2), dtype=np.float64)
    bq = np.empty((c, 2), dtype=np.float64)
    bat = np.empty(c, dtype=np.int64)
    bok = np.empty(c, dtype=np.bool_)
    blen = np.empty(c, dtype=np.float64)
    marked = np.zeros(c, dtype=np.bool_)
    for _ in range(rounds):
        if nk < 4:
            break
        # Only corners whose neighbours changed can go; the others are no candidates.
        for r in range(nd):
            k = dirty[r]
            a = prv[k]
            b = nxt[k]
            lp = loop_of[a]
            m = sizes[lp]
            inner = (pos[b] - pos[a] - 1) % m
            chx = pts[b, 0] - pts[a, 0]
            chy = pts[b, 1] - pts[a, 1]
            norm = max(math.hypot(chx, chy), 1e-12)
            dmax = -math.inf
            dmin = math.inf
            x0 = min(pts[a, 0], pts[b, 0])
            y0 = min(pts[a, 1], pts[b, 1])
            x1 = max(pts[a, 0], pts[b, 0])
            y1 = max(pts[a, 1], pts[b, 1])
            for s in range(inner):
                at = first[lp] + (pos[a] + 1 + s) % m
                qx = pts[at, 0]
                qy = pts[at, 1]
                relx = qx - pts[a, 0]
                rely = qy - pts[a, 1]
                depth = -(chx * rely - chy * relx) / norm
                dmax = max(dmax, depth)
                dmin = min(dmin, depth)
                x0 = min(x0, qx)
                y0 = min(y0, qy)
                x1 = max(x1, qx)
                y1 = max(y1, qy)
            deepest[k] = dmax
            box[k, 0] = x0
            box[k, 1] = y0
            box[k, 2] = x1
            box[k, 3] = y1
            lk = loop_of[k]
            cand[k] = dmax <= recess and dmin >= -1e-9 and sizes[lk] >= 4 and per_loop[lk] >= 4
        nb = 0
        for r in range(nd):
            k = dirty[r]
            d = cand[k]
            if d and cand[prv[k]] and deepest[prv[k]] >= deepest[k]:
                d = False  # not two neighbours at once: the deeper of two goes first
            if d and cand[nxt[k]] and deepest[nxt[k]] > deepest[k]:
                d = False
            if d and _box_holds(
                terminals, box[k, 0] - 1.0, box[k, 1] - 1.0, box[k, 2] + 1.0, box[k, 3] + 1.0
            ):
                d = False
            if d:
                bp[nb, 0] = node[prv[k], 0]
                bp[nb, 1] = node[prv[k], 1]
                bq[nb, 0] = node[nxt[k], 0]
                bq[nb, 1] = node[nxt[k], 1]
                bat[nb] = k
                nb += 1
        for r in range(nd):
            cand[dirty[r]] = False
            deepest[dirty[r]] = math.inf
        if nb == 0:
            break
        # The chords of this round's corners, checked as one batch.
        _segments_clear(jump, bp[:nb], bq[:nb], bok[:nb], blen[:nb])
        # Drop them (no two are neighbours): their neighbours are the next round's candidates.
        nd = 0
        for r in range(nb):
            if not bok[r]:
                continue
            k = bat[r]
            keep[k] = False
            a = prv[k]
            b = nxt[k]
            nxt[a] = b
            prv[b] = a
            per_loop[loop_of[k]] -= 1
            nk -= 1
            for e in (a, b):
                if not marked[e]:
                    marked[e] = True
                    dirty[nd] = e
                    nd += 1
        if nd == 0:
            break
        dirty[:nd].sort()
        for r in range(nd):
            marked[dirty[r]] = False


def peel_staircase(
    pts: F64Array,
    loop_of: I64Array,
    sizes: I64Array,
    first: I64Array,
    pos: I64Array,
    node: F64Array,
    convex: BoolArray,
    terminals: F64Array,
    recess: float,
    rounds: int,
    jump: F32Array,
) -> BoolArray:
    """The convex outline corners left after peeling the staircase (see
    ``planners.roadmap._staircase_hull``, which this is the loop form of).

    ``pts`` are the outline corners loop after loop (``loop_of``, ``sizes``, ``first``,
    ``pos``: each corner's loop, the loops' sizes and first corners, each corner's position
    along its loop), ``node`` their nodes, ``convex`` the corners to start from. Each round
    drops, among the corners whose neighbours changed, those whose neighbours' chord keeps
    the outline between them within ``recess`` cells on its unsafe side, has no terminal
    within a cell of that stretch's bounding box and is clear (``jump`` as for
    :func:`segments_clear_cells`); of two neighbours the deeper goes first.
    """
    keep = np.ascontiguousarray(convex, dtype=np.bool_).copy()
    if keep.size:
        _peel(
            np.ascontiguousarray(pts, dtype=np.float64),
            np.ascontiguousarray(loop_of, dtype=np.int64),
            np.ascontiguousarray(sizes, dtype=np.int64),
            np.ascontiguousarray(first, dtype=np.int64),
            np.ascontiguousarray(pos, dtype=np.int64),
            np.ascontiguousarray(node, dtype=np.float64),
            keep,
            _by_x(terminals),
            float(recess),
            int(rounds),
            np.ascontiguousarray(jump, dtype=np.float32),
        )
    return keep


# --------------------------------------------------------------------------- visibility


@_kernel
def _tangent_row(
    x: F64Array,
    y: F64Array,
    pxr: F64Array,
    pyr: F64Array,
    qxr: F64Array,
    qyr: F64Array,
    use: BoolArray,
    xa: float,
    ya: float,
    pxa: float,
    pya: float,
    qxa: float,
    qya: float,
    reach2: float,
    row: npt.NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled
    """Sets ``row[i]`` where node ``i`` has ``use[i]``, lies within ``sqrt(reach2)`` of node
    ``a`` (at ``xa, ya``, its sides' ends ``pxa, pya`` and ``qxa, qya`` relative to it) and
    their segment is tangent at both (leaves the other entries as they are)."""
    for i in range(x.shape[0]):
        dx = x[i] - xa
        dy = y[i] - ya
        ta = (dx * pya - dy * pxa) * (dx * qya - dy * qxa) >= 0.0
        tb = (dx * pyr[i] - dy * pxr[i]) * (dx * qyr[i] - dy * qxr[i]) >= 0.0
        row[i] |= ta & tb & use[i] & (dx * dx + dy * dy <= reach2)


# --------------------------------------------------------------------------- pruning


@_kernel
def _replaced_edges(
    n: int, a: I64Array, b: I64Array, ln: F64Array, tol: F64Array, optional: I64Array, out: BoolArray
) -> None:  # pragma: no cover - compiled
    e = a.shape[0]
    deg = np.zeros(n, dtype=np.int64)
    for k in range(e):
        deg[a[k]] += 1
        deg[b[k]] += 1
    start = np.zeros(n + 1, dtype=np.int64)
    for v in range(n):
        start[v + 1] = start[v] + deg[v]
    # Neighbour lists in edge order.
    fill = start[:-1].copy()
    dst = np.empty(2 * e, dtype=np.int64)
    dl = np.empty(2 * e, dtype=np.float64)
    for k in range(e):
        dst[fill[a[k]]] = b[k]
        dl[fill[a[k]]] = ln[k]
        fill[a[k]] += 1
        dst[fill[b[k]]] = a[k]
        dl[fill[b[k]]] = ln[k]
        fill[b[k]] += 1
    # Each edge is looked at from its end of larger degree, v, the other being u: the edges
    # grouped by v (a counting sort), so that v's neighbours are marked once for all of them.
    hub = np.empty(e, dtype=np.int64)
    count = np.zeros(n + 1, dtype=np.int64)
    for k in range(e):
        hub[k] = a[k] if deg[a[k]] > deg[b[k]] else b[k]
        count[hub[k] + 1] += 1
    for v in range(n):
        count[v + 1] += count[v]
    by_hub = np.empty(e, dtype=np.int64)
    for k in range(e):
        by_hub[count[hub[k]]] = k
        count[hub[k]] += 1
    stamp = np.full(n, -1, dtype=np.int64)  # stamp[w] == v: w is a neighbour of v, ...
    to_hub = np.empty(n, dtype=np.float64)  # ... by the first edge between them, this long
    prev_hub = -1
    for r in range(e):
        k = by_hub[r]
        v = hub[k]
        u = b[k] if v == a[k] else a[k]
        if v != prev_hub:
            for at in range(start[v], start[v + 1]):
                w = dst[at]
                if stamp[w] != v:
                    stamp[w] = v
                    to_hub[w] = dl[at]
            prev_hub = v
        # Over the neighbours w of u: is there u - w - v?
        le = ln[k]
        limit = (1.0 + tol[k]) * le
        for at in range(start[u], start[u + 1]):
            w = dst[at]
            luw = dl[at]
            if w == v or not luw < le or stamp[w] != v:
                continue
            ow = optional[w]
            if not (ow == 0 or ow == optional[a[k]] or ow == optional[b[k]]):
                continue
            lwv = to_hub[w]
            if lwv < le and luw + lwv <= limit:
                out[k] = True
                break


def replaced_edges(
    n: int, a: I64Array, b: I64Array, length: F64Array, tol: F64Array, optional: I64Array
) -> BoolArray:
    """Which edges ``a[k] - b[k]`` (of ``length[k]``, among ``n`` nodes) two strictly shorter
    edges through another node ``w`` replace within ``(1 + tol[k])`` of their length, where
    ``optional[w]`` is 0 or the class of an end (see ``planners.roadmap._redundant``)."""
    out = np.zeros(a.shape[0], dtype=np.bool_)
    if a.shape[0]:
        _replaced_edges(
            int(n),
            np.ascontiguousarray(a, dtype=np.int64),
            np.ascontiguousarray(b, dtype=np.int64),
            np.ascontiguousarray(length, dtype=np.float64),
            np.ascontiguousarray(tol, dtype=np.float64),
            np.ascontiguousarray(optional, dtype=np.int64),
            out,
        )
    return out


# --------------------------------------------------------------------------- outlines


@_kernel
def _lattice_code(jump: F32Array, x: int, y: int) -> int:  # pragma: no cover - compiled
    """4-bit code of the unsafe cells (``not jump >= 0``) around lattice point ``(x, y)`` (bit
    0 south-west, 1 south-east, 2 north-west, 3 north-east), from the padded jump field."""
    sw = not jump[y, x] >= 0
    se = not jump[y, x + 1] >= 0
    nw = not jump[y + 1, x] >= 0
    ne = not jump[y + 1, x + 1] >= 0
    return int(sw) | (int(se) << 1) | (int(nw) << 2) | (int(ne) << 3)


@_kernel
def _corner_row(r0: F32Array, r1: F32Array, flags: npt.NDArray[np.uint8]) -> None:  # pragma: no cover
    """``flags[x]``: whether lattice point ``x`` between the padded field's rows ``r0`` (south)
    and ``r1`` (north) has an outline corner: its four cells differ both across and along the
    row (where they differ only one way the outline runs straight through it). A loop the
    compiler vectorises."""
    for x in range(r0.shape[0] - 1):
        sw = r0[x] >= 0
        se = r0[x + 1] >= 0
        nw = r1[x] >= 0
        ne = r1[x + 1] >= 0
        flags[x] = ((sw ^ se) | (nw ^ ne)) & ((sw ^ nw) | (se ^ ne))


@_kernel
def _corner_points(jump: F32Array) -> tuple[I64Array, int]:  # pragma: no cover - compiled
    """The lattice points with outline corners, in lattice order (row by row), as indices
    ``y * (W + 1) + x``, and how many there are; each row's flags are scanned eight at a time."""
    h = jump.shape[0] - 2
    wl = jump.shape[1] - 1
    at = np.empty((h + 1) * wl, dtype=np.int64)
    words = np.zeros(wl // 8 + 1, dtype=np.uint64)
    flags = words.view(np.uint8)
    n = 0
    for y in range(h + 1):
        _corner_row(jump[y], jump[y + 1], flags)
        x = 0
        while x < wl:
            if x % 8 == 0 and words[x // 8] == 0:
                x += 8
                continue
            if flags[x]:
                at[n] = y * wl + x
                n += 1
            x += 1
    return at, n


@_kernel
def _link_lines(
    order: I64Array, second: I64Array, ccame: I64Array, cgo: I64Array, ahead: int, back: int, succ: I64Array
) -> None:  # pragma: no cover - compiled
    """Successors of the corners that leave along one family of lines (``ahead``, ``back``:
    the directions along them, forwards and backwards), sweeping the corner points in
    ``order`` (line by line, along each line forwards): a corner leaving ``ahead`` goes to the
    first corner arriving by ``ahead`` at a later point, one leaving ``back`` to the last
    corner arriving by ``back`` at an earlier one."""
    pending = -1  # the corner that left ahead, waiting for the next arrival
    last_back = -1  # the latest corner that arrived going back
    for r in range(order.shape[0]):
        k = order[r]
        k2 = second[k]
        for c in (k, k2):
            if c >= 0 and ccame[c] == ahead and pending >= 0:
                succ[pending] = c
                pending = -1
        for c in (k, k2):
            if c >= 0 and cgo[c] == back:
                succ[c] = last_back
        for c in (k, k2):
            if c >= 0 and cgo[c] == ahead:
                pending = c
            if c >= 0 and ccame[c] == back:
                last_back = c


@_kernel
def _by_column(x: I64Array, width: int) -> I64Array:  # pragma: no cover - compiled
    """The stable order of ``x`` (values in ``[0, width)``) from smallest to largest (a
    counting sort): points in lattice order come out column by column, each from south to
    north."""
    start = np.zeros(width + 1, dtype=np.int64)
    for k in range(x.shape[0]):
        start[x[k] + 1] += 1
    for c in range(width):
        start[c + 1] += start[c]
    out = np.empty(x.shape[0], dtype=np.int64)
    for k in range(x.shape[0]):
        out[start[x[k]]] = k
        start[x[k]] += 1
    return out


@_kernel
def _outline_loops(
    jump: F32Array, came: I64Array, go: I64Array
) -> tuple[F64Array, I64Array]:  # pragma: no cover
    wl = jump.shape[1] - 1
    at1, n1 = _corner_points(jump)
    n2 = 0
    for k in range(n1):
        if came[_lattice_code(jump, at1[k] % wl, at1[k] // wl), 1] >= 0:
            n2 += 1
    n = n1 + n2
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    ccame = np.empty(n, dtype=np.int64)
    cgo = np.empty(n, dtype=np.int64)
    second = np.full(n1, -1, dtype=np.int64)  # the second corner at each point, if any
    # Corners numbered in lattice order, the second corners of points with two after all.
    k2 = n1
    for k in range(n1):
        x = at1[k] % wl
        y = at1[k] // wl
        c = _lattice_code(jump, x, y)
        cx[k] = x
        cy[k] = y
        ccame[k] = came[c, 0]
        cgo[k] = go[c, 0]
        if came[c, 1] >= 0:
            second[k] = k2
            cx[k2] = x
            cy[k2] = y
            ccame[k2] = came[c, 1]
            cgo[k2] = go[c, 1]
            k2 += 1
    # Each corner's successor: the next corner along the line it leaves by that arrives by
    # it, from sweeps along the rows (east 0, west 1) and along the columns (north 2, south 3).
    succ = np.empty(n, dtype=np.int64)
    _link_lines(np.arange(n1), second, ccame, cgo, 0, 1, succ)
    _link_lines(_by_column(cx[:n1], wl), second, ccame, cgo, 2, 3, succ)
    # Loops in the order of their smallest corner, each walked from it.
    pts = np.empty((n, 2), dtype=np.float64)
    sizes = np.empty(n, dtype=np.int64)
    seen = np.zeros(n, dtype=np.bool_)
    m = 0
    nl = 0
    for k in range(n):
        if seen[k]:
            continue
        j = k
        size = 0
        while not seen[j]:
            seen[j] = True
            pts[m, 0] = cx[j]
            pts[m, 1] = cy[j]
            m += 1
            size += 1
            j = succ[j]
        sizes[nl] = size
        nl += 1
    return pts, sizes[:nl].copy()


def outline_loops(jump: F32Array, came: I64Array, go: I64Array) -> tuple[F64Array, I64Array]:
    """The corners of the boundary of the safe cells (``jump >= 0`` in the padded jump field,
    see :func:`segments_clear_cells`), loop after loop (see
    ``planners.roadmap._outline_loops``): ``came``, ``go`` are the (16, 2) directions (0 east,
    1 west, 2 north, 3 south; -1 none) by which the outline arrives at and leaves each corner
    of a lattice point, by the 4-bit code of the unsafe cells around it.

    Corners are numbered in lattice order (row by row), the second corner of each point that
    has two after all the first ones; loops come in the order of their smallest corner,
    each walked from it along the successors.
    """
    pts, sizes = _outline_loops(
        np.ascontiguousarray(jump, dtype=np.float32),
        np.ascontiguousarray(came, dtype=np.int64),
        np.ascontiguousarray(go, dtype=np.int64),
    )
    return pts, sizes


@_kernel
def _chord_sides(
    pts: F64Array,
    loop_of: I64Array,
    sizes: I64Array,
    first: I64Array,
    pos: I64Array,
    node: F64Array,
    a: I64Array,
    b: I64Array,
    terminals: F64Array,
    jump: F32Array,
    out: BoolArray,
) -> None:  # pragma: no cover - compiled
    n = a.shape[0]
    bp = np.empty((n, 2), dtype=np.float64)
    bq = np.empty((n, 2), dtype=np.float64)
    bat = np.empty(n, dtype=np.int64)
    bok = np.empty(n, dtype=np.bool_)
    blen = np.empty(n, dtype=np.float64)
    nb = 0
    for k in range(n):
        ia = a[k]
        ib = b[k]
        lp = loop_of[ia]
        m = sizes[lp]
        inner = (pos[ib] - pos[ia] - 1) % m
        chx = pts[ib, 0] - pts[ia, 0]
        chy = pts[ib, 1] - pts[ia, 1]
        norm = max(math.hypot(chx, chy), 1e-12)
        dmin = math.inf
        x0 = min(pts[ia, 0], pts[ib, 0])
        y0 = min(pts[ia, 1], pts[ib, 1])
        x1 = max(pts[ia, 0], pts[ib, 0])
        y1 = max(pts[ia, 1], pts[ib, 1])
        for s in range(inner):
            at = first[lp] + (pos[ia] + 1 + s) % m
            qx = pts[at, 0]
            qy = pts[at, 1]
            depth = -(chx * (qy - pts[ia, 1]) - chy * (qx - pts[ia, 0])) / norm
            dmin = min(dmin, depth)
            x0 = min(x0, qx)
            y0 = min(y0, qy)
            x1 = max(x1, qx)
            y1 = max(y1, qy)
        ok = dmin >= -1e-9
        if ok and _box_holds(terminals, x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0):
            ok = False
        out[k] = ok
        if ok:
            bp[nb, 0] = node[ia, 0]
            bp[nb, 1] = node[ia, 1]
            bq[nb, 0] = node[ib, 0]
            bq[nb, 1] = node[ib, 1]
            bat[nb] = k
            nb += 1
    if nb:
        _segments_clear(jump, bp[:nb], bq[:nb], bok[:nb], blen[:nb])
        for r in range(nb):
            out[bat[r]] = bok[r]


def chord_sides(
    pts: F64Array,
    loop_of: I64Array,
    sizes: I64Array,
    first: I64Array,
    pos: I64Array,
    node: F64Array,
    a: I64Array,
    b: I64Array,
    terminals: F64Array,
    jump: F32Array,
) -> BoolArray:
    """Whether the chord between outline corners ``a[k]`` and ``b[k]`` (of one loop; the
    outline as for :func:`peel_staircase`) keeps the outline between them on its unsafe side,
    has no terminal within a cell of that stretch's bounding box and is clear between the
    corners' nodes (see ``planners.roadmap._chord_side``)."""
    out = np.zeros(a.shape[0], dtype=np.bool_)
    if a.shape[0]:
        _chord_sides(
            np.ascontiguousarray(pts, dtype=np.float64),
            np.ascontiguousarray(loop_of, dtype=np.int64),
            np.ascontiguousarray(sizes, dtype=np.int64),
            np.ascontiguousarray(first, dtype=np.int64),
            np.ascontiguousarray(pos, dtype=np.int64),
            np.ascontiguousarray(node, dtype=np.float64),
            np.ascontiguousarray(a, dtype=np.int64),
            np.ascontiguousarray(b, dtype=np.int64),
            _by_x(terminals),
            np.ascontiguousarray(jump, dtype=np.float32),
            out,
        )
    return out


# --------------------------------------------------------------------------- grid passes


@_kernel
def _jump_field(
    d: F64Array, safety: float, offset: float, scale: float, out: F32Array
) -> int:  # pragma: no cover - compiled
    h, w = d.shape
    sc = np.float32(scale)
    safe = 0
    for iy in range(h):
        for ix in range(w):
            v = d[iy, ix]
            safe += v >= safety
            if v < safety:
                out[iy + 1, ix + 1] = -1.0
            else:
                j = np.float32(v - offset) * sc
                out[iy + 1, ix + 1] = j if (j >= 0 or j != j) else np.float32(0.0)
    return safe


def jump_field(distance: F64Array, safety: float, offset: float, scale: float) -> tuple[F32Array, int]:
    """The padded jump field: ``(H + 2, W + 2)`` float32, ``-1`` on the border and where
    ``distance < safety``, else ``max(float32(distance - offset) * float32(scale), 0)``; and
    how many cells have ``distance >= safety`` (those where it is not negative or NaN)."""
    d = np.ascontiguousarray(distance, dtype=np.float64)
    out = np.full((d.shape[0] + 2, d.shape[1] + 2), -1.0, dtype=np.float32)
    safe = _jump_field(d, float(safety), float(offset), float(scale), out)
    return out, int(safe)


@_kernel
def _ridge_points(
    d: F64Array, lo: float, hi: float, reach: int, drops: F64Array, block: int
) -> F64Array:  # pragma: no cover - compiled
    h, w = d.shape
    bw = w // block + 1
    nblocks = (h // block + 1) * bw
    best = np.full(nblocks, -math.inf)
    best_at = np.full(nblocks, -1, dtype=np.int64)
    for iy in range(h):
        for ix in range(w):
            c = d[iy, ix]
            if not (c >= lo and c < hi):
                continue
            ridge = False
            for o in range(4):
                ox = 1 if o != 1 else 0
                oy = 0 if o == 0 else (1 if o != 3 else -1)
                ax = ix + reach * ox
                ay = iy + reach * oy
                bx = ix - reach * ox
                by = iy - reach * oy
                va = d[ay, ax] if 0 <= ax < w and 0 <= ay < h else 0.0
                vb = d[by, bx] if 0 <= bx < w and 0 <= by < h else 0.0
                if c - va >= drops[o] and c - vb >= drops[o]:
                    ridge = True
                    break
            if not ridge:
                continue
            cell = (iy // block) * bw + ix // block
            if c > best[cell]:
                best[cell] = c
                best_at[cell] = iy * w + ix
    k = 0
    for cell in range(nblocks):
        if best_at[cell] >= 0:
            k += 1
    out = np.empty((k, 2), dtype=np.float64)
    k = 0
    for cell in range(nblocks):
        if best_at[cell] >= 0:
            out[k, 0] = best_at[cell] % w + 0.5
            out[k, 1] = best_at[cell] // w + 0.5
            k += 1
    return out


def ridge_points(
    distance: F64Array, lo: float, hi: float, reach: int, drops: F64Array, block: int
) -> F64Array:
    """Centres of the cells with ``lo <= distance < hi`` that stand at least ``drops[o]``
    above both cells ``reach`` cells away along one of the offsets ``(1, 0), (0, 1), (1,
    1), (1, -1)`` (beyond the grid: 0), the one of most distance per ``block`` x ``block``
    cells (the first in row-major order of equal ones), block by block in row-major order
    (see ``planners.roadmap._gap_points``)."""
    out: F64Array = _ridge_points(
        np.ascontiguousarray(distance, dtype=np.float64),
        float(lo),
        float(hi),
        int(reach),
        np.ascontiguousarray(drops, dtype=np.float64),
        int(block),
    )
    return out


# --------------------------------------------------------------------------- iso-lines


@_kernel
def _fraction(a: float, b: float, level: float) -> float:  # pragma: no cover - compiled
    """Where between samples ``a`` and ``b`` the field crosses ``level`` (0 where equal)."""
    if b == a:
        return 0.0
    return (level - a) / (b - a)


@_kernel
def _iso_loops(image: F64Array, level: float) -> tuple[bool, F64Array, I64Array]:  # pragma: no cover
    h, w = image.shape
    for r in range(h):
        for c in range(w):
            v = image[r, c]
            if v == level or v != v:  # a sample on the level (or NaN): not handled here
                return False, np.empty((0, 2), dtype=np.float64), np.empty(0, dtype=np.int64)
    # Points on grid edges: horizontal edge (r, c) - (r, c + 1) is r * w + c, vertical edge
    # (r, c) - (r + 1, c) is h * w + r * w + c. Each crossing edge lies between two squares
    # (the border is constant), so every point has one segment in and one out.
    succ = np.empty(2 * h * w, dtype=np.int64)
    order = np.empty(2 * h * w, dtype=np.int64)  # when the segment leaving each point came
    starts = np.empty(2 * h * w, dtype=np.int64)
    n = 0
    hw = h * w
    for r0 in range(h - 1):
        for c0 in range(w - 1):
            ul = image[r0, c0]
            ur = image[r0, c0 + 1]
            ll = image[r0 + 1, c0]
            lr = image[r0 + 1, c0 + 1]
            case = (ul > level) + 2 * (ur > level) + 4 * (ll > level) + 8 * (lr > level)
            if case == 0 or case == 15:
                continue
            top = r0 * w + c0
            bottom = (r0 + 1) * w + c0
            left = hw + r0 * w + c0
            right = hw + r0 * w + c0 + 1
            # Segments (from, to) with the low side on the left; saddles joined at the low side.
            a0 = -1
            b0 = -1
            a1 = -1
            b1 = -1
            if case == 1:
                a0, b0 = top, left
            elif case == 2:
                a0, b0 = right, top
            elif case == 3:
                a0, b0 = right, left
            elif case == 4:
                a0, b0 = left, bottom
            elif case == 5:
                a0, b0 = top, bottom
            elif case == 6:
                a0, b0, a1, b1 = right, top, left, bottom
            elif case == 7:
                a0, b0 = right, bottom
            elif case == 8:
                a0, b0 = bottom, right
            elif case == 9:
                a0, b0, a1, b1 = top, left, bottom, right
            elif case == 10:
                a0, b0 = bottom, top
            elif case == 11:
                a0, b0 = bottom, left
            elif case == 12:
                a0, b0 = left, right
            elif case == 13:
                a0, b0 = top, right
            else:
                a0, b0 = left, top
            succ[a0] = b0
            order[a0] = n
            starts[n] = a0
            n += 1
            if a1 >= 0:
                succ[a1] = b1
                order[a1] = n
                starts[n] = a1
                n += 1
    # Loops in the order of their first segment, each from where its last segment ends.
    seen = np.zeros(n, dtype=np.bool_)
    rc = np.empty((n, 2), dtype=np.float64)
    sizes = np.empty(n, dtype=np.int64)
    m = 0
    nl = 0
    for k in range(n):
        if seen[k]:
            continue
        p = starts[k]
        last = k
        while True:
            seen[order[p]] = True
            last = max(last, order[p])
            p = succ[p]
            if p == starts[k]:
                break
        p = succ[starts[last]]
        size = 0
        while True:
            if p < hw:
                r = p // w
                c = p % w
                rc[m, 0] = r
                rc[m, 1] = c + _fraction(image[r, c], image[r, c + 1], level)
                on_vertex = rc[m, 1] == c or rc[m, 1] == c + 1
            else:
                r = (p - hw) // w
                c = (p - hw) % w
                rc[m, 0] = r + _fraction(image[r, c], image[r + 1, c], level)
                rc[m, 1] = c
                on_vertex = rc[m, 0] == r or rc[m, 0] == r + 1
            if on_vertex:  # rounded onto a sample: points of other edges may coincide there
                return False, np.empty((0, 2), dtype=np.float64), np.empty(0, dtype=np.int64)
            m += 1
            size += 1
            p = succ[p]
            if p == succ[starts[last]]:
                break
        sizes[nl] = size
        nl += 1
    return True, rc[:m].copy(), sizes[:nl].copy()


def iso_loops(image: F64Array, level: float) -> tuple[bool, F64Array, I64Array]:
    """Closed iso-lines at ``level`` of ``image`` (marching squares, the low side on the left
    walking from tail to head, saddles joined on the low side), for an image whose border
    samples are all on one side of ``level``.

    Returns ``(done, points (row, col), loop sizes)``: loops in the order in which a
    row-major sweep of the squares first meets them, each starting where the sweep last
    added to it, not repeating its first point. ``done`` is False (and nothing is returned)
    where a sample equals ``level`` or is NaN, or a crossing rounds onto a sample (where
    crossings of different edges may coincide): those are left to a general tracer.
    """
    done, rc, sizes = _iso_loops(np.ascontiguousarray(image, dtype=np.float64), float(level))
    return bool(done), rc, sizes


@_kernel
def _simplified_turns(pts: F64Array, sizes: I64Array, tol: float) -> I64Array:  # pragma: no cover - compiled
    c = pts.shape[0]
    keep = np.zeros(c + sizes.shape[0], dtype=np.bool_)
    stack = np.empty((2 * (int(sizes.max()) + 2), 2), dtype=np.int64)
    out = np.empty((c, 3), dtype=np.int64)  # (vertex, previous, next) corner indices
    nout = 0
    s = 0
    kept = np.empty(int(sizes.max()) + 1, dtype=np.int64)
    for lp in range(sizes.shape[0]):
        n = sizes[lp]
        # The loop once around, its first point again at local index n.
        x0 = pts[s, 0]
        y0 = pts[s, 1]
        far = 0
        far_d = -1.0
        for k in range(n + 1):
            kk = s + k % n
            d = math.hypot(pts[kk, 0] - x0, pts[kk, 1] - y0)
            if d > far_d:
                far_d = d
                far = k
        lk = keep[s + lp : s + lp + n + 1]  # local flags 0..n
        lk[:] = False
        lk[0] = True
        lk[far] = True
        top = 0
        stack[top, 0] = 0
        stack[top, 1] = far
        top += 1
        stack[top, 0] = far
        stack[top, 1] = n
        top += 1
        while top > 0:
            top -= 1
            a = stack[top, 0]
            b = stack[top, 1]
            if b - a < 2:
                continue
            ia = s + a % n
            ib = s + b % n
            chx = pts[ib, 0] - pts[ia, 0]
            chy = pts[ib, 1] - pts[ia, 1]
            norm = math.hypot(chx, chy)
            worst = -math.inf
            at = -1
            for k in range(a + 1, b):
                ik = s + k
                rx = pts[ik, 0] - pts[ia, 0]
                ry = pts[ik, 1] - pts[ia, 1]
                dist = abs(chx * ry - chy * rx) / norm if norm > 0 else math.hypot(rx, ry)
                if dist > worst:
                    worst = dist
                    at = k
            if worst > tol:
                lk[at] = True
                stack[top, 0] = a
                stack[top, 1] = at
                top += 1
                stack[top, 0] = at
                stack[top, 1] = b
                top += 1
        m = 0
        for k in range(n):
            if lk[k]:
                kept[m] = s + k
                m += 1
        if m >= 3:
            for j in range(m):
                v = kept[j]
                p = kept[j - 1] if j > 0 else kept[m - 1]
                q = kept[j + 1] if j < m - 1 else kept[0]
                turn = (pts[v, 0] - pts[p, 0]) * (pts[q, 1] - pts[v, 1]) - (pts[v, 1] - pts[p, 1]) * (
                    pts[q, 0] - pts[v, 0]
                )
                if turn < 0:
                    out[nout, 0] = v
                    out[nout, 1] = p
                    out[nout, 2] = q
                    nout += 1
        s += n
    return out[:nout]


def simplified_turns(pts: F64Array, sizes: I64Array, tol: float) -> I64Array:
    """Douglas-Peucker simplification of closed loops (``pts`` loop after loop, ``sizes``) to
    within ``tol``, each split first at its first point and the first point farthest from it;
    returns ``(vertex, previous, next)`` point indices of the simplified loops' right turns
    (loops of at least three vertices), loop after loop (see
    ``planners.roadmap._convex_vertices``)."""
    if pts.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.int64)
    out: I64Array = _simplified_turns(
        np.ascontiguousarray(pts, dtype=np.float64), np.ascontiguousarray(sizes, dtype=np.int64), float(tol)
    )
    return out


@_kernel
def _bucket_members(
    bucket: I64Array, nb: int, use: BoolArray
) -> tuple[I64Array, I64Array]:  # pragma: no cover - compiled
    """The nodes with ``use`` grouped by ``bucket`` (``nb`` buckets), ascending within each:
    ``(start, member)``, bucket ``c`` holding ``member[start[c]:start[c + 1]]``."""
    start = np.zeros(nb + 1, dtype=np.int64)
    for b in range(bucket.shape[0]):
        if use[b]:
            start[bucket[b] + 1] += 1
    for c in range(nb):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    member = np.empty(max(1, start[nb]), dtype=np.int64)
    for b in range(bucket.shape[0]):
        if use[b]:
            member[fill[bucket[b]]] = b
            fill[bucket[b]] += 1
    return start, member


@_kernel
def _corner_pairs(
    x: F64Array,
    y: F64Array,
    pxr: F64Array,
    pyr: F64Array,
    qxr: F64Array,
    qyr: F64Array,
    base: BoolArray,
    optional: BoolArray,
    reach: float,
) -> I64Array:  # pragma: no cover - compiled
    n = x.shape[0]
    reach2 = reach * reach
    # Room for every pair: only the pages written are ever touched.
    out = np.empty((n * (n - 1) // 2 + 1, 2), dtype=np.int64)
    k = 0
    usable = np.zeros(n, dtype=np.bool_)
    last_base = 0
    first_opt = n
    for b in range(n):
        usable[b] = base[b] or optional[b]
        if base[b]:
            last_base = b + 1
        if optional[b]:
            first_opt = min(first_opt, b)
    # Buckets of the usable nodes, ``reach`` wide, for the pairs of an optional node with a
    # later one.
    x0 = 0.0
    y0 = 0.0
    x1 = 0.0
    y1 = 0.0
    for b in range(n):
        if usable[b]:
            x0 = min(x0, x[b])
            y0 = min(y0, y[b])
            x1 = max(x1, x[b])
            y1 = max(y1, y[b])
    extent = max(x1 - x0, y1 - y0) + 1.0
    size = min(max(reach, extent / 512.0), extent)  # at least reach: the 3 x 3 buckets around hold it
    bw = int((x1 - x0) / size) + 1
    bh = int((y1 - y0) / size) + 1
    bucket = np.full(n, -1, dtype=np.int64)
    for b in range(n):
        if usable[b]:
            bucket[b] = int((y[b] - y0) / size) * bw + int((x[b] - x0) / size)
    start, member = _bucket_members(bucket, bw * bh, usable)
    words = np.zeros(n // 8 + 1, dtype=np.uint64)
    row = words.view(np.uint8)
    for a in range(n):
        if not usable[a]:
            continue
        xa = x[a]
        ya = y[a]
        pxa = pxr[a]
        pya = pyr[a]
        qxa = qxr[a]
        qya = qyr[a]
        hi = a + 1
        if base[a]:
            # Every base node after a, then every optional one within reach, each over views
            # of a contiguous range (loops the compiler vectorises).
            _tangent_row(
                x[a + 1 : last_base],
                y[a + 1 : last_base],
                pxr[a + 1 : last_base],
                pyr[a + 1 : last_base],
                qxr[a + 1 : last_base],
                qyr[a + 1 : last_base],
                base[a + 1 : last_base],
                xa,
                ya,
                pxa,
                pya,
                qxa,
                qya,
                math.inf,
                row[a + 1 : last_base],
            )
            lo = max(a + 1, first_opt)
            _tangent_row(
                x[lo:],
                y[lo:],
                pxr[lo:],
                pyr[lo:],
                qxr[lo:],
                qyr[lo:],
                optional[lo:],
                xa,
                ya,
                pxa,
                pya,
                qxa,
                qya,
                reach2,
                row[lo:],
            )
            hi = n
        else:
            # An optional node: every later usable one within reach, from the buckets around
            # it, each walked down to a.
            ca = bucket[a] % bw
            ra = bucket[a] // bw
            for rr in range(max(ra - 1, 0), min(ra + 2, bh)):
                for cc in range(max(ca - 1, 0), min(ca + 2, bw)):
                    c = rr * bw + cc
                    for at in range(start[c + 1] - 1, start[c] - 1, -1):
                        b = member[at]
                        if b <= a:
                            break
                        dx = x[b] - xa
                        dy = y[b] - ya
                        near = dx * dx + dy * dy <= reach2
                        ta = (dx * pya - dy * pxa) * (dx * qya - dy * qxa) >= 0.0
                        tb = (dx * pyr[b] - dy * pxr[b]) * (dx * qyr[b] - dy * qxr[b]) >= 0.0
                        ok = near & ta & tb
                        row[b] |= ok
                        hi = max(hi, (b + 1) * ok)
        k = _collect_row(row, words, a, a + 1, hi, out, k)
    return out[:k].copy()


@_kernel
def _collect_row(
    row: npt.NDArray[np.uint8], words: npt.NDArray[np.uint64], a: int, lo: int, hi: int, out: I64Array, k: int
) -> int:  # pragma: no cover - compiled
    """Appends ``(a, b)`` to ``out`` from ``k`` on for every ``b`` in ``[lo, hi)`` with
    ``row[b]`` set, clearing it; returns the new count. ``words`` views ``row`` eight entries
    at a time, so the long runs of unset entries are passed over a word at once."""
    b = lo
    while b < hi:
        if b % 8 == 0 and b + 8 <= hi and words[b // 8] == 0:
            b += 8
            continue
        if row[b]:
            out[k, 0] = a
            out[k, 1] = b
            k += 1
            row[b] = 0
        b += 1
    return k


def corner_pairs(
    nodes: F64Array, prev: F64Array, nxt: F64Array, base: BoolArray, optional: BoolArray, reach: float
) -> I64Array:
    """Pairs ``(a, b)``, ``a < b`` in row-major order, of nodes (``(N, 2)``, their sides' far
    ends ``prev``, ``nxt``, NaN for any direction) whose segment is tangent at both ends (the
    segment from ``v`` towards ``w`` is tangent at ``v`` when ``(d x p) * (d x q) >= 0`` for
    ``d = w - v`` and ``p``, ``q`` the ends relative to ``v``): any two ``base`` nodes, and an
    ``optional`` node with a base or optional one at most ``reach`` apart (``dx * dx + dy * dy
    <= reach * reach``; ``inf``: any distance)."""
    x = np.ascontiguousarray(nodes[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(nodes[:, 1], dtype=np.float64)
    pxr, pyr = np.nan_to_num(prev[:, 0] - x), np.nan_to_num(prev[:, 1] - y)
    qxr, qyr = np.nan_to_num(nxt[:, 0] - x), np.nan_to_num(nxt[:, 1] - y)
    out: I64Array = _corner_pairs(
        x,
        y,
        np.ascontiguousarray(pxr),
        np.ascontiguousarray(pyr),
        np.ascontiguousarray(qxr),
        np.ascontiguousarray(qyr),
        np.ascontiguousarray(base, dtype=np.bool_),
        np.ascontiguousarray(optional, dtype=np.bool_),
        float(reach),
    )
    return out


# --------------------------------------------------------------------------- components


@_kernel
def _component_labels(n: int, a: I64Array, b: I64Array) -> I64Array:  # pragma: no cover - compiled
    parent = np.arange(n, dtype=np.int64)
    for k in range(a.shape[0]):
        # Union by the smaller root, halving paths on the way.
        x = a[k]
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        y = b[k]
        while parent[y] != y:
            parent[y] = parent[parent[y]]
            y = parent[y]
        if x < y:
            parent[y] = x
        elif y < x:
            parent[x] = y
    labels = np.empty(n, dtype=np.int64)
    count = 0
    for v in range(n):
        r = v
        while parent[r] != r:
            r = parent[r]
        parent[v] = r
        if r == v:
            labels[v] = count
            count += 1
        else:
            labels[v] = labels[r]
    return labels


def component_labels(n: int, a: I64Array, b: I64Array) -> I64Array:
    """Connected components of the undirected graph of ``n`` nodes and edges ``a[k] - b[k]``,
    numbered in the order of their smallest node (as ``scipy.sparse.csgraph`` numbers them)."""
    out: I64Array = _component_labels(
        int(n), np.ascontiguousarray(a, dtype=np.int64), np.ascontiguousarray(b, dtype=np.int64)
    )
    return out
