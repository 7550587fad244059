"""The in-process simulated robot, on a manual clock."""

from __future__ import annotations

import asyncio

import pytest

from adapters.clock import ManualClock
from adapters.errors import CommandRejectedError, NotConnectedError
from adapters.sim import Fault, FaultKind, SimRobotSpec, SimulatedRobot
from adapters.types import RobotUpdate, Route, RouteCompleted, RouteFailed, TargetReached, Telemetry, Waypoint

ROUTE = Route("r1", (Waypoint(3.0, 0.0, target=1), Waypoint(3.0, 4.0), Waypoint(0.0, 4.0, target=2)))


async def drive(robot: SimulatedRobot, clock: ManualClock, seconds: float) -> list[RobotUpdate]:
    """Advance the clock in ticks, collecting every update."""
    out: list[RobotUpdate] = []
    stream = robot.updates()

    async def collect() -> None:
        async for u in stream:
            out.append(u)  # noqa: PERF401 (the task is cancelled mid-stream)

    reader = asyncio.create_task(collect())
    for _ in range(round(seconds / 0.1)):
        clock.advance(0.1)
        for _ in range(3):
            await asyncio.sleep(0)
    reader.cancel()
    await asyncio.gather(reader, return_exceptions=True)
    return out


async def test_follows_a_route_at_its_speed_and_reports_each_target() -> None:
    clock = ManualClock()
    robot = SimulatedRobot(SimRobotSpec("ugv", (0.0, 0.0), speed=1.0), clock)
    with pytest.raises(NotConnectedError, match="connect"):
        await robot.follow(ROUTE)
    await robot.connect()
    await robot.follow(ROUTE)
    updates = await drive(robot, clock, 12.0)
    await robot.close()
    reached = [u for u in updates if isinstance(u, TargetReached)]
    assert [(u.target, round(u.at_s)) for u in reached] == [(1, 3), (2, 10)]
    assert any(isinstance(u, RouteCompleted) and u.route_id == "r1" for u in updates)
    assert robot.position == pytest.approx((0.0, 4.0))
    battery = [u.battery for u in updates if isinstance(u, Telemetry)]
    assert battery == sorted(battery, reverse=True) and battery[-1] < 1.0


async def test_faults() -> None:
    clock = ManualClock()
    faults = [Fault(FaultKind.FAILED_LEG, 2.0), Fault(FaultKind.LINK_LOSS, 5.0, duration_s=2.0)]
    robot = SimulatedRobot(SimRobotSpec("ugv", (0.0, 0.0), speed=1.0), clock, faults)
    await robot.connect()
    await robot.follow(ROUTE)
    updates = await drive(robot, clock, 5.5)
    failed = [u for u in updates if isinstance(u, RouteFailed)]
    assert (
        len(failed) == 1 and failed[0].code == "leg_failed" and failed[0].at_s == pytest.approx(2.0, abs=0.15)
    )
    x_after_fail = robot.position[0]
    assert x_after_fail == pytest.approx(2.0, abs=0.25)  # it holds where the leg failed (within a tick)
    with pytest.raises(CommandRejectedError) as err:
        await robot.follow(ROUTE)  # the link is down at 5.5 s
    assert err.value.code == "no_link"
    silent = await drive(robot, clock, 1.0)
    assert silent == []
    back = await drive(robot, clock, 1.5)
    assert any(isinstance(u, Telemetry) for u in back)
    await robot.follow(ROUTE)
    await robot.close()


@pytest.mark.parametrize("step_s", [0.1, 2.5])
async def test_a_hidden_obstacle_stops_the_robot_however_far_one_step_goes(step_s: float) -> None:
    """A stalled event loop makes one step of the simulation long: the robot must still not
    pass through an obstacle the map does not show."""
    clock = ManualClock()
    spec = SimRobotSpec("ugv", (0.0, 0.0), speed=1.0, hidden=((1.5, 0.0, 0.3),))
    robot = SimulatedRobot(spec, clock)
    await robot.connect()
    stream = robot.updates()
    out: list[RobotUpdate] = []

    async def collect() -> None:
        async for u in stream:
            out.append(u)  # noqa: PERF401 (the task is cancelled mid-stream)

    reader = asyncio.create_task(collect())
    await robot.follow(ROUTE)
    for _ in range(round(4.0 / step_s)):
        clock.advance(step_s)
        for _ in range(3):
            await asyncio.sleep(0)
    reader.cancel()
    await asyncio.gather(reader, return_exceptions=True)
    await robot.close()
    failed = [u for u in out if isinstance(u, RouteFailed)]
    assert len(failed) == 1 and failed[0].code == "NO_VALID_PATH"
    assert not any(isinstance(u, TargetReached) for u in out), "target 1 lies beyond the obstacle"
    assert robot.position[0] < 1.2
