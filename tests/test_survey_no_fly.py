"""The survey flight keeps out of the areas blocked for drones (no-fly zones), and flies over
those blocked for ground robots only."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import shapely

from adapters.types import RobotUpdate, Telemetry
from choral_daemon.daemon import Daemon
from choral_daemon.journal import EventRecord
from choral_daemon.mission import MissionRunner, MissionSpec
from choral_daemon.mission.survey import RouteProgress, survey_session
from choral_daemon.mission.world import load_grid
from choral_daemon.view.channels import describe
from planners.blocking import BlockedArea
from planners.mapping.keep_out import route_around
from planners.team import Platform
from tests.test_daemon_supervision import until
from tests.test_mission import DEPOT, P, make_daemon

NO_FLY = BlockedArea(centre=(18.0, 12.0), radius=2.5)
GROUND_ONLY = BlockedArea(centre=(8.0, 18.0), radius=1.5, platform=Platform.GROUND)


def nearest(route: list[tuple[float, float]], area: BlockedArea) -> float:
    """How close the route's legs come to the area's edge."""
    assert area.centre is not None
    legs = shapely.linestrings(np.stack([np.asarray(route[:-1]), np.asarray(route[1:])], axis=1))
    return float(np.min(shapely.distance(legs, shapely.Point(area.centre)))) - area.radius


def closest(track: list[tuple[float, float]], area: BlockedArea) -> float:
    """How close the reported positions came to the area's edge."""
    assert area.centre is not None
    return float(np.min(np.hypot(*(np.asarray(track) - area.centre).T))) - area.radius


def test_progress_along_a_bent_route_does_not_jump_to_a_later_pass() -> None:
    """A route bent around an area has legs of millimetres where it meets the outline; a
    surveyor's reports a few centimetres off its route still follow it leg by leg."""
    spec = MissionSpec(name="p", scenario="orchard", survey="simulated")
    plan = survey_session(load_grid(spec), spec).plan
    route = route_around([DEPOT, *plan.waypoints, DEPOT], [NO_FLY], spec.safety_distance)
    pts = np.asarray(route.waypoints)
    legs = np.hypot(*np.diff(pts, axis=0).T)
    assert legs.min() < 0.05  # (what this is about)
    run = np.concatenate([[0.0], np.cumsum(legs)])
    rng = np.random.default_rng(4)
    progress = RouteProgress.shooting(route.waypoints, plan.frame_spacing)
    for s in np.arange(0.0, run[-1], 0.25):
        x, y = np.interp(s, run, pts[:, 0]), np.interp(s, run, pts[:, 1])
        noise = rng.normal(0.0, 0.05, 2)
        got = progress.advance(float(x + noise[0]), float(y + noise[1]))
        assert -2.5 < got - s < 1.0, (s, got)  # (at a turn it keeps to the leg before a little)


async def surveying(
    daemon: Daemon, spec: MissionSpec
) -> tuple[MissionRunner, list[EventRecord], list[tuple[float, float]]]:
    """``spec`` submitted: its runner, the events from now on, and the surveyor's reported track
    while it surveys."""
    events: list[EventRecord] = []
    track: list[tuple[float, float]] = []
    daemon.subscribe(events.append)
    await daemon.submit(spec)
    runner = daemon.running(spec.name)

    def on_update(u: RobotUpdate) -> None:
        if isinstance(u, Telemetry) and u.robot == "uav1" and runner.phase is P.SURVEY:
            track.append((u.x, u.y))

    daemon.fleet.subscribe(on_update)
    return runner, events, track


async def test_the_surveyor_flies_around_a_no_fly_area_and_over_a_ground_only_one(tmp_path: Path) -> None:
    spec = MissionSpec(
        name="nf", scenario="orchard", time_limit_s=0.5, survey="simulated", survey_speed=4.0,
        blocked=(GROUND_ONLY, NO_FLY),
    )  # fmt: skip
    pattern = (DEPOT, *survey_session(load_grid(spec), spec).plan.waypoints, DEPOT)
    assert nearest(list(pattern), NO_FLY) < 0  # the pattern alone flies right over it
    daemon = make_daemon(tmp_path, scale=40.0)
    async with daemon:
        runner, events, track = await surveying(daemon, spec)
        await asyncio.wait_for(runner.finished.wait(), 90.0)
        report = daemon.status()
    assert report["outcome"] == "done"
    (started,) = [e for e in events if e.type == "survey_started"]
    (survey,) = [e for e in events if e.type == "survey"]
    assert started.data["around"] == [2] and started.data["unreached"] == 0
    assert describe(started.type, started.at_s, started.data).endswith(", around blocked area 2")
    route = [DEPOT, *(tuple(p) for p in started.data["waypoints"])]
    assert route[-1] == DEPOT
    # The drone went round: never within the safety distance of the no-fly area, and it flew
    # the route to its end (the track covers it), over the ground robots' area.
    assert len(track) > 20
    assert closest(track, NO_FLY) >= spec.safety_distance - 1e-6
    assert nearest(route, NO_FLY) >= spec.safety_distance - 1e-9
    assert closest(track, GROUND_ONLY) < 0
    assert math.dist(track[-1], DEPOT) < 0.5
    assert started.data["length_m"] > shapely.LineString(pattern).length
    assert survey.data["frames"] > 0


def point_ahead(route: tuple[tuple[float, float], ...], metres: float) -> tuple[float, float]:
    """The point ``metres`` along ``route``."""
    pts = np.asarray(route, dtype=np.float64)
    run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    return float(np.interp(metres, run, pts[:, 0])), float(np.interp(metres, run, pts[:, 1]))


async def test_an_area_blocked_for_drones_in_the_surveyors_way_reroutes_the_rest_of_its_flight(
    tmp_path: Path,
) -> None:
    spec = MissionSpec(name="rr", scenario="orchard", time_limit_s=0.5, survey="simulated", survey_speed=4.0)
    daemon = make_daemon(tmp_path, scale=10.0)
    async with daemon:
        runner, events, track = await surveying(daemon, spec)
        await until(lambda: len(track) > 30, 30.0, "the surveyor flies its pattern")
        flight = runner._flight
        assert flight is not None
        area = BlockedArea(
            centre=point_ahead(flight.progress.ahead(), 15.0), radius=1.0, platform=Platform.AERIAL
        )
        blocked_at = len(track)
        before = flight.progress.ahead()
        area_id, held, rerouted = await runner.block(area)
        assert held == () and rerouted == ("uav1",)
        # A block for ground robots only, in its way too, changes nothing for it.
        ahead = runner._flight.progress.ahead() if runner._flight is not None else ()
        ground = BlockedArea(centre=point_ahead(ahead, 30.0), radius=1.0, platform=Platform.GROUND)
        assert (await runner.block(ground))[2] == ()
        await until(lambda: runner.phase is not P.SURVEY, 60.0, "the survey ends")
        await runner.abort()  # (what follows is any mission's)
    # From the block on, the drone kept the safety distance from the area, and it came home.
    after = track[blocked_at:]
    assert len(after) > 20 and closest(after, area) >= spec.safety_distance - 1e-6
    assert math.dist(track[-1], DEPOT) < 0.5
    (reroute,) = [e for e in events if e.type == "survey_rerouted"]
    assert reroute.data["area_id"] == area_id and reroute.data["around"] == [area_id]
    # The rest of the pattern is all there, but where it came into the area.
    rest = shapely.LineString([before[0], *(tuple(p) for p in reroute.data["waypoints"])])
    assert area.centre is not None
    for p in before[1:]:
        if math.dist(p, area.centre) > area.radius + spec.safety_distance + 0.05:
            assert rest.distance(shapely.Point(p)) < 0.05, p
    assert describe(reroute.type, reroute.at_s, reroute.data).startswith(
        f"survey: blocked area {area_id} comes in uav1's way"
    )
    (survey,) = [e for e in events if e.type == "survey"]
    assert survey.data["frames"] > 0
