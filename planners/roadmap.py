"""The roadmap: a sparse graph of safe straight edges between terminals, and its shortest paths.

Terminals (target inspection points and robot starts) are joined through free space that
keeps the safety distance ``s``. A point is *safe* when the grid cell holding it has
``distance >= s``; outside the grid is unsafe.

Edge validity is exact at the cell level, and stricter than sampling: an edge is valid
when no point of it lies within ``1e-6`` cell of an unsafe cell (cells are closed squares,
so a segment through the corner of an unsafe cell is rejected). It is decided by sphere
tracing on the distance field (from a point of clearance ``c`` nothing unsafe lies within
``(c - s) / resolution - sqrt(2)`` cells) combined with a cell-by-cell walk where the
clearance gives no jump, and any long survivor is finished by checking every cell
boundary it crosses at once. Sampling an edge at any step therefore never finds an
unsafe point.

Construction:

1. Each terminal is checked: inside the grid and safe, or it is reported
   :class:`Unconnected` with the reason (it stays a node, without edges).
2. Candidate edges, all checked at once (chunked): every pair of terminals (mutual
   visibility); a regular lattice of waypoints every ``spacing`` metres (cell centres)
   joined to its neighbours at lattice offsets up to ``lattice_reach`` (2: the
   16-neighbourhood, so paths are near any-angle); each terminal to the lattice points
   within ``terminal_radius`` spacings. The automatic spacing aims at about
   ``target_waypoints`` safe lattice points: ``sqrt(safe area / target_waypoints)``,
   never finer than two cells, rounded to whole cells. Passages narrower than
   ``passage_width`` spacings, where the lattice may not fit, get waypoints on their
   medial axis (at most one per block of three spacings) joined to every node within
   ``passage_radius`` spacings.
3. Connected components; in every 4-connected region of safe cells, components holding
   terminals are bridged by a grid geodesic (``skimage.graph.MCP_Geometric``, axial moves,
   from the anchor's component to the others), shortened greedily to visibility-checked
   straight segments that become bridge nodes and edges. Whatever lies in another safe
   region than every anchor is reported :class:`Unconnected`. No randomness is involved
   (``seed`` is recorded for samplers that may need it).

The roadmap keeps every candidate and whether it is valid, and lattice points that are
unsafe stay as isolated nodes, so :func:`update_roadmap` can re-check only the candidates
that cross cells whose safety changed, keeping node and candidate indices stable. (An
update keeps the passage waypoints found at build time and bridges what it must; a new
narrow passage gets medial-axis waypoints at the next full build.)

:func:`shortest_paths` runs one Dijkstra per terminal (compiled, :mod:`planners.compiled_paths`,
with the trees ``scipy.sparse.csgraph.dijkstra`` finds) on the edges of finite weight, and
keeps the edge into every node of every tree; :meth:`PairPaths.accumulate` sums any per-edge
quantity along the chosen paths, in the order pointer jumping over the trees sums it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from .compiled_geometry import (
    chord_sides,
    component_labels,
    corner_pairs,
    iso_loops,
    jump_field,
    measured_segments_clear,
    outline_loops,
    peel_staircase,
    replaced_edges,
    ridge_points,
    segments_clear_cells,
    simplified_turns,
)
from .compiled_paths import dijkstra_trees, in_parallel, path_sums
from .errors import RoadmapError
from .geometry import sample_segments
from .grid import CellKind, FloatArray, IntArray, SemanticGrid
from .jit import COMPILED

BoolArray = npt.NDArray[np.bool_]
F32Array = npt.NDArray[np.float32]
U8Array = npt.NDArray[np.uint8]

__all__ = [
    "CANDIDATE_BRIDGE",
    "CANDIDATE_LATTICE",
    "CANDIDATE_PASSAGE",
    "CANDIDATE_TERMINAL_LATTICE",
    "CANDIDATE_TERMINAL_PAIR",
    "CANDIDATE_VISIBLE",
    "NODE_BRIDGE",
    "NODE_CLEARANCE",
    "NODE_CORNER",
    "NODE_PASSAGE",
    "NODE_TERMINAL",
    "NODE_TERRAIN",
    "NODE_WAYPOINT",
    "PairPaths",
    "Roadmap",
    "RoadmapParams",
    "Unconnected",
    "build_roadmap",
    "sample_edges",
    "segments_clear",
    "shortest_paths",
    "update_roadmap",
]

#: ``Roadmap.node_kind`` values.
NODE_TERMINAL, NODE_WAYPOINT, NODE_BRIDGE, NODE_PASSAGE, NODE_CORNER, NODE_TERRAIN, NODE_CLEARANCE = range(7)
#: ``Roadmap.candidate_kind`` values.
CANDIDATE_TERMINAL_PAIR, CANDIDATE_TERMINAL_LATTICE, CANDIDATE_LATTICE, CANDIDATE_BRIDGE = 0, 1, 2, 3
CANDIDATE_PASSAGE, CANDIDATE_VISIBLE = 4, 5

_EPS = 1e-6  # cells: how close to an unsafe cell counts as touching it
_JUMP_SLACK = 1e-3  # cells: how much shorter than the clearance allows a tracing jump is
_SQRT2 = math.sqrt(2.0)
_CHUNK = 1 << 16  # candidate segments checked per batch
_PREFILTER_SAMPLES = 8  # cheap samples that reject most blocked long segments at once
_PREFILTER_LENGTH = 24.0  # cells: shorter segments go straight to tracing
_MAX_TRACE_STEPS = 64  # vectorised tracing steps before the survivors are finished exactly
_FEW_LEFT = 512  # ...or earlier, once this few remain after _MIN_TRACE_STEPS
_MIN_TRACE_STEPS = 8
_MAX_CROSSINGS = 1 << 21  # cell-boundary crossings checked per batch when finishing
_MAX_LATTICE_POINTS = 4_000_000
_PULL_WINDOW = 2048  # how far ahead a bridge's shortening looks from each vertex
_DENSE_EDGE_TABLE = 1 << 24  # search graphs up to 4096 nodes find tree edges in an (M, M) table
_PASSAGE_BLOCK = 3.0  # passage nodes: at most one per block of this many spacings
_PAIR_CHUNK = 1 << 20  # node pairs generated per batch in the corner graph
_TRACE_STEP = 0.5  # outlines are traced from distance samples this many (s + margin) apart
_GAP_SLOPE = 0.7  # gap nodes: how steeply the clearance must fall off across the gap
_CORNER_OFFSET = 0.02  # cells: how far beyond an outline corner its node lies (survives rounding to 0.1 mm)
_PEEL_ROUNDS = 64  # rounds of peeling the outline's staircase (at most)
_STAIR_RECESS = math.inf  # cells: how far inside its neighbours' chord a corner may be left out

# Lattice offsets (dx, dy), one of each +- pair, by reach.
_OFFSETS: dict[int, tuple[tuple[int, int], ...]] = {
    1: ((1, 0), (0, 1), (1, 1), (1, -1)),
    2: ((1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2)),
    3: (
        (1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2),
        (3, 1), (1, 3), (3, -1), (1, -3), (3, 2), (2, 3), (3, -2), (2, -3),
    ),
}  # fmt: skip


@dataclass(frozen=True, slots=True)
class RoadmapParams:
    """How to build a roadmap.

    ``safety_distance``: metres every point of every edge keeps from obstacles (> 0).
    ``graph``: ``"corners"`` (the default: terminals and the convex corners of obstacles and
    terrain regions, joined where they see each other) or ``"lattice"`` (a regular waypoint
    lattice); giving ``waypoint_spacing`` implies the lattice.

    Corner graph: its bend points (``NODE_CORNER``) are the convex corners of the unsafe
    cells' outline, exactly (each a hair inside the safe cell beyond it), less those that
    lie inside a clear chord between two others with no terminal between chord and outline,
    which shortest paths never touch; joined where they see each other, a shortest path
    between terminals bends only at them, so the graph's paths are the shortest safe ones.
    ``corner_margin`` is how far beyond the safety distance the corners of terrain regions
    and clearance rings lie, in metres (``None``: two cells); it is also the tolerance to
    which those outlines are simplified. ``terrain_corners`` adds the corners of
    terrain-class regions (where a ground robot bends to go around rough ground).
    ``clearance_rings``: distances from obstacles, in metres beyond the safety distance, at
    which further rings of corners are traced, with the medial-axis points of the gaps
    narrower than the ring (where a robot that fears collisions passes between obstacles at
    its middle); their nodes have kind ``NODE_CLEARANCE``. ``edge_reach``: longest candidate
    edge, in multiples of the nodes' mean spacing ``sqrt(safe area / nodes)`` (``None``, the
    default: any length; a limit makes paths longer than the shortest). ``prune_tolerance``:
    an edge is left out when two shorter edges through another node are at most this much
    (relative) longer (paths may be that much longer per level of nesting). Edges with a
    terrain-corner or clearance-ring end (which only some robots' searches use) are at most
    ``optional_reach`` mean spacings long (``None``: any length) and pruned at
    ``optional_prune_tolerance``: distance-only paths never use them.

    Lattice: ``waypoint_spacing``: metres between lattice waypoints; ``None`` picks it so
    that the lattice has about ``target_waypoints`` safe points (never finer than two
    cells). ``lattice_reach``: lattice neighbours joined, 1 (8-neighbourhood), 2 (16) or 3
    (32). ``terminal_radius``: a terminal is joined to the lattice points within this many
    spacings. ``max_terminal_edge``: longest direct terminal-to-terminal edge in metres
    (``None``: no limit). ``passage_width``, ``passage_radius``: narrow-passage waypoints
    (see the module docstring).

    ``seed`` is kept for reproducible sampling; the construction itself is deterministic.
    """

    safety_distance: float
    waypoint_spacing: float | None = None
    seed: int = 0
    target_waypoints: int = 2000
    lattice_reach: int = 2
    terminal_radius: float = 2.5
    max_terminal_edge: float | None = None
    passage_width: float = 1.0
    passage_radius: float = 2.0
    graph: str = "corners"
    corner_margin: float | None = None
    terrain_corners: bool = True
    clearance_rings: tuple[float, ...] = ()
    prune_tolerance: float = 1e-6
    edge_reach: float | None = None
    optional_reach: float | None = 8.0
    optional_prune_tolerance: float = 0.01

    @property
    def uses_lattice(self) -> bool:
        return self.graph == "lattice" or self.waypoint_spacing is not None

    def __post_init__(self) -> None:
        s = self.safety_distance
        if isinstance(s, bool) or not isinstance(s, int | float) or not (math.isfinite(s) and s > 0):
            raise RoadmapError(f"safety_distance must be a positive number of metres, got {s!r}")
        h = self.waypoint_spacing
        if h is not None and (
            isinstance(h, bool) or not isinstance(h, int | float) or not (math.isfinite(h) and h > 0)
        ):
            raise RoadmapError(f"waypoint_spacing must be a positive number of metres or None, got {h!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise RoadmapError(f"seed must be an integer, got {self.seed!r}")
        n = self.target_waypoints
        if isinstance(n, bool) or not isinstance(n, int) or n < 4:
            raise RoadmapError(f"target_waypoints must be an integer >= 4, got {n!r}")
        if self.lattice_reach not in _OFFSETS or isinstance(self.lattice_reach, bool):
            raise RoadmapError(f"lattice_reach must be 1, 2 or 3, got {self.lattice_reach!r}")
        r = self.terminal_radius
        if isinstance(r, bool) or not isinstance(r, int | float) or not (math.isfinite(r) and r >= 1):
            raise RoadmapError(f"terminal_radius must be a number of spacings >= 1, got {r!r}")
        m = self.max_terminal_edge
        if m is not None and (isinstance(m, bool) or not isinstance(m, int | float) or not m > 0):
            raise RoadmapError(f"max_terminal_edge must be a positive number of metres or None, got {m!r}")
        pw = self.passage_width
        if isinstance(pw, bool) or not isinstance(pw, int | float) or not (math.isfinite(pw) and pw >= 0):
            raise RoadmapError(f"passage_width must be a number of spacings >= 0, got {pw!r}")
        pr = self.passage_radius
        if isinstance(pr, bool) or not isinstance(pr, int | float) or not (math.isfinite(pr) and pr >= 1):
            raise RoadmapError(f"passage_radius must be a number of spacings >= 1, got {pr!r}")
        if self.graph not in ("corners", "lattice"):
            raise RoadmapError(f"graph must be 'corners' or 'lattice', got {self.graph!r}")
        cm = self.corner_margin
        if cm is not None and (
            isinstance(cm, bool) or not isinstance(cm, int | float) or not (math.isfinite(cm) and cm > 0)
        ):
            raise RoadmapError(f"corner_margin must be a positive number of metres or None, got {cm!r}")
        if not isinstance(self.terrain_corners, bool):
            raise RoadmapError(f"terrain_corners must be True or False, got {self.terrain_corners!r}")
        rings = self.clearance_rings
        if not isinstance(rings, tuple) or not all(
            isinstance(r, int | float) and not isinstance(r, bool) and math.isfinite(r) and r > 0
            for r in rings
        ):
            raise RoadmapError(f"clearance_rings must be a tuple of positive metres, got {rings!r}")
        er = self.edge_reach
        if er is not None and (
            isinstance(er, bool) or not isinstance(er, int | float) or not (math.isfinite(er) and er > 0)
        ):
            raise RoadmapError(f"edge_reach must be a positive number or None, got {er!r}")
        for name in ("prune_tolerance", "optional_prune_tolerance"):
            pt = getattr(self, name)
            if isinstance(pt, bool) or not isinstance(pt, int | float) or not (math.isfinite(pt) and pt >= 0):
                raise RoadmapError(f"{name} must be a number >= 0, got {pt!r}")
        orr = self.optional_reach
        if orr is not None and (
            isinstance(orr, bool) or not isinstance(orr, int | float) or not (math.isfinite(orr) and orr > 0)
        ):
            raise RoadmapError(f"optional_reach must be a positive number or None, got {orr!r}")


@dataclass(frozen=True, slots=True)
class Unconnected:
    """A terminal that got no path to the anchors, and why."""

    terminal: int
    reason: str


@dataclass(frozen=True, slots=True, eq=False)
class Roadmap:
    """Nodes, safe straight edges and what is needed to update them locally.

    Nodes are the terminals first (node ``i`` is terminal ``i``), then the lattice
    waypoints (row-major, ``lattice_shape = (ny, nx)``, first at cell ``lattice_cell0``,
    every ``lattice_step`` cells), then passage waypoints, then bridge waypoints
    (``node_kind``); ``node_cells`` are the nodes in cell coordinates. ``edges`` are the
    valid candidates in candidate order; ``edge_candidate`` gives each edge's candidate
    index, which local updates keep stable. ``terminal_clearance`` is the smallest
    distance-field value of the cells each terminal touches. ``node_sides[i]``: the two
    neighbours of corner ``i`` along its outline (cell coordinates), which an edge bending
    there is tangent to; NaN for nodes that take any direction.
    """

    nodes: FloatArray
    terminal_nodes: IntArray
    edges: IntArray
    edge_length: FloatArray
    component: IntArray
    unconnected: tuple[Unconnected, ...]
    params: RoadmapParams
    grid: SemanticGrid
    node_cells: FloatArray
    anchors: tuple[int, ...]
    spacing: float
    node_kind: U8Array
    candidates: IntArray
    candidate_kind: U8Array
    candidate_length: FloatArray
    candidate_valid: BoolArray
    edge_candidate: IntArray
    terminal_clearance: FloatArray
    lattice_shape: tuple[int, int]
    lattice_cell0: tuple[int, int]
    lattice_step: int
    candidate_redundant: BoolArray
    node_sides: FloatArray

    @property
    def n_terminals(self) -> int:
        return int(self.terminal_nodes.size)

    @property
    def terminals(self) -> FloatArray:
        """(T, 2) the terminals' points."""
        out: FloatArray = self.nodes[self.terminal_nodes]
        return out

    @property
    def connected(self) -> BoolArray:
        """(T,) whether each terminal is connected (not reported unconnected)."""
        ok = np.ones(self.n_terminals, dtype=bool)
        ok[[u.terminal for u in self.unconnected]] = False
        return ok


# --------------------------------------------------------------------------- segment checks


@dataclass(frozen=True, slots=True, eq=False)
class _Field:
    """Per-cell jump radius in cells (``-1`` where unsafe), padded by one unsafe cell, and
    how many cells are safe."""

    jump: F32Array  # (H + 2, W + 2), flattened view in ``flat``
    flat: F32Array
    width: int
    height: int
    safe_cells: int


def _jump_offset(safety: float, resolution: float) -> float:
    """Metres a cell's distance gives up for its jump: the safety distance, a cell's diagonal
    and the slack, so that a jump of ``(distance - offset) / resolution`` cells stays safe."""
    return safety + (_SQRT2 + _JUMP_SLACK) * resolution


def _make_field(grid: SemanticGrid, safety: float) -> _Field:
    # float32, in one compiled pass over the grid (or a few numpy ones). The jump gives up
    # _JUMP_SLACK cells, far more than float32 rounding, so it stays conservative; safety
    # itself is decided on the float64 distances.
    if not COMPILED:
        return _make_field_numpy(grid, safety)
    offset = _jump_offset(safety, grid.resolution)
    padded, safe = jump_field(grid.distance, safety, offset, 1.0 / grid.resolution)
    return _Field(padded, padded.ravel(), grid.width, grid.height, safe)


def _make_field_numpy(grid: SemanticGrid, safety: float) -> _Field:
    d = grid.distance
    h, w = d.shape
    padded = np.full((h + 2, w + 2), -1.0, dtype=np.float32)
    _jump_cells(d, safety, grid.resolution, padded[1:-1, 1:-1])
    return _Field(padded, padded.ravel(), grid.width, grid.height, int(np.count_nonzero(d >= safety)))


def _jump_cells(d: FloatArray, safety: float, resolution: float, out: F32Array) -> None:
    """The field's cells for distances ``d``, written to ``out`` (as the compiled pass makes them)."""
    np.subtract(d, _jump_offset(safety, resolution), out=out, casting="same_kind")
    out *= np.float32(1.0 / resolution)
    np.maximum(out, 0.0, out=out)
    out[d < safety] = -1.0


def _refresh_field(f: _Field, grid: SemanticGrid, safety: float, rows: slice, cols: slice) -> _Field:
    """``f`` with the cells in ``rows`` x ``cols`` made again from ``grid``'s distances: the
    field of ``grid`` where its distances changed only there."""
    padded = f.jump.copy()
    window = padded[rows.start + 1 : rows.stop + 1, cols.start + 1 : cols.stop + 1]
    safe = f.safe_cells - int(np.count_nonzero(window >= 0))
    _jump_cells(grid.distance[rows, cols], safety, grid.resolution, window)
    safe += int(np.count_nonzero(window >= 0))
    return _Field(padded, padded.ravel(), f.width, f.height, safe)


def _box_min(f: _Field, ux: FloatArray, uy: FloatArray, *, inside: bool = False) -> F32Array:
    """Smallest jump over the cells within ``_EPS`` of each point (cell coordinates).

    ``inside``: every point is known to lie within the grid's box ``[0, W] x [0, H]``, so its
    cells are within the padded field without clipping.
    """
    w2 = f.width + 2
    if inside:
        x0 = np.floor(ux - _EPS).astype(np.intp) + 1
        x1 = np.floor(ux + _EPS).astype(np.intp) + 1
        y0 = (np.floor(uy - _EPS).astype(np.intp) + 1) * w2
        y1 = (np.floor(uy + _EPS).astype(np.intp) + 1) * w2
    else:
        x0 = np.clip(np.floor(ux - _EPS).astype(np.intp), -1, f.width) + 1
        x1 = np.clip(np.floor(ux + _EPS).astype(np.intp), -1, f.width) + 1
        y0 = (np.clip(np.floor(uy - _EPS).astype(np.intp), -1, f.height) + 1) * w2
        y1 = (np.clip(np.floor(uy + _EPS).astype(np.intp), -1, f.height) + 1) * w2
    g = f.flat
    out: F32Array = np.minimum(np.minimum(g[y0 + x0], g[y0 + x1]), np.minimum(g[y1 + x0], g[y1 + x1]))
    return out


def _cell_jump(f: _Field, ux: FloatArray, uy: FloatArray, *, inside: bool = False) -> F32Array:
    """Jump of the cell holding each point (no tolerance); ``inside`` as for :func:`_box_min`."""
    if inside:
        x = np.floor(ux).astype(np.intp) + 1
        y = np.floor(uy).astype(np.intp) + 1
    else:
        x = np.clip(np.floor(ux).astype(np.intp), -1, f.width) + 1
        y = np.clip(np.floor(uy).astype(np.intp), -1, f.height) + 1
    out: F32Array = f.flat[y * (f.width + 2) + x]
    return out


def _finish_exact(
    f: _Field, px: FloatArray, py: FloatArray, dx: FloatArray, dy: FloatArray, t0: FloatArray, t1: FloatArray
) -> BoolArray:
    """Whether each ray piece ``p + t d`` for ``t`` in ``[t0, t1]`` is clear.

    Checks the cells around every crossing of a cell boundary (every cell the piece
    enters is entered at one) plus the piece's start, all at once.
    """
    n = px.size
    ok = np.ones(n, dtype=bool)
    if n == 0:
        return ok
    xa, xb = px + t0 * dx, px + t1 * dx
    ya, yb = py + t0 * dy, py + t1 * dy
    fxa, fya = np.floor(xa), np.floor(ya)
    nxc = np.abs(np.floor(xb) - fxa).astype(np.intp)
    nyc = np.abs(np.floor(yb) - fya).astype(np.intp)
    per = nxc + nyc + 1
    ends = np.cumsum(per)
    start = 0
    while start < n:
        base = int(ends[start - 1]) if start else 0
        stop = int(np.searchsorted(ends, base + _MAX_CROSSINGS, side="right"))
        stop = max(stop, start + 1)
        sl = slice(start, stop)
        ok[sl] = _crossings_clear(
            f, px[sl], py[sl], dx[sl], dy[sl], t0[sl], fxa[sl], fya[sl], nxc[sl], nyc[sl]
        )
        start = stop
    return ok


def _crossings_clear(
    f: _Field,
    px: FloatArray,
    py: FloatArray,
    dx: FloatArray,
    dy: FloatArray,
    t0: FloatArray,
    fxa: FloatArray,
    fya: FloatArray,
    nxc: IntArray,
    nyc: IntArray,
) -> BoolArray:
    n = px.size
    idx = np.arange(n, dtype=np.intp)
    sx = np.repeat(idx, nxc)
    kx = np.arange(sx.size, dtype=np.intp) - np.repeat(np.cumsum(nxc) - nxc, nxc)
    linex = np.where(dx[sx] > 0, fxa[sx] + 1 + kx, fxa[sx] - kx)
    tx = (linex - px[sx]) / dx[sx]
    sy = np.repeat(idx, nyc)
    ky = np.arange(sy.size, dtype=np.intp) - np.repeat(np.cumsum(nyc) - nyc, nyc)
    liney = np.where(dy[sy] > 0, fya[sy] + 1 + ky, fya[sy] - ky)
    ty = (liney - py[sy]) / dy[sy]
    seg = np.concatenate([idx, sx, sy])
    t = np.concatenate([t0, tx, ty])
    bad = _box_min(f, px[seg] + t * dx[seg], py[seg] + t * dy[seg]) < 0
    out: BoolArray = np.bincount(seg[bad], minlength=n) == 0
    return out


def _check_batch(f: _Field, p: FloatArray, q: FloatArray) -> BoolArray:
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])
    # Segments between points of the grid's box stay in it: no clipping needed.
    ins = bool(
        p.size == 0
        or (
            min(p.min(), q.min()) >= 0.0
            and max(p[:, 0].max(), q[:, 0].max()) <= f.width
            and max(p[:, 1].max(), q[:, 1].max()) <= f.height
        )
    )
    ok = (_box_min(f, p[:, 0], p[:, 1], inside=ins) >= 0) & (_box_min(f, q[:, 0], q[:, 1], inside=ins) >= 0)
    idx = np.nonzero(ok & (length > 0))[0]
    if idx.size == 0:
        return ok
    # Cheap samples: most blocked long segments fail here in one vectorised pass.
    long = idx[length[idx] > _PREFILTER_LENGTH]
    if long.size:
        frac = (np.arange(_PREFILTER_SAMPLES) + 0.5) / _PREFILTER_SAMPLES
        sxy = p[long, None, :] + frac[None, :, None] * d[long, None, :]
        blocked = (_cell_jump(f, sxy[..., 0], sxy[..., 1], inside=ins) < 0).any(axis=1)
        ok[long[blocked]] = False
        idx = np.nonzero(ok & (length > 0))[0]
    if idx.size == 0:
        return ok
    big = length[idx]
    ux = d[idx, 0] / big
    uy = d[idx, 1] / big
    px, py = p[idx, 0], p[idx, 1]
    sgx = np.where(ux < 0, -_EPS, _EPS)
    sgy = np.where(uy < 0, -_EPS, _EPS)
    ofx = (ux >= 0).astype(np.float64)
    ofy = (uy >= 0).astype(np.float64)
    with np.errstate(divide="ignore"):
        ivx = np.where(ux == 0, np.inf, 1.0 / np.where(ux == 0, 1.0, ux))
        ivy = np.where(uy == 0, np.inf, 1.0 / np.where(uy == 0, 1.0, uy))
    t = np.zeros(idx.size)
    steps = 0
    while idx.size and steps < _MAX_TRACE_STEPS and not (steps >= _MIN_TRACE_STEPS and idx.size < _FEW_LEFT):
        steps += 1
        x = px + t * ux
        y = py + t * uy
        j = _box_min(f, x, y, inside=ins)
        ex = (np.floor(x + sgx) + ofx - x) * ivx
        ey = (np.floor(y + sgy) + ofy - y) * ivy
        t = t + np.maximum(j, np.minimum(ex, ey))
        bad = j < 0
        ok[idx[bad]] = False
        keep = ~bad & (t < big)
        if not keep.all():
            idx, big, t = idx[keep], big[keep], t[keep]
            ux, uy, px, py = ux[keep], uy[keep], px[keep], py[keep]
            sgx, sgy, ofx, ofy, ivx, ivy = sgx[keep], sgy[keep], ofx[keep], ofy[keep], ivx[keep], ivy[keep]
    if idx.size:
        ok[idx] = _finish_exact(f, px, py, ux, uy, t, big)
    return ok


def _check_segments(f: _Field, p: FloatArray, q: FloatArray) -> BoolArray:
    """Whether each segment ``p[i] -> q[i]`` (cell coordinates) keeps clear of unsafe cells.

    The compiled form of :func:`_check_segments_numpy`, with the same answers.
    """
    if not COMPILED:
        return _check_segments_numpy(f, p, q)
    return segments_clear_cells(f.jump, p, q)


def _check_measured(f: _Field, p: FloatArray, q: FloatArray) -> tuple[BoolArray, FloatArray]:
    """:func:`_check_segments`, and each segment's length in cells (``hypot`` of ``q - p``;
    the compiled check finds it anyway)."""
    if COMPILED:
        return measured_segments_clear(f.jump, p, q)
    d = q - p
    return _check_segments_numpy(f, p, q), np.hypot(d[:, 0], d[:, 1])


def _check_segments_numpy(f: _Field, p: FloatArray, q: FloatArray) -> BoolArray:
    """:func:`_check_segments` vectorised with numpy, chunk by chunk (the reference)."""
    n = p.shape[0]
    ok = np.zeros(n, dtype=bool)
    for start in range(0, n, _CHUNK):
        sl = slice(start, start + _CHUNK)
        ok[sl] = _check_batch(f, p[sl], q[sl])
    return ok


def _to_cells(grid: SemanticGrid, xy: FloatArray) -> FloatArray:
    out: FloatArray = (xy - np.asarray(grid.origin, dtype=np.float64)) / grid.resolution
    return out


def segments_clear(
    grid: SemanticGrid, a: npt.ArrayLike, b: npt.ArrayLike, safety_distance: float
) -> BoolArray:
    """Whether each straight segment ``a[i] -> b[i]`` (world xy) keeps ``safety_distance``.

    The roadmap's own edge test (see the module docstring), for any segments.
    """
    pa = _points(a, "a")
    pb = _points(b, "b")
    if pa.shape != pb.shape:
        raise RoadmapError(f"a and b must have the same shape, got {pa.shape} and {pb.shape}")
    if not isinstance(safety_distance, int | float) or not (
        math.isfinite(safety_distance) and safety_distance > 0
    ):
        raise RoadmapError(f"safety_distance must be a positive number of metres, got {safety_distance!r}")
    f = _make_field(grid, safety_distance)
    return _check_segments(f, _to_cells(grid, pa), _to_cells(grid, pb))


def _points(xy: npt.ArrayLike, what: str) -> FloatArray:
    try:
        p = np.asarray(xy, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RoadmapError(f"{what} must be an array of (x, y) points: {e}") from None
    if p.ndim == 1 and p.size == 0:
        p = p.reshape(0, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise RoadmapError(f"{what} must have shape (n, 2), got {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RoadmapError(f"{what}[{i}] is not a finite point: {p[i].tolist()}")
    return p


# --------------------------------------------------------------------------- candidates


def _spacing_cells(grid: SemanticGrid, safe: BoolArray, params: RoadmapParams) -> int:
    res = grid.resolution
    if params.waypoint_spacing is not None:
        h = params.waypoint_spacing
    else:
        area = float(np.count_nonzero(safe)) * res * res
        h = max(2.0 * res, math.sqrt(area / params.target_waypoints))
    return max(1, round(h / res))


def _lattice_layout(grid: SemanticGrid, step: int) -> tuple[int, int, int, int]:
    """``(nx, ny, x0, y0)``: the lattice's size and the cell of its first point, centred."""
    nx = (grid.width - 1) // step + 1
    ny = (grid.height - 1) // step + 1
    if nx * ny > _MAX_LATTICE_POINTS:
        raise RoadmapError(
            f"waypoint spacing {step * grid.resolution:.3g} m gives {nx * ny} lattice points "
            f"on {grid.source} (at most {_MAX_LATTICE_POINTS}); use a larger waypoint_spacing"
        )
    x0 = ((grid.width - 1) - (nx - 1) * step) // 2
    y0 = ((grid.height - 1) - (ny - 1) * step) // 2
    return nx, ny, x0, y0


def _lattice_pairs(nx: int, ny: int, reach: int, base: int) -> IntArray:
    gx, gy = np.meshgrid(np.arange(nx, dtype=np.intp), np.arange(ny, dtype=np.intp))
    lx, ly = gx.ravel(), gy.ravel()
    out = []
    for ox, oy in _OFFSETS[reach]:
        jx, jy = lx + ox, ly + oy
        inside = (jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
        a = np.nonzero(inside)[0]
        b = jy[inside] * nx + jx[inside]
        out.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1) + base)
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.intp)


def _terminal_lattice_pairs(
    tu: FloatArray, nx: int, ny: int, x0: int, y0: int, step: int, radius_cells: float, base: int
) -> IntArray:
    k = math.ceil(radius_cells / step) + 1
    ax = np.round((tu[:, 0] - 0.5 - x0) / step).astype(np.intp)
    ay = np.round((tu[:, 1] - 0.5 - y0) / step).astype(np.intp)
    ox, oy = np.meshgrid(np.arange(-k, k + 1, dtype=np.intp), np.arange(-k, k + 1, dtype=np.intp))
    qx = ax[:, None] + ox.ravel()[None, :]
    qy = ay[:, None] + oy.ravel()[None, :]
    inside = (qx >= 0) & (qx < nx) & (qy >= 0) & (qy < ny)
    cx = x0 + qx * step + 0.5
    cy = y0 + qy * step + 0.5
    near = inside & (np.hypot(cx - tu[:, 0, None], cy - tu[:, 1, None]) <= radius_cells)
    term = np.broadcast_to(np.arange(tu.shape[0], dtype=np.intp)[:, None], near.shape)[near]
    lat = (qy * nx + qx)[near] + base
    return np.stack([term, lat], axis=1)


def _passage_points(
    grid: SemanticGrid, safe: BoolArray, safety: float, step: int, width: float
) -> FloatArray:
    """Cell coordinates of medial-axis cells in narrow passages, at most one per lattice block.

    A cell is on the medial axis when its distance is a local maximum across it in one of
    four directions; a passage is narrow when ``distance - s < width * spacing / 2``, where
    the lattice may not fit.
    """
    if width <= 0:
        return np.zeros((0, 2), dtype=np.float64)
    d = grid.distance
    w = d.shape[1]
    iy, ix = np.nonzero(safe & (d < safety + 0.5 * width * step * grid.resolution))
    if iy.size == 0:
        return np.zeros((0, 2), dtype=np.float64)
    pad = np.pad(d, 1).ravel()
    at = (iy + 1) * (w + 2) + (ix + 1)
    c = pad[at]
    ridge = np.zeros(at.size, dtype=bool)
    for off in (1, w + 2, w + 3, w + 1):
        p, q = pad[at + off], pad[at - off]
        ridge |= (c >= p) & (c >= q) & (c > np.minimum(p, q))
    iy, ix = iy[ridge], ix[ridge]
    if iy.size == 0:
        return np.zeros((0, 2), dtype=np.float64)
    bs = max(1, round(_PASSAGE_BLOCK * step))
    block = (iy // bs) * (w // bs + 1) + ix // bs
    order = np.lexsort((-d[iy, ix], block))
    _, first = np.unique(block[order], return_index=True)
    pick = order[first]
    return np.stack([ix[pick] + 0.5, iy[pick] + 0.5], axis=1).astype(np.float64)


def _near_pairs(a: FloatArray, b: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """Index pairs ``(i, j)`` with ``|a[i] - b[j]| <= radius``."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    from scipy.spatial import cKDTree

    m = cKDTree(a).sparse_distance_matrix(cKDTree(b), radius, output_type="ndarray")
    return np.asarray(m["i"], dtype=np.intp), np.asarray(m["j"], dtype=np.intp)


def _terminal_pairs(tu: FloatArray, max_cells: float | None) -> IntArray:
    i, j = np.triu_indices(tu.shape[0], 1)
    pairs = np.stack([i, j], axis=1).astype(np.intp)
    if max_cells is not None:
        d = np.hypot(*(tu[j] - tu[i]).T)
        pairs = pairs[d <= max_cells]
    return pairs


# --------------------------------------------------------------------------- corner graph


#: Closed loops of points, loop after loop: ``(points (m, 2), each loop's number of points)``.
_Loops = tuple[FloatArray, IntArray]


def _contours(sub: FloatArray, level: float, stride: int, outside: float) -> _Loops:
    """Closed iso-lines at ``level`` of a field sampled every ``stride`` cells (``sub`` holds
    the samples at cells ``stride // 2 + k * stride``).

    Each loop is a run of cell coordinates (x, y), not repeating its first point, walked
    with the side below ``level`` on the right. Beyond the samples the field is ``outside``
    (below ``level``), so every loop closes.
    """
    o = stride // 2
    padded = np.pad(sub, 1, constant_values=outside)
    rc_none, sizes_none = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    done, rc, sizes = iso_loops(padded, level) if COMPILED else (False, rc_none, sizes_none)
    if done:
        # The same loops as skimage's tracer gives, from a compiled sweep, all at once.
        big = sizes >= 3
        if not big.all():
            rc, sizes = rc[np.repeat(big, sizes)], sizes[big]
        xy = np.empty((rc.shape[0], 2), dtype=np.float64)
        xy[:, 0] = (rc[:, 1] - 1.0) * stride + o + 0.5
        xy[:, 1] = (rc[:, 0] - 1.0) * stride + o + 0.5
        return xy, sizes.astype(np.intp)
    from skimage.measure import find_contours

    out: list[FloatArray] = []
    for c in find_contours(padded, level, positive_orientation="low"):  # type: ignore[no-untyped-call]
        if c.shape[0] < 4 or not np.array_equal(c[0], c[-1]):
            continue
        xy = np.empty((c.shape[0] - 1, 2), dtype=np.float64)
        xy[:, 0] = (c[:-1, 1] - 1.0) * stride + o + 0.5
        xy[:, 1] = (c[:-1, 0] - 1.0) * stride + o + 0.5
        out.append(xy)
    if not out:
        return np.zeros((0, 2), dtype=np.float64), np.zeros(0, dtype=np.intp)
    return np.concatenate(out), np.array([lp.shape[0] for lp in out], dtype=np.intp)


def _convex_vertices(loops: _Loops, tol: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Douglas-Peucker simplification of closed loops to within ``tol`` cells (compiled), each
    split first at its first point and the first point farthest from it.

    Returns the vertices where the simplified loop turns towards its right-hand side (the
    low side of :func:`_contours`, i.e. convex corners of what it encloses on the right),
    with each one's previous and next vertex on its simplified loop: ``(v, prev, next)``.
    """
    empty = np.zeros((0, 2), dtype=np.float64)
    pts, sizes = loops
    if sizes.size == 0:
        return empty, empty, empty
    if not COMPILED:
        return _convex_vertices_numpy(loops, tol)
    vpq = simplified_turns(pts, sizes.astype(np.int64), tol)
    return pts.take(vpq[:, 0], axis=0), pts.take(vpq[:, 1], axis=0), pts.take(vpq[:, 2], axis=0)


def _convex_vertices_numpy(loops: _Loops, tol: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_convex_vertices` with numpy: every loop split at once, round by round."""
    empty = np.zeros((0, 2), dtype=np.float64)
    every, sizes = loops
    if sizes.size == 0:
        return empty, empty, empty
    sizes = sizes.astype(np.intp)
    # Each loop once around, its first point repeated at the end.
    pts = np.concatenate([np.concatenate([lp, lp[:1]]) for lp in np.split(every, np.cumsum(sizes)[:-1])])
    first = np.cumsum(sizes + 1) - (sizes + 1)
    last = first + sizes
    # Split every loop at its first point and the point farthest from it.
    loop_of = np.repeat(np.arange(sizes.size), sizes + 1)
    d0 = np.hypot(*(pts - pts[first[loop_of]]).T)
    far_d = np.full(sizes.size, -1.0)
    np.maximum.at(far_d, loop_of, d0)
    cand = np.nonzero(d0 >= far_d[loop_of])[0]
    far = np.full(sizes.size, -1, dtype=np.intp)
    far[loop_of[cand[::-1]]] = cand[::-1]  # the first such point of each loop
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
    # Neighbours around each simplified loop.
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


def _obstacle_corners(
    grid: SemanticGrid, safety: float, margin: float, stride: int, tol: float | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Convex corners of the region within ``safety + margin`` of obstacles (cell coordinates),
    the outline simplified to within ``tol`` cells (``None``: ``margin``)."""
    o = stride // 2
    sub = grid.distance[o::stride, o::stride]
    level = safety + margin * grid.resolution
    return _convex_vertices(_contours(sub, level, stride, 0.0), margin if tol is None else tol)


def _outline_loops(f: _Field) -> tuple[FloatArray, IntArray]:
    """The corners of the boundary of the safe cells (those of the field ``f`` that are not
    unsafe; cell coordinates, cells as closed unit squares; beyond the grid is unsafe), loop
    after loop, each walked with the unsafe side on the right and not repeating its first
    corner: ``(corners (C, 2), loop sizes)``.

    A point where two unsafe cells meet diagonally is two corners, one of each loop through
    it (a loop turns right there). Each corner's successor is the next corner along the side
    it leaves by; loops come in the order of their smallest corner (in lattice order, second
    corners after all first ones), walked in one compiled pass.
    """
    if not COMPILED:
        return _outline_loops_numpy(f.jump[1:-1, 1:-1] >= 0)
    pts, sizes = outline_loops(f.jump, *_CORNER_TURNS)
    return pts, sizes.astype(np.intp, copy=False)


def _outline_loops_numpy(safe: BoolArray) -> tuple[FloatArray, IntArray]:
    """:func:`_outline_loops` of the safe mask with numpy: successors by sorting, loops by
    pointer jumping."""
    h, w = safe.shape
    unsafe = np.ones((h + 2, w + 2), dtype=np.uint8)
    unsafe[1:-1, 1:-1] = ~safe
    # The four cells around each lattice point (x, y), x in 0..w, y in 0..h, as a 4-bit code.
    code = unsafe[:-1, :-1] + (unsafe[:-1, 1:] << 1) + (unsafe[1:, :-1] << 2) + (unsafe[1:, 1:] << 3)
    came_lut, go_lut = _CORNER_TURNS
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
        if o_dir in (0, 2):  # east, north: the next corner along the line
            at = np.searchsorted(sorted_keys, key_mine, side="right")
        else:  # west, south: the previous one
            at = np.searchsorted(sorted_keys, key_mine, side="left") - 1
        succ[mine] = there[order[at]]
    loop, pos, _ = _cycles(succ)
    order = np.lexsort((pos, loop))
    pts = np.stack([x[order], y[order]], axis=1).astype(np.float64)
    _, sizes = np.unique(loop[order], return_counts=True)
    return pts, sizes.astype(np.intp)




def _corner_turns() -> tuple[IntArray, IntArray]:
    """For each 4-bit code of the unsafe cells around a lattice point (bit 0 south-west, 1
    south-east, 2 north-west, 3 north-east): the directions (0 east, 1 west, 2 north, 3 south)
    the outline arrives by and leaves by at each corner there, -1 where there is none. Where
    two unsafe cells meet diagonally there are two corners, each turning right."""
    came = np.full((16, 2), -1, dtype=np.intp)
    go = np.full((16, 2), -1, dtype=np.intp)
    right = {(0, 3), (3, 1), (1, 2), (2, 0)}  # east->south, south->west, west->north, north->east
    for code in range(16):
        sw, se, nw, ne = (bool(code >> k & 1) for k in range(4))
        leave = [se and not ne, nw and not sw, ne and not nw, sw and not se]
        arrive = [sw and not nw, ne and not se, se and not sw, nw and not ne]
        turns = [
            (a, o)
            for a in range(4)
            for o in range(4)
            if arrive[a] and leave[o] and a != o and a ^ 1 != o and (sum(arrive) == 1 or (a, o) in right)
        ]
        for k, (a, o) in enumerate(turns):
            came[code, k], go[code, k] = a, o
    return came, go


_CORNER_TURNS = _corner_turns()


def _cycles(succ: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """For a permutation made of cycles: each element's cycle (its smallest member), its
    position along the cycle from that member, and the cycle's length (pointer jumping)."""
    n = succ.size
    rounds = max(1, int(n).bit_length())
    rep = np.arange(n, dtype=np.intp)
    jump = succ.copy()
    for _ in range(rounds):  # the smallest member within 2^k steps ahead
        rep = np.minimum(rep, rep[jump])
        jump = jump[jump]
    # Cut each cycle before its smallest member and rank what is left by pointer jumping.
    last = succ == rep
    nxt = np.where(last, np.arange(n, dtype=np.intp), succ)
    rank = (~last).astype(np.intp)
    for _ in range(rounds):
        rank = rank + rank[nxt]
        nxt = nxt[nxt]
    length = rank[rep] + 1
    return rep, length - 1 - rank, length


def _outline_corners(
    f: _Field, terminals_u: FloatArray, recess: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Bend points of shortest safe paths: the convex corners of the unsafe cells (where a
    taut path can wrap around them), each moved ``_CORNER_OFFSET`` cells into the safe cell
    diagonally beyond it, with its neighbours along the outline: ``(v, prev, next)``.

    A corner is left out when the chord between its neighbours is clear and the outline
    between them (at most ``recess`` cells) lies beyond it on the unsafe side with no
    terminal near it: a shortest path between terminals would take the chord instead of
    bending there (the staircase of cells is peeled down to its relative convex hull).
    """
    empty = np.zeros((0, 2), dtype=np.float64)
    pts, sizes = _outline_loops(f)
    if pts.shape[0] == 0:
        return empty, empty, empty
    loop_of = np.repeat(np.arange(sizes.size, dtype=np.intp), sizes)
    first = np.cumsum(sizes) - sizes
    pos: IntArray = np.arange(pts.shape[0], dtype=np.intp) - first[loop_of]
    ol = _Outline(pts, loop_of, sizes, first, pos)
    prev = first[loop_of] + (pos - 1) % sizes[loop_of]
    nxt = first[loop_of] + (pos + 1) % sizes[loop_of]
    # (Rows gathered with take: fancy indexing of (n, 2) arrays is several times slower.)
    before, after = pts.take(prev, axis=0), pts.take(nxt, axis=0)
    convex = _cross(before, pts, after) < 0  # a right turn: the unsafe side is convex there
    # Into the safe cell beyond each corner: away from both of its outline sides.
    away = np.sign(pts - before) + np.sign(pts - after)
    node = pts + _CORNER_OFFSET * np.sign(away)
    kept = np.nonzero(_staircase_hull(ol, f, node, convex, terminals_u, recess))[0]
    p_i, n_i = _chain_neighbours(kept, loop_of[kept])
    # A corner's sides for the tangent test: its neighbour on the peeled outline where their
    # chord stands for the outline between them, else the next corner of the outline itself.
    # The chord after a corner is the one before its successor: one test serves both.
    stair_back = _chord_side(ol, f, node, kept[p_i], kept, terminals_u)
    stair_fwd = stair_back[n_i]
    side_p = np.where(stair_back, kept[p_i], prev[kept])
    side_n = np.where(stair_fwd, kept[n_i], nxt[kept])
    return node.take(kept, axis=0), pts.take(side_p, axis=0), pts.take(side_n, axis=0)


def _chord_side(
    ol: _Outline, f: _Field, node: FloatArray, a: IntArray, b: IntArray, terminals_u: FloatArray
) -> BoolArray:
    """Whether the chord between corners ``a[k]`` and ``b[k]`` can stand for the outline
    between them in the tangent test: the outline lies beyond it on the unsafe side, the
    chord between their nodes is clear and no terminal lies near that stretch of outline,
    so no shortest path between terminals passes between the chord and the outline."""
    if not COMPILED:
        return _chord_side_numpy(ol, f, node, a, b, terminals_u)
    return chord_sides(ol.pts, ol.loop_of, ol.sizes, ol.first, ol.pos, node, a, b, terminals_u, f.jump)


def _chord_side_numpy(
    ol: _Outline, f: _Field, node: FloatArray, a: IntArray, b: IntArray, terminals_u: FloatArray
) -> BoolArray:
    """:func:`_chord_side` with numpy."""
    _, shallow, box = ol.between_depths(a, b)
    out: BoolArray = shallow >= -1e-9
    if terminals_u.shape[0] and out.any():
        out[out] = ~_boxes_hold_points(box[out], terminals_u, 1.0)
    if out.any():
        out[out] = _check_segments(f, node[a[out]], node[b[out]])
    return out




def _cross(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """z of ``(b - a) x (c - b)``: negative where ``a -> b -> c`` turns right."""
    out: FloatArray = (b[:, 0] - a[:, 0]) * (c[:, 1] - b[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - b[:, 0])
    return out


def _chain_neighbours(kept: IntArray, loop: IntArray) -> tuple[IntArray, IntArray]:
    """Positions in ``kept`` (sorted, grouped by ``loop``) of each one's cyclic neighbours."""
    n = kept.size
    at = np.arange(n, dtype=np.intp)
    head = np.r_[True, loop[1:] != loop[:-1]] if n else np.zeros(0, dtype=bool)
    tail = np.r_[loop[1:] != loop[:-1], True] if n else np.zeros(0, dtype=bool)
    head_of = np.maximum.accumulate(np.where(head, at, 0)) if n else at
    tail_at = np.empty_like(at)
    tail_at[head_of[tail]] = at[tail]
    tail_of = tail_at[head_of]
    return np.where(head, tail_of, at - 1), np.where(tail, head_of, at + 1)


@dataclass(frozen=True, slots=True)
class _Outline:
    """Outline corners of all loops, concatenated: ``pts[first[l] + k]`` is corner ``k`` of loop ``l``."""

    pts: FloatArray
    loop_of: IntArray
    sizes: IntArray
    first: IntArray
    pos: IntArray

    def between_depths(self, a: IntArray, b: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For each chord ``a[k] -> b[k]`` (corner indices of one loop): the deepest and the
        shallowest depth beyond it on its right-hand (unsafe) side of the corners strictly
        between its ends (``-inf``, ``inf`` where there are none), and the bounding box
        ``(x0, y0, x1, y1)`` of the outline from ``a[k]`` to ``b[k]``."""
        pts, loop = self.pts, self.loop_of[a]
        m = self.sizes[loop]
        inner = (self.pos[b] - self.pos[a] - 1) % m
        owner = np.repeat(np.arange(a.size, dtype=np.intp), inner)
        starts = np.cumsum(inner) - inner
        step = np.arange(owner.size, dtype=np.intp) - starts[owner]
        at = self.first[loop[owner]] + (self.pos[a[owner]] + 1 + step) % m[owner]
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


def _staircase_hull(
    ol: _Outline, f: _Field, node: FloatArray, convex: BoolArray, terminals_u: FloatArray, recess: float
) -> BoolArray:
    """Convex corners left after peeling those whose neighbours' chord (between their nodes
    ``node``) is clear and keeps the whole outline between them within ``recess`` cells on its
    unsafe side, unless a terminal lies within a cell of that stretch of outline's bounding
    box (see :func:`_outline_corners`); of two neighbours the deeper goes first (compiled)."""
    if not COMPILED:
        return _staircase_hull_numpy(ol, f, node, convex, terminals_u, recess)
    rounds = _PEEL_ROUNDS
    return peel_staircase(
        ol.pts, ol.loop_of, ol.sizes, ol.first, ol.pos, node, convex, terminals_u, recess, rounds, f.jump
    )


def _staircase_hull_numpy(
    ol: _Outline, f: _Field, node: FloatArray, convex: BoolArray, terminals_u: FloatArray, recess: float
) -> BoolArray:
    """:func:`_staircase_hull` vectorised with numpy, round by round."""
    keep = convex.copy()
    dirty = convex.copy()  # kept corners whose neighbours changed: only they can go next
    for _ in range(_PEEL_ROUNDS):
        kept = np.nonzero(keep)[0]
        if kept.size < 4:
            break
        lk = ol.loop_of[kept]
        p_i, n_i = _chain_neighbours(kept, lk)
        look = np.nonzero(dirty[kept])[0]
        deepest = np.full(kept.size, np.inf)
        d_look, shallowest, box = ol.between_depths(kept[p_i[look]], kept[n_i[look]])
        deepest[look] = d_look
        cand = np.zeros(kept.size, dtype=bool)
        cand[look] = (d_look <= recess) & (shallowest >= -1e-9)
        cand &= (ol.sizes[lk] >= 4) & (np.bincount(lk, minlength=ol.sizes.size)[lk] >= 4)
        # Not two neighbours at once: the deeper of two goes first.
        prev_first = cand[p_i] & (deepest[p_i] >= deepest)
        next_deeper = cand[n_i] & (deepest[n_i] > deepest)
        drop = cand & ~prev_first & ~next_deeper
        box_of = np.full(kept.size, -1, dtype=np.intp)
        box_of[look] = np.arange(look.size)
        if terminals_u.shape[0] and drop.any():
            drop[drop] = ~_boxes_hold_points(box[box_of[drop]], terminals_u, 1.0)
        if drop.any():
            drop[drop] = _check_segments_numpy(f, node[kept[p_i[drop]]], node[kept[n_i[drop]]])
        if not drop.any():
            break
        keep[kept[drop]] = False
        dirty[:] = False
        dirty[kept[p_i[drop]]] = True
        dirty[kept[n_i[drop]]] = True
        dirty &= keep
    return keep


def _boxes_hold_points(box: FloatArray, pts: FloatArray, grow: float) -> BoolArray:
    """Whether any point lies in each box ``(x0, y0, x1, y1)`` grown by ``grow``."""
    out = np.zeros(box.shape[0], dtype=bool)
    order = np.argsort(pts[:, 0])
    xs, ys = pts[order, 0], pts[order, 1]
    lo = np.searchsorted(xs, box[:, 0] - grow, side="left")
    hi = np.searchsorted(xs, box[:, 2] + grow, side="right")
    cnt = hi - lo
    owner = np.repeat(np.arange(box.shape[0], dtype=np.intp), cnt)
    at = np.repeat(lo, cnt) + np.arange(owner.size, dtype=np.intp) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    inside = (ys[at] >= box[owner, 1] - grow) & (ys[at] <= box[owner, 3] + grow)
    out[owner[inside]] = True
    return out


def _terrain_corners(
    grid: SemanticGrid, margin: float, stride: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Convex corners of the terrain-class regions, moved off them by about a sample step."""
    kinds = np.array([c.kind == CellKind.TERRAIN for c in grid.classes], dtype=bool)
    empty = np.zeros((0, 2), dtype=np.float64)
    if not kinds.any():
        return empty, empty, empty
    o = stride // 2
    sub = np.where(kinds[grid.labels[o::stride, o::stride]], 0.0, 1.0)
    if sub.all():
        return empty, empty, empty
    v, p, q = _convex_vertices(_contours(sub, 0.5, stride, 1.0), max(margin, 0.5 * stride))
    if v.shape[0] == 0:
        return v, p, q
    # Outwards: the left normals of the two sides meeting at the corner.
    t1 = (v - p) / np.maximum(np.hypot(*(v - p).T), 1e-12)[:, None]
    t2 = (q - v) / np.maximum(np.hypot(*(q - v).T), 1e-12)[:, None]
    nrm = np.stack([-(t1[:, 1] + t2[:, 1]), t1[:, 0] + t2[:, 0]], axis=1)
    nrm /= np.maximum(np.hypot(*nrm.T), 1e-12)[:, None]
    shift = nrm * (0.5 * stride + margin)
    return v + shift, p + shift, q + shift


def _gap_points(grid: SemanticGrid, safety: float, margin: float, block: int) -> FloatArray:
    """Cell coordinates of medial-axis cells closer than ``margin`` cells beyond the safety
    distance, at most one per ``block`` x ``block`` cells (the one of most clearance).

    These are the gaps between obstacles that the corner outlines (traced at ``safety +
    margin``) close over; a node in each keeps them usable.
    """
    return _ridges(grid.distance, grid.resolution, safety, margin, block)


def _ridges(d: FloatArray, resolution: float, safety: float, margin: float, block: int) -> FloatArray:
    """:func:`_gap_points` of the distances ``d`` (cells of ``resolution`` metres; beyond
    them 0)."""
    # A gap's ridge: the clearance falls off almost as fast as the distance on both sides
    # (walls facing each other), r cells away; dents in one wall fall off more slowly.
    r = math.ceil(margin) + 1
    if not COMPILED:
        return _ridges_numpy(d, resolution, safety, margin, block)
    offsets = ((1, 0), (0, 1), (1, 1), (1, -1))
    drops = np.array([_GAP_SLOPE * r * math.hypot(ox, oy) * resolution for ox, oy in offsets])
    return ridge_points(d, safety, safety + margin * resolution, r, drops, block)


def _ridges_numpy(d: FloatArray, resolution: float, safety: float, margin: float, block: int) -> FloatArray:
    """:func:`_ridges` with numpy."""
    h, w = d.shape
    # A gap's ridge: the clearance falls off almost as fast as the distance on both sides
    # (walls facing each other), r cells away; dents in one wall fall off more slowly.
    r = math.ceil(margin) + 1
    padded = np.zeros((h + 2 * r, w + 2 * r), dtype=np.float64)  # beyond the grid: 0
    padded[r:-r, r:-r] = d
    pw = w + 2 * r
    at = np.flatnonzero(((padded >= safety) & (padded < safety + margin * resolution)).ravel())
    if at.size == 0:
        return np.zeros((0, 2), dtype=np.float64)
    flat = padded.ravel()
    c = flat[at]
    ridge = np.zeros(at.size, dtype=bool)
    for ox, oy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        drop = _GAP_SLOPE * r * math.hypot(ox, oy) * resolution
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


def _visibility_pairs(
    nodes_u: FloatArray, prev: FloatArray, nxt: FloatArray, usable: BoolArray, reach: float | None
) -> IntArray:
    """Pairs ``(i, j)``, ``i < j``, of usable nodes at most ``reach`` cells apart (any distance
    for ``None``) whose segment is tangent at every corner end.

    The segment from corner ``v`` towards ``w`` is tangent at ``v`` when its line leaves both
    ends ``p``, ``q`` of the corner's sides on one side, so it can be part of a taut path
    bending at ``v``; terminals (NaN sides) take any direction.
    """
    ids = np.nonzero(usable)[0].astype(np.intp)
    if ids.size < 2:
        return np.zeros((0, 2), dtype=np.intp)
    if reach is None and COMPILED:
        # Every pair, in order, in one compiled loop (the test is the same either way along a segment).
        none = np.zeros_like(usable)
        out: IntArray = corner_pairs(nodes_u, prev, nxt, usable, none, math.inf).astype(np.intp, copy=False)
        return out
    x, y = nodes_u[ids, 0], nodes_u[ids, 1]
    pxr, pyr = np.nan_to_num(prev[ids, 0] - x), np.nan_to_num(prev[ids, 1] - y)
    qxr, qyr = np.nan_to_num(nxt[ids, 0] - x), np.nan_to_num(nxt[ids, 1] - y)
    if reach is None:
        # Every pair: the test at each end for whole rows at once (it is the same either way
        # along a segment), then both ends.
        m = ids.size
        tangent = np.empty((m, m), dtype=bool)
        rows = max(1, _PAIR_CHUNK // m)
        for r0 in range(0, m, rows):
            r = slice(r0, r0 + rows)
            dx = x[None, :] - x[r, None]
            dy = y[None, :] - y[r, None]
            tangent[r] = (dx * pyr[r, None] - dy * pxr[r, None]) * (
                dx * qyr[r, None] - dy * qxr[r, None]
            ) >= 0
        both = np.triu(tangent & tangent.T, 1)
        a, b = np.nonzero(both)
        pairs: IntArray = np.stack([ids[a], ids[b]], axis=1)
        return pairs
    from scipy.spatial import cKDTree

    found = np.asarray(cKDTree(nodes_u[ids]).query_pairs(reach, output_type="ndarray"), dtype=np.intp)
    found = found.reshape(-1, 2)
    i, j = np.minimum(found[:, 0], found[:, 1]), np.maximum(found[:, 0], found[:, 1])
    ok = _tangent_at_both(nodes_u[ids], prev[ids], nxt[ids], i, j)
    return np.stack([ids[i[ok]], ids[j[ok]]], axis=1)


def _tangent_at_both(
    nodes_u: FloatArray, prev: FloatArray, nxt: FloatArray, i: IntArray, j: IntArray
) -> BoolArray:
    """Whether the segment between nodes ``i[k]`` and ``j[k]`` is tangent at both ends (see
    :func:`_visibility_pairs`)."""
    x, y = nodes_u[:, 0], nodes_u[:, 1]
    pxr, pyr = np.nan_to_num(prev[:, 0] - x), np.nan_to_num(prev[:, 1] - y)
    qxr, qyr = np.nan_to_num(nxt[:, 0] - x), np.nan_to_num(nxt[:, 1] - y)
    out = np.zeros(i.size, dtype=bool)
    for start in range(0, i.size, _PAIR_CHUNK):
        a, b = i[start : start + _PAIR_CHUNK], j[start : start + _PAIR_CHUNK]
        dx, dy = x[b] - x[a], y[b] - y[a]
        ok = (dx * pyr[a] - dy * pxr[a]) * (dx * qyr[a] - dy * qxr[a]) >= 0
        ok &= (dx * pyr[b] - dy * pxr[b]) * (dx * qyr[b] - dy * qxr[b]) >= 0
        out[start : start + _PAIR_CHUNK] = ok
    return out


def _optional_class(node_kind: U8Array) -> U8Array:
    """0 for nodes every search uses; another value for each kind some searches leave out."""
    out = np.zeros(node_kind.shape, dtype=np.uint8)
    out[node_kind == NODE_TERRAIN] = 1
    out[node_kind == NODE_CLEARANCE] = 2
    return out


def _redundant(
    n: int, cand: IntArray, length: FloatArray, valid: BoolArray, params: RoadmapParams, optional: U8Array
) -> BoolArray:
    """Valid candidates that two strictly shorter valid candidates through another node
    replace at most ``prune_tolerance`` (relative) longer, ``optional_prune_tolerance`` for
    candidates with an optional end. Replacements only use shorter candidates, so dropping
    them all at once keeps every pair within ``(1 + tolerance)`` per level of nesting. A
    replacement may pass through an optional node (``optional`` > 0: one that some searches
    leave out) only when an end of the candidate is of the same optional class.
    """
    red = np.zeros(cand.shape[0], dtype=bool)
    vi = np.nonzero(valid)[0]
    tol_of = np.where(
        (optional[cand[:, 0]] > 0) | (optional[cand[:, 1]] > 0),
        params.optional_prune_tolerance,
        params.prune_tolerance,
    )
    if vi.size < 3 or not (tol_of > 0).any():
        return red
    if COMPILED:
        opt = optional.astype(np.int64)
        red[vi] = replaced_edges(n, cand[vi, 0], cand[vi, 1], length[vi], tol_of[vi], opt)
        return red
    a, b, ln = cand[vi, 0], cand[vi, 1], length[vi]
    # Directed adjacency sorted by (from, to), for neighbour lists and (from, to) look-ups.
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    dl = np.concatenate([ln, ln])
    order = np.lexsort((dst, src))
    src, dst, dl = src[order], dst[order], dl[order]
    key = src.astype(np.int64) * n + dst
    deg = np.bincount(src, minlength=n)
    start = np.cumsum(deg) - deg
    # Expand each edge over the neighbours of its end with the smaller degree.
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


# --------------------------------------------------------------------------- construction


@dataclass(slots=True)
class _Graph:
    """The mutable state of a roadmap being assembled."""

    nodes_u: FloatArray  # (N, 2) cell coordinates
    node_kind: U8Array
    cand: IntArray
    kind: U8Array
    length: FloatArray  # metres
    valid: BoolArray
    resolution: float
    terminal_xy: FloatArray  # (T, 2) world points, kept exactly
    redundant: BoolArray  # valid candidates left out of the edges (see _redundant)
    sides: FloatArray  # (N, 2, 2) each corner's neighbours along its outline (NaN: any direction)


def _validate_terminals(grid: SemanticGrid, terminals: npt.ArrayLike) -> FloatArray:
    pts = _points(terminals, "terminals")
    if pts.shape[0] == 0:
        raise RoadmapError("terminals is empty: a roadmap needs at least one terminal")
    return pts


def _validate_anchors(anchors: Sequence[int], n: int) -> tuple[int, ...]:
    out: list[int] = []
    for a in anchors:
        if isinstance(a, bool) or not isinstance(a, int | np.integer):
            raise RoadmapError(f"anchors must be terminal indices, got {a!r}")
        if not 0 <= int(a) < n:
            raise RoadmapError(f"anchor {int(a)} is not a terminal index (there are {n} terminals)")
        if int(a) not in out:
            out.append(int(a))
    return tuple(out)


def build_roadmap(
    grid: SemanticGrid, terminals: npt.ArrayLike, params: RoadmapParams, *, anchors: Sequence[int] = (0,)
) -> Roadmap:
    """Build the roadmap joining ``terminals`` ((T, 2) world xy) on ``grid``.

    ``anchors`` are the terminals every other one should reach (robot starts; default
    terminal 0); terminals that cannot are reported in ``unconnected`` with the reason.
    """
    if not isinstance(params, RoadmapParams):
        raise RoadmapError(f"params must be RoadmapParams, got {type(params).__name__}")
    pts = _validate_terminals(grid, terminals)
    n_term = pts.shape[0]
    anchor_t = _validate_anchors(anchors, n_term)
    if not params.uses_lattice:
        return _build_corner_graph(grid, pts, params, anchor_t)
    s = float(params.safety_distance)
    safe = grid.distance >= s
    step = _spacing_cells(grid, safe, params)
    nx, ny, x0, y0 = _lattice_layout(grid, step)
    lx, ly = np.meshgrid(np.arange(nx), np.arange(ny))
    lat_u = np.stack([x0 + lx.ravel() * step + 0.5, y0 + ly.ravel() * step + 0.5], axis=1).astype(np.float64)
    tu = _to_cells(grid, pts)
    pas_u = _passage_points(grid, safe, s, step, params.passage_width)
    nodes_u = np.concatenate([tu, lat_u, pas_u])
    node_kind = np.concatenate(
        [
            np.full(n_term, NODE_TERMINAL, np.uint8),
            np.full(lat_u.shape[0], NODE_WAYPOINT, np.uint8),
            np.full(pas_u.shape[0], NODE_PASSAGE, np.uint8),
        ]
    )
    p0 = n_term + lat_u.shape[0]
    reach = params.passage_radius * step
    pl_i, pl_j = _terminal_lattice_pairs(pas_u, nx, ny, x0, y0, step, reach, n_term).T
    pp_i, pp_j = _near_pairs(pas_u, pas_u, reach)
    pt_i, pt_j = _near_pairs(pas_u, tu, reach)
    keep = pp_i < pp_j
    pas_pairs = np.concatenate(
        [
            np.stack([pl_j, pl_i + p0], axis=1),
            np.stack([pp_i[keep] + p0, pp_j[keep] + p0], axis=1),
            np.stack([pt_j, pt_i + p0], axis=1),
        ]
    ).astype(np.intp)
    max_cells = None if params.max_terminal_edge is None else params.max_terminal_edge / grid.resolution
    groups = [
        (_terminal_pairs(tu, max_cells), CANDIDATE_TERMINAL_PAIR),
        (
            _terminal_lattice_pairs(tu, nx, ny, x0, y0, step, params.terminal_radius * step, n_term),
            CANDIDATE_TERMINAL_LATTICE,
        ),
        (_lattice_pairs(nx, ny, params.lattice_reach, n_term), CANDIDATE_LATTICE),
        (pas_pairs, CANDIDATE_PASSAGE),
    ]
    cand = np.concatenate([g for g, _ in groups]).astype(np.intp)
    kind = np.concatenate([np.full(g.shape[0], k, np.uint8) for g, k in groups])
    f = _make_field(grid, s)
    valid = _check_candidates(f, nodes_u, cand)
    length = np.hypot(*(nodes_u[cand[:, 1]] - nodes_u[cand[:, 0]]).T) * grid.resolution
    none = np.zeros_like(valid)
    sides = np.full((nodes_u.shape[0], 2, 2), np.nan)
    g = _Graph(nodes_u, node_kind, cand, kind, length, valid, grid.resolution, pts.copy(), none, sides)
    spacing = step * grid.resolution
    return _assemble(grid, params, f, safe, g, n_term, anchor_t, spacing, step, (ny, nx), (x0, y0))


def _corner_stride(grid: SemanticGrid, params: RoadmapParams) -> tuple[float, int]:
    """The corner margin in cells, and the step (cells) at which outlines are traced."""
    res = grid.resolution
    margin = 2.0 if params.corner_margin is None else params.corner_margin / res
    return margin, max(1, int((params.safety_distance / res + margin) * _TRACE_STEP))


#: Nodes of one kind: ``(points, prev, next, kind)``, the points with their sides' far ends
#: for the tangent test (NaN: any direction), in cell coordinates.
_Part = tuple[FloatArray, FloatArray, FloatArray, int]


def _ring_trace(grid: SemanticGrid, params: RoadmapParams, margin: float, ring: float) -> tuple[float, int]:
    """A clearance ring's margin (cells beyond the safety distance) and tracing stride."""
    ring_margin = margin + ring / grid.resolution
    return ring_margin, max(1, int((params.safety_distance / grid.resolution + ring_margin) * _TRACE_STEP))


def _outline_nodes(
    grid: SemanticGrid, f: _Field, tu: FloatArray, params: RoadmapParams, margin: float, stride: int
) -> tuple[list[_Part], list[_Part]]:
    """The corner graph's corners: those of the safe cells' outline and of terrain regions,
    and apart, each clearance ring's (traced as the safety outline is but ``ring`` metres
    beyond it)."""
    s = float(params.safety_distance)
    parts: list[_Part] = [(*_outline_corners(f, tu, _STAIR_RECESS), NODE_CORNER)]
    if params.terrain_corners:
        parts.append((*_terrain_corners(grid, margin, stride), NODE_TERRAIN))
    rings: list[_Part] = []
    for ring in params.clearance_rings:
        ring_margin, ring_stride = _ring_trace(grid, params, margin, ring)
        rings.append((*_obstacle_corners(grid, s, ring_margin, ring_stride, margin), NODE_CLEARANCE))
    return parts, rings


def _ring_gaps(grid: SemanticGrid, params: RoadmapParams, margin: float) -> list[_Part]:
    """For each clearance ring, the middle of every gap it closes over (no sides: any direction)."""
    s = float(params.safety_distance)
    out: list[_Part] = []
    for ring in params.clearance_rings:
        _, ring_stride = _ring_trace(grid, params, margin, ring)
        mv = _gap_points(grid, s + margin * grid.resolution, ring / grid.resolution, 2 * ring_stride)
        out.append((mv, np.full_like(mv, np.nan), np.full_like(mv, np.nan), NODE_CLEARANCE))
    return out


def _build_corner_graph(
    grid: SemanticGrid, pts: FloatArray, params: RoadmapParams, anchors: tuple[int, ...]
) -> Roadmap:
    s = float(params.safety_distance)
    res = grid.resolution
    n_term = pts.shape[0]
    f = _make_field(grid, s)
    margin, stride = _corner_stride(grid, params)
    tu = _to_cells(grid, pts)
    parts: list[_Part] = [(tu, np.full_like(tu, np.nan), np.full_like(tu, np.nan), NODE_TERMINAL)]
    # The gap points (one compiled pass over the grid, without the GIL) on another core where
    # there is one, the corners meanwhile on this thread.
    corners: list[tuple[list[_Part], list[_Part]]] = []
    gaps: list[list[_Part]] = []

    def run(lo: int, hi: int) -> None:
        for task in range(lo, hi):
            if task == 0:
                corners.append(_outline_nodes(grid, f, tu, params, margin, stride))
            else:
                gaps.append(_ring_gaps(grid, params, margin))

    in_parallel(run, 2, grid.width * grid.height)
    head, rings = corners[0]
    parts += head
    for ring_corners, ring_gaps in zip(rings, gaps[0], strict=True):
        parts += [ring_corners, ring_gaps]
    nodes_u = np.concatenate([p[0] for p in parts])
    prev = np.concatenate([p[1] for p in parts])
    nxt = np.concatenate([p[2] for p in parts])
    node_kind = np.concatenate([np.full(p[0].shape[0], p[3], np.uint8) for p in parts])
    clear = _box_min(f, nodes_u[:, 0], nodes_u[:, 1]) >= 0
    keep = clear | (np.arange(nodes_u.shape[0]) < n_term)  # corners that are not clear are dropped
    nodes_u, prev, nxt = (xy.compress(keep, axis=0) for xy in (nodes_u, prev, nxt))
    node_kind, clear = node_kind[keep], clear[keep]
    # Terminals and outline corners see each other at any distance (within edge_reach);
    # terrain corners and clearance rings, for some searches only, within optional_reach.
    spacing = math.sqrt(float(f.safe_cells) / max(int(np.count_nonzero(clear)), 1))
    reach = None if params.edge_reach is None else params.edge_reach * spacing
    reach_opt = None if params.optional_reach is None else params.optional_reach * spacing
    optional = _optional_class(node_kind)
    base, extra = clear & (optional == 0), clear & (optional > 0)
    if reach is None and COMPILED:
        # Every pair in one compiled loop, in order (the same pairs as below).
        far = math.inf if reach_opt is None else reach_opt
        cand = corner_pairs(nodes_u, prev, nxt, base, extra, far).astype(np.intp, copy=False)
    else:
        cand = _visibility_pairs(nodes_u, prev, nxt, base, reach)
        opt = np.nonzero(extra)[0]
        if opt.size:
            every = np.nonzero(clear)[0]
            if reach_opt is None:
                oi, ei = np.repeat(opt, every.size), np.tile(every, opt.size)
            else:
                oi, ei = _near_pairs(nodes_u[opt], nodes_u[every], reach_opt)
                oi, ei = opt[oi], every[ei]
            # Each pair once: an optional node with any other, or two optional ones in order.
            once = (oi != ei) & ((optional[ei] == 0) | (oi < ei))
            i, j = np.minimum(oi[once], ei[once]), np.maximum(oi[once], ei[once])
            ok = _tangent_at_both(nodes_u, prev, nxt, i, j)
            cand = np.concatenate([cand, np.stack([i[ok], j[ok]], axis=1)])
            cand = cand[np.lexsort((cand[:, 1], cand[:, 0]))]
    kind = np.full(cand.shape[0], CANDIDATE_VISIBLE, np.uint8)
    ends = nodes_u.take(cand, axis=0)  # (E, 2, 2): each candidate's end points
    valid, span = _check_measured(f, ends[:, 0], ends[:, 1])
    length = span * res
    redundant = _redundant(nodes_u.shape[0], cand, length, valid, params, optional)
    sides = np.stack([prev, nxt], axis=1)
    g = _Graph(nodes_u, node_kind, cand, kind, length, valid, res, pts.copy(), redundant, sides)
    return _assemble(grid, params, f, None, g, n_term, anchors, stride * res, 0, (0, 0), (0, 0))


def _check_candidates(f: _Field, nodes_u: FloatArray, cand: IntArray) -> BoolArray:
    """Validity of candidate edges; those with an endpoint touching unsafe cells fail at once."""
    clear = _box_min(f, nodes_u[:, 0], nodes_u[:, 1]) >= 0
    valid = np.zeros(cand.shape[0], dtype=bool)
    todo = np.nonzero(clear[cand[:, 0]] & clear[cand[:, 1]])[0]
    valid[todo] = _check_segments(f, nodes_u[cand[todo, 0]], nodes_u[cand[todo, 1]])
    return valid


def _components(n: int, edges: IntArray) -> IntArray:
    """Component of each node, numbered in the order of their smallest node (union-find)."""
    if COMPILED:
        return component_labels(n, edges[:, 0], edges[:, 1]).astype(np.intp, copy=False)
    g = sparse.csr_array((np.ones(edges.shape[0]), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = csgraph.connected_components(g, directed=False)
    return np.asarray(labels, dtype=np.intp)


def _assemble(
    grid: SemanticGrid,
    params: RoadmapParams,
    f: _Field,
    safe: BoolArray | None,
    g: _Graph,
    n_term: int,
    anchors: tuple[int, ...],
    spacing: float,
    step: int,
    lattice_shape: tuple[int, int],
    lattice_cell0: tuple[int, int],
) -> Roadmap:
    tu = g.nodes_u[:n_term]
    clearance = _terminal_clearance(grid, tu)
    term_ok = _box_min(f, tu[:, 0], tu[:, 1]) >= 0
    comp = _components(g.nodes_u.shape[0], g.cand.compress(g.valid & ~g.redundant, axis=0))
    tcomp = comp[:n_term][term_ok]
    if np.unique(tcomp).size > 1:
        labels, _ = ndimage.label(f.jump[1:-1, 1:-1] >= 0 if safe is None else safe)
        _bridge(f, g, comp, labels, n_term, term_ok, anchors)
        comp = _components(g.nodes_u.shape[0], g.cand.compress(g.valid & ~g.redundant, axis=0))
    else:
        labels = None
    unconnected = _unconnected(grid, params, tu, clearance, term_ok, comp, anchors, labels)
    res = grid.resolution
    nodes = np.asarray(grid.origin, dtype=np.float64) + g.nodes_u * res
    nodes[:n_term] = g.terminal_xy
    edge_candidate = np.nonzero(g.valid & ~g.redundant)[0].astype(np.intp)
    for arr in (
        nodes,
        g.nodes_u,
        g.node_kind,
        g.cand,
        g.kind,
        g.length,
        g.valid,
        g.redundant,
        g.sides,
        edge_candidate,
        comp,
        clearance,
    ):
        arr.setflags(write=False)
    edges = g.cand.take(edge_candidate, axis=0)
    edge_length = g.length[edge_candidate]
    edges.setflags(write=False)
    edge_length.setflags(write=False)
    terminal_nodes = np.arange(n_term, dtype=np.intp)
    terminal_nodes.setflags(write=False)
    return Roadmap(
        nodes=nodes,
        terminal_nodes=terminal_nodes,
        edges=edges,
        edge_length=edge_length,
        component=comp,
        unconnected=unconnected,
        params=params,
        grid=grid,
        node_cells=g.nodes_u,
        anchors=anchors,
        spacing=spacing,
        node_kind=g.node_kind,
        candidates=g.cand,
        candidate_kind=g.kind,
        candidate_length=g.length,
        candidate_valid=g.valid,
        edge_candidate=edge_candidate,
        terminal_clearance=clearance,
        lattice_shape=lattice_shape,
        lattice_cell0=lattice_cell0,
        lattice_step=step,
        candidate_redundant=g.redundant,
        node_sides=g.sides,
    )


def _terminal_clearance(grid: SemanticGrid, tu: FloatArray) -> FloatArray:
    """Smallest distance-field value over the cells each terminal touches (0 outside)."""
    d = grid.distance
    w, h = grid.width, grid.height
    off = np.array([-_EPS, _EPS])
    # (T, 2, 2): the cells at the corners of each terminal's box, by x offset then y offset.
    shape = (tu.shape[0], 2, 2)
    ix = np.broadcast_to(np.clip(np.floor(tu[:, 0, None] + off).astype(np.intp), -1, w)[:, :, None], shape)
    iy = np.broadcast_to(np.clip(np.floor(tu[:, 1, None] + off).astype(np.intp), -1, h)[:, None, :], shape)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    vals = np.where(inside, d[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)], 0.0)
    out: FloatArray = vals.reshape(-1, 4).min(axis=1)
    return out


def _unconnected(
    grid: SemanticGrid,
    params: RoadmapParams,
    tu: FloatArray,
    clearance: FloatArray,
    term_ok: BoolArray,
    comp: IntArray,
    anchors: tuple[int, ...],
    labels: npt.NDArray[np.int32] | None,
) -> tuple[Unconnected, ...]:
    s = params.safety_distance
    res = grid.resolution
    xy = np.asarray(grid.origin) + tu * res
    n = tu.shape[0]
    inside = (tu[:, 0] >= 0) & (tu[:, 0] < grid.width) & (tu[:, 1] >= 0) & (tu[:, 1] < grid.height)
    good_anchors = [a for a in anchors if term_ok[a]]
    anchor_comps = {int(comp[a]) for a in good_anchors}
    names = ", ".join(str(a) for a in anchors)
    what = f"terminal {names}" if len(anchors) == 1 else f"any of terminals {names}"
    out: list[Unconnected] = []

    def at(i: int) -> str:  # formatted only for the terminals reported
        return f"terminal {i} at ({xy[i, 0]:.2f}, {xy[i, 1]:.2f})"

    inside_l, ok_l, comp_l = inside.tolist(), term_ok.tolist(), comp[:n].tolist()
    for i in range(n):
        if not inside_l[i]:
            x1, y1 = grid.origin[0] + grid.width * res, grid.origin[1] + grid.height * res
            reason = (
                f"{at(i)} lies outside the map (x {grid.origin[0]:.2f} to {x1:.2f}, "
                f"y {grid.origin[1]:.2f} to {y1:.2f})"
            )
        elif not ok_l[i]:
            reason = f"{at(i)} is {clearance[i]:.2f} m from an obstacle, under the safety distance {s:.2f} m"
        elif not anchors or i in good_anchors:
            continue
        elif not good_anchors:
            reason = f"{at(i)} cannot reach {what}: no anchor terminal keeps the safety distance {s:.2f} m"
        elif comp_l[i] in anchor_comps:
            continue
        else:
            same_region = False
            if labels is not None:
                ix = min(int(tu[i, 0]), grid.width - 1)
                iy = min(int(tu[i, 1]), grid.height - 1)
                mine = labels[iy, ix]
                for a in good_anchors:
                    ax = min(int(tu[a, 0]), grid.width - 1)
                    ay = min(int(tu[a, 1]), grid.height - 1)
                    same_region |= bool(labels[ay, ax] == mine)
            if same_region:
                reason = f"{at(i)} is not joined to {what} by the roadmap at safety distance {s:.2f} m"
            else:
                reason = f"{at(i)} lies in a free region not connected to {what} at safety distance {s:.2f} m"
        out.append(Unconnected(i, reason))
    return tuple(out)


# --------------------------------------------------------------------------- bridging


def _bridge(
    f: _Field,
    g: _Graph,
    comp: IntArray,
    labels: npt.NDArray[np.int32],
    n_term: int,
    term_ok: BoolArray,
    anchors: tuple[int, ...],
) -> None:
    """Join, within each safe region, the components that hold terminals (adds to ``g``)."""
    from skimage.graph import MCP_Geometric

    u = g.nodes_u
    clear = _box_min(f, u[:, 0], u[:, 1]) >= 0
    cx = np.clip(np.floor(u[:, 0]).astype(np.intp), 0, f.width - 1)
    cy = np.clip(np.floor(u[:, 1]).astype(np.intp), 0, f.height - 1)
    region = np.where(clear, labels[cy, cx], 0)
    slices = ndimage.find_objects(labels)
    terms = np.nonzero(term_ok)[0]
    for r in np.unique(region[terms]).tolist():
        if r == 0:
            continue
        rt = terms[region[terms] == r]
        comps = np.unique(comp[rt])
        if comps.size < 2:
            continue
        base = next((int(comp[a]) for a in anchors if term_ok[a] and region[a] == r), int(comp[rt[0]]))
        sl = slices[r - 1]
        if sl is None:
            continue
        ys, xs = sl
        costs = np.where(labels[sl] == r, 1.0, np.inf)
        involved = np.nonzero((region == r) & np.isin(comp, comps))[0]
        inv_cell = (cy[involved] - ys.start) * costs.shape[1] + (cx[involved] - xs.start)
        order = np.argsort(inv_cell, kind="stable")
        cell_sorted = inv_cell[order]
        node_sorted = involved[order]
        is_base = comp[involved] == base
        starts = np.unique(inv_cell[is_base])
        ends = np.unique(inv_cell[~is_base])
        mcp = MCP_Geometric(costs, offsets=[[1, 0], [-1, 0], [0, 1], [0, -1]])
        start_rc = np.stack(np.unravel_index(starts, costs.shape), axis=1).tolist()
        end_rc = np.stack(np.unravel_index(ends, costs.shape), axis=1).tolist()
        cum, _ = mcp.find_costs(start_rc, end_rc)
        cum_flat = np.asarray(cum).ravel()
        for k in comps.tolist():
            if k == base:
                continue
            mine = involved[comp[involved] == k]
            mine_cell = (cy[mine] - ys.start) * costs.shape[1] + (cx[mine] - xs.start)
            c = cum_flat[mine_cell]
            if not np.isfinite(c).any():
                continue
            end = int(mine_cell[int(np.argmin(c))])
            path = np.asarray(mcp.traceback(np.unravel_index(end, costs.shape)), dtype=np.intp)
            flat = path[:, 0] * costs.shape[1] + path[:, 1]
            lo = np.searchsorted(cell_sorted, flat, side="left")
            hi = np.searchsorted(cell_sorted, flat, side="right")
            cnt = hi - lo
            pos = np.repeat(np.arange(flat.size), cnt)
            within = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            who = node_sorted[np.repeat(lo, cnt) + within]
            foreign = comp[who] != k
            if not foreign.any():
                continue
            a = int(pos[foreign].max())
            own_after = (~foreign) & (pos >= a)
            if not own_after.any():
                continue
            b = int(pos[own_after].min())
            f_node = int(who[foreign & (pos == a)].min())
            k_node = int(who[own_after & (pos == b)].min())
            inner = path[a + 1 : b]
            pts = np.concatenate(
                [
                    u[f_node][None, :],
                    np.stack([inner[:, 1] + xs.start + 0.5, inner[:, 0] + ys.start + 0.5], axis=1),
                    u[k_node][None, :],
                ]
            ).astype(np.float64)
            keep = _pull(f, pts)
            if keep is None:
                continue
            _add_bridge(g, pts[keep], f_node, k_node)


def _pull(f: _Field, pts: FloatArray) -> IntArray | None:
    """Indices of a greedy shortening of the polyline ``pts`` by checked straight segments."""
    keep = [0]
    a = 0
    m = pts.shape[0] - 1
    while a < m:
        bs = np.arange(a + 1, min(m, a + _PULL_WINDOW) + 1)
        ok = _check_segments(f, np.broadcast_to(pts[a], (bs.size, 2)).copy(), pts[bs])
        if not ok.any():
            return None
        a = int(bs[np.nonzero(ok)[0].max()])
        keep.append(a)
    return np.asarray(keep, dtype=np.intp)


def _add_bridge(g: _Graph, pts: FloatArray, f_node: int, k_node: int) -> None:
    """Append the bridge polyline ``pts`` (from node ``f_node`` to node ``k_node``) to ``g``."""
    n0 = g.nodes_u.shape[0]
    inner = pts[1:-1]
    ids = np.concatenate([[f_node], n0 + np.arange(inner.shape[0]), [k_node]]).astype(np.intp)
    g.nodes_u = np.concatenate([g.nodes_u, inner])
    g.node_kind = np.concatenate([g.node_kind, np.full(inner.shape[0], NODE_BRIDGE, np.uint8)])
    g.sides = np.concatenate([g.sides, np.full((inner.shape[0], 2, 2), np.nan)])
    n = g.nodes_u.shape[0]
    a, b = ids[:-1], ids[1:]
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    seg = pts[1:] - pts[:-1]
    length = np.hypot(seg[:, 0], seg[:, 1]) * g.resolution
    fresh = ~np.isin(pairs[:, 0] * n + pairs[:, 1], g.cand[:, 0] * n + g.cand[:, 1])
    g.cand = np.concatenate([g.cand, pairs[fresh]])
    g.kind = np.concatenate([g.kind, np.full(int(fresh.sum()), CANDIDATE_BRIDGE, np.uint8)])
    g.length = np.concatenate([g.length, length[fresh]])
    g.valid = np.concatenate([g.valid, np.ones(int(fresh.sum()), dtype=bool)])
    g.redundant = np.concatenate([g.redundant, np.zeros(int(fresh.sum()), dtype=bool)])


# --------------------------------------------------------------------------- queries


def sample_edges(roadmap: Roadmap, step: float) -> tuple[FloatArray, IntArray, FloatArray]:
    """Midpoints of equal pieces no longer than ``step`` along every edge.

    Returns ``(points (S, 2), edge index (S,), ds (S,))``: ``np.bincount(edge, f(points) *
    ds, minlength=E)`` integrates ``f`` along each edge (midpoint rule). Zero-length edges
    get no piece.
    """
    if isinstance(step, bool) or not isinstance(step, int | float) or not (math.isfinite(step) and step > 0):
        raise RoadmapError(f"step must be a positive number of metres, got {step!r}")
    e = roadmap.edges
    return sample_segments(roadmap.nodes[e[:, 0]], roadmap.nodes[e[:, 1]], float(step))


@dataclass(frozen=True, slots=True, eq=False)
class PairPaths:
    """Best paths between every pair of terminals for one set of edge weights.

    ``weight[i, j]`` is the summed edge weight of the path from terminal ``i`` to ``j``
    (``inf`` when there is none, 0 on the diagonal). The search ran on the edges of finite
    weight; ``active[k]`` is the roadmap node of search node ``k``, ``source[i]`` the search
    node of terminal ``i`` and ``predecessors[i, k]`` the previous search node on the path
    from terminal ``i`` to search node ``k`` (negative: none).
    """

    weight: FloatArray
    roadmap: Roadmap
    edge_weight: FloatArray
    active: IntArray
    source: IntArray
    predecessors: npt.NDArray[np.int32]
    _edge_cache: dict[str, IntArray] = field(default_factory=dict, init=False, repr=False)

    def _pair(self, i: int, j: int) -> tuple[int, int]:
        n = self.weight.shape[0]
        for name, v in (("i", i), ("j", j)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= int(v) < n:
                raise RoadmapError(f"{name} must be a terminal index in 0..{n - 1}, got {v!r}")
        return int(i), int(j)

    def node_path(self, i: int, j: int) -> IntArray:
        """Roadmap node indices from terminal ``i`` to terminal ``j``, both included."""
        i, j = self._pair(i, j)
        if not np.isfinite(self.weight[i, j]):
            raise RoadmapError(f"there is no path from terminal {i} to terminal {j}")
        row = self.predecessors[i]
        src = int(self.source[i])
        cur = int(self.source[j])
        out = [cur]
        for _ in range(row.size):
            if cur == src:
                break
            cur = int(row[cur])
            out.append(cur)
        else:  # pragma: no cover - the predecessor tree is acyclic
            raise RoadmapError(f"broken predecessor tree from terminal {i}")
        path: IntArray = self.active[np.asarray(out[::-1], dtype=np.intp)]
        return path

    def polyline(self, i: int, j: int) -> FloatArray:
        """(K, 2) points of the path from terminal ``i``'s point to terminal ``j``'s."""
        out: FloatArray = self.roadmap.nodes[self.node_path(i, j)]
        return out

    def accumulate(self, edge_values: npt.ArrayLike) -> FloatArray:
        """Sum of a per-edge quantity along each best path: (T, T), or (T, T, K) for (E, K) values.

        ``inf`` where there is no path, 0 on the diagonal. Each path's values are summed as
        pointer jumping over the shortest-path trees sums them (pairs, pairs of pairs, ...
        from the far end), compiled (:func:`planners.compiled_paths.path_sums`).
        """
        e = self.roadmap.edges.shape[0]
        try:
            v = np.asarray(edge_values, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise RoadmapError(f"edge_values must be numbers, one per edge: {err}") from None
        if v.ndim not in (1, 2) or v.shape[0] != e:
            raise RoadmapError(
                f"edge_values must have shape ({e},) or ({e}, K), one row per edge, got {v.shape}"
            )
        if np.isnan(v).any():
            k = int(np.argmax(np.isnan(v).reshape(e, -1 if e else 1).any(axis=1)))
            raise RoadmapError(f"edge_values[{k}] is NaN")
        t, m = self.predecessors.shape
        vv = v.reshape(e, 1) if v.ndim == 1 else v
        # Row e of ``table`` is edge e's values; the extra last row (zeros) is for "no edge".
        table = np.zeros((e + 1, vv.shape[1]), dtype=np.float64)
        table[:e] = vv
        into = self._edges().reshape(t, m)
        out = path_sums(
            np.ascontiguousarray(self.predecessors, dtype=np.int32),
            np.ascontiguousarray(into, dtype=np.int64),
            np.ascontiguousarray(self.source, dtype=np.int64),
            np.isfinite(self.weight),
            table,
        )
        result: FloatArray = out[..., 0] if v.ndim == 1 else out
        return result

    def _edges(self) -> IntArray:
        """The roadmap edge from each (tree, node)'s parent, flattened (E at roots and unreached
        nodes), computed once."""
        edge = self._edge_cache.get("edges")
        if edge is None:
            edge = _tree_edges(self)
            self._edge_cache["edges"] = edge  # one assignment: safe to share between threads
        return edge


def _tree_edges(pp: PairPaths) -> IntArray:
    """The roadmap edge from each (tree, node)'s parent, flattened; the number of edges, E,
    at roots and unreached nodes (row E of accumulate's value table is zeros)."""
    pred = pp.predecessors
    t, m = pred.shape
    e = pp.roadmap.edges.shape[0]
    has = pred >= 0
    if m * m <= _DENSE_EDGE_TABLE:
        edge = _dense_edge_ids(pp, pred, has)
    else:
        child = np.nonzero(has.ravel())[0]
        edge = np.full(t * m, -1, dtype=np.intp)
        v = (child % m).astype(np.intp)
        edge[child] = _tree_edge_ids(pp, pred.ravel()[child].astype(np.intp), v)
    out: IntArray = np.where(edge >= 0, edge, e).astype(np.intp)
    return out


def _dense_edge_ids(pp: PairPaths, pred: npt.NDArray[np.int32], has: BoolArray) -> IntArray:
    """Edge from each node's parent through an (M, M) table of search-node pairs."""
    rm = pp.roadmap
    m = pred.shape[1]
    compact = np.full(rm.nodes.shape[0], -1, dtype=np.int64)
    compact[pp.active] = np.arange(m)
    ea, eb = compact[rm.edges[:, 0]], compact[rm.edges[:, 1]]
    used = np.nonzero((ea >= 0) & (eb >= 0))[0]
    ea, eb = ea[used], eb[used]
    table = np.full(m * m, -1, dtype=np.int32)
    table[ea * m + eb] = used
    table[eb * m + ea] = used
    key = np.where(has, pred.astype(np.int64) * m + np.arange(m, dtype=np.int64)[None, :], 0)
    out: IntArray = np.where(has.ravel(), table[key.ravel()], -1).astype(np.intp)
    return out


def _tree_edge_ids(pp: PairPaths, p: IntArray, v: IntArray) -> IntArray:
    """Roadmap edge index joining search nodes ``p[k]`` and ``v[k]``.

    Edges between two lattice waypoints are found from the waypoints' index difference;
    every other edge has an irregular end (terminal, passage or bridge node) and is found
    in a dense (irregular node, search node) table, or by binary search when that would be
    large.
    """
    rm = pp.roadmap
    edges = rm.edges
    out = np.full(p.size, -1, dtype=np.intp)
    if edges.shape[0] == 0 or p.size == 0:
        return out
    n = rm.nodes.shape[0]
    active = pp.active
    m = active.size
    compact = np.full(n, -1, dtype=np.intp)
    compact[active] = np.arange(m, dtype=np.intp)
    ea, eb = compact[edges[:, 0]], compact[edges[:, 1]]
    used = (ea >= 0) & (eb >= 0)
    eid = np.nonzero(used)[0]
    ea, eb = ea[used], eb[used]
    lattice = rm.node_kind[active] == NODE_WAYPOINT
    irregular = np.nonzero(~lattice)[0]
    if irregular.size * m > 1 << 25:
        return _edge_ids_by_search(edges, n, active[p], active[v])
    irr_of = np.full(m, -1, dtype=np.intp)
    irr_of[irregular] = np.arange(irregular.size, dtype=np.intp)
    table = np.full((irregular.size, m), -1, dtype=np.intp)
    for x, y in ((ea, eb), (eb, ea)):
        ok = irr_of[x] >= 0
        table[irr_of[x[ok]], y[ok]] = eid[ok]
    # Lattice-lattice edges, keyed by the roadmap index difference of their ends.
    nx = rm.lattice_shape[1]
    diffs = np.unique(np.abs([oy * nx + ox for ox, oy in _OFFSETS[rm.params.lattice_reach]]))
    lut = np.full(int(diffs.max()) + 2, -1, dtype=np.intp)
    lut[diffs] = np.arange(diffs.size, dtype=np.intp)
    lat = lattice[ea] & lattice[eb]
    lo = np.minimum(edges[eid[lat], 0], edges[eid[lat], 1])
    code = lut[np.minimum(np.abs(edges[eid[lat], 1] - edges[eid[lat], 0]), lut.size - 1)]
    ltable = np.full((n, diffs.size), -1, dtype=np.intp)
    good = code >= 0
    ltable[lo[good], code[good]] = eid[lat][good]
    ip, iv = irr_of[p], irr_of[v]
    by_v = iv >= 0
    out[by_v] = table[iv[by_v], p[by_v]]
    by_p = ~by_v & (ip >= 0)
    out[by_p] = table[ip[by_p], v[by_p]]
    both = ~by_v & ~by_p
    a, b = active[p[both]], active[v[both]]
    q = lut[np.minimum(np.abs(b - a), lut.size - 1)]
    found = np.full(a.size, -1, dtype=np.intp)
    ok = q >= 0
    found[ok] = ltable[np.minimum(a, b)[ok], q[ok]]
    out[both] = found
    missing = np.nonzero(out < 0)[0]
    if missing.size:
        out[missing] = _edge_ids_by_search(edges, n, active[p[missing]], active[v[missing]])
    return out


def _edge_ids_by_search(edges: IntArray, n: int, a: IntArray, b: IntArray) -> IntArray:
    out = np.full(a.size, -1, dtype=np.intp)
    if edges.shape[0] == 0 or a.size == 0:
        return out
    keys = edges[:, 0] * n + edges[:, 1]
    order = np.argsort(keys)
    sk = keys[order]
    q = np.minimum(a, b) * n + np.maximum(a, b)
    at = np.minimum(np.searchsorted(sk, q), sk.size - 1)
    found = sk[at] == q
    out[found] = order[at[found]]
    return out


def shortest_paths(roadmap: Roadmap, edge_weight: npt.ArrayLike) -> PairPaths:
    """All-pairs best paths between terminals for non-negative per-edge weights.

    One Dijkstra per terminal over the sparse graph (:func:`planners.compiled_paths.dijkstra_trees`,
    whose trees and ties are ``scipy.sparse.csgraph.dijkstra``'s); edges of infinite weight
    are left out.
    """
    e = roadmap.edges.shape[0]
    try:
        w = np.asarray(edge_weight, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise RoadmapError(f"edge_weight must be numbers, one per edge: {err}") from None
    if w.shape != (e,):
        raise RoadmapError(f"edge_weight must have shape ({e},), one weight per edge, got {w.shape}")
    bad = np.isnan(w) | (w < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise RoadmapError(f"edge_weight[{k}] is {w[k]}: weights must be non-negative numbers")
    n = roadmap.nodes.shape[0]
    t = roadmap.n_terminals
    used = np.nonzero(np.isfinite(w))[0]
    ends = roadmap.edges[used]
    is_active = np.zeros(n, dtype=bool)
    is_active[roadmap.terminal_nodes] = True
    is_active[ends.ravel()] = True
    active = np.nonzero(is_active)[0].astype(np.intp)
    compact = np.full(n, -1, dtype=np.intp)
    compact[active] = np.arange(active.size, dtype=np.intp)
    a, b = compact[ends[:, 0]], compact[ends[:, 1]]
    m = active.size
    ww = w[used]
    indptr, indices, data, labels = _csr(a, b, ww, used, m)
    source = compact[roadmap.terminal_nodes]
    dist, pred, into = dijkstra_trees(indptr, indices, data, labels, source.astype(np.int64), none=e)
    weight = dist[:, source].reshape(t, t)
    np.fill_diagonal(weight, 0.0)
    for arr in (weight, active, source):
        arr.setflags(write=False)
    w_ro = w.copy()
    w_ro.setflags(write=False)
    pp = PairPaths(
        weight=weight,
        roadmap=roadmap,
        edge_weight=w_ro,
        active=active,
        source=source,
        predecessors=pred,
    )
    edge: IntArray = into.astype(np.intp, copy=False).reshape(-1)  # E at roots and unreached nodes
    pp._edge_cache["edges"] = edge
    return pp


def _csr(
    a: IntArray, b: IntArray, weight: FloatArray, edge: IntArray, m: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], FloatArray, npt.NDArray[np.int64]]:
    """Both directions of the edges ``a[k] - b[k]`` (weight ``weight[k]``, roadmap edge
    ``edge[k]``) as a CSR graph on ``m`` nodes, each row's entries by column, as scipy stores
    them: ``(indptr, indices, weights, edge of each entry)``. Of parallel edges the lightest
    is kept."""
    rows = np.concatenate([a, b]).astype(np.int64)
    cols = np.concatenate([b, a]).astype(np.int64)
    ww = np.concatenate([weight, weight])
    ee = np.concatenate([edge, edge]).astype(np.int64)
    key = rows * m + cols
    order = np.argsort(key, kind="stable")
    sk = key[order]
    if sk.size > 1 and bool((sk[1:] == sk[:-1]).any()):
        order = np.lexsort((ee, ww, key))
        sk = key[order]
        first = np.ones(sk.size, dtype=bool)
        first[1:] = sk[1:] != sk[:-1]
        order = order[first]
    indptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[order], minlength=m), out=indptr[1:])
    return (
        indptr,
        np.ascontiguousarray(cols[order]),
        np.ascontiguousarray(ww[order]),
        np.ascontiguousarray(ee[order]),
    )


# --------------------------------------------------------------------------- local updates


def _segments_hit_box(p: FloatArray, q: FloatArray, x0: float, x1: float, y0: float, y1: float) -> BoolArray:
    """Whether each segment ``p -> q`` meets the closed box ``[x0, x1] x [y0, y1]`` (Liang-Barsky)."""
    d = q - p
    t0 = np.zeros(p.shape[0])
    t1 = np.ones(p.shape[0])
    ok = np.ones(p.shape[0], dtype=bool)
    sides = (
        (-d[:, 0], p[:, 0] - x0),
        (d[:, 0], x1 - p[:, 0]),
        (-d[:, 1], p[:, 1] - y0),
        (d[:, 1], y1 - p[:, 1]),
    )
    for pk, qk in sides:
        par = pk == 0
        ok &= ~(par & (qk < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = qk / np.where(par, 1.0, pk)
        t0 = np.where(~par & (pk < 0), np.maximum(t0, r), t0)
        t1 = np.where(~par & (pk > 0), np.minimum(t1, r), t1)
    out: BoolArray = ok & (t0 <= t1)
    return out


def _touching(nodes_u: FloatArray, cand: IntArray, flips: BoolArray) -> BoolArray:
    """Candidates whose segment comes within a cell of a cell in ``flips`` (a superset)."""
    grown = ndimage.binary_dilation(flips, structure=np.ones((3, 3), dtype=bool))
    labels, n = ndimage.label(grown, structure=np.ones((3, 3), dtype=bool))
    boxes = [b for b in ndimage.find_objects(labels) if b is not None]
    if n > 64:
        ys, xs = np.nonzero(grown)
        boxes = [(slice(int(ys.min()), int(ys.max()) + 1), slice(int(xs.min()), int(xs.max()) + 1))]
    p = nodes_u[cand[:, 0]]
    q = nodes_u[cand[:, 1]]
    hit = np.zeros(cand.shape[0], dtype=bool)
    for ys_, xs_ in boxes:
        x0, x1 = float(xs_.start) - 1.0, float(xs_.stop) + 1.0
        y0, y1 = float(ys_.start) - 1.0, float(ys_.stop) + 1.0
        todo = np.nonzero(~hit)[0]
        hit[todo] = _segments_hit_box(p[todo], q[todo], x0, x1, y0, y1)
    return hit


def update_roadmap(roadmap: Roadmap, grid: SemanticGrid, changed_cells: npt.ArrayLike) -> Roadmap:
    """The roadmap on the new map ``grid``, where the cells ``changed_cells`` ((K, 2) of
    ``[ix, iy]``) changed class.

    Only candidates that cross cells whose safety changed are re-checked; components are
    re-bridged if needed. Every candidate ends up as valid as a fresh build with the same
    spacing would decide; untouched edges keep their nodes, lengths and candidate index.
    """
    old = roadmap.grid
    if (grid.width, grid.height) != (old.width, old.height):
        raise RoadmapError(
            f"the new map is {grid.width} x {grid.height} cells, the roadmap's is {old.width} x {old.height}"
        )
    if grid.resolution != old.resolution or grid.origin != old.origin:
        raise RoadmapError(
            f"the new map's resolution/origin ({grid.resolution}, {grid.origin}) differ from the "
            f"roadmap's ({old.resolution}, {old.origin})"
        )
    try:
        cc = np.asarray(changed_cells)
    except (TypeError, ValueError) as err:
        raise RoadmapError(f"changed_cells must be an array of [ix, iy] cells: {err}") from None
    if cc.size == 0:
        cc = cc.reshape(0, 2)
    if cc.ndim != 2 or cc.shape[1] != 2:
        raise RoadmapError(f"changed_cells must have shape (K, 2) of [ix, iy], got {cc.shape}")
    integral = np.issubdtype(cc.dtype, np.integer) or (
        np.issubdtype(cc.dtype, np.floating)
        and bool(np.isfinite(cc).all())
        and bool((cc == np.round(cc)).all())
    )
    if cc.size and not integral:
        raise RoadmapError("changed_cells must hold integer cell indices [ix, iy]")
    cc = cc.astype(np.intp)
    out_of = (cc[:, 0] < 0) | (cc[:, 0] >= grid.width) | (cc[:, 1] < 0) | (cc[:, 1] >= grid.height)
    if out_of.any():
        k = int(np.argmax(out_of))
        raise RoadmapError(
            f"changed_cells[{k}] = {cc[k].tolist()} lies outside the {grid.width} x {grid.height} grid"
        )
    listed = np.zeros((grid.height, grid.width), dtype=bool)
    listed[cc[:, 1], cc[:, 0]] = True
    unlisted = (old.obstacle_mask != grid.obstacle_mask) & ~listed
    if unlisted.any():
        iy, ix = (int(v[0]) for v in np.nonzero(unlisted))
        raise RoadmapError(f"cell [{ix}, {iy}] changed between obstacle and free but is not in changed_cells")
    params = roadmap.params
    s = params.safety_distance
    safe = grid.distance >= s
    flips = safe != (old.distance >= s)
    f = _make_field(grid, s)
    res = grid.resolution
    nodes_u = roadmap.node_cells.copy()
    n_term = roadmap.n_terminals
    valid = roadmap.candidate_valid.copy()
    if flips.any():
        redo = np.nonzero(_touching(nodes_u, roadmap.candidates, flips))[0]
        valid[redo] = _check_candidates(f, nodes_u, roadmap.candidates[redo])
    g = _Graph(
        nodes_u,
        roadmap.node_kind.copy(),
        roadmap.candidates.copy(),
        roadmap.candidate_kind.copy(),
        roadmap.candidate_length.copy(),
        valid,
        res,
        roadmap.nodes[:n_term].copy(),
        np.zeros_like(valid),
        roadmap.node_sides,
    )
    if not params.uses_lattice:
        g.redundant = _redundant(
            nodes_u.shape[0], g.cand, g.length, valid, params, _optional_class(g.node_kind)
        )
    return _assemble(
        grid,
        params,
        f,
        safe,
        g,
        n_term,
        roadmap.anchors,
        roadmap.spacing,
        roadmap.lattice_step,
        roadmap.lattice_shape,
        roadmap.lattice_cell0,
    )
