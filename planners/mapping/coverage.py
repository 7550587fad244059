"""Coverage flights: a lawn-mower (boustrophedon) pattern over a convex polygon.

Sweep lines run east-west; their spacing is the camera's ground footprint across them times
``1 - side_overlap``. Each line is clipped to the polygon and flown in alternating directions.
Frames are then taken at a regular spacing along the path (:func:`frame_positions`), the
footprint along track times ``1 - forward_overlap``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .errors import MappingError
from .frames import PinholeCamera

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class CoveragePlan:
    """The waypoints of a coverage flight and the spacings it was built with (metres)."""

    waypoints: tuple[Point, ...]
    altitude: float
    line_spacing: float
    frame_spacing: float

    @property
    def length(self) -> float:
        return path_length(self.waypoints)


def path_length(waypoints: Sequence[Point]) -> float:
    """Metres along the polyline through ``waypoints``."""
    w = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    return float(np.hypot(*np.diff(w, axis=0).T).sum())


def _check_polygon(polygon: Sequence[Point]) -> npt.NDArray[np.float64]:
    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.isfinite(p).all():
        raise MappingError(f"the survey polygon must be at least 3 finite (x, y) vertices, got {p.shape}")
    x, y = p[:, 0], p[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    if abs(area2) < 1e-12:
        raise MappingError("the survey polygon has no area")
    if area2 < 0:
        p = p[::-1]
    e = np.roll(p, -1, axis=0) - p
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    if (cross < -1e-9 * float(np.abs(e).max()) ** 2).any():
        raise MappingError("the survey polygon must be convex")
    return p


def rectangle(x0: float, y0: float, x1: float, y1: float) -> tuple[Point, ...]:
    """An axis-aligned rectangle as a polygon (counter-clockwise)."""
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def _clip_line(p: npt.NDArray[np.float64], y: float) -> tuple[float, float] | None:
    """The x-interval where the horizontal line at ``y`` crosses the convex polygon ``p``."""
    a, b = p, np.roll(p, -1, axis=0)
    ya, yb = a[:, 1], b[:, 1]
    crosses = (np.minimum(ya, yb) <= y) & (y <= np.maximum(ya, yb)) & (ya != yb)
    if not crosses.any():
        return None
    t = (y - ya[crosses]) / (yb[crosses] - ya[crosses])
    xs = a[crosses, 0] + t * (b[crosses, 0] - a[crosses, 0])
    return float(xs.min()), float(xs.max())


def coverage_path(
    polygon: Sequence[Point],
    camera: PinholeCamera,
    *,
    altitude: float,
    side_overlap: float = 0.6,
    forward_overlap: float = 0.7,
    margin: float = 0.0,
    extend_edges: bool = False,
) -> CoveragePlan:
    """A lawn-mower pattern covering ``polygon`` from ``altitude`` with a nadir ``camera``.

    The first and last lines sit half a footprint inside the polygon's southern and northern
    extremes (so the footprint just reaches them); ``margin`` (metres) extends each line beyond
    the polygon's edge at both ends. With ``extend_edges`` the pattern reaches out far enough
    that the polygon's edges are seen as many times as its interior (lines up to half a
    footprint less half a spacing beyond them, and the frames as far past the line ends).
    """
    for name, v in (("side_overlap", side_overlap), ("forward_overlap", forward_overlap)):
        if not (math.isfinite(v) and 0.0 <= v < 1.0):
            raise MappingError(f"{name} must lie in [0, 1), got {v!r}")
    if not (math.isfinite(margin) and margin >= 0):
        raise MappingError(f"margin must be >= 0 metres, got {margin!r}")
    p = _check_polygon(polygon)
    across, along = camera.footprint(altitude)
    # Lines run along x (east-west); the image's width spans x, its height spans y.
    spacing = along * (1.0 - side_overlap)
    frame_spacing = across * (1.0 - forward_overlap)
    y_lo, y_hi = float(p[:, 1].min()), float(p[:, 1].max())
    if extend_edges:
        # The outermost lines' centres go half a footprint less half a spacing beyond the edges.
        grow_y = along - spacing / 2.0
        y_lo, y_hi = y_lo - grow_y, y_hi + grow_y
        margin += (across - frame_spacing) / 2.0
    span = y_hi - y_lo
    n_lines = max(1, math.ceil((span - along) / spacing) + 1) if span > along else 1
    if n_lines == 1:
        ys = np.array([(y_lo + y_hi) / 2.0])
    else:
        first, last = y_lo + along / 2.0, y_hi - along / 2.0
        ys = np.linspace(first, last, n_lines)
    waypoints: list[Point] = []
    for i, y in enumerate(ys):
        seg = _clip_line(p, float(np.clip(y, p[:, 1].min(), p[:, 1].max())))
        if seg is None:
            continue
        x0, x1 = seg[0] - margin, seg[1] + margin
        if i % 2:
            x0, x1 = x1, x0
        waypoints += [(x0, float(y)), (x1, float(y))]
    return CoveragePlan(
        tuple(waypoints), float(altitude), float(ys[1] - ys[0]) if n_lines > 1 else 0.0, frame_spacing
    )


def frame_positions(waypoints: Sequence[Point], spacing: float) -> npt.NDArray[np.float64]:
    """Points every ``spacing`` metres along the polyline (both ends included), ``(N, 2)``.

    Each leg is split evenly, so every leg's ends (the line ends) get a frame.
    """
    if not (math.isfinite(spacing) and spacing > 0):
        raise MappingError(f"frame spacing must be a positive number of metres, got {spacing!r}")
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 1:
        raise MappingError(f"waypoints must be a sequence of (x, y), got shape {w.shape}")
    if w.shape[0] == 1:
        return w.copy()
    out = [w[:1]]
    for a, b in itertools.pairwise(w):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / spacing))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)
