"""The MAVSDK drone adapter against the fake PX4 autopilot process, over MAVLink on loopback.

The first tests check the fake's own flight model in-process; the ``sitl`` ones run it as a process.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink.dialects.v20.common import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
)

from adapters.clock import ScaledClock
from adapters.errors import CommandRejectedError, NotConnectedError
from adapters.fake_autopilot import (
    AutopilotFault,
    FaultKind,
    MissionItem,
    Px4Mode,
    Vehicle,
    parse_fault,
)
from adapters.geo import GeoOrigin, to_geodetic
from adapters.mavsdk_config import MavsdkDroneConfig
from adapters.mavsdk_drone import MavsdkDrone, MavsdkHub
from adapters.protocol import Robot
from adapters.sitl import SitlProcess, free_port
from adapters.types import (
    LinkChanged,
    LinkState,
    RobotUpdate,
    Route,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
    home_route_id,
)

HOME = GeoOrigin(47.397742, 8.545594, 488.0)
SCALE = 20.0  # mission seconds per wall second, in the fake and in the adapter's clock
WAIT_S = 10.0  # wall seconds any one wait may take at most

SQUARE = Route(
    "square",
    (
        Waypoint(20.0, 0.0, target=1),
        Waypoint(20.0, 20.0),
        Waypoint(0.0, 20.0, target=2),
        Waypoint(0.0, 5.0, 3),
    ),
    hover_s=2.0,
)


class Updates:
    """One drone's update stream, read in the background so that waits never miss one."""

    def __init__(self, robot: Robot) -> None:
        self.seen: list[RobotUpdate] = []
        self._changed = asyncio.Event()
        self._stream = robot.updates()
        self._task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for u in self._stream:
            self.seen.append(u)
            self._changed.set()

    async def until(
        self, test: Callable[[RobotUpdate], bool], timeout_s: float = WAIT_S, since: int = 0
    ) -> RobotUpdate:
        """The first update from index ``since`` on that passes ``test``."""
        async with asyncio.timeout(timeout_s):
            i = since
            while True:
                while i < len(self.seen):
                    if test(self.seen[i]):
                        return self.seen[i]
                    i += 1
                self._changed.clear()
                await self._changed.wait()

    async def telemetry(
        self, test: Callable[[Telemetry], bool] = lambda t: True, since: int = 0
    ) -> Telemetry:
        u = await self.until(lambda u: isinstance(u, Telemetry) and test(u), since=since)
        assert isinstance(u, Telemetry)
        return u

    def of(self, kind: type[RobotUpdate], since: int = 0) -> list[RobotUpdate]:
        return [u for u in self.seen[since:] if isinstance(u, kind)]

    async def aclose(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self._stream.aclose()  # type: ignore[attr-defined]


@dataclass
class Sitl:
    """Start fake autopilots and drones on one port; everything stops with the test."""

    stack: contextlib.AsyncExitStack
    port: int
    hub: MavsdkHub
    clock: ScaledClock

    async def fake(self, *args: str, sysid: int = 1, home: GeoOrigin = HOME) -> SitlProcess:
        proc = SitlProcess(
            "adapters.fake_autopilot",
            [
                "--mavlink", f"udpout:127.0.0.1:{self.port}",
                "--sysid", str(sysid),
                "--home", f"{home.lat},{home.lon},{home.alt}",
                "--time-scale", str(SCALE),
                "--exit-after", "60",
                *args,
            ],
        )  # fmt: skip
        await proc.start()
        self.stack.push_async_callback(proc.stop)
        assert proc.ready_line == f"READY sysid={sysid}"
        return proc

    async def drone(self, name: str = "d1", sysid: int = 1, **config: Any) -> tuple[MavsdkDrone, Updates]:
        cfg = MavsdkDroneConfig(
            name, origin=HOME, url=self.hub.url, sysid=sysid, connect_timeout_s=5.0, **config
        )
        drone = MavsdkDrone(cfg, self.clock, self.hub)
        await drone.connect()
        self.stack.push_async_callback(drone.close)
        updates = Updates(drone)
        self.stack.push_async_callback(updates.aclose)
        return drone, updates

    async def flying(
        self, *fake_args: str, route: Route = SQUARE, **config: Any
    ) -> tuple[MavsdkDrone, Updates]:
        await self.fake(*fake_args)
        drone, updates = await self.drone(**config)
        await updates.telemetry()
        await drone.follow(route)
        return drone, updates


@pytest.fixture
async def sitl() -> AsyncIterator[Sitl]:
    port = free_port()
    async with contextlib.AsyncExitStack() as stack:
        hub = MavsdkHub(f"udpin://127.0.0.1:{port}")
        stack.push_async_callback(hub.close)
        yield Sitl(stack, port, hub, ScaledClock(SCALE))


def near(t: Telemetry, x: float, y: float, tol: float = 1.0) -> bool:
    return math.hypot(t.x - x, t.y - y) <= tol


def targets(updates: Sequence[RobotUpdate]) -> list[int]:
    return [u.target for u in updates if isinstance(u, TargetReached)]


# -- the fake's flight model, in process -----------------------------------------------------------


def item(
    seq: int, command: int, x: float = 0.0, y: float = 0.0, z: float = 10.0, p1: float = 0.0, p2: float = 0.0
) -> MissionItem:
    p = to_geodetic(HOME, x, y) if (x, y) != (0.0, 0.0) else None
    lat, lon = (round(p.lat * 1e7), round(p.lon * 1e7)) if p else (0, 0)
    return MissionItem(seq, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 1, (p1, p2, 0.0, 0.0), lat, lon, z)


def fly(vehicle: Vehicle, seconds: float, dt: float = 0.1, t0: float = 0.0) -> float:
    t = t0
    for _ in range(round(seconds / dt)):
        t += dt
        vehicle.step(t, dt)
        if vehicle.mission_state == MISSION_STATE_COMPLETE:
            break
    return t


def test_the_fake_flies_its_mission_at_the_mission_speed() -> None:
    reached: list[int] = []
    v = Vehicle(origin=HOME, cruise_speed=5.0, on_reached=reached.append)
    v.load_mission(
        [
            item(0, MAV_CMD_NAV_TAKEOFF),
            item(1, MAV_CMD_DO_CHANGE_SPEED, p1=1.0, p2=2.0),
            item(2, MAV_CMD_NAV_WAYPOINT, 20.0, 0.0, p1=3.0),
            item(3, MAV_CMD_NAV_WAYPOINT, 20.0, 10.0),
        ]
    )
    v.armed = True
    assert v.set_mode(Px4Mode.AUTO_MISSION) and v.mission_state == MISSION_STATE_ACTIVE
    t = fly(v, 60.0)
    assert reached == [0, 2, 3] and v.mission_state == MISSION_STATE_COMPLETE
    assert (v.e, v.n, v.u) == pytest.approx((20.0, 10.0, 10.0), abs=0.01)
    # 10 m up at 3 m/s, 30 m at 2 m/s, a 3 s hold
    assert t == pytest.approx(10 / 3 + 30 / 2 + 3, abs=0.5)
    assert v.battery < 1.0 and v.mode is Px4Mode.AUTO_MISSION


def test_the_fake_holds_once_a_mission_has_landed_it_and_it_disarms_as_px4_does() -> None:
    v = Vehicle(origin=HOME, cruise_speed=5.0)
    land = item(2, MAV_CMD_NAV_LAND, 10.0, 0.0, z=0.0)
    v.load_mission([item(0, MAV_CMD_NAV_TAKEOFF), item(1, MAV_CMD_NAV_WAYPOINT, 10.0, 0.0), land])
    v.armed = True
    assert v.set_mode(Px4Mode.AUTO_MISSION)
    fly(v, 60.0)
    assert v.mission_state == MISSION_STATE_COMPLETE and not v.armed and v.u == 0.0
    assert v.mode is Px4Mode.AUTO_LOITER


def test_a_stuck_fake_stays_put_and_a_hold_holds() -> None:
    v = Vehicle(origin=HOME, cruise_speed=5.0)
    v.load_mission([item(0, MAV_CMD_NAV_WAYPOINT, 50.0, 0.0)])
    v.armed, v.stuck = True, True
    v.set_mode(Px4Mode.AUTO_MISSION)
    fly(v, 5.0)
    assert (v.e, v.n, v.u) == (0.0, 0.0, 0.0)
    v.stuck = False
    fly(v, 3.0)
    assert v.e > 5.0
    v.set_mode(Px4Mode.AUTO_LOITER)
    here = (v.e, v.n, v.u)
    fly(v, 5.0)
    assert (v.e, v.n, v.u) == pytest.approx(here)


def test_fault_syntax() -> None:
    assert parse_fault("link_loss:20:5") == AutopilotFault(FaultKind.LINK_LOSS, 20.0, 5.0)
    assert parse_fault("arming_refused:0") == AutopilotFault(FaultKind.ARMING_REFUSED, 0.0)
    for bad in ("link_loss", "warp:1", "failed_leg:-1", "battery_sag:1:0", "stuck:x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_fault(bad)


@pytest.mark.sitl
async def test_discovery_and_telemetry(sitl: Sitl) -> None:
    proc = await sitl.fake()
    drone, updates = await sitl.drone()
    assert isinstance(drone, Robot)
    t = await updates.telemetry()
    assert t.robot == "d1"
    assert near(t, 0.0, 0.0, tol=0.2)
    assert 0.95 <= t.battery <= 1.0
    assert (t.armed, t.mode, t.healthy, t.moving) == (False, "posctl", True, False)
    assert t.at_s == pytest.approx(sitl.clock.now(), abs=SCALE * 1.0)
    await proc.stop()
    assert proc.returncode == 0


@pytest.mark.sitl
async def test_position_is_in_the_planning_frame(sitl: Sitl) -> None:
    p = to_geodetic(HOME, 30.0, -20.0)
    await sitl.fake("--fault", "battery_sag:0", home=GeoOrigin(p.lat, p.lon, HOME.alt))
    _, updates = await sitl.drone()
    t = await updates.telemetry()
    assert near(t, 30.0, -20.0, tol=0.2)
    # Faults count from the ground station's first message: the sag follows within moments.
    t = await updates.telemetry(lambda t: t.battery < 0.95)
    assert 0.5 <= t.battery <= 0.65  # a 40 % sag


@pytest.mark.sitl
async def test_a_route_reports_each_target_once_in_order_then_completes(sitl: Sitl) -> None:
    drone, updates = await sitl.flying()
    done = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)))
    assert done == RouteCompleted("d1", "square", done.at_s)
    assert targets(updates.seen) == [1, 2, 3]
    reached = updates.of(TargetReached)
    assert all(isinstance(u, TargetReached) and u.route_id == "square" for u in reached)
    times = [u.at_s for u in reached] + [done.at_s]
    assert times == sorted(times)
    # 20 + 20 + 20 + 15 m at 5 m/s and two 2 s hovers, after a 10 m climb: ~20 mission seconds
    assert 12.0 <= done.at_s - reached[0].at_s + 4.0 <= 40.0
    t = await updates.telemetry(since=updates.seen.index(done))
    assert near(t, 0.0, 5.0) and t.armed and t.mode == "mission"
    flying = [u for u in updates.of(Telemetry) if isinstance(u, Telemetry) and u.moving]
    assert flying, "telemetry showed the drone moving"
    # a second route from the air: no take-off, and nothing from the first route is reported again
    mark = len(updates.seen)
    await drone.follow(Route("again", (Waypoint(10.0, 5.0, target=9), Waypoint(10.0, 0.0, target=8))))
    done = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)), since=mark)
    assert done == RouteCompleted("d1", "again", done.at_s)
    assert targets(updates.seen[mark:]) == [9, 8]


async def held_still(updates: Updates) -> tuple[int, list[Telemetry]]:
    """After a pause or a cancel: the drone's telemetry once the hold has settled, for 15
    mission seconds (45 m at the route's speed), checked to be in hold mode and still; and
    where in ``updates`` it starts."""
    await asyncio.sleep(0.25)  # the hold settles
    mark = len(updates.seen)
    await asyncio.sleep(0.75)
    held = [u for u in updates.of(Telemetry, since=mark) if isinstance(u, Telemetry)]
    assert len(held) >= 2 and held[-1].mode == "hold"
    assert max(math.hypot(u.x - held[0].x, u.y - held[0].y) for u in held) < 0.5
    return mark, held


@pytest.mark.sitl
async def test_pause_holds_position_and_resume_finishes_the_route(sitl: Sitl) -> None:
    route = Route("long", (Waypoint(40.0, 0.0, target=1), Waypoint(40.0, 30.0, target=2)), speed=3.0)
    drone, updates = await sitl.flying(route=route)
    await updates.telemetry(lambda t: t.x > 5.0)
    await drone.pause()
    mark, _ = await held_still(updates)
    assert not updates.of(RouteCompleted) and not updates.of(RouteFailed)
    await drone.resume()
    done = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)), since=mark)
    assert isinstance(done, RouteCompleted) and done.route_id == "long"
    assert targets(updates.seen) == [1, 2]


@pytest.mark.sitl
async def test_a_cancel_holds_where_the_drone_is_and_a_new_route_goes_on_from_there(sitl: Sitl) -> None:
    """What the mission does when a new block lies ahead: hold at once (the route forgotten,
    nothing more reported for it), then fly the replan's route from where the drone holds."""
    route = Route("into", (Waypoint(40.0, 0.0, target=1), Waypoint(40.0, 30.0, target=2)), speed=3.0)
    drone, updates = await sitl.flying(route=route)
    await updates.telemetry(lambda t: t.x > 5.0)
    await drone.cancel()
    _, held = await held_still(updates)
    assert held[0].x < 40.0 - 5.0, "it stopped short of the first target"
    around = Route("around", (Waypoint(held[-1].x, 15.0), Waypoint(40.0, 15.0, target=5)), speed=3.0)
    mark = len(updates.seen)
    await drone.follow(around)
    done = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)), since=mark)
    assert done == RouteCompleted("d1", "around", done.at_s)
    assert targets(updates.seen) == [5], "nothing of the held route is reported, the new one's target is"
    t = await updates.telemetry(since=updates.seen.index(done))
    assert near(t, 40.0, 15.0)


@pytest.mark.sitl
async def test_return_home_lands_at_home(sitl: Sitl) -> None:
    route = Route("out", (Waypoint(40.0, 30.0, target=7),))
    drone, updates = await sitl.flying(route=route)
    await updates.until(lambda u: isinstance(u, RouteCompleted))
    mark = len(updates.seen)
    await drone.return_home()
    landed = await updates.telemetry(lambda t: near(t, 0.0, 0.0, tol=0.5) and not t.armed, since=mark)
    flown = [u for u in updates.of(Telemetry, since=mark) if isinstance(u, Telemetry) and u.armed]
    assert flown and flown[-1].mode == "return_to_launch", "it came down in return mode"
    assert landed.mode == "hold", "as PX4, it holds once it has landed and disarmed"
    assert not updates.of(RouteFailed)


@pytest.mark.sitl
async def test_return_home_by_a_way_flies_through_it_then_lands_at_home(sitl: Sitl) -> None:
    """The daemon's way around a no-fly area: a mission through its points to home, landing
    there (PX4's return to launch would fly straight home)."""
    route = Route("out", (Waypoint(40.0, 30.0, target=7),))
    drone, updates = await sitl.flying(route=route)
    await updates.until(lambda u: isinstance(u, RouteCompleted))
    assert drone.home is not None and math.hypot(*drone.home) < 0.5
    mark = len(updates.seen)
    await drone.return_home((Waypoint(40.0, 0.0),))
    await updates.telemetry(lambda t: near(t, 0.0, 0.0, tol=0.5) and not t.armed, since=mark)
    track = [u for u in updates.of(Telemetry, since=mark) if isinstance(u, Telemetry)]
    # on the legs (40, 30) -> (40, 0) -> (0, 0), wherever telemetry caught it
    assert all(min(abs(u.x - 40.0), abs(u.y)) < 2.0 for u in track), "it flew by the way"
    assert min(math.hypot(u.x - 20.0, u.y - 15.0) for u in track) > 5.0, "not straight home"
    assert not updates.of(RouteFailed)
    done = [u.route_id for u in updates.of(RouteCompleted, since=mark) if isinstance(u, RouteCompleted)]
    assert done == [home_route_id(drone.name)], "followed as a route: done as it lands"


@pytest.mark.sitl
async def test_a_way_home_the_vehicle_denies_is_a_typed_rejection_and_it_stays(sitl: Sitl) -> None:
    """PX4 denies a mission with an item too far from home (MAV_MISSION_DENIED): the return
    home is refused, not reported as begun, and the drone goes on holding where it is."""
    route = Route("out", (Waypoint(40.0, 30.0, target=7),))
    drone, updates = await sitl.flying("--max-distance", "100", route=route)
    await updates.until(lambda u: isinstance(u, RouteCompleted))
    with pytest.raises(CommandRejectedError) as err:
        await drone.return_home((Waypoint(500.0, 0.0),))
    assert (err.value.command, err.value.code) == ("return_home", "DENIED")
    mark = len(updates.seen)
    await asyncio.sleep(0.75)
    after = [u for u in updates.of(Telemetry, since=mark) if isinstance(u, Telemetry)]
    assert len(after) >= 2 and all(near(u, 40.0, 30.0, tol=1.0) and u.armed for u in after)
    assert all(u.mode != "return_to_launch" for u in after)


@pytest.mark.sitl
async def test_rtl_at_the_end_of_the_route(sitl: Sitl) -> None:
    route = Route("there-and-back", (Waypoint(30.0, 0.0, target=4),))
    _, updates = await sitl.flying(route=route, end="rtl")
    done = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)))
    assert isinstance(done, RouteCompleted)
    t = await updates.telemetry(lambda t: not t.armed, since=updates.seen.index(done))
    assert near(t, 0.0, 0.0, tol=0.5)


@pytest.mark.sitl
async def test_link_loss_is_reported_within_the_timeout_and_recovers(sitl: Sitl) -> None:
    # silent from 1.5 s to 3 s of wall time after the fake starts
    await sitl.fake("--fault", f"link_loss:{1.5 * SCALE}:{1.5 * SCALE}")
    started = time.monotonic()
    drone, updates = await sitl.drone(link_timeout_s=0.5)
    await updates.telemetry()
    lost = await updates.until(lambda u: isinstance(u, LinkChanged))
    lost_wall = time.monotonic()
    assert lost == LinkChanged("d1", lost.at_s, LinkState.LOST)
    assert 1.5 + 0.5 - 0.2 <= lost_wall - started <= 1.5 + 0.5 + 1.0
    before = [u for u in updates.seen[: updates.seen.index(lost)] if isinstance(u, Telemetry)]
    assert lost.at_s - before[-1].at_s <= (0.5 + 0.5) * SCALE
    with pytest.raises(CommandRejectedError) as err:
        await drone.follow(SQUARE)
    assert (err.value.command, err.value.code) == ("follow", "no_link")
    up = await updates.until(lambda u: isinstance(u, LinkChanged) and u.state is LinkState.UP)
    assert time.monotonic() - started >= 3.0 - 0.2
    assert up.at_s > lost.at_s
    await updates.telemetry(since=updates.seen.index(up))
    assert drone.link_up


@pytest.mark.sitl
async def test_arming_refused_is_a_typed_rejection(sitl: Sitl) -> None:
    await sitl.fake("--fault", "arming_refused:0")
    drone, updates = await sitl.drone()
    await updates.telemetry()
    with pytest.raises(CommandRejectedError) as err:
        await drone.follow(SQUARE)
    assert (err.value.robot, err.value.command, err.value.code) == ("d1", "follow", "COMMAND_DENIED")


@pytest.mark.sitl
async def test_a_mission_the_vehicle_refuses_is_a_typed_rejection(sitl: Sitl) -> None:
    await sitl.fake("--max-distance", "100")
    drone, updates = await sitl.drone()
    await updates.telemetry()
    with pytest.raises(CommandRejectedError) as err:
        await drone.follow(Route("far", (Waypoint(10.0, 0.0), Waypoint(500.0, 0.0, target=1))))
    assert (err.value.command, err.value.code) == ("follow", "DENIED")
    t = await updates.telemetry(since=len(updates.seen))
    assert not t.armed


@pytest.mark.sitl
async def test_a_failed_leg_fails_the_route_and_the_drone_holds(sitl: Sitl) -> None:
    _, updates = await sitl.flying("--fault", "failed_leg:0")
    failed = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)))
    assert isinstance(failed, RouteFailed)
    assert (failed.route_id, failed.code) == ("square", "aborted")
    assert "failed" in failed.reason
    t = await updates.telemetry(since=updates.seen.index(failed))
    assert t.mode == "hold" and t.armed


@pytest.mark.sitl
async def test_a_flat_battery_fails_the_route_and_the_drone_lands(sitl: Sitl) -> None:
    drone, updates = await sitl.flying("--fault", "flat_battery:0")
    failed = await updates.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed)))
    assert isinstance(failed, RouteFailed) and failed.code == "battery"
    t = await updates.telemetry(lambda t: not t.armed, since=updates.seen.index(failed))
    assert t.battery < 0.1 and t.mode == "hold", "landed (by its failsafe) and disarmed, it holds"
    with pytest.raises(CommandRejectedError) as err:
        await drone.follow(SQUARE)
    assert err.value.code == "COMMAND_DENIED"


@pytest.mark.sitl
async def test_two_drones_on_one_port(sitl: Sitl) -> None:
    east = to_geodetic(HOME, 25.0, 0.0)
    await asyncio.gather(sitl.fake(sysid=1), sitl.fake(sysid=2, home=GeoOrigin(east.lat, east.lon, HOME.alt)))
    (d1, u1), (d2, u2) = await asyncio.gather(sitl.drone("d1", sysid=1), sitl.drone("d2", sysid=2))
    t1, t2 = await asyncio.gather(u1.telemetry(), u2.telemetry())
    assert near(t1, 0.0, 0.0, tol=0.2) and near(t2, 25.0, 0.0, tol=0.2)
    r1 = Route("r1", (Waypoint(0.0, 15.0, target=1),))
    r2 = Route("r2", (Waypoint(25.0, 15.0, target=2), Waypoint(25.0, 30.0, target=3)))
    await asyncio.gather(d1.follow(r1), d2.follow(r2))
    done = await asyncio.gather(
        u1.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed))),
        u2.until(lambda u: isinstance(u, (RouteCompleted, RouteFailed))),
    )
    assert list(done) == [RouteCompleted("d1", "r1", done[0].at_s), RouteCompleted("d2", "r2", done[1].at_s)]
    assert targets(u1.seen) == [1] and targets(u2.seen) == [2, 3]
    assert all(u.robot == "d1" for u in u1.seen) and all(u.robot == "d2" for u in u2.seen)
    assert sitl.hub.is_open
    await d1.close()
    assert sitl.hub.is_open
    await d2.close()
    assert not sitl.hub.is_open


@pytest.mark.sitl
async def test_connect_times_out_without_a_vehicle(sitl: Sitl) -> None:
    cfg = MavsdkDroneConfig("ghost", origin=HOME, url=sitl.hub.url, sysid=9, connect_timeout_s=0.3)
    drone = MavsdkDrone(cfg, sitl.clock, sitl.hub)
    with pytest.raises(NotConnectedError):
        await drone.follow(SQUARE)
    with pytest.raises(CommandRejectedError) as err:
        await drone.connect()
    assert (err.value.command, err.value.code) == ("connect", "NO_SYSTEM")
    assert not sitl.hub.is_open
