"""Compiled geometry kernels against the vectorised numpy routines they replace.

Each kernel must give exactly the same answers: the references below are the roadmap's
numpy code (the segment check is still :func:`planners.roadmap._check_segments_numpy`),
run on random grids, random segments (along grid lines, through cell corners, a hair
off them) and the paper maps when they are there.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from planners import compiled_geometry as cg
from planners import roadmap as rm
from planners.grid import SemanticGrid, make_grid

from .conftest import CLASSES, OBSTACLE, ROUGH

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "paper"


def blob_grid(seed: int, h: int = 90, w: int = 120, res: float = 0.05) -> SemanticGrid:
    """Random discs and boxes of obstacle and rough ground."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((h, w), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(rng.integers(4, 14)):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1, 9)
        labels[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = OBSTACLE
    for _ in range(rng.integers(2, 8)):
        x0, y0 = rng.integers(0, w - 2), rng.integers(0, h - 2)
        labels[y0 : y0 + rng.integers(1, 12), x0 : x0 + rng.integers(1, 12)] = OBSTACLE
    for _ in range(3):
        x0, y0 = rng.integers(0, w - 2), rng.integers(0, h - 2)
        box = labels[y0 : y0 + rng.integers(3, 20), x0 : x0 + rng.integers(3, 20)]
        box[box == 0] = ROUGH
    return make_grid(labels, CLASSES, resolution=res, source=f"blobs-{seed}")


GRIDS = [blob_grid(seed) for seed in range(4)]
SAFETY = 0.2


def random_segments(grid: SemanticGrid, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Segments of every sort: anywhere, between lattice points (along grid lines, through
    corners), diagonal ones through corners, a hair off them, between cell centres."""
    w, h = grid.width, grid.height
    k = n // 5
    p1 = rng.uniform([-2, -2], [w + 2, h + 2], (k, 2))
    q1 = p1 + rng.normal(0, rng.choice([2.0, 20.0, 200.0], k)[:, None], (k, 2))
    p2 = rng.integers(0, [w + 1, h + 1], (k, 2)).astype(np.float64)
    d2 = rng.integers(-30, 31, (k, 2))
    d2[rng.random(k) < 0.3, 0] = 0
    d2[rng.random(k) < 0.3, 1] = 0
    q2 = np.clip(p2 + d2, 0, [w, h]).astype(np.float64)
    hair = np.array([0.0, 1e-6, -1e-6, 5e-7, 2e-6, 0.5])
    p3 = rng.integers(0, [w + 1, h + 1], (k, 2)) + rng.choice(hair, (k, 2))
    step = rng.integers(-25, 26, k)
    q3 = p3 + np.stack([step, rng.choice([-1, 1], k) * step], axis=1) + rng.choice(hair[:4], (k, 2))
    safe = np.argwhere(grid.distance >= SAFETY)[:, ::-1].astype(np.float64)
    offs = np.array([0.5, 0.02, 0.98, 0.0, 1.0])
    p4 = safe[rng.integers(0, len(safe), k)] + rng.choice(offs, (k, 2))
    q4 = safe[rng.integers(0, len(safe), k)] + rng.choice(offs, (k, 2))
    m = n - 4 * k
    p5 = safe[rng.integers(0, len(safe), m)] + 0.5
    q5 = p5 + np.round(rng.normal(0, 6, (m, 2)))
    q5[: m // 10] = p5[: m // 10]  # zero length
    return np.concatenate([p1, p2, p3, p4, p5]), np.concatenate([q1, q2, q3, q4, q5])


def make_field_numpy(grid: SemanticGrid, safety: float) -> np.ndarray:
    d = grid.distance
    h, w = d.shape
    padded = np.full((h + 2, w + 2), -1.0, dtype=np.float32)
    inner = padded[1:-1, 1:-1]
    np.subtract(d, safety + (rm._SQRT2 + rm._JUMP_SLACK) * grid.resolution, out=inner, casting="same_kind")
    inner *= np.float32(1.0 / grid.resolution)
    np.maximum(inner, 0.0, out=inner)
    inner[d < safety] = -1.0
    return padded


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_jump_field_matches_numpy(grid: SemanticGrid) -> None:
    for safety in (SAFETY, 0.1, 0.37):
        f = rm._make_field(grid, safety)
        assert np.array_equal(f.jump, make_field_numpy(grid, safety))
        assert f.jump.dtype == np.float32


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_segments_match_numpy(grid: SemanticGrid) -> None:
    rng = np.random.default_rng(grid.width + grid.height)
    f = rm._make_field(grid, SAFETY)
    p, q = random_segments(grid, rng, 25_000)
    want = rm._check_segments_numpy(f, p, q)
    got = cg.segments_clear_cells(f.jump, p, q)
    assert 0.05 < want.mean() < 0.95
    assert np.array_equal(got, want)
    # Batches of any size (the lockstep tracing stops early for few segments).
    for size in (1, 7, 300, 600):
        assert np.array_equal(cg.segments_clear_cells(f.jump, p[:size], q[:size]), want[:size])
    assert cg.segments_clear_cells(f.jump, p[:0], q[:0]).shape == (0,)


def test_segments_match_numpy_on_paper_maps() -> None:
    if not PAPER.is_dir():
        pytest.skip("paper maps are not here")
    from planners.maps import load_map

    for name, res in (("orchard", 0.025), ("cave", 0.3)):
        path = PAPER / f"{name}.pgm"
        if not path.exists():
            continue
        grid = load_map(str(path), resolution=res)
        f = rm._make_field(grid, 0.4)
        p, q = random_segments(grid, np.random.default_rng(7), 60_000)
        assert np.array_equal(cg.segments_clear_cells(f.jump, p, q), rm._check_segments_numpy(f, p, q))


# --------------------------------------------------------------------------- outlines


def outline_loops_numpy(safe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = safe.shape
    unsafe = np.ones((h + 2, w + 2), dtype=np.uint8)
    unsafe[1:-1, 1:-1] = ~safe
    code = unsafe[:-1, :-1] + (unsafe[:-1, 1:] << 1) + (unsafe[1:, :-1] << 2) + (unsafe[1:, 1:] << 3)
    came_lut, go_lut = rm._CORNER_TURNS
    at = np.flatnonzero(np.take(came_lut[:, 0] >= 0, code))
    yy, xx = np.divmod(at, w + 1)
    c = code.ravel()[at]
    two = came_lut[c, 1] >= 0
    y = np.concatenate([yy, yy[two]]).astype(np.int64)
    x = np.concatenate([xx, xx[two]]).astype(np.int64)
    came = np.concatenate([came_lut[c, 0], came_lut[c[two], 1]])
    go = np.concatenate([go_lut[c, 0], go_lut[c[two], 1]])
    n = y.size
    if n == 0:
        return np.zeros((0, 2), dtype=np.float64), np.zeros(0, dtype=np.intp)
    succ = np.empty(n, dtype=np.intp)
    span = int(max(h, w)) + 2
    for o_dir in range(4):
        mine = np.nonzero(go == o_dir)[0]
        there = np.nonzero(came == o_dir)[0]
        horizontal = o_dir < 2
        key_there = (y[there] * span + x[there]) if horizontal else (x[there] * span + y[there])
        order = np.argsort(key_there, kind="stable")
        sorted_keys = key_there[order]
        key_mine = (y[mine] * span + x[mine]) if horizontal else (x[mine] * span + y[mine])
        if o_dir in (0, 2):
            at = np.searchsorted(sorted_keys, key_mine, side="right")
        else:
            at = np.searchsorted(sorted_keys, key_mine, side="left") - 1
        succ[mine] = there[order[at]]
    loop, pos, _ = rm._cycles(succ)
    order = np.lexsort((pos, loop))
    pts = np.stack([x[order], y[order]], axis=1).astype(np.float64)
    _, sizes = np.unique(loop[order], return_counts=True)
    return pts, sizes.astype(np.intp)


def random_masks() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    masks = [rng.random(rng.integers(1, 30, 2)) < rng.uniform(0.2, 0.95) for _ in range(150)]
    masks += [g.distance >= SAFETY for g in GRIDS]
    masks += [np.ones((5, 7), dtype=bool), np.zeros((4, 4), dtype=bool), np.eye(6, dtype=bool)]
    return masks


def field_of(safe: np.ndarray) -> rm._Field:
    jump = np.full((safe.shape[0] + 2, safe.shape[1] + 2), -1.0, dtype=np.float32)
    jump[1:-1, 1:-1] = np.where(safe, 0.0, -1.0)
    return rm._Field(jump, jump.ravel(), safe.shape[1], safe.shape[0])


def test_outline_loops_match_numpy() -> None:
    for safe in random_masks():
        got = rm._outline_loops(field_of(safe))
        want = outline_loops_numpy(safe)
        assert np.array_equal(got[0], want[0])
        assert np.array_equal(got[1], want[1])


def between_depths_numpy(ol: rm._Outline, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
    pts, loop = ol.pts, ol.loop_of[a]
    m = ol.sizes[loop]
    inner = (ol.pos[b] - ol.pos[a] - 1) % m
    owner = np.repeat(np.arange(a.size, dtype=np.intp), inner)
    starts = np.cumsum(inner) - inner
    step = np.arange(owner.size, dtype=np.intp) - starts[owner]
    at = ol.first[loop[owner]] + (ol.pos[a[owner]] + 1 + step) % m[owner]
    chord = pts[b] - pts[a]
    norm = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-12)
    q = pts[at]
    rel = q - pts[a[owner]]
    ch = chord[owner]
    depth = -(ch[:, 0] * rel[:, 1] - ch[:, 1] * rel[:, 0]) / norm[owner]
    has = inner > 0
    deepest = np.full(a.size, -np.inf)
    shallowest = np.full(a.size, np.inf)
    box = np.concatenate([np.minimum(pts[a], pts[b]), np.maximum(pts[a], pts[b])], axis=1)
    if has.any():
        sh = starts[has]
        deepest[has] = np.maximum.reduceat(depth, sh)
        shallowest[has] = np.minimum.reduceat(depth, sh)
        box[has, 0] = np.minimum(box[has, 0], np.minimum.reduceat(q[:, 0], sh))
        box[has, 1] = np.minimum(box[has, 1], np.minimum.reduceat(q[:, 1], sh))
        box[has, 2] = np.maximum(box[has, 2], np.maximum.reduceat(q[:, 0], sh))
        box[has, 3] = np.maximum(box[has, 3], np.maximum.reduceat(q[:, 1], sh))
    return deepest, shallowest, box


def boxes_hold_points(box: np.ndarray, pts: np.ndarray, grow: float) -> np.ndarray:
    out = np.zeros(box.shape[0], dtype=bool)
    for k in range(box.shape[0]):
        x0, y0, x1, y1 = box[k]
        out[k] = bool(
            (
                (pts[:, 0] >= x0 - grow)
                & (pts[:, 0] <= x1 + grow)
                & (pts[:, 1] >= y0 - grow)
                & (pts[:, 1] <= y1 + grow)
            ).any()
        )
    return out


def staircase_hull_numpy(
    ol: rm._Outline,
    f: rm._Field,
    node: np.ndarray,
    convex: np.ndarray,
    terminals_u: np.ndarray,
    recess: float,
) -> np.ndarray:
    keep = convex.copy()
    dirty = convex.copy()
    for _ in range(rm._PEEL_ROUNDS):
        kept = np.nonzero(keep)[0]
        if kept.size < 4:
            break
        lk = ol.loop_of[kept]
        p_i, n_i = rm._chain_neighbours(kept, lk)
        look = np.nonzero(dirty[kept])[0]
        deepest = np.full(kept.size, np.inf)
        d_look, shallowest, box = between_depths_numpy(ol, kept[p_i[look]], kept[n_i[look]])
        deepest[look] = d_look
        cand = np.zeros(kept.size, dtype=bool)
        cand[look] = (d_look <= recess) & (shallowest >= -1e-9)
        cand &= (ol.sizes[lk] >= 4) & (np.bincount(lk, minlength=ol.sizes.size)[lk] >= 4)
        prev_first = cand[p_i] & (deepest[p_i] >= deepest)
        next_deeper = cand[n_i] & (deepest[n_i] > deepest)
        drop = cand & ~prev_first & ~next_deeper
        box_of = np.full(kept.size, -1, dtype=np.intp)
        box_of[look] = np.arange(look.size)
        if terminals_u.shape[0] and drop.any():
            drop[drop] = ~boxes_hold_points(box[box_of[drop]], terminals_u, 1.0)
        if drop.any():
            drop[drop] = rm._check_segments_numpy(f, node[kept[p_i[drop]]], node[kept[n_i[drop]]])
        if not drop.any():
            break
        keep[kept[drop]] = False
        dirty[:] = False
        dirty[kept[p_i[drop]]] = True
        dirty[kept[n_i[drop]]] = True
        dirty &= keep
    return keep


def chord_side_numpy(
    ol: rm._Outline, f: rm._Field, node: np.ndarray, a: np.ndarray, b: np.ndarray, terminals_u: np.ndarray
) -> np.ndarray:
    _, shallow, box = between_depths_numpy(ol, a, b)
    out = shallow >= -1e-9
    if terminals_u.shape[0] and out.any():
        out[out] = ~boxes_hold_points(box[out], terminals_u, 1.0)
    if out.any():
        out[out] = rm._check_segments_numpy(f, node[a[out]], node[b[out]])
    return out


def outline_of(f: rm._Field) -> tuple[rm._Outline, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pts, sizes = rm._outline_loops(f)
    loop_of = np.repeat(np.arange(sizes.size, dtype=np.intp), sizes)
    first = np.cumsum(sizes) - sizes
    pos = np.arange(pts.shape[0], dtype=np.intp) - first[loop_of]
    prev = first[loop_of] + (pos - 1) % sizes[loop_of]
    nxt = first[loop_of] + (pos + 1) % sizes[loop_of]
    convex = rm._cross(pts[prev], pts, pts[nxt]) < 0
    away = np.sign(pts - pts[prev]) + np.sign(pts - pts[nxt])
    node = pts + rm._CORNER_OFFSET * np.sign(away)
    return rm._Outline(pts, loop_of, sizes, first, pos), node, convex, prev, nxt


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_peeling_and_chords_match_numpy(grid: SemanticGrid) -> None:
    rng = np.random.default_rng(11)
    f = rm._make_field(grid, SAFETY)
    ol, node, convex, _, _ = outline_of(f)
    assert convex.sum() > 20
    for terminals in (np.zeros((0, 2)), rng.uniform(0, [grid.width, grid.height], (25, 2))):
        for recess in (math.inf, 2.0, 0.5):
            got = cg.peel_staircase(
                ol.pts,
                ol.loop_of,
                ol.sizes,
                ol.first,
                ol.pos,
                node,
                convex,
                terminals,
                recess,
                rm._PEEL_ROUNDS,
                f.jump,
            )
            want = staircase_hull_numpy(ol, f, node, convex, terminals, recess)
            assert np.array_equal(got, want)
        kept = np.nonzero(want)[0]
        p_i, n_i = rm._chain_neighbours(kept, ol.loop_of[kept])
        for a, b in ((kept[p_i], kept), (kept, kept[n_i]), (kept[p_i], kept[n_i])):
            got = rm._chord_side(ol, f, node, a, b, terminals)
            assert np.array_equal(got, chord_side_numpy(ol, f, node, a, b, terminals))


# --------------------------------------------------------------------------- iso-lines


def contours_skimage(sub: np.ndarray, level: float, stride: int, outside: float) -> list[np.ndarray]:
    from skimage.measure import find_contours

    o = stride // 2
    padded = np.pad(sub, 1, constant_values=outside)
    out = []
    for c in find_contours(padded, level, positive_orientation="low"):
        if c.shape[0] < 4 or not np.array_equal(c[0], c[-1]):
            continue
        xy = np.empty((c.shape[0] - 1, 2), dtype=np.float64)
        xy[:, 0] = (c[:-1, 1] - 1.0) * stride + o + 0.5
        xy[:, 1] = (c[:-1, 0] - 1.0) * stride + o + 0.5
        out.append(xy)
    return out


def convex_vertices_numpy(loops: list[np.ndarray], tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    empty = np.zeros((0, 2), dtype=np.float64)
    if not loops:
        return empty, empty, empty
    sizes = np.array([lp.shape[0] for lp in loops], dtype=np.intp)
    pts = np.concatenate([np.concatenate([lp, lp[:1]]) for lp in loops])
    first = np.cumsum(sizes + 1) - (sizes + 1)
    last = first + sizes
    loop_of = np.repeat(np.arange(sizes.size), sizes + 1)
    d0 = np.hypot(*(pts - pts[first[loop_of]]).T)
    far_d = np.full(sizes.size, -1.0)
    np.maximum.at(far_d, loop_of, d0)
    cand = np.nonzero(d0 >= far_d[loop_of])[0]
    far = np.full(sizes.size, -1, dtype=np.intp)
    far[loop_of[cand[::-1]]] = cand[::-1]
    keep = np.zeros(pts.shape[0], dtype=bool)
    keep[first] = keep[far] = True
    a = np.concatenate([first, far])
    b = np.concatenate([far, last])
    while True:
        live = b - a >= 2
        a, b = a[live], b[live]
        if a.size == 0:
            break
        cnt = b - a - 1
        seg = np.repeat(np.arange(a.size, dtype=np.intp), cnt)
        starts = np.cumsum(cnt) - cnt
        idx = a[seg] + 1 + np.arange(seg.size, dtype=np.intp) - starts[seg]
        pa, pb = pts[a[seg]], pts[b[seg]]
        chord = pb - pa
        norm = np.hypot(chord[:, 0], chord[:, 1])
        rel = pts[idx] - pa
        cross = np.abs(chord[:, 0] * rel[:, 1] - chord[:, 1] * rel[:, 0])
        dist = np.where(norm > 0, cross / np.where(norm > 0, norm, 1.0), np.hypot(rel[:, 0], rel[:, 1]))
        worst = np.maximum.reduceat(dist, starts)
        at = np.minimum.reduceat(np.where(dist >= worst[seg], idx, pts.shape[0]), starts)
        split = worst > tol
        keep[at[split]] = True
        a = np.concatenate([a[split], at[split]])
        b = np.concatenate([at[split], b[split]])
    keep[last] = False
    kept = np.nonzero(keep)[0]
    lk = loop_of[kept]
    head = np.r_[True, lk[1:] != lk[:-1]]
    tail = np.r_[lk[1:] != lk[:-1], True]
    pos = np.arange(kept.size)
    head_of = np.maximum.accumulate(np.where(head, pos, 0))
    tail_of = np.empty_like(pos)
    tail_of[head_of[tail]] = pos[tail]
    tail_of = tail_of[head_of]
    prev = np.where(head, tail_of, pos - 1)
    nxt = np.where(tail, head_of, pos + 1)
    v, p, q = pts[kept], pts[kept[prev]], pts[kept[nxt]]
    turn = (v[:, 0] - p[:, 0]) * (q[:, 1] - v[:, 1]) - (v[:, 1] - p[:, 1]) * (q[:, 0] - v[:, 0])
    ok = (turn < 0) & (np.bincount(lk, minlength=sizes.size)[lk] >= 3)
    return v[ok], p[ok], q[ok]


def sampled_fields() -> list[tuple[np.ndarray, float, int, float]]:
    rng = np.random.default_rng(5)
    out = []
    for k in range(120):
        sub = rng.random(rng.integers(2, 30, 2))
        if k % 3 == 0:
            sub = (sub < 0.5).astype(np.float64)
        level = 0.5 if k % 3 == 0 else float(rng.uniform(0.1, 0.9))
        out.append((sub, level, int(rng.integers(1, 4)), 0.0 if k % 2 else 1.0))
    for g in GRIDS:
        for stride in (1, 2, 3):
            o = stride // 2
            out.append((g.distance[o::stride, o::stride], 0.31, stride, 0.0))
    return out


def test_iso_loops_match_skimage() -> None:
    for sub, level, stride, outside in sampled_fields():
        got = rm._contours(sub, level, stride, outside)
        want = contours_skimage(sub, level, stride, outside)
        assert len(got) == len(want)
        assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    # A sample on the level, or NaN, is left to skimage's tracer.
    for bad in (0.5, np.nan):
        sub = np.array([[0.0, bad, 1.0], [1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
        assert not cg.iso_loops(np.pad(sub, 1), 0.5)[0]
        got = rm._contours(sub, 0.5, 1, 0.0)
        want = contours_skimage(sub, 0.5, 1, 0.0)
        assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


def test_simplified_turns_match_numpy() -> None:
    for sub, level, stride, outside in sampled_fields():
        loops = contours_skimage(sub, level, stride, outside)
        for tol in (0.0, 0.3, 1.0, 2.5):
            got = rm._convex_vertices(loops, tol)
            want = convex_vertices_numpy(loops, tol)
            assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


# --------------------------------------------------------------------------- grid passes and pairs


def gap_points_numpy(grid: SemanticGrid, safety: float, margin: float, block: int) -> np.ndarray:
    d = grid.distance
    h, w = d.shape
    r = math.ceil(margin) + 1
    padded = np.zeros((h + 2 * r, w + 2 * r), dtype=np.float64)
    padded[r:-r, r:-r] = d
    pw = w + 2 * r
    at = np.flatnonzero(((padded >= safety) & (padded < safety + margin * grid.resolution)).ravel())
    if at.size == 0:
        return np.zeros((0, 2), dtype=np.float64)
    flat = padded.ravel()
    c = flat[at]
    ridge = np.zeros(at.size, dtype=bool)
    for ox, oy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        drop = rm._GAP_SLOPE * r * math.hypot(ox, oy) * grid.resolution
        off = r * (oy * pw + ox)
        ridge |= (c - flat[at + off] >= drop) & (c - flat[at - off] >= drop)
    at, c = at[ridge], c[ridge]
    iy, ix = np.divmod(at, pw)
    iy, ix = iy - r, ix - r
    if iy.size == 0:
        return np.zeros((0, 2), dtype=np.float64)
    cell = (iy // block) * (w // block + 1) + ix // block
    order = np.lexsort((-c, cell))
    _, first = np.unique(cell[order], return_index=True)
    pick = order[first]
    return np.stack([ix[pick] + 0.5, iy[pick] + 0.5], axis=1).astype(np.float64)


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_gap_points_match_numpy(grid: SemanticGrid) -> None:
    for safety, margin, block in ((0.2, 6.0, 8), (0.1, 2.0, 3), (0.25, 12.0, 1), (0.05, 0.5, 5)):
        got = rm._gap_points(grid, safety, margin, block)
        assert np.array_equal(got, gap_points_numpy(grid, safety, margin, block))


def corner_pairs_numpy(
    nodes: np.ndarray,
    prev: np.ndarray,
    nxt: np.ndarray,
    base: np.ndarray,
    extra: np.ndarray,
    reach: float | None,
) -> np.ndarray:
    ids = np.nonzero(base)[0]
    x, y = nodes[ids, 0], nodes[ids, 1]
    pxr, pyr = np.nan_to_num(prev[ids, 0] - x), np.nan_to_num(prev[ids, 1] - y)
    qxr, qyr = np.nan_to_num(nxt[ids, 0] - x), np.nan_to_num(nxt[ids, 1] - y)
    dx = x[None, :] - x[:, None]
    dy = y[None, :] - y[:, None]
    tangent = (dx * pyr[:, None] - dy * pxr[:, None]) * (dx * qyr[:, None] - dy * qxr[:, None]) >= 0
    a, b = np.nonzero(np.triu(tangent & tangent.T, 1))
    cand = np.stack([ids[a], ids[b]], axis=1)
    opt = np.nonzero(extra)[0]
    if opt.size:
        every = np.nonzero(base | extra)[0]
        if reach is None:
            oi, ei = np.repeat(opt, every.size), np.tile(every, opt.size)
        else:
            m = cKDTree(nodes[opt]).sparse_distance_matrix(
                cKDTree(nodes[every]), reach, output_type="ndarray"
            )
            oi, ei = opt[np.asarray(m["i"], dtype=np.intp)], every[np.asarray(m["j"], dtype=np.intp)]
        once = (oi != ei) & (~extra[ei] | (oi < ei))
        i, j = np.minimum(oi[once], ei[once]), np.maximum(oi[once], ei[once])
        ok = rm._tangent_at_both(nodes, prev, nxt, i, j)
        cand = np.concatenate([cand, np.stack([i[ok], j[ok]], axis=1)])
        cand = cand[np.lexsort((cand[:, 1], cand[:, 0]))]
    return cand


def random_nodes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    # Corners on a half-cell lattice (ties in distance and direction), a few terminals.
    nodes = rng.integers(0, 120, (n, 2)) / 2.0 + rng.choice([0.0, 0.02], (n, 2))
    prev = nodes + rng.integers(-3, 4, (n, 2))
    nxt = nodes + rng.integers(-3, 4, (n, 2))
    prev[: n // 10] = np.nan
    nxt[: n // 10] = np.nan
    kind = rng.integers(0, 4, n)
    return nodes, prev, nxt, kind < 2, kind == 2


def test_corner_pairs_match_numpy() -> None:
    rng = np.random.default_rng(9)
    for k in range(12):
        nodes, prev, nxt, base, extra = random_nodes(rng, int(rng.integers(3, 300)))
        if k % 4 == 0:
            extra[:] = False
        for reach in (None, 5.0, 12.5, 0.5):
            got = cg.corner_pairs(nodes, prev, nxt, base, extra, math.inf if reach is None else reach)
            assert np.array_equal(got, corner_pairs_numpy(nodes, prev, nxt, base, extra, reach))


def redundant_numpy(
    n: int, cand: np.ndarray, length: np.ndarray, valid: np.ndarray, tol_of: np.ndarray, optional: np.ndarray
) -> np.ndarray:
    red = np.zeros(cand.shape[0], dtype=bool)
    vi = np.nonzero(valid)[0]
    a, b, ln = cand[vi, 0], cand[vi, 1], length[vi]
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    dl = np.concatenate([ln, ln])
    order = np.lexsort((dst, src))
    src, dst, dl = src[order], dst[order], dl[order]
    key = src.astype(np.int64) * n + dst
    deg = np.bincount(src, minlength=n)
    start = np.cumsum(deg) - deg
    swap = deg[a] > deg[b]
    u = np.where(swap, b, a)
    v = np.where(swap, a, b)
    cnt = deg[u]
    e = np.repeat(np.arange(vi.size, dtype=np.intp), cnt)
    off = np.arange(e.size, dtype=np.intp) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    at = start[u[e]] + off
    w, luw = dst[at], dl[at]
    q = w.astype(np.int64) * n + v[e]
    pos = np.minimum(np.searchsorted(key, q), key.size - 1)
    found = (key[pos] == q) & (w != v[e])
    lwv = np.where(found, dl[pos], np.inf)
    le = ln[e]
    ow = optional[w]
    usable = (ow == 0) | (ow == optional[a[e]]) | (ow == optional[b[e]])
    hit = found & usable & (luw < le) & (lwv < le) & (luw + lwv <= (1.0 + tol_of[vi[e]]) * le)
    red[vi[np.unique(e[hit])]] = True
    return red


def test_replaced_edges_match_numpy() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        n = int(rng.integers(3, 200))
        pts = rng.integers(0, 30, (n, 2)).astype(np.float64)  # collinear triples: exact ties
        i, j = np.triu_indices(n, 1)
        pick = rng.random(i.size) < rng.uniform(0.05, 0.6)
        cand = np.stack([i[pick], j[pick]], axis=1)
        length = np.hypot(*(pts[cand[:, 1]] - pts[cand[:, 0]]).T) * 0.05
        valid = rng.random(cand.shape[0]) < 0.8
        optional = rng.choice(np.array([0, 0, 1, 2], dtype=np.uint8), n)
        tol_of = np.where((optional[cand[:, 0]] > 0) | (optional[cand[:, 1]] > 0), 0.01, 1e-6)
        vi = np.nonzero(valid)[0]
        got = np.zeros(cand.shape[0], dtype=bool)
        got[vi] = cg.replaced_edges(
            n, cand[vi, 0], cand[vi, 1], length[vi], tol_of[vi], optional.astype(np.int64)
        )
        assert np.array_equal(got, redundant_numpy(n, cand, length, valid, tol_of, optional))


def test_component_labels_match_scipy() -> None:
    from scipy import sparse
    from scipy.sparse import csgraph

    rng = np.random.default_rng(2)
    for _ in range(100):
        n = int(rng.integers(1, 300))
        e = int(rng.integers(0, 2 * n))
        edges = rng.integers(0, n, (e, 2))
        g = sparse.csr_array((np.ones(e), (edges[:, 0], edges[:, 1])), shape=(n, n))
        _, want = csgraph.connected_components(g, directed=False)
        assert np.array_equal(cg.component_labels(n, edges[:, 0], edges[:, 1]), want)
