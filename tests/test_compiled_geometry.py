"""Compiled geometry kernels against the numpy routines the roadmap falls back to.

Each kernel must give exactly the same answers as the roadmap's numpy code (``_*_numpy``,
used where numba cannot run; the candidate pairs and replaced edges against numpy copies
below), on random grids, random segments (along grid lines, through cell corners, a hair
off them) and the paper maps when they are there; and whole roadmaps built either way are
the same.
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
from planners.jit import COMPILED

from .conftest import CLASSES, OBSTACLE, ROUGH

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "paper"

pytestmark = pytest.mark.skipif(not COMPILED, reason="numba cannot run here")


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


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_jump_field_matches_numpy(grid: SemanticGrid) -> None:
    for safety in (SAFETY, 0.1, 0.37):
        f = rm._make_field(grid, safety)
        assert np.array_equal(f.jump, rm._make_field_numpy(grid, safety).jump)
        assert f.jump.dtype == np.float32
        assert f.safe_cells == rm._make_field_numpy(grid, safety).safe_cells == np.count_nonzero(f.jump >= 0)


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_segments_match_numpy(grid: SemanticGrid) -> None:
    rng = np.random.default_rng(grid.width + grid.height)
    f = rm._make_field(grid, SAFETY)
    p, q = random_segments(grid, rng, 25_000)
    want = rm._check_segments_numpy(f, p, q)
    got = cg.segments_clear_cells(f.jump, p, q)
    assert 0.05 < want.mean() < 0.95
    assert np.array_equal(got, want)
    ok, span = cg.measured_segments_clear(f.jump, p, q)
    assert np.array_equal(ok, want)
    assert np.array_equal(span, np.hypot(q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]))
    # Batches of any size (the lockstep tracing stops early for few segments).
    for size in (1, 7, 300, 600):
        assert np.array_equal(cg.segments_clear_cells(f.jump, p[:size], q[:size]), want[:size])
    # Segments within the grid's box, whose cells the kernel does not clamp to the field.
    box = np.array([grid.width, grid.height])
    inside = ((p >= 0) & (p <= box) & (q >= 0) & (q <= box)).all(axis=1)
    assert inside.sum() > 1000
    got = cg.segments_clear_cells(f.jump, p[inside], q[inside])
    assert np.array_equal(got, rm._check_segments_numpy(f, p[inside], q[inside]))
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


def random_masks() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    masks = [rng.random(rng.integers(1, 30, 2)) < rng.uniform(0.2, 0.95) for _ in range(150)]
    masks += [g.distance >= SAFETY for g in GRIDS]
    masks += [np.ones((5, 7), dtype=bool), np.zeros((4, 4), dtype=bool), np.eye(6, dtype=bool)]
    return masks


def field_of(safe: np.ndarray) -> rm._Field:
    jump = np.full((safe.shape[0] + 2, safe.shape[1] + 2), -1.0, dtype=np.float32)
    jump[1:-1, 1:-1] = np.where(safe, 0.0, -1.0)
    return rm._Field(jump, jump.ravel(), safe.shape[1], safe.shape[0], int(safe.sum()))


def test_outline_loops_match_numpy() -> None:
    for safe in random_masks():
        got = rm._outline_loops(field_of(safe))
        want = rm._outline_loops_numpy(safe)
        assert np.array_equal(got[0], want[0])
        assert np.array_equal(got[1], want[1])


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
            want = rm._staircase_hull_numpy(ol, f, node, convex, terminals, recess)
            assert np.array_equal(got, want)
        kept = np.nonzero(want)[0]
        p_i, n_i = rm._chain_neighbours(kept, ol.loop_of[kept])
        for a, b in ((kept[p_i], kept), (kept, kept[n_i]), (kept[p_i], kept[n_i])):
            got = rm._chord_side(ol, f, node, a, b, terminals)
            assert np.array_equal(got, rm._chord_side_numpy(ol, f, node, a, b, terminals))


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
            # 0.35: seven cells, where crossings round onto samples of the distance field
            out.extend((g.distance[o::stride, o::stride], level, stride, 0.0) for level in (0.31, 0.35))
    return out


def as_loops(loops: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A list of loops as ``rm._contours`` gives them: all points, and each loop's count."""
    pts = np.concatenate(loops) if loops else np.zeros((0, 2))
    return pts, np.array([lp.shape[0] for lp in loops], dtype=np.intp)


def test_iso_loops_match_skimage() -> None:
    for sub, level, stride, outside in sampled_fields():
        got = rm._contours(sub, level, stride, outside)
        want = as_loops(contours_skimage(sub, level, stride, outside))
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    # A sample on the level, or NaN, is left to skimage's tracer.
    for bad in (0.5, np.nan):
        sub = np.array([[0.0, bad, 1.0], [1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
        assert not cg.iso_loops(np.pad(sub, 1), 0.5)[0]
        got = rm._contours(sub, 0.5, 1, 0.0)
        want = as_loops(contours_skimage(sub, 0.5, 1, 0.0))
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_simplified_turns_match_numpy() -> None:
    for sub, level, stride, outside in sampled_fields():
        loops = as_loops(contours_skimage(sub, level, stride, outside))
        for tol in (0.0, 0.3, 1.0, 2.5):
            got = rm._convex_vertices(loops, tol)
            want = rm._convex_vertices_numpy(loops, tol)
            assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


# --------------------------------------------------------------------------- grid passes and pairs


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.source)
def test_gap_points_match_numpy(grid: SemanticGrid) -> None:
    for safety, margin, block in ((0.2, 6.0, 8), (0.1, 2.0, 3), (0.25, 12.0, 1), (0.05, 0.5, 5)):
        got = rm._gap_points(grid, safety, margin, block)
        assert np.array_equal(got, rm._ridges_numpy(grid.distance, grid.resolution, safety, margin, block))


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


def test_replaced_edges_match_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled search for replaced edges against the roadmap's own numpy routine."""
    rng = np.random.default_rng(4)
    params = rm.RoadmapParams(safety_distance=0.3)  # tolerances 1e-6, 0.01 with an optional end
    for _ in range(20):
        n = int(rng.integers(3, 200))
        pts = rng.integers(0, 30, (n, 2)).astype(np.float64)  # collinear triples: exact ties
        i, j = np.triu_indices(n, 1)
        pick = rng.random(i.size) < rng.uniform(0.05, 0.6)
        cand = np.stack([i[pick], j[pick]], axis=1)
        length = np.hypot(*(pts[cand[:, 1]] - pts[cand[:, 0]]).T) * 0.05
        valid = rng.random(cand.shape[0]) < 0.8
        optional = rng.choice(np.array([0, 0, 1, 2], dtype=np.uint8), n)
        monkeypatch.setattr(rm, "COMPILED", True)
        got = rm._redundant(n, cand, length, valid, params, optional)
        monkeypatch.setattr(rm, "COMPILED", False)
        assert np.array_equal(got, rm._redundant(n, cand, length, valid, params, optional))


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


@pytest.mark.parametrize("grid", GRIDS[:2], ids=lambda g: g.source)
def test_roadmaps_built_either_way_are_the_same(grid: SemanticGrid, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    safe = np.argwhere(grid.distance >= 0.15)[:, ::-1]
    cells = safe[rng.choice(len(safe), 12, replace=False)] + 0.5
    terminals = np.asarray(grid.origin) + cells * grid.resolution
    params = rm.RoadmapParams(safety_distance=0.15, clearance_rings=(0.1,))
    built = rm.build_roadmap(grid, terminals, params, anchors=(0, 1))
    monkeypatch.setattr(rm, "COMPILED", False)
    plain = rm.build_roadmap(grid, terminals, params, anchors=(0, 1))
    assert built.edges.shape[0] > 20
    for name in (
        "nodes",
        "node_kind",
        "candidates",
        "candidate_valid",
        "candidate_redundant",
        "edges",
        "component",
    ):
        assert np.array_equal(getattr(built, name), getattr(plain, name)), name
    assert built.unconnected == plain.unconnected
