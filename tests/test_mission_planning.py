"""From the mission's state to plans and back: requests, plan facts and the route a robot is sent."""

from __future__ import annotations

import math
import os
import signal

import pytest

from adapters.types import Route, Waypoint
from choral_daemon.mission import MissionSpec
from choral_daemon.mission import events as ev
from choral_daemon.mission.planning import (
    PlanRequest,
    compute_plan,
    plan_fact,
    plan_request,
    route_from_here,
    trivial_plan,
)
from choral_daemon.mission.world import World, target_specs, world_on
from choral_daemon.planning_worker import PlanWorker, PlanWorkerLost
from planners.scenarios import orchard_team, scenario
from tests.conftest import grid_from_rows
from tests.test_fold import Sim

# 12 x 6 m, 1 m cells: a wall from the south edge up to y = 4 at x = 5 leaves a gap in the north.
WALLED = [
    "############",
    "#..........#",
    "#....#.....#",
    "#....#.....#",
    "#....#.....#",
    "############",
]


def test_a_robot_that_moved_goes_straight_on_when_the_way_is_clear() -> None:
    grid = grid_from_rows(WALLED)
    route = Route(
        "1.2.ugv1",
        (Waypoint(2.5, 2.5), Waypoint(3.5, 4.5), Waypoint(8.5, 4.5, target=3), Waypoint(9.5, 2.5, target=4)),
    )
    # Planned at (2.5, 2.5); meanwhile it drove to (2.5, 3.5): (3.5, 4.5) is in plain sight,
    # the first target behind the wall's end is not.
    sent = route_from_here(route, (2.5, 3.5), grid, 0.3)
    assert sent.waypoints == route.waypoints[1:]
    # Further on, at (5.5, 4.5) past the wall's end, it heads for the first target directly,
    # but never past it.
    assert route_from_here(route, (5.5, 4.5), grid, 0.3).waypoints == route.waypoints[2:]
    # Still where it was planned from: the plan's own first leg.
    assert route_from_here(route, (2.5, 2.5), grid, 0.3).waypoints == route.waypoints[1:]


def test_a_robot_that_moved_behind_a_wall_first_goes_back_to_where_it_was_planned_from() -> None:
    grid = grid_from_rows(WALLED)
    route = Route("1.2.ugv1", (Waypoint(4.2, 1.5), Waypoint(3.0, 2.5), Waypoint(2.0, 3.5, target=3)))
    # It slipped past the wall's end to the east side: every straight way on crosses the wall.
    here = (6.5, 1.5)
    sent = route_from_here(route, here, grid, 0.3)
    assert sent.waypoints == route.waypoints, "no unchecked shortcut through the wall"
    # A robot with no known position is sent the route as planned.
    assert route_from_here(route, None, grid, 0.3) == route


def orchard_request(here: dict[str, tuple[float, float]]) -> tuple[Sim, World, PlanRequest]:
    """An orchard mission mapped, its robots reported at ``here``, and its plan request."""
    team = {r.name: r for r in orchard_team().robots}
    spec = MissionSpec(name="p", scenario="orchard", time_limit_s=0.5)
    world = world_on(scenario("orchard").grid, spec)
    sim = Sim()
    sim.step(ev.Started(sim.now(), tuple(team)))
    sim.step(ev.Mapped(sim.now(), target_specs(world)))
    for name, (x, y) in here.items():
        sim.step(ev.Reported(sim.now(), name, x, y, 1.0))
    request = plan_request(sim.state, world, spec, team, time_limit_s=0.5, now=sim.now())
    assert request is not None
    return sim, world, request


def test_plan_request_and_fact_start_every_robot_at_its_last_report() -> None:
    team = {r.name: r for r in orchard_team().robots}
    here = {"uav1": (20.0, 12.0), "ugv1": (1.5, 1.5), "ugv2": (10.2, 2.0)}
    sim, world, request = orchard_request(here)
    assert dict(zip((r.name for r in request.team.robots), request.starts, strict=True)) == here
    assert all(r.start == here[r.name] for r in request.team.robots)
    plan = compute_plan(request)
    fact = plan_fact(plan, request, mission_id=4, seq=1, now=sim.now())
    assert fact.starts == here
    tasks = {t.id for t in world.targets if t.kind.value == "task"}
    served = [t for r in fact.routes.values() for t in r.targets]
    assert sorted(served + list(fact.unserved)) == sorted(tasks), "every target served once or named"
    for name, route in fact.routes.items():
        assert route.route_id == f"4.1.{name}"
        assert route.path[0] == here[name], "the path starts where the robot reported"
        assert len(route.eta_s) == len(route.targets) and list(route.eta_s) == sorted(route.eta_s)
        legs = [math.dist(a, b) for a, b in zip(route.path, route.path[1:], strict=False)]
        for v, eta in zip(route.reached_at, route.eta_s, strict=True):
            assert math.isclose(eta, sum(legs[:v]) / team[name].speed, abs_tol=0.01)
    sim.step(fact)
    assert sim.state.plans[-1].starts == here


def test_with_no_robot_to_plan_every_target_is_unserved_with_a_reason() -> None:
    sim = Sim()
    sim.start()
    for r in ("uav1", "ugv1", "ugv2"):
        sim.step(ev.RobotLost(sim.now(), r, "switched off"))
    fact = trivial_plan(sim.state, now=sim.now())
    assert not fact.routes and set(fact.unserved) == set(sim.state.open_targets())
    sim.step(fact)
    assert sim.state.phase.value == "MONITOR", "it waits for a robot to be found"
    assert len(sim.state.waiting_for()) == 3
    assert all(t.reason == "no robot is available" for t in sim.state.targets.values() if t.kind == "task")


async def test_a_planning_worker_that_dies_is_replaced_and_the_next_plan_is_made() -> None:
    sim, world, request = orchard_request({r.name: (1.5, 1.5) for r in orchard_team().robots})
    worker = PlanWorker(second_solve=False)
    async with worker:
        (pid,) = (getattr(worker._pool, "_processes", None) or {}).keys()
        os.kill(pid, signal.SIGKILL)  # as the kernel's out-of-memory killer would
        with pytest.raises(PlanWorkerLost, match="a new one is started"):
            await worker.compute(request)
        (new_pid,) = (getattr(worker._pool, "_processes", None) or {}).keys()
        assert new_pid != pid
        plan = await worker.compute(request)
    served = sorted(
        t
        for r in plan_fact(plan, request, mission_id=1, seq=1, now=sim.now()).routes.values()
        for t in r.targets
    )
    assert served == sorted(t.id for t in world.targets if t.kind.value == "task")
