"""The mission's asyncio shell: journal a fact, fold it, carry out what the fold asks.

Everything that changes the mission goes through :meth:`MissionRunner.step`, which runs on
the event loop without awaiting: robot updates (from the fleet), operator commands (from
the socket), the monitor's decisions, plans and the robots' answers to commands. Each step
writes the fact (and its notices) to the journal, adopts the folded state, and queues the
commands: one queue per robot, so a robot's commands are carried out in the order decided.
Planning runs in the worker process; a plan computed for a state that has since been given
a new trigger is dropped and asked again.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import structlog

from adapters.clock import Clock
from adapters.errors import AdapterError
from adapters.types import (
    LinkChanged,
    LinkState,
    RobotUpdate,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
    home_route_id,
)
from planners.blocking import BlockedArea, Near, block_grid, entry_ahead, reached_from
from planners.errors import MapError, PlanningError
from planners.grid import SemanticGrid
from planners.mapping.errors import MappingError
from planners.mapping.keep_out import AroundRoute, route_around
from planners.maps import load_map, save_map, updated_map
from planners.planning import Plan
from planners.team import Platform, RobotSpec
from planners.way_home import air_way, ground_way

from ..fleet import Fleet
from ..journal import EventRecord, Journal
from ..service import Service
from . import events as ev
from .commands import NO_WAY_HOME, Command, Follow, Hold, Pause, Resume, ReturnHome
from .fold import apply, refusal, replay, wants_plan
from .monitor import watch, worth_journaling
from .phases import MissionPhase
from .planning import (
    PlanRequest,
    compute_plan,
    plan_fact,
    plan_request,
    route_from_here,
    trivial_plan,
    way_ahead,
)
from .policy import ReplanPolicy
from .report import mission_report
from .spec import MissionSpec
from .state import AT_HOME_M, Link, MissionState
from .survey import RouteProgress, SurveyCamera, SurveyError, survey_camera
from .world import World, load_grid, new_target, target_specs, world_of, world_on

log = structlog.get_logger("choral.mission")
P = MissionPhase

#: Wall seconds a robot may take to answer one command before it counts as refused.
COMMAND_TIMEOUT_S = 30.0
#: Mission seconds between two runs of the monitor.
WATCH_PERIOD_S = 0.5
#: Wall seconds between two looks at the survey camera's health.
CAMERA_WATCH_S = 0.25
#: Plans that may fail in a row (a planning error, its worker lost) before the mission fails;
#: meanwhile the robots keep their routes, and the plan is asked again after PLAN_RETRY_S.
PLAN_ATTEMPTS = 3
#: Mission seconds before a failed plan is tried again.
PLAN_RETRY_S = 2.0


class CommandError(Exception):
    """An operator command that cannot be carried out; nothing was changed."""


@dataclass(slots=True)
class _SurveyFlight:
    """The survey flight in the air: its camera, how far along it the surveyor is, and what a
    route of the rest of it is sent with."""

    robot: str
    route_id: str  # the survey's first route; its reroutes are numbered after it
    flying: str  # the route it flies now
    camera: SurveyCamera
    progress: RouteProgress
    speed: float | None
    altitude_m: float
    reroutes: int = 0


@dataclass(frozen=True, slots=True)
class Outcome:
    """What an operator command came to: the phase after it, and the robots that refused."""

    phase: MissionPhase
    refused: dict[str, str]
    robots: tuple[str, ...] = ()


class MissionRunner(Service):
    """Runs one mission over the fleet, journaling everything it learns and decides."""

    name = "mission"

    def __init__(
        self,
        *,
        mission_id: int,
        spec: MissionSpec,
        fleet: Fleet,
        journal: Journal,
        clock: Clock,
        policy: ReplanPolicy,
        publish: Callable[[EventRecord], None] = lambda e: None,
        planner: Callable[[PlanRequest], Awaitable[Plan]] | None = None,
        time_offset: float = 0.0,
    ) -> None:
        super().__init__()
        self.mission_id = mission_id
        self.spec = spec
        self.fleet = fleet
        self.journal = journal
        self.clock = clock
        self.policy = policy
        self.publish = publish
        self.planner = planner or (lambda request: asyncio.to_thread(compute_plan, request))
        self.state = MissionState()
        self.world: World | None = None
        self.finished = asyncio.Event()
        self.resumed = False
        self._offset = time_offset
        self._t0 = 0.0
        self._specs: dict[str, RobotSpec] = {}
        self._latest: dict[str, Telemetry] = {}
        self._heard: dict[str, float] = {}  # mission time of each robot's last telemetry
        self._blocked_grids: dict[tuple[tuple[int, BlockedArea], ...], SemanticGrid] = {}
        self._queues: dict[str, asyncio.Queue[tuple[Command, asyncio.Future[ev.Fact | None]]]] = {}
        self._plan_wanted = asyncio.Event()
        self._plan_failures = 0  # plans failed in a row
        self._changed = asyncio.Event()
        self._unsubscribe: Callable[[], None] | None = None
        self._flight: _SurveyFlight | None = None

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def phase(self) -> MissionPhase:
        return self.state.phase

    def ended(self) -> bool:
        return self.state.phase.terminal

    def now(self) -> float:
        return self._offset + self.clock.now() - self._t0

    async def on_start(self) -> None:
        """Fold the journal and start running; no robot is commanded before the first step."""
        self._t0 = self.clock.now()
        names = self.spec.robots or tuple(self.fleet.members)
        unknown = [n for n in names if n not in self.fleet.members]
        if unknown:
            raise CommandError(f"mission {self.spec.name!r} names robots the daemon does not have: {unknown}")
        self._specs = {n: self.fleet.members[n].spec for n in names}
        records = self.journal.events(self.mission_id, facts_only=True)
        self.state = replay(ev.decode(r.type, r.at_s, r.data) for r in records)
        self.resumed = bool(records)
        for name, robot in self.state.robots.items():  # (an ended mission's homes are its own)
            if robot.home is not None and name in self._specs and not self.state.phase.terminal:
                self.fleet.adapter(name).restore_home(robot.home)
        self._unsubscribe = self.fleet.subscribe(self._on_update)
        self.spawn(self._main(), "main")

    async def on_stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None

    def on_crash(self, exc: BaseException) -> None:
        """A crashed task of the mission ends it FAILED; the daemon goes on serving."""
        self._fail(f"the mission crashed: {exc!r}")
        super().on_crash(exc)

    def _fail(self, reason: str) -> None:
        """End the mission FAILED with ``reason``, if the journal can still say so."""
        if self.ended():
            return
        try:
            self.step(ev.MissionFailed(self.now(), reason))
        except Exception:
            log.exception("mission_fail_not_journaled", mission=self.spec.name, reason=reason)
        self.finished.set()

    # -- the one way the mission changes ---------------------------------------------------

    def step(self, fact: ev.Fact) -> list[asyncio.Future[ev.Fact | None]]:
        """Journal ``fact``, fold it, and queue the commands it implies (their futures)."""
        before = self.state
        result = apply(before, fact)
        after = result.state
        outcome = {P.DONE: "done", P.ABORTED: "aborted", P.FAILED: "failed"}.get(after.phase)
        records = self.journal.append(
            self.mission_id,
            fact.at_s,
            (fact.kind, ev.encode(fact)),
            [(n.kind, n.data) for n in result.notices],
            phase=after.phase.value if after.phase is not before.phase else None,
            outcome=outcome,
        )
        self.state = after
        for record in records:
            self.publish(record)
            if not record.fact or record.type not in _QUIET:
                log.info(record.type, mission=self.spec.name, at_s=round(record.at_s, 2), **record.data)
        futures = [self._queue(c) for c in result.commands]
        self._changed.set()
        self._changed = asyncio.Event()
        if after.phase.terminal:
            self.finished.set()
        if wants_plan(after):
            self._plan_wanted.set()
        return futures

    def _notice(self, kind: str, **data: Any) -> None:
        for record in self.journal.append(self.mission_id, self.now(), None, [(kind, data)]):
            self.publish(record)
            log.info(kind, mission=self.spec.name, **data)

    async def until(self, predicate: Callable[[MissionState], bool]) -> None:
        """Wait until the state satisfies ``predicate``."""
        while not predicate(self.state):
            await self._changed.wait()

    # -- robot updates -----------------------------------------------------------------------

    def _on_update(self, update: RobotUpdate) -> None:
        if update.robot not in self._specs or self.ended() or self.state.phase is P.IDLE:
            if isinstance(update, Telemetry):
                self._latest[update.robot] = update
            return
        try:
            fact = self._fact_of(update)
            if fact is not None:
                self.step(fact)
            if isinstance(update, Telemetry):
                home = self._home_moved(update.robot)
                if home is not None:
                    self.step(home)
        except Exception as e:  # the journal cannot be written: the mission cannot go on safely
            log.exception("mission_update_failed", mission=self.spec.name, update=repr(update))
            self._fail(f"could not record an update from {update.robot}: {e}")

    def _fact_of(self, u: RobotUpdate) -> ev.Fact | None:
        now = self.now()
        robot = self.state.robots.get(u.robot)
        match u:
            case Telemetry():
                self._latest[u.robot] = u
                self._heard[u.robot] = now
                if robot is None:
                    return None
                last = None
                if robot.link is Link.UP and robot.position is not None:
                    x, y = robot.position
                    last = ev.Reported(robot.reported_at, u.robot, x, y, robot.battery, robot.moving)
                if not worth_journaling(last, u, now):
                    return None
                return ev.Reported(now, u.robot, u.x, u.y, u.battery, u.moving)
            case TargetReached():
                return ev.Reached(now, u.robot, u.route_id, u.target)
            case RouteCompleted():
                return ev.RouteDone(now, u.robot, u.route_id)
            case RouteFailed():
                if u.code in self.policy.block_codes and robot is not None:
                    blocked = self._way_blocked(u, now)
                    if blocked is not None:
                        return blocked
                return ev.LegFailed(now, u.robot, u.route_id, u.reason, u.code)
            case LinkChanged(state=LinkState.LOST):
                if robot is None or robot.link is Link.LOST:
                    return None
                return ev.RobotLost(now, u.robot, u.reason or "the adapter reported link loss")
        return None

    def _home_moved(self, name: str) -> ev.HomeKnown | None:
        """The robot's home as its adapter gives it, when the mission does not know it yet or
        knew it elsewhere (a PX4 home is set again as the vehicle arms)."""
        robot = self.state.robots.get(name)
        home = self.fleet.adapter(name).home
        if robot is None or home is None:
            return None
        if robot.home is not None and math.dist(robot.home, home) <= _HOME_MOVED_M:
            return None
        return ev.HomeKnown(self.now(), name, *home)

    def _way_blocked(self, u: RouteFailed, now: float) -> ev.WayBlocked | None:
        """The way ahead of a robot whose own planner found no path, as an area to block for
        robots of its kind; None when the failure is not on its current route, or on the way
        home the daemon gave it (not where the area would cover its home)."""
        robot = self.state.robots[u.robot]
        route = robot.route
        r, safety = self.policy.block_radius_m, self.spec.safety_distance
        home_way = robot.home_bound and u.route_id == home_route_id(u.robot)
        if home_way and len(robot.home_path) >= 2:
            path = robot.home_path
        elif route is not None and route.route_id == u.route_id and not route.survey:
            path = route.path
        else:
            return None
        if robot.position is None:
            return None
        # Centred far enough ahead that the robot itself stays outside the area and its margin.
        centre = way_ahead(path, robot.position, r + safety + 0.2)
        if home_way and math.dist(centre, path[-1]) < r + safety:
            return None  # (home itself is not blocked: the robot is told it stopped)
        area = BlockedArea(centre=centre, radius=r, platform=self._specs[u.robot].platform)
        held = self._heading_into_area(area, but=u.robot)
        until = now + self.policy.block_ttl_s
        return ev.WayBlocked(now, u.robot, u.route_id, u.reason, u.code, self._next_area(), area, until, held)

    def _next_area(self) -> int:
        return self.state.last_area_id + 1  # never reused, so `unblock N` means one area

    def _flush_reports(self) -> None:
        """Journal each robot's latest telemetry that is not journaled yet: a plan starts from it."""
        for name, t in list(self._latest.items()):
            robot = self.state.robots.get(name)
            if robot is None or robot.link is Link.LOST:
                continue
            if robot.position != (t.x, t.y) or robot.battery != t.battery or not robot.fresh:
                heard = self._heard.get(name, self.now())  # when it said so, not now
                self.step(ev.Reported(heard, name, t.x, t.y, t.battery, t.moving))

    # -- commands to robots ----------------------------------------------------------------

    def _queue(self, command: Command) -> asyncio.Future[ev.Fact | None]:
        future: asyncio.Future[ev.Fact | None] = asyncio.get_running_loop().create_future()
        queue = self._queues.get(command.robot)
        if queue is None:
            queue = self._queues[command.robot] = asyncio.Queue()
            self.spawn(self._carry_out(command.robot, queue), f"commands:{command.robot}")
        queue.put_nowait((command, future))
        return future

    async def _carry_out(
        self, name: str, queue: asyncio.Queue[tuple[Command, asyncio.Future[ev.Fact | None]]]
    ) -> None:
        adapter = self.fleet.adapter(name)
        while True:
            command, future = await queue.get()
            route_id = command.route.id if isinstance(command, Follow) else None
            robot = self.state.robots.get(name)
            if route_id is not None and (
                robot is None
                or robot.route is None
                or robot.route.route_id != route_id
                or robot.route.stopping
                or bool(robot.route.held)  # the robot is to stand until the next plan
            ):
                future.set_result(None)  # replaced or withdrawn before it could be sent
                continue
            fact: ev.Fact
            path: tuple[tuple[float, float], ...] = ()
            try:
                async with asyncio.timeout(COMMAND_TIMEOUT_S):
                    match command:
                        case Follow(route=route):
                            await adapter.follow(self._from_here(name, route))
                        case Hold():
                            await adapter.cancel()
                        case Pause():
                            await adapter.pause()
                        case Resume():
                            await adapter.resume()
                        case ReturnHome():
                            path = await self._send_home(name)
                fact = ev.Acked(self.now(), name, command.name, route_id, path)
            except TimeoutError:
                fact = ev.Refused(
                    self.now(), name, command.name, f"no answer in {COMMAND_TIMEOUT_S:g} s", route_id
                )
            except (AdapterError, _NoWayHome) as e:
                fact = ev.Refused(self.now(), name, command.name, str(e), route_id)
            except Exception as e:  # an adapter bug must not stop the mission
                log.exception("command_failed", robot=name, command=command.name)
                fact = ev.Refused(self.now(), name, command.name, f"adapter error: {e!r}", route_id)
            if isinstance(fact, ev.Refused):
                log.warning("command_refused", robot=name, command=command.name, error=fact.error)
            self.step(fact)
            future.set_result(fact)

    def _from_here(self, name: str, route: Any) -> Any:
        if self.world is None:
            return route
        latest = self._latest.get(name)
        here = None if latest is None else (latest.x, latest.y)
        return route_from_here(route, here, self._grid_for(name), self.spec.safety_distance)

    async def _send_home(self, name: str) -> tuple[tuple[float, float], ...]:
        """Send ``name`` home by the way around the areas blocked for its kind (its own way
        home where none are); with no such way, it holds where it is, and the command fails.
        Returns the way it goes, from where it is to home (empty where it takes its own)."""
        adapter = self.fleet.adapter(name)
        here, home = self._position(name), adapter.home
        try:
            search = self._way_home(name, here, home)
            way = () if search is None else await asyncio.to_thread(search)
        except PlanningError as e:
            try:
                await adapter.cancel()
            except AdapterError as held:
                raise _NoWayHome(f"{name}: {NO_WAY_HOME}: {e}; nor did it hold: {held}") from None
            raise _NoWayHome(f"{name}: {NO_WAY_HOME}: {e}; it holds where it is") from None
        await adapter.return_home(tuple(Waypoint(x, y) for x, y in way))
        straight = self._specs[name].platform is Platform.AERIAL  # (PX4's return: the straight line)
        if here is None or home is None or not (way or straight):
            return ()
        return (here, *way, home)

    def _position(self, name: str) -> tuple[float, float] | None:
        """Where ``name`` is: its latest telemetry, else the journal's last report."""
        latest = self._latest.get(name)
        return (latest.x, latest.y) if latest is not None else self.state.robots[name].position

    def _way_home(
        self, name: str, here: tuple[float, float] | None, home: tuple[float, float] | None
    ) -> Callable[[], tuple[tuple[float, float], ...]] | None:
        """The search for the way by which ``name`` keeps out of the areas blocked for its kind
        from ``here`` to ``home`` (pure: for a worker thread); None where no area applies (or
        no home is known)."""
        platform = self._specs[name].platform
        areas = self._areas_for(platform)
        if not areas or home is None:
            return None
        if here is None:
            raise PlanningError("its position is not known yet")
        safety = self.spec.safety_distance
        if platform is Platform.AERIAL:  # (during the survey too: no map needed)
            return functools.partial(air_way, here, home, [a for _, a in areas], safety)
        if self.world is None:
            raise PlanningError("the map is not made yet")
        return functools.partial(ground_way, self.world.grid, self._grid_for(name), here, home, safety)

    def _going_home_into(self, name: str, here: tuple[float, float], comes_into: Near) -> bool:
        """Whether ``name``, sent home and not there yet, may come where ``comes_into`` says on
        the way it was last given (any way, where the robot takes its own)."""
        home = self.fleet.adapter(name).home
        if home is not None and math.dist(here, home) <= AT_HOME_M:
            return False
        path = self.state.robots[name].home_path
        return not path or entry_ahead(path, here, math.inf, comes_into) is not None

    def _grid_for(self, name: str) -> SemanticGrid:
        """The mission's map with the areas blocked for ``name``'s kind of robot."""
        assert self.world is not None
        areas = self._areas_for(self._specs[name].platform)
        if not areas:
            return self.world.grid
        cached = self._blocked_grids.get(areas)
        if cached is None:
            cached = block_grid(self.world.grid, [a for _, a in areas])
            self._blocked_grids = {areas: cached}  # the blocks in force only
        return cached

    def _areas_for(self, platform: Platform) -> tuple[tuple[int, BlockedArea], ...]:
        """The blocked areas in force that apply to robots of ``platform``, with their ids, in
        id order."""
        return tuple((i, b.area) for i, b in sorted(self.state.blocks.items()) if b.area.applies_to(platform))

    # -- the mission's course --------------------------------------------------------------

    async def _main(self) -> None:
        try:
            if self.resumed and self.ended():  # over before the restart: nothing to do
                self.finished.set()
                return
            if self.resumed:
                self.step(ev.Restarted(self.now()))
            else:
                self.step(ev.Started(self.now(), tuple(self._specs)))
                for i, area in enumerate(self.spec.blocked, start=1):
                    self.step(ev.AreaBlocked(self.now(), i, area, "the mission file blocks it"))
            for name, why in list(self.fleet.unreachable.items()):  # known before the mission was
                if name in self._specs:
                    self.step(ev.RobotLost(self.now(), name, why))
            if self.ended():
                return
            self.spawn(self._watch(), "watch")
            self.spawn(self._plan_loop(), "planner")
            if not self.state.mapped:
                grid = await self._map_grid()
                if grid is None:
                    return
                world = await asyncio.to_thread(world_on, grid, self.spec)
                if self.ended():
                    return
                self.world = world
                self.step(ev.Mapped(self.now(), target_specs(world)))
            else:
                grid = await self._load_grid()
                self.world = world_of(grid, self.state.targets)
            if wants_plan(self.state):
                self._plan_wanted.set()
            await self.finished.wait()
        except asyncio.CancelledError:
            raise
        except Exception as e:
            log.exception("mission_failed", mission=self.spec.name)
            self._fail(str(e) if isinstance(e, SurveyError) else repr(e))

    async def _watch(self) -> None:
        """The monitor, twice a mission second: lost, silent, late, stalled and flat robots."""
        while not self.ended():
            await self.clock.sleep(WATCH_PERIOD_S)
            for fact in watch(self.state, self.now(), self.policy, self._heard):
                if self.ended():
                    return
                self.step(fact)

    async def _plan_loop(self) -> None:
        while not self.ended():
            await self._plan_wanted.wait()
            self._plan_wanted.clear()
            if not wants_plan(self.state) or self.world is None:
                continue
            self._flush_reports()
            if not wants_plan(self.state):
                continue
            now = self.now()
            limit = self.spec.time_limit_s if self.state.plan_seq == 0 else self.policy.replan_time_limit_s
            request = plan_request(
                self.state, self.world, self.spec, self._specs, time_limit_s=limit, now=now
            )
            if request is None:
                self.step(trivial_plan(self.state, now=now))
                continue
            try:
                plan = await self.planner(request)
            except Exception as e:  # a cancellation is no failure: it is a BaseException
                if await self._plan_failed(request, e):
                    continue
                return
            self._plan_failures = 0
            if self.state.epoch != request.epoch or not wants_plan(self.state):
                # Superseded by a newer trigger, or paused or ended meanwhile: ask again.
                self._notice("plan_superseded", triggers=list(request.triggers))
                if wants_plan(self.state):
                    self._plan_wanted.set()
                continue
            seq = self.state.plan_seq + 1
            self.step(plan_fact(plan, request, mission_id=self.mission_id, seq=seq, now=self.now()))

    async def _plan_failed(self, request: PlanRequest, error: Exception) -> bool:
        """A plan could not be made: the robots keep the routes they have, the operator hears
        it (``plan_failed``), and it is asked again :data:`PLAN_RETRY_S` later; False when that
        was the last of :data:`PLAN_ATTEMPTS` in a row (the mission has failed)."""
        self._plan_failures += 1
        n = self._plan_failures
        log.error("plan_error", mission=self.spec.name, exc_info=error)
        last = n >= PLAN_ATTEMPTS
        self._notice(
            "plan_failed",
            triggers=list(request.triggers),
            error=repr(error),
            attempt=n,
            attempts=PLAN_ATTEMPTS,
            retry_s=None if last else PLAN_RETRY_S,
        )
        if last:
            self._fail(f"no plan could be made ({n} attempts in a row); the last error: {error!r}")
            return False
        await self.clock.sleep(PLAN_RETRY_S)
        self._plan_wanted.set()
        return True

    # -- survey and map ------------------------------------------------------------------------

    def _survey_dir(self) -> Path:
        return self.journal.path.parent / "surveys" / f"mission-{self.mission_id}"

    async def _load_grid(self) -> SemanticGrid:
        """The map the mission plans on: its latest update, the mission's own, or the one its
        survey made."""
        if self.state.map_file is not None:
            update = self.journal.path.parent / self.state.map_file
            if not update.exists():
                raise SurveyError(f"the updated map {update} (update {self.state.map_update}) is missing")
            return await asyncio.to_thread(load_map, update)
        saved = self._survey_dir() / "map.yaml"
        if self.spec.survey != "none":
            if not saved.exists():
                raise SurveyError(f"the surveyed map {saved} is missing")
            return await asyncio.to_thread(load_map, saved)
        return await asyncio.to_thread(load_grid, self.spec)

    async def _map_grid(self) -> SemanticGrid | None:
        """The map to plan on, surveying first when the mission asks; None once it has ended."""
        if self.spec.survey == "none":
            return await asyncio.to_thread(load_grid, self.spec)
        if self.state.surveyed:  # surveyed before a restart: the map was kept
            return await self._load_grid()
        return await self._survey()

    async def _survey(self) -> SemanticGrid | None:
        """Fly the first available drone over the coverage pattern at the survey altitude,
        fusing its camera's frames (the simulated camera's, one each frame spacing flown, or a
        real camera's over Zenoh, as they arrive); None when the mission ends meanwhile. A
        camera that stops or never starts ends the survey: journaled, with the mission's choice
        to plan on what was mapped or to fail."""
        truth = await asyncio.to_thread(load_grid, self.spec)
        drones = [n for n, s in self._specs.items() if s.platform is Platform.AERIAL]
        await self.until(
            lambda s: s.phase.terminal or all(s.robots[n].link is not Link.UNKNOWN for n in drones)
        )
        available = [n for n in drones if self.state.robots[n].available]
        if self.ended():
            return None
        if not available:
            raise SurveyError("survey: the mission has no drone to survey with")
        name = available[0]
        home = self.state.robots[name].position
        assert home is not None
        camera = await asyncio.to_thread(survey_camera, truth, self.spec, name)
        # The pattern reaches beyond the map's edges; the drone comes back to where it took
        # off, on the map, for the inspection plan to start from. It keeps out of the areas
        # blocked for it (no-fly zones), as far as any robot keeps from an obstacle.
        keep_out = self._areas_for(self._specs[name].platform)
        try:
            flight = await asyncio.to_thread(
                route_around,
                (home, *camera.plan.waypoints, home),
                [a for _, a in keep_out],
                self.spec.safety_distance,
            )
        except MappingError as e:
            raise SurveyError(f"survey: {e}") from None
        route = flight.waypoints
        await camera.start(route)
        route_id = f"{self.mission_id}.survey.r{self.state.restarts}.{name}"
        altitude = round(camera.plan.altitude, 2)
        spacing = camera.plan.frame_spacing
        progress = RouteProgress.shooting(route, spacing)
        speed = self.spec.survey_speed
        self._flight = _SurveyFlight(name, route_id, route_id, camera, progress, speed, altitude)

        def on_update(u: RobotUpdate) -> None:
            if u.robot == name and isinstance(u, Telemetry):
                camera.on_telemetry(u)
                if self._flight is not None:
                    self._flight.progress.advance(u.x, u.y)

        unsubscribe = self.fleet.subscribe(on_update)
        fusing = self.spawn(camera.run(), "survey-fusion")
        abandon = True
        try:
            self.step(
                ev.SurveyStarted(
                    self.now(),
                    name,
                    route_id,
                    route[1:],
                    speed,
                    round(flight.length, 1),
                    altitude,
                    round(spacing, 2),
                    camera.source,
                    tuple(keep_out[k][0] for k in flight.around),
                    flight.unreached,
                )
            )
            await self._fly_survey(camera, name)
            survey = self.state.survey
            if not self.ended() and survey is not None and survey.status in ("flown", "cut"):
                await camera.drain(flown=survey.status == "flown")
                abandon = False
                why = camera.lost(final=True) if survey.status == "flown" else None
                if why is not None:  # it stopped before the end, unnoticed in flight
                    self.step(ev.CameraLost(self.now(), name, why, self.spec.on_camera_loss == "plan"))
        finally:
            self._flight = None
            unsubscribe()
            await camera.close(abandon=abandon)
        await fusing
        survey = self.state.survey
        if self.ended():
            return None
        if survey is None or survey.status == "failed":
            raise SurveyError(survey.reason if survey is not None else "the survey was interrupted")
        grid, outcome = await asyncio.to_thread(camera.result)
        if outcome.fused == 0:
            why = (
                survey.reason
                or f"the camera's frames could not be used{': ' + outcome.error if outcome.error else ''}"
            )
            raise SurveyError(f"survey: nothing was mapped: {why}")
        await asyncio.to_thread(save_map, grid, self._survey_dir())
        acc = outcome.accuracy
        self.step(
            ev.Surveyed(
                self.now(),
                name,
                outcome.fused,
                outcome.rays,
                outcome.voxel_blocks,
                {} if acc is None else {k: round(v, 4) for k, v in acc.iou.items()},
                0 if acc is None else acc.true_targets,
                0 if acc is None else acc.surveyed_targets,
                0 if acc is None else acc.recovered,
                0 if acc is None else acc.spurious,
                source=outcome.source,
                frames_received=outcome.received,
                frames_fused=outcome.fused,
                frames_dropped=outcome.dropped,
                frames_unpaired=outcome.unpaired,
                fused_per_s=round(outcome.fused_per_s, 1),
                reason=survey.reason if survey.status == "cut" else "",
            )
        )
        return grid

    async def _fly_survey(self, camera: SurveyCamera, name: str) -> None:
        """Wait for the survey flight to end, watching the camera: a lost camera is journaled
        (the shell decides, by ``on_camera_loss``, whether the mission plans or fails)."""
        while True:
            s = self.state
            if s.phase.terminal or s.survey is None or s.survey.status != "flying":
                return
            why = camera.lost()
            if why is not None:
                plan = self.spec.on_camera_loss == "plan"
                # The surveyor is told to hold: the survey ends once it has answered.
                holds = self.step(ev.CameraLost(self.now(), name, why, plan))
                if holds:
                    await asyncio.wait(holds, timeout=COMMAND_TIMEOUT_S)
                continue
            changed = self._changed
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(CAMERA_WATCH_S):
                    await changed.wait()

    # -- operator commands (checked first; a refused command changes nothing) -----------------

    async def operate(
        self, fact: ev.Fact, *, then: Callable[[], None] | None = None, answered: bool = True
    ) -> Outcome:
        """Take an operator's request: refused with :class:`CommandError` when it does not fit
        the mission now; otherwise journaled, folded (and ``then`` run, before any other task:
        what the runner keeps beside the state, such as the map a plan is made on), and
        answered once every robot it commands has answered (unless not ``answered``: then at
        once, a robot's refusal told by the events alone)."""
        why = refusal(self.state, fact)
        if why is not None:
            raise CommandError(why)
        futures = self.step(fact)
        if then is not None:
            then()
        if not answered:
            return Outcome(self.state.phase, {})
        answers = await asyncio.gather(*futures)
        refused = {a.robot: a.error for a in answers if isinstance(a, ev.Refused)}
        return Outcome(self.state.phase, refused)

    async def pause(self) -> Outcome:
        return await self.operate(ev.PauseRequested(self.now()))

    async def resume_mission(self) -> Outcome:
        return await self.operate(ev.ResumeRequested(self.now()))

    async def abort(self) -> Outcome:
        return await self.operate(ev.AbortRequested(self.now()))

    async def replan(self) -> Outcome:
        return await self.operate(ev.ReplanRequested(self.now()))

    async def add_target(self, x: float, y: float) -> int:
        tid = max(self.state.targets, default=-1) + 1
        probe = ev.TargetAdded(self.now(), tid, (x, y), (x, y))
        why = refusal(self.state, probe)
        if why is not None or self.world is None:
            raise CommandError(
                why or f"add-target: the map is not made yet (phase {self.phase}); retry after MAP"
            )
        grid = self.world.grid
        if not (math.isfinite(x) and math.isfinite(y)) or not bool(grid.cells_of((x, y))[2]):
            raise CommandError(f"add-target: ({x}, {y}) is outside the map")
        target = new_target(grid, self.spec, tid, (x, y))
        if target.inspect_xy is None:
            safety = self.spec.safety_distance
            raise CommandError(f"add-target: no point near ({x}, {y}) keeps the safety distance {safety} m")

        def adopt() -> None:  # before the replan is asked for: it is made with the target
            self.world = world_of(grid, self.state.targets)

        await self.operate(ev.TargetAdded(self.now(), tid, (x, y), target.inspect_xy), then=adopt)
        return tid

    async def block(
        self, area: BlockedArea, *, for_s: float | None = None
    ) -> tuple[int, tuple[str, ...], tuple[str, ...]]:
        """Keep robots out of ``area`` (for ``for_s`` mission seconds, or until unblocked); the
        robots whose way ahead comes into it hold until the replan gives them a way around
        (without waiting for their answers: one that does not confirm is told by a ``note``
        event), and a surveyor flying its pattern goes on around it. Returns the area's id, the
        robots held and the surveyor rerouted (if any)."""
        if self.world is not None and not area.cells_in_box(self.world.grid)[1].any():
            (x0, y0), (w, h) = self.world.grid.origin, self.world.grid.size_m
            raise CommandError(
                f"block: the area {area.describe()} covers no cell of the map "
                f"(x in {x0:g}..{x0 + w:g}, y in {y0:g}..{y0 + h:g} m)"
            )
        around = await self._survey_around(area)
        area_id = self._next_area()
        until = None if for_s is None else self.now() + for_s
        held = self._heading_into_area(area)
        fact = ev.AreaBlocked(self.now(), area_id, area, "the operator blocked it", until, held)
        await self.operate(fact, answered=False)
        rerouted = () if around is None else self._reroute_survey(area_id, *around)
        return area_id, held, rerouted

    async def _survey_around(self, area: BlockedArea) -> tuple[AroundRoute, tuple[int | None, ...]] | None:
        """The rest of the survey flight around ``area`` and the areas in force (the ids of
        those it goes around; None: ``area``), when its way ahead comes into it; None when no
        survey is flying or its way keeps out. :class:`CommandError` when no way around the
        areas leads the surveyor back home."""
        flight = self._flying()
        if flight is None:
            return None
        platform = self._specs[flight.robot].platform
        if not area.applies_to(platform):
            return None
        margin = self.spec.safety_distance
        ahead = flight.progress.ahead()
        if entry_ahead(ahead, ahead[0], math.inf, lambda points: area.within(points, margin)) is None:
            return None
        areas = self._areas_for(platform)
        ids: list[int | None] = [i for i, _ in areas]
        try:
            route = await asyncio.to_thread(route_around, ahead, [a for _, a in areas] + [area], margin)
        except MappingError as e:
            raise CommandError(f"block: the surveyor {flight.robot} could not keep out of it: {e}") from None
        return route, tuple([*ids, None][k] for k in route.around)

    def _flying(self) -> _SurveyFlight | None:
        """The survey flight, while the surveyor flies the route the runner last gave it."""
        flight = self._flight
        survey = self.state.survey
        if flight is None or survey is None or survey.status != "flying" or survey.route_id != flight.flying:
            return None
        return flight

    def _reroute_survey(
        self, area_id: int, route: AroundRoute, around: tuple[int | None, ...]
    ) -> tuple[str, ...]:
        """Send the surveyor the rest of its flight as ``route``; the surveyor's name, or
        nothing when the survey ended meanwhile."""
        flight = self._flying()
        if flight is None:
            return ()  # (the survey ended, or was cut, while the way around was found)
        flight.reroutes += 1
        route_id = f"{flight.route_id}.{flight.reroutes}"
        ids = tuple(area_id if i is None else i for i in around)
        fact = ev.SurveyRerouted(
            self.now(), flight.robot, route_id, route.waypoints[1:], flight.speed, flight.altitude_m,
            area_id, round(route.length, 1), ids, route.unreached,
        )  # fmt: skip
        self.step(fact)
        flight.flying = route_id
        flight.camera.reroute(route.waypoints)
        flight.progress = RouteProgress.shooting(route.waypoints, flight.camera.plan.frame_spacing)
        return (flight.robot,)

    def _heading_into_area(self, area: BlockedArea, *, but: str = "") -> tuple[str, ...]:
        """The robots (but ``but``) of the platforms ``area`` applies to whose route ahead comes
        within the safety distance of it."""
        margin = self.spec.safety_distance
        return self._heading_into(lambda points: area.within(points, margin), area.applies_to, but=but)

    def _heading_into(
        self,
        comes_into: Near,
        applies_to: Callable[[Platform], bool] = lambda platform: True,
        *,
        but: str = "",
    ) -> tuple[str, ...]:
        """The robots (but ``but``) of the platforms ``applies_to`` whose route ahead comes where
        ``comes_into`` says. They are held however far it is: the replan that gives them a way
        around may be late (a plan in flight to finish first, a new trigger, a failed plan
        tried again), and it replaces their routes anyway. Robots sent home and not there yet
        are named too: they are sent home again, by a way that knows the change."""
        out = []
        for name, r in self.state.robots.items():
            spec = self._specs.get(name)
            if name == but or spec is None or not applies_to(spec.platform):
                continue
            here = self._position(name)
            route = r.route
            if r.home_bound and (route is None or route.stopping):
                if r.link is Link.UP and here is not None and self._going_home_into(name, here, comes_into):
                    out.append(name)
                continue
            if route is None or route.survey or route.stopping or here is None:
                continue
            if entry_ahead(route.path, here, math.inf, comes_into) is not None:
                out.append(name)
        return tuple(out)

    async def update_map(self, grid: SemanticGrid, source: str) -> tuple[int, int, tuple[str, ...]]:
        """Plan from now on the mission's map with the cells ``grid`` covers replaced (a survey
        update of all or part of it, :func:`planners.maps.updated_map`): kept in the state
        directory, journaled, and replanned on; the robots whose way ahead comes near an
        obstacle it adds hold until the replan reaches them, as for :meth:`block`. Returns the
        update's number, how many cells it changed and the robots held."""
        number = self.state.map_update + 1
        why = refusal(self.state, ev.MapUpdated(self.now(), number, "", 0, source))
        if why is not None or self.world is None:
            raise CommandError(why or f"map: the map is not made yet (phase {self.phase}); retry after MAP")
        before = self.world.grid
        try:
            grid, changed = await asyncio.to_thread(updated_map, before, grid, source)
        except MapError as e:
            raise CommandError(f"map: {e}") from None
        saved = await asyncio.to_thread(save_map, grid, self._survey_dir(), name=f"map-update-{number}")
        file = str(saved.relative_to(self.journal.path.parent))
        # The targets the robots can reach at the safety distance before and after, as named
        # in the plans (what the update cut off, what an earlier update cut off is open again).
        targets = self.state.targets.values()
        points = {t.id: t.inspect_xy for t in targets if t.open and t.inspect_xy is not None}
        starts = [(r.x, r.y) for r in self._latest.values()]
        safety = self.spec.safety_distance
        was = await asyncio.to_thread(reached_from, before, points, starts, safety)
        now = await asyncio.to_thread(reached_from, grid, points, starts, safety)
        cut, reopened = tuple(sorted(was - now)), tuple(sorted(set(self.state.cut_off) & now))

        def new_obstacle(points: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
            out: npt.NDArray[np.bool_] = (grid.distance_at(points) < safety) & (
                before.distance_at(points) >= safety
            )
            return out

        held = self._heading_into(new_obstacle)

        def adopt() -> None:  # before the replan is asked for: it is made on this map
            self.world = world_of(grid, self.state.targets)
            self._blocked_grids = {}

        fact = ev.MapUpdated(self.now(), number, file, changed, source, cut, reopened, held)
        await self.operate(fact, then=adopt, answered=False)
        return number, changed, held

    async def unblock(self, area_id: int) -> Outcome:
        return await self.operate(ev.AreaUnblocked(self.now(), area_id, "the operator unblocked it"))

    async def remove_target(self, tid: int) -> Outcome:
        return await self.operate(ev.TargetRemoved(self.now(), tid))

    async def set_robot_enabled(self, name: str, enabled: bool) -> Outcome:
        fact: ev.Fact = ev.RobotEnabled(self.now(), name) if enabled else ev.RobotDisabled(self.now(), name)
        return await self.operate(fact)

    async def return_home(self, name: str) -> Outcome:
        names = tuple(sorted(self.state.robots)) if name == "all" else (name,)
        outcome = await self.operate(ev.SentHome(self.now(), names))
        return Outcome(outcome.phase, outcome.refused, names)

    # -- report ----------------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """The live mission in ``report.json``'s schema (``choral.report/1``)."""
        at_s = self.state.at_s if self.ended() else self.now()
        return mission_report(self.state, self.spec.name, self._specs, self._latest, at_s)


_HOME_MOVED_M = 0.1  # a home the adapter gives this far from the journaled one is journaled again


class _NoWayHome(Exception):
    """A robot sent home could be given no way home that keeps out of the blocked areas."""


#: Facts too frequent to log one line each.
_QUIET = frozenset({"report"})
