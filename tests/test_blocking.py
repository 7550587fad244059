"""Blocked areas: on the map, in plans, and in a mission whose corridor turns out blocked."""

from __future__ import annotations

import asyncio
import itertools
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.clock import ScaledClock
from adapters.sim import SimRobotSpec, SimulatedRobot
from choral_daemon.config import DaemonConfig, RobotConfig
from choral_daemon.daemon import Daemon
from choral_daemon.journal import EventRecord
from choral_daemon.mission import MissionPhase, MissionSpec, ReplanPolicy
from choral_daemon.mission import events as ev
from choral_daemon.mission import planning as mission_planning
from choral_daemon.mission.runner import MissionRunner
from choral_daemon.mission.world import World
from planners.blocking import ENTRY_STEP_M, BlockedArea, Near, block_grid, blocked_cost_model, entry_ahead
from planners.costs import Method
from planners.errors import AreaError
from planners.grid import make_grid
from planners.maps import save_map
from planners.planning import Plan, solve_plan
from planners.session import PlanningSession, StartNotJoined
from planners.targets import TargetParams, find_targets
from planners.team import Platform, RobotSpec, Team
from tests.conftest import CLASSES, FREE, OBSTACLE, TASK, grid_from_rows
from tests.test_daemon_supervision import until
from tests.test_fold import Sim

RES = 0.1
SAFETY = 0.3
WEST_TARGETS = (
    (3.0, 2.0),
    (4.0, 8.0),
    (6.0, 5.0),
    (1.0, 9.0),
    (2.0, 5.5),
    (5.0, 9.2),
    (7.2, 1.0),
    (0.8, 7.0),
)
EAST_TARGETS = ((16.0, 2.0), (17.0, 8.0), (18.0, 5.0))
HIDDEN = (10.5, 4.7, 0.5)  # in the corridor, not on the map


def two_rooms():  # type: ignore[no-untyped-def]
    """20 x 10 m: a west room and an east room joined only by a corridor 1.4 m wide (x 8-13 m,
    y 4.0-5.4 m), eight targets in the west room and three in the east, the depot in the west."""
    w, h = int(20 / RES), int(10 / RES)
    labels = np.full((h, w), FREE, dtype=np.uint8)
    x0, x1 = int(8 / RES), int(13 / RES)
    y0, y1 = int(4.0 / RES), int(5.4 / RES)
    labels[:y0, x0:x1] = OBSTACLE
    labels[y1:, x0:x1] = OBSTACLE
    for x, y in WEST_TARGETS + EAST_TARGETS:
        labels[int(y / RES), int(x / RES)] = TASK
    return make_grid(labels, CLASSES, resolution=RES, depot=(1.5, 1.5), source="two_rooms")


def two_rooms_daemon(
    tmp_path: Path, *, hidden: tuple[tuple[float, float, float], ...] = (), scale: float = 20.0
) -> Daemon:
    """A daemon at ``scale`` (mission seconds per wall second) with two simulated ground robots
    next to :func:`two_rooms`' depot, its state in ``tmp_path / "state"`` (a second one there
    resumes the first's mission); ``hidden`` obstacles (x, y, radius) stop the robots but are not
    on the map."""
    team = (
        RobotSpec("ugv1", Platform.GROUND, 0.5, terrain_rates={"default": 1e-5}),
        RobotSpec("ugv2", Platform.GROUND, 0.5, terrain_rates={"default": 1e-5}),
    )
    clock = ScaledClock(scale)
    adapters = [
        SimulatedRobot(SimRobotSpec(r.name, (1.5 + i, 1.5), r.speed, hidden=hidden), clock)
        for i, r in enumerate(team)
    ]
    config = DaemonConfig(
        socket=tmp_path / "c.sock",
        state_dir=tmp_path / "state",
        time_scale=scale,
        robots=tuple(RobotConfig(r) for r in team),
        policy=ReplanPolicy(lost_after_s=8.0, replan_time_limit_s=0.5, behind_schedule_s=1e6),
    )
    return Daemon(config, clock=clock, adapters=adapters)


def test_areas_touch_the_cells_they_cover_and_refuse_nonsense() -> None:
    grid = grid_from_rows(["......", "......", "......"])
    circle = BlockedArea(centre=(3.0, 1.5), radius=0.4)
    assert np.argwhere(circle.cells(grid)).tolist() == [[1, 2], [1, 3]]
    blocked = block_grid(grid, [circle])
    assert blocked.classes[-1].name == "blocked" and blocked.obstacle_mask.sum() == 2
    assert float(blocked.distance_at((3.0, 1.5))) == 0.0
    assert block_grid(grid, []) is grid
    for bad in (
        {"centre": (1.0, 1.0), "radius": 0.0},
        {"centre": (1.0, 1.0), "radius": 1.0, "polygon": ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0))},
        {"polygon": ((0.0, 0.0), (1.0, 0.0))},
        {},
    ):
        with pytest.raises(AreaError):
            BlockedArea(**bad)  # type: ignore[arg-type]


def near(area: BlockedArea, margin: float = 0.0):  # type: ignore[no-untyped-def]
    return lambda points: area.within(points, margin)


def test_the_entry_ahead_is_where_a_path_followed_from_a_point_first_comes_near_an_area() -> None:
    circle = BlockedArea(centre=(5.0, 0.0), radius=1.0)
    line = [(0.0, 0.0), (10.0, 0.0)]
    step = ENTRY_STEP_M
    assert entry_ahead(line, (1.0, 0.0), 10.0, near(circle)) == pytest.approx(3.0, abs=step)
    assert entry_ahead(line, (1.0, 0.0), 2.9, near(circle)) is None, "not within reach"
    assert entry_ahead(line, (7.0, 0.0), 10.0, near(circle)) is None, "behind the robot"
    assert entry_ahead(line, (5.5, 0.2), 10.0, near(circle)) == 0.0, "in it already"
    # Beside the path: the robot goes to it first (0.3 m), then along it.
    assert entry_ahead(line, (2.0, 0.3), 10.0, near(circle)) == pytest.approx(0.3 + 2.0, abs=step)
    # A margin grows the area: a path 2 m from the centre passes 1 m from the circle.
    side = [(0.0, 2.0), (10.0, 2.0)]
    assert entry_ahead(side, (1.0, 2.0), 10.0, near(circle)) is None
    assert entry_ahead(side, (1.0, 2.0), 10.0, near(circle, 1.2)) == pytest.approx(
        4.0 - math.sqrt(2.2**2 - 4.0), abs=step
    )
    # Out and back along the same line: on the way back it has the circle ahead at once.
    back = [(0.0, 0.0), (10.0, 0.0), (0.0, 0.1)]
    assert entry_ahead(back, (6.5, 0.07), 20.0, near(circle)) == pytest.approx(0.5, abs=2 * step)
    square = BlockedArea(polygon=((4.0, -1.0), (6.0, -1.0), (6.0, 1.0), (4.0, 1.0)))
    above = [(0.0, 1.3), (10.0, 1.3)]
    assert entry_ahead(line, (1.0, 0.0), 10.0, near(square)) == pytest.approx(3.0, abs=step)
    assert entry_ahead(above, (0.0, 1.3), 10.0, near(square)) is None
    assert entry_ahead(above, (0.0, 1.3), 10.0, near(square, 0.4)) == pytest.approx(
        4.0 - math.sqrt(0.4**2 - 0.3**2), abs=step
    )
    assert entry_ahead([(2.0, 0.0)], (1.0, 0.0), 10.0, near(circle)) is None, "a one-point path stays there"


def test_a_blocked_corridor_cuts_off_the_room_behind_it_for_the_robots_it_applies_to() -> None:
    grid = two_rooms()
    targets = find_targets(grid, TargetParams(safety_distance=SAFETY))
    east = {t.id for t in targets if t.kind.value == "task" and t.xy[0] > 13}
    ground = RobotSpec("ugv1", Platform.GROUND, 0.5, start=(1.5, 1.5))
    drone = RobotSpec("uav1", Platform.AERIAL, 1.0, start=(1.5, 1.5))
    corridor = BlockedArea(centre=(11.0, 4.7), radius=1.0, platform=Platform.GROUND)
    team = Team((ground,))
    model = blocked_cost_model(grid, team, targets, {7: corridor}, safety_distance=SAFETY)
    cut = {u.id: u.reason for u in model.unserved}
    assert set(cut) == east and all("cut off by blocked area 7" in r for r in cut.values())
    # The drone flies over: nothing is unserved, and the ground robot's arcs east cost inf.
    both = Team((ground, drone))
    model = blocked_cost_model(grid, both, targets, {7: corridor}, safety_distance=SAFETY)
    assert not model.unserved
    term = model.terminal_of_target
    start = model.start_terminals[0]
    assert all(np.isinf(model.cost[0, start, term[t]]) for t in east)
    assert all(np.isfinite(model.cost[1, model.start_terminals[1], term[t]]) for t in east)
    plan = solve_plan(model, time_limit_s=1.0)
    assert {t for r in plan.robots if r.robot.name == "uav1" for t in r.targets} >= east
    # Every path of the ground robot stays out of the area and its margin.
    (ugv,) = [r for r in plan.robots if r.robot.name == "ugv1"]
    if len(ugv.path) > 1:
        pts = np.linspace(0, 1, 200)[:, None]
        path = np.asarray(ugv.path)
        samples = np.concatenate([a + pts * (b - a) for a, b in itertools.pairwise(path)])
        assert np.all(np.hypot(*(samples - np.asarray(corridor.centre)).T) >= corridor.radius)


@pytest.mark.parametrize("build", ["session", "fresh"])
def test_a_robot_deep_inside_an_area_blocked_around_it_is_led_out_by_the_nearest_way(build: str) -> None:
    grid = two_rooms()
    targets = find_targets(grid, TargetParams(safety_distance=SAFETY))
    here = (4.3, 5.0)
    area = BlockedArea(centre=(4.0, 5.0), radius=2.5)  # the way out is 2.5 m away, and further
    team = Team((RobotSpec("ugv1", Platform.GROUND, 0.5, start=here),))
    if build == "session":
        model = PlanningSession().cost_model(
            grid, team, targets, safety_distance=SAFETY, starts=[here], blocks={1: area}
        )
    else:
        model = blocked_cost_model(grid, team, targets, {1: area}, safety_distance=SAFETY, starts=[here])
    inside = {
        t.id
        for t in targets
        if t.kind.value == "task" and area.cells(grid)[grid.cells_of(t.inspect_xy)[1::-1]]
    }
    plan = solve_plan(model, time_limit_s=1.0)
    (route,) = plan.robots
    tasks = {t.id for t in targets if t.kind.value == "task"}
    assert set(route.targets) == tasks - inside and {u.id for u in plan.unserved} == inside
    assert route.path[0] == here, "the path starts where the robot is"
    out = np.asarray(route.path[1])
    gap = float(np.hypot(*(out - np.asarray(area.centre)))) - area.radius
    assert SAFETY - RES <= gap <= SAFETY + 2 * RES, (
        "it steps straight out to the nearest safe cell (on cells)"
    )
    pts = np.linspace(0, 1, 100)[:, None]
    rest = np.asarray(route.path[1:])
    samples = np.concatenate([a + pts * (b - a) for a, b in itertools.pairwise(rest)])
    assert np.all(np.hypot(*(samples - np.asarray(area.centre)).T) >= area.radius), "then keeps out"


@pytest.mark.parametrize("build", ["session", "fresh"])
def test_a_robot_an_area_does_not_apply_to_leaves_from_where_it_is(build: str) -> None:
    """A ground robot standing in an area blocked for drones only: the drone's map has it step
    out first, its own does not; its path leaves from where it stands, every metre costed."""
    grid = two_rooms()
    targets = find_targets(grid, TargetParams(safety_distance=SAFETY))
    here = (4.0, 5.0)
    drone = RobotSpec("uav1", Platform.AERIAL, 1.0, start=(1.5, 1.5))
    ground = RobotSpec("ugv1", Platform.GROUND, 0.5, start=here)
    team = Team((drone, ground))
    blocks = {1: BlockedArea(centre=here, radius=1.0, platform=Platform.AERIAL)}
    starts = [drone.start, here]
    if build == "session":
        model = PlanningSession().cost_model(
            grid, team, targets, safety_distance=SAFETY, starts=starts, blocks=blocks
        )
    else:
        model = blocked_cost_model(grid, team, targets, blocks, safety_distance=SAFETY, starts=starts)
    plan = solve_plan(model, time_limit_s=0.5)
    (ugv,) = [r for r in plan.robots if r.robot.name == "ugv1"]
    assert ugv.targets and ugv.path[0] == here
    legs = itertools.pairwise((model.start_terminals[1], *(model.terminal_of_target[t] for t in ugv.targets)))
    planned = sum(float(model.distance[1, a, b]) for a, b in legs)
    walked = float(np.hypot(*np.diff(np.asarray(ugv.path), axis=0).T).sum())
    assert walked == pytest.approx(planned, rel=1e-9), "no step the plan did not count"


@pytest.mark.parametrize("build", ["session", "fresh"])
def test_a_plan_names_the_area_that_cuts_a_target_off_once(
    build: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    grid = two_rooms()
    targets = find_targets(grid, TargetParams(safety_distance=SAFETY))
    east = {t.id for t in targets if t.kind.value == "task" and t.xy[0] > 13}
    if build == "fresh":  # as when a start is in a pocket the session's roadmap misses

        def not_joined(*args: object, **kwargs: object) -> None:
            raise StartNotJoined("(test)")

        monkeypatch.setattr(mission_planning._SESSION, "cost_model", not_joined)
    ugv = RobotSpec("ugv1", Platform.GROUND, 0.5, start=(1.5, 1.5))
    request = mission_planning.PlanRequest(
        world=World(grid, targets),
        team=Team((ugv,)),
        starts=((1.5, 1.5),),
        visit=tuple(t.id for t in targets if t.kind.value == "task" and t.id != min(east)),
        warm_start=None,
        method=Method.HETEROGENEOUS,
        safety_distance=SAFETY,
        time_limit_s=0.5,
        blocks={7: BlockedArea(centre=(11.0, 4.7), radius=1.0)},
    )
    plan = mission_planning.compute_plan(request)
    fact = mission_planning.plan_fact(plan, request, mission_id=1, seq=1, now=0.0)
    assert set(fact.unserved) == east - {min(east)}, "only targets it was asked to visit"
    assert all(why.count("cut off by blocked area 7") == 1 for why in fact.unserved.values()), fact.unserved


def test_the_fold_blocks_unblocks_and_replans() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    area = BlockedArea(centre=(2.0, 2.5), radius=0.5)
    sim.step(ev.AreaBlocked(sim.now(), 1, area, "operator", until_s=sim.t + 100.0))
    assert sim.state.phase is MissionPhase.REPLAN and "area_blocked" in [t.kind for t in sim.state.triggers]
    assert "block: area 1 was blocked before" in _refusal(sim, ev.AreaBlocked(0, 1, area, "x"))
    assert "no blocked area 5" in _refusal(sim, ev.AreaUnblocked(0, 5))
    from choral_daemon.mission.monitor import watch

    quiet = ReplanPolicy(lost_after_s=1e4, stall_after_s=1e4, behind_schedule_s=1e4)
    assert watch(sim.state, sim.t + 50.0, quiet) == []
    (expired,) = watch(sim.state, sim.t + 101.0, quiet)
    assert isinstance(expired, ev.AreaUnblocked) and expired.area_id == 1
    sim.plan()
    sim.step(expired)
    assert not sim.state.blocks and sim.state.last_area_id == 1
    # A robot whose way is blocked is not faulted: it gives its targets back and plans on.
    sim.answer_all()
    r = sim.state.robots["ugv1"]
    assert r.route is not None
    sim.step(ev.WayBlocked(sim.now(), "ugv1", r.route.route_id, "no path", "NO_VALID_PATH", 2, area, None))
    r = sim.state.robots["ugv1"]
    assert r.route is None and r.fault is None and r.available and 2 in sim.state.blocks
    sim.finish()


def test_a_second_block_while_a_replan_is_computed_makes_that_plan_stale() -> None:
    """The runner drops a plan asked for at another epoch: every block counts, not only the
    first of its kind (a plan made before the second block would lead through it)."""
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    sim.step(ev.AreaBlocked(sim.now(), 1, BlockedArea(centre=(2.0, 2.5), radius=0.5), "operator"))
    asked_at = sim.state.epoch  # the runner asks for a plan now ...
    sim.step(ev.AreaBlocked(sim.now(), 2, BlockedArea(centre=(6.0, 2.5), radius=0.5), "operator"))
    assert sim.state.epoch > asked_at, "... and a plan made without area 2 is stale"
    assert [t.kind for t in sim.state.triggers].count("area_blocked") == 1, "listed once"
    sim.finish()


def _refusal(sim: Sim, fact: ev.Fact) -> str:
    from choral_daemon.mission.fold import refusal

    return refusal(sim.state, fact) or ""


async def test_a_robot_stopped_by_a_hidden_obstacle_blocks_the_corridor_and_the_room_behind_is_unserved(
    tmp_path: Path,
) -> None:
    map_file = save_map(two_rooms(), tmp_path / "map")
    daemon = two_rooms_daemon(tmp_path, hidden=(HIDDEN,))
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    async with daemon:
        spec = MissionSpec(name="corridor", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)
        await daemon.submit(spec)
        runner = daemon.running("t")
        await asyncio.wait_for(runner.finished.wait(), 90)
        report = daemon.status()
    assert report["outcome"] == "done"
    # The robot that meets the obstacle blocks the corridor; one that was on its way there
    # before the replan reached it may meet it too and block it again.
    blocks = [e for e in events if e.type == "way_blocked"]
    assert blocks, "the robot's failed goal blocked the way"
    for b in blocks:
        assert b.data["code"] == "NO_VALID_PATH" and b.data["area"]["platform"] == "ground"
        cx, cy = b.data["area"]["centre"]
        # The corridor spans x 8-13 m: a second robot can meet the obstacle from its entrance.
        assert 8.0 < cx < 13.0 and 4.0 < cy < 5.4, "the block lies in the corridor, ahead of the robot"
    blocked = blocks[0]
    status = {tuple(t["xy"]): t for t in report["targets"]}
    west = [t for xy, t in status.items() if xy[0] < 8]
    east = [t for xy, t in status.items() if xy[0] > 13]
    assert west and all(t["status"] == "inspected" for t in west), "everything reachable is inspected"
    assert east and all(t["status"] == "unserved" for t in east)
    areas = [b.data["area_id"] for b in blocks]
    assert all(any(f"cut off by blocked area {a}" in t["reason"] for a in areas) for t in east)
    robots = {r["name"]: r for r in report["robots"]}
    assert all(not r["final_state"].startswith("faulted") for r in robots.values()), "no robot was faulted"
    plans = [e for e in events if e.type == "plan"]
    after = [p for p in plans if p.id > blocked.id]
    assert after and "area_blocked" in after[0].data["triggers"], "it replanned on the block"
    later = [e for e in events if e.type == "target_inspected" and e.id > blocked.id]
    assert later and after[0].data["routes"], "and went on with the targets it can still reach"


async def run_into_a_change(
    tmp_path: Path,
    trigger: str,
    comes_into: Near,
    change: Callable[[MissionRunner], Awaitable[tuple[str, ...]]],
) -> tuple[str, tuple[str, ...], list[EventRecord], dict[str, Any]]:
    """A two-room mission whose replans for ``trigger`` take long (20 mission seconds, in which
    a robot goes 10 m): once a robot's way ahead comes where ``comes_into`` says 1 to 6 m on,
    ``change`` is made (it returns the robots it holds). Returns that robot, the robots held,
    those of its reports that came after the change, and the mission's final report; checks
    that the robot was held and stood until the replan."""
    map_file = save_map(two_rooms(), tmp_path / "map")
    daemon = two_rooms_daemon(tmp_path, scale=10.0)
    compute = daemon.planner.compute

    async def slow(request: mission_planning.PlanRequest) -> Plan:
        if trigger in request.triggers:
            await asyncio.sleep(2.0)
        return await compute(request)

    daemon.planner.compute = slow  # type: ignore[method-assign]
    events: list[EventRecord] = []
    async with daemon:
        daemon.subscribe(events.append)
        spec = MissionSpec(name="hold", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)
        await daemon.submit(spec)
        runner = daemon.running("t")

        def heading_in() -> str | None:
            for name, r in runner.state.robots.items():
                if r.following and r.position is not None and r.route is not None:
                    ahead = entry_ahead(r.route.path, r.position, 50.0, comes_into)
                    if ahead is not None and 1.0 < ahead < 6.0:
                        return name
            return None

        await until(lambda: heading_in() is not None, 60, "a robot makes for the corridor")
        name = heading_in()
        assert name is not None
        held = await change(runner)
        changed_at = max(e.id for e in events if e.type == trigger)
        await asyncio.wait_for(runner.finished.wait(), 90)
        report = daemon.status()
    after = [e for e in events if e.id > changed_at and e.type == "report" and e.data["robot"] == name]
    assert [e.data["robot"] for e in events if e.type == "robot_held"].count(name) == 1
    plan = next(e for e in events if e.type == "plan" and e.id > changed_at)
    assert trigger in plan.data["triggers"]
    standing = [(e.data["x"], e.data["y"]) for e in after if e.id < plan.id]
    assert len(standing) >= 2, "it reported while it waited for the replan"
    moved = max(math.dist(p, standing[0]) for p in standing)
    assert moved < 0.3, f"{name} went {moved:.2f} m while it was to hold"
    return name, held, after, report


async def test_a_robot_heading_into_an_area_the_operator_blocks_holds_and_never_enters_it(
    tmp_path: Path,
) -> None:
    """The robot whose way ahead runs into the new area holds at once, keeps out of it, and
    takes the new plan's routes; the room the area cuts off is unserved."""
    area = BlockedArea(centre=(10.5, 4.7), radius=0.7)  # across the corridor: it closes it
    ids: list[int] = []

    async def block(runner: MissionRunner) -> tuple[str, ...]:
        area_id, held, _ = await runner.block(area)
        ids.append(area_id)
        return held

    name, held, after, report = await run_into_a_change(tmp_path, "area_blocked", near(area, SAFETY), block)
    assert name in held
    closest = min(math.dist((e.data["x"], e.data["y"]), area.centre) for e in after)  # type: ignore[arg-type]
    assert closest > area.radius, f"{name} came {closest:.2f} m from the centre, into the area"
    assert report["outcome"] == "done"
    east = [t for t in report["targets"] if t["xy"][0] > 13]
    assert east and all(t["status"] == "unserved" for t in east)
    assert all(f"cut off by blocked area {ids[0]}" in t["reason"] for t in east)
