"""One mission, from map to done: plan, dispatch, monitor, replan.

The runner lives on the event loop and changes its state only there; planning runs in a
worker thread on an immutable snapshot. A replan request that arrives while a plan is
being computed supersedes it: that plan's result is dropped and a new one starts from the
robots' positions at that time.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from adapters.clock import Clock
from adapters.errors import AdapterError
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
)
from planners.costs import Method
from planners.grid import SemanticGrid
from planners.mapping import SurveyParams, SurveySession
from planners.maps import load_map, save_map
from planners.planning import Plan, RobotPlan, build_cost_model, solve_plan
from planners.scenarios import scenario
from planners.targets import Target, TargetKind, TargetParams, find_targets, inspection_point
from planners.team import Platform, RobotSpec, Team

from ..fleet import Fleet
from ..journal import EventRecord, Journal
from ..service import Service
from .phases import TRANSITIONS, MissionPhase, ReplanTrigger, TriggerKind, check_transition
from .policy import ReplanPolicy
from .spec import MissionSpec

log = structlog.get_logger("choral.mission")
P = MissionPhase


class CommandError(Exception):
    """An operator command that cannot be carried out; nothing was changed."""


class SurveyError(Exception):
    """The survey could not be flown or was cut short; the mission fails with this reason."""


@dataclass(slots=True)
class RobotState:
    """What the mission knows about one robot (mutable, event-loop only)."""

    spec: RobotSpec
    position: tuple[float, float]
    battery: float = 1.0
    last_seen: float = 0.0
    lost: bool = False
    faulted: str | None = None  # why the mission stopped using it
    disabled: bool = False
    route: Route | None = None
    remaining: list[int] = field(default_factory=list)
    expected: dict[int, float] = field(default_factory=dict)  # target -> expected mission time
    dispatched_at: float = 0.0
    distance_m: float = 0.0
    inspected: int = 0
    track: list[tuple[float, float]] = field(default_factory=list)

    @property
    def available(self) -> bool:
        return not (self.lost or self.faulted or self.disabled)

    @property
    def state(self) -> str:
        if self.disabled:
            return "disabled"
        if self.lost:
            return "lost"
        if self.faulted:
            return f"faulted: {self.faulted}"
        return "following route" if self.route is not None else "idle"


@dataclass(frozen=True, slots=True)
class World:
    """The mission's map and targets (ids equal positions in ``targets``)."""

    grid: SemanticGrid
    targets: tuple[Target, ...]


def load_grid(spec: MissionSpec) -> SemanticGrid:
    """The mission's map file or built-in scenario."""
    if spec.scenario is not None:
        return scenario(spec.scenario).grid
    assert spec.map is not None
    return load_map(spec.map, resolution=spec.resolution)


def load_world(spec: MissionSpec) -> World:
    """The mission's map as given, and its targets."""
    return world_on(load_grid(spec), spec)


def world_on(grid: SemanticGrid, spec: MissionSpec) -> World:
    """The targets the mission finds on ``grid``, and the operator's extra ones."""
    params = TargetParams(
        safety_distance=spec.safety_distance,
        eps=spec.eps,
        min_samples=spec.min_samples,
        standoff=spec.standoff,
    )
    targets = list(find_targets(grid, params))
    for x, y in spec.extra_targets:
        targets.append(_new_target(grid, spec, len(targets), (x, y)))
    return World(grid, tuple(targets))


def _new_target(grid: SemanticGrid, spec: MissionSpec, tid: int, xy: tuple[float, float]) -> Target:
    point = inspection_point(
        grid, xy, standoff=spec.standoff, safety_distance=spec.safety_distance, search_radius=2.0
    )
    return Target(id=tid, xy=xy, inspect_xy=point, kind=TargetKind.TASK)


@dataclass(slots=True)
class CameraTrigger:
    """A camera that shoots every ``spacing`` metres flown, the track known from position
    reports: between two reports the shots lie on the straight line joining them."""

    at: tuple[float, float]
    spacing: float
    to_next: float = 0.0  # metres still to fly before the next shot

    def advance(self, x: float, y: float) -> list[tuple[float, float]]:
        """The shots taken flying from the last reported position to ``(x, y)``."""
        x0, y0 = self.at
        step = math.hypot(x - x0, y - y0)
        out: list[tuple[float, float]] = []
        along = self.to_next
        while along <= step:
            f = along / step if step > 0 else 1.0
            out.append((x0 + f * (x - x0), y0 + f * (y - y0)))
            along += self.spacing
        self.at, self.to_next = (x, y), along - step
        return out


@dataclass(frozen=True, slots=True)
class PlanRequest:
    """An immutable snapshot for a planning thread."""

    world: World
    team: Team
    starts: tuple[tuple[float, float], ...]
    visit: tuple[int, ...]
    warm_start: Mapping[str, Sequence[int]] | None
    method: Method
    safety_distance: float
    time_limit_s: float


def compute_plan(req: PlanRequest) -> Plan:
    model = build_cost_model(
        req.world.grid,
        req.team,
        req.world.targets,
        method=req.method,
        safety_distance=req.safety_distance,
        starts=req.starts,
    )
    return solve_plan(model, time_limit_s=req.time_limit_s, visit=req.visit, warm_start=req.warm_start)


class MissionRunner(Service):
    """Runs one mission over the fleet, journaling everything it decides."""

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
        resume: bool = False,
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
        self.resume = resume
        self.phase = P.IDLE
        self.world: World | None = None
        self.robots: dict[str, RobotState] = {}
        self.status: dict[int, str] = {}
        self.plans = 0
        self.finished = asyncio.Event()
        self._offset = time_offset
        self._t0 = 0.0
        self._triggers: list[ReplanTrigger] = []
        self._replan = asyncio.Event()
        self._unsubscribe: Callable[[], None] | None = None
        self._not_paused = asyncio.Event()
        self._not_paused.set()
        self._paused_at = 0.0
        self._planning = False
        self._unplaced: list[str] = []

    # -- time, phases, events --------------------------------------------------------------

    def now(self) -> float:
        return self._offset + self.clock.now() - self._t0

    def _event(self, type_: str, **data: Any) -> EventRecord:
        record = self.journal.add_event(self.mission_id, self.now(), type_, data)
        self.publish(record)
        log.info(type_, mission=self.spec.name, at_s=round(record.at_s, 2), **data)
        return record

    def _enter(self, phase: MissionPhase, **data: Any) -> None:
        if phase is self.phase:
            return
        check_transition(self.phase, phase)
        self.phase = phase
        outcome = {P.DONE: "done", P.ABORTED: "aborted", P.FAILED: "failed"}.get(phase)
        self.journal.set_phase(self.mission_id, phase.value, self.now(), outcome)
        self._event("phase", phase=phase.value, **data)
        if phase.terminal:
            self.finished.set()

    # -- lifecycle -------------------------------------------------------------------------

    async def on_start(self) -> None:
        self._t0 = self.clock.now()
        names = self.spec.robots or tuple(self.fleet.members)
        unknown = [n for n in names if n not in self.fleet.members]
        if unknown:
            raise CommandError(f"mission {self.spec.name!r} names robots the daemon does not have: {unknown}")
        for n in names:
            spec = self.fleet.members[n].spec
            last = self.fleet.last.get(n)
            start = (last.x, last.y) if last is not None else spec.start
            if start is None:
                self._unplaced.append(n)
            self.robots[n] = RobotState(spec=spec, position=start or (0.0, 0.0), last_seen=self.now())
        self._unsubscribe = self.fleet.subscribe(self._on_update)
        self.spawn(self._main(), "main")

    async def on_stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()

    async def _main(self) -> None:
        try:
            if self.resume:
                self.phase = P(self.journal.mission(self.mission_id).phase)
                if self.phase is P.PAUSED:
                    self._not_paused.clear()
            surveying = self.phase in (P.IDLE, P.SURVEY, P.MAP)
            if self.phase is P.IDLE:
                self._enter(P.SURVEY)
            world = await self._map_world(surveying)
            if world is None:  # aborted while surveying
                return
            self.world = world
            if surveying:
                self._enter(P.MAP, targets=sum(t.kind is TargetKind.TASK for t in self.world.targets))
            self._restore_targets()
            for name in self._unplaced:  # no telemetry and no configured start: the depot
                self.robots[name].position = self.world.grid.depot or (0.0, 0.0)
            self.spawn(self._watch(), "watch")
            if self.phase is P.MAP:
                self._enter(P.PLAN)
                self._request(ReplanTrigger(TriggerKind.OPERATOR, self.now(), detail="initial plan"))
            else:
                self._request(ReplanTrigger(TriggerKind.RESUMED, self.now(), detail="daemon restarted"))
            await self._planner()
        except asyncio.CancelledError:
            raise
        except Exception as e:
            log.exception("mission_failed", mission=self.spec.name)
            if not self.phase.terminal:
                self._enter(P.FAILED, reason=repr(e))

    # -- survey ----------------------------------------------------------------------------

    def _survey_dir(self) -> Path:
        return self.journal.path.parent / "surveys" / f"mission-{self.mission_id}"

    async def _map_world(self, surveying: bool) -> World | None:
        """The world to plan on: the mission's map, or the map a survey made of it.

        A surveyed map is kept beside the journal, so a restarted daemon plans on the same
        map; a survey cut short by a restart is flown again.
        """
        if self.spec.survey == "none":
            return await asyncio.to_thread(load_world, self.spec)
        saved = self._survey_dir() / "map.yaml"
        if not surveying and saved.exists():
            grid = await asyncio.to_thread(load_map, saved)
        else:
            surveyed = await self._survey()
            if surveyed is None:
                return None
            grid = surveyed
            await asyncio.to_thread(save_map, grid, saved.parent)
        return await asyncio.to_thread(world_on, grid, self.spec)

    async def _survey(self) -> SemanticGrid | None:
        """Fly the first available drone over the coverage pattern, fusing a simulated frame
        each time it has moved a frame spacing; None when the mission ends meanwhile."""
        truth = await asyncio.to_thread(load_grid, self.spec)
        drones = [r for r in self.robots.values() if r.spec.platform is Platform.AERIAL and r.available]
        if not drones:
            raise SurveyError("survey: the mission has no drone to survey with")
        surveyor = drones[0]
        name = surveyor.spec.name
        params = SurveyParams(noise=self.spec.survey_noise)
        if self.spec.survey_altitude_m is not None:
            fx = params.camera().intrinsics.fx
            params = replace(params, gsd=self.spec.survey_altitude_m / (truth.resolution * fx))
        rng = np.random.default_rng(self.spec.survey_seed)
        session = await asyncio.to_thread(SurveySession.over, truth, params, rng)
        # The pattern reaches beyond the map's edges; the drone comes back to where it took
        # off, on the map, for the inspection plan to start from.
        home = Waypoint(*surveyor.position)
        waypoints = (*(Waypoint(x, y) for x, y in session.plan.waypoints), home)
        route = Route(f"{self.mission_id}.survey.{name}", waypoints, speed=self.spec.survey_speed)
        spacing = session.plan.frame_spacing
        shots: asyncio.Queue[tuple[float, float] | None] = asyncio.Queue()
        ended = asyncio.Event()
        failure: list[str] = []
        trigger = CameraTrigger(surveyor.position, spacing)

        def on_update(u: RobotUpdate) -> None:
            if u.robot != name:
                return
            if isinstance(u, Telemetry):
                for xy in trigger.advance(u.x, u.y):
                    shots.put_nowait(xy)
            elif isinstance(u, RouteCompleted | RouteFailed) and u.route_id == route.id:
                if isinstance(u, RouteFailed):
                    failure.append(f"the survey flight failed: {u.reason} ({u.code})")
                ended.set()
            elif isinstance(u, LinkChanged) and u.state is LinkState.LOST:
                failure.append("the surveyor's link was lost")
                ended.set()

        async def fuse() -> None:
            while (xy := await shots.get()) is not None:
                await asyncio.to_thread(session.observe, *xy)

        unsubscribe = self.fleet.subscribe(on_update)
        fusing = self.spawn(fuse(), "survey-fusion")
        try:
            self._event(
                "survey_started",
                robot=name,
                waypoints=len(waypoints),
                length_m=round(session.plan.length, 1),
                altitude_m=round(session.altitude, 2),
                frame_spacing_m=round(spacing, 2),
            )
            surveyor.route = route  # an abort cancels it
            await self.fleet.adapter(name).follow(route)
            while not (ended.is_set() or self.phase.terminal):
                await self.clock.sleep(0.5)
                if self.now() - surveyor.last_seen > self.policy.lost_after_s:
                    failure.append(f"no telemetry from the surveyor for {self.policy.lost_after_s:.0f} s")
                    break
                if surveyor.disabled:
                    failure.append(f"the surveyor {name} was taken out of the mission")
                    break
        except AdapterError as e:
            failure.append(f"the surveyor refused the survey flight: {e}")
        finally:
            unsubscribe()
            surveyor.route = None
            shots.put_nowait(None)
        await fusing
        if self.phase.terminal:
            return None
        if failure:
            raise SurveyError(failure[0])
        grid, stats = await asyncio.to_thread(session.result)
        acc = stats.accuracy
        self._event(
            "survey",
            robot=name,
            frames=stats.frames,
            rays=stats.rays,
            voxel_blocks=stats.voxel_blocks,
            iou={k: round(v, 4) for k, v in acc.iou.items()},
            true_targets=acc.true_targets,
            surveyed_targets=acc.surveyed_targets,
            recovered=acc.recovered,
            spurious=acc.spurious,
        )
        return grid

    def _restore_targets(self) -> None:
        assert self.world is not None
        tasks = [t for t in self.world.targets if t.kind is TargetKind.TASK]
        self.journal.put_targets(self.mission_id, [(t.id, t.xy[0], t.xy[1]) for t in tasks])
        known = {t.id for t in self.world.targets}
        targets = list(self.world.targets)
        for rec in self.journal.targets(self.mission_id):
            if rec.target not in known:  # added by an operator before a restart
                while len(targets) < rec.target:
                    targets.append(Target(len(targets), (rec.x, rec.y), None))
                targets.append(_new_target(self.world.grid, self.spec, rec.target, (rec.x, rec.y)))
            self.status[rec.target] = rec.status
            if rec.status == "inspected" and rec.robot in self.robots:
                self.robots[rec.robot].inspected += 1
        self.world = World(self.world.grid, tuple(targets))

    # -- planning and dispatch -------------------------------------------------------------

    def _request(self, trigger: ReplanTrigger) -> None:
        if self.phase.terminal:
            return
        if not any(t.kind is trigger.kind and t.robot == trigger.robot for t in self._triggers):
            self._triggers.append(trigger)
        self._replan.set()

    def _open_targets(self) -> list[int]:
        return sorted(t for t, s in self.status.items() if s in ("pending", "unserved"))

    async def _planner(self) -> None:
        while True:
            await self._replan.wait()
            await self._not_paused.wait()
            if self.phase.terminal:
                return
            self._replan.clear()
            triggers, self._triggers = self._triggers, []
            if self.phase is not P.PLAN:
                self._enter(P.REPLAN, triggers=[t.kind.value for t in triggers])
            request = self._snapshot()
            if request is None:
                self._finish_if_done()
                continue
            self._planning = True
            try:
                plan = await self.planner(request)
                if self._replan.is_set() or self.phase not in (P.PLAN, P.REPLAN):
                    # Superseded by a newer request, or paused or ended meanwhile: keep the
                    # triggers for the next plan and drop this one.
                    for t in triggers:
                        self._request(t)
                    self._event("plan_superseded", triggers=[t.kind.value for t in triggers])
                    continue
                await self._dispatch(plan, triggers, warm=request.warm_start is not None)
            finally:
                self._planning = False
            self._finish_if_done()

    def _snapshot(self) -> PlanRequest | None:
        assert self.world is not None
        team_robots = [r for r in self.robots.values() if r.available]
        visit = self._open_targets()
        if not visit:
            return None
        if not team_robots:
            for t in visit:
                self._set_status(t, "unserved", "no robot is available")
            return None
        warm = {r.spec.name: [t for t in r.remaining if t in visit] for r in team_robots}
        has_warm = any(warm.values())
        team = Team(
            robots=tuple(replace(r.spec, start=r.position) for r in team_robots),
            safety_weight=self.spec.safety_weight,
            safety_scale=self.spec.safety_scale,
        )
        return PlanRequest(
            world=self.world,
            team=team,
            starts=tuple(r.position for r in team_robots),
            visit=tuple(visit),
            warm_start=warm if has_warm else None,
            method=Method(self.spec.method),
            safety_distance=self.spec.safety_distance,
            time_limit_s=self.spec.time_limit_s if self.plans == 0 else self.policy.replan_time_limit_s,
        )

    def _route_for(self, plan_robot: RobotPlan, seq: int) -> Route:
        """The plan's path from its second vertex, each open target marked where it is reached."""
        marks = {
            vertex: t
            for vertex, t in zip(plan_robot.reached_at, plan_robot.targets, strict=True)
            if self.status.get(t) in ("pending", "unserved")
        }
        waypoints = tuple(Waypoint(x, y, marks.get(i)) for i, (x, y) in enumerate(plan_robot.path) if i > 0)
        return Route(f"{self.mission_id}.{seq}.{plan_robot.robot.name}", waypoints)

    async def _dispatch(self, plan: Plan, triggers: list[ReplanTrigger], *, warm: bool) -> None:
        self.plans += 1
        seq = self.plans
        self._enter(P.DISPATCH)
        from ..plan_report import plan_document

        assert self.world is not None
        self.journal.add_plan(
            self.mission_id,
            self.now(),
            ",".join(t.kind.value for t in triggers),
            plan_document(plan, self.world.grid),
        )
        self._event(
            "plan",
            seq=seq,
            triggers=[t.kind.value for t in triggers],
            solve_ms=round(plan.timings_ms.get("solve", 0.0), 1),
            plan_ms=round(sum(plan.timings_ms.values()), 1),
            warm_start=warm,
            assignments={r.robot.name: list(r.targets) for r in plan.robots},
            unserved=[u.id for u in plan.unserved],
        )
        for u in plan.unserved:
            self._set_status(u.id, "unserved", u.reason)
        now = self.now()
        for pr in plan.robots:
            state = self.robots[pr.robot.name]
            if not state.available:
                continue
            adapter = self.fleet.adapter(pr.robot.name)
            todo = [t for t in pr.targets if self.status.get(t) in ("pending", "unserved")]
            try:
                if not todo:
                    if state.route is not None:
                        await adapter.cancel()
                    state.route, state.remaining, state.expected = None, [], {}
                    continue
                route = self._route_for(pr, seq)
                await adapter.follow(route)
            except AdapterError as e:
                self._robot_fault(state, f"refused its route: {e}", TriggerKind.LEG_FAILED)
                continue
            state.route, state.remaining, state.dispatched_at = route, todo, now
            due = self._schedule(pr, now, state.position)
            state.expected = {t: due[t] for t in todo}
            for t in todo:
                self._set_status(t, "pending", None)
        if self.phase is P.DISPATCH:
            self._enter(P.MONITOR)

    def _schedule(self, pr: RobotPlan, now: float, position: tuple[float, float]) -> dict[int, float]:
        """When each target should be reached, driving the route from where the robot is now."""
        path = np.asarray(pr.path, dtype=float).reshape(-1, 2)
        path[0] = position  # the plan started from an earlier snapshot of the position
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        return {
            t: now + float(along[v]) / pr.robot.speed for v, t in zip(pr.reached_at, pr.targets, strict=True)
        }

    # -- robot updates ---------------------------------------------------------------------

    def _on_update(self, update: RobotUpdate) -> None:
        state = self.robots.get(update.robot)
        if state is None or self.phase.terminal:
            return
        if self.world is None:  # surveying: keep track of where the robots are
            if isinstance(update, Telemetry):
                self._track(state, update)
            return
        if isinstance(update, Telemetry):
            self._on_telemetry(state, update)
        elif isinstance(update, TargetReached):
            self._on_reached(state, update)
        elif isinstance(update, RouteCompleted):
            if state.route is not None and update.route_id == state.route.id:
                state.route, state.remaining = None, []
                self._finish_if_done()
        elif isinstance(update, RouteFailed):
            if state.route is not None and update.route_id == state.route.id:
                state.route = None
                self._robot_fault(state, f"{update.reason} ({update.code})", TriggerKind.LEG_FAILED)
        elif isinstance(update, LinkChanged) and update.state is LinkState.LOST:
            self._robot_lost(state, "the adapter reported link loss")

    def _track(self, state: RobotState, t: Telemetry) -> None:
        step = math.hypot(t.x - state.position[0], t.y - state.position[1])
        state.distance_m += step
        state.position = (t.x, t.y)
        state.battery = t.battery
        state.last_seen = self.now()
        if not state.track or step > 0.05:
            state.track.append((t.x, t.y))

    def _on_telemetry(self, state: RobotState, t: Telemetry) -> None:
        self._track(state, t)
        if state.lost:
            state.lost = False
            state.route, state.remaining = None, []
            self._event("robot_found", robot=state.spec.name)
            self._request(ReplanTrigger(TriggerKind.ROBOT_FOUND, self.now(), state.spec.name))
        if state.available and t.battery < self.policy.battery_threshold:
            self._robot_fault(
                state,
                f"battery {t.battery:.0%} under {self.policy.battery_threshold:.0%}",
                TriggerKind.BATTERY_LOW,
            )
            self.spawn(self._send_home(state.spec.name), f"home:{state.spec.name}")

    def _on_reached(self, state: RobotState, u: TargetReached) -> None:
        if not self.journal.mark_inspected(self.mission_id, u.target, state.spec.name, self.now()):
            return
        self.status[u.target] = "inspected"
        state.inspected += 1
        for r in self.robots.values():  # another robot may still have it on its route
            if u.target in r.remaining:
                r.remaining.remove(u.target)
            r.expected.pop(u.target, None)
        self._event("target_inspected", target=u.target, robot=state.spec.name)
        self._finish_if_done()

    def _robot_lost(self, state: RobotState, why: str) -> None:
        if state.lost:
            return
        state.lost = True
        state.route, state.remaining, state.expected = None, [], {}
        self._event("robot_lost", robot=state.spec.name, reason=why)
        self._request(ReplanTrigger(TriggerKind.ROBOT_LOST, self.now(), state.spec.name, why))

    def _robot_fault(self, state: RobotState, why: str, kind: TriggerKind) -> None:
        state.faulted = why
        state.route, state.remaining, state.expected = None, [], {}
        self._event(kind.value, robot=state.spec.name, reason=why)
        self._request(ReplanTrigger(kind, self.now(), state.spec.name, why))

    async def _send_home(self, name: str) -> None:
        try:
            await self.fleet.adapter(name).return_home()
        except AdapterError as e:
            log.warning("return_home_failed", robot=name, error=str(e))

    async def _watch(self) -> None:
        """Lost robots and robots behind schedule, checked twice a mission second."""
        while not self.phase.terminal:
            await self.clock.sleep(0.5)
            now = self.now()
            if self.phase is P.PAUSED:
                continue
            for state in self.robots.values():
                if not state.lost and now - state.last_seen > self.policy.lost_after_s:
                    self._robot_lost(state, f"no telemetry for {self.policy.lost_after_s:.0f} s")
                if state.available and state.expected:
                    target, due = min(state.expected.items(), key=lambda kv: kv[1])
                    margin = max(
                        self.policy.behind_schedule_s,
                        self.policy.behind_schedule_ratio * (due - state.dispatched_at),
                    )
                    if now > due + margin:
                        why = f"{now - due:.0f} s late for target {target}"
                        self._robot_fault(state, why, TriggerKind.BEHIND_SCHEDULE)
                        self.spawn(self._cancel(state.spec.name), f"cancel:{state.spec.name}")

    async def _cancel(self, name: str) -> None:
        try:
            await self.fleet.adapter(name).cancel()
        except AdapterError as e:
            log.warning("cancel_failed", robot=name, error=str(e))

    # -- status and completion -------------------------------------------------------------

    def _set_status(self, target: int, status: str, reason: str | None) -> None:
        if self.status.get(target) in ("inspected", "removed") or self.status.get(target) == status:
            return
        self.status[target] = status
        self.journal.set_status(self.mission_id, target, status, reason)
        if status == "unserved":
            self._event("target_unserved", target=target, reason=reason or "")

    def _finish_if_done(self) -> None:
        """DONE once no target waits for a robot: every one inspected, removed or unserved."""
        if self.phase not in (P.MONITOR, P.PLAN, P.REPLAN) or self._planning or self._replan.is_set():
            return
        if any(s == "pending" for s in self.status.values()):
            return
        if any(r.route is not None and r.remaining for r in self.robots.values()):
            return
        for r in self.robots.values():
            r.route = None  # what is left of a route only leads to its last target
        self._enter(P.DONE, unserved=[t for t, s in sorted(self.status.items()) if s == "unserved"])

    # -- operator commands (validated first; a refused command changes nothing) -----------

    def _need_active(self, command: str) -> None:
        if self.phase.terminal or self.phase is P.IDLE:
            raise CommandError(f"{command}: no mission is running (phase {self.phase})")

    def _robot(self, name: str, command: str) -> RobotState:
        if name not in self.robots:
            raise CommandError(f"{command}: unknown robot {name!r}; robots: {sorted(self.robots)}")
        return self.robots[name]

    async def pause(self) -> None:
        self._need_active("pause")
        if self.phase is P.PAUSED:
            raise CommandError("pause: the mission is already paused")
        if P.PAUSED not in TRANSITIONS[self.phase]:
            raise CommandError(f"pause: nothing to pause yet (phase {self.phase}); routes are not dispatched")
        self._enter(P.PAUSED)
        self._not_paused.clear()
        self._paused_at = self.now()
        for name, r in self.robots.items():
            if r.route is not None and r.available:
                try:
                    await self.fleet.adapter(name).pause()
                except AdapterError as e:
                    log.warning("pause_failed", robot=name, error=str(e))

    async def resume_mission(self) -> None:
        if self.phase is not P.PAUSED:
            raise CommandError(f"resume: the mission is not paused (phase {self.phase})")
        for name, r in self.robots.items():
            if r.route is not None and r.available:
                try:
                    await self.fleet.adapter(name).resume()
                except AdapterError as e:
                    log.warning("resume_failed", robot=name, error=str(e))
        paused_for = self.now() - self._paused_at
        for r in self.robots.values():  # the schedule waits for the pause
            r.dispatched_at += paused_for
            r.expected = {t: due + paused_for for t, due in r.expected.items()}
            r.last_seen = max(r.last_seen, self.now())
        self._enter(P.MONITOR)
        self._not_paused.set()
        self._finish_if_done()

    async def abort(self) -> None:
        self._need_active("abort")
        for name, r in self.robots.items():
            if r.route is not None:
                await self._cancel(name)
            r.route, r.remaining, r.expected = None, [], {}
        self._enter(P.ABORTED)
        self._not_paused.set()
        self._replan.set()

    def replan(self) -> None:
        self._need_active("replan")
        self._request(ReplanTrigger(TriggerKind.OPERATOR, self.now(), detail="operator request"))

    def add_target(self, x: float, y: float) -> int:
        self._need_active("add-target")
        if self.world is None:
            raise CommandError(f"add-target: the map is not made yet (phase {self.phase}); retry after MAP")
        grid = self.world.grid
        if not (math.isfinite(x) and math.isfinite(y)) or not bool(grid.cells_of((x, y))[2]):
            raise CommandError(f"add-target: ({x}, {y}) is outside the map")
        tid = len(self.world.targets)
        target = _new_target(grid, self.spec, tid, (x, y))
        if target.inspect_xy is None:
            raise CommandError(
                f"add-target: no point near ({x}, {y}) keeps the safety distance "
                f"{self.spec.safety_distance} m"
            )
        self.world = World(grid, (*self.world.targets, target))
        self.journal.put_targets(self.mission_id, [(tid, x, y)])
        self.status[tid] = "pending"
        self._event("target_added", target=tid, xy=[x, y])
        self._request(ReplanTrigger(TriggerKind.TARGET_ADDED, self.now(), detail=str(tid)))
        return tid

    def remove_target(self, tid: int) -> None:
        self._need_active("remove-target")
        if tid not in self.status:
            raise CommandError(f"remove-target: no target {tid}")
        if self.status[tid] in ("inspected", "removed"):
            raise CommandError(f"remove-target: target {tid} is already {self.status[tid]}")
        self.status[tid] = "removed"
        self.journal.set_status(self.mission_id, tid, "removed", "removed by the operator")
        for r in self.robots.values():
            if tid in r.remaining:
                r.remaining.remove(tid)
            r.expected.pop(tid, None)
        self._event("target_removed", target=tid)
        self._request(ReplanTrigger(TriggerKind.TARGET_REMOVED, self.now(), detail=str(tid)))

    async def set_robot_enabled(self, name: str, enabled: bool) -> None:
        command = "enable-robot" if enabled else "disable-robot"
        self._need_active(command)
        state = self._robot(name, command)
        if enabled:
            if not (state.disabled or state.faulted):
                raise CommandError(f"enable-robot: {name} is already enabled")
            state.disabled, state.faulted = False, None
        else:
            if state.disabled:
                raise CommandError(f"disable-robot: {name} is already disabled")
            state.disabled = True
            if state.route is not None:
                await self._cancel(name)
            state.route, state.remaining, state.expected = None, [], {}
        kind = TriggerKind.ROBOT_ENABLED if enabled else TriggerKind.ROBOT_DISABLED
        self._event(kind.value, robot=name)
        self._request(ReplanTrigger(kind, self.now(), name))

    async def return_home(self, name: str) -> list[str]:
        self._need_active("return-home")
        names = sorted(self.robots) if name == "all" else [self._robot(name, "return-home").spec.name]
        for n in names:
            state = self.robots[n]
            state.disabled = True
            state.route, state.remaining, state.expected = None, [], {}
            await self._send_home(n)
            self._event("robot_returning_home", robot=n)
        self._request(ReplanTrigger(TriggerKind.ROBOT_DISABLED, self.now(), detail="return-home " + name))
        return names

    # -- report ----------------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """The live mission in ``report.json``'s schema (``choral.report/1``)."""
        outcome = {P.DONE: "done", P.ABORTED: "aborted", P.FAILED: "failed"}.get(self.phase, "running")
        records = self.journal.targets(self.mission_id)
        events = self.journal.events(self.mission_id)
        at_s = events[-1].at_s if self.phase.terminal and events else self.now()
        return {
            "schema": "choral.report/1",
            "mission": self.spec.name,
            "phase": self.phase.value,
            "outcome": outcome,
            "at_s": round(at_s, 3),
            "targets": [
                {
                    "id": rec.target,
                    "xy": [round(rec.x, 4), round(rec.y, 4)],
                    "status": rec.status,
                    "by": rec.robot,
                    "at_s": None if rec.at_s is None else round(rec.at_s, 3),
                    **({"reason": rec.reason} if rec.reason else {}),
                }
                for rec in records
            ],
            "robots": [
                {
                    "name": n,
                    "platform": r.spec.platform.value,
                    "position": [round(r.position[0], 3), round(r.position[1], 3)],
                    "battery": round(r.battery, 4),
                    "distance_m": round(r.distance_m, 3),
                    "targets_inspected": r.inspected,
                    "remaining": list(r.remaining),
                    "final_state": r.state,
                }
                for n, r in self.robots.items()
            ],
            "replans": [
                {
                    "at_s": round(e.at_s, 3),
                    "trigger": ",".join(e.data.get("triggers", [])),
                    "solve_ms": e.data.get("solve_ms"),
                    "warm_start": e.data.get("warm_start"),
                }
                for e in events
                if e.type == "plan"
            ],
            "phases": [
                {"phase": e.data["phase"], "at_s": round(e.at_s, 3)} for e in events if e.type == "phase"
            ],
            "survey": next(
                ({"at_s": round(e.at_s, 3), **e.data} for e in events if e.type == "survey"),
                None,
            ),
        }
