"""A MAVSDK drone whose vehicle is switched on late, and what else it may hear on its port.

The daemon calls ``connect()`` again and again, on the same drone, until the vehicle is there:
after a failed attempt the drone and its hub must be as good as new. And a drone believes only
its own autopilot (its system id, component 1): not another vehicle on the same UDP port, not
another component of its own system (the fake's ``--companion`` is made to mislead).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import pytest

from adapters.clock import ScaledClock
from adapters.errors import CommandRejectedError, NotConnectedError
from adapters.geo import GeoOrigin, to_geodetic
from adapters.mavsdk_config import MavsdkDroneConfig
from adapters.mavsdk_drone import MavsdkDrone, MavsdkHub
from adapters.sitl import free_port
from adapters.types import (
    LinkChanged,
    LinkState,
    Route,
    RouteCompleted,
    RouteFailed,
    Telemetry,
    Waypoint,
)
from tests.test_mavlink_sitl import HOME, SCALE, Sitl, Updates, near, targets

sitl = pytest.mark.sitl

CONNECT_TIMEOUT_S = 0.3
HOP = Route("hop", (Waypoint(10.0, 0.0, target=1), Waypoint(10.0, 10.0, target=2)))
EAST = to_geodetic(HOME, 40.0, 0.0)
ELSEWHERE = GeoOrigin(EAST.lat, EAST.lon, HOME.alt)  # where the other vehicle stands


@pytest.fixture
async def site() -> AsyncIterator[Sitl]:
    port = free_port()
    async with contextlib.AsyncExitStack() as stack:
        hub = MavsdkHub(f"udpin://127.0.0.1:{port}")
        stack.push_async_callback(hub.close)
        yield Sitl(stack, port, hub, ScaledClock(SCALE))


def drone_on(site: Sitl, name: str = "d1", sysid: int = 1, **config: float) -> MavsdkDrone:
    cfg = MavsdkDroneConfig(
        name, origin=HOME, url=site.hub.url, sysid=sysid, connect_timeout_s=CONNECT_TIMEOUT_S, **config
    )
    drone = MavsdkDrone(cfg, site.clock, site.hub)
    site.stack.push_async_callback(drone.close)
    return drone


async def connect_retrying(drone: MavsdkDrone, attempts: int = 30) -> list[str]:
    """Connect as the daemon does, again after each failure; the codes of the failed attempts."""
    codes: list[str] = []
    for _ in range(attempts):
        try:
            await drone.connect()
            return codes
        except CommandRejectedError as e:
            assert e.command == "connect"
            codes.append(e.code)
    raise AssertionError(f"not connected after {attempts} attempts: {codes}")


def updates_of(site: Sitl, drone: MavsdkDrone) -> Updates:
    updates = Updates(drone)
    site.stack.push_async_callback(updates.aclose)
    return updates


async def fly(updates: Updates, drone: MavsdkDrone, route: Route = HOP) -> RouteCompleted | RouteFailed:
    mark = len(updates.seen)
    await drone.follow(route)
    done = await updates.until(lambda u: isinstance(u, RouteCompleted | RouteFailed), since=mark)
    assert isinstance(done, RouteCompleted | RouteFailed)
    return done


@sitl
async def test_a_drone_switched_on_late_connects_on_a_later_attempt_and_flies(site: Sitl) -> None:
    drone = drone_on(site)
    for _ in range(2):  # nothing there: each attempt fails and lets go of the hub
        with pytest.raises(CommandRejectedError) as err:
            await drone.connect()
        assert err.value.code == "NO_SYSTEM"
        assert not site.hub.is_open
    with pytest.raises(NotConnectedError):
        await drone.follow(HOP)
    await site.fake()  # switched on
    await connect_retrying(drone)
    assert site.hub.is_open and drone.link_up
    updates = updates_of(site, drone)
    t = await updates.telemetry()
    assert near(t, 0.0, 0.0, tol=0.2) and (t.armed, t.mode, t.healthy) == (False, "posctl", True)
    done = await fly(updates, drone)
    assert done == RouteCompleted("d1", "hop", done.at_s) and targets(updates.seen) == [1, 2]
    assert not updates.of(LinkChanged)  # nothing from the failed attempts is left over


@sitl
async def test_a_vehicle_without_a_position_yet_times_out_then_connects(site: Sitl) -> None:
    """PX4 before its GPS fix: heartbeats, but no GLOBAL_POSITION_INT and no home."""
    await site.fake("--gps-fix-after", "1.5")
    drone = drone_on(site)
    codes = await connect_retrying(drone)
    assert codes and set(codes) == {"TIMEOUT"}
    updates = updates_of(site, drone)
    t = await updates.telemetry()
    assert near(t, 0.0, 0.0, tol=0.2) and t.healthy and t.battery > 0.9
    done = await fly(updates, drone)
    assert isinstance(done, RouteCompleted) and targets(updates.seen) == [1, 2]


@sitl
async def test_a_drone_retries_on_a_hub_another_drone_keeps_open(site: Sitl) -> None:
    await site.fake(sysid=2, home=ELSEWHERE)
    other = drone_on(site, "d2", sysid=2)
    await other.connect()
    drone = drone_on(site, "d1", sysid=1)
    with pytest.raises(CommandRejectedError) as err:  # vehicle 2 is heard, but it is not ours
        await drone.connect()
    assert err.value.code == "NO_SYSTEM" and site.hub.is_open
    await site.fake(sysid=1)
    await connect_retrying(drone)
    mine, theirs = updates_of(site, drone), updates_of(site, other)
    t1, t2 = await asyncio.gather(mine.telemetry(), theirs.telemetry())
    assert near(t1, 0.0, 0.0, tol=0.2) and near(t2, 40.0, 0.0, tol=0.2)
    done, _ = await asyncio.gather(
        fly(mine, drone), fly(theirs, other, Route("r2", (Waypoint(40.0, 15.0, target=5),)))
    )
    assert done == RouteCompleted("d1", "hop", done.at_s) and targets(mine.seen) == [1, 2]
    assert targets(theirs.seen) == [5]
    await drone.close()
    assert site.hub.is_open  # still the other drone's
    await drone.connect()  # and a closed drone connects again
    assert near(await mine.telemetry(since=len(mine.seen)), 10.0, 10.0, tol=0.5)


@sitl
async def test_other_components_and_other_vehicles_never_feed_the_drone(site: Sitl) -> None:
    """Its own system's companion claims to be landing 300 m away on a flat battery, having
    finished the mission; vehicle 2 on the same port sags its battery and sits in posctl.
    None of it reaches the drone's reports or its judgement of the route."""
    await asyncio.gather(
        site.fake("--companion"),
        site.fake("--fault", "battery_sag:0", sysid=2, home=ELSEWHERE),
    )
    drone = drone_on(site)
    await connect_retrying(drone)
    updates = updates_of(site, drone)
    t = await updates.telemetry()
    assert near(t, 0.0, 0.0, tol=0.2)
    assert (t.armed, t.mode, t.healthy, t.moving) == (False, "posctl", True, False)
    assert t.battery > 0.95
    done = await fly(updates, drone)
    assert done == RouteCompleted("d1", "hop", done.at_s)
    assert targets(updates.seen) == [1, 2]
    tel = [u for u in updates.seen if isinstance(u, Telemetry)]
    assert all(-1.0 <= u.x <= 11.0 and -1.0 <= u.y <= 11.0 and u.battery > 0.8 for u in tel)
    assert {u.mode for u in tel} <= {"posctl", "mission"}
    assert not updates.of(RouteFailed)


@sitl
async def test_a_silent_autopilot_is_lost_though_its_companion_and_a_neighbour_talk(site: Sitl) -> None:
    # silent from 1.5 s to 3 s (wall) after the first message from the ground station
    await asyncio.gather(
        site.fake("--companion", "--fault", f"link_loss:{1.5 * SCALE}:{1.5 * SCALE}"),
        site.fake(sysid=2, home=ELSEWHERE),
    )
    drone = drone_on(site, link_timeout_s=0.5)
    await connect_retrying(drone)
    updates = updates_of(site, drone)
    await updates.telemetry()
    lost = await updates.until(lambda u: isinstance(u, LinkChanged))
    assert isinstance(lost, LinkChanged) and lost.state is LinkState.LOST
    with pytest.raises(CommandRejectedError) as err:
        await drone.follow(HOP)
    assert err.value.code == "no_link"
    up = await updates.until(lambda u: isinstance(u, LinkChanged) and u.state is LinkState.UP)
    t = await updates.telemetry(since=updates.seen.index(up))
    assert near(t, 0.0, 0.0, tol=0.2) and t.battery > 0.95
