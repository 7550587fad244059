"""A robot sent home while areas are blocked keeps out of them on its way home."""

from __future__ import annotations

import asyncio
import itertools
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest

from adapters.clock import ScaledClock
from adapters.sim import SimulatedRobot
from adapters.types import Telemetry
from choral_daemon.daemon import Daemon
from choral_daemon.mission import MissionSpec
from choral_daemon.mission.runner import MissionRunner
from choral_daemon.sitl_fleet import sitl_fleet
from planners.blocking import BlockedArea, block_grid
from planners.errors import MappingError, RoadmapError
from planners.grid_paths import grid_shortest_lengths
from planners.maps import save_map
from planners.roadmap import segments_clear
from planners.scenarios import orchard_team
from planners.team import Platform
from planners.way_home import air_way, ground_way
from tests.test_blocking import SAFETY, two_rooms, two_rooms_daemon
from tests.test_daemon_supervision import DEPOT, config, until

EAST = (16.0, 5.0)  # in the east room, behind the corridor
HOME = (1.5, 1.5)
ON_THE_WAY = BlockedArea(centre=(4.8, 3.1), radius=1.0)  # between the corridor and the depot
ACROSS_THE_CORRIDOR = BlockedArea(centre=(10.5, 4.7), radius=0.7)
T = TypeVar("T")
Point = tuple[float, float]


def polyline(
    here: tuple[float, float], way: tuple[tuple[float, float], ...], home: tuple[float, float]
) -> np.ndarray:
    return np.asarray([here, *way, home], dtype=float)


def length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


def samples(points: np.ndarray, step: float = 0.02) -> np.ndarray:
    out = [points[:1]]
    for a, b in itertools.pairwise(points):
        n = max(2, math.ceil(math.dist(a, b) / step) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[1:, None] * (b - a))
    return np.vstack(out)


def test_a_ground_robot_goes_home_by_the_corridor_and_around_the_area() -> None:
    grid = two_rooms()
    blocked = block_grid(grid, [ON_THE_WAY])
    assert not segments_clear(blocked, [EAST], [HOME], SAFETY)[0], "the straight way is not safe"
    way = ground_way(grid, blocked, EAST, HOME, SAFETY)
    path = polyline(EAST, way, HOME)
    assert segments_clear(blocked, path[:-1], path[1:], SAFETY).all()
    clearance = np.hypot(*(samples(path) - ON_THE_WAY.centre).T).min() - ON_THE_WAY.radius
    assert clearance >= SAFETY - blocked.resolution
    grid_length = float(grid_shortest_lengths(blocked, SAFETY, [EAST], [HOME])[0, 0])
    assert length(path) <= grid_length + 1e-6, "no longer than the grid's own shortest path"
    assert len(way) <= 8


def test_a_ground_robot_the_area_was_laid_on_leaves_it_by_the_nearest_way() -> None:
    grid = two_rooms()
    here = (4.6, 3.0)  # inside the area
    blocked = block_grid(grid, [ON_THE_WAY])
    path = polyline(here, ground_way(grid, blocked, here, HOME, SAFETY), HOME)
    assert math.dist(path[1], here) < ON_THE_WAY.radius + SAFETY + 2 * grid.resolution
    assert segments_clear(blocked, path[1:-1], path[2:], SAFETY).all()


def test_no_ground_way_home_through_a_closed_corridor() -> None:
    grid = two_rooms()
    blocked = block_grid(grid, [ACROSS_THE_CORRIDOR])
    with pytest.raises(RoadmapError, match="no way"):
        ground_way(grid, blocked, EAST, HOME, SAFETY)


def test_a_drone_flies_straight_home_unless_an_area_is_in_the_way() -> None:
    off_the_line = BlockedArea(centre=(10.0, 8.0), radius=1.0)
    assert air_way(EAST, HOME, [off_the_line], SAFETY) == ()
    circle = BlockedArea(centre=(8.75, 3.25), radius=1.5)  # on the straight line
    way = air_way(EAST, HOME, [off_the_line, circle], SAFETY)
    assert way
    path = samples(polyline(EAST, way, HOME))
    for area in (circle, off_the_line):
        assert np.hypot(*(path - area.centre).T).min() >= area.radius + SAFETY - 1e-6


def test_a_drone_whose_home_a_ring_of_areas_closes_in_has_no_way_home() -> None:
    ring = [
        BlockedArea(polygon=((-1.0, -1.0), (4.0, -1.0), (4.0, 0.0), (-1.0, 0.0))),
        BlockedArea(polygon=((-1.0, 3.0), (4.0, 3.0), (4.0, 4.0), (-1.0, 4.0))),
        BlockedArea(polygon=((-1.0, -1.0), (0.0, -1.0), (0.0, 4.0), (-1.0, 4.0))),
        BlockedArea(polygon=((3.0, -1.0), (4.0, -1.0), (4.0, 4.0), (3.0, 4.0))),
    ]
    with pytest.raises(MappingError):
        air_way(EAST, HOME, ring, SAFETY)


# -- the daemon ----------------------------------------------------------------------------


async def from_the_east_room(
    tmp_path: Path, send: Callable[[MissionRunner, str, SimulatedRobot], Awaitable[T]], count: int = 200
) -> tuple[MissionRunner, str, SimulatedRobot, T, list[tuple[float, float]]]:
    """A two-room mission: once a robot is in the east room, ``send`` is done. Returns the
    runner, the robot, its adapter, what ``send`` returned, and the robot's positions after it
    (every 20 ms of wall time, ``count`` of them, or until it has stood at home for 10)."""
    map_file = save_map(two_rooms(), tmp_path / "map")
    daemon = two_rooms_daemon(tmp_path, scale=10.0)
    async with daemon:
        spec = MissionSpec(name="home", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)
        await daemon.submit(spec)
        runner = daemon.running("t")
        robots = {n: m.adapter for n, m in daemon.fleet.members.items()}
        assert all(isinstance(r, SimulatedRobot) for r in robots.values())

        def in_the_east() -> str | None:
            return next((n for n, r in robots.items() if r.position[0] > 14.5), None)  # type: ignore[attr-defined]

        await until(lambda: in_the_east() is not None, 60, "a robot reaches the east room")
        name = in_the_east()
        assert name is not None
        robot = robots[name]
        assert isinstance(robot, SimulatedRobot)
        sent = await send(runner, name, robot)
        track = []
        for _ in range(count):
            track.append(robot.position)
            if len(track) > 10 and all(math.dist(p, robot.home) < 1e-6 for p in track[-10:]):
                break
            await asyncio.sleep(0.02)
        return runner, name, robot, sent, track


async def test_a_robot_sent_home_keeps_out_of_the_blocked_area_and_reaches_home(tmp_path: Path) -> None:
    far = BlockedArea(centre=(1.0, 9.0), radius=0.3)  # in the west room's far corner

    async def send(runner: MissionRunner, name: str, robot: SimulatedRobot) -> tuple[dict[str, str], bool]:
        await runner.block(ON_THE_WAY)
        refused = (await runner.return_home(name)).refused
        _, held, _ = await runner.block(far)
        return refused, name in held

    runner, name, robot, (refused, sent_again), track = await from_the_east_room(tmp_path, send)
    assert not sent_again, "an area far from the way it was given does not send it again"
    assert refused == {}
    grid = two_rooms()
    points = samples(np.asarray(track))
    clear_of_walls = grid.distance_at(points)
    assert clear_of_walls.min() >= SAFETY - 2 * grid.resolution, "it went by the corridor"
    clearance = np.hypot(*(points - ON_THE_WAY.centre).T).min() - ON_THE_WAY.radius
    assert clearance >= SAFETY - 2 * grid.resolution, f"it came {clearance:.2f} m from the area"
    assert math.dist(track[-1], robot.home) < 0.05, "it reached home"
    assert runner.state.robots[name].sent_home


async def test_a_robot_with_no_way_home_holds_the_operator_hears_why_and_it_goes_once_the_area_lifts(
    tmp_path: Path,
) -> None:
    async def send(runner: MissionRunner, name: str, robot: SimulatedRobot) -> tuple[str, list[Point], str]:
        area_id, _, _ = await runner.block(ACROSS_THE_CORRIDOR)
        refused = (await runner.return_home(name)).refused[name]
        held = []
        for _ in range(50):
            held.append(robot.position)
            await asyncio.sleep(0.02)
        status = runner.state.robots[name].describe()
        await runner.unblock(area_id)
        return refused, held, status

    runner, name, robot, (refused, held, status), track = await from_the_east_room(tmp_path, send, count=400)
    assert "no way home" in refused and "it holds where it is" in refused
    assert max(math.dist(p, held[0]) for p in held) < 0.3, "it held"
    assert held[0][0] > 13.0, "in the east room still"
    assert status.startswith("sent home, not going: ") and "no way home" in status
    assert math.dist(track[-1], robot.home) < 0.05, "sent again once the area lifted, it reached home"
    r = runner.state.robots[name]
    assert r.sent_home and r.not_going_home is None and r.describe() == "sent home"


async def test_an_area_blocked_while_a_robot_goes_home_sends_it_home_again_around_it(tmp_path: Path) -> None:
    async def send(
        runner: MissionRunner, name: str, robot: SimulatedRobot
    ) -> tuple[BlockedArea, tuple[str, ...]]:
        assert (await runner.return_home(name)).refused == {}  # no area yet: its own way home
        await until(lambda: robot.position[0] < 14.0, 30, "on its way home")
        (x, y), (hx, hy) = robot.position, robot.home
        area = BlockedArea(centre=(0.5 * (x + hx), 0.5 * (y + hy)), radius=1.0)  # on its line home
        _, held, _ = await runner.block(area)
        return area, held

    _, name, robot, (area, held), track = await from_the_east_room(tmp_path, send, count=300)
    assert name in held
    clearance = float(np.hypot(*(samples(np.asarray(track)) - area.centre).T).min()) - area.radius
    assert clearance >= SAFETY - 2 * 0.1, f"{name} came {clearance:.2f} m from the area"
    assert math.dist(track[-1], robot.home) < 0.05, "it reached home"


async def test_a_robot_whose_way_home_is_found_blocked_blocks_it_holds_says_why_and_goes_once_it_clears(
    tmp_path: Path,
) -> None:
    fallen_tree = (10.5, 4.7, 0.7)  # across the corridor, its only way home; not on the map

    async def send(
        runner: MissionRunner, name: str, robot: SimulatedRobot
    ) -> tuple[str, list[str], list[Point]]:
        await runner.block(ON_THE_WAY)  # (so that the daemon gives it its way)
        assert (await runner.return_home(name)).refused == {}
        robot.hide_obstacles((fallen_tree,))
        await until(
            lambda: runner.state.robots[name].not_going_home is not None, 30, "it stops, and says why"
        )
        status = runner.state.robots[name].describe()
        found = [i for i, b in runner.state.blocks.items() if b.robot == name]
        assert len(found) == 1, "the way ahead of it is blocked"
        notes = [str(r.data["text"]) for r in runner.journal.events(runner.mission_id) if r.type == "note"]
        held = []
        for _ in range(25):
            held.append(robot.position)
            await asyncio.sleep(0.02)
        robot.hide_obstacles(())  # cleared: the operator lifts the area
        await runner.unblock(found[0])
        return status, notes, held

    _, name, robot, (status, notes, held), track = await from_the_east_room(tmp_path, send, count=400)
    assert any(n.startswith(f"{name} is sent home again, as its way home was blocked") for n in notes), notes
    assert status.startswith("sent home, not going: ") and "no way home" in status, status
    assert max(math.dist(p, held[0]) for p in held) < 0.05 and held[0][0] > fallen_tree[0], (
        "it held before it"
    )
    assert math.dist(track[-1], robot.home) < 0.05, "sent again once the area lifted, it reached home"


async def test_a_restarted_daemon_gives_back_the_homes_of_a_mission_that_goes_on_not_of_an_ended_one(
    tmp_path: Path,
) -> None:
    map_file = save_map(two_rooms(), tmp_path / "map")
    spec = MissionSpec(name="home", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)

    def restarted() -> tuple[Daemon, list[tuple[str, Point]]]:
        daemon = two_rooms_daemon(tmp_path)
        restored: list[tuple[str, Point]] = []
        for name, member in daemon.fleet.members.items():
            member.adapter.restore_home = lambda home, name=name: restored.append((name, home))  # type: ignore[method-assign]
        return daemon, restored

    first = two_rooms_daemon(tmp_path)
    async with first:
        await first.submit(spec)
        runner = first.running("t")

        def homes() -> list[Point | None]:
            return [r.home for r in runner.state.robots.values()]

        await until(lambda: len(homes()) == 2 and None not in homes(), 30, "both homes journaled")
    second, restored = restarted()
    async with second:
        runner = second.running("t")
        assert runner.resumed
        assert sorted(restored) == [("ugv1", (1.5, 1.5)), ("ugv2", (2.5, 1.5))]
        await runner.abort()
    third, restored = restarted()
    async with third:
        assert restored == [], "an ended mission's homes are its own: a new mission takes new ones"


@pytest.mark.sitl
async def test_a_px4_style_drone_sent_home_across_a_no_fly_area_flies_around_it_and_lands(
    tmp_path: Path,
) -> None:
    """The whole chain on the real protocol: the daemon's way, the MAVSDK adapter's mission (the
    way, home, land) and a fake PX4 autopilot on loopback UDP."""
    scale = 10.0
    team = orchard_team()
    async with sitl_fleet(team.robots, {}, default_start=DEPOT, time_scale=scale, drones="mavlink") as robots:
        state = tmp_path / "state"
        daemon = Daemon(
            config(state, robots, scale, behind_schedule_s=1e6), clock=ScaledClock(scale), default_start=DEPOT
        )
        seen: list[Telemetry] = []
        async with daemon:
            daemon.fleet.subscribe(
                lambda u: seen.append(u) if isinstance(u, Telemetry) and u.robot == "uav1" else None
            )
            await daemon.submit(MissionSpec(name="home", scenario="orchard", time_limit_s=0.5))
            runner = daemon.running("t")
            drone = daemon.fleet.adapter("uav1")

            def away() -> bool:
                return bool(seen) and math.dist((seen[-1].x, seen[-1].y), DEPOT) > 8.0

            await until(away, 90, "the drone flies out")
            assert drone.home is not None and math.dist(drone.home, DEPOT) < 0.5
            here = (seen[-1].x, seen[-1].y)
            mid = ((here[0] + DEPOT[0]) / 2, (here[1] + DEPOT[1]) / 2)
            area = BlockedArea(centre=mid, radius=1.5, platform=Platform.AERIAL)
            await runner.block(area)
            mark = len(seen)
            assert (await runner.return_home("uav1")).refused == {}
            await until(
                lambda: any(not t.armed and math.dist((t.x, t.y), DEPOT) < 0.5 for t in seen[mark:]),
                60,
                "landed at home",
            )
        safety = runner.spec.safety_distance
    closest = min(math.dist((t.x, t.y), area.centre) for t in seen[mark:]) - area.radius
    assert closest >= safety - 0.1, f"the drone came {closest:.2f} m from the no-fly area"


@pytest.mark.sitl
async def test_a_nav2_robot_sent_home_after_a_daemon_restart_goes_where_the_mission_began(
    tmp_path: Path,
) -> None:
    """A Zenoh ground robot with no configured home has its first position as home. The home is
    journaled: a restarted daemon gives it back to the adapter, where the robot's first position
    since the restart would have sent it nowhere."""
    scale = 10.0
    team = orchard_team()
    async with sitl_fleet(team.robots, {}, default_start=DEPOT, time_scale=scale, ground="zenoh") as robots:
        state = tmp_path / "state"

        def daemon() -> Daemon:
            policy = {"behind_schedule_s": 1e6, "stall_after_s": 1e6}  # (the monitor leaves it be)
            return Daemon(
                config(state, robots, scale, **policy), clock=ScaledClock(scale), default_start=DEPOT
            )

        seen: list[Telemetry] = []

        def watch(d: Daemon) -> None:
            d.fleet.subscribe(
                lambda u: seen.append(u) if isinstance(u, Telemetry) and u.robot == "ugv1" else None
            )

        first = daemon()
        async with first:
            watch(first)
            await first.submit(MissionSpec(name="home", scenario="orchard", time_limit_s=0.5))
            runner = first.running("t")

            def journaled() -> Point | None:
                robot = runner.state.robots.get("ugv1")
                return None if robot is None else robot.home

            await until(lambda: journaled() is not None, 30, "its home journaled")
            home = journaled()
            assert home is not None and home == first.fleet.adapter("ugv1").home

            def away() -> bool:
                return bool(seen) and math.dist((seen[-1].x, seen[-1].y), home) > 4.0

            await until(away, 60, "the robot drives out")
        second = daemon()
        async with second:
            watch(second)
            runner = second.running("t")
            assert runner.resumed
            mark = len(seen)
            await until(lambda: len(seen) > mark, 30, "heard again after the restart")
            assert math.dist((seen[mark].x, seen[mark].y), home) > 3.0, "it was away at the restart"
            adapter = second.fleet.adapter("ugv1")
            assert adapter.home is not None and math.dist(adapter.home, home) < 1e-6
            assert (await runner.return_home("ugv1")).refused == {}
            await until(lambda: math.dist((seen[-1].x, seen[-1].y), home) < 0.3, 60, "back where it began")
            homes = [r.data["robot"] for r in second.journal.events(runner.mission_id) if r.type == "home"]
    assert homes.count("ugv1") == 1, "journaled once, not again after the restart"
