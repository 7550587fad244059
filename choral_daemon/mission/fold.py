"""The mission as a fold: ``apply(state, fact)`` gives the next state, the commands it implies
and the notices it concludes. Pure and total: no I/O, no clock, no asyncio; a fact that
does not fit the state (a late report for a replaced route, a plan made for a state that
has moved on) changes nothing. A restart replays the journal through the same function.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

from adapters.types import Route, Waypoint, home_route_id

from . import events as ev
from .commands import NO_WAY_HOME, Command, Follow, Hold, Pause, Resume, ReturnHome
from .events import Fact, Notice, Point
from .phases import MissionPhase, check_transition
from .state import (
    BlockState,
    Link,
    MissionState,
    PlanSummary,
    RobotState,
    RouteState,
    SurveyState,
    TargetState,
    TargetStatus,
    Trigger,
)

P = MissionPhase
T = TargetStatus

#: A robot that stays within this many metres of where it was is standing still.
STILL_RADIUS_M = 0.25

_PLANNING = (P.PLAN, P.DISPATCH, P.MONITOR, P.REPLAN)


@dataclass(frozen=True, slots=True)
class Step:
    state: MissionState
    commands: tuple[Command, ...] = ()
    notices: tuple[Notice, ...] = ()


def replay(facts: Iterable[Fact], state: MissionState | None = None) -> MissionState:
    """The state after ``facts``; the commands they implied were carried out when they happened."""
    state = state or MissionState()
    for fact in facts:
        state = apply(state, fact).state
    return state


def apply(state: MissionState, fact: Fact) -> Step:
    change = _Change(replace(state, at_s=max(state.at_s, fact.at_s)))
    if state.phase.terminal:
        if isinstance(fact, ev.Reported):  # keep where the robots are for the report
            _reported(change, fact, quiet=True)
        return change.step()
    _HANDLERS[type(fact)](change, fact)
    _settle(change)
    waiting = change.s.waiting_for()
    if waiting and waiting != state.waiting_for():
        change.notice("waiting", waiting_for=list(waiting))
    return change.step()


# -- queries the runner asks -----------------------------------------------------------------


def wants_plan(state: MissionState) -> bool:
    """A plan should be made now: something asked for one, and every robot has been heard
    from since the last start (or was given up as lost)."""
    return (
        state.phase in (P.PLAN, P.REPLAN)
        and bool(state.triggers)
        and all(r.link is not Link.UNKNOWN for r in state.robots.values())
    )


def plannable(state: MissionState) -> tuple[list[str], list[int]]:
    """The robots a plan may use and the targets it is to visit."""
    robots = [n for n, r in state.robots.items() if r.available]
    reserved = state.reserved()
    return robots, [t for t in state.open_targets() if t not in reserved]


@dataclass(frozen=True, slots=True)
class PlanInputs:
    """What the next plan starts from: each usable robot's last reported position, the targets
    to visit, and each robot's current order of them (to warm-start the solver)."""

    starts: dict[str, Point]
    visit: tuple[int, ...]
    warm: dict[str, list[int]]


def plan_inputs(state: MissionState) -> PlanInputs:
    names, visit = plannable(state)
    starts = {n: p for n in names if (p := state.robots[n].position) is not None}
    warm = {}
    for n in names:
        route = state.robots[n].route
        if route is not None:
            warm[n] = [t for t in route.targets if t in visit]
    return PlanInputs(starts, tuple(visit), warm)


def refusal(state: MissionState, fact: Fact) -> str | None:
    """Why the operator's request cannot be taken now, or None; a refused request changes nothing."""
    cmd = {
        ev.PauseRequested: "pause",
        ev.ResumeRequested: "resume",
        ev.AbortRequested: "abort",
        ev.ReplanRequested: "replan",
        ev.TargetAdded: "add-target",
        ev.TargetRemoved: "remove-target",
        ev.RobotDisabled: "disable-robot",
        ev.RobotEnabled: "enable-robot",
        ev.SentHome: "return-home",
        ev.AreaBlocked: "block",
        ev.AreaUnblocked: "unblock",
        ev.MapUpdated: "map",
    }.get(type(fact), type(fact).__name__)
    phase = state.phase
    if isinstance(fact, ev.ResumeRequested) and phase is not P.PAUSED:
        return f"resume: the mission is not paused (phase {phase})"
    if phase.terminal or phase is P.IDLE:
        return f"{cmd}: no mission is running (phase {phase})"
    match fact:
        case ev.PauseRequested():
            if phase is P.PAUSED:
                return "pause: the mission is already paused"
            if phase not in (P.DISPATCH, P.MONITOR, P.REPLAN):
                return f"pause: nothing to pause yet (phase {phase}); routes are not dispatched"
        case ev.MapUpdated(number=n):
            if not state.mapped:
                return f"map: the map is not made yet (phase {phase}); retry after MAP"
            if n != state.map_update + 1:
                return f"map: update {n} does not follow update {state.map_update}"
        case ev.ReplanRequested() | ev.TargetAdded():
            if not state.mapped:
                return f"{cmd}: the map is not made yet (phase {phase}); retry after MAP"
            if isinstance(fact, ev.TargetAdded) and fact.target in state.targets:
                return f"add-target: target {fact.target} exists"
        case ev.TargetRemoved(target=tid):
            if tid not in state.targets or state.targets[tid].kind != "task":
                return f"remove-target: no target {tid}"
            if not state.targets[tid].open:
                return f"remove-target: target {tid} is already {state.targets[tid].status}"
        case ev.RobotDisabled(robot=name) | ev.RobotEnabled(robot=name):
            if name not in state.robots:
                return f"{cmd}: unknown robot {name!r}; the mission's robots: {sorted(state.robots)}"
            r = state.robots[name]
            if isinstance(fact, ev.RobotDisabled) and r.disabled:
                return f"disable-robot: {name} is already disabled"
            if isinstance(fact, ev.RobotEnabled) and not (r.disabled or r.fault or r.sent_home):
                return f"enable-robot: {name} is already enabled"
        case ev.AreaBlocked(area_id=i):
            if i <= state.last_area_id:
                return f"block: area {i} was blocked before; the next is {state.last_area_id + 1}"
        case ev.AreaUnblocked(area_id=i):
            if i not in state.blocks:
                return f"unblock: no blocked area {i}; blocked: {sorted(state.blocks) or 'none'}"
        case ev.SentHome(robots=names):
            unknown = [n for n in names if n not in state.robots]
            if unknown or not names:
                name = unknown[0] if unknown else ""
                return f"return-home: unknown robot {name!r}; the mission's robots: {sorted(state.robots)}"
    return None


def planned_route(route: ev.PlannedRoute, open_targets: set[int]) -> Route:
    """The route to send for a plan's robot: its path, each open target marked where it is reached."""
    marks = {v: t for v, t in zip(route.reached_at, route.targets, strict=True) if t in open_targets}
    return Route(route.route_id, tuple(Waypoint(x, y, marks.get(i)) for i, (x, y) in enumerate(route.path)))


# -- the fold's working copy -----------------------------------------------------------------


class _Change:
    """The state being built by one ``apply``, with the commands and notices it collects."""

    def __init__(self, state: MissionState) -> None:
        self.s = state
        self.commands: list[Command] = []
        self.notices: list[Notice] = []

    def step(self) -> Step:
        return Step(self.s, tuple(self.commands), tuple(self.notices))

    def set(self, **kw: Any) -> None:
        self.s = replace(self.s, **kw)

    def robot(self, name: str, **kw: Any) -> RobotState:
        r = replace(self.s.robots[name], **kw)
        self.s = replace(self.s, robots={**self.s.robots, name: r})
        return r

    def target(self, tid: int, **kw: Any) -> None:
        self.s = replace(self.s, targets={**self.s.targets, tid: replace(self.s.targets[tid], **kw)})

    def notice(self, kind: str, **data: Any) -> None:
        self.notices.append(Notice(kind, data))

    def command(self, command: Command) -> None:
        self.commands.append(command)

    def send_home(self, name: str, *, again: str = "") -> None:
        """Command ``name`` home, counting the answer it owes (asked again after a restart);
        ``again``: why it is sent once more, told by a note."""
        self.command(ReturnHome(name))
        self.robot(name, home_bound=True, home_pending=self.s.robots[name].home_pending + 1)
        if again:
            self.notice("note", robot=name, text=f"{name} is sent home again, as {again}")

    def trigger(self, kind: str, robot: str | None = None, detail: str = "") -> None:
        if not self.s.mapped or not (self.s.phase.active):
            return
        listed = any(t.kind == kind and t.robot == robot for t in self.s.triggers)
        triggers = self.s.triggers if listed else (*self.s.triggers, Trigger(kind, robot, detail))
        # Listed once, but each one counts: a plan asked for before it is stale.
        self.set(triggers=triggers, epoch=self.s.epoch + 1)

    def enter(self, phase: MissionPhase, **data: Any) -> None:
        if phase is self.s.phase:
            return
        check_transition(self.s.phase, phase)
        self.set(phase=phase, phases=(*self.s.phases, (phase, self.s.at_s)))
        self.notice("phase", phase=phase.value, **data)

    def drop_target(self, tid: int) -> None:
        """No robot has ``tid`` ahead any more (it was inspected or removed)."""
        for name, r in self.s.robots.items():
            if r.route is not None and tid in r.route.targets:
                route = r.route
                self.robot(
                    name,
                    route=replace(
                        route,
                        targets=tuple(t for t in route.targets if t != tid),
                        due={t: d for t, d in route.due.items() if t != tid},
                    ),
                )

    def stop(self, name: str, release: str, *, home: bool = False) -> None:
        """Take ``name`` out of work: command it to hold (or go home), keeping its targets
        reserved until it answers. A survey route ends the survey."""
        r = self.s.robots[name]
        if home:
            self.send_home(name)
        else:
            self.command(Hold(name))
        route = r.route
        if route is None:
            return
        if route.survey:
            self._survey_failed(
                f"the surveyor {name} was taken out of the survey ({release.replace('_', ' ')})"
            )
            self.robot(name, route=None)
        elif not route.stopping:
            self.robot(name, route=replace(route, stopping=True, release=release))

    def release(self, name: str) -> None:
        """The robot answered: its reserved targets go back to the pool."""
        route = self.s.robots[name].route
        if route is None or not route.stopping:
            return
        self.robot(name, route=None, paused=False)
        if route.targets:
            self.trigger(route.release, name)

    def drop_route(self, name: str, trigger: str, detail: str = "") -> None:
        """The robot's route is over without it being stopped (lost, failed)."""
        route = self.s.robots[name].route
        if route is None:
            return
        self.robot(name, route=None, paused=False)
        if route.survey:
            return
        if route.targets:
            self.trigger(route.release if route.stopping else trigger, name, detail)

    def _survey_failed(self, reason: str) -> None:
        survey = self.s.survey
        if survey is not None and survey.status == "flying":
            self.set(survey=replace(survey, status="failed", reason=reason))


# -- handlers ----------------------------------------------------------------------------------


def _started(c: _Change, f: ev.Started) -> None:
    if c.s.phase is not P.IDLE:
        return
    c.set(robots={n: RobotState(n) for n in f.robots}, waiting_since=f.at_s)
    c.enter(P.SURVEY)


def _restarted(c: _Change, f: ev.Restarted) -> None:
    c.set(restarts=c.s.restarts + 1, waiting_since=f.at_s)
    for name, r in c.s.robots.items():
        route = r.route
        if r.home_bound and (r.home_pending or (route is not None and route.stopping)):
            c.command(ReturnHome(name))  # not known to have gone home (by its latest way): again
            c.robot(name, home_pending=1)
        elif route is not None and route.stopping:  # not known to have stopped: ask again
            c.command(Hold(name))
        else:
            if route is not None and route.held:  # nor this one: it stands until the replan
                c.command(Hold(name))
            route = None
        c.robot(name, link=Link.UNKNOWN, fresh=False, paused=False, pause_refused=None, route=route)
    if c.s.survey is not None and c.s.survey.status == "flying":
        c.set(survey=None)  # flown again
    if c.s.phase in (P.DISPATCH, P.MONITOR):
        c.enter(P.REPLAN, triggers=["resumed"])
    c.trigger("resumed", detail="daemon restarted")


def _survey_started(c: _Change, f: ev.SurveyStarted) -> None:
    if c.s.phase is not P.SURVEY or f.robot not in c.s.robots or c.s.survey is not None:
        return
    c.set(survey=SurveyState(f.robot, f.route_id))
    _fly_survey(c, f)


def _fly_survey(c: _Change, f: ev.SurveyStarted | ev.SurveyRerouted) -> None:
    """The surveyor is sent the survey route ``f`` gives."""
    r = c.s.robots[f.robot]
    c.robot(
        f.robot, route=RouteState(f.route_id, f.waypoints, (), survey=True), routes=r.routes | {f.route_id}
    )
    waypoints = tuple(Waypoint(x, y) for x, y in f.waypoints)
    c.command(Follow(f.robot, Route(f.route_id, waypoints, speed=f.speed, altitude_m=f.altitude_m)))


def _survey_rerouted(c: _Change, f: ev.SurveyRerouted) -> None:
    """The surveyor holds, then flies the rest of its survey along the new route (the old
    one's answers from now on are for a route it no longer has). It holds first: a drone
    flies on with its old mission while it takes the new one, waypoint by waypoint over its
    link (hundreds of them for a route around many areas)."""
    survey = c.s.survey
    r = c.s.robots.get(f.robot)
    if (
        c.s.phase is not P.SURVEY
        or survey is None
        or survey.status != "flying"
        or survey.robot != f.robot
        or r is None
        or r.route is None
        or not r.route.survey
    ):
        return
    c.set(survey=replace(survey, route_id=f.route_id))
    c.command(Hold(f.robot))
    _fly_survey(c, f)


def _camera_lost(c: _Change, f: ev.CameraLost) -> None:
    """The camera is gone (while flying, or found to have stopped before the flight's end): the
    surveyor stops flying the pattern; the survey is cut short (the mission plans on what was
    mapped) or failed."""
    survey = c.s.survey
    if (
        c.s.phase is not P.SURVEY
        or c.s.surveyed
        or survey is None
        or survey.status not in ("flying", "flown")
        or survey.robot != f.robot
    ):
        return
    c.set(survey=replace(survey, status="cut" if f.plan else "failed", reason=f.reason))
    r = c.s.robots.get(f.robot)
    if r is not None and r.route is not None and r.route.survey:
        c.command(Hold(f.robot))
        c.robot(f.robot, route=None)


def _surveyed(c: _Change, f: ev.Surveyed) -> None:
    if c.s.phase is P.SURVEY:
        c.set(surveyed=True, survey_stats={"at_s": f.at_s, **ev.encode(f)})


def _mapped(c: _Change, f: ev.Mapped) -> None:
    if c.s.mapped or c.s.phase is not P.SURVEY:
        return
    targets = {t.id: TargetState(t.id, t.xy, t.inspect_xy, t.kind) for t in f.targets}
    for name, r in c.s.robots.items():
        if r.route is not None and r.route.survey:
            c.robot(name, route=None)
    c.set(targets=targets, mapped=True, waiting_since=f.at_s)
    c.enter(P.MAP, targets=sum(t.kind == "task" for t in f.targets))
    c.enter(P.PLAN)
    c.trigger("initial", detail="first plan")


def _failed(c: _Change, f: ev.MissionFailed) -> None:
    for name, r in c.s.robots.items():
        if r.route is not None:
            c.command(Hold(name))
            c.robot(name, route=None)
    c.set(failure=f.reason)
    c.enter(P.FAILED, reason=f.reason)


def _reported(c: _Change, f: ev.Reported, *, quiet: bool = False) -> None:
    if f.robot not in c.s.robots:
        return
    r = c.s.robots[f.robot]
    here = (f.x, f.y)
    step = 0.0 if r.position is None else math.dist(r.position, here)
    moved = r.anchor is None or math.dist(r.anchor, here) > STILL_RADIUS_M
    found = r.link is Link.LOST
    c.robot(
        f.robot,
        link=Link.UP,
        lost_reason="",
        position=here,
        reported_at=f.at_s,
        battery=f.battery,
        moving=f.moving,
        fresh=True,
        distance_m=r.distance_m + step,
        anchor=here if moved else r.anchor,
        still_since=f.at_s if moved else r.still_since,
    )
    if found and not quiet:
        c.notice("robot_found", robot=f.robot)
        c.trigger("robot_found", f.robot)


def _reached(c: _Change, f: ev.Reached) -> None:
    r = c.s.robots.get(f.robot)
    t = c.s.targets.get(f.target)
    if r is None or t is None or f.route_id not in r.routes or not t.open:
        return
    c.target(f.target, status=T.INSPECTED, by=f.robot, at_s=f.at_s, reason=None)
    c.robot(f.robot, inspected=r.inspected + 1)
    c.drop_target(f.target)
    c.notice("target_inspected", target=f.target, robot=f.robot)


def _current(c: _Change, robot: str, route_id: str | None) -> RouteState | None:
    r = c.s.robots.get(robot)
    if r is None or r.route is None or r.route.route_id != route_id:
        return None
    return r.route


def _route_done(c: _Change, f: ev.RouteDone) -> None:
    route = _current(c, f.robot, f.route_id)
    if route is None:
        return
    if route.survey and c.s.survey is not None:
        c.set(survey=replace(c.s.survey, status="flown"))
    left = len(route.targets)
    c.drop_route(f.robot, "route_done", f"{left} target(s) not reported reached")


def _leg_failed(c: _Change, f: ev.LegFailed) -> None:
    route = _current(c, f.robot, f.route_id)
    if route is None:
        _stopped_going_home(c, f)
        return
    why = f"{f.reason} ({f.code})"
    if route.survey:
        c._survey_failed(f"the survey flight failed: {why}")
    r = c.s.robots[f.robot]
    if r.fault is None and not route.stopping:
        c.robot(f.robot, fault=why)
    c.drop_route(f.robot, "leg_failed", why)


def _stopped_going_home(c: _Change, f: ev.LegFailed) -> None:
    """A robot sent home whose way home failed: the operator hears it and ``status`` says it
    is not going home and why. It is not sent again by itself: the failure may be the robot's
    own failsafe (a battery landing, its own return)."""
    r = c.s.robots.get(f.robot)
    if r is None or not r.home_bound or f.route_id != home_route_id(f.robot):
        return
    why = f"it stopped on its way home: {f.reason} ({f.code})"
    c.robot(f.robot, not_going_home=why)
    c.notice("note", robot=f.robot, text=f"{f.robot}: {why}")


def _robot_lost(c: _Change, f: ev.RobotLost) -> None:
    r = c.s.robots.get(f.robot)
    if r is None or r.link is Link.LOST:
        return
    if r.route is not None and r.route.survey:
        c._survey_failed(f"the surveyor's link was lost: {f.reason}")
    c.robot(f.robot, link=Link.LOST, lost_reason=f.reason, paused=False)
    c.drop_route(f.robot, "robot_lost", f.reason)


def _battery_low(c: _Change, f: ev.BatteryLow) -> None:
    r = c.s.robots.get(f.robot)
    if r is None or r.fault is not None or r.sent_home:
        return
    c.robot(f.robot, fault=f"battery {f.battery:.0%} under {f.threshold:.0%}")
    c.stop(f.robot, "battery_low", home=True)


def _fault(c: _Change, robot: str, why: str, release: str) -> None:
    r = c.s.robots.get(robot)
    if r is None or r.fault is not None or r.route is None or r.route.stopping:
        return
    c.robot(robot, fault=why)
    c.stop(robot, release)


def _behind(c: _Change, f: ev.BehindSchedule) -> None:
    _fault(c, f.robot, f"{f.late_s:.0f} s late for target {f.target}", "behind_schedule")


def _stalled(c: _Change, f: ev.Stalled) -> None:
    _fault(c, f.robot, f"no progress for {f.still_s:.0f} s", "stalled")


def _area_blocked(c: _Change, f: ev.AreaBlocked) -> None:
    if f.area_id <= c.s.last_area_id:
        return
    c.set(
        blocks={**c.s.blocks, f.area_id: BlockState(f.area, f.reason, f.at_s, f.until_s)},
        last_area_id=f.area_id,
    )
    _hold(c, f.held, f"its way ahead comes into blocked area {f.area_id}")
    c.trigger("area_blocked", detail=str(f.area_id))


def _hold(c: _Change, names: Iterable[str], why: str) -> None:
    """Stop robots whose way runs into what changed, now rather than when the replan the
    change asks for comes: each holds on its route, keeping its targets, until a plan gives it
    another. A paused robot stands already."""
    for name in names:
        r = c.s.robots.get(name)
        route = None if r is None else r.route
        if r is not None and r.home_bound and (route is None or route.stopping):  # on its way home
            c.send_home(name, again=why)  # (after the return in flight, if any: commands run in order)
            continue
        if r is None or route is None or route.survey or route.stopping or route.held:
            continue
        if not (c.s.phase is P.PAUSED and r.paused):
            c.command(Hold(name))
        c.robot(name, route=replace(route, held=why))
        c.notice("robot_held", robot=name, reason=why)


def _area_unblocked(c: _Change, f: ev.AreaUnblocked) -> None:
    if f.area_id not in c.s.blocks:
        return
    c.set(blocks={i: b for i, b in c.s.blocks.items() if i != f.area_id})
    for name, r in c.s.robots.items():
        why = r.not_going_home
        if r.home_bound and why is not None and NO_WAY_HOME in why:  # (it may have a way home now)
            c.send_home(name, again=f"blocked area {f.area_id} lifted")
    c.trigger("area_unblocked", detail=str(f.area_id))


def _way_blocked(c: _Change, f: ev.WayBlocked) -> None:
    route = _current(c, f.robot, f.route_id)
    if f.area_id > c.s.last_area_id:
        c.set(
            blocks={**c.s.blocks, f.area_id: BlockState(f.area, f.reason, f.at_s, f.until_s, f.robot)},
            last_area_id=f.area_id,
        )
    if route is not None:
        if route.survey:
            c._survey_failed(f"the survey flight failed: {f.reason} ({f.code})")
        c.drop_route(f.robot, "way_blocked", f"{f.reason} ({f.code})")
    elif f.route_id == home_route_id(f.robot) and f.robot in c.s.robots and c.s.robots[f.robot].home_bound:
        c.send_home(f.robot, again=f"its way home was blocked ({f.reason}; area {f.area_id})")
    others = (n for n in f.held if n != f.robot)  # of its kind, on their way there too
    _hold(c, others, f"its way ahead comes into blocked area {f.area_id}")
    c.trigger("area_blocked", detail=str(f.area_id))


def _map_updated(c: _Change, f: ev.MapUpdated) -> None:
    if not c.s.mapped or f.number <= c.s.map_update:
        return
    update = f"map update {f.number} ({f.source})"
    kept = {t: u for t, u in c.s.cut_off.items() if t not in f.reopened}
    cut = {t: update for t in f.cut_off if t in c.s.targets}
    c.set(map_update=f.number, map_file=f.file, cut_off=kept | cut)
    _hold(c, f.held, f"its way ahead comes near an obstacle found by {update}")
    c.trigger("map_updated", detail=f"update {f.number}: {f.changed} cells")


def _planned(c: _Change, f: ev.Planned) -> None:
    s = c.s
    if s.phase not in (P.PLAN, P.REPLAN) or f.seq != s.plan_seq + 1:
        return
    robots, visit = plannable(s)
    open_now = set(visit)
    seen: list[int] = [t for pr in f.routes.values() for t in pr.targets]
    if not set(f.routes) <= set(robots) or len(seen) != len(set(seen)) or not set(seen) <= set(s.targets):
        return  # made for another state: the runner asks again
    for name in robots:
        r = c.s.robots[name]
        pr = f.routes.get(name)
        todo = tuple(t for t in pr.targets if t in open_now) if pr is not None else ()
        if pr is None or not todo:
            if r.route is not None:
                c.command(Hold(name))
            why = f.stranded.get(name)
            if why is not None and why != r.stranded:
                c.notice("robot_stranded", robot=name, reason=why)
            c.robot(name, route=None, paused=False, stranded=why)
            continue
        eta = {t: e for t, e in zip(pr.targets, pr.eta_s, strict=True) if t in open_now}
        c.robot(
            name,
            route=RouteState(pr.route_id, pr.path, todo, eta),
            routes=r.routes | {pr.route_id},
            paused=False,
            pause_refused=None,
            stranded=None,
        )
        c.command(Follow(name, planned_route(pr, open_now)))
        for t in todo:
            if c.s.targets[t].status is T.UNSERVED:
                c.target(t, status=T.PENDING, reason=None)
    for tid, why in f.unserved.items():
        target = c.s.targets.get(tid)
        if target is not None and target.open and (target.status is not T.UNSERVED or target.reason != why):
            c.target(tid, status=T.UNSERVED, reason=why)
            c.notice("target_unserved", target=tid, reason=why)
    summary = PlanSummary(
        f.seq,
        f.at_s,
        f.triggers,
        f.solve_ms,
        f.warm_start,
        f.starts,
        {n: pr.route_id for n, pr in f.routes.items()},
    )
    c.set(triggers=(), plans=(*c.s.plans, summary))
    c.enter(P.DISPATCH)


def _acked(c: _Change, f: ev.Acked) -> None:
    r = c.s.robots.get(f.robot)
    if r is None:
        return
    match f.command:
        case "follow":
            route = _current(c, f.robot, f.route_id)
            if route is None or route.accepted:
                return
            due = {t: f.at_s + e for t, e in route.eta_s.items() if t in route.targets}
            c.robot(
                f.robot,
                route=replace(route, accepted=True, accepted_at=f.at_s, due=due),
                still_since=f.at_s,
                anchor=r.position,
            )
            if c.s.phase is P.PAUSED and not route.survey:
                c.command(Pause(f.robot))
        case "hold" | "return_home":
            if f.command == "return_home":
                pending = max(0, r.home_pending - 1)
                c.robot(f.robot, not_going_home=None, home_pending=pending, home_path=f.path)
            c.release(f.robot)
        case "pause":
            c.robot(f.robot, paused=True, pause_refused=None)
        case "resume":
            c.robot(f.robot, paused=False, still_since=f.at_s)


def _refused(c: _Change, f: ev.Refused) -> None:
    r = c.s.robots.get(f.robot)
    if r is None:
        return
    match f.command:
        case "follow":
            route = _current(c, f.robot, f.route_id)
            if route is None or route.accepted:
                return
            if route.survey:  # (refusing a reroute, it may still fly the route before: it holds)
                c._survey_failed(f"the surveyor refused the survey flight: {f.error}")
                c.stop(f.robot, "leg_failed")
                return
            if r.fault is None:
                c.robot(f.robot, fault=f"refused its route: {f.error}")
            c.stop(f.robot, "leg_failed")
        case "hold" | "return_home":
            route = r.route
            if route is not None and (route.stopping or route.held):  # (a held one stays so:
                # the replan it waits for replaces its route, and the monitor leaves it be)
                what = "did not go home" if f.command == "return_home" else "did not confirm it stopped"
                c.notice("note", robot=f.robot, text=f"{f.robot} {what}: {f.error}")
            if f.command == "return_home":
                c.robot(f.robot, home_pending=max(0, r.home_pending - 1))
                if r.home_bound and NO_WAY_HOME in f.error:  # (not for a lost link: it may be going)
                    c.robot(f.robot, not_going_home=f.error)
            c.release(f.robot)
        case "pause":
            c.robot(f.robot, pause_refused=f.error)
        case "resume":
            c.notice("note", robot=f.robot, text=f"{f.robot} did not resume: {f.error}")


def _pause(c: _Change, f: ev.PauseRequested) -> None:
    if c.s.phase not in (P.DISPATCH, P.MONITOR, P.REPLAN):
        return
    c.set(paused_at=f.at_s)
    c.enter(P.PAUSED)
    for name, r in c.s.robots.items():
        if r.following and r.link is Link.UP:
            c.command(Pause(name))


def _resume(c: _Change, f: ev.ResumeRequested) -> None:
    if c.s.phase is not P.PAUSED:
        return
    paused_for = f.at_s - (c.s.paused_at if c.s.paused_at is not None else f.at_s)
    for name, r in c.s.robots.items():
        route = r.route
        if route is not None and route.accepted:  # the schedule waits for the pause
            route = replace(
                route,
                accepted_at=route.accepted_at + paused_for,
                due={t: d + paused_for for t, d in route.due.items()},
            )
        if r.paused and not (route is not None and route.held):  # a held robot waits for its plan
            c.command(Resume(name))
        c.robot(name, route=route, still_since=f.at_s, pause_refused=None)
    c.set(paused_at=None)
    c.enter(P.REPLAN if c.s.triggers else P.MONITOR)


def _abort(c: _Change, f: ev.AbortRequested) -> None:
    for name, r in c.s.robots.items():
        if r.route is not None:
            c.command(Hold(name))
            c.robot(name, route=None)
    c._survey_failed("the mission was aborted")
    c.enter(P.ABORTED)


def _replan(c: _Change, f: ev.ReplanRequested) -> None:
    c.trigger("operator", detail="operator request")


def _target_added(c: _Change, f: ev.TargetAdded) -> None:
    if not c.s.mapped or f.target in c.s.targets:
        return
    c.set(targets={**c.s.targets, f.target: TargetState(f.target, f.xy, f.inspect_xy)})
    c.trigger("target_added", detail=str(f.target))


def _target_removed(c: _Change, f: ev.TargetRemoved) -> None:
    t = c.s.targets.get(f.target)
    if t is None or not t.open:
        return
    c.target(f.target, status=T.REMOVED, reason="removed by the operator")
    c.drop_target(f.target)
    c.trigger("target_removed", detail=str(f.target))


def _disabled(c: _Change, f: ev.RobotDisabled) -> None:
    r = c.s.robots.get(f.robot)
    if r is None or r.disabled:
        return
    c.robot(f.robot, disabled=True)
    if r.route is not None:
        c.stop(f.robot, "robot_disabled")


def _enabled(c: _Change, f: ev.RobotEnabled) -> None:
    if f.robot not in c.s.robots:
        return
    c.robot(
        f.robot,
        disabled=False,
        sent_home=False,
        home_bound=False,
        not_going_home=None,
        home_pending=0,
        home_path=(),
        fault=None,
        pause_refused=None,
    )
    c.trigger("robot_enabled", f.robot)


def _sent_home(c: _Change, f: ev.SentHome) -> None:
    for name in f.robots:
        if name in c.s.robots:
            c.robot(name, sent_home=True)
            c.stop(name, "robot_disabled", home=True)


def _home_known(c: _Change, f: ev.HomeKnown) -> None:
    if f.robot in c.s.robots:
        c.robot(f.robot, home=(f.x, f.y))


_HANDLERS: dict[type, Any] = {
    ev.Started: _started,
    ev.Restarted: _restarted,
    ev.SurveyStarted: _survey_started,
    ev.SurveyRerouted: _survey_rerouted,
    ev.CameraLost: _camera_lost,
    ev.Surveyed: _surveyed,
    ev.Mapped: _mapped,
    ev.MissionFailed: _failed,
    ev.Reported: _reported,
    ev.Reached: _reached,
    ev.RouteDone: _route_done,
    ev.LegFailed: _leg_failed,
    ev.RobotLost: _robot_lost,
    ev.BatteryLow: _battery_low,
    ev.BehindSchedule: _behind,
    ev.Stalled: _stalled,
    ev.AreaBlocked: _area_blocked,
    ev.AreaUnblocked: _area_unblocked,
    ev.WayBlocked: _way_blocked,
    ev.MapUpdated: _map_updated,
    ev.Planned: _planned,
    ev.Acked: _acked,
    ev.Refused: _refused,
    ev.PauseRequested: _pause,
    ev.ResumeRequested: _resume,
    ev.AbortRequested: _abort,
    ev.ReplanRequested: _replan,
    ev.TargetAdded: _target_added,
    ev.TargetRemoved: _target_removed,
    ev.RobotDisabled: _disabled,
    ev.RobotEnabled: _enabled,
    ev.SentHome: _sent_home,
    ev.HomeKnown: _home_known,
}
assert set(_HANDLERS) == set(ev.FACTS.values())


def _settle(c: _Change) -> None:
    """The phase that follows from the state: replan when asked, monitor once every route is
    accepted, done once nothing is left to inspect that a robot coming back or an area lifting
    could let a plan serve (until then the mission waits for those)."""
    s = c.s
    if s.phase not in _PLANNING:
        return
    routes = [r.route for r in s.robots.values() if r.route is not None]
    if s.phase in (P.DISPATCH, P.MONITOR) and not s.triggers:
        assigned = s.assigned()
        stray = [t for t in s.open_targets() if s.targets[t].status is T.PENDING and t not in assigned]
        if stray:  # cannot happen by construction; if it does, plan them rather than wait for ever
            c.trigger("unassigned", detail=",".join(map(str, stray)))
    s = c.s
    if s.phase in (P.DISPATCH, P.MONITOR) and s.triggers:
        c.enter(P.REPLAN, triggers=[t.kind for t in s.triggers])
    elif s.phase is P.DISPATCH and all(r.accepted for r in routes):
        c.enter(P.MONITOR)
    s = c.s
    pending = any(t.kind == "task" and t.status is T.PENDING for t in s.targets.values())
    if s.mapped and not s.triggers and not pending and not any(r.targets for r in routes):
        if s.open_targets() and s.awaited():
            return  # found, enabled, unblocked or lifted, it replans
        for name, r in s.robots.items():  # what is left of a route only leads past its last target
            if r.route is not None:
                c.robot(name, route=None)
        unserved = sorted(t.id for t in s.targets.values() if t.open)
        c.enter(P.DONE, unserved=unserved)
