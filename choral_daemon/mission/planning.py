"""From the mission's state to a plan request, and from the plan to the fact that journals it.

:func:`compute_plan` runs in the planning worker process; the rest is pure and runs on the
event loop in microseconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from adapters.types import Route
from planners.blocking import BlockedArea, blocked_cost_model, explain_unserved
from planners.costs import Method
from planners.grid import SemanticGrid
from planners.planning import Plan, RoutingSolver, single_solve, solve_plan
from planners.roadmap import segments_clear
from planners.session import PlanningSession, StartNotJoined
from planners.team import RobotSpec, Team

from . import events as ev
from .fold import plan_inputs
from .spec import MissionSpec
from .state import MissionState
from .world import World


@dataclass(frozen=True, slots=True)
class PlanRequest:
    """What the planning worker needs, and when and why it was asked (``epoch``: the state's
    trigger count then; a result for an older epoch is stale)."""

    world: World
    team: Team
    starts: tuple[tuple[float, float], ...]
    visit: tuple[int, ...]
    warm_start: Mapping[str, Sequence[int]] | None
    method: Method
    safety_distance: float
    time_limit_s: float
    epoch: int = 0
    requested_at_s: float = 0.0
    triggers: tuple[str, ...] = ()
    blocks: Mapping[int, BlockedArea] = field(default_factory=dict)
    cut_off: Mapping[int, str] = field(default_factory=dict)  # target -> the map update that cut it off


#: The planning worker's session: what the mission's plans share stays here between them.
_SESSION = PlanningSession()


def compute_plan(req: PlanRequest, solver: RoutingSolver = single_solve) -> Plan:
    """The plan for ``req``, reusing the session's roadmap and target paths when it can;
    ``solver`` routes the team (default: one solve on this core)."""
    world = req.world
    method, safety, starts = req.method, req.safety_distance, req.starts
    explained = False  # whether the unserved targets name the areas that cut them off
    try:
        model = _SESSION.cost_model(
            world.grid,
            req.team,
            world.targets,
            method=method,
            safety_distance=safety,
            starts=starts,
            blocks=req.blocks,
        )
    except StartNotJoined:  # a robot in a pocket of the map the session's roadmap misses
        model = blocked_cost_model(
            world.grid,
            req.team,
            world.targets,
            req.blocks,
            method=method,
            safety_distance=safety,
            starts=starts,
        )
        explained = True
    plan = solve_plan(
        model, time_limit_s=req.time_limit_s, visit=req.visit, warm_start=req.warm_start, solver=solver
    )
    if req.blocks and plan.unserved and not explained:
        unserved = explain_unserved(
            plan.unserved, world.grid, req.blocks, world.targets, req.starts, req.safety_distance
        )
        plan = replace(plan, unserved=unserved)
    if req.cut_off and plan.unserved:
        named = tuple(
            replace(u, reason=f"cut off by {req.cut_off[u.id]}: {u.reason}") if u.id in req.cut_off else u
            for u in plan.unserved
        )
        plan = replace(plan, unserved=named)
    return plan


def plan_request(
    state: MissionState,
    world: World,
    spec: MissionSpec,
    specs: Mapping[str, RobotSpec],
    *,
    time_limit_s: float,
    now: float,
) -> PlanRequest | None:
    """The request for the next plan; None when there is nothing for a solver to do (no
    target to visit, or no robot to visit it): :func:`trivial_plan` answers then."""
    inputs = plan_inputs(state)
    if not inputs.starts or not inputs.visit:
        return None
    team = Team(
        robots=tuple(replace(specs[n], start=s) for n, s in inputs.starts.items()),
        safety_weight=spec.safety_weight,
        safety_scale=spec.safety_scale,
    )
    return PlanRequest(
        world=world,
        team=team,
        starts=tuple(inputs.starts.values()),
        visit=inputs.visit,
        warm_start=inputs.warm if any(inputs.warm.values()) else None,
        method=Method(spec.method),
        safety_distance=spec.safety_distance,
        time_limit_s=time_limit_s,
        epoch=state.epoch,
        requested_at_s=now,
        triggers=tuple(t.kind for t in state.triggers),
        blocks={i: b.area for i, b in state.blocks.items()},
        cut_off=dict(state.cut_off),
    )


def trivial_plan(state: MissionState, *, now: float) -> ev.Planned:
    """The plan when no solver is needed: nothing to visit, or nobody to visit it."""
    inputs = plan_inputs(state)
    unserved = {t: "no robot is available" for t in inputs.visit} if not inputs.starts else {}
    return ev.Planned(
        now, state.plan_seq + 1, now, tuple(t.kind for t in state.triggers), inputs.starts, {}, unserved
    )


def route_id(mission_id: int, seq: int, robot: str) -> str:
    """Unique across restarts: plan numbers continue from the journal."""
    return f"{mission_id}.{seq}.{robot}"


def plan_fact(plan: Plan, request: PlanRequest, *, mission_id: int, seq: int, now: float) -> ev.Planned:
    """The plan as the fact to journal: per robot its route id, path, targets and when each is due."""
    routes: dict[str, ev.PlannedRoute] = {}
    for pr in plan.robots:
        if not pr.targets:
            continue
        path = np.asarray(pr.path, dtype=float).reshape(-1, 2)
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        routes[pr.robot.name] = ev.PlannedRoute(
            route_id=route_id(mission_id, seq, pr.robot.name),
            path=tuple((round(float(x), 4), round(float(y), 4)) for x, y in path),
            targets=tuple(pr.targets),
            reached_at=tuple(pr.reached_at),
            eta_s=tuple(round(float(along[v]) / pr.robot.speed, 3) for v in pr.reached_at),
        )
    visit = set(request.visit)  # (the cost model names every target it cannot serve, inspected or not)
    unserved = {u.id: u.reason for u in plan.unserved if u.id in visit}
    served = {t for r in routes.values() for t in r.targets}
    for t in request.visit:
        if t not in served and t not in unserved:
            unserved[t] = "the planner left it out"
    return ev.Planned(
        at_s=now,
        seq=seq,
        requested_at_s=request.requested_at_s,
        triggers=request.triggers,
        starts={r.name: s for r, s in zip(request.team.robots, request.starts, strict=True)},
        routes=routes,
        unserved=unserved,
        solve_ms=round(plan.timings_ms.get("solve", 0.0), 1),
        plan_ms=round(sum(plan.timings_ms.values()), 1),
        warm_start=request.warm_start is not None,
        stranded=dict(plan.stranded),  # (a robot that reaches no target gets no route)
    )


def route_from_here(
    route: Route, here: tuple[float, float] | None, grid: SemanticGrid, safety_distance: float
) -> Route:
    """The route to send a robot now at ``here``.

    A plan's path starts where the robot was planned from. If the robot has moved since (it
    kept driving its old route while the plan was made), it joins the path at the furthest
    point up to the first target that it can reach in a straight line keeping the safety
    distance; if it can reach none, it first goes back to where it was planned from.
    """
    points = route.waypoints
    if len(points) < 2 or here is None:
        return route
    first_target = next((i for i, w in enumerate(points) if w.target is not None), len(points) - 1)
    if first_target == 0:
        return route
    if math.dist(here, (points[0].x, points[0].y)) < 1e-3:
        return replace(route, waypoints=points[1:])
    ahead = points[1 : first_target + 1]
    clear = _clear(grid, here, [(w.x, w.y) for w in ahead], safety_distance)
    reachable = [i for i, ok in enumerate(clear, start=1) if ok]
    if not reachable:
        return route
    return replace(route, waypoints=points[max(reachable) :])


def warm_up() -> None:
    """Run the daemon process's own compiled loop (the straight-way check of
    :func:`route_from_here`) once and find the targets of a built-in map, so that a mission's
    event loop never waits for numba to compile that loop or load it from its cache, nor for
    the clustering's import. Call it off the event loop."""
    from planners.scenarios import scenario
    from planners.targets import TargetParams, find_targets

    sc = scenario("orchard")
    find_targets(sc.grid, TargetParams(safety_distance=sc.safety_distance))
    _clear(sc.grid, (1.5, 1.5), [(3.0, 1.5)], 0.4)


def _clear(
    grid: SemanticGrid, a: tuple[float, float], bs: Sequence[tuple[float, float]], safety: float
) -> list[bool]:
    """Whether the straight way from ``a`` to each of ``bs`` stays on the map and keeps ``safety``."""
    if safety <= 0:
        safety = grid.resolution * 0.5
    ends = np.asarray(bs, dtype=float).reshape(-1, 2)
    starts = np.repeat(np.asarray([a], dtype=float), len(ends), axis=0)
    inside = grid.cells_of(ends)[2] & bool(grid.cells_of(a)[2])
    ok = segments_clear(grid, starts, ends, safety)
    return [bool(v) for v in inside & ok]


def way_ahead(
    path: Sequence[tuple[float, float]], here: tuple[float, float], distance: float
) -> tuple[float, float]:
    """The point ``distance`` metres further along ``path`` than the point of it nearest ``here``
    (its end if the path is shorter): where a robot at ``here`` following ``path`` goes next."""
    pts = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return here
    a, b = pts[:-1], pts[1:]
    d = b - a
    length2 = np.maximum((d * d).sum(axis=1), 1e-12)
    t = np.clip(((np.asarray(here) - a) * d).sum(axis=1) / length2, 0.0, 1.0)
    foot = a + t[:, None] * d
    k = int(np.argmin(np.hypot(*(foot - np.asarray(here)).T)))
    seg_len = np.sqrt(length2)
    left = distance
    point, rest = foot[k], (1.0 - t[k]) * seg_len[k]
    while left > rest and k + 1 < len(a):
        left -= rest
        k += 1
        point, rest = a[k], seg_len[k]
    if left > rest:
        return float(b[k][0]), float(b[k][1])
    direction = d[k] / seg_len[k]
    return float(point[0] + direction[0] * left), float(point[1] + direction[1] * left)
