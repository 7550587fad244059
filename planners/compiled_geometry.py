"""Compiled loops of the roadmap's geometry (numba).

Each kernel is the loop form of a vectorised numpy routine of :mod:`planners.roadmap` and
gives the same answers on every input (the same floating-point operations in the same
order): the segment clearance check (:func:`segments_clear_cells`), the peeling of the
outline's staircase (:func:`peel_staircase`), the tangent test over all node pairs
(:func:`tangent_pairs`) and the search for edges that two shorter ones replace
(:func:`replaced_edges`).

Kernels take contiguous arrays of few dtypes (float64 points, float32 jump field, int64
indices, bool flags), so each compiles once (and is cached on disk).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

F64Array = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]
I64Array = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

__all__ = ["peel_staircase", "replaced_edges", "segments_clear_cells", "tangent_pairs"]

# The segment check's constants (the same as planners.roadmap's).
EPS = 1e-6  # cells: how close to an unsafe cell counts as touching it
CHUNK = 1 << 16  # segments traced in lockstep
PREFILTER_SAMPLES = 8
PREFILTER_LENGTH = 24.0
MAX_TRACE_STEPS = 64
FEW_LEFT = 512
MIN_TRACE_STEPS = 8


# --------------------------------------------------------------------------- segment checks


@numba.njit(cache=True, inline="always")
def _cell(v: float, n: int) -> int:  # pragma: no cover - compiled
    """Padded-field index of the cell ``floor(v)`` along an axis of ``n`` cells."""
    fv = np.floor(v)
    if fv < -1.0:
        fv = -1.0
    elif fv > n:
        fv = float(n)
    return int(fv) + 1


@numba.njit(cache=True, inline="always")
def _box_min(jump: F32Array, x: float, y: float) -> float:  # pragma: no cover - compiled
    """Smallest jump over the cells within ``EPS`` of ``(x, y)``."""
    w = jump.shape[1] - 2
    h = jump.shape[0] - 2
    x0 = _cell(x - EPS, w)
    x1 = _cell(x + EPS, w)
    y0 = _cell(y - EPS, h)
    y1 = _cell(y + EPS, h)
    return float(min(min(jump[y0, x0], jump[y0, x1]), min(jump[y1, x0], jump[y1, x1])))


@numba.njit(cache=True)
def _finish(
    jump: F32Array, px: float, py: float, dx: float, dy: float, t0: float, t1: float
) -> bool:  # pragma: no cover - compiled
    """Whether the ray piece ``p + t d``, ``t`` in ``[t0, t1]``, is clear: the cells around
    its start and around every crossing of a cell boundary."""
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
        if _box_min(jump, px + t * dx, py + t * dy) < 0:
            return False
    for k in range(nyc):
        line = fya + 1 + k if dy > 0 else fya - k
        t = (line - py) / dy
        if _box_min(jump, px + t * dx, py + t * dy) < 0:
            return False
    return True


@numba.njit(cache=True)
def _segments_clear(jump: F32Array, p: F64Array, q: F64Array, out: BoolArray) -> None:  # pragma: no cover
    n = p.shape[0]
    w = jump.shape[1] - 2
    h = jump.shape[0] - 2
    live = np.empty(min(n, CHUNK), dtype=np.int64)
    tt = np.empty(min(n, CHUNK), dtype=np.float64)
    for start in range(0, n, CHUNK):
        stop = min(n, start + CHUNK)
        na = 0
        for i in range(start, stop):
            ok = _box_min(jump, p[i, 0], p[i, 1]) >= 0 and _box_min(jump, q[i, 0], q[i, 1]) >= 0
            out[i] = ok
            dx = q[i, 0] - p[i, 0]
            dy = q[i, 1] - p[i, 1]
            length = math.hypot(dx, dy)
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
            live[na] = i
            tt[na] = 0.0
            na += 1
        # Sphere tracing in lockstep: each round moves every live segment by its jump (or
        # to its next cell boundary), as long as many are left.
        steps = 0
        while na > 0 and steps < MAX_TRACE_STEPS and not (steps >= MIN_TRACE_STEPS and na < FEW_LEFT):
            steps += 1
            m = 0
            for k in range(na):
                i = live[k]
                dx = q[i, 0] - p[i, 0]
                dy = q[i, 1] - p[i, 1]
                big = math.hypot(dx, dy)
                ux = dx / big
                uy = dy / big
                t = tt[k]
                x = p[i, 0] + t * ux
                y = p[i, 1] + t * uy
                j = _box_min(jump, x, y)
                if j < 0:
                    out[i] = False
                    continue
                sgx = -EPS if ux < 0 else EPS
                sgy = -EPS if uy < 0 else EPS
                ofx = 1.0 if ux >= 0 else 0.0
                ofy = 1.0 if uy >= 0 else 0.0
                ivx = math.inf if ux == 0 else 1.0 / ux
                ivy = math.inf if uy == 0 else 1.0 / uy
                ex = (np.floor(x + sgx) + ofx - x) * ivx
                ey = (np.floor(y + sgy) + ofy - y) * ivy
                t = t + max(j, min(ex, ey))
                if t < big:
                    live[m] = i
                    tt[m] = t
                    m += 1
            na = m
        for k in range(na):
            i = live[k]
            dx = q[i, 0] - p[i, 0]
            dy = q[i, 1] - p[i, 1]
            big = math.hypot(dx, dy)
            out[i] = _finish(jump, p[i, 0], p[i, 1], dx / big, dy / big, tt[k], big)


def segments_clear_cells(jump: F32Array, p: F64Array, q: F64Array) -> BoolArray:
    """Whether each segment ``p[i] -> q[i]`` (cell coordinates) keeps clear of unsafe cells.

    ``jump`` is the roadmap's padded jump field (``(H + 2, W + 2)`` float32, ``-1`` where
    unsafe): the endpoints' cells, then a few samples along long segments, then sphere
    tracing (in lockstep over chunks of segments, as the numpy check does), and every cell
    boundary crossing of what is left.
    """
    pc = np.ascontiguousarray(p, dtype=np.float64)
    qc = np.ascontiguousarray(q, dtype=np.float64)
    out = np.zeros(pc.shape[0], dtype=np.bool_)
    if pc.shape[0]:
        _segments_clear(np.ascontiguousarray(jump, dtype=np.float32), pc, qc, out)
    return out
