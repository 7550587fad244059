"""The daemon as a supervisor: it keeps operator decisions across restarts, survives a crashed
mission, and runs with a drone that is switched off, picking it up when it appears."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from adapters.clock import ScaledClock
from adapters.geo import to_geodetic
from adapters.mavsdk_config import MavsdkDroneConfig
from adapters.sim import SimRobotSpec, SimulatedRobot
from adapters.sitl import SitlProcess, free_port
from choral_daemon.config import DaemonConfig, RobotConfig
from choral_daemon.daemon import Daemon, make_adapters
from choral_daemon.journal import EventRecord
from choral_daemon.mission import MissionPhase, MissionSpec, ReplanPolicy
from planners.scenarios import orchard_team

DEPOT = (1.5, 1.5)
P = MissionPhase


def config(state: Path, robots: tuple[RobotConfig, ...], scale: float, **policy: Any) -> DaemonConfig:
    return DaemonConfig(
        socket=state / "choral.sock",
        state_dir=state,
        time_scale=scale,
        robots=robots,
        policy=ReplanPolicy(**{"lost_after_s": 8.0, "replan_time_limit_s": 0.5, **policy}),
    )


def sim_daemon(state: Path, scale: float = 15.0) -> Daemon:
    robots = tuple(RobotConfig(r) for r in orchard_team().robots)
    return Daemon(config(state, robots, scale), default_start=DEPOT)


async def until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.05)
    assert predicate(), what


def robot_report(daemon: Daemon, name: str) -> dict[str, Any]:
    robots: list[dict[str, Any]] = daemon.status()["robots"]
    return next(r for r in robots if r["name"] == name)


async def test_a_restart_keeps_disable_robot_and_return_home(tmp_path: Path) -> None:
    first = sim_daemon(tmp_path)
    async with first:
        await first.submit(MissionSpec(name="keep", scenario="orchard", time_limit_s=0.5))
        runner = first.running("t")
        await until(lambda: runner.phase is P.MONITOR, 30, "the first plan dispatched")
        assert not (await runner.set_robot_enabled("ugv2", False)).refused
        assert not (await runner.return_home("uav1")).refused
    second = sim_daemon(tmp_path)
    events: list[EventRecord] = []
    second.subscribe(events.append)
    async with second:
        runner = second.running("t")
        assert runner.resumed
        await until(lambda: runner.state.plans and "resumed" in runner.state.plans[-1].triggers, 30, "replan")
        assert robot_report(second, "ugv2")["final_state"].startswith("disabled")
        assert robot_report(second, "uav1")["final_state"].startswith("sent home")
        await asyncio.wait_for(runner.finished.wait(), 90)
        report = second.status()
    assert report["outcome"] == "done"
    plans = [e for e in events if e.type == "plan"]
    assert plans and all(set(e.data["routes"]) <= {"ugv1"} for e in plans), "neither got work again"
    late = [e.data["robot"] for e in events if e.type == "target_inspected"]
    assert late and set(late) == {"ugv1"}


async def test_a_mission_whose_plans_keep_failing_ends_failed_and_the_daemon_keeps_serving(
    tmp_path: Path,
) -> None:
    from choral_daemon.mission.runner import PLAN_ATTEMPTS

    daemon = sim_daemon(tmp_path)
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    async with daemon:

        async def broken(request: object) -> Any:
            raise RuntimeError("solver exploded")

        daemon.planner.compute = broken  # type: ignore[method-assign]
        await daemon.submit(MissionSpec(name="boom", scenario="orchard"))
        runner = daemon.running("t")
        await asyncio.wait_for(runner.finished.wait(), 30)
        report = daemon.status()
        assert report["outcome"] == "failed" and "solver exploded" in report["reason"]
        assert f"{PLAN_ATTEMPTS} attempts" in report["reason"]
        # Each failure was told, the last one as the last.
        failed = [e for e in events if e.type == "plan_failed"]
        assert [e.data["attempt"] for e in failed] == list(range(1, PLAN_ATTEMPTS + 1))
        assert all(e.data["retry_s"] for e in failed[:-1]) and failed[-1].data["retry_s"] is None
        assert daemon.started, "the daemon is still up"
        # ... and takes the next mission.
        daemon.planner.compute = type(daemon.planner).compute.__get__(daemon.planner)  # type: ignore[method-assign]
        await daemon.submit(MissionSpec(name="next", scenario="orchard", time_limit_s=0.5))
        await asyncio.wait_for(daemon.running("t").finished.wait(), 60)
        assert daemon.status()["outcome"] == "done"


class RefusesPause(SimulatedRobot):
    async def pause(self) -> None:
        from adapters.errors import CommandRejectedError

        raise CommandRejectedError(self.name, "pause", "DENIED", "the robot will not stop")


async def test_a_robot_that_refuses_to_pause_is_named_and_keeps_moving(tmp_path: Path) -> None:
    robots = tuple(RobotConfig(r) for r in orchard_team().robots)
    clock = ScaledClock(15.0)
    adapters = [
        (RefusesPause if r.spec.name == "ugv1" else SimulatedRobot)(
            SimRobotSpec(r.spec.name, DEPOT, r.spec.speed), clock
        )
        for r in robots
    ]
    daemon = Daemon(config(tmp_path, robots, 15.0, behind_schedule_s=1e6), clock=clock, adapters=adapters)
    async with daemon:
        await daemon.submit(MissionSpec(name="p", scenario="orchard", time_limit_s=0.5))
        runner = daemon.running("t")
        await until(lambda: runner.phase is P.MONITOR, 30, "dispatched")
        await until(lambda: runner.state.robots["ugv1"].following, 30, "ugv1 drives")
        outcome = await runner.pause()
        assert runner.phase is P.PAUSED
        assert set(outcome.refused) == {"ugv1"} and "DENIED" in outcome.refused["ugv1"]
        ugv1 = adapters[[r.spec.name for r in robots].index("ugv1")]
        assert isinstance(ugv1, SimulatedRobot)
        at = ugv1.position
        await asyncio.sleep(0.5)
        assert ugv1.position != at, "it keeps moving"
        assert "refused to pause" in robot_report(daemon, "ugv1")["final_state"]
        await runner.resume_mission()
        await asyncio.wait_for(runner.finished.wait(), 90)
        assert daemon.status()["outcome"] == "done"


@pytest.mark.sitl
async def test_a_drone_switched_off_at_start_is_planned_without_then_picked_up(tmp_path: Path) -> None:
    scale = 10.0
    port = free_port()
    from adapters.geo import GeoOrigin
    from choral_daemon.sitl_fleet import DEMO_ORIGIN

    origin = GeoOrigin(*DEMO_ORIGIN)
    team = {r.name: r for r in orchard_team().robots}
    link = MavsdkDroneConfig(
        name="uav1",
        url=f"udpin://127.0.0.1:{port}",
        sysid=1,
        origin=origin,
        altitude_m=3.0,
        connect_timeout_s=1.0,
        speed=team["uav1"].speed,
    )
    robots = (
        RobotConfig(team["uav1"], "mavsdk", (), link),
        RobotConfig(team["ugv1"]),
        RobotConfig(team["ugv2"]),
    )
    cfg = config(tmp_path, robots, scale, reconnect_s=0.5, first_report_s=30.0, behind_schedule_s=1e6)
    clock = ScaledClock(scale)
    daemon = Daemon(cfg, clock=clock, adapters=make_adapters(robots, clock, DEPOT))
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    home = to_geodetic(origin, *DEPOT)
    autopilot = SitlProcess(
        "adapters.fake_autopilot",
        ["--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", "1", "--speed", "1",
         "--home", f"{home.lat:.9f},{home.lon:.9f},{home.alt:.3f}", "--time-scale", f"{scale:g}"],
    )  # fmt: skip
    try:
        async with daemon:
            await daemon.submit(MissionSpec(name="off", scenario="orchard", time_limit_s=0.5))
            runner = daemon.running("t")
            await until(lambda: bool(runner.state.plans), 30, "a first plan without the drone")
            assert runner.state.robots["uav1"].link.value == "lost"
            assert "cannot be reached" in runner.state.robots["uav1"].lost_reason
            assert "uav1" not in runner.state.plans[0].routes
            assert set(runner.state.plans[0].routes) == {"ugv1", "ugv2"}
            await autopilot.start()
            await until(lambda: any("uav1" in p.routes for p in runner.state.plans), 60, "the drone planned")
            await asyncio.wait_for(runner.finished.wait(), 120)
            report = daemon.status()
    finally:
        await autopilot.stop()
    assert report["outcome"] == "done"
    found = [e for e in events if e.type == "robot_found" and e.data["robot"] == "uav1"]
    assert found
    by = {e.data["robot"] for e in events if e.type == "target_inspected" and e.id > found[0].id}
    assert "uav1" in by, "the drone inspected targets once it appeared"
