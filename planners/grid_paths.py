"""Shortest safe paths on the fine grid itself: the reference roadmap paths are judged by.

The graph is the grid's safe cells (``distance >= safety``), each joined to its 16 neighbours
(the axial, diagonal and knight's moves) by the straight segment between cell centres. A
move is kept only when every cell its segment touches (cells are closed squares, as in the
roadmap's edge test) is safe, so every grid path is itself a path the roadmap's edges could
take. A 16-connected path is at most about 2.7% longer than the shortest path through the
same cells in any direction, so a shortest roadmap path is no longer than the grid's.

A point's grid path starts at the centre of the cell holding it: the reference length from
``p`` to ``q`` is ``|p - centre(p)| + grid length + |centre(q) - q|``, the length of a path
that keeps the safety distance whenever ``p`` and ``q`` lie in safe cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.sparse import csgraph

from .grid import FloatArray, IntArray, SemanticGrid

BoolArray = npt.NDArray[np.bool_]

__all__ = ["GridPaths", "grid_paths", "grid_shortest_lengths", "swept_cells"]

#: One of each +- pair of the 16-neighbourhood's moves (dx, dy).
MOVES: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2))
_TOUCH = 1e-9  # cells: a segment this close to a cell touches it
_SOURCES_PER_SEARCH = 8  # sources searched at once (each keeps a row over every safe cell)


def swept_cells(dx: int, dy: int) -> tuple[tuple[int, int], ...]:
    """Cells ``(cx, cy)``, relative to the start cell, that the segment from the start cell's
    centre to the centre of cell ``(dx, dy)`` touches (closed squares)."""
    return tuple(
        (cx, cy)
        for cx in range(min(0, dx) - 1, max(0, dx) + 2)
        for cy in range(min(0, dy) - 1, max(0, dy) + 2)
        if _segment_meets_square(0.5, 0.5, dx + 0.5, dy + 0.5, cx, cy)
    )


def _segment_meets_square(x0: float, y0: float, x1: float, y1: float, cx: int, cy: int) -> bool:
    """Whether the segment meets the closed unit square at ``(cx, cy)`` grown by ``_TOUCH``."""
    t0, t1 = 0.0, 1.0
    dx, dy = x1 - x0, y1 - y0
    for p, q in (
        (-dx, x0 - (cx - _TOUCH)),
        (dx, (cx + 1 + _TOUCH) - x0),
        (-dy, y0 - (cy - _TOUCH)),
        (dy, (cy + 1 + _TOUCH) - y0),
    ):
        if p == 0:
            if q < 0:
                return False
            continue
        r = q / p
        if p < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
    return t0 <= t1


def _move_ok(safe: BoolArray, dx: int, dy: int) -> BoolArray:
    """(H, W): whether the move ``(dx, dy)`` from each cell stays on safe cells."""
    h, w = safe.shape
    pad = 3
    padded = np.zeros((h + 2 * pad, w + 2 * pad), dtype=bool)
    padded[pad:-pad, pad:-pad] = safe
    ok = safe.copy()
    for cx, cy in swept_cells(dx, dy):
        ok &= padded[pad + cy : pad + cy + h, pad + cx : pad + cx + w]
    return ok


@dataclass(frozen=True, slots=True, eq=False)
class GridPaths:
    """The 16-connected graph of a grid's safe cells (see the module docstring).

    ``node_of_cell[iy, ix]`` is the graph node of a safe cell (-1 elsewhere).
    """

    grid: SemanticGrid
    safety_distance: float
    node_of_cell: npt.NDArray[np.int64]
    graph: sparse.csr_array

    def lengths(self, sources: npt.ArrayLike, targets: npt.ArrayLike) -> FloatArray:
        """(S, T) reference lengths in metres from each source point to each target point
        (world xy); ``inf`` where a point lies outside the grid or in an unsafe cell, or no
        grid path joins them."""
        src = np.asarray(sources, dtype=np.float64).reshape(-1, 2)
        dst = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        sn, s_off = self._nodes(src)
        tn, t_off = self._nodes(dst)
        out = np.full((src.shape[0], dst.shape[0]), np.inf)
        good = np.nonzero(sn >= 0)[0]
        reach = tn >= 0
        for start in range(0, good.size, _SOURCES_PER_SEARCH):
            rows = good[start : start + _SOURCES_PER_SEARCH]
            dist = csgraph.dijkstra(self.graph, directed=False, indices=sn[rows])
            dist = np.asarray(dist, dtype=np.float64).reshape(rows.size, -1)
            out[np.ix_(rows, np.nonzero(reach)[0])] = dist[:, tn[reach]]
        out *= self.grid.resolution
        out += s_off[:, None] + t_off[None, :]
        return out

    def _nodes(self, xy: FloatArray) -> tuple[IntArray, FloatArray]:
        """The graph node of each point's cell (-1: none), and the distance to its centre."""
        ix, iy, inside = self.grid.cells_of(xy)
        node = np.where(inside, self.node_of_cell[iy, ix], -1).astype(np.intp)
        off = np.hypot(*(self.grid.centres(ix, iy) - xy).T) if xy.size else np.zeros(0)
        return node, np.asarray(off, dtype=np.float64)


def grid_paths(grid: SemanticGrid, safety_distance: float) -> GridPaths:
    """The 16-connected safe-cell graph of ``grid`` at ``safety_distance`` metres."""
    safe = grid.distance >= safety_distance
    h, w = safe.shape
    node_of_cell = np.full((h, w), -1, dtype=np.int64)
    n = int(np.count_nonzero(safe))
    node_of_cell[safe] = np.arange(n, dtype=np.int64)
    rows: list[npt.NDArray[np.int64]] = []
    cols: list[npt.NDArray[np.int64]] = []
    vals: list[FloatArray] = []
    for dx, dy in MOVES:
        iy, ix = np.nonzero(_move_ok(safe, dx, dy))
        rows.append(node_of_cell[iy, ix])
        cols.append(node_of_cell[iy + dy, ix + dx])
        vals.append(np.full(iy.size, math.hypot(dx, dy)))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    graph = sparse.csr_array((v, (r, c)), shape=(n, n))
    return GridPaths(grid, float(safety_distance), node_of_cell, graph)


def grid_shortest_lengths(
    grid: SemanticGrid, safety_distance: float, sources: npt.ArrayLike, targets: npt.ArrayLike
) -> FloatArray:
    """(S, T) reference lengths from ``sources`` to ``targets`` (see :class:`GridPaths`)."""
    return grid_paths(grid, safety_distance).lengths(sources, targets)
