"""Blocked areas: places robots must keep out of, stamped into the map before planning.

An operator blocks a passage (a fallen tree, a parked vehicle), a ground robot's planner
fails in front of an obstacle the map does not show, a mission file names keep-out zones.
Each is a :class:`BlockedArea`, a circle or a polygon in the planning frame, for every robot
or only for those of one platform (a drone flies over what stops a ground robot).

:func:`blocked_cost_model` plans around them: robots are grouped by the areas that apply to
them, each group's paths come from the map with those areas made obstacles, and the groups'
per-robot costs are merged into one cost model over the same terminals. A target none of
the robots can reach any more is named unserved with the areas that cut it off.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from .costs import Method
from .errors import AreaError
from .grid import BLOCKED_CLASS, CellKind, GridClass, SemanticGrid
from .planning import CostModel, UnservedTarget, build_cost_model, robot_starts
from .schema import FILE_CONFIG
from .targets import Target
from .team import Platform, Team

Point = tuple[float, float]
#: Which of some points (an ``(N, 2)`` array) are where a robot is not to come.
Near = Callable[[npt.NDArray[np.float64]], npt.NDArray[np.bool_]]


@dataclass(frozen=True, slots=True)
class BlockedArea:
    """A circle (``centre``, ``radius`` in metres) or a polygon (three or more vertices), for
    every robot (``platform`` None) or those of one platform."""

    __pydantic_config__ = FILE_CONFIG

    centre: Point | None = None
    radius: float = 0.0
    polygon: tuple[Point, ...] = ()
    platform: Platform | None = None

    def __post_init__(self) -> None:
        if (self.centre is None) == (not self.polygon):
            raise AreaError("a blocked area is either a circle (centre and radius) or a polygon")
        if self.centre is not None and not (
            all(math.isfinite(v) for v in self.centre) and math.isfinite(self.radius) and self.radius > 0
        ):
            raise AreaError(f"a blocked circle needs a finite centre and a positive radius, got {self}")
        if self.polygon and (
            len(self.polygon) < 3 or not all(math.isfinite(v) for p in self.polygon for v in p)
        ):
            raise AreaError(f"a blocked polygon needs three or more finite vertices, got {self.polygon}")

    def applies_to(self, platform: Platform) -> bool:
        return self.platform is None or self.platform is platform

    def to_dict(self) -> dict[str, object]:
        """The area as a mission file writes it."""
        if self.centre is not None:
            out: dict[str, object] = {"centre": list(self.centre), "radius": self.radius}
        else:
            out = {"polygon": [list(p) for p in self.polygon]}
        if self.platform is not None:
            out["platform"] = self.platform.value
        return out

    def describe(self) -> str:
        who = "" if self.platform is None else f" for {self.platform.value} robots"
        if self.centre is not None:
            x, y = self.centre
            return f"within {self.radius:g} m of ({x:g}, {y:g}){who}"
        return f"the polygon of {len(self.polygon)} vertices{who}"

    def within(self, points: npt.NDArray[np.float64], margin: float = 0.0) -> npt.NDArray[np.bool_]:
        """Which ``points`` (an ``(N, 2)`` array) lie in the area or within ``margin`` metres of it."""
        x, y = points[:, 0], points[:, 1]
        if self.centre is not None:
            near = np.hypot(x - self.centre[0], y - self.centre[1])
            out: npt.NDArray[np.bool_] = near <= self.radius + margin
            return out
        return _inside_polygon(x, y, self.polygon) | (_outline_distance(x, y, self.polygon) <= margin)

    def cells(self, grid: SemanticGrid) -> npt.NDArray[np.bool_]:
        """The cells the area touches: every cell whose square meets the circle or the polygon
        (for a polygon, also those whose centre is within half a diagonal of its outline)."""
        out = np.zeros(grid.labels.shape, dtype=bool)
        (y0, x0), box = self.cells_in_box(grid)
        out[y0 : y0 + box.shape[0], x0 : x0 + box.shape[1]] = box
        return out

    def cells_in_box(self, grid: SemanticGrid) -> tuple[tuple[int, int], npt.NDArray[np.bool_]]:
        """:meth:`cells` within the area's bounding box on the grid: ``((row, column) of the
        box's first cell, the box's mask)``; an empty box for an area off the map."""
        res = grid.resolution
        if self.centre is not None:
            lo = (self.centre[0] - self.radius, self.centre[1] - self.radius)
            hi = (self.centre[0] + self.radius, self.centre[1] + self.radius)
        else:
            poly = np.asarray(self.polygon, dtype=np.float64)
            lo, hi = tuple(poly.min(axis=0) - res), tuple(poly.max(axis=0) + res)
        x0 = min(max(math.floor((lo[0] - grid.origin[0]) / res) - 1, 0), grid.width)
        y0 = min(max(math.floor((lo[1] - grid.origin[1]) / res) - 1, 0), grid.height)
        x1 = min(max(math.floor((hi[0] - grid.origin[0]) / res) + 2, x0), grid.width)
        y1 = min(max(math.floor((hi[1] - grid.origin[1]) / res) + 2, y0), grid.height)
        cx = grid.origin[0] + (np.arange(x0, x1) + 0.5) * res
        cy = grid.origin[1] + (np.arange(y0, y1) + 0.5) * res
        half = 0.5 * res
        if self.centre is not None:
            # Distance from the centre to the nearest point of each cell's square.
            dx = np.maximum(np.abs(cx - self.centre[0]) - half, 0.0)
            dy = np.maximum(np.abs(cy - self.centre[1]) - half, 0.0)
            return (y0, x0), dy[:, None] ** 2 + dx[None, :] ** 2 <= self.radius**2
        px, py = np.meshgrid(cx, cy)
        inside = _inside_polygon(px, py, self.polygon)
        # Cells the outline comes within half a cell's diagonal of count too (a little more
        # than the squares the outline crosses: a blocked area errs on the safe side).
        return (y0, x0), inside | (_outline_distance(px, py, self.polygon) <= half * math.sqrt(2.0))


def _inside_polygon(
    px: npt.NDArray[np.float64], py: npt.NDArray[np.float64], poly: Sequence[Point]
) -> npt.NDArray[np.bool_]:
    inside = np.zeros(px.shape, dtype=bool)
    n = len(poly)
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        crosses = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (px < x_at)
    return inside


def _outline_distance(
    px: npt.NDArray[np.float64], py: npt.NDArray[np.float64], poly: Sequence[Point]
) -> npt.NDArray[np.float64]:
    """Each point's distance to the polygon's outline."""
    out = np.full(px.shape, np.inf)
    n = len(poly)
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((px - x0) * dx + (py - y0) * dy) / (dx * dx + dy * dy or 1.0), 0.0, 1.0)
        out = np.minimum(out, np.hypot(px - (x0 + t * dx), py - (y0 + t * dy)))
    return out


#: Stretches of a path within this many metres of the nearest one to a robot are each taken
#: as where the robot may be on it (a path that comes back the way it went passes twice).
ON_PATH_M = 0.5
#: The spacing of the points :func:`entry_ahead` tests along a path, in metres.
ENTRY_STEP_M = 0.05


def entry_ahead(
    path: Sequence[Point],
    at: Point,
    reach_m: float,
    comes_into: Near,
) -> float | None:
    """How far a robot at ``at`` following ``path`` (a polyline) goes before it comes to a
    point where ``comes_into`` (of an ``(N, 2)`` array of points) is true, looking ``reach_m``
    metres ahead: 0.0 when it is at one already, None when it comes to none that far.

    Where the robot is on the path is known only from ``at``: each stretch of the path within
    :data:`ON_PATH_M` of the nearest approach to it is taken as a place it may be, the robot
    goes there straight, and the nearest entry ahead of any of them counts."""
    here = np.asarray([at], dtype=np.float64)
    if comes_into(here)[0]:
        return 0.0
    pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return None
    if len(pts) == 1:
        pts = np.concatenate([pts, pts])
    a, d = pts[:-1], pts[1:] - pts[:-1]
    t = np.clip(((here - a) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-18), 0.0, 1.0)
    foot = a + t[:, None] * d
    off = np.hypot(*(foot - here).T)
    best: float | None = None
    for k in np.nonzero(off <= off.min() + ON_PATH_M)[0]:
        ahead = np.concatenate([here, foot[k : k + 1], pts[k + 1 :]])
        run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ahead, axis=0).T))])
        s = np.arange(0.0, min(reach_m, float(run[-1])) + ENTRY_STEP_M, ENTRY_STEP_M)
        s = np.minimum(s, min(reach_m, float(run[-1])))
        inside = comes_into(np.stack([np.interp(s, run, ahead[:, 0]), np.interp(s, run, ahead[:, 1])], 1))
        if inside.any():
            first = float(s[int(np.argmax(inside))])
            best = first if best is None else min(best, first)
    return best


def block_grid(grid: SemanticGrid, areas: Sequence[BlockedArea]) -> SemanticGrid:
    """``grid`` with every cell the areas touch turned into an obstacle of class ``blocked``."""
    if not areas:
        return grid
    from .grid import make_grid

    b = block_grid_labels(grid, areas)
    return make_grid(
        b.labels, b.classes, resolution=b.resolution, origin=b.origin, depot=b.depot, source=b.source
    )


def block_grid_labels(grid: SemanticGrid, areas: Sequence[BlockedArea]) -> SemanticGrid:
    """``grid``'s labels and classes with the areas blocked, its distance field NOT updated (for
    callers that update it themselves, as :func:`block_grid` does in full)."""
    if not areas:
        return grid
    classes = list(grid.classes)
    try:
        index = grid.class_index(BLOCKED_CLASS)
    except KeyError:
        used = {c.value for c in classes}
        value = next(v for v in range(255, -1, -1) if v not in used)
        classes.append(GridClass(value, BLOCKED_CLASS, CellKind.OBSTACLE))
        index = len(classes) - 1
    labels = grid.labels.copy()
    for area in areas:
        (y0, x0), box = area.cells_in_box(grid)
        labels[y0 : y0 + box.shape[0], x0 : x0 + box.shape[1]][box] = index
    labels.setflags(write=False)
    return replace(grid, labels=labels, classes=tuple(classes))


def blocked_cost_model(
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    blocks: Mapping[int, BlockedArea],
    *,
    method: Method = Method.HETEROGENEOUS,
    safety_distance: float,
    starts: Sequence[Point] | None = None,
) -> CostModel:
    """The cost model of :func:`build_cost_model`, each robot's paths and costs taken on the map
    with the areas that apply to it blocked. Targets that some robot can still reach are
    left to the solver (unreachable arcs cost ``inf`` for the others); those no robot can
    reach are unserved, naming the areas that cut them off."""
    starts = tuple(starts) if starts is not None else robot_starts(grid, team)
    groups: dict[tuple[int, ...], list[int]] = {}
    for k, robot in enumerate(team.robots):
        key = tuple(sorted(i for i, a in blocks.items() if a.applies_to(robot.platform)))
        groups.setdefault(key, []).append(k)
    models: dict[tuple[int, ...], CostModel] = {}
    for key in groups:
        blocked = block_grid(grid, [blocks[i] for i in key])
        models[key] = build_cost_model(
            blocked, team, targets, method=method, safety_distance=safety_distance, starts=starts
        )
    first = next(iter(models.values()))
    if len(models) == 1 and not next(iter(models)):
        return first
    distance = first.distance.copy()
    cost = first.cost.copy()
    paths = list(first.paths)
    for key, members in groups.items():
        for k in members:
            distance[k] = models[key].distance[k]
            cost[k] = models[key].cost[k]
            paths[k] = models[key].paths[k]
    # A target is unserved when it is so in every group; say which areas cut it off.
    unserved_by_group = [{u.id: u.reason for u in m.unserved} for m in models.values()]
    common = set.intersection(*(set(u) for u in unserved_by_group))
    unserved = explain_unserved(
        [UnservedTarget(tid, unserved_by_group[0][tid]) for tid in sorted(common)],
        grid,
        blocks,
        targets,
        starts,
        safety_distance,
    )
    return replace(
        first,
        grid=grid,
        distance=distance,
        cost=cost,
        paths=tuple(paths),
        unserved=tuple(unserved),
    )


def explain_unserved(
    unserved: Sequence[UnservedTarget],
    grid: SemanticGrid,
    blocks: Mapping[int, BlockedArea],
    targets: Sequence[Target],
    starts: Sequence[Point],
    safety_distance: float,
) -> tuple[UnservedTarget, ...]:
    """``unserved`` with the reason of each target that blocked areas cut off from every start
    naming those areas (the others as they are)."""
    if not blocks or not unserved:
        return tuple(unserved)
    regions = _Regions(grid, safety_distance)
    out = []
    for u in unserved:
        cutting = _cutting_areas(grid, blocks, targets[u.id], starts, regions)
        reason = (
            f"cut off by blocked area {', '.join(map(str, cutting))}: {u.reason}" if cutting else u.reason
        )
        out.append(UnservedTarget(u.id, reason))
    return tuple(out)


def reached_from(
    grid: SemanticGrid, points: Mapping[int, Point], starts: Sequence[Point], safety_distance: float
) -> frozenset[int]:
    """The points (by id) that share a region of cells keeping ``safety_distance`` with some
    start on ``grid``."""
    if not points or not starts:
        return frozenset()
    regions = _Regions(grid, safety_distance).base
    out = set()
    for pid, xy in points.items():
        ix, iy, inside = grid.cells_of(np.asarray([xy, *starts]))
        if bool(inside[0]) and _joined(regions, ix, iy, inside):
            out.add(pid)
    return frozenset(out)


class _Regions:
    """4-connected regions of cells that keep the safety distance, on the map and on the map
    with each single area blocked (computed once each, when first asked)."""

    def __init__(self, grid: SemanticGrid, safety_distance: float) -> None:
        self.grid = grid
        self.safety = safety_distance
        self.base = self._label(grid)
        self._alone: dict[int, npt.NDArray[np.int32]] = {}

    def _label(self, grid: SemanticGrid) -> npt.NDArray[np.int32]:
        labels, _ = ndimage.label(grid.distance >= self.safety)
        return np.asarray(labels, dtype=np.int32)

    def without(self, i: int, area: BlockedArea) -> npt.NDArray[np.int32]:
        if i not in self._alone:
            self._alone[i] = self._label(block_grid(self.grid, [area]))
        return self._alone[i]


def _joined(
    regions: npt.NDArray[np.int32],
    ix: npt.NDArray[np.intp],
    iy: npt.NDArray[np.intp],
    ok: npt.NDArray[np.bool_],
) -> bool:
    """Whether point 0 shares a region with any of the other points inside the map."""
    r = regions[iy, ix]
    return bool(r[0]) and bool(np.any(r[1:][ok[1:]] == r[0]))


def _cutting_areas(
    grid: SemanticGrid,
    blocks: Mapping[int, BlockedArea],
    target: Target,
    starts: Sequence[Point],
    regions: _Regions,
) -> list[int]:
    """The areas without which ``target`` would share a safe region with some robot's start
    (all of them when it takes more than one to cut it off), or none if the map alone does."""
    if target.inspect_xy is None:
        return []
    ix, iy, inside = grid.cells_of(np.asarray([target.inspect_xy, *starts]))
    if not bool(inside[0]) or not _joined(regions.base, ix, iy, inside):
        return []
    out = [
        i
        for i, area in sorted(blocks.items())
        if area.cells(grid)[iy[0], ix[0]] or not _joined(regions.without(i, area), ix, iy, inside)
    ]
    return out or sorted(blocks)
