"""Plans in the ``choral.plan/1`` layout read from files and scored on our evaluator.

``../shared/reference/paper_code_plans/<map>_<het|hom>.plan.json`` holds the plans the paper's
own code makes on its maps. :func:`load_plan_file` reads one through the project's schema
(:mod:`planners.schema`): an unknown key or a value of the wrong type is refused with the file
and the key path. :func:`score_plan_file` scores every robot's path with
:func:`planners.costs.route_metrics`, the function that scores our own plans, on the map's
exact Euclidean distance field, and measures how close each path comes to an obstacle
(:func:`closest_approach`), so that both sides are judged by the same code on the same field.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
from pydantic import Field, TypeAdapter
from scipy import ndimage

from planners.costs import RouteMetrics, route_metrics
from planners.errors import PlanningError
from planners.files import FileProblem, read_text
from planners.geometry import sample_segments
from planners.grid import SemanticGrid
from planners.planning import Plan
from planners.schema import FILE_CONFIG, Problem, one_of, report, validate
from planners.targets import Target
from planners.team import Platform, RobotSpec, Team

PLAN_SCHEMA_NAME = "choral.plan/1"
#: The folder of the paper code's plans, under the bench's reference folder.
PAPER_CODE_PLANS = "paper_code_plans"
#: Largest plan file read (bytes): a cave plan's polylines run to a few hundred KiB.
MAX_PLAN_FILE = 16 << 20

Point = Annotated[tuple[float, float], Field(description="[x, y] in metres")]
NonNegative = Annotated[float, Field(ge=0)]


class PlanFileError(PlanningError, ValueError):
    """A plan file that cannot be read or does not fit the map and team; names the file.

    A :class:`~planners.errors.PlanningError`, so that ``choral bench`` reports it and exits 2.
    """


@dataclass(frozen=True, slots=True)
class PlanTarget:
    """One ``targets`` entry: the depot or a task, where it is and where it is inspected from."""

    __pydantic_config__ = FILE_CONFIG

    id: Annotated[int, Field(ge=0)]
    xy: Point
    kind: Annotated[str, one_of(("depot", "task"))]
    inspect_xy: Point | None = None


@dataclass(frozen=True, slots=True)
class PlanRobot:
    """One ``robots`` entry: the robot, its targets in visiting order and its path polyline."""

    __pydantic_config__ = FILE_CONFIG

    name: Annotated[str, Field(min_length=1)]
    platform: Platform
    speed: Annotated[float, Field(gt=0, description="a positive number of m/s")]
    targets: tuple[Annotated[int, Field(ge=0)], ...]
    path: Annotated[tuple[Point, ...], Field(description="a list of [x, y] points in metres")]
    distance_m: NonNegative
    time_s: NonNegative
    traversability_risk: Annotated[float, Field(ge=0, le=1)]
    collision_risk: Annotated[float, Field(ge=0, le=1)]
    start: Point | None = None
    cost: float | None = None


@dataclass(frozen=True, slots=True)
class PlanUnserved:
    __pydantic_config__ = FILE_CONFIG

    id: Annotated[int, Field(ge=0)]
    reason: str = ""


@dataclass(frozen=True, slots=True)
class PlanMap:
    """The ``map`` entry our own plans carry: the grid they were planned on."""

    __pydantic_config__ = FILE_CONFIG

    source: str
    resolution: Annotated[float, Field(gt=0)]
    origin: Point
    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]
    safety_distance: Annotated[float, Field(gt=0)]


@dataclass(frozen=True, slots=True)
class PlanFile:
    """A ``choral.plan/1`` document: what ``choral plan`` writes, and the paper code's plans."""

    __pydantic_config__ = FILE_CONFIG

    schema: Annotated[str, one_of((PLAN_SCHEMA_NAME,))]
    method: Annotated[str, one_of(("het", "hom"))]
    targets: Annotated[tuple[PlanTarget, ...], Field(min_length=1)]
    robots: Annotated[tuple[PlanRobot, ...], Field(min_length=1)]
    unserved: tuple[PlanUnserved, ...] = ()
    map: PlanMap | None = None
    worst: Mapping[str, float] | None = None
    objective: float | None = None
    timings_ms: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        ids = [t.id for t in self.targets]
        if len(set(ids)) != len(ids):
            raise ValueError("target ids must be unique")
        known = set(ids)
        for r in self.robots:
            missing = sorted(set(r.targets) - known)
            if missing:
                raise ValueError(f"robot {r.name!r} visits targets {missing} that the plan does not list")

    def team_key(self) -> str:
        """The paper's team this plan is for: "ga" (one of each) or "2g2a"."""
        aerial = sum(r.platform is Platform.AERIAL for r in self.robots)
        ground = len(self.robots) - aerial
        return {(1, 1): "ga", (2, 2): "2g2a"}.get((aerial, ground), f"{ground}g{aerial}a")


PLAN_FILE_SCHEMA = TypeAdapter(PlanFile)


def plan_from_dict(doc: object, source: str) -> PlanFile:
    """The plan a parsed ``choral.plan/1`` document describes; :class:`PlanFileError` lists its problems."""
    problems: list[Problem] = []
    plan = validate(PLAN_FILE_SCHEMA, doc, problems, table="an object")
    if plan is None:
        raise PlanFileError(report(source, problems))
    return plan


def load_plan_file(path: Path) -> PlanFile:
    """The plan in the JSON file ``path``; :class:`PlanFileError` names the file and what is wrong."""
    try:
        text = read_text(path, limit=MAX_PLAN_FILE)
    except FileProblem as e:
        raise PlanFileError(str(e)) from None
    try:
        doc: Any = json.loads(text)
    except json.JSONDecodeError as e:
        raise PlanFileError(f"{path}: not JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None
    return plan_from_dict(doc, str(path))


# --------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------

#: Closest approach: samples per cell along a path.
CLEARANCE_SAMPLES_PER_CELL = 4


@dataclass(frozen=True, slots=True)
class RobotScore:
    """One robot's path on our evaluator, and the least clearance it keeps (m)."""

    name: str
    metrics: RouteMetrics
    closest_m: float


@dataclass(frozen=True, slots=True)
class PlanScore:
    """A plan on our evaluator: each robot's score, the team's worst, the least clearance."""

    robots: tuple[RobotScore, ...]

    @property
    def worst(self) -> RouteMetrics:
        return RouteMetrics.worst([r.metrics for r in self.robots])

    @property
    def closest_m(self) -> float:
        """The least clearance over the team; ``inf`` if no path left its start's margin."""
        return min((r.closest_m for r in self.robots), default=float("inf"))

    def figures(self) -> tuple[float, float, float]:
        """The worst time, traversability and collision probabilities over the team."""
        w = self.worst
        return (w.time_s, w.traversability_risk, w.collision_risk)

    def as_dict(self) -> dict[str, float | None]:
        """The figures of a Table II cell: the worst over the team, and the closest approach."""
        w = self.worst
        return {
            "distance_m": w.distance_m,
            "time_s": w.time_s,
            "traversability_risk": w.traversability_risk,
            "collision_risk": w.collision_risk,
            "closest_m": self.closest_m if np.isfinite(self.closest_m) else None,
        }


def closest_approach(grid: SemanticGrid, path: npt.ArrayLike, *, safety_distance: float = 0.0) -> float:
    """The smallest distance-field value on ``path`` (m), at its vertices and at samples a
    quarter cell apart between them; ``inf`` for an empty path.

    The field is the evaluator's (a point takes its cell's distance, the one the roadmap keeps
    ``safety_distance`` on). A path that starts closer than ``safety_distance`` to an obstacle
    (a depot inside the margin) is measured beyond that distance from its start, where it
    has had the room to step out.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return float("inf")  # JSON: None
    points = p
    if len(p) > 1:
        between, _, _ = sample_segments(p[:-1], p[1:], grid.resolution / CLEARANCE_SAMPLES_PER_CELL)
        points = np.concatenate([p, between])
    if float(grid.distance_at(p[0])) < safety_distance:
        points = points[np.hypot(*(points - p[0]).T) > safety_distance]
    return float(grid.distance_at(points).min()) if len(points) else float("inf")


def score_path(
    grid: SemanticGrid, robot: RobotSpec, path: npt.ArrayLike, *, safety_distance: float = 0.0
) -> RobotScore:
    """``robot`` following ``path`` on our evaluator, and its closest approach."""
    return RobotScore(
        robot.name,
        route_metrics(grid, robot, path),
        closest_approach(grid, path, safety_distance=safety_distance),
    )


def score_plan(plan: Plan, grid: SemanticGrid) -> PlanScore:
    """Our own plan, scored exactly as :func:`score_plan_file` scores a file's."""
    s = plan.safety_distance
    return PlanScore(tuple(score_path(grid, r.robot, r.path, safety_distance=s) for r in plan.robots))


def _robot_for(index: int, entry: PlanRobot, team: Team, source: str) -> RobotSpec:
    try:
        robot = team.robot(entry.name)
    except KeyError:
        names = ", ".join(r.name for r in team.robots)
        raise PlanFileError(
            f"{source}: robots[{index}].name: {entry.name!r} is not in the team ({names})"
        ) from None
    if robot.platform is not entry.platform or not np.isclose(robot.speed, entry.speed):
        raise PlanFileError(
            f"{source}: robots[{index}]: a {entry.platform.value} robot at {entry.speed:g} m/s, "
            f"expected the team's {robot.platform.value} robot {robot.name!r} at {robot.speed:g} m/s"
        )
    return robot


def _check_map(plan: PlanFile, grid: SemanticGrid, source: str) -> None:
    """A plan that says which grid it was made on must be scored on that grid."""
    m = plan.map
    if m is None:
        return
    if (m.width, m.height) != (grid.width, grid.height) or not np.isclose(m.resolution, grid.resolution):
        raise PlanFileError(
            f"{source}: map: planned on {m.width} x {m.height} cells of {m.resolution:g} m, expected "
            f"{grid.source}'s {grid.width} x {grid.height} cells of {grid.resolution:g} m"
        )


def score_plan_file(
    plan: PlanFile, grid: SemanticGrid, team: Team, *, safety_distance: float, source: str = "<plan>"
) -> PlanScore:
    """Every robot's path in ``plan`` scored as the ``team``'s robot of that name on ``grid``.

    The file's own figures are ignored: the path alone is scored.
    """
    _check_map(plan, grid, source)
    return PlanScore(
        tuple(
            score_path(grid, _robot_for(i, r, team, source), r.path, safety_distance=safety_distance)
            for i, r in enumerate(plan.robots)
        )
    )


def plan_paths(folder: Path, map_name: str, methods: Sequence[str] = ("hom", "het")) -> dict[str, Path]:
    """Method -> ``<folder>/<map>_<method>.plan.json``, for the files that are there."""
    found = {m: folder / f"{map_name}_{m}.plan.json" for m in methods}
    return {m: p for m, p in found.items() if p.is_file()}


def open_edge(grid: SemanticGrid) -> SemanticGrid:
    """``grid`` with a distance field of its own obstacles only: beyond its edge is not an obstacle.

    Our evaluator's field counts the outside of the map as obstacle (a robot never plans off the
    map); the orchard and forest maps have no wall along their edges, and plans that run along
    an edge are scored on this field too, to show what the edge counts for.
    """
    obstacles = grid.obstacle_mask
    field = np.asarray(ndimage.distance_transform_edt(~obstacles), dtype=np.float64) * grid.resolution
    if not obstacles.any():
        field[:] = np.inf
    field.setflags(write=False)
    return replace(grid, distance=field)


@dataclass(frozen=True, slots=True)
class PlanCell:
    """One plan's Table II cell: on our evaluator, and with the map's edge open."""

    score: PlanScore
    open_edge: PlanScore

    def as_dict(self) -> dict[str, Any]:
        return {**self.score.as_dict(), "open_edge": self.open_edge.as_dict()}


def paper_code_cells(
    folder: Path,
    map_name: str,
    grid: SemanticGrid,
    *,
    teams: Mapping[str, Team],
    safety_distance: float,
) -> dict[str, dict[str, PlanCell]]:
    """Team -> method -> the paper code's plan on ``map_name`` scored on our evaluator, for the
    plan files in ``folder`` whose team is one of ``teams``; :class:`PlanFileError` for a bad one."""
    out: dict[str, dict[str, PlanCell]] = {}
    edge = open_edge(grid)
    for method, path in plan_paths(folder, map_name).items():
        plan = load_plan_file(path)
        if plan.method != method:
            raise PlanFileError(f"{path}: method: {plan.method!r}, expected {method!r} (the file's name)")
        key = plan.team_key()
        if key not in teams:
            continue
        team = teams[key]
        score = score_plan_file(plan, grid, team, safety_distance=safety_distance, source=str(path))
        opened = score_plan_file(plan, edge, team, safety_distance=safety_distance, source=str(path))
        out.setdefault(key, {})[method] = PlanCell(score, opened)
    return out


def our_cell(plan: Plan, grid: SemanticGrid) -> PlanCell:
    """Our plan's Table II cell, scored as :func:`paper_code_cells` scores the paper code's."""
    return PlanCell(score_plan(plan, grid), score_plan(plan, open_edge(grid)))


def routes_in_team_order(
    plan: PlanFile, team: Team, targets: Sequence[Target], *, tolerance: float
) -> list[list[int]]:
    """Each of ``team``'s robots' targets in ``plan``'s visiting order, as ids of ``targets``
    (matched by position within ``tolerance`` metres); a target without a match is left out."""
    ours = np.array([t.xy for t in targets], dtype=np.float64).reshape(-1, 2)
    ids: dict[int, int] = {}
    for t in plan.targets:
        if len(ours) == 0:
            break
        d = np.hypot(ours[:, 0] - t.xy[0], ours[:, 1] - t.xy[1])
        j = int(np.argmin(d))
        if d[j] <= tolerance:
            ids[t.id] = targets[j].id
    by_name = {r.name: r for r in plan.robots}
    return [
        [ids[t] for t in by_name[r.name].targets if t in ids] if r.name in by_name else []
        for r in team.robots
    ]
