"""Service lifecycle, supervisor ordering, and the fleet's adapter restarts."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence

import pytest

from adapters.types import RobotUpdate, Route, Telemetry, Waypoint
from choral_daemon.fleet import Fleet, FleetMember, RestartPolicy
from choral_daemon.service import Service, Supervisor
from planners.team import Platform, RobotSpec


class Recorder(Service):
    def __init__(self, name: str, log: list[str]) -> None:
        super().__init__()
        self.name = name
        self.log = log

    async def on_start(self) -> None:
        self.log.append(f"start {self.name}")
        self.spawn(asyncio.sleep(3600), "sleeper")

    async def on_stop(self) -> None:
        self.log.append(f"stop {self.name}")


async def test_supervisor_starts_in_order_stops_in_reverse_and_leaves_no_task() -> None:
    log: list[str] = []
    before = asyncio.all_tasks()
    async with Supervisor([Recorder("a", log), Recorder("b", log), Recorder("c", log)]):
        assert len(asyncio.all_tasks() - before) == 3
    assert log == ["start a", "start b", "start c", "stop c", "stop b", "stop a"]
    assert asyncio.all_tasks() - before == set()


async def test_a_crashed_task_is_reported_to_the_supervisor() -> None:
    class Crasher(Service):
        name = "crasher"

        async def on_start(self) -> None:
            self.spawn(self._boom(), "boom")

        async def _boom(self) -> None:
            await asyncio.sleep(0.01)
            raise RuntimeError("boom")

    async with Supervisor([Recorder("a", []), Crasher()]) as sup:
        child, exc = await asyncio.wait_for(sup.wait_any_crashed(), 2)
    assert child.name == "crasher" and str(exc) == "boom"


class FlakyRobot:
    """An adapter whose update stream breaks ``crashes`` times, then streams one telemetry."""

    def __init__(self, crashes: int) -> None:
        self.crashes = crashes
        self.connects = 0
        self.closes = 0

    @property
    def name(self) -> str:
        return "flaky"

    async def connect(self) -> None:
        self.connects += 1

    async def close(self) -> None:
        self.closes += 1

    async def updates(self) -> AsyncIterator[RobotUpdate]:
        if self.crashes > 0:
            self.crashes -= 1
            raise ConnectionError("link dropped")
        yield Telemetry("flaky", 0.0, 1.0, 2.0, 0.9)
        await asyncio.sleep(3600)

    async def follow(self, route: Route) -> None: ...
    async def pause(self) -> None: ...
    async def resume(self) -> None: ...
    async def cancel(self) -> None: ...
    async def return_home(self, way: Sequence[Waypoint] = ()) -> None: ...

    @property
    def home(self) -> tuple[float, float] | None:
        return None

    def restore_home(self, home: tuple[float, float]) -> None: ...


SPEC = RobotSpec("flaky", Platform.GROUND, 0.5)


@pytest.mark.parametrize(("crashes", "gives_up"), [(2, False), (5, True)])
async def test_fleet_restarts_a_crashed_adapter_with_a_rate_limit(crashes: int, gives_up: bool) -> None:
    robot = FlakyRobot(crashes)
    fleet = Fleet(
        [FleetMember(robot, SPEC)], restart=RestartPolicy(max_restarts=3, window_s=60, backoff_s=0.01)
    )
    async with fleet:
        for _ in range(200):
            if "flaky" in fleet.last or "flaky" in fleet.gave_up:
                break
            await asyncio.sleep(0.01)
        assert ("flaky" in fleet.gave_up) is gives_up
        assert ("flaky" in fleet.last) is not gives_up
    assert robot.connects == 1 + min(crashes, 3)
    assert robot.closes == robot.connects
