"""The planning pipeline: targets, roadmap, per-robot costs, routing, evaluation.

:func:`build_cost_model` does everything up to the cost matrices, so a replan can reuse
it; :func:`solve_plan` routes the team over it and scores the result; :func:`plan_mission`
does both.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from .costs import (
    Method,
    RouteMetrics,
    route_metrics,
    safety_cost,
    search_arc_cost,
    segment_risk_integrals,
    terrain_matters,
)
from .errors import TeamError
from .grid import SemanticGrid
from .roadmap import (
    NODE_CLEARANCE,
    NODE_TERRAIN,
    PairPaths,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    shortest_paths,
)
from .routing import RoutingOptions, RoutingProblem, RoutingSolution, solve_routing
from .targets import Target, TargetKind, TargetParams, find_targets, way_out
from .team import RobotSpec, Team

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PlanParams:
    """Everything a plan depends on besides the map and the team."""

    method: Method = Method.HETEROGENEOUS
    safety_distance: float = 0.4
    time_limit_s: float = 5.0
    seed: int = 0
    engine: Literal["ortools", "pyvrp"] = "pyvrp"
    eps: float | None = None
    min_samples: int = 1
    standoff: float = 0.0
    waypoint_spacing: float | None = None

    def target_params(self) -> TargetParams:
        return TargetParams(
            safety_distance=self.safety_distance,
            eps=self.eps,
            min_samples=self.min_samples,
            standoff=self.standoff,
        )


@dataclass(frozen=True, slots=True)
class UnservedTarget:
    id: int
    reason: str


@dataclass(frozen=True, slots=True)
class RobotPlan:
    """One robot's part of a plan: the targets it visits in order and the path it takes."""

    robot: RobotSpec
    start: tuple[float, float]
    targets: tuple[int, ...]
    path: tuple[tuple[float, float], ...]
    reached_at: tuple[int, ...]  # index into ``path`` of each target's inspection point, in order
    metrics: RouteMetrics
    cost: float


@dataclass(frozen=True, slots=True, eq=False)
class Plan:
    method: Method
    targets: tuple[Target, ...]
    robots: tuple[RobotPlan, ...]
    unserved: tuple[UnservedTarget, ...]
    worst: RouteMetrics
    objective: float
    safety_distance: float
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    #: Robots that can reach none of the targets to visit from where they start, and why.
    stranded: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True, eq=False)
class CostModel:
    """A map, a team and its targets turned into per-robot paths and arc costs.

    Terminals are the roadmap points between which paths are computed: the targets'
    inspection points, then any robot start that is not one of them.
    """

    grid: SemanticGrid
    team: Team
    method: Method
    targets: tuple[Target, ...]
    starts: tuple[tuple[float, float], ...]
    terminal_of_target: Mapping[int, int]
    start_terminals: tuple[int, ...]
    roadmap: Roadmap
    paths: tuple[PairPaths, ...]
    distance: FloatArray
    cost: FloatArray
    unserved: tuple[UnservedTarget, ...]
    timings_ms: Mapping[str, float]

    @property
    def target_of_terminal(self) -> dict[int, int]:
        return {t: i for i, t in self.terminal_of_target.items()}


@contextmanager
def _stopwatch(timings: dict[str, float], name: str) -> Iterator[None]:
    """Add the block's wall time, in milliseconds, to ``timings[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + (time.perf_counter() - t0) * 1000.0


def robot_starts(grid: SemanticGrid, team: Team) -> tuple[tuple[float, float], ...]:
    starts = []
    for r in team.robots:
        start = r.start if r.start is not None else grid.depot
        if start is None:
            raise TeamError(f"robot {r.name!r} has no start and the map {grid.source} has no depot")
        starts.append(start)
    return tuple(starts)


def _path_key(robot: RobotSpec) -> tuple[object, ...]:
    """Robots with equal keys share their best paths."""
    return (robot.speed, tuple(sorted(robot.terrain_rates.items())), robot.collision)


#: Clearance rings lie where a robot's collision rate has fallen to this many accidents per metre.
_RING_RATE = 0.01


def clearance_rings(team: Team, safety_distance: float) -> tuple[float, ...]:
    """Metres beyond the safety distance where each collision model's rate falls to 1% per metre."""
    rings = set()
    for robot in team.robots:
        c = robot.collision
        if c is not None:
            beyond = c.d_half + math.log(1.0 / _RING_RATE - 1.0) / c.beta - safety_distance
            if beyond > 0:
                rings.add(round(beyond, 3))
    return tuple(sorted(rings))


def safety_normaliser(shortest: PairPaths, lam: FloatArray) -> float:
    """Safety in the units of the longest pair, as the paper's code normalises its matrices.

    With the longest shortest-path distance D and the largest accident probability S of any
    robot along those paths, a safety weight alpha means alpha * D / S seconds per unit of
    probability: a pair as risky as the riskiest weighs alpha times the longest pair.
    ``shortest`` is a search on edge lengths, so its weights are the distances.
    """
    d = shortest.weight
    risk = shortest.accumulate(lam).reshape(d.shape[0], d.shape[1], -1)
    finite = np.isfinite(d)
    if not finite.any():
        return 1.0
    longest = float(d[finite].max())
    riskiest = float(safety_cost(risk[finite]).max())
    return longest / riskiest if riskiest > 0 else 1.0


def build_cost_model(
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    *,
    method: Method = Method.HETEROGENEOUS,
    safety_distance: float,
    starts: Sequence[tuple[float, float]] | None = None,
    waypoint_spacing: float | None = None,
    seed: int = 0,
) -> CostModel:
    """Roadmap, per-robot best paths and cost matrices for ``team`` on ``grid``.

    ``het``: each robot's paths minimise its own time plus weighted risk, and its arc
    cost is time plus ``safety_weight`` times the path's accident probability. ``hom``:
    one set of shortest paths, and every robot's arc cost is the distance.
    """
    timings: dict[str, float] = {}
    starts = tuple(starts) if starts is not None else robot_starts(grid, team)
    if len(starts) != len(team.robots):
        raise TeamError(f"expected {len(team.robots)} start positions, got {len(starts)}")

    unserved: list[UnservedTarget] = []
    points: list[tuple[float, float]] = []
    terminal_of_target: dict[int, int] = {}
    for t in targets:
        if t.inspect_xy is None:
            if t.kind is TargetKind.TASK:
                unserved.append(
                    UnservedTarget(
                        t.id,
                        f"no point within reach of ({t.xy[0]:.2f}, {t.xy[1]:.2f}) keeps the "
                        f"safety distance {safety_distance:.2f} m",
                    )
                )
            continue
        terminal_of_target[t.id] = len(points)
        points.append(t.inspect_xy)
    depot = next((t for t in targets if t.kind is TargetKind.DEPOT and t.id in terminal_of_target), None)
    n_target_points = len(points)
    start_terminals: list[int] = []
    for s in starts:
        if depot is not None and s == depot.xy:
            start_terminals.append(terminal_of_target[depot.id])
            continue
        if bool(grid.cells_of(s)[2]) and float(grid.distance_at(s)) < safety_distance:
            # A robot inside the safety margin (a drone drifted near a tree, a robot in an area
            # blocked around it) first steps to the nearest point that keeps it; its path
            # starts at where it really is.
            safe = way_out(grid, s, safety_distance)
            s = safe if safe is not None else s
        # Robots at the same spot share a terminal; one standing on a target's point gets its
        # own, since the target is still to be visited.
        twin = next((t for t in start_terminals if points[t] == s and t >= n_target_points), None)
        if twin is not None:
            start_terminals.append(twin)
        else:
            start_terminals.append(len(points))
            points.append(s)

    rings = clearance_rings(team, safety_distance) if method is Method.HETEROGENEOUS else ()
    params = RoadmapParams(
        safety_distance=safety_distance, waypoint_spacing=waypoint_spacing, seed=seed, clearance_rings=rings
    )
    with _stopwatch(timings, "roadmap"):
        roadmap = build_roadmap(grid, np.array(points), params, anchors=sorted(set(start_terminals)))
    length = roadmap.edge_length
    # Terrain corners only help robots whose terrain rates differ between classes, and
    # clearance rings only robots that fear collisions: others search without them.
    end_kinds = roadmap.node_kind[roadmap.edges]
    terrain_edge = (end_kinds == NODE_TERRAIN).any(axis=1)
    ring_edge = (end_kinds == NODE_CLEARANCE).any(axis=1)

    def search(weight: FloatArray, use_terrain: bool, use_rings: bool = False) -> PairPaths:
        skip = (terrain_edge if not use_terrain else False) | (ring_edge if not use_rings else False)
        if not np.any(skip):
            return shortest_paths(roadmap, weight)
        pp = shortest_paths(roadmap, np.where(skip, np.inf, weight))
        joined = roadmap.component[roadmap.terminal_nodes]
        same = joined[:, None] == joined[None, :]
        if np.isinf(pp.weight[same]).any():  # a terminal reached only through terrain corners
            pp = shortest_paths(roadmap, weight)
        return pp

    n = len(points)
    k = len(team.robots)
    distance = np.empty((k, n, n))
    cost = np.empty((k, n, n))
    paths: list[PairPaths] = []
    if method is Method.HOMOGENEOUS:
        with _stopwatch(timings, "distances"):
            shared = search(length, False)
        paths = [shared] * k
        distance[:] = shared.weight
        cost[:] = shared.weight
    else:
        # One representative per set of robots that share their best paths.
        first: dict[tuple[object, ...], int] = {}
        for i, robot in enumerate(team.robots):
            first.setdefault(_path_key(robot), i)
        reps = list(first.values())
        with _stopwatch(timings, "costs"):
            ends = roadmap.nodes[roadmap.edges]
            lam = segment_risk_integrals(
                grid, [team.robots[i] for i in reps], ends[:, 0], ends[:, 1], grid.resolution
            )
        alpha = team.safety_weight
        if team.safety_scale == "normalised" and alpha > 0:
            with _stopwatch(timings, "distances"):
                alpha *= safety_normaliser(search(length, True), lam)
        by_rep: dict[int, tuple[PairPaths, FloatArray, FloatArray]] = {}
        for col, i in enumerate(reps):
            robot = team.robots[i]
            weight = length / robot.speed + alpha * lam[:, col]
            with _stopwatch(timings, "distances"):
                pp = search(weight, terrain_matters(grid, robot), robot.collision is not None)
            with _stopwatch(timings, "costs"):
                d = pp.accumulate(length)
                c = search_arc_cost(pp.weight, d, speed=robot.speed, safety_weight=alpha)
            by_rep[i] = (pp, d, c)
        for i, robot in enumerate(team.robots):
            pp, d, c = by_rep[first[_path_key(robot)]]
            paths.append(pp)
            distance[i] = d
            cost[i] = c
    for u in roadmap.unconnected:
        tid = next((tid for tid, term in terminal_of_target.items() if term == u.terminal), None)
        if tid is not None and targets[tid].kind is TargetKind.TASK:
            unserved.append(UnservedTarget(tid, u.reason))
    return CostModel(
        grid=grid,
        team=team,
        method=method,
        targets=tuple(targets),
        starts=starts,
        terminal_of_target=terminal_of_target,
        start_terminals=tuple(start_terminals),
        roadmap=roadmap,
        paths=tuple(paths),
        distance=distance,
        cost=cost,
        unserved=tuple(sorted(unserved, key=lambda u: u.id)),
        timings_ms=timings,
    )


#: What routes a team: :func:`planners.routing.solve_routing`'s signature.
RoutingSolver = Callable[[RoutingProblem, RoutingOptions, Sequence[Sequence[int]] | None], RoutingSolution]


def single_solve(
    problem: RoutingProblem, options: RoutingOptions, warm_start: Sequence[Sequence[int]] | None
) -> RoutingSolution:
    """One solve on this core: :func:`planners.routing.solve_routing`."""
    return solve_routing(problem, options, warm_start=warm_start)


def solve_plan(
    model: CostModel,
    *,
    time_limit_s: float = 5.0,
    seed: int = 0,
    engine: Literal["ortools", "pyvrp"] = "pyvrp",
    visit: Sequence[int] | None = None,
    warm_start: Mapping[str, Sequence[int]] | None = None,
    solver: RoutingSolver = single_solve,
) -> Plan:
    """Route the team over ``model`` and score every route with :func:`route_metrics`.

    ``visit`` restricts the targets to serve (default: every task); ``warm_start`` gives
    each robot's previous target order by robot name. ``solver`` routes the team
    (:func:`planners.routing.solve_routing` by default; the daemon's planning worker passes
    one that also solves on the machine's other core).
    """
    timings = dict(model.timings_ms)
    team = model.team
    excluded = {u.id for u in model.unserved}
    wanted = (
        [t.id for t in model.targets if t.kind is TargetKind.TASK]
        if visit is None
        else list(dict.fromkeys(visit))
    )
    visits = tuple(
        model.terminal_of_target[tid]
        for tid in wanted
        if tid not in excluded and tid in model.terminal_of_target
    )
    capacities = np.array([r.capacity for r in team.robots], dtype=np.float64)
    if model.method is Method.HOMOGENEOUS:
        capacities[:] = math.inf
    problem = RoutingProblem(
        costs=model.cost,
        starts=model.start_terminals,
        visits=visits,
        capacities=capacities,
        robot_names=tuple(r.name for r in team.robots),
    )
    warm = None
    if warm_start is not None:
        warm = [
            [model.terminal_of_target[t] for t in warm_start.get(r.name, ()) if t in model.terminal_of_target]
            for r in team.robots
        ]
    options = RoutingOptions(time_limit_s=time_limit_s, engine=engine, seed=seed)
    with _stopwatch(timings, "solve"):
        solution = solver(problem, options, warm)

    target_of = model.target_of_terminal
    robots: list[RobotPlan] = []
    for k, robot in enumerate(team.robots):
        route = solution.routes[k]
        start = model.start_terminals[k]
        legs = [model.paths[k].polyline(a, b) for a, b in itertools.pairwise((start, *route))]
        # Where the robot's own paths leave from (robots that different areas apply to may step
        # out of the safety margin to different points).
        start_point = legs[0][0] if legs else model.roadmap.nodes[model.roadmap.terminal_nodes[start]]
        polyline: list[FloatArray] = [np.array([model.starts[k]])]
        if not np.allclose(start_point, model.starts[k]):
            polyline.append(start_point[None, :])
        reached: list[int] = []  # the path vertex at which each target is reached
        vertices = sum(len(p) for p in polyline)
        for whole in legs:
            leg = whole[1:]
            polyline.append(leg)
            vertices += len(leg)
            reached.append(vertices - 1)
        path = np.concatenate(polyline)
        robots.append(
            RobotPlan(
                robot=robot,
                start=(float(path[0, 0]), float(path[0, 1])),
                targets=tuple(target_of[n] for n in route),
                path=tuple((float(x), float(y)) for x, y in path),
                reached_at=tuple(reached),
                metrics=route_metrics(model.grid, robot, path),
                cost=float(solution.route_costs[k]),
            )
        )
    unserved = list(model.unserved)
    unserved += [UnservedTarget(target_of[u.node], u.reason) for u in solution.unserved]
    asked = [model.terminal_of_target[t] for t in wanted if t in model.terminal_of_target]
    stranded = {
        r.name: f"no target to visit is reached from ({x:.2f}, {y:.2f}) keeping the safety distance"
        for k, (r, (x, y)) in enumerate(zip(team.robots, model.starts, strict=True))
        if asked and not np.isfinite(model.cost[k, model.start_terminals[k], asked]).any()
    }
    return Plan(
        method=model.method,
        targets=model.targets,
        robots=tuple(robots),
        unserved=tuple(sorted(unserved, key=lambda u: u.id)),
        worst=RouteMetrics.worst([r.metrics for r in robots]),
        objective=float(solution.objective),
        safety_distance=model.roadmap.params.safety_distance,
        timings_ms=timings,
        stranded=stranded,
    )


def plan_mission(
    grid: SemanticGrid, team: Team, params: PlanParams = PlanParams(), solver: RoutingSolver = single_solve
) -> Plan:
    """Targets, roadmap, costs and routes for ``team`` on ``grid`` in one call (routed by
    ``solver``, as :func:`solve_plan` is)."""
    t0 = time.perf_counter()
    targets = find_targets(grid, params.target_params())
    targets_ms = (time.perf_counter() - t0) * 1000.0
    model = build_cost_model(
        grid,
        team,
        targets,
        method=params.method,
        safety_distance=params.safety_distance,
        waypoint_spacing=params.waypoint_spacing,
        seed=params.seed,
    )
    plan = solve_plan(
        model, time_limit_s=params.time_limit_s, seed=params.seed, engine=params.engine, solver=solver
    )
    return replace(plan, timings_ms={"targets": targets_ms, **plan.timings_ms})
